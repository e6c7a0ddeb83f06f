"""The row kernels of a decoding step (models/row_kernels.py): one row times a bf16 or fp32 matrix against fp64
arithmetic, with its bias as F.linear adds it; RMSNorm and the adapter's prompt attention of one row against the
torch operations they replace (LlamaRMSNorm, PrefixAdapter.prompt_attention)."""

from __future__ import annotations

import platform
import shutil

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from transformers.models.llama.modeling_llama import LlamaRMSNorm

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.from_scratch import new_model
from embodiedgpt.models import lean_llama, row_kernels

X86 = platform.machine().lower() in ("x86_64", "amd64")
BUILDS = X86 and shutil.which("ninja") is not None and shutil.which("c++") is not None  # what load_inline needs


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
def test_the_kernel_builds_here() -> None:
    assert row_kernels.available()


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
def test_the_dot_product_instruction_is_built_in_where_the_cpu_has_it() -> None:
    built = row_kernels._extension().__name__
    assert built.endswith("_avx512bf16") == torch.cpu._is_avx512_bf16_supported()


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize(
    "rows, width",
    [(1, 1), (3, 17), (5, 33), (7, 16), (9, 48), (15, 31), (64, 4096), (11, 4099), (4097, 40), (13, 64), (4105, 32)],
)
def test_a_row_times_a_matrix_is_the_fp32_product_rounded_to_bf16(rows: int, width: int) -> None:
    """Every shape's tails (rows past a group of eight, columns past a block of 16) and the threads' groups; widths
    of a multiple of 32 take the dot-product instruction where the CPU has AVX512-BF16."""
    generator = torch.Generator().manual_seed(rows * width)
    weight = torch.randn(rows, width, generator=generator).bfloat16()
    row = torch.randn(width, generator=generator).bfloat16()
    exact = weight.double() @ row.double()
    got = row_kernels.linear_rows(row, weight)
    assert got.dtype == torch.bfloat16 and got.shape == (rows,)
    scale = weight.double().abs() @ row.double().abs()  # what fp32 rounding in the sum is relative to
    assert torch.all((got.double() - exact).abs() <= exact.abs() * 2**-8 + scale * 1e-6)


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize("rows, width", [(1, 1), (3, 17), (9, 48), (15, 31), (11, 4099), (4097, 40)])
def test_an_fp32_row_times_an_fp32_matrix_is_the_product_up_to_summation_order(rows: int, width: int) -> None:
    generator = torch.Generator().manual_seed(rows + width)
    weight, row = torch.randn(rows, width, generator=generator), torch.randn(width, generator=generator)
    exact = weight.double() @ row.double()
    got = row_kernels.linear_rows(row, weight)
    assert got.dtype == torch.float32 and got.shape == (rows,)
    scale = weight.double().abs() @ row.double().abs()
    assert torch.all((got.double() - exact).abs() <= scale * width * 2**-24)  # fp32 summation's bound
    assert not torch.equal(got, torch.zeros_like(got))


