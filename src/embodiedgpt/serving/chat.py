"""OpenAI chat messages -> our conversation, visual input and generation options (and the checks on them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from embodiedgpt.inference import GenerationOptions, Visual
from embodiedgpt.processing.processor import EmbodiedGPTProcessor, Message
from embodiedgpt.processing.tokenizers import IMAGE, VIDEO
from embodiedgpt.processing.video import keyframe_indices
from embodiedgpt.serving.inputs import BadInput, Limits, checked_text, image_from_url
from embodiedgpt.serving.schemas import ChatRequest, ContentPart

DEFAULT_MAX_TOKENS = 256
MAX_STOP = 4


@dataclass
class ChatInput:
    conversation: list[Message]
    visual: Visual | None
    system: str | None
    options: GenerationOptions


def visual_from_frames(
    processor: EmbodiedGPTProcessor, frames: list[np.ndarray] | None, image: np.ndarray | None
) -> Visual | None:
    if frames is not None:
        return Visual(processor.preprocess_videos([frames]), "video")
    return None if image is None else Visual(processor.preprocess_images(image), "image")


def read_frames(urls: list[str], where: str, limits: Limits, processor: EmbodiedGPTProcessor) -> list[np.ndarray]:
    """The video's keyframes, decoded small: only the `num_frames` frames the model reads are decoded at all, each
    straight to about twice the model's input size, so a request's memory is bounded by the model, not the client."""
    if not urls:
        raise BadInput(f"{where}: a video needs at least one frame")
    if len(urls) > limits.max_frames:
        raise BadInput(f"{where}: {len(urls)} frames; at most {limits.max_frames}")
    picked = keyframe_indices(len(urls), processor.num_frames)
    return [image_from_url(urls[i], f"{where}[{i}]", limits, processor.image_size) for i in picked]


def token_budget(requested: int | None, default: int, limits: Limits) -> int:
    """The tokens a request may generate: what it asks for (or `default`), refused over the server's limit."""
    max_tokens = requested or default
    if max_tokens > limits.max_new_tokens:
        raise BadInput(f"max_tokens: {max_tokens} is over this server's limit of {limits.max_new_tokens}")
    return max_tokens


def options_of(request: ChatRequest, limits: Limits) -> GenerationOptions:
    if request.n != 1:
        raise BadInput("n: only one choice per request is generated (n=1)")
    requested = request.max_completion_tokens or request.max_tokens
    max_tokens = token_budget(requested, min(DEFAULT_MAX_TOKENS, limits.max_new_tokens), limits)
    stop = [request.stop] if isinstance(request.stop, str) else list(request.stop or [])
    if len(stop) > MAX_STOP or not all(s for s in stop):
        raise BadInput(f"stop: up to {MAX_STOP} non-empty strings")
    for i, text in enumerate(stop):
        checked_text(text, f"stop[{i}]", limits.max_stop_chars)
    sample = request.temperature is not None and request.temperature > 0
    return GenerationOptions(
        max_new_tokens=max_tokens,
        do_sample=sample,
        temperature=request.temperature or 1.0,
        top_p=request.top_p,
        top_k=0,
        seed=request.seed,
        stop=tuple(stop),
    )


def chat_input(request: ChatRequest, processor: EmbodiedGPTProcessor, limits: Limits) -> ChatInput:
    """The conversation (user -> human), its one image or video, the system prompt, the options."""
    system: list[str] = []
    conversation: list[Message] = []
    image: np.ndarray | None = None
    frames: list[np.ndarray] | None = None
    visuals = 0
    for m, message in enumerate(request.messages):
        where = f"messages[{m}]"
        parts: list[str | ContentPart] = [message.content] if isinstance(message.content, str) else [*message.content]
        texts, placeholder = [], ""
        for p, part in enumerate(parts):
            at = f"{where}.content[{p}]"
            if isinstance(part, str):
                texts.append(part)
            elif part.type == "text":
                if part.text is None:
                    raise BadInput(f"{at}: a text part needs 'text'")
                texts.append(part.text)
            elif message.role != "user":
                raise BadInput(f"{at}: only user messages may carry images or videos")
            elif part.type == "image_url":
                if part.image_url is None:
                    raise BadInput(f"{at}: an image_url part needs 'image_url': {{'url': ...}}")
                image = image_from_url(part.image_url.url, at, limits, processor.image_size)
                placeholder, visuals = IMAGE, visuals + 1
            else:
                frames = read_frames([f.url for f in part.frames or []], f"{at}.frames", limits, processor)
                placeholder, visuals = VIDEO, visuals + 1
        if visuals > 1:
            raise BadInput(f"{where}: this model reads one image or video per conversation")
        text = checked_text("\n".join(t.strip() for t in texts if t.strip()), f"{where}.content", limits.max_text_chars)
        if any(token in text for token in (IMAGE, VIDEO)):
            raise BadInput(f"{where}: the text may not contain {IMAGE} / {VIDEO}; send the image as a part")
        if message.role == "system":
            system.append(text)
            continue
        content = f"{placeholder}\n{text}".strip() if placeholder else text
        if not content:
            raise BadInput(f"{where}: the message is empty")
        conversation.append(Message("human" if message.role == "user" else "assistant", content))
    if not conversation or conversation[0].role != "human":
        raise BadInput("messages: the conversation must start with a user message (after any system message)")
    if conversation[-1].role != "human":
        raise BadInput("messages: the last message must be the user's, to be answered")
    visual = visual_from_frames(processor, frames, image)
    return ChatInput(conversation, visual, "\n".join(system) or None, options_of(request, limits))
