"""One row times a large bf16 or fp32 matrix on x86 CPUs: small AVX2 kernels of our own, for decoding steps.

Decoding at paper size multiplies one row by every weight matrix at every token, so it should run at the memory's
speed. On a CPU without AMX or AVX512-BF16 it does not: PyTorch's bf16 matrix-vector product widens each weight to
fp32 in a loop that is slower than the memory (the 2-core AMD EPYC: torch.mv 18-21 GB/s where an fp32 sum reads
36; inductor's fused product 15-19). The bf16 kernel widens 16 weights of eight rows at a time (a shift or a mask of
their bits, no shuffles), multiplies them with fp32 FMAs and sums in fp32 (1.10x and 1.31x the first version of
it, which widened four rows by shuffles, in two runs taking turns), then the result is rounded to bf16, as a bf16
product is: the same values up to the order of summation. One fp32 row fares no better through PyTorch: F.linear
on it read the demo preset's 29 decoding matrices at 14-18 GB/s (its own many-row kernels at one row), the fp32
kernel here, the same loop without the widening, at 40 GB/s (1.5-2.7x F.linear on every shape from 40 x 64 to
4096 x 4096, one run). Both are compiled with the host's C++ compiler at first use (torch.utils.cpp_extension,
cached on disk); where that fails, or off x86, `available()` is False and callers keep torch.mv (bf16) or
F.linear (fp32).
"""

from __future__ import annotations

import functools
import platform
import warnings
from typing import Any

import torch

SOURCE = r"""
#include <torch/extension.h>
#include <immintrin.h>
#include <ATen/Parallel.h>
#include <cstring>
#include <vector>

constexpr int ROWS = 8;  // rows a group: of 4, 8 and 12, eight read fastest (4: 9 % slower, 12: 5 %, one run)

static inline float total(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_hadd_ps(s, s);
  s = _mm_hadd_ps(s, s);
  return _mm_cvtss_f32(s);
}
static inline float widen_one(uint16_t bits) {
  uint32_t wide = uint32_t(bits) << 16;
  float value;
  std::memcpy(&value, &wide, 4);
  return value;
}
// 16 weights of a row as two vectors of 8 floats. bf16: each 32-bit lane of a 256-bit load holds an even column's
// bf16 in its low half and the next odd column's in its high half, so a shift widens the evens and a mask the
// odds, no shuffles (the row then meets them reordered: `body_x` below). fp32: the two halves, loaded.
static inline void sixteen(const uint16_t* w16, __m256& first, __m256& second) {
  const __m256i w = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(w16));
  first = _mm256_castsi256_ps(_mm256_slli_epi32(w, 16));
  second = _mm256_castsi256_ps(_mm256_and_si256(w, _mm256_set1_epi32(int(0xFFFF0000u))));
}
static inline void sixteen(const float* w32, __m256& first, __m256& second) {
  first = _mm256_loadu_ps(w32);
  second = _mm256_loadu_ps(w32 + 8);
}
static inline float one(uint16_t w) { return widen_one(w); }
static inline float one(float w) { return w; }
// N consecutive rows of W (`width` columns) times x into y: fp32 FMAs, summed in fp32. `body_x` is x as the
// weights' blocks of 16 come out of `sixteen` (bf16: each block's evens, then its odds; fp32: x itself). N is a
// compile-time constant so that the accumulators stay in registers.
template <int N, typename Weight>
static inline void rows_times(const Weight* W, int64_t width, const float* x, const float* body_x, float* y) {
  __m256 first[N], second[N];
  for (int r = 0; r < N; ++r) { first[r] = _mm256_setzero_ps(); second[r] = _mm256_setzero_ps(); }
  const int64_t body = width - width % 16;
  for (int64_t i = 0; i < body; i += 16) {
    const __m256 x_first = _mm256_loadu_ps(body_x + i), x_second = _mm256_loadu_ps(body_x + i + 8);
#pragma GCC unroll 8
    for (int r = 0; r < N; ++r) {
      __m256 w_first, w_second;
      sixteen(W + r * width + i, w_first, w_second);
      first[r] = _mm256_fmadd_ps(w_first, x_first, first[r]);
      second[r] = _mm256_fmadd_ps(w_second, x_second, second[r]);
    }
  }
  for (int r = 0; r < N; ++r) {
    float sum = total(_mm256_add_ps(first[r], second[r]));
    for (int64_t i = body; i < width; ++i) sum += one(W[r * width + i]) * x[i];
    y[r] = sum;
  }
}
// All rows, in groups of ROWS over the threads (the last rows one at a time).
template <typename Weight>
static void matrix_rows(const Weight* W, int64_t rows, int64_t width, const float* x, const float* body_x, float* y) {
  const int64_t groups = (rows + ROWS - 1) / ROWS;
  at::parallel_for(0, groups, 8, [&](int64_t begin, int64_t end) {
    for (int64_t g = begin; g < end; ++g) {
      const int64_t first = ROWS * g, count = std::min<int64_t>(ROWS, rows - first);
      if (count == ROWS) {
        rows_times<ROWS>(W + first * width, width, x, body_x, y + first);
      } else {
        for (int64_t r = first; r < first + count; ++r) rows_times<1>(W + r * width, width, x, body_x, y + r);
      }
    }
  });
}
// weight (O, I) bf16 or fp32, row (I,) fp32 -> (O,) fp32, summed in fp32.
torch::Tensor matrix_times_row(torch::Tensor weight, torch::Tensor row) {
  const bool bf16 = weight.scalar_type() == at::kBFloat16;
  TORCH_CHECK(weight.dim() == 2 && weight.is_contiguous() && (bf16 || weight.scalar_type() == at::kFloat));
  TORCH_CHECK(row.dim() == 1 && row.is_contiguous() && row.scalar_type() == at::kFloat);
  TORCH_CHECK(row.size(0) == weight.size(1));
  const int64_t rows = weight.size(0), width = weight.size(1);
  auto out = torch::empty({rows}, row.options());
  const float* x = row.data_ptr<float>();
  float* y = out.data_ptr<float>();
  if (!bf16) {
    matrix_rows(weight.data_ptr<float>(), rows, width, x, x, y);
    return out;
  }
  std::vector<float> split(width);  // each block of 16 columns: its evens, then its odds
  for (int64_t i = 0; i + 16 <= width; i += 16)
    for (int j = 0; j < 8; ++j) { split[i + j] = x[i + 2 * j]; split[i + 8 + j] = x[i + 2 * j + 1]; }
  matrix_rows(reinterpret_cast<const uint16_t*>(weight.data_ptr<at::BFloat16>()), rows, width, x, split.data(), y);
  return out;
}
"""


