"""R3M's released ResNet-50 (Nair et al., 2022) as the policy's global encoder: the baseline the paper compares
against. The file users download themselves is R3M's `r3m_50/model.pt`; it holds `{"r3m": state_dict}` where the
vision tower is a torchvision ResNet-50 under the module prefix `module.convnet.` (its `fc` is an identity, so it
has no `fc.*` tensors). The torchvision names map one to one onto transformers' `ResNetModel`:

    conv1 / bn1                              -> embedder.embedder.convolution / .normalization
    layerS.B.convK / bnK  (K = 1, 2, 3)      -> encoder.stages.{S-1}.layers.B.layer.{K-1}.convolution / .normalization
    layerS.0.downsample.0 / .1               -> encoder.stages.{S-1}.layers.0.shortcut.convolution / .normalization

Both put the stride of a bottleneck on its 3 x 3 convolution (torchvision's "ResNet v1.5"), so the mapped weights
compute the same features. Loading reads tensors only (`weights_only=True`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

import torch

R3M_PREFIX = "module.convnet."
_STEM = {"conv1.": "embedder.embedder.convolution.", "bn1.": "embedder.embedder.normalization."}
_BLOCK = re.compile(r"^layer(\d)\.(\d+)\.(conv|bn)(\d)\.(.+)$")
_DOWNSAMPLE = re.compile(r"^layer(\d)\.(\d+)\.downsample\.([01])\.(.+)$")


def torchvision_to_transformers(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A torchvision ResNet state dict (no prefix) in transformers' ResNetModel names; `fc.*` is dropped (the
    global encoder pools the last stage). An unknown name is an error, never silently left out."""
    mapped: dict[str, torch.Tensor] = {}
    for name, tensor in state.items():
        if name.startswith("fc."):
            continue
        stem = next((new + name.removeprefix(old) for old, new in _STEM.items() if name.startswith(old)), None)
        block, shortcut = _BLOCK.match(name), _DOWNSAMPLE.match(name)
        if stem is not None:
            mapped[stem] = tensor
        elif block is not None:
            stage, index, kind, k, rest = block.groups()
            part = "convolution" if kind == "conv" else "normalization"
            mapped[f"encoder.stages.{int(stage) - 1}.layers.{index}.layer.{int(k) - 1}.{part}.{rest}"] = tensor
        elif shortcut is not None:
            stage, index, which, rest = shortcut.groups()
            part = "convolution" if which == "0" else "normalization"
            mapped[f"encoder.stages.{int(stage) - 1}.layers.{index}.shortcut.{part}.{rest}"] = tensor
        else:
            raise ValueError(f"{name!r} is not a torchvision ResNet tensor name")
    return mapped


def load_r3m_state(path: str | Path) -> dict[str, torch.Tensor]:
    """The ResNet-50 of an R3M checkpoint, in transformers' names."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"R3M checkpoint not found: {path} (R3M's r3m_50/model.pt, downloaded yourself)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # a truncated or pickled-code file: say which file, not torch's internals
        raise ValueError(f"{path} is not a readable R3M checkpoint: {str(error).splitlines()[0]}") from error
    state = checkpoint.get("r3m", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state, Mapping):
        raise ValueError(f"{path}: expected a state dict (or {{'r3m': state_dict}}), got {type(checkpoint).__name__}")
    convnet = {k.removeprefix(R3M_PREFIX): v for k, v in state.items() if k.startswith(R3M_PREFIX)}
    if not convnet:
        raise ValueError(f"{path} holds no tensors under {R3M_PREFIX!r}: not an R3M checkpoint")
    return torchvision_to_transformers(convnet)
