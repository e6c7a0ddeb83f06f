"""Readers of the stages' public dataset formats: records as conversations, errors that name file and record."""

from __future__ import annotations

import json

import pytest

from embodiedgpt.data.records import (
    RecordFormatError,
    read_alpaca,
    read_coco_captions,
    read_image_text_jsonl,
    read_llava_instruct,
)


def test_coco_captions(tmp_path):
    data = {
        "images": [{"id": 7, "file_name": "COCO_1.jpg"}],
        "annotations": [{"image_id": 7, "caption": " A cat on a mat. "}, {"image_id": 7, "caption": "A cat."}],
    }
    (tmp_path / "captions_train.json").write_text(json.dumps(data))
    records = list(read_coco_captions(tmp_path / "captions_train.json", tmp_path / "images"))
    assert [r.conversation[0].content for r in records] == ["A cat on a mat.", "A cat."]
    assert records[0].image == tmp_path / "images/COCO_1.jpg" and records[0].conversation[0].role == "assistant"
    data["annotations"].append({"image_id": 8, "caption": "x"})
    (tmp_path / "captions_train.json").write_text(json.dumps(data))
    with pytest.raises(RecordFormatError, match=r"annotations\[2\]: 'image_id'"):
        list(read_coco_captions(tmp_path / "captions_train.json", tmp_path))


def test_image_text_jsonl_names_the_bad_line(tmp_path):
    path = tmp_path / "cc3m.jsonl"
    path.write_text('{"image": "a.jpg", "caption": "a dog"}\n\n{"image": "b.jpg", "caption": ""}\n')
    reader = read_image_text_jsonl(path, tmp_path)
    assert next(reader).conversation[0].content == "a dog"
    with pytest.raises(RecordFormatError, match=r"cc3m.jsonl:3: 'caption' must be a non-empty string"):
        next(reader)
    path.write_text("{not json\n")
    with pytest.raises(RecordFormatError, match=r"cc3m.jsonl:1: not JSON"):
        list(read_image_text_jsonl(path, tmp_path))


def test_llava_instruct_multi_turn(tmp_path):
    data = [
        {
            "id": "000001",
            "image": "000001.jpg",
            "conversations": [
                {"from": "human", "value": "<image>\\nWhat is on the table?"},
                {"from": "gpt", "value": "A cup."},
                {"from": "human", "value": "What colour is it?"},
                {"from": "gpt", "value": "Red."},
            ],
        }
    ]
    (tmp_path / "llava.json").write_text(json.dumps(data))
    record = next(read_llava_instruct(tmp_path / "llava.json", tmp_path / "coco"))
    assert [m.role for m in record.conversation] == ["human", "assistant", "human", "assistant"]
    assert record.image == tmp_path / "coco/000001.jpg" and record.meta == {"id": "000001"}
    data[0]["conversations"][1] = {"from": "robot", "value": "x"}
    (tmp_path / "llava.json").write_text(json.dumps(data))
    with pytest.raises(RecordFormatError, match=r"llava.json#0: turn 1 has no 'from'"):
        list(read_llava_instruct(tmp_path / "llava.json"))


def test_alpaca(tmp_path):
    data = [
        {"instruction": "Add the numbers.", "input": "2 and 3", "output": "5"},
        {"instruction": "Say hi.", "input": "", "output": "Hi."},
        {"instruction": "Broken."},
    ]
    (tmp_path / "alpaca.json").write_text(json.dumps(data))
    reader = read_alpaca(tmp_path / "alpaca.json")
    first, second = next(reader), next(reader)
    assert first.conversation[0].content == "Add the numbers.\n2 and 3" and first.conversation[1].content == "5"
    assert second.conversation[0].content == "Say hi." and second.image is None
    with pytest.raises(RecordFormatError, match=r"alpaca.json#2: 'output'"):
        next(reader)
    with pytest.raises(FileNotFoundError, match="dataset file not found"):
        list(read_alpaca(tmp_path / "missing.json"))
