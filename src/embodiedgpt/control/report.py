"""Tables and plots of evaluation results."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from embodiedgpt.control.evaluate import EvalResult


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r.task for r in results))
    cameras = list(dict.fromkeys(r.camera for r in results))
    width = 0.8 / max(1, len(cameras))
    figure, axes = plt.subplots(figsize=(max(4.0, 1.6 * len(tasks)), 3.2))
    for k, camera in enumerate(cameras):
        rates = {r.task: 100 * r.success_rate for r in results if r.camera == camera}
        xs = [i + (k - (len(cameras) - 1) / 2) * width for i in range(len(tasks))]
        axes.bar(xs, [rates.get(t, 0.0) for t in tasks], width, label=camera)
    axes.set_xticks(range(len(tasks)), [t.removesuffix("-v3") for t in tasks], rotation=20, ha="right")
    axes.set_ylabel("success (%)")
    axes.set_ylim(0, 105)
    axes.set_title(title)
    axes.legend(title="camera", fontsize="small")
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path
