"""Inference helpers shared by the CLI, the server, the evaluation and the control loop: read a visual input from
disk, build the chat for a task (caption, VQA, plan, chat) and generate an answer."""

from __future__ import annotations

import copy
import functools
from collections.abc import Callable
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
    logprobs: bool = False  # the log-probability of each reply token under the model
    top_logprobs: int = 0  # and of the most likely tokens at each position (0..20)

    def problems(self) -> list[str]:
        problems = (
            at_least(self, 1, "max_new_tokens") + greater_than(self, 0, "temperature") + at_least(self, 0, "top_k")
        )
        problems += rule(0 <= self.top_logprobs <= 20, f"top_logprobs must be in 0..20, got {self.top_logprobs}")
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
class TokenLogprob:
    """One reply token as OpenAI's `logprobs.content` reports it: its text, log-probability and UTF-8 bytes, with
    the most likely alternatives at its position."""

    token: str
    logprob: float
    top: list[tuple[str, float]]

    def to_openai(self) -> dict[str, Any]:
        def entry(token: str, logprob: float) -> dict[str, Any]:
            return {"token": token, "logprob": logprob, "bytes": list(token.encode("utf-8"))}

        return entry(self.token, self.logprob) | {"top_logprobs": [entry(t, lp) for t, lp in self.top]}


@dataclass
class Reply:
    text: str
    prompt_tokens: int
    completion_tokens: int
    hit_length_limit: bool  # generation stopped at max_new_tokens rather than at an end or stop string
    logprobs: list[TokenLogprob] | None = None  # with GenerationOptions.logprobs: the tokens of `text`


def prepare_inputs(
    processor: EmbodiedGPTProcessor,
    conversation: list[Message],
    visual: Visual | None,
    system: str | None = None,
) -> dict[str, torch.Tensor]:
    """The model inputs of one conversation (tokenised; `system` replaces the processor's system prompt for this
    call only). Kept apart from generation so a server can tokenise without holding the model."""
    if system is not None:
        processor = copy.copy(processor)  # shares the tokenizers; the caller's processor is left as it was
        processor.system_prompt = system
    return processor([conversation], pixel_values=None if visual is None else visual.pixels)


def generate_from_inputs(
    model: EmbodiedGPTForConditionalGeneration,
    inputs: dict[str, torch.Tensor],
    options: GenerationOptions,
    streamer: Any = None,
) -> Reply:
    """The reply to already prepared inputs (`prepare_inputs`), with token counts."""
    processor = model.processor
    assert processor is not None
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
    return _reply(model, inputs, ids, options)


def _reply(
    model: EmbodiedGPTForConditionalGeneration,
    inputs: dict[str, torch.Tensor],
    ids: torch.Tensor,
    options: GenerationOptions,
) -> Reply:
    """The Reply of one request's prompt `inputs` and its new token ids (1, T)."""
    processor = model.processor
    assert processor is not None
    text = cut_at_stop(processor.decode(ids[0]), options.stop)
    eos = processor.tokenizer.eos_token_id
    ended = ids.shape[1] < options.max_new_tokens or (eos is not None and int(ids[0, -1]) == eos)
    logprobs = reply_logprobs(model, inputs, ids, text, options.top_logprobs) if options.logprobs else None
    return Reply(text, int(inputs["input_ids"].shape[1]), int(ids.shape[1]), not ended, logprobs)


def batchable(options: GenerationOptions) -> tuple[str, ...] | None:
    """What requests must share to be generated together (their stop strings), or None when this one must run
    alone: sampling draws from one random stream per call, so only greedy replies are the same in a batch."""
    return None if options.do_sample else tuple(options.stop)