@functools.cache
def _extension() -> Any:
    """The compiled kernel, or None where it cannot be built here (the reason is warned once)."""
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    if not x86 or not torch.backends.cpu.get_cpu_capability().startswith("AVX"):  # AVX2 or AVX512: AVX2 is there
        return None
    from torch.utils.cpp_extension import load_inline

    try:
        return load_inline(
            "embodiedgpt_row_kernels",
            cpp_sources=SOURCE,
            functions=["matrix_times_row"],
            extra_cflags=["-O3", "-mavx2", "-mfma", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
        )
    except Exception as error:  # a missing compiler or ninja: torch.mv or F.linear serve instead
        warnings.warn(
            f"the AVX2 row kernels could not be built ({error}); single rows use torch.mv (bf16) or F.linear",
            stacklevel=2,
        )
        return None


@torch.compiler.assume_constant_result  # a compiled step decides it once, when traced, instead of breaking there
def available() -> bool:
    return _extension() is not None


@torch.library.custom_op("embodiedgpt::matrix_times_row", mutates_args=())
def _operator(weight: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
    """The kernels as one of torch's operators, so that a compiled decoding step calls them as one opaque node
    instead of breaking its graph there (eager calls skip it: its dispatch cost 30-140 us a call, measured)."""
    return _extension().matrix_times_row(weight, row)


@_operator.register_fake
def _(weight: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
    return row.new_empty(weight.shape[0])


def matrix_times_row(weight: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
    """weight (O, I) bf16 or fp32 @ row (I,) -> (O,) in the weight's dtype, summed in fp32 (call only where
    `available()`)."""
    multiply = _operator if torch.compiler.is_compiling() else _extension().matrix_times_row
    return multiply(weight.contiguous(), row.float().contiguous()).to(weight.dtype)


__all__ = ["available", "matrix_times_row"]
