"""fp32 linear layers through oneDNN on the CPUs where PyTorch's own fp32 path is the slow one.

PyTorch multiplies fp32 matrices on x86 CPUs with MKL, which on CPUs that are not Intel's takes a path of its
own: on the 2-core AVX-512 AMD EPYC (Zen 5) of this project's later sessions 79-87 GFLOP/s a thread for the demo
preset's products and for 2048 x 2048, where oneDNN, which PyTorch ships too (`mkldnn::_linear_pointwise`, the
operator inductor gives linear layers), runs the same products at 181-192 GFLOP/s. Both are fp32 arithmetic,
summed in different orders (tests/test_fp32_products.py: errors of the same size against fp64). So there, a linear
layer's fp32 product of at least MIN_ROWS rows goes through oneDNN, forward and backward (an autograd function
whose input gradient g W and weight gradient g^T x are oneDNN products too); everything else (bf16, autocast,
a few rows, other devices, Intel CPUs, compiled graphs) keeps F.linear.

`EMBODIEDGPT_FP32_PRODUCTS=mkl` keeps PyTorch's path everywhere (`onednn`: oneDNN on any x86 CPU that has it).
"""

from __future__ import annotations

import functools
import os
import threading
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from embodiedgpt import runinfo

MIN_ROWS = 16  # rows from which a product goes through oneDNN (fewer: the lean passes' row kernels, or F.linear)
CHOICES = ("auto", "mkl", "onednn")


@functools.cache
def onednn_preferred() -> bool:
    """Whether fp32 linear layers go through oneDNN here: `auto` (the default) on AVX-512 x86 CPUs that are not
    Intel's (measured there: 2.2x MKL); `EMBODIEDGPT_FP32_PRODUCTS` decides otherwise."""
    choice = os.environ.get("EMBODIEDGPT_FP32_PRODUCTS", "auto").strip().lower()
    if choice not in CHOICES:
        raise ValueError(f"EMBODIEDGPT_FP32_PRODUCTS={choice!r}: expected one of {', '.join(CHOICES)}")
    if choice == "mkl" or not runinfo.cpu_is_x86() or not torch.backends.mkldnn.is_available():
        return False
    if choice == "onednn":
        return True
    return torch.backends.cpu.get_cpu_capability() == "AVX512" and runinfo.cpu_vendor() != "GenuineIntel"


_THREAD = threading.local()


def match_openmp_threads() -> None:
    """Makes this thread's OpenMP team size torch's thread count. oneDNN runs as many OpenMP threads as the calling
    thread's own setting, and torch.set_num_threads sets it for the thread that calls it alone: in any other thread
    (a server's worker, the autograd of a data thread) oneDNN ran on every core (measured: a 2048 x 2048 product
    in a Python thread after torch.set_num_threads(1) in the main one kept two cores busy). MKL and PyTorch's own
    kernels read torch's count wherever they run."""
    wanted = torch.get_num_threads()
    if getattr(_THREAD, "threads", None) != wanted:
        torch.set_num_threads(wanted)  # the same count: sets the calling thread's OpenMP setting too
        _THREAD.threads = wanted


def _product(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """x (..., I) times weight (O, I) transposed, plus bias: oneDNN's fp32 product (strided operands accepted)."""
    match_openmp_threads()
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")


class _OneDnnLinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.with_bias = bias is not None
        return _product(x, weight, bias)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, weight = ctx.saved_tensors
        rows = grad.reshape(-1, grad.shape[-1])
        wants_x, wants_weight, wants_bias = ctx.needs_input_grad
        grad_x = _product(grad, weight.t(), None) if wants_x else None  # g W
        grad_weight = _product(rows.t(), x.reshape(-1, x.shape[-1]).t(), None) if wants_weight else None  # g^T x
        grad_bias = rows.sum(0) if ctx.with_bias and wants_bias else None
        return grad_x, grad_weight, grad_bias


def _dense_fp32_on_cpu(t: torch.Tensor) -> bool:
    return t.dtype == torch.float32 and t.device.type == "cpu" and t.layout == torch.strided


def through_onednn(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> bool:
    """Whether `linear` takes oneDNN for these operands."""
    return (
        all(t is None or _dense_fp32_on_cpu(t) for t in (x, weight, bias))
        and x.dim() >= 2
        and weight.dim() == 2
        and x.numel() // max(1, x.shape[-1]) >= MIN_ROWS
        and not torch.is_autocast_enabled("cpu")  # autocast's own cast of F.linear decides the dtype there
        and not torch.compiler.is_compiling()  # inductor picks its own kernels
        and onednn_preferred()
    )


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """F.linear(x, weight, bias), through oneDNN where `through_onednn` says so."""
    if not through_onednn(x, weight, bias):
        return F.linear(x, weight, bias)
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (x, weight, bias)):
        out: torch.Tensor = _OneDnnLinear.apply(x, weight, bias)
        return out
    return _product(x, weight, bias)


class Fp32Linear(nn.Linear):
    """nn.Linear whose products go through `linear`: the same parameters, state dict and initialisation."""

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        return linear(input, self.weight, self.bias)


PLAIN_LINEARS = (nn.Linear, Fp32Linear)  # the classes of a linear layer that is F.linear of its parameters


def route_linear_layers(module: nn.Module) -> int:
    """Makes every plain nn.Linear in `module` an Fp32Linear (their class only: parameters, hooks and state dict
    stay); returns how many."""
    count = 0
    for layer in module.modules():
        if type(layer) is nn.Linear:
            layer.__class__ = Fp32Linear
            count += 1
    return count


__all__ = [
    "MIN_ROWS",
    "PLAIN_LINEARS",
    "Fp32Linear",
    "linear",
    "match_openmp_threads",
    "onednn_preferred",
    "route_linear_layers",
    "through_onednn",
]
