"""The processor: pixels for the vision encoder, token ids for the LLM and for the Embodied-former.

Text follows a Human/Assistant chat template (the separators of the paper's release, "###", "Human:",
"Assistant:"). A visual placeholder `<image>` or `<video>` in a human turn is expanded into `num_query_tokens`
copies of its token (one per visual prompt of the model: its queries, plus any multi-level CLS prompts), where the
model scatters the projected prompts z'. Labels are -100 everywhere but on the assistant's answers (and the
end-of-sequence token after each), so only answers are learnt.
"""

from __future__ import annotations

import inspect
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from transformers import PreTrainedTokenizerBase

from embodiedgpt.configs import HUB_OPTIONS, EmbodiedGPTConfig
from embodiedgpt.fileio import read_json
from embodiedgpt.processing.chat_template import chat_template
from embodiedgpt.processing.tokenizers import IMAGE, VIDEO, ensure_pad_token, ensure_visual_tokens, load_tokenizer
from embodiedgpt.processing.video import keyframe_indices

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_CLIP_MEAN, _CLIP_STD = (torch.tensor(values).view(1, 3, 1, 1) for values in (CLIP_MEAN, CLIP_STD))
SYSTEM_PROMPT = (
    "A conversation between a human and an embodied assistant that sees what the robot sees. "
    "The assistant describes scenes, answers questions and plans tasks step by step."
)
STOP_STRINGS = ("###", "Human:", "Assistant:")
PLACEHOLDER = re.compile(f"({re.escape(IMAGE)}|{re.escape(VIDEO)})")
PROCESSOR_CONFIG = "processor_config.json"
PIECES_REMEMBERED = 4096  # distinct text pieces whose ids a processor keeps (the system prompt, turn markers, prompts)

ImageLike = Image.Image | np.ndarray | torch.Tensor
Truncation = Literal["error", "right"]


def first_stop(text: str, stops: Sequence[str]) -> int | None:
    """Where the first of the (non-empty) `stops` begins in `text`, or None."""
    found = [i for i in (text.find(s) for s in stops if s) if i >= 0]
    return min(found) if found else None


def cut_at_stop(text: str, stops: Sequence[str]) -> str:
    """`text` up to the first of the `stops` (not included)."""
    cut = first_stop(text, stops)
    return (text if cut is None else text[:cut]).rstrip()


@dataclass
class Message:
    role: Literal["human", "assistant"]
    content: str


def _as_messages(conversation: Sequence[Message | dict[str, str]]) -> list[Message]:
    messages = []
    for i, m in enumerate(conversation):
        message = m if isinstance(m, Message) else Message(m.get("role", ""), m.get("content", ""))  # type: ignore[arg-type]
        if message.role not in ("human", "assistant"):
            raise ValueError(f"message {i} has role {message.role!r}; expected 'human' or 'assistant'")
        if not isinstance(message.content, str) or not message.content.strip():
            raise ValueError(f"message {i} ({message.role}) is empty")
        messages.append(message)
    if not messages or messages[0].role != "human":
        raise ValueError("a conversation must start with a human message")
    return messages


def instruction(conversation: Sequence[Message]) -> str:
    """What the Embodied-former reads with the pixels: the first human turn (the one the visual belongs to),
    without its placeholder. Training and inference take the same turn, so that later chat turns see the same
    visual prompts."""
    return PLACEHOLDER.sub("", next(m.content for m in conversation if m.role == "human")).strip()


