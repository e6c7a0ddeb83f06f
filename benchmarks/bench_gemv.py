"""One bf16 row times the paper's LLaMA matrices (models/row_kernels.py against torch.mv, its fallback), the way a
paper-size decoding step multiplies them: GB/s of weights read, the two taking turns over the same matrices so that
this machine's drift (a quarter within minutes on a shared VM) falls on both alike.

    python benchmarks/bench_gemv.py [--layers 4] [--rounds 12]

The matrices are those of `--layers` decoder layers (q, k, v, o 4096 x 4096; gate, up 11008 x 4096; down
4096 x 11008: 0.40 GB a layer), more than any cache holds.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from embodiedgpt.models import row_kernels
from embodiedgpt.runinfo import cpu_name

LAYER = [(4096, 4096)] * 4 + [(11008, 4096)] * 2 + [(4096, 11008)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=12)
    args = parser.parse_args()
    if not row_kernels.available():
        parser.error("the AVX2 kernel does not build here (an x86 CPU, a C++ compiler and ninja are needed)")
    generator = torch.Generator().manual_seed(0)
    matrices = [torch.randn(shape, generator=generator).bfloat16() for _ in range(args.layers) for shape in LAYER]
    rows = {width: torch.randn(width, generator=generator).bfloat16() for _, width in LAYER}
    paths = {"torch.mv": torch.mv, "AVX2 kernel": lambda matrix, row: row_kernels.linear_rows(row, matrix)}
    for matrix in matrices[: len(LAYER)]:  # the same product, up to the order of the sums
        exact = matrix.double() @ rows[matrix.shape[1]].double()
        for multiply in paths.values():
            assert (multiply(matrix, rows[matrix.shape[1]]).double() - exact).abs().max() <= exact.abs().max() * 0.02
    read = sum(m.numel() * m.element_size() for m in matrices)
    rates: dict[str, list[float]] = {name: [] for name in paths}
    for _ in range(args.rounds):
        for name, multiply in paths.items():
            start = time.perf_counter()
            for matrix in matrices:
                multiply(matrix, rows[matrix.shape[1]])
            rates[name].append(read / (time.perf_counter() - start) / 1e9)
    baseline = statistics.median(rates["torch.mv"])
    print(f"one bf16 row times {len(matrices)} matrices ({read / 1e9:.2f} GB), {args.rounds} rounds taking turns, "
          f"{torch.get_num_threads()} threads, on {cpu_name()}")  # fmt: skip
    print("| product | GB/s (median) | GB/s (range) | against torch.mv |\n|---|---:|---:|---:|")
    for name, values in rates.items():
        median = statistics.median(values)
        print(f"| {name} | {median:.1f} | {min(values):.1f}-{max(values):.1f} | {median / baseline:.2f}x |")


if __name__ == "__main__":
    main()
