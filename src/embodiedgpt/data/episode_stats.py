"""Statistics in LeRobot's layout (its `compute_stats.py`), so that its normalisers read them as they read their
own: for every numeric feature min, max, mean, std, count and the quantiles q01, q10, q50, q90, q99; images per
channel with shape (3, 1, 1), scaled to [0, 1], from a sample of an episode's frames. A dataset's statistics
aggregate its episodes' as LeRobot does: count-weighted mean and pooled variance, min of mins, max of maxes, and
for the quantiles the lowest episode estimate up to q50 and the highest above it (bounds, not global quantiles).

One deviation: an episode's quantiles are exact (`numpy.quantile`), where LeRobot estimates them from a
5000-bin histogram."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
Stats = dict[str, np.ndarray]


def vector_stats(values: np.ndarray) -> Stats:
    """(T, D) values, or (T,) scalars, -> per-dimension statistics of shape (D,) (scalars: (1,))."""
    data = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    stats = {
        "min": data.min(0),
        "max": data.max(0),
        "mean": data.mean(0),
        "std": data.std(0),
        "count": np.array([len(data)]),
    }
    return stats | {key: np.quantile(data, q, axis=0) for key, q in QUANTILES.items()}


def sample_indices(length: int, least: int = 100, most: int = 10_000, power: float = 0.75) -> list[int]:
    """The frames LeRobot samples from an episode of `length` frames for its image statistics."""
    count = max(min(least, length), min(int(length**power), most))
    return np.round(np.linspace(0, length - 1, count)).astype(int).tolist()


def image_stats(frames: np.ndarray) -> Stats:
    """(T, H, W, 3) uint8 frames -> per-channel statistics of shape (3, 1, 1) in [0, 1]; `count` is the number
    of sampled frames. Frames of 300 pixels a side or more are subsampled to about 150 first, as LeRobot does.
    Computed from each channel's 256-bin histogram: exact (the quantiles as numpy's linear interpolation gives
    them), and without sorting a million pixel values per episode."""
    sampled = frames[sample_indices(len(frames))]
    height, width = sampled.shape[1:3]
    if max(height, width) >= 300:
        step = int(max(height, width) / 150)
        sampled = sampled[:, ::step, ::step]
    channels = sampled.reshape(-1, sampled.shape[-1])
    columns = [_histogram_stats(np.bincount(channels[:, c], minlength=256)) for c in range(channels.shape[1])]
    stats = {key: np.array([column[key] for column in columns]).reshape(-1, 1, 1) / 255.0 for key in columns[0]}
    return stats | {"count": np.array([len(sampled)])}


def _histogram_stats(counts: np.ndarray) -> dict[str, float]:
    """min, max, mean, std and the quantiles of integer values 0..255 given by their counts."""
    values = np.arange(len(counts), dtype=np.float64)
    total = counts.sum()
    mean = float((values * counts).sum() / total)
    stats = {
        "min": float(values[counts > 0][0]),
        "max": float(values[counts > 0][-1]),
        "mean": mean,
        "std": float(np.sqrt(((values - mean) ** 2 * counts).sum() / total)),
    }
    cumulative = np.cumsum(counts)
    for key, q in QUANTILES.items():
        position = q * (total - 1)
        low, high = int(np.floor(position)), int(np.ceil(position))
        below, above = np.searchsorted(cumulative, [low + 1, high + 1])  # the values at sorted ranks low, high
        stats[key] = float(below + (position - low) * (above - below))
    return stats


def aggregate(episodes: Sequence[Stats]) -> Stats:
    """One feature's statistics over several episodes (see the module's docstring)."""
    counts = np.stack([e["count"] for e in episodes]).astype(np.float64)
    means = np.stack([e["mean"] for e in episodes])
    while counts.ndim < means.ndim:
        counts = counts[..., None]
    total = counts.sum(0)
    mean = (means * counts).sum(0) / total
    variance = ((np.stack([e["std"] for e in episodes]) ** 2 + (means - mean) ** 2) * counts).sum(0) / total
    stats = {
        "min": np.min(np.stack([e["min"] for e in episodes]), axis=0),
        "max": np.max(np.stack([e["max"] for e in episodes]), axis=0),
        "mean": mean,
        "std": np.sqrt(variance),
        "count": np.array([int(sum(int(e["count"][0]) for e in episodes))]),
    }
    for key, q in QUANTILES.items():
        values = np.stack([e[key] for e in episodes])
        stats[key] = values.min(0) if q <= 0.5 else values.max(0)
    return stats


def to_json(stats: dict[str, Stats]) -> dict[str, dict[str, Any]]:
    return {feature: {key: value.tolist() for key, value in values.items()} for feature, values in stats.items()}


def flatten(stats: dict[str, Stats]) -> dict[str, Any]:
    """`stats/<feature>/<statistic>` columns, as LeRobot keeps each episode's statistics in meta/episodes."""
    return {f"stats/{name}/{key}": value.tolist() for name, values in stats.items() for key, value in values.items()}


def unflatten(row: dict[str, Any]) -> dict[str, Stats]:
    """The statistics held in an episode row's `stats/...` columns."""
    stats: dict[str, Stats] = {}
    for column, value in row.items():
        if column.startswith("stats/") and value is not None:
            feature, _, key = column.removeprefix("stats/").rpartition("/")
            stats.setdefault(feature, {})[key] = np.asarray(value)
    return stats
