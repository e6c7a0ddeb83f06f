"""Tables and plots of evaluation results."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from embodiedgpt.control.evaluate import EvalResult
from embodiedgpt.fileio import write_text_atomic
from embodiedgpt.plots import grouped_bars


def success_table(results: Sequence[EvalResult]) -> str:
    """A Markdown table: one row per task and camera."""
    lines = ["| suite | task | camera | episodes | success | success at end |", "|---|---|---|---|---|---|"]
    for r in results:
        lines.append(
            f"| {r.suite} | {r.task} | {r.camera} | {len(r.episodes)} | {100 * r.success_rate:.0f} % "
            f"| {100 * r.success_rate_at_end:.0f} % |"
        )
    return "\n".join(lines)


def success_bar_chart(results: Sequence[EvalResult], path: str | Path, title: str = "Success rate") -> Path:
    """Grouped bars: tasks along x, one bar per camera, success rate in percent."""
    series: dict[str, dict[str, float]] = {}
    for r in results:
        series.setdefault(r.camera, {})[r.task] = 100 * r.success_rate
    return grouped_bars(list(dict.fromkeys(r.task for r in results)), series, path, title, "camera")


def benchmark_table(rows: list[dict[str, Any]], suite: str) -> tuple[str, str]:
    """The paper's Table 2 layout: a row per variant, a column per number of demonstrations, each cell the mean
    test success (percent) over tasks x views x seeds with its 95 % bootstrap interval over resets and seeds (the
    checkpoint chosen on validation resets, evaluated once on separate test resets); the chosen checkpoint's
    validation success in brackets. (Markdown, CSV)"""
    demos = sorted({r["demos"] for r in rows})
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    test, chosen = summarise(rows, "test_success"), summarise(rows, "best_success")
    header = "| method | " + " | ".join(f"{suite} ({n} demos)" for n in demos) + " |"
    lines = [header, "|---|" + "---|" * len(demos)]
    csv = ["method,demos,test_mean,test_ci_low,test_ci_high,test_std,validation_mean,validation_std,cells,resets"]
    for name in variants:
        cells = []
        for n in demos:
            if (name, n) not in test:
                cells.append("-")
                continue
            group = [r for r in rows if r["variant"] == name and r["demos"] == n]
            (tm, ts, count), (vm, vs, _) = test[(name, n)], chosen[(name, n)]
            low, high = bootstrap_interval(per_task_rows(group))  # a multitask cell: a stratum per task
            resets = sum(len(r.get("test_episodes") or [0]) for r in group)
            cells.append(f"{100 * tm:.1f} [{100 * low:.1f}, {100 * high:.1f}] ({100 * vm:.1f})")
            csv.append(f"{name},{n},{tm:.4f},{low:.4f},{high:.4f},{ts:.4f},{vm:.4f},{vs:.4f},{count},{resets}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", "\n".join(csv) + "\n"


def bootstrap_interval(
    rows: Sequence[dict[str, Any]], level: float = 0.95, samples: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """The `level` percentile interval of the mean test success, by a two-stage bootstrap: seeds (cells) drawn
    with replacement within each task and view, then each drawn cell's test resets with replacement. Rows without
    per-reset outcomes count as one reset of their success rate."""
    rng = np.random.default_rng(seed)
    strata: dict[tuple[str, str], list[np.ndarray]] = {}
    for row in rows:
        outcomes = np.asarray(row.get("test_episodes") or [row["test_success"]], dtype=np.float64)
        strata.setdefault((row["task"], row["view"]), []).append(outcomes)
    means = np.empty(samples)
    for k in range(samples):
        drawn = []
        for cells in strata.values():
            for pick in rng.integers(0, len(cells), len(cells)):
                cell = cells[pick]
                drawn.append(cell[rng.integers(0, len(cell), len(cell))])
        means[k] = np.concatenate(drawn).mean()
    tail = 100 * (1 - level) / 2
    return float(np.percentile(means, tail)), float(np.percentile(means, 100 - tail))


PER_TASK_HEADING = "Per task (one policy for all of them; only the plan says which task):"


def per_task_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows with a multitask cell split into one row per task it was evaluated on (its outcomes there)."""
    split: list[dict[str, Any]] = []
    for row in rows:
        outcomes = row.get("per_task")
        if outcomes is None:
            split.append(row)
        else:
            split += [row | {"task": task, "test_episodes": won, "test_success": float(np.mean(won))}
                      for task, won in outcomes.items()]  # fmt: skip
    return split


