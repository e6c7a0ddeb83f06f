"""OpenAI chat messages -> our conversation, visual input and generation options (and the checks on them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from embodiedgpt.inference import GenerationOptions, Visual
from embodiedgpt.processing.processor import EmbodiedGPTProcessor, Message
from embodiedgpt.processing.tokenizers import IMAGE, VIDEO
from embodiedgpt.processing.video import keyframe_indices
from embodiedgpt.serving.inputs import BadInput, Limits, PictureReader, checked_text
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


def read_frames(urls: list[str], where: str, reader: PictureReader, num_frames: int) -> list[np.ndarray]:
    """The video's keyframes, decoded small: only the `num_frames` frames the model reads are decoded at all, each
    straight to about twice the model's input size, so a request's memory is bounded by the model, not the client."""
    if not urls:
        raise BadInput(f"{where}: a video needs at least one frame")
    if len(urls) > reader.limits.max_frames:
        raise BadInput(f"{where}: {len(urls)} frames; at most {reader.limits.max_frames}")
    return [reader.url(urls[i], f"{where}[{i}]") for i in keyframe_indices(len(urls), num_frames)]


def token_budget(requested: int | None, default: int, limits: Limits) -> int:
    """The tokens a request may generate: what it asks for (or `default`), refused over the server's limit."""
    max_tokens = requested or default
    if max_tokens > limits.max_new_tokens:
        raise BadInput(f"max_tokens: {max_tokens} is over this server's limit of {limits.max_new_tokens}")
    return max_tokens


def refuse_unimplemented(request: ChatRequest) -> None:
    """A parameter this server does not implement is named in a 400, not silently ignored."""
    for name in request.model_extra or {}:
        raise BadInput(f"{name}: this server does not implement the '{name}' parameter; leave it out")
    for name in ("presence_penalty", "frequency_penalty"):
        if getattr(request, name) not in (None, 0):
            raise BadInput(f"{name}: this server does not implement penalties; leave it out or send 0")
    if request.logit_bias:
        raise BadInput("logit_bias: this server does not implement logit bias; leave it out or send {}")
    if request.top_logprobs and not request.logprobs:
        raise BadInput("top_logprobs: needs 'logprobs': true")
    if request.logprobs and request.stream:
        raise BadInput("logprobs: not available with 'stream': true on this server; ask without streaming")
    if request.stream_options is not None and not request.stream:
        raise BadInput("stream_options: only with 'stream': true")


def options_of(request: ChatRequest, limits: Limits) -> GenerationOptions:
    refuse_unimplemented(request)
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
        logprobs=bool(request.logprobs),
        top_logprobs=request.top_logprobs or 0,
    )


def chat_input(request: ChatRequest, processor: EmbodiedGPTProcessor, limits: Limits) -> ChatInput:
    """The conversation (user -> human), its one image or video, the system prompt (system and developer
    messages), the options. The options are read first: a refused parameter costs no decoding."""
    options = options_of(request, limits)
    system: list[str] = []
    conversation: list[Message] = []
    image: np.ndarray | None = None
    frames: list[np.ndarray] | None = None
    visuals = 0
    reader = PictureReader(limits, processor.image_size)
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
            elif visuals:  # refused before the second one is decoded
                raise BadInput(f"{at}: this model reads one image or video per conversation")
            elif part.type == "image_url":
                if part.image_url is None:
                    raise BadInput(f"{at}: an image_url part needs 'image_url': {{'url': ...}}")
                image = reader.url(part.image_url.url, at)
                placeholder, visuals = IMAGE, visuals + 1
            else:
                urls = [f.url for f in part.frames or []]
                frames = read_frames(urls, f"{at}.frames", reader, processor.num_frames)
                placeholder, visuals = VIDEO, visuals + 1
        text = checked_text("\n".join(t.strip() for t in texts if t.strip()), f"{where}.content", limits.max_text_chars)
        if any(token in text for token in (IMAGE, VIDEO)):
            raise BadInput(f"{where}: the text may not contain {IMAGE} / {VIDEO}; send the image as a part")
        if message.role in ("system", "developer"):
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
    return ChatInput(conversation, visual, "\n".join(system) or None, options)
