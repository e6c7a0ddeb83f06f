"""Clip pairing (EgoVLP, equation 1 of section 3.4): narration i at t_i gets [t_i - b_i / 2a, t_i + b_i / 2a].

b_i is the mean gap between consecutive narrations of i's video (and pass); a is the mean of all b over the
dataset (computed here, or set: the paper's value is 4.9 s). A video with one narration has no gap: it gets b = a.
Windows are clipped to [0, duration] when the duration is known.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from embodiedgpt.egocot.narrations import Narration

PAPER_ALPHA = 4.9


@dataclass(frozen=True)
class Clip:
    narration: Narration
    start: float
    end: float


def mean_gaps(narrations: Sequence[Narration]) -> dict[tuple[str, str], float]:
    """b per (video, pass): the mean of consecutive timestamp differences; videos with one narration left out."""
    times: dict[tuple[str, str], list[float]] = defaultdict(list)
    for n in narrations:
        times[(n.video_uid, n.source)].append(n.timestamp)
    return {key: float(np.diff(sorted(ts)).mean()) for key, ts in times.items() if len(ts) > 1}


def pair_clips(
    narrations: Sequence[Narration],
    alpha: float | None = None,
    durations: Mapping[str, float] | None = None,
    gaps_from: Sequence[Narration] | None = None,
) -> tuple[list[Clip], float]:
    """Clips for `narrations` and the a used. Gaps are measured on `gaps_from` (default: the same narrations; pass
    the uncleaned list to measure the pace of the video as narrated)."""
    gaps = mean_gaps(gaps_from if gaps_from is not None else narrations)
    if alpha is None:
        if not gaps:
            raise ValueError("alpha cannot be computed: no video has two narrations; pass alpha (paper: 4.9 s)")
        alpha = float(np.mean(list(gaps.values())))
    if alpha <= 0:
        raise ValueError(f"alpha {alpha}: expected a positive number of seconds")
    clips = []
    for n in narrations:
        beta = gaps.get((n.video_uid, n.source), alpha)
        half = beta / (2 * alpha)
        duration = (durations or {}).get(n.video_uid, n.video_duration)
        start, end = max(0.0, n.timestamp - half), n.timestamp + half
        if duration is not None:
            end = min(end, duration)
            start = min(start, end)
        clips.append(Clip(n, start, end))
    return clips, alpha
