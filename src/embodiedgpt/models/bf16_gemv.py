"""One bf16 row times a large bf16 matrix on x86 CPUs without bf16 units: a small AVX2 kernel of our own.

Decoding at paper size multiplies one row by every weight matrix at every token, so it should run at the memory's
speed. On a CPU without AMX or AVX512-BF16 it does not: PyTorch's bf16 matrix-vector product widens each weight to
fp32 in a loop that is slower than the memory (the 2-core AMD EPYC: torch.mv 18-21 GB/s where an fp32 sum reads
36; inductor's fused product 15-19). This kernel widens 16 weights of four rows at a time (a shift of their bits),
multiplies them with fp32 FMAs and sums in fp32 (25.8-32.6 GB/s there), then the result is rounded to bf16, as a
bf16 product is: the same values up to the order of summation. It is compiled with the host's C++ compiler at
first use (torch.utils.cpp_extension, cached on disk); where that fails, or off x86, `available()` is False and
callers keep torch.mv.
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

static inline __m256 widen(__m128i bits) {
  return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(bits), 16));
}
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
// `count` consecutive rows (1 to 4) of W (bf16 bits, `width` columns) times x (fp32) into y.
static inline void rows_times(const uint16_t* W, int64_t width, const float* x, float* y, int count) {
  __m256 low[4], high[4];
  for (int r = 0; r < 4; ++r) { low[r] = _mm256_setzero_ps(); high[r] = _mm256_setzero_ps(); }
  const int64_t body = width - width % 16;
  for (int64_t i = 0; i < body; i += 16) {
    const __m256 x0 = _mm256_loadu_ps(x + i), x1 = _mm256_loadu_ps(x + i + 8);
    for (int r = 0; r < count; ++r) {
      const __m256i w = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(W + r * width + i));
      low[r] = _mm256_fmadd_ps(widen(_mm256_castsi256_si128(w)), x0, low[r]);
      high[r] = _mm256_fmadd_ps(widen(_mm256_extracti128_si256(w, 1)), x1, high[r]);
    }
  }
  for (int r = 0; r < count; ++r) {
    float sum = total(_mm256_add_ps(low[r], high[r]));
    for (int64_t i = body; i < width; ++i) sum += widen_one(W[r * width + i]) * x[i];
    y[r] = sum;
  }
}
torch::Tensor bf16_matrix_times_row(torch::Tensor weight, torch::Tensor row) {
  TORCH_CHECK(weight.dim() == 2 && weight.is_contiguous() && weight.scalar_type() == at::kBFloat16);
  TORCH_CHECK(row.dim() == 1 && row.is_contiguous() && row.scalar_type() == at::kFloat);
  TORCH_CHECK(row.size(0) == weight.size(1));
  const int64_t rows = weight.size(0), width = weight.size(1);
  auto out = torch::empty({rows}, row.options());
  const uint16_t* W = reinterpret_cast<const uint16_t*>(weight.data_ptr<at::BFloat16>());
  const float* x = row.data_ptr<float>();
  float* y = out.data_ptr<float>();
  const int64_t groups = (rows + 3) / 4;
  at::parallel_for(0, groups, 16, [&](int64_t begin, int64_t end) {
    for (int64_t g = begin; g < end; ++g) {
      const int count = static_cast<int>(std::min<int64_t>(4, rows - 4 * g));
      rows_times(W + 4 * g * width, width, x, y + 4 * g, count);
    }
  });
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
            "embodiedgpt_bf16_gemv",
            cpp_sources=SOURCE,
            functions=["bf16_matrix_times_row"],
            extra_cflags=["-O3", "-mavx2", "-mfma", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
        )
    except Exception as error:  # a missing compiler or ninja: torch.mv serves instead
        warnings.warn(f"the AVX2 bf16 kernel could not be built ({error}); single bf16 rows use torch.mv", stacklevel=2)
        return None


def available() -> bool:
    return _extension() is not None


def matrix_times_row(weight: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
    """weight (O, I) bf16 @ row (I,) -> (O,) bf16, summed in fp32 (call only where `available()`)."""
    return _extension().bf16_matrix_times_row(weight.contiguous(), row.float().contiguous()).to(torch.bfloat16)


__all__ = ["available", "matrix_times_row"]
