"""Decoded frames kept in memory between epochs: a dataset that is read again and again (the demo's, a fine-tuning
set, COCO's five captions of one image) decodes each image or clip once.

Entries are keyed by the file (an image, a tar member, a clip and its frame count), so records that share an image
share its decode. Once the budget is spent, files not yet kept are decoded at every read, as without a cache:
nothing is evicted, since a training run reads its data in cycles, and a least-recently-used cache smaller than
the cycle would evict every entry just before its next use. A kept tensor is shared by every later read, so the
example pipeline only ever reads it (the crop and the conversion to floats make new tensors)."""

from __future__ import annotations

import threading
from collections.abc import Hashable

import torch

from embodiedgpt.data.records import Record

MIB = 1 << 20


class FrameCache:
    def __init__(self, budget_mib: int) -> None:
        if budget_mib < 0:
            raise ValueError(f"frame cache budget {budget_mib} MiB: expected 0 (off) or more")
        self.budget_bytes = budget_mib * MIB
        self.used_bytes = 0
        self._frames: dict[Hashable, tuple[torch.Tensor, str]] = {}  # the frames and their modality
        self._lock = threading.Lock()  # the data thread fills it; validation reads it from the main thread

    @staticmethod
    def key(record: Record, num_frames: int) -> Hashable | None:
        """What the decoded frames depend on: the file, and for a clip the number of keyframes taken."""
        if record.video is not None:
            return ("video", record.video, num_frames)
        return ("image", record.image) if record.image is not None else None

    def get(self, key: Hashable) -> tuple[torch.Tensor, str] | None:
        with self._lock:
            return self._frames.get(key)

    def offer(self, key: Hashable, loaded: tuple[torch.Tensor, str]) -> None:
        """Keeps `loaded` (frames, modality) if the budget still has room for the frames."""
        size = loaded[0].numel() * loaded[0].element_size()
        with self._lock:
            if key not in self._frames and self.used_bytes + size <= self.budget_bytes:
                self._frames[key] = loaded
                self.used_bytes += size

    def __len__(self) -> int:
        return len(self._frames)
