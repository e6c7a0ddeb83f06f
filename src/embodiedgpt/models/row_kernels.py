"""A decoding step's few rows on x86 CPUs: small AVX2 kernels of our own for its products, norms and prompt attention.

Decoding at paper size multiplies one row by every weight matrix at every token, so it should run at the memory's
speed. On a CPU without AMX or AVX512-BF16 it does not: PyTorch's bf16 matrix-vector product widens each weight to
fp32 in a loop that is slower than the memory (the 2-core AMD EPYC: torch.mv 18-21 GB/s where an fp32 sum reads 36;
inductor's fused product 15-19). The bf16 kernel widens 16 weights of eight rows at a time (a shift or a mask of
their bits, no shuffles), multiplies them with fp32 FMAs and sums in fp32 (1.10x and 1.31x the first version of it,
which widened four rows by shuffles, in two runs taking turns), then the result is rounded to bf16, as a bf16
product is: the same values up to the order of summation (where the CPU has AVX512-BF16, VDPBF16PS does the widening
and the FMAs of 32 weights in one instruction: 1.2-1.3x on the paper's matrices). One fp32 row fares no better
through PyTorch: F.linear on it read the demo preset's 29 decoding matrices at 14-18 GB/s (its own many-row kernels
at one row), the fp32 kernel here, the same loop without the widening, at 40 GB/s (1.5-2.7x F.linear on every shape
from 40 x 64 to 4096 x 4096, one run). At the demo's sizes a step is bound by dispatch instead, some 400 small
tensor operations of 3-7 us each: so LlamaRMSNorm and the adapter's prompt attention of a row are one call each here
too (eight and eleven operations before), with the roundings of the operations they replace. Up to a few rows (a
batch's step) share each call, every row getting the bits it gets alone (where the build has AVX-512, fp32 weights
are taken four rows at a time times up to four inputs, each load serving them all, and requested from memory ahead:
a batch's eight rows 2.9x as fast as one input at a time on the demo's matrices). All are compiled with the host's C++
compiler at first use (torch.utils.cpp_extension, cached on disk); where that fails, or off x86, `available()` is
False and callers keep torch's operations (torch.mv for a single bf16 row).
"""

from __future__ import annotations

import functools
import warnings
from typing import Any

import torch

from embodiedgpt import runinfo

