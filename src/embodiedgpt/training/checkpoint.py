"""Checkpoints that survive a crash: each is written into a `.partial` folder and renamed into place in one step,
so a run killed mid-write still has its previous checkpoint intact; only the last K are kept.

    <out>/checkpoints/step-00000100/
        delta.safetensors   the stage's trained parameters (the model's other weights come from its init)
        trainer.pt          optimiser, scheduler, gradient scaler and RNG states (tensors only: weights_only load)
        state.json          step, data-stream position, loss history, skipped records, the resolved config
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

PREFIX = "step-"
PARTIAL = ".partial"


def checkpoint_dir(out: Path) -> Path:
    return out / "checkpoints"


def completed_checkpoints(out: Path) -> list[Path]:
    """Finished checkpoints, oldest first (a `.partial` folder is an interrupted write and does not count)."""
    root = checkpoint_dir(out)
    if not root.is_dir():
        return []
    done = [p for p in root.glob(f"{PREFIX}*") if not p.name.endswith(PARTIAL) and (p / "state.json").is_file()]
    return sorted(done, key=lambda p: int(p.name.removeprefix(PREFIX)))


def save_checkpoint(
    out: Path, step: int, delta: dict[str, torch.Tensor], trainer: dict[str, Any], state: dict[str, Any], keep_last: int
) -> Path:
    final = checkpoint_dir(out) / f"{PREFIX}{step:08d}"
    partial = final.with_name(final.name + PARTIAL)
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in delta.items()}, str(partial / "delta.safetensors"))
    torch.save(trainer, partial / "trainer.pt")
    (partial / "state.json").write_text(json.dumps(state, indent=1) + "\n")  # last: marks the folder complete
    if final.exists():
        shutil.rmtree(final)
    partial.rename(final)
    for old in completed_checkpoints(out)[:-keep_last]:
        shutil.rmtree(old)
    return final


def load_checkpoint(directory: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """(delta, trainer states, state) of a finished checkpoint folder."""
    for name in ("delta.safetensors", "trainer.pt", "state.json"):
        if not (directory / name).is_file():
            raise FileNotFoundError(f"checkpoint {directory} is incomplete: {name} is missing")
    delta = load_file(str(directory / "delta.safetensors"))
    trainer = torch.load(directory / "trainer.pt", weights_only=True)
    state = json.loads((directory / "state.json").read_text())
    return delta, trainer, state
