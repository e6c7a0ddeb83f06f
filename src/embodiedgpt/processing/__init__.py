"""Processing: tokenizers, image/video preprocessing, chat template, prompts and plan parsing."""
