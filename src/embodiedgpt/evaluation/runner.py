"""Running models over an evaluation set: one generated answer per item and model, appended to a JSONL file as it
is made, so that a killed evaluation resumes where it stopped."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from embodiedgpt.inference import (
    GenerationOptions,
    batchable,
    generate_batch,
    generate_from_inputs,
    load_visual,
    prepare_inputs,
)
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing.processor import Message


@dataclass
class Job:
    """One question to one visual input: `image` or `video` is a path; `prompt` the human turn."""

    key: str
    prompt: str
    image: Path | None = None
    video: Path | None = None


def model_specs(values: Sequence[str]) -> dict[str, Path]:
    """`--model DIR` or `--model NAME=DIR` -> name -> folder (names default to the folder's name, and differ)."""
    specs: dict[str, Path] = {}
    for value in values:
        name, sep, folder = value.partition("=")
        path = Path(folder if sep else value)
        name = name if sep else path.name
        if name in specs:
            raise ValueError(f"two models are named {name!r}; name them with NAME=DIR")
        specs[name] = path
    return specs


class AnswerStore:
    """key -> answer, kept as JSONL lines appended as they are made; a torn last line (a kill) is dropped."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.answers: dict[str, str] = {}
        if path.is_file():
            lines = path.read_text().splitlines()
            for number, line in enumerate(lines, start=1):
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    if number == len(lines):
                        break
                    raise ValueError(f"{path}:{number} is not JSON; remove the file to start over") from None
                self.answers[str(row["key"])] = str(row["answer"])

    def add(self, key: str, answer: str) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as handle:
            handle.write(json.dumps({"key": key, "answer": answer}, ensure_ascii=False) + "\n")
        self.answers[key] = answer


ANSWER_BATCH = 8  # greedy answers generated together: each equals its one-at-a-time answer (generate_batch)


@torch.no_grad()
def generate_answers(
    model_dir: Path,
    jobs: Sequence[Job],
    store_path: Path,
    options: GenerationOptions,
    *,
    progress: bool = True,
    transform: Callable[[str], str] = str.strip,
    batch_size: int = ANSWER_BATCH,
) -> dict[str, str]:
    """The model's answer to every job (cached ones reused); answers are cleaned by `transform`. Greedy answers
    are generated `batch_size` at a time, jobs whose visual inputs have the same shape together; sampled ones
    one at a time (one random stream per call)."""
    if batch_size < 1:
        raise ValueError(f"batch_size {batch_size}: expected at least 1")
    store = AnswerStore(store_path)
    todo = [job for job in jobs if job.key not in store.answers]
    if todo:
        model = EmbodiedGPTForConditionalGeneration.from_pretrained(model_dir)
        processor = model.processor
        if processor is None:
            raise ValueError(f"{model_dir} has no processor (tokenizers): it cannot answer")
        size = batch_size if batchable(options) is not None else 1
        bar = tqdm(total=len(todo), desc=f"answers ({model_dir.name})", disable=not progress)
        for start in range(0, len(todo), size):
            chunk = todo[start : start + size]
            visuals = [load_visual(processor, image=job.image, video=job.video) for job in chunk]
            groups: dict[tuple[Any, ...], list[int]] = {}
            for i, visual in enumerate(visuals):
                groups.setdefault((visual.modality, tuple(visual.pixels.shape)), []).append(i)
            for members in groups.values():
                prepared = [prepare_inputs(processor, [Message("human", chunk[i].prompt)], visuals[i]) for i in members]
                if len(prepared) == 1:
                    replies = [generate_from_inputs(model, prepared[0], options)]
                else:
                    replies = generate_batch(model, prepared, [options] * len(prepared))
                for i, reply in zip(members, replies, strict=True):
                    store.add(chunk[i].key, transform(reply.text))
            bar.update(len(chunk))
        bar.close()
    return {job.key: store.answers[job.key] for job in jobs}


def per_item(keys: Sequence[str], columns: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of per-item results: {key, column: value ...} for every key."""
    return [{"key": key, **{name: values.get(key) for name, values in columns.items()}} for key in keys]
