"""`fileio.content_digest` names what a path holds: equal contents give equal digests wherever they lie, and any
change of a file's bytes or name gives another."""

from __future__ import annotations

import hashlib

from embodiedgpt.fileio import content_digest


def test_a_folder_is_named_by_its_files_not_by_where_it_lies(tmp_path):
    for root in (tmp_path / "a", tmp_path / "b"):
        (root / "tokenizer").mkdir(parents=True)
        (root / "model.safetensors").write_bytes(b"\x00\x01" * 5000)
        (root / "tokenizer" / "vocab.json").write_text('{"a": 0}')
    assert content_digest(tmp_path / "a") == content_digest(tmp_path / "b")
    (tmp_path / "b" / "model.safetensors").write_bytes(b"\x00\x01" * 4999 + b"\x00\x02")  # one byte
    assert content_digest(tmp_path / "a") != content_digest(tmp_path / "b")
    (tmp_path / "b" / "model.safetensors").write_bytes(b"\x00\x01" * 5000)
    (tmp_path / "b" / "tokenizer" / "vocab.json").rename(tmp_path / "b" / "tokenizer" / "merges.json")  # a name
    assert content_digest(tmp_path / "a") != content_digest(tmp_path / "b")


def test_a_file_is_named_by_its_bytes(tmp_path):
    (tmp_path / "model.pt").write_bytes(b"weights" * 1_000_000)  # more than one read block
    expected = hashlib.sha256(b".\0" + b"weights" * 1_000_000).hexdigest()[:16]
    assert content_digest(tmp_path / "model.pt") == expected
