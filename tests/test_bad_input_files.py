"""The loaders' hostile-input corpus: broken dataset files of every format the training stages read, and broken
dataset folders. Each is refused with an error that names the file (and the line or item) and what was expected,
never a traceback from deep inside a reader."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import pytest

from embodiedgpt.data.sources import DataSource

pytestmark = pytest.mark.bad_input

COCO_OK_IMAGES = [{"id": 1, "file_name": "a.jpg"}]
EGOCOT_ROW = {"image": "c.npy", "caption": "C opens the drawer", "planing": "step 1: open(drawer)"}


def _tar(files: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buffer.getvalue()


def _lines(*rows: object) -> str:
    return "\n".join(row if isinstance(row, str) else json.dumps(row) for row in rows) + "\n"


# (name, format, file name, content, error words); the source is FORMAT:PATH,root=<the test's folder>
CASES: list[tuple[str, str, str, str | bytes, str]] = [
    ("coco-not-json", "coco", "c.json", "{oops", "not valid JSON"),
    ("coco-a-list", "coco", "c.json", "[]", "expected COCO captions with 'images' and 'annotations'"),
    ("coco-no-annotations", "coco", "c.json", json.dumps({"images": []}), "with 'images' and 'annotations'"),
    (
        "coco-unknown-image",
        "coco",
        "c.json",
        json.dumps({"images": COCO_OK_IMAGES, "annotations": [{"image_id": 2, "caption": "x"}]}),
        "annotations[0]: 'image_id' missing or not among the images",
    ),
    (
        "coco-annotation-not-object",
        "coco",
        "c.json",
        json.dumps({"images": COCO_OK_IMAGES, "annotations": [5]}),
        "annotations[0]: 'image_id' missing",
    ),
    (
        "coco-empty-caption",
        "coco",
        "c.json",
        json.dumps({"images": COCO_OK_IMAGES, "annotations": [{"image_id": 1, "caption": "  "}]}),
        "'caption' must be a non-empty string",
    ),
    (
        "coco-caption-number",
        "coco",
        "c.json",
        json.dumps({"images": COCO_OK_IMAGES, "annotations": [{"image_id": 1, "caption": 7}]}),
        "'caption' must be a non-empty string, got 7",
    ),
    ("coco-empty", "coco", "c.json", json.dumps({"images": [], "annotations": []}), "holds no records"),
    (
        "image-text-broken-line",
        "image-text",
        "t.jsonl",
        _lines({"image": "a.jpg", "caption": "x"}, "{oops"),
        "t.jsonl:2",
    ),
    ("image-text-line-a-list", "image-text", "t.jsonl", _lines([1, 2]), "t.jsonl:1"),
    ("image-text-no-caption", "image-text", "t.jsonl", _lines({"image": "a.jpg"}), "'caption' must be a non-empty"),
    ("image-text-no-image", "image-text", "t.jsonl", _lines({"caption": "x"}), "'image' must be a non-empty string"),
    ("image-text-empty", "image-text", "t.jsonl", "\n\n", "holds no records"),
    ("webdataset-not-tar", "webdataset", "s.tar", b"not a tar at all" * 40, "not a readable tar shard"),
    ("webdataset-no-image", "webdataset", "s.tar", _tar({"k1.txt": b"a caption"}), "[k1]: no image"),
    ("webdataset-no-caption", "webdataset", "s.tar", _tar({"k1.jpg": b"\xff\xd8"}), "[k1]: no caption (.txt or .json)"),
    (
        "webdataset-bad-json",
        "webdataset",
        "s.tar",
        _tar({"k1.jpg": b"\xff\xd8", "k1.json": b"{oops"}),
        ".json is not an object with 'caption'",
    ),
    (
        "webdataset-json-list",
        "webdataset",
        "s.tar",
        _tar({"k1.jpg": b"\xff\xd8", "k1.json": b"[1]"}),
        ".json is not an object with 'caption'",
    ),
    (
        "webdataset-empty-caption",
        "webdataset",
        "s.tar",
        _tar({"k1.jpg": b"\xff\xd8", "k1.txt": b"   "}),
        "'caption' must be a non-empty string",
    ),
    ("llava-not-array", "llava", "l.json", json.dumps({"conversations": []}), "expected a JSON array of conversations"),
    ("llava-no-conversations", "llava", "l.json", json.dumps([{"id": 1}]), "#0: 'conversations' must be a non-empty"),
    ("llava-empty-conversations", "llava", "l.json", json.dumps([{"conversations": []}]), "must be a non-empty list"),
    (
        "llava-bad-role",
        "llava",
        "l.json",
        json.dumps([{"conversations": [{"from": "bot", "value": "x"}]}]),
        "turn 0 has no 'from' among",
    ),
    ("llava-turn-not-object", "llava", "l.json", json.dumps([{"conversations": ["hi"]}]), "turn 0 has no 'from'"),
    (
        "llava-empty-value",
        "llava",
        "l.json",
        json.dumps([{"conversations": [{"from": "human", "value": ""}]}]),
        "turn 0: 'value' must be a non-empty string",
    ),
    ("sharegpt-item-not-object", "sharegpt", "g.json", json.dumps([5]), "#0: 'conversations' must be a non-empty"),
    ("alpaca-not-array", "alpaca", "a.json", json.dumps({"instruction": "x"}), "expected a JSON array"),
    ("alpaca-item-not-object", "alpaca", "a.json", json.dumps(["x"]), "#0: expected an object with 'instruction'"),
    ("alpaca-no-output", "alpaca", "a.json", json.dumps([{"instruction": "x"}]), "'output' must be a non-empty"),
    ("alpaca-no-instruction", "alpaca", "a.json", json.dumps([{"output": "x"}]), "'instruction' must be a non-empty"),
    ("alpaca-not-json", "alpaca", "a.json", "[{", "not valid JSON"),
    ("egocot-row-not-object", "egocot", "e.json", json.dumps([5]), "#0: expected an object with 'image', 'caption'"),
    (
        "egocot-no-plan",
        "egocot",
        "e.json",
        json.dumps([{"image": "c.npy", "caption": "x"}]),
        "'planing' must be a non-empty string",
    ),
    (
        "egocot-no-caption",
        "egocot",
        "e.json",
        json.dumps([{"image": "c.npy", "planing": "p"}]),
        "'caption' must be a non-empty",
    ),
    (
        "egocot-no-clip",
        "egocot",
        "e.json",
        json.dumps([{"caption": "x", "planing": "p"}]),
        "'image' must be a non-empty string",
    ),
    ("egocot-jsonl-broken", "egocot", "e.jsonl", _lines(EGOCOT_ROW, "{"), "e.jsonl:2"),
    (
        "egocot-shards-no-plan-or-qa",
        "egocot-shards",
        "records-00000.jsonl",
        _lines({"image": "c.npy"}),
        "neither 'plan_text' (EgoCOT) nor a non-empty 'qa' list",
    ),
    (
        "egocot-shards-qa-not-object",
        "egocot-shards",
        "records-00000.jsonl",
        _lines({"image": "c.npy", "qa": [1]}),
        "qa 0: expected an object with 'question' and 'answer'",
    ),
    (
        "egocot-shards-qa-no-answer",
        "egocot-shards",
        "records-00000.jsonl",
        _lines({"image": "c.npy", "qa": [{"question": "q"}]}),
        "qa 0: 'answer' must be a non-empty string",
    ),
    (
        "egocot-shards-empty-plan",
        "egocot-shards",
        "records-00000.jsonl",
        _lines({"image": "c.npy", "plan_text": " "}),
        "'plan_text' must be a non-empty string",
    ),
    (
        "egocot-captions-no-caption",
        "egocot-captions",
        "records-00000.jsonl",
        _lines({"image": "c.npy", "plan_text": "Task: x"}),
        "the clip has no caption",
    ),
]

DIRECTORY_FORMATS = {"egocot-shards", "egocot-captions"}  # these read a build folder, not one file


@pytest.mark.parametrize(("fmt", "name", "content", "words"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_broken_dataset_file_is_named(tmp_path, fmt, name, content, words):
    path = tmp_path / name
    path.write_bytes(content) if isinstance(content, bytes) else path.write_text(content)
    target = tmp_path if fmt in DIRECTORY_FORMATS else path
    with pytest.raises(ValueError) as raised:
        DataSource.parse(f"{fmt}:{target},root={tmp_path}").records()
    assert words in str(raised.value)
    assert str(target) in str(raised.value)  # the message says which file


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("coco", "expected FORMAT:PATH"),
        ("coco:", "expected FORMAT:PATH"),
        ("nope:x.json", "unknown data format 'nope'"),
        ("coco:x.json,colour=red", "option 'colour=red' is not root=DIR, weight=W or former_only=P"),
        ("alpaca:x.json,weight=heavy", "weight 'heavy' is not a number"),
        ("alpaca:x.json,weight=-1", "weight must be > 0"),
        ("coco:x.json", "needs root=DIR"),
        ("egocot:x.json", "needs root=DIR"),
        ("egocot-captions:x.json", "the release's JSON needs root=CLIP_FOLDER"),
    ],
)
def test_a_bad_data_source_is_named(spec, words):
    with pytest.raises(ValueError) as raised:
        DataSource.parse(spec).records()
    assert words in str(raised.value)


@pytest.mark.parametrize(
    ("fmt", "words"),
    [
        ("alpaca", "dataset file not found"),
        ("image-text", "dataset file not found"),
        ("webdataset", "no webdataset shards match"),
        ("egocot-shards", "no records-*.jsonl"),
    ],
)
def test_a_missing_dataset_is_named(tmp_path, fmt, words):
    with pytest.raises(FileNotFoundError) as raised:
        DataSource.parse(f"{fmt}:{tmp_path / 'missing.json'},root={tmp_path}").records()
    assert words in str(raised.value)


def test_the_corpus_names_each_case_once():
    assert len({c[0] for c in CASES}) == len(CASES)


def test_a_broken_dataset_folder_lists_its_problems(tmp_path: Path):
    from embodiedgpt.data.lerobot import DatasetFormatError, EpisodeDataset

    with pytest.raises(DatasetFormatError, match=r"missing .*meta/info\.json"):
        EpisodeDataset(tmp_path)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text("{broken")
    with pytest.raises(DatasetFormatError, match=r"info\.json is not a dataset description"):
        EpisodeDataset(tmp_path)
