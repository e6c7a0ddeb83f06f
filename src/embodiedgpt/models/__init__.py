"""Model modules: vision encoder, Embodied-former, language model with prefix adapter, and the composed model."""
