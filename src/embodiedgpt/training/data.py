"""The stage's data: records of every source, a held-out validation split, the weighted mixture over the rest,
and batches grouped by modality (a model forward takes images, clips or text alone)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from embodiedgpt.data.examples import Augmentation, Example, ExampleError, encode_example
from embodiedgpt.data.frame_cache import FrameCache
from embodiedgpt.data.mixture import WeightedMixture
from embodiedgpt.data.records import Record
from embodiedgpt.data.sources import DataSource
from embodiedgpt.models.embodiedgpt import VisualGroup
from embodiedgpt.processing.processor import EmbodiedGPTProcessor


def split_records(records: list[Record], fraction: float, seed: int, source: int) -> tuple[list[int], list[int]]:
    """(train, validation) indices: a seeded `fraction` held out, at least one when a source has two records."""
    count = round(fraction * len(records)) if len(records) > 1 else 0
    count = min(max(count, 1 if fraction > 0 and len(records) > 1 else 0), len(records) - 1)
    order = np.random.default_rng([seed, 2, source]).permutation(len(records))
    return sorted(order[count:].tolist()), sorted(order[:count].tolist())


@dataclass
class Batch:
    examples: list[Example]
    skipped: list[ExampleError]  # records left out (only with skip_bad_records)

    @classmethod
    def of(cls, encoded: list[Example | ExampleError]) -> Batch:
        return cls([e for e in encoded if isinstance(e, Example)], [e for e in encoded if isinstance(e, ExampleError)])


class StageData:
    def __init__(
        self,
        sources: Sequence[DataSource],
        records: list[list[Record]],
        processor: EmbodiedGPTProcessor,
        *,
        seed: int,
        val_fraction: float,
        augmentation: Augmentation | None,
        skip_bad_records: bool = False,
        frame_cache_mib: int = 0,
    ) -> None:
        self.sources = list(sources)
        self.processor = processor
        self.seed = seed
        self.augmentation = augmentation
        self.skip_bad_records = skip_bad_records
        self.records = records
        self.frames = FrameCache(frame_cache_mib)
        splits = [split_records(r, val_fraction, seed, i) for i, r in enumerate(self.records)]
        self.train_indices = [train for train, _ in splits]
        self.val_indices = [val for _, val in splits]
        self.mixture = WeightedMixture([len(t) for t in self.train_indices], [s.weight for s in self.sources], seed)

    def _encode(self, source: int, index: int, seed: int, augment: bool) -> Example | ExampleError:
        record = self.records[source][index]
        try:
            return encode_example(
                record, index, self.processor, augmentation=self.augmentation if augment else None, seed=seed,
                former_only=self.sources[source].former_only, cache=self.frames,
            )  # fmt: skip
        except ExampleError as error:
            if not self.skip_bad_records:
                raise
            return error

    def train_examples(self, start: int, stop: int, rank: int, world_size: int) -> Batch:
        """This rank's examples of stream positions start .. stop - 1 (every world_size-th one)."""
        picks = self.mixture.picks(start, stop)
        encoded = []
        for position in range(start + rank, stop, world_size):
            source, slot = picks[position - start]
            encoded.append(
                self._encode(source, self.train_indices[source][slot], self.seed * 1_000_003 + position, True)
            )
        return Batch.of(encoded)

    def val_examples(self, limit: int, rank: int, world_size: int) -> Batch:
        pairs = [(s, i) for s, indices in enumerate(self.val_indices) for i in indices][:limit]
        return Batch.of([self._encode(s, i, 0, False) for s, i in pairs[rank::world_size]])

    def summary(self) -> list[dict[str, object]]:
        return [
            {"source": str(s), "records": len(r), "train": len(t), "val": len(v)}
            for s, r, t, v in zip(self.sources, self.records, self.train_indices, self.val_indices, strict=True)
        ]


def record_texts(records: list[list[Record]]) -> list[str]:
    """Every message of every record, for training a fresh model's tokenizers."""
    return [m.content for source in records for r in source for m in r.conversation]


def collate(examples: Sequence[Example], processor: EmbodiedGPTProcessor) -> dict[str, Any]:
    """Model inputs of one forward, padded on the right; the images and the clips each form a visual group."""
    batch: dict[str, Any] = processor.pad([{"input_ids": e.input_ids, "labels": e.labels} for e in examples], "right")
    groups = []
    for modality in ("image", "video"):
        rows = [i for i, e in enumerate(examples) if e.modality == modality]
        if rows:
            former = processor.encode_former_text([examples[i].former_text for i in rows])
            pixels = torch.stack([examples[i].pixels for i in rows])  # type: ignore[misc]
            ids, mask = former["former_input_ids"], former["former_attention_mask"]
            groups.append(VisualGroup(torch.tensor(rows), pixels, ids, mask))
    batch["visual_groups"] = groups
    return batch


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: [g.to(device) for g in v] if k == "visual_groups" else v.to(device) for k, v in batch.items()}


def count_answer_tokens(examples: Sequence[Example]) -> int:
    return sum(e.num_answer_tokens for e in examples)


def append_skipped(path: Path, error: ExampleError, rank: int) -> None:
    with path.open("a") as handle:
        handle.write(json.dumps({"rank": rank, "error": str(error)}) + "\n")
