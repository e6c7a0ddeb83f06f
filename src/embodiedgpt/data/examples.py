"""Records -> training examples: the prompt before a lone answer, pixels (augmented for training), token ids.

Augmentation follows the paper: a 224 x 224 random resized crop (scale 0.5-1 as BLIP-2's training transform,
aspect 3/4-4/3, bilinear with antialiasing) and a horizontal flip, drawn once per example and applied alike to
every frame of a clip. A flip mirrors the scene, so an example whose text says "left" or "right" is never flipped
(swapping the words would also hit "left the room" or "the right tool"). The randomness is seeded by the example's
stream position, so a resumed or multi-process run augments exactly as a single uninterrupted one.
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError

from embodiedgpt.data.frame_cache import FrameCache
from embodiedgpt.data.records import Record, TarMember
from embodiedgpt.processing.processor import PLACEHOLDER, EmbodiedGPTProcessor, Message, instruction
from embodiedgpt.processing.prompts import (
    CAPTION_PROMPTS,
    COT_PROMPTS,
    FORMER_ONLY_PROMPT,
    VIDEO_CAPTION_PROMPTS,
    pick,
    plan_question,
)
from embodiedgpt.processing.video import IMAGE_FORMATS, read_image, read_video

Modality = Literal["image", "video"]
SIDES = re.compile(r"\b(left|right)", re.IGNORECASE)


class ExampleError(ValueError):
    """A record whose image or clip cannot be read, or whose text does not fit; names the record."""


@dataclass(frozen=True)
class Augmentation:
    scale: tuple[float, float] = (0.5, 1.0)
    ratio: tuple[float, float] = (3 / 4, 4 / 3)
    flip: bool = True

    def crop_box(self, height: int, width: int, rng: np.random.Generator) -> tuple[int, int, int, int]:
        """(top, left, h, w): area a uniform fraction of the image in `scale`, aspect log-uniform in `ratio`
        (ten tries, then the largest centred crop within `ratio`), as torchvision's RandomResizedCrop."""
        area = height * width
        for _ in range(10):
            target = area * rng.uniform(*self.scale)
            aspect = math.exp(rng.uniform(math.log(self.ratio[0]), math.log(self.ratio[1])))
            w, h = round(math.sqrt(target * aspect)), round(math.sqrt(target / aspect))
            if 0 < w <= width and 0 < h <= height:
                return int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1)), h, w
        aspect = min(max(width / height, self.ratio[0]), self.ratio[1])
        w, h = (width, round(width / aspect)) if width / height < aspect else (round(height * aspect), height)
        return (height - h) // 2, (width - w) // 2, h, w

    def __call__(self, frames: torch.Tensor, size: int, seed: int, *, allow_flip: bool) -> torch.Tensor:
        """(T, 3, H, W) uint8, or float in [0, 1] -> (T, 3, size, size) float in [0, 1]: one crop and one flip
        for all T frames. Its own generator, never torch's global one, so data can be prepared in a thread beside
        the training step. uint8 frames become floats after the crop: the values of converting them whole, for
        the crop's share of the work. The crop is laid out channels-first before it is resized: decoded frames are
        channels-last, whose resize gives the same values in 1.8x the time (and normalising a channels-last crop
        took 3x). (torch's uint8 resize took a quarter of the time, but its rounding, within one level, changed
        what the demo's model learned: README, Performance.)"""
        rng = np.random.default_rng(seed)
        top, left, h, w = self.crop_box(frames.shape[-2], frames.shape[-1], rng)
        crop = frames[..., top : top + h, left : left + w].contiguous()
        crop = crop.float() / 255.0 if crop.dtype == torch.uint8 else crop
        out = F.interpolate(crop, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        flip = bool(rng.integers(0, 2))
        return out.flip(-1) if self.flip and allow_flip and flip else out


def mentions_sides(conversation: list[Message]) -> bool:
    return any(SIDES.search(message.content) for message in conversation)


def conversation_for(record: Record, index: int) -> list[Message]:
    """The record's conversation; a lone answer (caption, plan) gets the question of its prompt set, a different
    paraphrase per example (`index`) as the paper does for stage 3. A plan whose record carries its caption is
    asked for every other example with section 3.4's "How to do the task that <caption>?" instead of Listing 1."""
    conversation = list(record.conversation)
    if conversation[0].role == "assistant":
        caption = record.meta.get("caption")
        if record.meta.get("kind") == "egocot" and isinstance(caption, str) and caption.strip() and index % 2:
            conversation.insert(0, Message("human", plan_question(caption)))
            return conversation
        if record.meta.get("kind") == "egocot":
            prompts = COT_PROMPTS
        elif record.video is not None:
            prompts = VIDEO_CAPTION_PROMPTS
        elif record.image is not None:
            prompts = CAPTION_PROMPTS
        else:
            raise ExampleError(f"{record.source}: a text-only record must start with a human turn")
        conversation.insert(0, Message("human", pick(prompts, index)))
    return conversation


def _image(source: Path | TarMember, where: str) -> np.ndarray:
    if isinstance(source, Path):
        return np.asarray(read_image(source))
    try:
        with Image.open(io.BytesIO(source.read()), formats=IMAGE_FORMATS) as image:
            return np.asarray(image.convert("RGB"))
    except (UnidentifiedImageError, OSError) as error:
        raise ExampleError(f"{where}: cannot read image {source.name} in {source.shard}: {error}") from error


def load_frames(
    record: Record, num_frames: int, cache: FrameCache | None = None
) -> tuple[torch.Tensor, Modality] | None:
    """(T, 3, H, W) uint8 (T = 1 for an image), or None for a text-only record; from `cache` when it holds them
    (the tensor is then shared: read it, never write to it)."""
    key = FrameCache.key(record, num_frames) if cache is not None else None
    if cache is None or key is None:
        return _decode(record, num_frames)
    kept = cache.get(key)
    if kept is None:
        kept = _decode(record, num_frames)
        assert kept is not None  # a record with a file to key has frames
        cache.offer(key, kept)
    return kept  # type: ignore[return-value]  # the modality that _decode gave


def _decode(record: Record, num_frames: int) -> tuple[torch.Tensor, Modality] | None:
    try:
        if record.video is not None:
            frames, modality = read_video(record.video, num_frames), "video"
        elif record.image is not None:
            frames, modality = _image(record.image, record.source)[None], "image"
        else:
            return None
    except (FileNotFoundError, ValueError) as error:
        raise ExampleError(f"{record.source}: {error}") from error
    return torch.from_numpy(np.array(frames)).permute(0, 3, 1, 2), modality  # type: ignore[return-value]


@dataclass
class Example:
    input_ids: list[int]
    labels: list[int]
    former_text: str
    pixels: torch.Tensor | None  # (3, S, S) image or (T, 3, S, S) clip, CLIP-normalised
    modality: Modality | None
    source: str

    @property
    def num_answer_tokens(self) -> int:
        return sum(label != -100 for label in self.labels)


def hide_question(conversation: list[Message]) -> list[Message]:
    """The conversation as the LLM reads it when only the Embodied-former reads its question: the first human
    turn keeps its visual placeholders, its words become FORMER_ONLY_PROMPT."""
    first = next(i for i, message in enumerate(conversation) if message.role == "human")
    placeholders = "".join(PLACEHOLDER.findall(conversation[first].content))
    hidden = Message("human", f"{placeholders}\n{FORMER_ONLY_PROMPT}" if placeholders else FORMER_ONLY_PROMPT)
    return [*conversation[:first], hidden, *conversation[first + 1 :]]


def encode_example(
    record: Record,
    index: int,
    processor: EmbodiedGPTProcessor,
    *,
    augmentation: Augmentation | None,
    seed: int,
    former_only: float = 0.0,
    cache: FrameCache | None = None,
) -> Example:
    """One record -> token ids with answer-only labels and its pixels; `augmentation` None for validation.
    A question of the record's own (not a caption or plan prompt) goes to the Embodied-former alone with
    probability `former_only`, drawn from (`seed`, `index`) apart from the augmentation's draws. `cache` keeps
    decoded images and clips for the next read of the same file."""
    conversation = conversation_for(record, index)
    former_text = instruction(conversation)
    asks = record.conversation[0].role == "human" and bool(former_text)  # a question of the record's own
    hidden = asks and former_only > 0 and np.random.default_rng([seed, index, 3]).random() < former_only
    loaded = load_frames(record, processor.num_frames, cache)
    pixels, modality = None, None
    if loaded is not None:
        frames, modality = loaded
        if augmentation is not None:
            frames = augmentation(frames, processor.image_size, seed, allow_flip=not mentions_sides(conversation))
        pixels = (
            processor.preprocess_videos([frames])[0]
            if modality == "video"
            else processor.preprocess_images(frames[0])[0]
        )
    llm_conversation = hide_question(conversation) if hidden else conversation
    try:
        encoded = processor.encode_conversation(llm_conversation, visual=modality, truncation="right")
    except ValueError as error:
        raise ExampleError(f"{record.source}: {error}") from error
    if not any(label != -100 for label in encoded["labels"]):
        raise ExampleError(f"{record.source}: no answer token is left within max_length={processor.max_length}")
    return Example(encoded["input_ids"], encoded["labels"], former_text, pixels, modality, record.source)
