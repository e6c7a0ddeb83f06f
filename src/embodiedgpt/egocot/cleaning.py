"""First cleaning (section 3.4): missing and very short narrations, `#unsure` tags, and clips without a
human-object interaction. Every dropped narration keeps its reason; `CleaningReport` counts them."""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from embodiedgpt.egocot.narrations import Narration

# Activities with no object interaction (the paper names watching TV and walking). Edit or pass your own list.
NO_INTERACTION_PHRASES = (
    "watches tv",
    "watches the tv",
    "watches television",
    "walks",
    "walks around",
    "looks around",
    "looks at",
    "stands",
    "sits",
    "talks",
    "talks to",
    "converses",
    "turns around",
    "moves around",
    "nods",
)
MIN_WORDS = 3  # "C walks" is two words: under this count a caption is "very short"

REASONS = ("missing", "very_short", "unsure", "no_interaction")


@dataclass
class CleaningReport:
    total: int = 0
    dropped: Counter[str] = field(default_factory=Counter)

    @property
    def kept(self) -> int:
        return self.total - sum(self.dropped.values())

    def percentages(self) -> dict[str, float]:
        return {reason: 100.0 * self.dropped[reason] / max(1, self.total) for reason in REASONS}


def drop_reason(
    narration: Narration, phrases: Sequence[str] = NO_INTERACTION_PHRASES, min_words: int = MIN_WORDS
) -> str | None:
    """Why this narration is dropped, or None to keep it. Checked in the paper's order."""
    caption = narration.caption
    if not caption:
        return "missing"
    if narration.unsure:
        return "unsure"
    words = caption.split()
    if len(words) < min_words:
        return "very_short"
    action = " ".join(words[1:]).lower()  # after the actor ("C", "X", "the man" ... is one word in Ego4D's style)
    if any(re.fullmatch(rf"{re.escape(p)}\b.*", action) for p in phrases):
        return "no_interaction"
    return None


def clean(
    narrations: Iterable[Narration], phrases: Sequence[str] = NO_INTERACTION_PHRASES, min_words: int = MIN_WORDS
) -> tuple[list[Narration], list[tuple[Narration, str]], CleaningReport]:
    """(kept, dropped with reasons, report)."""
    report = CleaningReport()
    kept, dropped = [], []
    for narration in narrations:
        report.total += 1
        reason = drop_reason(narration, phrases, min_words)
        if reason is None:
            kept.append(narration)
        else:
            report.dropped[reason] += 1
            dropped.append((narration, reason))
    return kept, dropped, report
