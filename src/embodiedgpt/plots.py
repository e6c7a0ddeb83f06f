"""Bar charts shared by the control benchmark and the evaluation suite (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def grouped_bars(
    groups: list[str],
    series: dict[str, dict[str, float]],
    path: str | Path,
    title: str,
    legend: str,
    errors: dict[str, dict[str, float]] | dict[str, dict[str, tuple[float, float]]] | None = None,
    ylabel: str = "success (%)",
    ymax: float = 105,
) -> Path:
    """Bars of `series[name][group]`, one cluster per group, with optional error bars (percent by default): a
    half-width, or a (low, high) interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    width = 0.8 / max(1, len(series))
    figure, axes = plt.subplots(figsize=(max(4.0, 1.2 * len(groups) * max(1, len(series)) ** 0.5), 3.4))
    for k, (name, values) in enumerate(series.items()):
        xs = [i + (k - (len(series) - 1) / 2) * width for i in range(len(groups))]
        heights = [values.get(g, 0.0) for g in groups]
        spread: Any = None
        if errors:
            given = [errors[name].get(g, 0.0) for g in groups]
            spread = [
                (h - e[0], e[1] - h) if isinstance(e, tuple) else (e, e) for h, e in zip(heights, given, strict=True)
            ]
            spread = list(zip(*spread, strict=True))  # (2, N): below, above
        axes.bar(xs, heights, width, yerr=spread, capsize=2, label=name)
    axes.set_xticks(range(len(groups)), [g.removesuffix("-v3") for g in groups], rotation=20, ha="right")
    axes.set_ylabel(ylabel)
    axes.set_ylim(0, ymax)
    axes.set_title(title)
    axes.legend(title=legend, fontsize="small")
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path