class EmbodiedGPTProcessor:
    def __init__(
        self,
        tokenizer: PreTrainedTokenizerBase,
        former_tokenizer: PreTrainedTokenizerBase,
        *,
        image_size: int = 224,
        num_query_tokens: int = 32,
        num_frames: int = 8,
        max_length: int = 256,
        former_max_length: int = 128,
        system_prompt: str = SYSTEM_PROMPT,
    ) -> None:
        ensure_visual_tokens(tokenizer)
        ensure_pad_token(former_tokenizer)
        self.tokenizer = tokenizer
        self.former_tokenizer = former_tokenizer
        self.image_size = image_size
        self.num_query_tokens = num_query_tokens
        self.num_frames = num_frames
        self.max_length = max_length
        self.former_max_length = former_max_length
        self.system_prompt = system_prompt
        self._piece_ids: dict[str, tuple[int, ...]] = {}  # text -> its ids by `_pieces_of`
        self._pieces_of = tokenizer
        # tokenizer.apply_chat_template writes exactly `prompt_text` (saved with the tokenizer)
        self.tokenizer.chat_template = chat_template(system_prompt)

    @classmethod
    def for_config(
        cls, config: EmbodiedGPTConfig, tokenizer: PreTrainedTokenizerBase, former_tokenizer: PreTrainedTokenizerBase
    ) -> EmbodiedGPTProcessor:
        processor = cls(
            tokenizer,
            former_tokenizer,
            image_size=config.vision.image_size,
            num_query_tokens=config.num_visual_prompts,
            num_frames=config.vision.num_frames,
            max_length=config.max_length,
            former_max_length=config.former.max_text_length,
        )
        processor.check_compatible(config)
        return processor

    @property
    def image_token_id(self) -> int:
        return self._token_id(IMAGE)

    @property
    def video_token_id(self) -> int:
        return self._token_id(VIDEO)

    def _token_id(self, token: str) -> int:
        value = self.tokenizer.convert_tokens_to_ids(token)
        assert isinstance(value, int)
        return value

    def check_compatible(self, config: EmbodiedGPTConfig) -> None:
        """Raise if the tokenizers or sizes do not fit the model config."""
        problems = []
        if len(self.tokenizer) > config.language.vocab_size:
            problems.append(f"tokenizer has {len(self.tokenizer)} tokens > language.vocab_size")
        if len(self.former_tokenizer) > config.former.vocab_size:
            problems.append(f"former tokenizer has {len(self.former_tokenizer)} tokens > former.vocab_size")
        if (self.image_token_id, self.video_token_id) != (config.image_token_id, config.video_token_id):
            problems.append(
                f"placeholder ids {self.image_token_id}/{self.video_token_id} differ from the config's "
                f"image_token_id/video_token_id {config.image_token_id}/{config.video_token_id}"
            )
        if self.image_size != config.vision.image_size:
            problems.append(f"image_size {self.image_size} != vision.image_size {config.vision.image_size}")
        if self.num_query_tokens != config.num_visual_prompts:
            problems.append(
                f"num_query_tokens {self.num_query_tokens} != the model's {config.num_visual_prompts} visual prompts "
                "(former.num_query_tokens + len(vision.cls_layers))"
            )
        if problems:
            raise ValueError("processor does not fit the model: " + "; ".join(problems))

    # --- pixels --------------------------------------------------------------------------------------------------
    def _to_tensor(self, image: ImageLike, where: str) -> torch.Tensor:
        if isinstance(image, Image.Image):
            image = np.asarray(image.convert("RGB"))
        if isinstance(image, np.ndarray):
            if image.ndim != 3 or image.shape[-1] != 3:
                raise ValueError(f"{where}: array has shape {image.shape}; expected (H, W, 3)")
            image = torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1)  # PIL arrays are read-only
        if not isinstance(image, torch.Tensor) or image.dim() != 3 or image.shape[0] != 3:
            shape = tuple(image.shape) if hasattr(image, "shape") else type(image).__name__
            raise ValueError(f"{where}: got {shape}; expected a PIL image, (H, W, 3) array or (3, H, W) tensor")
        pixels = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        return pixels

    def _normalise(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) in [0, 1] -> resized to the model's size and CLIP-normalised."""
        size = (self.image_size, self.image_size)
        if pixels.shape[-2:] != size:
            pixels = F.interpolate(pixels, size=size, mode="bicubic", antialias=True, align_corners=False)
        return pixels.clamp(0.0, 1.0).sub_(_CLIP_MEAN).div_(_CLIP_STD)

    def preprocess_images(self, images: ImageLike | Sequence[ImageLike]) -> torch.Tensor:
        """Images -> (B, 3, S, S)."""
        items: list[ImageLike] = list(images) if isinstance(images, list | tuple) else [images]  # type: ignore[list-item]
        return torch.cat([self._normalise(self._to_tensor(x, f"image {i}")[None]) for i, x in enumerate(items)])

    def preprocess_videos(self, videos: Any) -> torch.Tensor:
        """Clips (each (T, H, W, 3) uint8, (T, 3, H, W) tensor or a list of frames) -> (B, num_frames, 3, S, S);
        clips of another length are resampled to `num_frames` keyframes."""
        clips = videos if isinstance(videos, list | tuple) else [videos]
        batch = []
        for c, clip in enumerate(clips):
            if len(clip) == 0:
                raise ValueError(f"video {c} has no frames")
            # the keyframes first: only they are converted (a long clip of large frames never becomes floats whole)
            picked = keyframe_indices(len(clip), self.num_frames)
            frames = [self._to_tensor(clip[t], f"video {c} frame {t}") for t in picked]
            batch.append(self._normalise(torch.stack(frames)))
        return torch.stack(batch)

    # --- text ----------------------------------------------------------------------------------------------------
    def chat_segments(
        self, conversation: Sequence[Message | dict[str, str]], *, add_generation_prompt: bool
    ) -> list[tuple[str, bool]]:
        """The conversation as (text, is_answer) pieces of the chat template."""
        messages = _as_messages(conversation)
        segments: list[tuple[str, bool]] = [(self.system_prompt + "\n", False)]
        for message in messages:
            if message.role == "human":
                segments.append((f"### Human: {message.content.strip()}\n### Assistant:", False))
            else:
                segments.append((" " + message.content.strip(), True))
                segments.append(("\n", False))
        if add_generation_prompt and messages[-1].role == "assistant":
            raise ValueError("add_generation_prompt needs the conversation to end with a human message")
        if not add_generation_prompt and messages[-1].role == "human":
            segments.pop()  # the trailing "### Assistant:" belongs to a generation prompt only
            segments.append((f"### Human: {messages[-1].content.strip()}\n", False))
        return segments

    def _tokens(self, text: str) -> list[int]:
        ids: list[int] = []
        for piece in PLACEHOLDER.split(text):
            if piece in (IMAGE, VIDEO):
                ids.extend([self._token_id(piece)] * self.num_query_tokens)
            elif piece:
                ids.extend(self._ids_of(piece))
        return ids

    def _ids_of(self, piece: str) -> tuple[int, ...]:
        """The tokenizer's ids of a text piece, remembered: every training example repeats the system prompt, the
        turn markers and one of a few prompts, and a call of the tokenizer costs more than the rest of a piece's
        encoding (the first PIECES_REMEMBERED distinct pieces are kept, forgotten when `tokenizer` is replaced)."""
        if self._pieces_of is not self.tokenizer:
            self._piece_ids, self._pieces_of = {}, self.tokenizer
        ids = self._piece_ids.get(piece)
        if ids is None:
            ids = tuple(self.tokenizer(piece, add_special_tokens=False)["input_ids"])
            if len(self._piece_ids) < PIECES_REMEMBERED:
                self._piece_ids[piece] = ids
        return ids

    def encode_conversation(
        self,
        conversation: Sequence[Message | dict[str, str]],
        *,
        visual: Literal["image", "video"] | None = None,
        add_generation_prompt: bool = False,
        truncation: Truncation = "error",
    ) -> dict[str, list[int]]:
        """One conversation -> input_ids and labels (answer-only). With `visual`, the first human turn carries the
        placeholder (added at its start when the text has none)."""
        messages = self._with_placeholder(_as_messages(conversation), visual)
        ids = [self.tokenizer.bos_token_id] if self.tokenizer.bos_token_id is not None else []
        labels = [-100] * len(ids)
        for piece, is_answer in self.chat_segments(messages, add_generation_prompt=add_generation_prompt):
            tokens = self._tokens(piece)
            if is_answer:
                tokens = [*tokens, self.tokenizer.eos_token_id]
            ids.extend(tokens)
            labels.extend(tokens if is_answer else [-100] * len(tokens))
        return self._truncate({"input_ids": ids, "labels": labels}, truncation)

    def _with_placeholder(self, messages: list[Message], visual: Literal["image", "video"] | None) -> list[Message]:
        """The first human turn carries the visual's placeholder (added at its start when no turn has one)."""
        count = len(PLACEHOLDER.findall("".join(m.content for m in messages)))
        if visual is not None and count == 0:
            token = IMAGE if visual == "image" else VIDEO
            messages = [Message("human", f"{token}\n{messages[0].content}"), *messages[1:]]
            count = 1
        expected = 0 if visual is None else 1
        if count != expected:
            raise ValueError(
                f"conversation has {count} <image>/<video> placeholders but {expected} visual input(s) were given"
            )
        return messages

    def prompt_text(
        self,
        conversation: Sequence[Message | dict[str, str]],
        *,
        visual: Literal["image", "video"] | None = None,
        add_generation_prompt: bool = False,
    ) -> str:
        """The text that `encode_conversation` tokenises (each placeholder before its expansion to the visual
        prompts, the begin and end tokens as text); `tokenizer.apply_chat_template` gives the same."""
        messages = self._with_placeholder(_as_messages(conversation), visual)
        bos, eos = self.tokenizer.bos_token or "", self.tokenizer.eos_token or ""
        pieces = self.chat_segments(messages, add_generation_prompt=add_generation_prompt)
        return bos + "".join(piece + (eos if is_answer else "") for piece, is_answer in pieces)

    def _truncate(self, encoded: dict[str, list[int]], truncation: Truncation) -> dict[str, list[int]]:
        length = len(encoded["input_ids"])
        if length <= self.max_length:
            return encoded
        if truncation == "error":
            raise ValueError(
                f"sequence has {length} tokens, more than max_length={self.max_length}; shorten the text, raise "
                "max_length or pass truncation='right'"
            )
        placeholders = {self.image_token_id, self.video_token_id}
        if any(t in placeholders for t in encoded["input_ids"][self.max_length :]):
            raise ValueError(f"truncating to max_length={self.max_length} would cut the visual placeholder tokens")
        return {key: value[: self.max_length] for key, value in encoded.items()}

    def pad(self, encoded: Sequence[dict[str, list[int]]], padding_side: Literal["left", "right"] = "right") -> dict:
        """Lists of ids (and labels) -> padded tensors with an attention mask."""
        width = max(len(e["input_ids"]) for e in encoded)
        pad_id = self.tokenizer.pad_token_id
        out: dict[str, list[list[int]]] = {"input_ids": [], "attention_mask": [], "labels": []}
        for e in encoded:
            gap = width - len(e["input_ids"])
            rows = {
                "input_ids": (e["input_ids"], pad_id),
                "attention_mask": ([1] * len(e["input_ids"]), 0),
                "labels": (e.get("labels", [-100] * len(e["input_ids"])), -100),
            }
            for key, (values, fill) in rows.items():
                out[key].append([fill] * gap + values if padding_side == "left" else values + [fill] * gap)
        return {key: torch.tensor(value, dtype=torch.long) for key, value in out.items()}

    def encode_former_text(self, texts: Sequence[str]) -> dict[str, torch.Tensor]:
        """Text for the Embodied-former (an instruction or a plan) -> ids and mask."""
        encoded = self.former_tokenizer(
            list(texts), padding=True, truncation=True, max_length=self.former_max_length, return_tensors="pt"
        )
        return {"former_input_ids": encoded["input_ids"], "former_attention_mask": encoded["attention_mask"]}

    def __call__(
        self,
        conversations: Sequence[Sequence[Message | dict[str, str]]] | Sequence[str] | str,
        *,
        images: Any = None,
        videos: Any = None,
        pixel_values: torch.Tensor | None = None,
        add_generation_prompt: bool = True,
        truncation: Truncation = "error",
        former_text: Sequence[str] | None = None,
    ) -> dict[str, torch.Tensor]:
        """A batch of prompts (plain strings = one human turn) or conversations, with at most one image or video
        each (raw `images` / `videos`, or already processed `pixel_values`), -> model inputs. Left padding for
        generation, right padding for training."""
        if sum(x is not None for x in (images, videos, pixel_values)) > 1:
            raise ValueError("give one of images, videos or pixel_values")
        batch = [conversations] if isinstance(conversations, str) else list(conversations)
        convs = [[Message("human", c)] if isinstance(c, str) else _as_messages(c) for c in batch]  # type: ignore[arg-type]
        inputs: dict[str, torch.Tensor] = {}
        visual: Literal["image", "video"] | None = None
        if images is not None:
            inputs["pixel_values"], visual = self.preprocess_images(images), "image"
        elif videos is not None:
            inputs["pixel_values"], visual = self.preprocess_videos(videos), "video"
        elif pixel_values is not None:
            if pixel_values.dim() not in (4, 5):
                raise ValueError(f"pixel_values has shape {tuple(pixel_values.shape)}; expected 4-D or 5-D")
            inputs["pixel_values"], visual = pixel_values, "image" if pixel_values.dim() == 4 else "video"
        if visual is not None and inputs["pixel_values"].shape[0] != len(convs):
            raise ValueError(f"{inputs['pixel_values'].shape[0]} {visual}s for {len(convs)} prompts")
        encoded = [
            self.encode_conversation(
                c, visual=visual, add_generation_prompt=add_generation_prompt, truncation=truncation
            )
            for c in convs
        ]
        inputs.update(self.pad(encoded, "left" if add_generation_prompt else "right"))
        if add_generation_prompt:
            del inputs["labels"]  # nothing to learn in a generation prompt
        if former_text is None:
            former_text = [instruction(c) for c in convs]
        if any(former_text):
            inputs.update(self.encode_former_text(former_text))
        return inputs

    def decode(self, ids: torch.Tensor | Sequence[int]) -> str:
        """Generated ids -> text, cut at the first stop string."""
        text = self.tokenizer.decode(list(ids), skip_special_tokens=True)
        assert isinstance(text, str)
        return cut_at_stop(text, STOP_STRINGS).strip()

    # --- persistence ---------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.tokenizer.save_pretrained(directory / "tokenizer")
        self.former_tokenizer.save_pretrained(directory / "former_tokenizer")
        settings = {
            "image_size": self.image_size,
            "num_query_tokens": self.num_query_tokens,
            "num_frames": self.num_frames,
            "max_length": self.max_length,
            "former_max_length": self.former_max_length,
            "system_prompt": self.system_prompt,
        }
        (directory / PROCESSOR_CONFIG).write_text(json.dumps(settings, indent=2) + "\n")

    @classmethod
    def from_pretrained(cls, directory: str | Path, **hub_options: Any) -> EmbodiedGPTProcessor:
        """A saved processor (a model folder holds one); transformers' `AutoProcessor` passes hub options, which
        are accepted and unused: nothing is fetched."""
        unused = sorted(set(hub_options) - HUB_OPTIONS)
        if unused:
            raise TypeError(f"from_pretrained got unexpected options {unused}")
        directory = Path(directory)
        settings_path = directory / PROCESSOR_CONFIG
        if not settings_path.is_file():
            raise FileNotFoundError(f"no {PROCESSOR_CONFIG} in {directory}: not a saved processor")
        settings = read_json(settings_path, PROCESSOR_CONFIG)
        known = set(inspect.signature(cls.__init__).parameters) - {"self", "tokenizer", "former_tokenizer"}
        if not isinstance(settings, dict) or set(settings) - known:
            unknown = sorted(set(settings) - known) if isinstance(settings, dict) else type(settings).__name__
            raise ValueError(f"{settings_path}: unexpected {unknown}; the processor settings are {sorted(known)}")
        return cls(load_tokenizer(directory / "tokenizer"), load_tokenizer(directory / "former_tokenizer"), **settings)
