"""Reading Hugging Face checkpoint folders: `model.safetensors`, `pytorch_model.bin`, or either sharded with its
`*.index.json`. `.bin` files load with `weights_only=True`, so a checkpoint can hold tensors but never code."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from embodiedgpt.fileio import read_json

SINGLE_FILES = ("model.safetensors", "pytorch_model.bin")
INDEX_FILES = ("model.safetensors.index.json", "pytorch_model.bin.index.json")


def read_config(directory: Path) -> dict[str, Any]:
    """The folder's config.json as a dict, with a clear error where it is missing or broken."""
    if not (directory / "config.json").is_file():
        raise FileNotFoundError(f"{directory} has no config.json: not a Hugging Face model folder")
    data = read_json(directory / "config.json", "config.json")
    if not isinstance(data, dict):
        raise ValueError(f"{directory / 'config.json'} must hold a JSON object")
    return data


def weight_files(directory: Path) -> list[Path]:
    """The weight files of a folder, checking that every shard its index names is there."""
    if not directory.is_dir():
        raise FileNotFoundError(f"checkpoint folder not found: {directory}")
    for name in INDEX_FILES:
        index = directory / name
        if index.is_file():
            try:
                weight_map = json.loads(index.read_text())["weight_map"]
            except (json.JSONDecodeError, KeyError, TypeError) as error:
                raise ValueError(f"{index} is not a shard index (no weight_map): {error}") from error
            shards = sorted(set(weight_map.values()))
            absent = [s for s in shards if not (directory / s).is_file()]
            if absent:
                raise FileNotFoundError(f"{index} names shards that are missing: {absent}")
            return [directory / s for s in shards]
    for name in SINGLE_FILES:
        if (directory / name).is_file():
            return [directory / name]
    raise FileNotFoundError(f"{directory} holds no weights: expected one of {[*SINGLE_FILES, *INDEX_FILES]}")


def _read_file(path: Path) -> dict[str, torch.Tensor]:
    try:
        if path.suffix == ".safetensors":
            return load_file(str(path))
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated or corrupt files raise many different types
        raise ValueError(f"cannot read weight file {path} (truncated or corrupt?): {error}") from error
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} does not hold a flat dict of tensors")
    return state


def read_state(directory: Path) -> dict[str, torch.Tensor]:
    """Every tensor of the checkpoint in `directory`, across its shards; a name in two shards is an error."""
    state: dict[str, torch.Tensor] = {}
    for path in weight_files(directory):
        part = _read_file(path)
        twice = sorted(set(part) & set(state))
        if twice:
            raise ValueError(f"{path} repeats tensors of another shard: {twice[:5]}")
        state.update(part)
    return state
