"""Building a model without paying for random weights that a checkpoint will replace."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


@contextmanager
def parameters_on_meta() -> Iterator[None]:
    """Modules built inside put their parameters on the meta device: no memory and no random initialisation
    (initialisers run on meta tensors for free). Buffers stay real, because checkpoints do not store all of them
    (rotary frequency tables, masks). Load weights with `load_state_dict(..., assign=True)` afterwards."""
    register = nn.Module.register_parameter

    def on_meta(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        register(module, name, param)
        if param is not None and not param.is_meta:
            module._parameters[name] = nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)

    nn.Module.register_parameter = on_meta  # type: ignore[method-assign,assignment]
    try:
        yield
    finally:
        nn.Module.register_parameter = register  # type: ignore[method-assign]


def meta_parameters(module: nn.Module) -> list[str]:
    """Names of the parameters that hold no data yet."""
    return [name for name, param in module.named_parameters() if param.is_meta]


def resolve_dtype(value: torch.dtype | str | None) -> torch.dtype | None:
    """A dtype as transformers takes it: a torch dtype, its name ("bfloat16", "bf16", "torch.float16"), or
    None / "auto" for the stored one."""
    if value is None or isinstance(value, torch.dtype):
        return value
    names = {"bf16": "bfloat16", "fp16": "float16", "half": "float16", "fp32": "float32", "float": "float32"}
    name = str(value).removeprefix("torch.")
    if name == "auto":
        return None
    dtype = getattr(torch, names.get(name, name), None)
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(
            f"dtype {value!r}: expected a floating dtype such as 'bfloat16', 'float16', 'float32' or 'auto'"
        )
    return dtype
