"""EgoCOT / EgoVQA builders (section 3.4): narrations -> cleaned captions -> clips -> keyframes -> LLM plans."""
