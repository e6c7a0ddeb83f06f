"""One bf16 row times the paper's LLaMA matrices (models/row_kernels.py against torch.mv, its fallback), the way a
paper-size decoding step multiplies them: GB/s of weights read, the two taking turns over the same matrices so that
this machine's drift (a quarter within minutes on a shared VM) falls on both alike.

    python benchmarks/bench_gemv.py [--layers 4] [--rounds 12]
    python benchmarks/bench_gemv.py --batch-rows 8    # a batched decoding step of the demo preset, fp32

The matrices are those of `--layers` decoder layers (q, k, v, o 4096 x 4096; gate, up 11008 x 4096; down
4096 x 11008: 0.40 GB a layer), more than any cache holds. With `--batch-rows R`: R fp32 rows (the server's batch
of R replies at a decoding step) times the demo preset's decoding matrices (4 layers 192 wide and the 32002-token
vocabulary, one thread, as the server runs), the row kernel against F.linear, in GFLOP/s.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from embodiedgpt.models import row_kernels
from embodiedgpt.runinfo import cpu_name

LAYER = [(4096, 4096)] * 4 + [(11008, 4096)] * 2 + [(4096, 11008)]
DEMO_STEP = ([(192, 192)] * 4 + [(768, 192)] * 2 + [(192, 768)]) * 4 + [(32002, 192)]


def rates_in_turns(paths: dict[str, Callable[[], object]], work: float, rounds: int) -> dict[str, list[float]]:
    """Each path's rate (`work` per second) in each of `rounds` rounds, the paths taking turns within a round."""
    rates: dict[str, list[float]] = {name: [] for name in paths}
    for _ in range(rounds):
        for name, run in paths.items():
            start = time.perf_counter()
            run()
            rates[name].append(work / (time.perf_counter() - start))
    return rates


def print_rates(title: str, unit: str, rates: dict[str, list[float]], baseline: str) -> None:
    print(title)
    print(f"| product | {unit} (median) | {unit} (range) | against {baseline} |\n|---|---:|---:|---:|")
    against = statistics.median(rates[baseline])
    for name, values in rates.items():
        median = statistics.median(values)
        print(f"| {name} | {median:.1f} | {min(values):.1f}-{max(values):.1f} | {median / against:.2f}x |")


def batch_rows(rows: int, rounds: int) -> None:
    """The kernel's rate on a batched step's few fp32 rows, against F.linear (what a batch would use without it)."""
    torch.set_num_threads(1)
    generator = torch.Generator().manual_seed(0)
    matrices = [torch.randn(shape, generator=generator) for shape in DEMO_STEP]
    inputs = {width: torch.randn(rows, width, generator=generator) for _, width in DEMO_STEP}
    for matrix in matrices[-1:] + matrices[:7]:
        x = inputs[matrix.shape[1]]
        assert torch.allclose(row_kernels.linear_rows(x, matrix), x @ matrix.T, rtol=1e-4, atol=1e-4)

    def step(multiply: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> Callable[[], None]:
        def five_steps() -> None:
            for _ in range(5):
                for matrix in matrices:
                    multiply(inputs[matrix.shape[1]], matrix)

        return five_steps

    paths = {"F.linear": step(torch.nn.functional.linear), "row kernel": step(row_kernels.linear_rows)}
    gflop = 5 * 2 * rows * sum(m.numel() for m in matrices) / 1e9
    title = f"{rows} fp32 rows times the demo preset's {len(matrices)} decoding matrices, {rounds} rounds taking turns"
    print_rates(f"{title}, 1 thread, on {cpu_name()}", "GFLOP/s", rates_in_turns(paths, gflop, rounds), "F.linear")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--batch-rows", type=int, metavar="R", help="R fp32 rows times the demo's matrices instead")
    args = parser.parse_args()
    if not row_kernels.available():
        parser.error("the AVX2 kernel does not build here (an x86 CPU, a C++ compiler and ninja are needed)")
    if args.batch_rows is not None:
        if not 1 <= args.batch_rows <= 64:
            parser.error(f"--batch-rows {args.batch_rows}: expected 1 to 64 rows")
        batch_rows(args.batch_rows, args.rounds)
        return
    generator = torch.Generator().manual_seed(0)
    matrices = [torch.randn(shape, generator=generator).bfloat16() for _ in range(args.layers) for shape in LAYER]
    rows = {width: torch.randn(width, generator=generator).bfloat16() for _, width in LAYER}
    products = {"torch.mv": torch.mv, "AVX2 kernel": lambda matrix, row: row_kernels.linear_rows(row, matrix)}
    for matrix in matrices[: len(LAYER)]:  # the same product, up to the order of the sums
        exact = matrix.double() @ rows[matrix.shape[1]].double()
        for multiply in products.values():
            assert (multiply(matrix, rows[matrix.shape[1]]).double() - exact).abs().max() <= exact.abs().max() * 0.02
    paths = {
        name: (lambda multiply=multiply: [multiply(m, rows[m.shape[1]]) for m in matrices])
        for name, multiply in products.items()
    }
    read = sum(m.numel() * m.element_size() for m in matrices) / 1e9
    title = f"one bf16 row times {len(matrices)} matrices ({read:.2f} GB), {args.rounds} rounds taking turns"
    threads = f"{torch.get_num_threads()} threads, on {cpu_name()}"
    print_rates(f"{title}, {threads}", "GB/s", rates_in_turns(paths, read, args.rounds), "torch.mv")


if __name__ == "__main__":
    main()
