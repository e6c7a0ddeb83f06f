"""Serving EmbodiedGPT over HTTP (FastAPI): an OpenAI-compatible chat endpoint, planning, per-step robot actions
with request batching, and a Gradio web demo."""
