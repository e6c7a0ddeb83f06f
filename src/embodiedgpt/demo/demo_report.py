"""The demo's report: report.md (every number formatted from demo.json, which holds them all), loss curves, the
success-rate chart and rollout GIFs."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

from PIL import Image

from embodiedgpt.control.benchmark_report import (
    PER_TASK_HEADING,
    benchmark_table,
    per_task_table,
    summarise,
)
from embodiedgpt.fileio import write_text_atomic
from embodiedgpt.processing.video import decode_video


def _loss_plot(train: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.5))
    for name, losses in train["train_loss"].items():
        axis.plot(range(1, len(losses) + 1), losses, label=f"{name}: train")
        val = train["val_loss"].get(name, [])
        if val:
            axis.plot([r["step"] // 10 for r in val], [r["loss"] for r in val], "o", label=f"{name}: validation")
    axis.set_xlabel("logged step (every 10 steps)")
    axis.set_ylabel("answer-token loss")
    axis.set_yscale("log")
    axis.legend(fontsize="small")
    axis.set_title("demo training: captions, then plans")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _gif(video: Path, path: Path, every: int = 2) -> None:
    frames = decode_video(video)[::every]
    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=80, loop=0)


def control_verdict(rows: list[dict[str, Any]]) -> list[str]:
    """Plain sentences on the aim (the closed loop beats the ablation and the baseline, on most resets)."""
    means = {key: mean for key, (mean, _, _) in summarise(rows, "test_success").items()}
    lines = []
    for demos in sorted({n for _, n in means}):
        ours = means.get(("embodiedgpt", demos))
        if ours is None:
            continue
        others = {name: m for (name, n), m in means.items() if n == demos and name != "embodiedgpt"}
        beaten = [name for name, m in others.items() if ours > m]
        behind = [name for name, m in others.items() if ours <= m]
        verdict = f"it beats {', '.join(beaten)}" if beaten else "it beats none of the others"
        if behind:
            verdict += f"{' but not ' if beaten else ': '}{', '.join(behind)}"
        majority = "" if ours > 0.5 else ", and it does not succeed on a majority of them"
        lines.append(
            f"With {demos} demonstrations the closed-loop policy succeeds on {100 * ours:.1f} % of the fresh "
            f"resets; {verdict}{majority}."
        )
    return lines


def write_report(results: dict[str, Any], config: Any, out: Path) -> dict[str, Any]:
    record, ego, train, plans, control = (results[k] for k in ("record", "egocot", "train", "plans", "control"))
    summary = {"config": asdict(config), **{k: v for k, v in results.items() if k != "report"}}
    write_text_atomic(out / "demo.json", json.dumps(summary, indent=2) + "\n")
    _loss_plot(train, out / "loss.png")
    charts = sorted((out / "control").glob("success_*.png"))
    for chart in charts:
        shutil.copyfile(chart, out / chart.name)
    gifs = []
    for label in ("best", "worst"):
        video = out / "control" / "videos" / f"{label}.mp4"
        if video.is_file():
            _gif(video, out / f"rollout_{label}.gif")
            gifs.append(f"rollout_{label}.gif")
    table, _ = benchmark_table(control["cells"], config.suite) if control["cells"] else ("(no cells)\n", "")
    if any("per_task" in row for row in control["cells"]):
        table += f"\n{PER_TASK_HEADING}\n\n{per_task_table(control['cells'])}"
    phases = ["| phase | seconds |", "|---|---:|"]
    timed = ("record", "egocot", "train", "plans", "probe", "control")
    phases += [f"| {name} | {results[name]['elapsed_s']:.1f} |" for name in timed if name in results]
    losses = ["| stage | first logged loss | last logged loss |", "|---|---:|---:|"]
    losses += [f"| {name} | {v[0]:.4f} | {v[-1]:.4f} |" for name, v in train["train_loss"].items() if v]
    per_task = ["| task | held-out videos | task accuracy | action-sequence accuracy |", "|---|---:|---:|---:|"]
    per_task += [
        f"| {task} | {row['count']} | {100 * row['task_accuracy']:.1f} % | {100 * row['action_accuracy']:.1f} % |"
        for task, row in plans["per_task"].items()
    ]
    example = plans["plans"][0]
    grounding = plans.get("grounding", {"accuracy": {}, "count": {}})
    grounded = ["| question or caption | held-out frames | exact answers |", "|---|---:|---:|"]
    grounded += [
        f"| {kind if kind.startswith('Caption') else kind + ' ...'} | {grounding['count'][kind]} | "
        f"{100 * value:.1f} % |"
        for kind, value in grounding["accuracy"].items()
    ]
    probe_lines = []
    if "probe" in results:
        from embodiedgpt.control.probe import report_table

        means = ", ".join(f"{name} {value:.2f}" for name, value in results["probe"]["summary"].items())
        probe_lines = [report_table(results["probe"]), "", f"Mean R^2 over tasks and targets: {means}."]
    lines = [
        "# EmbodiedGPT demo report",
        "",
        "Everything below was measured by this run on this machine; nothing is filtered or fixed by hand. The model,",
        "its tokenizer and the policies were trained from scratch here: no pretrained weights exist on this machine,",
        "so the vision encoder and the LLM were trained too (the paper freezes pretrained ones).",
        f"Global features for control: {control['global_encoder']}.",
        f"The frozen encoders of the probe and the control loop ran in {config.precision}.",
        "",
        "## Phases",
        "",
        *phases,
        "",
        "## Data",
        "",
        f"Demonstrations: {json.dumps(record['episodes'])} episodes, views {', '.join(record['views'])}, "
        f"{record['size']} px. EgoCOT / EgoVQA builds: {json.dumps(ego['builds'])}.",
        "",
        "## Training",
        "",
        *losses,
        "",
        "![loss curves](loss.png)",
        "",
        "## Planning on held-out demonstration videos",
        "",
        f"{plans['count']} videos; parsed {100 * plans['parsed']:.1f} %; task accuracy "
        f"{100 * plans['task_accuracy']:.1f} %; action-sequence accuracy {100 * plans['action_accuracy']:.1f} %"
        + (f"; (verb, argument) F1 {100 * plans['action_f1']:.1f} %" if "action_f1" in plans else "")
        + (
            f"; the reach step's direction (where the object is from the gripper) right in "
            f"{100 * plans['direction_accuracy']:.1f} % of the {plans['directions']} plans that have one."
            if plans.get("direction_accuracy") is not None
            else "."
        ),
        "",
        *per_task,
        "",
        f"Example ({example['video']}):",
        "",
        "```",
        f"generated: {example['generated']}",
        f"expected:  {example['expected']}",
        "```",
        "",
        "## Grounding: the simulator's state in words, asked on held-out resets",
        "",
        *grounded,
        "",
        "## Probe: held-out R^2 of a ridge probe, cross-validated by episode (offset = object minus gripper)",
        "",
        *probe_lines,
        "",
        "![probe](probe/probe.png)",
        "",
        "## Closed-loop control (test success [95 % bootstrap interval over resets and seeds]; the chosen "
        "checkpoint's validation success in parentheses)",
        "",
        table,
        *control_verdict(control["cells"]),
        "",
        *[f"![success]({chart.name})" for chart in charts],
        *[f"![{gif}]({gif})" for gif in gifs],
        "",
    ]
    markdown = "\n".join(lines)
    write_text_atomic(out / "report.md", markdown)
    return {"report": str(out / "report.md"), "charts": [c.name for c in charts], "gifs": gifs, "tables": markdown}
