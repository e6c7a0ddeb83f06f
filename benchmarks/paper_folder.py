"""A model folder of the `paper` preset's shapes (7.9 B parameters) without its weights: config.json and a
model.safetensors whose tensors are all zeros, written as a sparse file (no memory, almost no disk), so that
loading and decoding can be measured at paper size on a machine that has no checkpoint."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import torch

from embodiedgpt.configs import EmbodiedGPTConfig
from embodiedgpt.models.embodiedgpt import CONFIG_NAME, WEIGHTS_NAME, EmbodiedGPTForConditionalGeneration
from embodiedgpt.models.meta_init import parameters_on_meta

SAFETENSORS_DTYPES = {torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16"}


def write_zero_folder(folder: Path, preset: str = "paper", dtype: torch.dtype | None = None) -> int:
    """Writes the folder (when it is not there yet) and returns the bytes of its weights. `dtype`: every floating
    weight in it (default: the preset's own dtypes)."""
    config = EmbodiedGPTConfig.from_preset(preset)
    with parameters_on_meta():
        model = EmbodiedGPTForConditionalGeneration(config, load_pretrained_llm=False)
    header: dict[str, object] = {"__metadata__": {"format": "pt"}}
    offset = 0
    for name, tensor in model.state_dict().items():
        if model._is_tied(name):
            continue
        kind = dtype if dtype is not None and tensor.is_floating_point() else tensor.dtype
        size = tensor.numel() * kind.itemsize
        header[name] = {
            "dtype": SAFETENSORS_DTYPES[kind],
            "shape": list(tensor.shape),
            "data_offsets": [offset, offset + size],
        }
        offset += size
    weights = folder / WEIGHTS_NAME
    if weights.is_file() and (folder / CONFIG_NAME).is_file():
        return offset
    folder.mkdir(parents=True, exist_ok=True)
    encoded = json.dumps(header).encode()
    encoded += b" " * (-len(encoded) % 8)
    with weights.open("wb") as handle:
        handle.write(struct.pack("<Q", len(encoded)) + encoded)
        handle.truncate(8 + len(encoded) + offset)  # the data: a hole of zeros
    if dtype is not None:
        name = str(dtype).removeprefix("torch.")
        config.vision.dtype, config.language.dtype = name, name
    config.save(folder / CONFIG_NAME)
    return offset
