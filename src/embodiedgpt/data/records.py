"""Training records read from the public formats of the three stages, as conversations with an optional image.

Every reader yields `Record`s and fails on a malformed record with an error that names the file and the record
(line for JSONL, index for JSON arrays), never a bare KeyError from deep inside a data loader.

    COCO Captions   captions_*.json: {"images": [{"id", "file_name"}], "annotations": [{"image_id", "caption"}]}
    image-text      JSONL, one {"image": path, "caption": text} per line (CC3M / LAION / BLIP-2 re-captions)
    webdataset      .tar shards: per sample key an image (.jpg/.jpeg/.png/.webp) and a .txt (or .json "caption")
    LLaVA-Instruct  JSON array of {"id", "image", "conversations": [{"from": "human"|"gpt", "value"}]}
    ShareGPT        the same conversations, text only (stage 0)
    Alpaca          JSON array of {"instruction", "input", "output"} (stage 0, text only)
    EgoCOT release  JSON array (or JSONL) of {"image": "EGO_1.npy", "caption", "planing", "score"}, clips (8, 3, 224,
                    224) in a folder
    EgoCOT shards   our builder's records-*.jsonl with clips/ beside them: EgoCOT plans and EgoVQA question-answers

Captions and plans come as a lone assistant turn: the stage dataset puts a question from its prompt set before it.
"""

from __future__ import annotations

import json
import re
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from embodiedgpt.fileio import read_json, read_jsonl
from embodiedgpt.processing.processor import Message

Role = Literal["human", "assistant"]
ROLES: dict[str, Role] = {"human": "human", "user": "human", "gpt": "assistant", "assistant": "assistant"}


class RecordFormatError(ValueError):
    """A record that does not have the fields its format requires; names the file and the record."""


@dataclass(frozen=True)
class TarMember:
    """A file inside a tar shard, read by offset so that a sample never re-scans the shard."""

    shard: Path
    name: str
    offset: int
    size: int

    def read(self) -> bytes:
        with self.shard.open("rb") as handle:
            handle.seek(self.offset)
            return handle.read(self.size)


@dataclass(frozen=True)
class Record:
    conversation: list[Message]
    image: Path | TarMember | None = None
    source: str = ""  # "file:line" or "file#index", for error messages downstream
    meta: dict[str, Any] = field(default_factory=dict)
    video: Path | None = None  # an 8-frame clip (.npy or video file)


def _load_json(path: Path) -> Any:
    return read_json(path, "dataset file", RecordFormatError)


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


def _jsonl(path: Path, what: str) -> Iterator[tuple[str, dict[str, Any]]]:
    """("file:line", object) for each non-empty line of a JSONL file."""
    if not path.is_file():
        raise FileNotFoundError(f"dataset file not found: {path}")
    return read_jsonl(path, what, RecordFormatError)


def read_image_text_jsonl(path: str | Path, image_root: str | Path) -> Iterator[Record]:
    root = Path(image_root)
    for where, row in _jsonl(Path(path), "'image' and 'caption'"):
        image = _text(row.get("image"), where, "image")
        yield Record([Message("assistant", _text(row.get("caption"), where, "caption"))], root / image, where)


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")