def per_task_table(rows: Sequence[dict[str, Any]]) -> str:
    """A row per variant and number of demonstrations, a column per task: mean test success with its 95 %
    bootstrap interval (for a multitask policy: how it does on each of its tasks)."""
    split = per_task_rows(rows)
    tasks = list(dict.fromkeys(r["task"] for r in split))
    lines = ["| method | demos | " + " | ".join(tasks) + " |", "|---|---|" + "---|" * len(tasks)]
    for name, n in dict.fromkeys((r["variant"], r["demos"]) for r in split):
        cells = []
        for task in tasks:
            group = [r for r in split if (r["variant"], r["demos"], r["task"]) == (name, n, task)]
            low, high = bootstrap_interval(group) if group else (0.0, 0.0)
            mean = 100 * float(np.mean([r["test_success"] for r in group])) if group else None
            cells.append("-" if mean is None else f"{mean:.1f} [{100 * low:.1f}, {100 * high:.1f}]")
        lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def summarise(rows: list[dict[str, Any]], key: str) -> dict[tuple[str, int], tuple[float, float, int]]:
    """(variant, demos) -> (mean, std, count) of `key` over tasks x views x seeds."""
    groups: dict[tuple[str, int], list[float]] = {}
    for row in rows:
        groups.setdefault((row["variant"], row["demos"]), []).append(row[key])
    return {k: (float(np.mean(v)), float(np.std(v)), len(v)) for k, v in groups.items()}


def write_benchmark_report(report: dict[str, Any], out: Path) -> None:
    """table.md, table.csv, success_<suite>_<n>demos.png per number of demonstrations (figures 5-6: a cluster per
    task, a bar per variant, the mean over views and seeds with its 95 % bootstrap interval), and the rollouts of
    the best and worst cell."""
    rows, suite = report["cells"], report["config"]["suite"]
    if not rows:
        return
    markdown, csv = benchmark_table(rows, suite)
    if any("per_task" in r for r in rows):  # one policy for every task: how it does on each
        markdown += f"\n{PER_TASK_HEADING}\n\n" + per_task_table(rows)
    notes = [f"- skipped {name}: {why}" for name, why in report.get("skipped", {}).items()]
    write_text_atomic(out / "table.md", markdown + ("\n" + "\n".join(notes) + "\n" if notes else ""))
    write_text_atomic(out / "table.csv", csv)
    split = per_task_rows(rows)
    tasks = list(dict.fromkeys(r["task"] for r in split))
    for n in sorted({r["demos"] for r in split}):
        chosen = [r for r in split if r["demos"] == n]
        means: dict[str, dict[str, float]] = {}
        spread: dict[str, dict[str, tuple[float, float]]] = {}
        for name in dict.fromkeys(r["variant"] for r in chosen):
            for task in tasks:
                group = [r for r in chosen if r["variant"] == name and r["task"] == task]
                if group:
                    means.setdefault(name, {})[task] = 100 * float(np.mean([r["test_success"] for r in group]))
                    low, high = bootstrap_interval(group)
                    spread.setdefault(name, {})[task] = (100 * low, 100 * high)
        title = f"{suite}: success with {n} demonstrations (95 % intervals)"
        grouped_bars(tasks, means, out / f"success_{suite}_{n}demos.png", title, "method", spread)
    ranked = sorted(rows, key=lambda r: r["test_success"])
    for label, row in (("worst", ranked[0]), ("best", ranked[-1])):
        video = _first_video(out, row)
        if video is not None:
            (out / "videos").mkdir(exist_ok=True)
            shutil.copyfile(video, out / "videos" / f"{label}.mp4")


def _first_video(out: Path, row: dict[str, Any]) -> Path | None:
    folder = (
        out / "cells" / row["variant"] / row["task"] / row["view"] / f"demos-{row['demos']}" / f"seed-{row['seed']}"
    )
    videos = sorted((folder / "eval").rglob("*.mp4"))  # a multitask cell's are in eval/<task>/
    return videos[0] if videos else None