SOURCE = r"""
#include <torch/extension.h>
#include <immintrin.h>
#include <ATen/Parallel.h>
#include <algorithm>
#include <cmath>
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
// A policy of `matrix_rows`: `rows<N, M>` multiplies N consecutive rows of W by M consecutive inputs (M up to
// INPUTS) into y, input m's sums at y + m * out_stride.
// The widening kernel above as one: one input at a time.
struct Widened {
  static constexpr int INPUTS = 1;
  template <int N, int M, typename Weight>
  static void rows(const Weight* W, int64_t width, const float* x, const float* body_x, int64_t, float* y) {
    rows_times<N>(W, width, x, body_x, y);
  }
};
#ifdef __AVX512F__
// fp32 weights where the build has AVX-512 (the AVX512-BF16 build): a 512-bit sum is, lane for lane, the widening
// kernel's two 256-bit ones (its low half the first, its high half the second) and is reduced as they are, so every
// product gets `rows_times`'s bits; four rows times up to four inputs at once, each weight load serving every input,
// and the rows PREFETCH ahead requested from memory while these are summed. A batch's eight rows: 2-3.5x the
// widening kernel (the demo preset's matrices and 4096 x 4096: 58-98 against 28-50 GFLOP/s, the prefetch most of it
// on the vocabulary's 32000 x 192, out of cache); one row 1.0-1.5x.
constexpr int PREFETCH = 16;  // rows ahead: 8-64 all about as fast, none 1.5-3x slower out of cache (one run)
static inline float total(__m512 z) {  // the widening kernel's total(first + second)
  const __m256 high = _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(z), 1));
  return total(_mm256_add_ps(_mm512_castps512_ps256(z), high));
}
template <int R, int M>
static inline void rows_times_inputs(const float* W, int64_t width, const float* x, int64_t out_stride, float* y) {
  __m512 sums[R][M];
  for (int r = 0; r < R; ++r)
    for (int m = 0; m < M; ++m) sums[r][m] = _mm512_setzero_ps();
  const int64_t body = width - width % 16;
  for (int64_t i = 0; i < body; i += 16) {
    __m512 w[R];
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      w[r] = _mm512_loadu_ps(W + r * width + i);
      _mm_prefetch(reinterpret_cast<const char*>(W + (PREFETCH + r) * width + i), _MM_HINT_T0);  // never faults
    }
#pragma GCC unroll 8
    for (int m = 0; m < M; ++m) {
      const __m512 xm = _mm512_loadu_ps(x + m * width + i);
#pragma GCC unroll 8
      for (int r = 0; r < R; ++r) sums[r][m] = _mm512_fmadd_ps(w[r], xm, sums[r][m]);
    }
  }
  for (int m = 0; m < M; ++m)
    for (int r = 0; r < R; ++r) {
      float sum = total(sums[r][m]);
      for (int64_t i = body; i < width; ++i) sum += one(W[r * width + i]) * x[m * width + i];
      y[m * out_stride + r] = sum;
    }
}
struct Wide512 {
  static constexpr int INPUTS = 4;
  template <int N, int M>
  static void rows(const float* W, int64_t width, const float* x, const float*, int64_t out_stride, float* y) {
    if constexpr (N % 4 == 0) {
      for (int r = 0; r < N; r += 4) rows_times_inputs<4, M>(W + r * width, width, x, out_stride, y + r);
    } else {
      rows_times_inputs<N, M>(W, width, x, out_stride, y);
    }
  }
};
using Fp32Rows = Wide512;
#else
using Fp32Rows = Widened;
#endif
#ifdef __AVX512BF16__
// Where the CPU has AVX512-BF16 (built only there): VDPBF16PS multiplies 32 bf16 weights of a row by 32 bf16
// inputs and adds each pair of (exact) products into 16 fp32 sums, one instruction for the widening kernel's
// loads, shifts, masks and FMAs: 1.28x its rate on the paper's large matrices (38-40 GB/s against 30-31, one run).
// The same values up to the order of summation (and denormals flushed, as the instruction does); rows of a width
// that is a multiple of 32 only.
struct DotBf16 {
  static constexpr int INPUTS = 1;
  template <int N, int M>
  static void rows(const uint16_t* W, int64_t width, const uint16_t* x, const uint16_t*, int64_t, float* y) {
    __m512 sums[N];
    for (int r = 0; r < N; ++r) sums[r] = _mm512_setzero_ps();
    for (int64_t i = 0; i < width; i += 32) {
      const __m512bh xv = (__m512bh)_mm512_loadu_si512(x + i);
#pragma GCC unroll 8
      for (int r = 0; r < N; ++r)
        sums[r] = _mm512_dpbf16_ps(sums[r], (__m512bh)_mm512_loadu_si512(W + r * width + i), xv);
    }
    for (int r = 0; r < N; ++r) y[r] = _mm512_reduce_add_ps(sums[r]);
  }
};
#endif
// Rows of W times inputs [m, inputs) (W, x, body_x and y at the first row), M at a time, then the rest fewer at a time.
template <typename Dot, int N, int M, typename Weight, typename Input>
static inline void times_inputs(const Weight* W, int64_t rows, int64_t width, int64_t m, int64_t inputs, const Input* x,
                                const Input* body_x, float* y) {
  for (; m + M <= inputs; m += M)
    Dot::template rows<N, M>(W, width, x + m * width, body_x + m * width, rows, y + m * rows);
  if constexpr (M > 1) times_inputs<Dot, N, M - 1>(W, rows, width, m, inputs, x, body_x, y);
}
// All rows of W times each of `inputs` rows x (inputs, width) into y (inputs, rows), by the `Dot` policy's kernel:
// W in groups of ROWS rows over the threads (the last rows one at a time), each group times every input in turn,
// so that a group is read from memory once and from the core's cache (or registers) for the inputs after the first.
// Every input's products are those of multiplying it alone: a row of a batch gets the same bits as on its own.
template <typename Dot, typename Weight, typename Input>
static void matrix_rows(const Weight* W, int64_t rows, int64_t width, int64_t inputs, const Input* x,
                        const Input* body_x, float* y) {
  const int64_t groups = (rows + ROWS - 1) / ROWS;
  at::parallel_for(0, groups, 8, [&](int64_t begin, int64_t end) {
    for (int64_t g = begin; g < end; ++g) {
      const int64_t first = ROWS * g, count = std::min<int64_t>(ROWS, rows - first);
      if (count == ROWS) {
        times_inputs<Dot, ROWS, Dot::INPUTS>(W + first * width, rows, width, 0, inputs, x, body_x, y + first);
      } else {
        for (int64_t r = first; r < first + count; ++r)
          times_inputs<Dot, 1, Dot::INPUTS>(W + r * width, rows, width, 0, inputs, x, body_x, y + r);
      }
    }
  });
}
// F.linear of a few rows: x (..., I), weight (O, I), bias (O,) or none, all bf16 or all fp32 -> (..., O) in that
// dtype: the products summed in fp32 and rounded to the dtype, then the bias added (and rounded), as a bf16
// F.linear without bias, then `+ bias`, rounds.
torch::Tensor linear_rows(torch::Tensor x, torch::Tensor weight, c10::optional<torch::Tensor> bias) {
  const auto dtype = weight.scalar_type();
  TORCH_CHECK(x.is_cpu() && weight.is_cpu() && (!bias || bias->is_cpu()), "linear_rows: CPU tensors");
  TORCH_CHECK(dtype == at::kBFloat16 || dtype == at::kFloat, "linear_rows: bf16 or fp32 weights, got ", dtype);
  TORCH_CHECK(weight.dim() == 2 && weight.is_contiguous(), "linear_rows: a contiguous (O, I) weight");
  TORCH_CHECK(x.scalar_type() == dtype && x.is_contiguous(), "linear_rows: contiguous rows of the weight's dtype");
  const int64_t rows = weight.size(0), width = weight.size(1);
  TORCH_CHECK(x.dim() >= 1 && x.size(-1) == width, "linear_rows: rows of ", width, ", got ", x.sizes());
  const int64_t inputs = x.numel() / width;
  std::vector<int64_t> shape = x.sizes().vec();
  shape.back() = rows;
  auto out = torch::empty(shape, x.options());
  if (dtype == at::kFloat) {
    const float* in = x.data_ptr<float>();
    float* y = out.data_ptr<float>();
    matrix_rows<Fp32Rows>(weight.data_ptr<float>(), rows, width, inputs, in, in, y);
    if (bias) {
      const float* b = bias->contiguous().data_ptr<float>();
      for (int64_t m = 0; m < inputs; ++m)
        for (int64_t r = 0; r < rows; ++r) y[m * rows + r] += b[r];
    }
    return out;
  }
  using B = at::BFloat16;
  const B* bits = x.data_ptr<B>();
  const uint16_t* W = reinterpret_cast<const uint16_t*>(weight.data_ptr<B>());
  std::vector<float> sums(inputs * rows);
#ifdef __AVX512BF16__
  if (width % 32 == 0) {
    const uint16_t* in = reinterpret_cast<const uint16_t*>(bits);
    matrix_rows<DotBf16>(W, rows, width, inputs, in, in, sums.data());
  } else
#endif
  {
    const int64_t count = inputs * width;
    // split: each block of 16 columns of a row, its evens then its odds (the bf16 weights' order in `sixteen`)
    std::vector<float> in(count), split(count);
    for (int64_t i = 0; i < count; ++i) in[i] = float(bits[i]);
    for (int64_t m = 0; m < inputs; ++m) {
      const float* row = in.data() + m * width;
      float* to = split.data() + m * width;
      for (int64_t i = 0; i + 16 <= width; i += 16)
        for (int j = 0; j < 8; ++j) { to[i + j] = row[i + 2 * j]; to[i + 8 + j] = row[i + 2 * j + 1]; }
    }
    matrix_rows<Widened>(W, rows, width, inputs, in.data(), split.data(), sums.data());
  }
  B* y = out.data_ptr<B>();
  const B* b = bias ? bias->contiguous().data_ptr<B>() : nullptr;
  for (int64_t i = 0; i < inputs * rows; ++i) y[i] = b ? B(float(B(sums[i])) + float(b[i % rows])) : B(sums[i]);
  return out;
}
// LlamaRMSNorm of a few rows (..., I) with the weight (I,), both bf16 or both fp32, in one pass instead of eight
// tensor operations: each row's mean square summed in fp32, the row times rsqrt(mean + eps) in fp32, then (bf16:
// rounded to bf16, as LlamaRMSNorm rounds before it scales) times the weight.
template <typename T>
static void rms_norm(const T* x, const T* w, int64_t inputs, int64_t n, double eps, T* y) {
  for (int64_t m = 0; m < inputs; ++m, x += n, y += n) {
    float squares = 0.f;
    for (int64_t i = 0; i < n; ++i) squares += float(x[i]) * float(x[i]);
    const float scale = 1.f / std::sqrt(squares / float(n) + float(eps));
    for (int64_t i = 0; i < n; ++i) y[i] = T(float(w[i]) * float(T(float(x[i]) * scale)));
  }
}
torch::Tensor rms_norm_rows(torch::Tensor x, torch::Tensor weight, double eps) {
  TORCH_CHECK(x.is_cpu() && weight.is_cpu(), "rms_norm_rows: CPU tensors");
  TORCH_CHECK(weight.dim() == 1 && x.dim() >= 1 && x.size(-1) == weight.size(0),
              "rms_norm_rows: rows of the weight's width");
  const auto dtype = x.scalar_type();
  TORCH_CHECK(weight.scalar_type() == dtype, "rms_norm_rows: rows of the weight's dtype");
  TORCH_CHECK(dtype == at::kFloat || dtype == at::kBFloat16, "rms_norm_rows: bf16 or fp32");
  x = x.contiguous(), weight = weight.contiguous();
  auto out = torch::empty_like(x);
  const int64_t n = weight.size(0), inputs = x.numel() / n;
  if (dtype == at::kFloat) {
    rms_norm(x.data_ptr<float>(), weight.data_ptr<float>(), inputs, n, eps, out.data_ptr<float>());
  } else {
    using B = at::BFloat16;
    rms_norm(x.data_ptr<B>(), weight.data_ptr<B>(), inputs, n, eps, out.data_ptr<B>());
  }
  return out;
}
// The prefix adapter's gated prompt attention of query rows: q (R, H, d), the prompts' keys and values (H, n, d),
// of one dtype, bf16 or fp32, and the layer's gates (H,) in fp32 -> tanh(gate) * softmax(q K^T * scale) V (R, H, d), as
// PrefixAdapter.prompt_attention computes it (each product summed in fp32 and rounded to the dtype, as a bf16
// matmul rounds; the softmax in fp32), in one call instead of a decoding step's eleven tensor operations a layer.
template <typename T>
static void prompt_attention(const T* q, const T* k, const T* v, const float* gates, int64_t rows, int64_t heads,
                             int64_t n, int64_t d, float scale, T* out) {
  std::vector<float> probs(n);
  for (int64_t h = 0; h < heads * rows; ++h) {  // (row, head) pairs; the keys and values are the head's
    const int64_t head = h % heads;
    const T* qh = q + h * d;
    float top = -INFINITY;
    for (int64_t j = 0; j < n; ++j) {
      const T* kj = k + (head * n + j) * d;
      float dot = 0.f;
      for (int64_t i = 0; i < d; ++i) dot += float(qh[i]) * float(kj[i]);
      probs[j] = float(T(float(T(dot)) * scale));
      top = std::max(top, probs[j]);
    }
    float sum = 0.f;
    for (int64_t j = 0; j < n; ++j) sum += probs[j] = std::exp(probs[j] - top);
    for (int64_t j = 0; j < n; ++j) probs[j] = float(T(probs[j] / sum));
    const float gate = float(T(std::tanh(gates[head])));  // tanh in fp32, then rounded: tanh(gate).to(q.dtype)
    for (int64_t i = 0; i < d; ++i) {
      float acc = 0.f;
      for (int64_t j = 0; j < n; ++j) acc += probs[j] * float(v[(head * n + j) * d + i]);
      out[h * d + i] = T(gate * float(T(acc)));
    }
  }
}
torch::Tensor prompt_attention_rows(torch::Tensor q, torch::Tensor k, torch::Tensor v, torch::Tensor gates,
                                    double scale) {
  TORCH_CHECK(q.is_cpu() && k.is_cpu() && v.is_cpu() && gates.is_cpu(), "prompt_attention_rows: CPU tensors");
  TORCH_CHECK(q.dim() == 3 && k.dim() == 3 && v.sizes() == k.sizes() && gates.dim() == 1,
              "prompt_attention_rows: q (R, H, d), k and v (H, n, d), gates (H,)");
  TORCH_CHECK(k.size(0) == q.size(1) && k.size(2) == q.size(2) && gates.size(0) == q.size(1),
              "prompt_attention_rows: q ", q.sizes(), " against k ", k.sizes(), " and gates ", gates.sizes());
  const auto dtype = q.scalar_type();
  TORCH_CHECK(k.scalar_type() == dtype && v.scalar_type() == dtype && gates.scalar_type() == at::kFloat,
              "prompt_attention_rows: q, k and v of one dtype, the gates in fp32");
  TORCH_CHECK(dtype == at::kFloat || dtype == at::kBFloat16, "prompt_attention_rows: bf16 or fp32");
  q = q.contiguous(), k = k.contiguous(), v = v.contiguous(), gates = gates.contiguous();
  auto out = torch::empty_like(q);
  const int64_t rows = q.size(0), heads = q.size(1), n = k.size(1), d = q.size(2);
  if (dtype == at::kFloat) {
    prompt_attention(q.data_ptr<float>(), k.data_ptr<float>(), v.data_ptr<float>(), gates.data_ptr<float>(), rows,
                     heads, n, d, float(scale), out.data_ptr<float>());
  } else {
    using B = at::BFloat16;
    prompt_attention(q.data_ptr<B>(), k.data_ptr<B>(), v.data_ptr<B>(), gates.data_ptr<float>(), rows, heads, n, d,
                     float(scale), out.data_ptr<B>());
  }
  return out;
}
"""


