"""The decoded-frame cache of the training data: the same examples with and without it, a file decoded once,
records sharing a file sharing its decode, the budget, and bad budgets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from embodiedgpt.data.examples import Augmentation, encode_example, load_frames
from embodiedgpt.data.frame_cache import MIB, FrameCache
from embodiedgpt.data.records import Record
from embodiedgpt.processing.processor import Message
from embodiedgpt.training.config import TrainConfig


def _image(path: Path, seed: int, size: tuple[int, int] = (20, 24)) -> Path:
    Image.fromarray(np.random.default_rng(seed).integers(0, 255, (*size, 3), dtype=np.uint8)).save(path)
    return path


def test_cached_examples_equal_fresh_ones_and_leave_the_kept_frames_unchanged(tmp_path, processor):
    clip = tmp_path / "c.npy"
    np.save(clip, np.random.default_rng(1).integers(0, 255, (8, 20, 24, 3), dtype=np.uint8))
    records = [
        Record([Message("assistant", "a red cup")], _image(tmp_path / "a.png", 0), "pairs:1"),
        Record([Message("assistant", "Task: open the drawer.")], None, "clips:1", {"kind": "egocot"}, clip),
    ]
    cache = FrameCache(budget_mib=16)
    for record in records:
        decoded, modality = load_frames(record, processor.num_frames)
        for seed in (0, 1, 2):  # the first read fills the cache, the later ones read from it
            kept = encode_example(record, seed, processor, augmentation=Augmentation(), seed=seed, cache=cache)
            fresh = encode_example(record, seed, processor, augmentation=Augmentation(), seed=seed)
            assert torch.equal(kept.pixels, fresh.pixels) and kept.input_ids == fresh.input_ids
            plain = encode_example(record, seed, processor, augmentation=None, seed=seed, cache=cache)
            unkept = encode_example(record, seed, processor, augmentation=None, seed=seed)
            assert torch.equal(plain.pixels, unkept.pixels)
        kept_frames, kept_modality = cache.get(FrameCache.key(record, processor.num_frames))
        assert torch.equal(kept_frames, decoded) and kept_modality == modality  # never written to
    assert len(cache) == 2


def test_a_kept_file_is_not_read_again_and_records_of_one_file_share_it(tmp_path):
    path = _image(tmp_path / "a.png", 0)
    first, second = (Record([Message("assistant", text)], path, f"coco:{i}") for i, text in enumerate(["a", "b"]))
    cache = FrameCache(budget_mib=1)
    frames, modality = load_frames(first, 8, cache)
    path.unlink()  # a second read from disk would fail
    again, modality_again = load_frames(second, 8, cache)
    assert again is frames and modality == modality_again == "image" and len(cache) == 1
    assert cache.used_bytes == frames.numel() == 20 * 24 * 3


def test_files_past_the_budget_are_decoded_at_every_read(tmp_path):
    size = (300, 400)  # 360,000 bytes: two fit in one MiB, the third does not
    records = [Record([Message("assistant", "x")], _image(tmp_path / f"{i}.png", i, size), f"r:{i}") for i in range(3)]
    cache = FrameCache(budget_mib=1)
    for record in records:
        load_frames(record, 8, cache)
    assert len(cache) == 2 and cache.used_bytes == 2 * 300 * 400 * 3 <= MIB
    assert cache.get(FrameCache.key(records[2], 8)) is None
    off = FrameCache(budget_mib=0)
    load_frames(records[0], 8, off)
    assert len(off) == 0


def test_text_records_and_clips_of_other_lengths_have_keys_of_their_own(tmp_path):
    clip = Record([Message("assistant", "x")], None, "c", {}, tmp_path / "c.npy")
    assert FrameCache.key(clip, 8) != FrameCache.key(clip, 4)
    assert FrameCache.key(Record([Message("human", "hi")]), 8) is None


def test_a_negative_budget_is_refused():
    with pytest.raises(ValueError, match="frame cache budget -1 MiB: expected 0 \\(off\\) or more"):
        FrameCache(budget_mib=-1)
    with pytest.raises(ValueError, match="frame_cache_mib"):
        TrainConfig(frame_cache_mib=-5, data=["image-text:x.jsonl"])
