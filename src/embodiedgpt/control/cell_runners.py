"""Where a benchmark's cells run: one after another in this process, in `workers` local processes, or as Ray
tasks on an existing cluster. Every runner writes the same resumable cell folders (a cell is done once its
result.json exists), so a run can be killed and resumed under another runner, and the results are gathered from
the folders as before. Workers are spawned (never forked: simulators and OpenGL do not survive a fork) and each
takes an equal share of the machine's cores for its torch threads."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

if TYPE_CHECKING:
    from embodiedgpt.control.benchmark import BenchmarkConfig, Cell

RUNNERS = ("local", "ray")
RunCell = Callable[["BenchmarkConfig", "Cell", Path], str]  # returns why the cell was skipped ("" when it ran)


def interleaved(cells: Sequence[Cell]) -> list[Cell]:
    """Cells ordered so that those in flight together share no feature cache: the first demonstration count and
    seed of every variant and task come first, so later cells find their demonstrations' features cached."""
    return sorted(cells, key=lambda c: (c.demos, c.seed, c.view, c.variant, c.task))


def _threads(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // workers)


def _in_worker(threads: int, job: RunCell, config: BenchmarkConfig, cell: Cell, out: Path) -> str:
    import torch

    torch.set_num_threads(threads)
    return job(config, cell, out)


def run_cells(
    job: RunCell,
    config: BenchmarkConfig,
    todo: Sequence[Cell],
    out: Path,
    *,
    workers: int = 1,
    runner: str = "local",
    progress: bool = True,
) -> dict[str, str]:
    """Runs `job` on every cell of `todo`; returns {variant: why it was skipped} for variants that could not run."""
    if runner not in RUNNERS:
        raise ValueError(f"runner {runner!r}: expected one of {', '.join(RUNNERS)}")
    if workers < 1:
        raise ValueError(f"workers {workers}: expected at least 1")
    ordered = interleaved(todo)
    skipped: dict[str, str] = {}
    bar = tqdm(total=len(ordered), desc="cells", disable=not progress)

    def done(cell: Cell, why: str) -> None:
        if why:
            skipped[cell.variant] = why
        bar.update(1)

    if runner == "ray":
        for cell, why in zip(ordered, _on_ray(job, config, ordered, out), strict=True):
            done(cell, why)
    elif workers == 1:
        for cell in ordered:
            done(cell, job(config, cell, out))
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            futures = [(cell, pool.submit(_in_worker, _threads(workers), job, config, cell, out)) for cell in ordered]
            for cell, future in futures:
                done(cell, future.result())
    bar.close()
    return skipped


def _on_ray(job: RunCell, config: BenchmarkConfig, cells: Sequence[Cell], out: Path) -> list[str]:
    """Each cell a Ray task (one CPU each) on the cluster `ray.init()` finds, or on a local one it starts."""
    try:
        import ray
    except ImportError as error:
        raise ImportError("--runner ray needs Ray: pip install 'ray[default]'") from error
    if not ray.is_initialized():
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    task: Any = ray.remote(num_cpus=1)(_in_worker)
    return list(ray.get([task.remote(1, job, config, cell, out) for cell in cells]))