@functools.cache
def _extension() -> Any:
    """The compiled kernel, or None where it cannot be built here (the reason is warned once)."""
    avx2 = torch.backends.cpu.get_cpu_capability().startswith("AVX")  # AVX2 or AVX512: AVX2 is there
    if not runinfo.cpu_is_x86() or not avx2:
        return None
    from torch.utils.cpp_extension import load_inline

    dot_bf16 = torch.cpu._is_avx512_bf16_supported()  # the bf16 products' dot-product instruction (DotBf16)
    try:
        return load_inline(
            "embodiedgpt_row_kernels" + ("_avx512bf16" if dot_bf16 else ""),
            cpp_sources=SOURCE,
            functions=["linear_rows", "rms_norm_rows", "prompt_attention_rows"],
            extra_cflags=["-O3", "-mavx2", "-mfma", "-fopenmp", *(["-mavx512f", "-mavx512bf16"] if dot_bf16 else [])],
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


@torch.library.custom_op("embodiedgpt::linear_rows", mutates_args=())
def _operator(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """The kernels as one of torch's operators, so that a compiled decoding step calls them as one opaque node
    instead of breaking its graph there (eager calls skip it: its dispatch cost 30-140 us a call, measured)."""
    return _extension().linear_rows(x, weight, bias)


@_operator.register_fake
def _(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    return x.new_empty(*x.shape[:-1], weight.shape[0])


def linear_rows(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """F.linear(x, weight, bias) of a few rows x (..., I) -> (..., O), all bf16 or all fp32, the products summed in
    fp32, each row's the same bits as on its own (call only where `available()`)."""
    linear = _operator if torch.compiler.is_compiling() else _extension().linear_rows
    return linear(x.contiguous(), weight.contiguous(), bias)


def rms_norm_rows(x: torch.Tensor, weight: torch.Tensor, eps: float) -> torch.Tensor:
    """LlamaRMSNorm of a few rows x (..., I) with its weight (I,) of the same dtype, bf16 or fp32, in one call (eager
    only: a compiled step fuses the torch operations itself; call only where `available()`)."""
    return _extension().rms_norm_rows(x, weight, eps)


def prompt_attention_rows(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, gates: torch.Tensor, scale: float
) -> torch.Tensor:
    """The adapter's gated prompt attention of a few query rows: q (R, H, d) and the prompts' keys and values (H, n,
    d) of one dtype, bf16 or fp32, the layer's gates (H,) in fp32 before their tanh -> (R, H, d) in q's dtype (eager
    only, where `available()`)."""
    return _extension().prompt_attention_rows(q, k, v, gates, scale)


__all__ = ["available", "linear_rows", "prompt_attention_rows", "rms_norm_rows"]