def generate_batch(
    model: EmbodiedGPTForConditionalGeneration,
    prepared: list[dict[str, torch.Tensor]],
    options: list[GenerationOptions],
) -> list[Reply]:
    """Greedy replies to several prepared requests (`prepare_inputs`, one conversation each, the same visual
    shape and stop strings) in shared forward passes: prompts padded into one batch after the system prompt they
    share (which the prompt pass then runs once, for one row), decoded to the longest `max_new_tokens`, and each
    row cut where its own generation would have ended (its end token, a stop string, or its own token limit), so
    every reply equals its `generate_from_inputs`."""
    processor = model.processor
    assert processor is not None
    if len({batchable(o) for o in options}) != 1 or batchable(options[0]) is None:
        raise ValueError("a batch needs greedy requests with the same stop strings")
    if len(prepared) == 1:
        return [generate_from_inputs(model, prepared[0], options[0])]
    device = next(model.parameters()).device
    batch = {k: v.to(device) for k, v in _padded(processor, prepared).items()}
    stops = ("###", *options[0].stop)
    ids = model.generate(
        batch["input_ids"], batch["attention_mask"], batch.get("pixel_values"), batch.get("former_input_ids"),
        batch.get("former_attention_mask"), max_new_tokens=max(o.max_new_tokens for o in options),
        stop_strings=stops,
    )  # fmt: skip
    lengths = _own_lengths(ids, processor.tokenizer.eos_token_id, _stop_criteria(processor.tokenizer, stops))
    return [
        _reply(model, inputs, row[None, : min(length, option.max_new_tokens)], option)
        for row, length, inputs, option in zip(ids, lengths, prepared, options, strict=True)
    ]


def _own_lengths(ids: torch.Tensor, eos: int | None, stop: Any) -> list[int]:
    """Where each row's own generation ended: at its first end token or the token that completed a stop string
    (what transformers checks at every step; the rest of a row is padding)."""
    lengths = [ids.shape[1]] * len(ids)
    for t in range(ids.shape[1]):
        ended = stop(ids[:, : t + 1], None) | ((ids[:, t] == eos) if eos is not None else False)
        for row in map(int, ended.nonzero().flatten()):
            lengths[row] = min(lengths[row], t + 1)
    return lengths


@functools.lru_cache(maxsize=16)
def _stop_criteria(tokenizer: Any, stops: tuple[str, ...]) -> Any:
    """transformers' own stop-string check (building it walks the vocabulary: once per tokenizer and stops)."""
    from transformers import StopStringCriteria

    return StopStringCriteria(tokenizer, list(stops))


