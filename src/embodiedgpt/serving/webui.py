"""The web demo (Gradio): upload an image or a video, chat about it, ask for a plan and see its actions as a table.
It talks to the same Engine as the REST server, so both serve one model with one lock."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from embodiedgpt.inference import GenerationOptions, Visual, load_visual
from embodiedgpt.processing.processor import Message
from embodiedgpt.serving.engine import Busy, Engine

TITLE = "EmbodiedGPT"


def example_scene(path: Path) -> Path:
    """A small drawn table-top scene, so the demo has an example without shipping or downloading images."""
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (224, 224), (205, 222, 235))
    draw = ImageDraw.Draw(image)
    draw.rectangle((0, 130, 224, 224), fill=(150, 105, 70))  # the table
    draw.rectangle((40, 80, 80, 135), fill=(200, 30, 30))  # a red cup
    draw.ellipse((120, 100, 190, 135), fill=(240, 240, 240))  # a plate
    draw.rectangle((150, 20, 210, 70), outline=(60, 60, 60), width=4)  # a drawer front
    image.save(path)
    return path


def _visual(engine: Engine, image: np.ndarray | None, video: str | None) -> Visual | None:
    processor = engine.processor
    assert processor is not None
    if video:
        return load_visual(processor, video=video)
    return None if image is None else Visual(processor.preprocess_images(image), "image")


def _conversation(history: list[dict[str, Any]], message: str) -> list[Message]:
    turns = [
        Message("human" if turn["role"] == "user" else "assistant", str(turn["content"]))
        for turn in history
        if isinstance(turn.get("content"), str) and turn["content"].strip()
    ]
    return [*turns, Message("human", message.strip())]


def build_demo(engine: Engine, *, max_new_tokens: int = 128) -> Any:
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")  # no calls home from a lab machine
    import gradio as gr

    def chat(message: str, history: list[dict[str, Any]], image: np.ndarray | None, video: str | None) -> Any:
        if not message or not message.strip():
            raise gr.Error("Type a message first.")
        try:
            with engine.admit():
                reply = engine.reply(
                    _conversation(history, message),
                    _visual(engine, image, video),
                    GenerationOptions(max_new_tokens=max_new_tokens),
                )
        except (ValueError, Busy) as error:
            raise gr.Error(str(error)) from error
        history = [*history, {"role": "user", "content": message}, {"role": "assistant", "content": reply.text}]
        return history, ""

    def plan(task: str, image: np.ndarray | None, video: str | None) -> Any:
        if not task or not task.strip():
            raise gr.Error("Describe the task to plan for.")
        if image is None and not video:
            raise gr.Error("Upload an image or a video first.")
        try:
            with engine.admit():
                visual = _visual(engine, image, video)
                assert visual is not None
                text, parsed, problem = engine.plan(visual, task.strip(), GenerationOptions(max_new_tokens=160))
        except (ValueError, Busy) as error:
            raise gr.Error(str(error)) from error
        rows = [[i, a.verb, ", ".join(a.args)] for i, a in enumerate(parsed.actions, 1)] if parsed else []
        return text if parsed else f"{text}\n\n(could not read actions: {problem})", rows

    examples = Path(tempfile.mkdtemp(prefix="embodiedgpt-webui-"))
    scene = example_scene(examples / "table.png")
    with gr.Blocks(title=TITLE, analytics_enabled=False) as demo:
        gr.Markdown(f"# {TITLE}\nUpload an image or a video, chat about it, or ask for a step-by-step plan.")
        with gr.Row():
            with gr.Column(scale=1):
                image = gr.Image(label="Image", type="numpy")
                video = gr.Video(label="Video")
            with gr.Column(scale=2):
                chatbot = gr.Chatbot(label="Chat", height=340)
                message = gr.Textbox(label="Message", placeholder="What is on the table?")
                with gr.Row():
                    send = gr.Button("Send", variant="primary")
                    clear = gr.Button("Clear")
        with gr.Row():
            task = gr.Textbox(label="Task", placeholder="put the cup in the drawer", scale=3)
            plan_button = gr.Button("Plan", variant="primary", scale=1)
        plan_text = gr.Textbox(label="Plan", lines=4)
        actions = gr.Dataframe(headers=["step", "verb", "arguments"], label="Actions", interactive=False)
        gr.Examples([[str(scene), "What is on the table?", "put the cup in the drawer"]], [image, message, task])
        send.click(chat, [message, chatbot, image, video], [chatbot, message])
        message.submit(chat, [message, chatbot, image, video], [chatbot, message])
        clear.click(lambda: ([], ""), None, [chatbot, message])
        plan_button.click(plan, [task, image, video], [plan_text, actions])
    return demo
