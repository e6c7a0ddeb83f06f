"""Training records read from the public formats of the three stages, as conversations with an optional image.

Every reader yields `Record`s and fails on a malformed record with an error that names the file and the record
(line for JSONL, index for JSON arrays), never a bare KeyError from deep inside a data loader.

    COCO Captions   captions_*.json: {"images": [{"id", "file_name"}], "annotations": [{"image_id", "caption"}]}
    image-text      JSONL, one {"image": path, "caption": text} per line (CC3M / LAION / BLIP-2 re-captions)
    LLaVA-Instruct  JSON array of {"id", "image", "conversations": [{"from": "human"|"gpt", "value"}]}
    Alpaca          JSON array of {"instruction", "input", "output"} (stage 0, text only)
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from embodiedgpt.processing.processor import Message

Role = Literal["human", "assistant"]
ROLES: dict[str, Role] = {"human": "human", "user": "human", "gpt": "assistant", "assistant": "assistant"}


class RecordFormatError(ValueError):
    """A record that does not have the fields its format requires; names the file and the record."""


@dataclass(frozen=True)
class Record:
    conversation: list[Message]
    image: Path | None = None
    source: str = ""  # "file:line" or "file#index", for error messages downstream
    meta: dict[str, Any] = field(default_factory=dict)


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"dataset file not found: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise RecordFormatError(f"{path}: not JSON ({error})") from error


def _json_array(path: Path, what: str) -> Iterator[tuple[str, Any]]:
    """("file#index", item) for each item of a JSON array file."""
    data = _load_json(path)
    if not isinstance(data, list):
        raise RecordFormatError(f"{path}: expected a JSON array of {what}")
    for index, item in enumerate(data):
        yield f"{path}#{index}", item


def _text(value: Any, where: str, name: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise RecordFormatError(f"{where}: {name!r} must be a non-empty string, got {value!r}")
    return value.strip()


def read_coco_captions(path: str | Path, image_root: str | Path) -> Iterator[Record]:
    """One record per caption: the question is left to the caller's prompt set; the answer is the caption."""
    path, root = Path(path), Path(image_root)
    data = _load_json(path)
    if not isinstance(data, dict) or "images" not in data or "annotations" not in data:
        raise RecordFormatError(f"{path}: expected COCO captions with 'images' and 'annotations'")
    files = {image["id"]: image["file_name"] for image in data["images"]}
    for index, annotation in enumerate(data["annotations"]):
        where = f"{path}#annotations[{index}]"
        if not isinstance(annotation, dict) or annotation.get("image_id") not in files:
            raise RecordFormatError(f"{where}: 'image_id' missing or not among the images")
        caption = _text(annotation.get("caption"), where, "caption")
        yield Record([Message("assistant", caption)], root / files[annotation["image_id"]], where)


def read_image_text_jsonl(path: str | Path, image_root: str | Path) -> Iterator[Record]:
    path, root = Path(path), Path(image_root)
    if not path.is_file():
        raise FileNotFoundError(f"dataset file not found: {path}")
    with path.open() as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            where = f"{path}:{number}"
            try:
                row = json.loads(line)
            except json.JSONDecodeError as error:
                raise RecordFormatError(f"{where}: not JSON ({error.msg})") from error
            if not isinstance(row, dict):
                raise RecordFormatError(f"{where}: expected an object with 'image' and 'caption'")
            image = _text(row.get("image"), where, "image")
            yield Record([Message("assistant", _text(row.get("caption"), where, "caption"))], root / image, where)


def read_llava_instruct(path: str | Path, image_root: str | Path | None = None) -> Iterator[Record]:
    """Multi-turn chat; `<image>` stays in the text where LLaVA put it, the processor expands it."""
    for where, item in _json_array(Path(path), "conversations"):
        turns = item.get("conversations") if isinstance(item, dict) else None
        if not isinstance(turns, list) or not turns:
            raise RecordFormatError(f"{where}: 'conversations' must be a non-empty list")
        conversation = []
        for turn_index, turn in enumerate(turns):
            role = ROLES.get(turn.get("from", "")) if isinstance(turn, dict) else None
            if role is None:
                raise RecordFormatError(f"{where}: turn {turn_index} has no 'from' among {sorted(ROLES)}")
            conversation.append(Message(role, _text(turn.get("value"), f"{where} turn {turn_index}", "value")))
        image = item.get("image")
        path_of_image = Path(image_root) / image if image and image_root is not None else None
        yield Record(conversation, path_of_image, where, {"id": item.get("id")})


def read_alpaca(path: str | Path) -> Iterator[Record]:
    """Stage 0: instruction (+ input) as the human turn, output as the answer."""
    for where, item in _json_array(Path(path), "instruction records"):
        if not isinstance(item, dict):
            raise RecordFormatError(f"{where}: expected an object with 'instruction' and 'output'")
        instruction = _text(item.get("instruction"), where, "instruction")
        extra = item.get("input") or ""
        prompt = f"{instruction}\n{extra.strip()}" if isinstance(extra, str) and extra.strip() else instruction
        yield Record(
            [Message("human", prompt), Message("assistant", _text(item.get("output"), where, "output"))], None, where
        )
