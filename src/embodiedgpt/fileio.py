"""Writing a file so that a reader (or a resumed run) sees the old version or the new one, never half of one;
reading a JSON file with an error that names it; naming a file or folder by its contents."""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def temporary_sibling(path: Path) -> Path:
    """A hidden name beside `path`, unique per process and thread, ending in `.tmp` (resume code removes these)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{threading.get_ident()}.tmp")


@contextmanager
def atomic_write(path: str | Path) -> Iterator[Path]:
    """Yields a temporary path to write; on success it replaces `path` in one rename, on error it is removed."""
    path = Path(path)
    tmp = temporary_sibling(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(text)


def read_json(path: str | Path, what: str, error: type[ValueError] = ValueError) -> Any:
    """The parsed JSON of `path` (`what` names it when it is missing: "config file", ...); broken JSON raises
    `error`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as problem:
        raise error(f"{path}: not valid JSON ({problem})") from problem


def read_jsonl(
    path: str | Path, what: str, error: type[ValueError] = ValueError
) -> Iterator[tuple[str, dict[str, Any]]]:
    """("file:line", object) for each non-empty line of a JSONL file whose lines are objects with `what`;
    a broken line raises `error` naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"file not found: {path}")
    with path.open() as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            where = f"{path}:{number}"
            try:
                row = json.loads(line)
            except json.JSONDecodeError as problem:
                raise error(f"{where}: not JSON ({problem.msg})") from problem
            if not isinstance(row, dict):
                raise error(f"{where}: expected an object with {what}")
            yield where, row


def content_digest(path: str | Path) -> str:
    """sha256 over a file, or a folder's files (relative names and contents, in name order): names what a path
    holds, not where it lies, so results computed from it can be checked against it elsewhere or after retraining."""
    root, digest = Path(path), hashlib.sha256()
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    for file in files:
        digest.update(str(file.relative_to(root)).encode() + b"\0")
        with file.open("rb") as stream:
            for block in iter(lambda: stream.read(1 << 22), b""):
                digest.update(block)
    return digest.hexdigest()[:16]
