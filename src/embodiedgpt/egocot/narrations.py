"""Ingest: timestamped narrations from Ego4D's `narration.json` or EgoVLP's `egoclip.csv`, captions normalised.

Ego4D: `{video_uid: {"narration_pass_1": {"narrations": [{"timestamp_sec", "narration_text": "#C C opens a
drawer", ...}]}, "narration_pass_2": {...}}}`. EgoClip: one row per narration with `video_uid`, `video_dur`,
`narration_source`, `narration_ind`, `narration_time`, `clip_text` (tab- or comma-separated).
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

PASSES = ("narration_pass_1", "narration_pass_2")
_TAG = re.compile(r"#\s*(?:c|o|summary)\b", re.IGNORECASE)
_UNSURE = re.compile(r"#\s*unsure\b", re.IGNORECASE)


class NarrationFormatError(ValueError):
    """A narration file that is not in the Ego4D or EgoClip layout; the message names the file and the place."""


MAX_TIMESTAMP = 360_000.0  # seconds (100 hours): no egocentric video runs longer


@dataclass(frozen=True)
class Narration:
    video_uid: str
    index: int  # position within its video and pass, in time order
    timestamp: float  # seconds
    raw_text: str
    source: str = PASSES[0]
    video_duration: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.timestamp) and 0 <= self.timestamp <= MAX_TIMESTAMP):
            raise NarrationFormatError(
                f"timestamp {self.timestamp!r} s: expected a finite time in 0..{MAX_TIMESTAMP} s"
            )

    @property
    def key(self) -> str:
        """Stable id of this narration across runs (resume and caches key on it)."""
        return f"{self.video_uid}:{self.source}:{self.index}"

    @property
    def unsure(self) -> bool:
        return bool(_UNSURE.search(self.raw_text))

    @property
    def caption(self) -> str:
        return normalise_caption(self.raw_text)


def normalise_caption(text: str) -> str:
    """ "#C C opens a drawer " -> "C opens a drawer": tags dropped, spaces collapsed, no trailing full stop."""
    text = _UNSURE.sub(" ", _TAG.sub(" ", text))
    return " ".join(text.split()).strip(" .")


def load_narrations(path: str | Path) -> list[Narration]:
    """Every narration of an Ego4D `narration.json` or an EgoClip `.csv`/`.tsv`, sorted by video, pass and time."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"narration file not found: {path}")
    return _load_ego4d(path) if path.suffix == ".json" else _load_egoclip(path)


def _load_ego4d(path: Path) -> list[Narration]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise NarrationFormatError(f"{path}: not JSON ({error})") from error
    if not isinstance(data, dict):
        raise NarrationFormatError(f"{path}: expected an object of video_uid -> narration passes")
    out: list[Narration] = []
    for video_uid, passes in data.items():
        if not isinstance(passes, dict):
            raise NarrationFormatError(f"{path}: video {video_uid!r} is not an object of narration passes")
        for source in PASSES:
            items = (passes.get(source) or {}).get("narrations", [])
            try:
                ordered = sorted(items, key=lambda n: float(n["timestamp_sec"]))
                out += [
                    Narration(video_uid, i, float(n["timestamp_sec"]), str(n.get("narration_text") or ""), source)
                    for i, n in enumerate(ordered)
                ]
            except (KeyError, TypeError, ValueError) as error:
                raise NarrationFormatError(
                    f"{path}: video {video_uid!r} {source}: bad narration ({error!r})"
                ) from error
    return out


def _load_egoclip(path: Path) -> list[Narration]:
    required = {"video_uid", "narration_time", "clip_text"}
    with path.open(newline="") as handle:
        sample = handle.read(4096)
        handle.seek(0)
        try:
            dialect = csv.Sniffer().sniff(sample, delimiters="\t,")
        except csv.Error as error:  # an empty file, or one without a tab or comma
            raise NarrationFormatError(
                f"{path}: not an EgoClip table with columns {sorted(required)} ({error})"
            ) from None
        rows = list(csv.DictReader(handle, dialect=dialect))
    if not rows or not required <= set(rows[0]):
        raise NarrationFormatError(f"{path}: expected EgoClip columns {sorted(required)}")
    for line, row in enumerate(rows, start=2):
        if None in row or any(row.get(name) is None for name in required):  # too many or too few fields
            raise NarrationFormatError(f"{path}:{line}: the row's fields do not match the header's columns")
    grouped: dict[tuple[str, str], list[dict[str, str]]] = {}
    for row in rows:
        grouped.setdefault((row["video_uid"], row.get("narration_source") or PASSES[0]), []).append(row)
    out: list[Narration] = []
    for (video_uid, source), items in sorted(grouped.items()):
        try:
            ordered = sorted(items, key=lambda r: float(r["narration_time"]))
            out += [
                Narration(
                    video_uid,
                    i,
                    float(r["narration_time"]),
                    r["clip_text"],
                    source,
                    float(r["video_dur"]) if r.get("video_dur") else None,
                )
                for i, r in enumerate(ordered)
            ]
        except ValueError as error:
            raise NarrationFormatError(f"{path}: video {video_uid!r}: bad number ({error})") from error
    return out