def read_webdataset(path: str | Path) -> Iterator[Record]:
    """Image-caption samples of one webdataset shard; a sample is the files sharing a key (name up to its first
    dot), as the webdataset library groups them."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"webdataset shard not found: {path}")
    samples: dict[str, dict[str, TarMember]] = {}
    try:
        with tarfile.open(path) as tar:
            for member in tar:
                if not member.isfile():
                    continue
                folder, _, base = member.name.rpartition("/")
                key, dot, suffix = base.partition(".")
                entry = TarMember(path, member.name, member.offset_data, member.size)
                samples.setdefault(f"{folder}/{key}" if folder else key, {})[dot + suffix.lower()] = entry
    except tarfile.TarError as error:
        raise RecordFormatError(f"{path}: not a readable tar shard ({error})") from error
    for key, files in samples.items():
        where = f"{path}[{key}]"
        images = [files[s] for s in IMAGE_SUFFIXES if s in files]
        if not images:
            raise RecordFormatError(f"{where}: no image ({', '.join(IMAGE_SUFFIXES)}) among {sorted(files)}")
        if ".txt" in files:
            caption = files[".txt"].read().decode("utf-8", errors="strict")
        elif ".json" in files:
            try:
                caption = json.loads(files[".json"].read()).get("caption")
            except (json.JSONDecodeError, AttributeError) as error:
                raise RecordFormatError(f"{where}: .json is not an object with 'caption'") from error
        else:
            raise RecordFormatError(f"{where}: no caption (.txt or .json) among {sorted(files)}")
        yield Record([Message("assistant", _text(caption, where, "caption"))], images[0], where)


def read_llava_instruct(path: str | Path, image_root: str | Path | None = None) -> Iterator[Record]:
    """Multi-turn chat; `<image>` stays in the text where LLaVA put it, the processor expands it. The same reader
    serves ShareGPT (no images)."""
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


def _egocot_rows(path: Path) -> Iterator[tuple[str, Any]]:
    return _jsonl(path, "'image', 'caption' and 'planing'") if path.suffix == ".jsonl" else _json_array(path, "clips")


TASK_HEADER = re.compile(r"\s*task\s*:", re.IGNORECASE)


def read_egocot_release(path: str | Path, clip_root: str | Path) -> Iterator[Record]:
    """The released EgoCOT: the answer is the plan, headed by its task (the caption) when the plan lacks one."""
    root = Path(clip_root)
    for where, row in _egocot_rows(Path(path)):
        if not isinstance(row, dict):
            raise RecordFormatError(f"{where}: expected an object with 'image', 'caption' and 'planing'")
        caption = _text(row.get("caption"), where, "caption")
        plan = _text(row.get("planing", row.get("planning")), where, "planing")
        answer = plan if TASK_HEADER.match(plan) else f"Task: {caption}\n{plan}"
        clip = root / _text(row.get("image"), where, "image")
        meta = {"kind": "egocot", "score": row.get("score"), "caption": caption}
        yield Record([Message("assistant", answer)], None, where, meta, clip)


def read_egocot_shards(directory: str | Path) -> Iterator[Record]:
    """Our builder's output: an EgoCOT record gives one plan, an EgoVQA record one record per question-answer."""
    directory = Path(directory)
    shards = sorted(directory.glob("records-*.jsonl"))
    if not shards:
        raise FileNotFoundError(f"no records-*.jsonl in {directory}: not an EgoCOT / EgoVQA build folder")
    for shard in shards:
        for where, row in _jsonl(shard, "'image' and 'plan_text' or 'qa'"):
            clip = directory / "clips" / _text(row.get("image"), where, "image")
            if "plan_text" in row:
                answer = _text(row["plan_text"], where, "plan_text")
                meta = {"kind": "egocot", "video_uid": row.get("video_uid"), "caption": row.get("caption")}
                yield Record([Message("assistant", answer)], None, where, meta, clip)
                continue
            pairs = row.get("qa")
            if not isinstance(pairs, list) or not pairs:
                raise RecordFormatError(f"{where}: neither 'plan_text' (EgoCOT) nor a non-empty 'qa' list (EgoVQA)")
            for index, pair in enumerate(pairs):
                at = f"{where} qa {index}"
                if not isinstance(pair, dict):
                    raise RecordFormatError(f"{at}: expected an object with 'question' and 'answer'")
                turns = [
                    Message("human", _text(pair.get("question"), at, "question")),
                    Message("assistant", _text(pair.get("answer"), at, "answer")),
                ]
                yield Record(turns, None, at, {"kind": "egovqa"}, clip)


def read_egocot_captions(path: str | Path, clip_root: str | Path | None = None) -> Iterator[Record]:
    """EgoCOT's video captions without their plans: the data of the paper's BLIP-2 [Ego4D] / "- CoT" model (a model
    trained on egocentric video captions only). Reads the release's JSON (with `clip_root`) or our builder's
    EgoCOT shards (a folder); each clip gives one record whose answer is its caption."""
    path = Path(path)
    plans: Iterator[Record]
    if path.is_dir():
        plans = (r for r in read_egocot_shards(path) if r.meta.get("kind") == "egocot")
    else:
        if clip_root is None:
            raise ValueError(f"egocot-captions:{path}: the release's JSON needs root=CLIP_FOLDER")
        plans = read_egocot_release(path, clip_root)
    for record in plans:
        caption = record.meta.get("caption")
        if not isinstance(caption, str) or not caption.strip():
            raise RecordFormatError(f"{record.source}: the clip has no caption")
        yield Record(
            [Message("assistant", caption.strip())], None, record.source, {"kind": "video-caption"}, record.video
        )
