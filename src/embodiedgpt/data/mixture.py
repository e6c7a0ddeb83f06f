"""A weighted mixture of datasets as a deterministic stream of picks, addressable by position.

Position p of the stream draws its source with probability weight / sum(weights); within a source the examples come
in a fresh seeded permutation per pass, so a source is exhausted evenly before any example repeats. Everything is a
function of (seed, position): a resumed run restarts at its position and sees the same examples, and rank r of W
takes the positions p with p % W == r, so W ranks together see exactly the batch one process would.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

CHUNK = 4096  # positions whose sources are drawn together


class WeightedMixture:
    def __init__(self, sizes: Sequence[int], weights: Sequence[float], seed: int) -> None:
        if not sizes or len(sizes) != len(weights):
            raise ValueError(f"{len(sizes)} dataset sizes for {len(weights)} weights: give one weight per dataset")
        if any(size < 1 for size in sizes):
            raise ValueError(f"every dataset needs at least one example, got sizes {list(sizes)}")
        if any(not w > 0 for w in weights):
            raise ValueError(f"weights must be > 0, got {list(weights)}")
        self.sizes = list(sizes)
        self.probabilities = np.asarray(weights, dtype=np.float64) / float(np.sum(weights))
        self.seed = seed
        self._counts: list[np.ndarray] = []  # per chunk: picks of each source in all chunks before it
        self._chunk = lru_cache(maxsize=8)(self._draw_chunk)
        self._permutation = lru_cache(maxsize=64)(self._draw_permutation)

    def _draw_chunk(self, chunk: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 0, chunk])
        return rng.choice(len(self.sizes), size=CHUNK, p=self.probabilities)

    def _draw_permutation(self, source: int, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, 1, source, epoch]).permutation(self.sizes[source])

    def _counts_before(self, chunk: int) -> np.ndarray:
        while len(self._counts) <= chunk:
            done = len(self._counts)
            previous = self._counts[-1] if done else np.zeros(len(self.sizes), dtype=np.int64)
            before = previous + np.bincount(self._chunk(done - 1), minlength=len(self.sizes)) if done else previous
            self._counts.append(before)
        return self._counts[chunk]

    def picks(self, start: int, stop: int) -> list[tuple[int, int]]:
        """(source, example index) for stream positions start .. stop - 1."""
        if not 0 <= start <= stop:
            raise ValueError(f"positions {start}..{stop}: expected 0 <= start <= stop")
        out: list[tuple[int, int]] = []
        position = start
        while position < stop:
            chunk, offset = divmod(position, CHUNK)
            sources = self._chunk(chunk)
            seen = self._counts_before(chunk) + np.bincount(sources[:offset], minlength=len(self.sizes))
            for source in sources[offset : offset + min(stop - position, CHUNK - offset)]:
                epoch, within = divmod(int(seen[source]), self.sizes[source])
                out.append((int(source), int(self._permutation(int(source), epoch)[within])))
                seen[source] += 1
                position += 1
        return out
