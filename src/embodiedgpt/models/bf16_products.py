"""bf16 matrix products of many rows through fp32 kernels, on CPUs without bf16 units.

On a CPU without AMX or AVX512-BF16, PyTorch's bf16 matrix products of many rows run far below its fp32 ones:
86 rows by a 256 x 688 matrix took 4.5 ms in bf16 and 0.53 ms through fp32 on the 2-core AMD EPYC (3.4-8.6x for
the demo's products of 86 rows; with 8 rows about even, a single row faster in bf16: README, Performance). A
bf16 product multiplies bf16 values, accumulates in fp32 and rounds the result to bf16; so does this, with the
inputs widened (exactly) to fp32 for the fp32 kernel and the result rounded to bf16: the same values up to the
order of summation. The weights stay bf16 in memory.

`bf16_products_in_fp32()` is a no-op where the CPU has bf16 units, with gradients, or on other devices' tensors.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

from embodiedgpt.runinfo import cpu_bf16_in_hardware

MIN_ROWS = 16  # rows of the left operand from which a product goes through fp32 (8 rows: about even, measured)
_PRODUCTS = frozenset(
    {F.linear, torch.matmul, torch.Tensor.matmul, torch.Tensor.__matmul__, torch.mm, torch.addmm, torch.bmm,
     torch.baddbmm}
)  # fmt: skip
_CONVOLUTIONS = frozenset({F.conv2d, F.conv3d})


@functools.cache
def cpu_without_bf16_units() -> bool:
    """No AMX and no AVX512-BF16 (models/lean_llama.py's single rows ask too)."""
    return not cpu_bf16_in_hardware()


def bf16_on_cpu(value: Any) -> bool:
    """Whether `value` is a bf16 tensor on the CPU."""
    return isinstance(value, torch.Tensor) and value.dtype == torch.bfloat16 and value.device.type == "cpu"


def _widened(value: Any) -> Any:
    return value.float() if bf16_on_cpu(value) else value


class _Fp32Products(TorchFunctionMode):
    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if _through_fp32(func, args):
            out = func(*map(_widened, args), **{name: _widened(value) for name, value in kwargs.items()})
            return out.to(torch.bfloat16)
        return func(*args, **kwargs)


_ADDED_TO = frozenset({torch.addmm, torch.baddbmm})  # their first argument is what the product is added to


def _through_fp32(func: Any, args: tuple) -> bool:
    if func in _CONVOLUTIONS:
        return bool(args) and bf16_on_cpu(args[0])
    if func not in _PRODUCTS:
        return False
    left: Any = args[1] if func in _ADDED_TO and len(args) > 1 else (args[0] if args else None)
    return bf16_on_cpu(left) and left.dim() >= 2 and left.numel() // left.shape[-1] >= MIN_ROWS


@contextmanager
def bf16_products_in_fp32(enabled: bool = True) -> Iterator[None]:
    """Within: bf16 CPU matrix products of at least MIN_ROWS rows, and convolutions, run through fp32 kernels,
    when `enabled`, without gradients, on a CPU without bf16 units."""
    if not enabled or torch.is_grad_enabled() or not cpu_without_bf16_units():
        yield
        return
    with _Fp32Products():
        yield
