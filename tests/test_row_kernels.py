"""The AVX2 kernels for one row times a bf16 or fp32 matrix (models/row_kernels.py) against fp64 arithmetic."""

from __future__ import annotations

import platform
import shutil

import pytest
import torch
from torch import nn

from embodiedgpt.models import lean_llama, row_kernels

X86 = platform.machine().lower() in ("x86_64", "amd64")
BUILDS = X86 and shutil.which("ninja") is not None and shutil.which("c++") is not None  # what load_inline needs


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
def test_the_kernel_builds_here() -> None:
    assert row_kernels.available()


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize(
    "rows, width", [(1, 1), (3, 17), (5, 33), (7, 16), (9, 48), (15, 31), (64, 4096), (11, 4099), (4097, 40)]
)
def test_a_row_times_a_matrix_is_the_fp32_product_rounded_to_bf16(rows: int, width: int) -> None:
    """Every shape's tails (rows past a group of eight, columns past a block of 16) and the threads' groups."""
    generator = torch.Generator().manual_seed(rows * width)
    weight = torch.randn(rows, width, generator=generator).bfloat16()
    row = torch.randn(width, generator=generator).bfloat16()
    exact = weight.double() @ row.double()
    got = row_kernels.matrix_times_row(weight, row)
    assert got.dtype == torch.bfloat16 and got.shape == (rows,)
    scale = weight.double().abs() @ row.double().abs()  # what fp32 rounding in the sum is relative to
    assert torch.all((got.double() - exact).abs() <= exact.abs() * 2**-8 + scale * 1e-6)


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize("rows, width", [(1, 1), (3, 17), (9, 48), (15, 31), (11, 4099), (4097, 40)])
def test_an_fp32_row_times_an_fp32_matrix_is_the_product_up_to_summation_order(rows: int, width: int) -> None:
    generator = torch.Generator().manual_seed(rows + width)
    weight, row = torch.randn(rows, width, generator=generator), torch.randn(width, generator=generator)
    exact = weight.double() @ row.double()
    got = row_kernels.matrix_times_row(weight, row)
    assert got.dtype == torch.float32 and got.shape == (rows,)
    scale = weight.double().abs() @ row.double().abs()
    assert torch.all((got.double() - exact).abs() <= scale * width * 2**-24)  # fp32 summation's bound
    assert not torch.equal(got, torch.zeros_like(got))


def test_the_lean_step_falls_back_to_torch_mv(monkeypatch: pytest.MonkeyPatch) -> None:
    layer = nn.Linear(48, 20, bias=True).bfloat16()
    x = torch.randn(1, 1, 48).bfloat16()
    monkeypatch.setattr(lean_llama, "MV_MIN_WEIGHTS", 0)
    monkeypatch.setattr(row_kernels, "available", lambda: False)
    fallback = lean_llama._linear(x, layer, mv=True)
    assert torch.equal(fallback, (torch.mv(layer.weight, x.reshape(-1)) + layer.bias).view(1, 1, 20))


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_a_compiled_step_calls_the_kernel_inside_one_graph(monkeypatch: pytest.MonkeyPatch, dtype) -> None:
    """fullgraph=True fails on any graph break: the availability check and the kernel both trace."""
    layer = nn.Linear(64, 40, bias=False).to(dtype).requires_grad_(False)  # a bias would round once, fused
    x = torch.randn(1, 1, 64).to(dtype)
    original = row_kernels._extension()

    class Counting:  # the extension, counting its products
        calls = 0

        def matrix_times_row(self, weight: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
            Counting.calls += 1
            return original.matrix_times_row(weight, row)

    monkeypatch.setattr(row_kernels, "_extension", Counting)

    def step(hidden: torch.Tensor) -> torch.Tensor:
        return lean_llama._linear(hidden, layer, mv=True) * 2  # exact in bf16: the same values compiled

    eager = step(x)
    assert Counting.calls == 1
    torch._dynamo.reset()
    compiled = torch.compile(step, fullgraph=True)(x)
    assert torch.equal(compiled, eager)
    assert Counting.calls == 2  # the compiled graph ran the kernel once (through its operator), not a fallback
