"""Every evaluation's output: results.json (summary and per-item results), table.md, and bars.png when several
models (or criteria) are compared."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from embodiedgpt.fileio import write_text_atomic
from embodiedgpt.plots import grouped_bars

# groups, series (name -> group -> value), errors or None, y label, y max
Chart = tuple[list[str], dict[str, dict[str, float]], dict[str, dict[str, float]] | None, str, float]


def write_report(
    out: str | Path,
    title: str,
    summary: dict[str, Any],
    items: Sequence[dict[str, Any]],
    table: str,
    notes: Sequence[str] = (),
    chart: Chart | None = None,
) -> dict[str, Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    payload = {"title": title, "summary": summary, "items": list(items)}
    write_text_atomic(out / "results.json", json.dumps(payload, indent=2, ensure_ascii=False, default=str) + "\n")
    markdown = "\n".join([f"# {title}", "", table, "", *(f"- {note}" for note in notes)]).rstrip() + "\n"
    write_text_atomic(out / "table.md", markdown)
    written = {"results": out / "results.json", "table": out / "table.md"}
    if chart is not None and len(chart[1]) > 1:
        groups, series, errors, ylabel, ymax = chart
        written["chart"] = grouped_bars(groups, series, out / "bars.png", title, "model", errors, ylabel, ymax)
    return written


def metric_table(scores: dict[str, dict[str, float]], metrics: Sequence[str], scale: float = 100.0) -> str:
    """A row per model, a column per metric (x `scale`, one decimal); metrics a model lacks show as '-'."""
    lines = ["| model | " + " | ".join(metrics) + " |", "|---" * (len(metrics) + 1) + "|"]
    for model, row in scores.items():
        cells = [f"{scale * row[m]:.1f}" if m in row else "-" for m in metrics]
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