def test_the_lean_step_falls_back_to_torch_mv(monkeypatch: pytest.MonkeyPatch) -> None:
    layer = nn.Linear(48, 20, bias=True).bfloat16()
    x = torch.randn(1, 1, 48).bfloat16()
    monkeypatch.setattr(lean_llama, "MV_MIN_WEIGHTS", 0)
    monkeypatch.setattr(row_kernels, "available", lambda: False)
    fallback = lean_llama._linear(x, layer, few_rows=True)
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

        def linear_rows(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
            Counting.calls += 1
            return original.linear_rows(x, weight, bias)

    monkeypatch.setattr(row_kernels, "_extension", Counting)

    def step(hidden: torch.Tensor) -> torch.Tensor:
        return lean_llama._linear(hidden, layer, few_rows=True) * 2  # exact in bf16: the same values compiled

    eager = step(x)
    assert Counting.calls == 1
    torch._dynamo.reset()
    compiled = torch.compile(step, fullgraph=True)(x)
    assert torch.equal(compiled, eager)
    assert Counting.calls == 2  # the compiled graph ran the kernel once (through its operator), not a fallback


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_a_row_keeps_its_leading_shape_and_gets_the_bias_as_f_linear_adds_it(dtype) -> None:
    """The product rounded to the dtype, then the bias added and rounded again: a bf16 F.linear without bias, then
    `+ bias`, to the bit (the product's own rounding checked above)."""
    generator = torch.Generator().manual_seed(7)
    layer = nn.Linear(48, 20, bias=True).to(dtype)
    x = torch.randn(1, 1, 48, generator=generator).to(dtype)
    without = row_kernels.linear_rows(x, layer.weight)
    got = row_kernels.linear_rows(x, layer.weight, layer.bias)
    assert got.shape == without.shape == (1, 1, 20) and got.dtype == dtype
    assert torch.equal(got, without + layer.bias)
    torch.testing.assert_close(got, F.linear(x, layer.weight, layer.bias), rtol=1e-2, atol=1e-2)


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_rows_of_another_dtype_or_width_are_refused_by_name(dtype) -> None:
    weight = torch.randn(4, 8).to(dtype)
    other = torch.float32 if dtype == torch.bfloat16 else torch.bfloat16
    with pytest.raises(RuntimeError, match="contiguous rows of the weight's dtype"):
        row_kernels.linear_rows(torch.randn(8).to(other), weight)
    with pytest.raises(RuntimeError, match="rows of 8"):
        row_kernels.linear_rows(torch.randn(2, 7).to(dtype), weight)


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
@pytest.mark.parametrize("batch", [2, 3, 5, 7, 8])
def test_each_row_of_a_batch_gets_the_bits_it_gets_alone(dtype, batch) -> None:
    """A batch's decoding step and each of its rows on its own: the same products, norms and prompt attention to
    the bit (widths with a tail past the blocks of 16, rows past the groups of eight, a bias, grouped-query prompt
    heads; batches that the AVX-512 fp32 kernel takes four, three, two and one rows at a time)."""
    generator = torch.Generator().manual_seed(batch)
    layer = nn.Linear(83, 37, bias=True).to(dtype)
    x = torch.randn(batch, 1, 83, generator=generator).to(dtype)
    norm = torch.randn(83, generator=generator).to(dtype)
    q = torch.randn(batch, 4, 16, generator=generator).to(dtype)
    k, v = torch.randn(2, 4, 5, 16, generator=generator).to(dtype)
    gates = torch.randn(4, generator=generator)
    with torch.no_grad():
        together = (
            row_kernels.linear_rows(x, layer.weight, layer.bias),
            row_kernels.rms_norm_rows(x, norm, 1e-6),
            row_kernels.prompt_attention_rows(q, k, v, gates, 0.25),
        )
        alone = [
            (
                row_kernels.linear_rows(x[b], layer.weight, layer.bias),
                row_kernels.rms_norm_rows(x[b], norm, 1e-6),
                row_kernels.prompt_attention_rows(q[b : b + 1], k, v, gates, 0.25)[0],
            )
            for b in range(batch)
        ]
    for b, row in enumerate(alone):
        for whole, single in zip(together, row, strict=True):
            assert torch.equal(whole[b], single)
    torch.testing.assert_close(together[0], F.linear(x, layer.weight, layer.bias), rtol=2e-2, atol=2e-2)


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize("dtype, tolerance", [(torch.bfloat16, 0.0), (torch.float32, 1e-6)])
@pytest.mark.parametrize("width", [1, 7, 256, 4099])
def test_rms_norm_of_a_row_is_llama_rms_norm(dtype, tolerance, width) -> None:
    """bf16: the same bits (the mean square in fp32 differs in its last places only, which bf16 rounds away here);
    fp32: up to the order of the sum."""
    norm = LlamaRMSNorm(width, eps=1e-6).to(dtype)
    generator = torch.Generator().manual_seed(width)
    with torch.no_grad():
        norm.weight.copy_(torch.randn(width, generator=generator))
        row = (3 * torch.randn(width, generator=generator)).to(dtype)
        got, expected = row_kernels.rms_norm_rows(row, norm.weight, norm.variance_epsilon), norm(row)
    assert got.dtype == dtype and got.shape == (width,)
    torch.testing.assert_close(got, expected, rtol=tolerance, atol=tolerance)


@pytest.mark.skipif(not BUILDS, reason="an x86 kernel, built with a C++ compiler and ninja")
@pytest.mark.parametrize("dtype, tolerance", [(torch.bfloat16, 8e-3), (torch.float32, 1e-6)])
def test_the_prompt_attention_of_a_row_is_the_adapters(dtype, tolerance) -> None:
    """Against PrefixAdapter.prompt_attention's tensor operations, grouped-query heads and open gates of both signs."""
    config = EmbodiedGPTConfig.from_preset("tiny", language={"num_key_value_heads": 1})
    model = new_model(config, seed=3).to(dtype)
    adapter, lm = model.adapter, model.language_model
    attention = lm.model.layers[adapter.first_layer].self_attn
    generator = torch.Generator().manual_seed(5)
    with torch.no_grad():
        adapter.gates.copy_(torch.randn(adapter.gates.shape, generator=generator))
        heads, head_dim = lm.config.num_attention_heads, attention.head_dim
        q = torch.randn(1, heads, 1, head_dim, generator=generator).to(dtype)
        expected = adapter.prompt_attention(attention, 0, q)
        got = adapter.prompt_attention(attention, 0, q, few_rows=True)
    assert got.shape == expected.shape == (1, heads, 1, head_dim) and got.dtype == dtype
    assert not torch.equal(expected, torch.zeros_like(expected))
    torch.testing.assert_close(got, expected, rtol=tolerance, atol=tolerance)
