"""Inference helpers shared by the CLI, the server, the evaluation and the control loop: read a visual input from
disk, build the chat for a task (caption, VQA, plan, chat) and generate an answer."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from embodiedgpt.configuration import Config, at_least, greater_than, rule
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing.processor import EmbodiedGPTProcessor, Message, cut_at_stop
from embodiedgpt.processing.prompts import CAPTION_PROMPTS, COT_PRETRAIN_PROMPT, VIDEO_CAPTION_PROMPTS, grounded
from embodiedgpt.processing.video import VIDEO_SUFFIXES, read_image, read_video

Modality = Literal["image", "video"]


@dataclass
class Visual:
    pixels: torch.Tensor  # (1, 3, S, S) or (1, T, 3, S, S)
    modality: Modality


@dataclass
class GenerationOptions(Config):
    section = "generation"
    max_new_tokens: int = 128
    do_sample: bool = False
    temperature: float = 0.7
    top_p: float = 0.9
    top_k: int = 20  # 0: off
    seed: int | None = None
    stop: tuple[str, ...] = ()  # stop strings besides the template's "###"

    def problems(self) -> list[str]:
        problems = (
            at_least(self, 1, "max_new_tokens") + greater_than(self, 0, "temperature") + at_least(self, 0, "top_k")
        )
        return problems + rule(0 < self.top_p <= 1, f"top_p must be in (0, 1], got {self.top_p}")


def load_visual(
    processor: EmbodiedGPTProcessor, *, image: str | Path | None = None, video: str | Path | None = None
) -> Visual:
    """Exactly one of `image` / `video` (a video file or an `.npy` clip) -> processed pixels."""
    if (image is None) == (video is None):
        raise ValueError("give exactly one of --image or --video")
    if image is not None:
        if Path(image).suffix.lower() in (*VIDEO_SUFFIXES, ".npy"):
            raise ValueError(f"--image {image} looks like a video; use --video")
        return Visual(processor.preprocess_images(read_image(image)), "image")
    frames = read_video(video, processor.num_frames)  # type: ignore[arg-type]
    return Visual(processor.preprocess_videos([list(frames)]), "video")


def caption_prompt(modality: Modality) -> str:
    return (CAPTION_PROMPTS if modality == "image" else VIDEO_CAPTION_PROMPTS)[0]


def vqa_prompt(question: str, modality: Modality, *, ground: bool) -> str:
    if not question.strip():
        raise ValueError("--question is empty")
    return grounded(question, modality) if ground else question.strip()


def plan_prompt(task: str | None) -> str:
    """Listing 1, with the task appended when one is given (for an image, where no video shows it)."""
    if task is not None and not task.strip():
        raise ValueError("--task is empty")
    return COT_PRETRAIN_PROMPT + (f"\nTask: {task.strip()}" if task else "")


@dataclass
class Reply:
    text: str
    prompt_tokens: int
    completion_tokens: int
    hit_length_limit: bool  # generation stopped at max_new_tokens rather than at an end or stop string


def generate_reply(
    model: EmbodiedGPTForConditionalGeneration,
    conversation: list[Message],
    visual: Visual | None,
    options: GenerationOptions,
    streamer: Any = None,
) -> Reply:
    """The assistant's next reply to `conversation` (which ends with a human message), with token counts;
    `streamer` (a transformers streamer) receives the tokens as they are made."""
    processor = model.processor
    if processor is None:
        raise ValueError("the model folder has no processor (tokenizers); it cannot read text")
    inputs = processor([conversation], pixel_values=None if visual is None else visual.pixels)
    device = next(model.parameters()).device
    inputs = {k: v.to(device) for k, v in inputs.items()}
    ids = model.generate(
        inputs["input_ids"],
        inputs["attention_mask"],
        inputs.get("pixel_values"),
        inputs.get("former_input_ids"),
        inputs.get("former_attention_mask"),
        max_new_tokens=options.max_new_tokens,
        do_sample=options.do_sample,
        temperature=options.temperature,
        top_p=options.top_p,
        top_k=options.top_k,
        seed=options.seed,
        stop_strings=("###", *options.stop),
        streamer=streamer,
    )
    text = cut_at_stop(processor.decode(ids[0]), options.stop)
    eos = processor.tokenizer.eos_token_id
    ended = ids.shape[1] < options.max_new_tokens or (eos is not None and int(ids[0, -1]) == eos)
    return Reply(text, int(inputs["input_ids"].shape[1]), int(ids.shape[1]), not ended)


def respond(
    model: EmbodiedGPTForConditionalGeneration,
    conversation: list[Message],
    visual: Visual | None,
    options: GenerationOptions,
) -> str:
    """The assistant's next reply to `conversation` (which ends with a human message)."""
    return generate_reply(model, conversation, visual, options).text
