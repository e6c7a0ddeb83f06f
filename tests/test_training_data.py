"""Training data: webdataset shards, the EgoCOT formats, source specs, the weighted mixture, augmentation."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from embodiedgpt.data.examples import Augmentation, ExampleError, conversation_for, encode_example, mentions_sides
from embodiedgpt.data.mixture import CHUNK, WeightedMixture
from embodiedgpt.data.records import Record, RecordFormatError, read_egocot_release, read_egocot_shards
from embodiedgpt.data.sources import DataSource, expand_shards
from embodiedgpt.processing.processor import Message
from embodiedgpt.processing.prompts import CAPTION_PROMPTS, COT_PROMPTS, FORMER_ONLY_PROMPT
from embodiedgpt.training.data import StageData


def _png(colour: int) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.full((12, 16, 3), colour, np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def _shard(path, members: dict[str, bytes]) -> None:
    with tarfile.open(path, "w") as tar:
        for name, payload in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(payload)
            tar.addfile(info, io.BytesIO(payload))


def test_webdataset_shards_group_files_by_key_and_read_by_offset(tmp_path):
    _shard(
        tmp_path / "000.tar",
        {
            "a/0001.png": _png(10),
            "a/0001.txt": b"a dark cat",
            "0002.jpg": b"",
            "0002.json": json.dumps({"caption": "x"}).encode(),
        },
    )
    _shard(tmp_path / "001.tar", {"0003.png": _png(200), "0003.json": json.dumps({"caption": "a white wall"}).encode()})
    records = DataSource.parse(f"webdataset:{tmp_path}/{{000..001}}.tar").records()
    assert [r.conversation[0].content for r in records] == ["a dark cat", "x", "a white wall"]
    assert records[0].image.read() == _png(10) and records[2].image.name == "0003.png"
    _shard(tmp_path / "002.tar", {"0004.png": _png(1)})
    with pytest.raises(RecordFormatError, match=r"002.tar\[0004\]: no caption"):
        DataSource.parse(f"webdataset:{tmp_path}/002.tar").records()
    with pytest.raises(FileNotFoundError, match=r"shards of .* are missing"):
        expand_shards(f"{tmp_path}/{{000..005}}.tar")


def test_egocot_release_and_builder_shards(tmp_path):
    rows = [
        {"image": "EGO_1.npy", "caption": "C opens the fridge", "planing": "Plan: pull the door.", "score": 0.3},
        {"image": "EGO_2.npy", "caption": "C cuts", "planing": "Task: cut bread\nPlan: slice it."},
    ]
    (tmp_path / "egocot.json").write_text(json.dumps(rows))
    first, second = read_egocot_release(tmp_path / "egocot.json", tmp_path / "clips")
    assert first.conversation[0].content == "Task: C opens the fridge\nPlan: pull the door."
    assert second.conversation[0].content.startswith("Task: cut bread") and first.video == tmp_path / "clips/EGO_1.npy"
    build = tmp_path / "build"
    build.mkdir()
    lines = [
        {"image": "k1.npy", "plan_text": "Task: t\nPlan: p. Actions: 1. open(door)"},
        {
            "image": "k2.npy",
            "qa": [{"question": "What is cut?", "answer": "Bread."}, {"question": "Who?", "answer": "C."}],
        },
    ]
    (build / "records-00000.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    records = list(read_egocot_shards(build))
    assert [r.meta["kind"] for r in records] == ["egocot", "egovqa", "egovqa"]
    assert records[2].conversation[0].content == "Who?" and records[2].video == build / "clips/k2.npy"
    (build / "records-00001.jsonl").write_text(json.dumps({"image": "k3.npy", "qa": []}) + "\n")
    with pytest.raises(RecordFormatError, match=r"records-00001.jsonl:1: neither 'plan_text'"):
        list(read_egocot_shards(build))


def test_source_specs_and_their_errors(tmp_path):
    source = DataSource.parse("coco:ann.json,root=images,weight=2.5")
    assert (source.format, source.root.name, source.weight, source.former_only) == ("coco", "images", 2.5, 0.0)
    questions = DataSource.parse("llava:q.json,root=images,former_only=0.5")
    assert questions.former_only == 0.5 and DataSource.parse(str(questions)) == questions
    for bad, message in [
        ("nope:x", "unknown data format"),
        ("coco", "expected FORMAT:PATH"),
        ("coco:x,depth=3", "is not root=DIR, weight=W or former_only=P"),
        ("coco:x,weight=heavy", "is not a number"),
        ("coco:x,weight=0", "weight must be > 0"),
        ("llava:x,former_only=most", "former_only 'most' is not a number"),
        ("llava:x,former_only=1.5", r"former_only must be a share in \[0, 1\], got 1.5"),
    ]:
        with pytest.raises(ValueError, match=message):
            DataSource.parse(bad)
    with pytest.raises(ValueError, match="needs root=DIR"):
        DataSource.parse(f"coco:{tmp_path}/ann.json").records()


def test_mixture_honours_weights_and_covers_each_source_evenly():
    mixture = WeightedMixture([5, 40, 13], [1.0, 3.0, 6.0], seed=3)
    picks = mixture.picks(0, 20_000)
    frequencies = np.bincount([s for s, _ in picks], minlength=3) / len(picks)
    np.testing.assert_allclose(frequencies, [0.1, 0.3, 0.6], atol=0.015)
    small = [i for s, i in picks if s == 0]
    for start in range(0, len(small) - 5, 5):  # every pass over a source is a permutation of it
        assert sorted(small[start : start + 5]) == list(range(5))
    assert small[:5] != small[5:10] or small[5:10] != small[10:15]  # passes are shuffled afresh


def test_mixture_is_addressable_by_position_and_seeded():
    mixture = WeightedMixture([7, 3], [1, 1], seed=0)
    whole = mixture.picks(0, 2 * CHUNK + 50)
    fresh = WeightedMixture([7, 3], [1, 1], seed=0)  # a resumed run: no state but the position
    assert fresh.picks(CHUNK + 10, 2 * CHUNK + 50) == whole[CHUNK + 10 :]
    assert WeightedMixture([7, 3], [1, 1], seed=1).picks(0, 100) != whole[:100]
    with pytest.raises(ValueError, match="one weight per dataset"):
        WeightedMixture([1, 2], [1.0], seed=0)


def test_augmenting_uint8_frames_equals_augmenting_them_as_floats():
    """The crop comes first and only it becomes floats: exactly the values of converting the frames whole."""
    frames = torch.randint(0, 256, (2, 3, 50, 70), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    frames = frames.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)  # channels last, as decoded frames are
    for seed in range(4):
        got = Augmentation()(frames, 32, seed=seed, allow_flip=True)
        assert got.dtype == torch.float32 and got.shape == (2, 3, 32, 32) and got.is_contiguous()
        assert torch.equal(got, Augmentation()(frames.float() / 255.0, 32, seed=seed, allow_flip=True))


def test_the_layout_of_decoded_frames_does_not_change_the_augmented_values():
    """Decoded frames are channels-last and their crop is resized channels-first: the values of resizing the
    channels-last crop itself (what training computed before), bit for bit, at either size and any crop."""
    generator = torch.Generator().manual_seed(1)
    for shape, size in (((1, 3, 61, 97), 32), ((8, 3, 40, 44), 32), ((1, 3, 150, 120), 112)):
        frames = torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator)
        channels_last = frames.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
        for seed in range(6):
            top, left, h, w = Augmentation().crop_box(shape[2], shape[3], np.random.default_rng(seed))
            crop = channels_last[..., top : top + h, left : left + w].float() / 255.0
            expected = F.interpolate(crop, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
            assert expected.stride(1) == 1  # the reference really is resized channels-last
            got = Augmentation()(channels_last, size, seed=seed, allow_flip=False)
            assert got.is_contiguous() and torch.equal(got, expected)
            assert torch.equal(Augmentation()(frames, size, seed=seed, allow_flip=False), expected)


def test_augmentation_is_the_same_on_every_frame_and_seeded():
    frame = torch.rand(3, 40, 48)
    clip = frame.expand(8, -1, -1, -1).clone()
    out = Augmentation()(clip, 32, seed=5, allow_flip=True)
    assert out.shape == (8, 3, 32, 32)
    assert torch.equal(out[0], out[7])  # one crop and one flip for the whole clip
    assert torch.equal(out, Augmentation()(clip, 32, seed=5, allow_flip=True))
    assert not torch.equal(out, Augmentation()(clip, 32, seed=6, allow_flip=True))
    flips = [Augmentation(scale=(1.0, 1.0), ratio=(1.2, 1.2))(clip[:1], 32, seed=s, allow_flip=True) for s in range(8)]
    plain = Augmentation(scale=(1.0, 1.0), ratio=(1.2, 1.2))(clip[:1], 32, seed=0, allow_flip=False)
    assert any(torch.allclose(f, plain.flip(-1), atol=1e-5) for f in flips)  # a flip happens for some seeds
    never = [Augmentation(scale=(1.0, 1.0), ratio=(1.2, 1.2))(clip[:1], 32, seed=s, allow_flip=False) for s in range(8)]
    assert all(torch.allclose(n, plain, atol=1e-5) for n in never)


def test_left_right_text_blocks_the_flip_and_prompts_are_paraphrased():
    assert mentions_sides([Message("human", "Push the Left door")]) and not mentions_sides([Message("human", "Hi")])
    record = Record([Message("assistant", "a cup")], image=None, video=None, source="x")
    with pytest.raises(ExampleError, match="text-only record must start with a human turn"):
        conversation_for(record, 0)
    from pathlib import Path

    image_record = Record([Message("assistant", "a cup")], Path("a.png"), "x")
    plan_record = Record([Message("assistant", "Task: t")], None, "y", {"kind": "egocot"}, Path("c.npy"))
    assert conversation_for(image_record, 1)[0].content == CAPTION_PROMPTS[1]
    assert [conversation_for(plan_record, i)[0].content for i in range(2)] == list(COT_PROMPTS[:2])


def test_encode_example_labels_only_the_answer(tmp_path, processor):
    Image.fromarray(np.full((20, 24, 3), 90, np.uint8)).save(tmp_path / "a.png")
    record = Record([Message("assistant", "a red cup")], tmp_path / "a.png", "pairs:1")
    example = encode_example(record, 0, processor, augmentation=Augmentation(), seed=0)
    assert example.pixels.shape == (3, processor.image_size, processor.image_size) and example.modality == "image"
    answer = [t for t, label in zip(example.input_ids, example.labels, strict=True) if label != -100]
    assert processor.tokenizer.decode(answer, skip_special_tokens=True).strip() == "a red cup"
    assert example.former_text == CAPTION_PROMPTS[0]
    missing = Record([Message("assistant", "x")], tmp_path / "gone.png", "pairs:2")
    with pytest.raises(ExampleError, match="pairs:2: image not found"):
        encode_example(missing, 0, processor, augmentation=None, seed=0)


def test_former_only_questions_reach_the_former_and_not_the_llm(tmp_path, processor):
    Image.fromarray(np.full((20, 24, 3), 90, np.uint8)).save(tmp_path / "a.png")
    question = "Where is the cup relative to the gripper?"
    turns = [Message("human", f"<image>\n{question}"), Message("assistant", "to the left")]
    asked = Record(turns, tmp_path / "a.png", "q:1")

    def encoded(record, index, share):
        example = encode_example(record, index, processor, augmentation=None, seed=5, former_only=share)
        text = processor.tokenizer.decode(example.input_ids, skip_special_tokens=True)
        answer = [t for t, label in zip(example.input_ids, example.labels, strict=True) if label != -100]
        return example, text, processor.tokenizer.decode(answer, skip_special_tokens=True).strip()

    seen, text, answer = encoded(asked, 0, 0.0)
    assert question in text and FORMER_ONLY_PROMPT not in text and seen.former_text == question
    hidden, text, hidden_answer = encoded(asked, 0, 1.0)
    assert question not in text and FORMER_ONLY_PROMPT in text and hidden.former_text == question
    assert hidden_answer == answer == "to the left"
    visual = processor.image_token_id
    assert hidden.input_ids.count(visual) == seen.input_ids.count(visual) > 0  # the visual prompt stays
    caption = Record([Message("assistant", "a red cup")], tmp_path / "a.png", "pairs:1")
    assert encoded(caption, 0, 1.0)[1] == encoded(caption, 0, 0.0)[1]  # our own prompt hides nothing
    draws = [FORMER_ONLY_PROMPT in encoded(asked, i, 0.5)[1] for i in range(60)]
    assert 15 <= sum(draws) <= 45 and draws == [FORMER_ONLY_PROMPT in encoded(asked, i, 0.5)[1] for i in range(60)]


def test_stage_data_hides_the_questions_of_a_former_only_source(tmp_path, processor):
    Image.fromarray(np.full((20, 24, 3), 90, np.uint8)).save(tmp_path / "a.png")
    question = "Is the drawer open?"

    def records(name):
        turns = [Message("human", f"<image>\n{question}"), Message("assistant", "no")]
        return [Record(turns, tmp_path / "a.png", f"{name}:{i}") for i in range(4)]

    sources = [DataSource("llava", tmp_path / "q.json", former_only=1.0), DataSource("llava", tmp_path / "q.json")]
    data = StageData(sources, [records("hidden"), records("seen")], processor, seed=0, val_fraction=0.0,
                     augmentation=None)  # fmt: skip
    examples = data.train_examples(0, 24, 0, 1).examples
    asked = {e.source.split(":")[0]: question in processor.tokenizer.decode(e.input_ids) for e in examples}
    assert asked == {"hidden": False, "seen": True} and {e.former_text for e in examples} == {question}


def test_a_mixed_batch_forward_equals_each_example_alone(tmp_path, model, processor):
    """Images, clips and text in one forward (visual groups) give each row the logits it gets alone."""
    from embodiedgpt.training.data import collate

    Image.fromarray(np.full((20, 24, 3), 90, np.uint8)).save(tmp_path / "a.png")
    np.save(tmp_path / "c.npy", np.random.default_rng(0).integers(0, 255, (8, 3, 20, 20), dtype=np.uint8))
    records = [
        Record([Message("human", "What is it?"), Message("assistant", "a cup")], None, "text"),
        Record([Message("assistant", "a red cup")], tmp_path / "a.png", "image"),
        Record([Message("assistant", "Task: t")], None, "video", {"kind": "egocot"}, tmp_path / "c.npy"),
    ]
    examples = [encode_example(r, i, processor, augmentation=None, seed=0) for i, r in enumerate(records)]
    batch = collate(examples, processor)
    assert [len(g.rows) for g in batch["visual_groups"]] == [1, 1]
    labels = batch.pop("labels")
    with torch.no_grad():
        together = model(**batch).logits
        for row, example in enumerate(examples):
            alone = collate([example], processor)
            alone.pop("labels")
            length = len(example.input_ids)
            torch.testing.assert_close(together[row, :length], model(**alone).logits[0], rtol=1e-4, atol=1e-5)
    assert labels.shape == batch["input_ids"].shape


def test_crop_boxes_stay_inside_and_cover_the_scale_range():
    rng = np.random.default_rng(0)
    augmentation = Augmentation()
    fractions = []
    for _ in range(500):
        top, left, h, w = augmentation.crop_box(60, 72, rng)
        assert top >= 0 and top + h <= 60 and left >= 0 and left + w <= 72
        fractions.append(h * w / (60 * 72))
    assert 0.45 < min(fractions) < 0.6 and max(fractions) > 0.9
    assert Augmentation(scale=(5.0, 6.0)).crop_box(60, 90, rng) == (0, 5, 60, 80)  # impossible: centred, ratio 4/3
