"""Data sources named on the command line: `FORMAT:PATH[,root=DIR][,weight=W][,former_only=P]`, e.g.

coco:annotations/captions_train2017.json,root=train2017,weight=2
webdataset:laion/{00000..00099}.tar          (a brace range, a glob or a folder of .tar shards)
llava:llava_instruct_150k.json,root=coco/train2017
egocot:EgoCOT.json,root=EgoCOT_clips          egocot-shards:build/egocot
llava:questions.json,root=images,former_only=0.5

`former_only=P` (beyond the paper, issue 18): that share of the source's questions is read by the Embodied-former
alone, the LLM seeing `FORMER_ONLY_PROMPT` in its place, so that the answer must come through the queries. When the
LLM reads every question, nothing makes the queries read it: the demo's former came out ignoring its text.
"""

from __future__ import annotations

import glob
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from embodiedgpt.configuration import Config, rule, share
from embodiedgpt.data.records import (
    Record,
    read_alpaca,
    read_coco_captions,
    read_egocot_captions,
    read_egocot_release,
    read_egocot_shards,
    read_image_text_jsonl,
    read_llava_instruct,
    read_webdataset,
)

Reader = Callable[[Path, Path | None], Iterator[Record]]
OPTIONS = "[,root=DIR][,weight=W][,former_only=P]"


def _needs_root(format_name: str, reader: Callable[[Path, Path], Iterator[Record]]) -> Reader:
    def read(path: Path, root: Path | None) -> Iterator[Record]:
        if root is None:
            raise ValueError(f"data source {format_name}:{path} needs root=DIR (the folder its images/clips are in)")
        return reader(path, root)

    return read


def _webdataset(path: Path, root: Path | None) -> Iterator[Record]:
    for shard in expand_shards(str(path)):
        yield from read_webdataset(shard)


FORMATS: dict[str, Reader] = {
    "coco": _needs_root("coco", read_coco_captions),
    "image-text": _needs_root("image-text", read_image_text_jsonl),
    "webdataset": _webdataset,
    "llava": lambda path, root: read_llava_instruct(path, root),
    "sharegpt": lambda path, root: read_llava_instruct(path),
    "alpaca": lambda path, root: read_alpaca(path),
    "egocot": _needs_root("egocot", read_egocot_release),
    "egocot-shards": lambda path, root: read_egocot_shards(path),
    "egocot-captions": lambda path, root: read_egocot_captions(path, root),  # captions only: BLIP-2 [Ego4D]
}

BRACES = re.compile(r"\{(\d+)\.\.(\d+)\}")


def expand_shards(pattern: str) -> list[Path]:
    """A folder (its .tar files), a brace range `{000..009}` (zero-padded as written) or a glob -> sorted paths."""
    path = Path(pattern)
    if path.is_dir():
        shards = sorted(path.glob("*.tar"))
    elif match := BRACES.search(pattern):
        first, last = match.groups()
        names = [
            pattern[: match.start()] + str(i).zfill(len(first)) + pattern[match.end() :]
            for i in range(int(first), int(last) + 1)
        ]
        shards = [Path(name) for name in names]
        missing = [str(s) for s in shards if not s.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} shards of {pattern} are missing, e.g. {missing[0]}")
    else:
        shards = sorted(Path(p) for p in glob.glob(pattern))
    if not shards:
        raise FileNotFoundError(f"no webdataset shards match {pattern}")
    return shards


@dataclass(frozen=True)
class DataSource(Config):
    section = "data source"
    format: str
    path: Path
    root: Path | None = None
    weight: float = 1.0
    former_only: float = 0.0  # the share of its questions that only the Embodied-former reads

    def problems(self) -> list[str]:
        if self.format not in FORMATS:
            return [f"unknown data format {self.format!r}; expected one of {sorted(FORMATS)}"]
        name = f"data source {self.format}:{self.path}"
        problems = rule(self.weight > 0, f"weight must be > 0, got {self.weight}") + share(self, "former_only")
        return [f"{name}: {problem}" for problem in problems]

    @classmethod
    def parse(cls, text: str) -> DataSource:
        format_name, sep, rest = text.partition(":")
        if not sep or not rest:
            raise ValueError(f"data source {text!r}: expected FORMAT:PATH{OPTIONS}")
        path, *options = rest.split(",")
        settings: dict[str, str] = {}
        for option in options:
            key, eq, value = option.partition("=")
            if not eq or key not in ("root", "weight", "former_only"):
                raise ValueError(f"data source {text!r}: option {option!r} is not root=DIR, weight=W or former_only=P")
            settings[key] = value
        shares = {}
        for key, default in (("weight", 1.0), ("former_only", 0.0)):
            try:
                shares[key] = float(settings.get(key, default))
            except ValueError as error:
                raise ValueError(f"data source {text!r}: {key} {settings[key]!r} is not a number") from error
        root = Path(settings["root"]) if "root" in settings else None
        return cls(format_name, Path(path), root, **shares)

    def __str__(self) -> str:
        root = f",root={self.root}" if self.root else ""
        former_only = f",former_only={self.former_only:g}" if self.former_only else ""
        return f"{self.format}:{self.path}{root},weight={self.weight:g}{former_only}"

    def records(self) -> list[Record]:
        records = list(FORMATS[self.format](self.path, self.root))
        if not records:
            raise ValueError(f"data source {self} holds no records")
        return records