def _padded(processor: EmbodiedGPTProcessor, prepared: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """One-conversation inputs as one batch: prompts padded after the text they all begin with (the system prompt:
    left padding where they share none), so that generation computes that text once for the batch (`decode`'s
    shared prefix; the positions count valid tokens only, so each row's are its own), the former's text on the
    right (its mask says where), visual inputs stacked."""
    keys = {frozenset(p) for p in prepared}
    shapes = {tuple(p["pixel_values"].shape) for p in prepared if "pixel_values" in p}
    if len(keys) != 1 or len(shapes) > 1:
        raise ValueError("a batch needs requests with the same inputs: all with a visual of one shape, or none")

    def pad(key: str, fill: int, at: int | None) -> torch.Tensor:
        """Rows padded to one width at column `at` (None: on the right)."""
        width = max(p[key].shape[1] for p in prepared)
        rows = [p[key] for p in prepared]
        return torch.cat(
            [torch.cat([r[:, :at], r.new_full((1, width - r.shape[1]), fill), r[:, at:]], dim=1) for r in rows]
            if at is not None
            else [torch.nn.functional.pad(r, (0, width - r.shape[1]), value=fill) for r in rows]
        )

    shared = _common_text(processor, [p["input_ids"] for p in prepared], [p["attention_mask"] for p in prepared])
    batch = {"input_ids": pad("input_ids", processor.tokenizer.pad_token_id, shared),
             "attention_mask": pad("attention_mask", 0, shared)}  # fmt: skip
    if "pixel_values" in prepared[0]:
        batch["pixel_values"] = torch.cat([p["pixel_values"] for p in prepared])
    if "former_input_ids" in prepared[0]:
        batch["former_input_ids"] = pad("former_input_ids", processor.former_tokenizer.pad_token_id, None)
        batch["former_attention_mask"] = pad("former_attention_mask", 0, None)
    return batch


def _common_text(processor: EmbodiedGPTProcessor, ids: list[torch.Tensor], masks: list[torch.Tensor]) -> int:
    """How many leading tokens every prompt (1, S) has in common, valid and before any visual placeholder; each
    row keeps at least its last token as its own (the logits of the first new token come from there)."""
    width = max(min(r.shape[1] for r in ids) - 1, 0)
    first = ids[0][0, :width]
    same = torch.stack([(r[0, :width] == first) & m[0, :width].bool() for r, m in zip(ids, masks, strict=True)])
    same = same.all(0) & (first != processor.image_token_id) & (first != processor.video_token_id)
    breaks = (~same).nonzero()
    return int(breaks[0]) if len(breaks) else width


@torch.no_grad()
def reply_logprobs(
    model: EmbodiedGPTForConditionalGeneration,
    inputs: dict[str, torch.Tensor],
    new_ids: torch.Tensor,
    text: str,
    top: int,
) -> list[TokenLogprob]:
    """The log-probabilities (log-softmax of the model's own logits, before any temperature or top-p) of the
    generated tokens that make up `text`, from one teacher-forced pass over prompt + reply."""
    processor = model.processor
    assert processor is not None
    prompt = inputs["input_ids"].shape[1]
    ids = torch.cat([inputs["input_ids"], new_ids], dim=1)
    mask = torch.cat([inputs["attention_mask"], torch.ones_like(new_ids)], dim=1)
    logits = model(
        ids, mask, inputs.get("pixel_values"), None, inputs.get("former_input_ids"), inputs.get("former_attention_mask")
    ).logits
    scores = torch.log_softmax(logits[0, prompt - 1 : ids.shape[1] - 1].float(), dim=-1)
    tokens: list[TokenLogprob] = []
    generated = new_ids[0].tolist()
    for position, token_id in enumerate(generated):
        if len(processor.decode(generated[:position])) >= len(text):
            break  # the rest is the stop string or the end token, which the reply does not contain
        best = scores[position].topk(top) if top else None
        alternatives = [] if best is None else zip(best.indices.tolist(), best.values.tolist(), strict=True)
        piece = _piece_after(processor, generated[:position])
        tokens.append(
            TokenLogprob(piece(token_id), float(scores[position, token_id]), [(piece(i), v) for i, v in alternatives])
        )
    return tokens


def _piece_after(processor: EmbodiedGPTProcessor, prefix: list[int]) -> Callable[[int], str]:
    """A token's text where it stands: what it adds to the decoded `prefix` (with its leading space, as OpenAI
    reports tokens), so the tokens of a reply join into its text."""
    decode = processor.tokenizer.decode
    before = decode(prefix, skip_special_tokens=True)
    return lambda token_id: str(decode([*prefix, token_id], skip_special_tokens=True))[len(before) :]


def generate_reply(
    model: EmbodiedGPTForConditionalGeneration,
    conversation: list[Message],
    visual: Visual | None,
    options: GenerationOptions,
    streamer: Any = None,
) -> Reply:
    """The assistant's next reply to `conversation` (which ends with a human message), with token counts;
    `streamer` (a transformers streamer) receives the tokens as they are made."""
    if model.processor is None:
        raise ValueError("the model folder has no processor (tokenizers); it cannot read text")
    return generate_from_inputs(model, prepare_inputs(model.processor, conversation, visual), options, streamer)


def respond(
    model: EmbodiedGPTForConditionalGeneration,
    conversation: list[Message],
    visual: Visual | None,
    options: GenerationOptions,
) -> str:
    """The assistant's next reply to `conversation` (which ends with a human message)."""
    return generate_reply(model, conversation, visual, options).text
