"""Do the features carry what control needs? A ridge probe (issue 18), before hours of behaviour cloning.

From frames every `stride` steps of every recorded episode, each feature set predicts the gripper-to-object
offset (x, y, z: where to move) and how far the object has moved since the episode began (its state: a drawer
pulled, a button pressed), read from the privileged environment state. The feature sets:

    z_instance + plan     the Embodied-former's queries reading the model's plan (the embodiedgpt variant);
                          with `plans = "expert"` the episode's recorded expert plan instead, its reach step
                          grounded on the first frame's state (what a planner that is always right would say:
                          whether the former can carry a plan's words into its queries at all); with
                          `plans = "recorded"` that plan as recorded, without the direction
    z_instance, no text   the same queries without text (no-closed-loop)
    visual tokens         the frozen ViT's tokens the former reads, flattened: what the queries could take (the
                          patch grid average-pooled to at most `token_grid` per side, so that a ViT-g's
                          257 x 1408 values a frame stay in memory; the demo's 8 x 8 grid is kept whole)
    z_global              the ResNet's pooled features (what every variant also gets; r3m's alone)
    pixels                the frame at `pixels` x `pixels`, as a floor

Cross-validated by episode (GroupKFold: no episode has frames on both sides); each feature is centred and the
feature set scaled as a whole to unit variance (standardising each feature would blow up the near-constant
background pixels of a held-out episode); the ridge strength is chosen per feature set and target among `alphas`
by the same folds' R^2. A probe on first frames alone
says nothing here: with random resets every feature set, small pixels included, decodes the object's position.
The positions come from `envs.grounding.positions`: Meta-World's environment state holds the hand (0:3) and the
object (4:7); the kitchen's joints give the gripper and the task's handle by forward kinematics.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from embodiedgpt.configuration import Config, at_least, one_of, rule
from embodiedgpt.control.features import FeatureExtractor
from embodiedgpt.data.lerobot import EpisodeDataset, first_frames
from embodiedgpt.envs.expert_plans import grounded_on
from embodiedgpt.envs.grounding import positions
from embodiedgpt.fileio import write_text_atomic
from embodiedgpt.processing.plan_format import format_plan

TARGETS = ("offset x", "offset y", "offset z", "object moved")
FEATURE_SETS = ("z_instance + plan", "z_instance, no text", "visual tokens", "z_global", "pixels")
PLAN_SOURCES = ("model", "expert", "recorded")
# one probe for the frames of every task, each row's target its own task's object: in one scene with several
# tasks (the kitchen's five) only the plan says which object the row is about
POOLED = "all tasks, one probe"


@dataclass(frozen=True)
class ProbeConfig(Config):
    section = "probe"
    stride: int = 5  # every how many steps a frame is probed
    folds: int = 5
    pixels: int = 28
    alphas: tuple[float, ...] = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # the features have unit total variance
    max_episodes: int | None = None  # per task; None: all
    batch_size: int = 32
    token_grid: int = 8  # the visual tokens' patch grid pooled to at most this many a side
    plans: str = "model"  # "expert": the recorded expert plans grounded on each episode's first frame; "recorded"

    def problems(self) -> list[str]:
        problems = at_least(self, 1, "stride", "pixels", "batch_size", "token_grid") + at_least(self, 2, "folds")
        problems += one_of(self, "plans", PLAN_SOURCES)
        problems += rule(bool(self.alphas) and all(a > 0 for a in self.alphas), "alphas must be > 0")
        return problems + (at_least(self, 1, "max_episodes") if self.max_episodes is not None else [])


@dataclass
class ProbeData:
    """One task's probed frames: each feature set's rows, the targets, and each row's episode."""

    features: dict[str, np.ndarray]
    targets: np.ndarray  # (N, len(TARGETS))
    episodes: np.ndarray  # (N,)
    plans: list[str] = field(default_factory=list)

    @staticmethod
    def pooled(tasks: Sequence[ProbeData]) -> ProbeData:
        """Every task's rows as one probe's: each row's target is its own task's object, and its episodes keep
        their folds apart (numbered anew across tasks)."""
        offsets = np.cumsum([0] + [int(d.episodes.max()) + 1 for d in tasks[:-1]])
        return ProbeData(
            {name: np.concatenate([d.features[name] for d in tasks]) for name in tasks[0].features},
            np.concatenate([d.targets for d in tasks]),
            np.concatenate([d.episodes + offset for d, offset in zip(tasks, offsets, strict=True)]),
            [plan for d in tasks for plan in d.plans],
        )


def targets_of(task: str, environment_state: np.ndarray) -> np.ndarray:
    """(T, D) environment states of `task` (Meta-World or kitchen) -> (T, 4): object minus gripper, and the
    object's travel so far."""
    hand, thing = positions(task, environment_state)
    moved = np.linalg.norm(thing - thing[:1], axis=1, keepdims=True)
    return np.concatenate([thing - hand, moved], axis=1)


def small_pixels(frames: np.ndarray, side: int) -> np.ndarray:
    """(B, H, W, 3) uint8 -> (B, side * side * 3) in [0, 1], area-averaged."""
    batch = torch.as_tensor(frames).permute(0, 3, 1, 2).float() / 255.0
    return F.adaptive_avg_pool2d(batch, side).flatten(1).numpy()


def expert_plan(dataset: EpisodeDataset, index: int, task: str, first_state: np.ndarray) -> str:
    """Episode `index`'s recorded expert plan, its reach step saying where the object is in the first frame."""
    return format_plan(grounded_on(dataset.recorded_plan(index), task, first_state))


@torch.no_grad()
def collect(
    extractor: FeatureExtractor,
    task: str,
    dataset: EpisodeDataset,
    view: str,
    config: ProbeConfig,
    progress: bool = True,
) -> ProbeData:
    """Every feature set's rows for the episodes of `task` (the extractor's former reads the plan), on the CPU
    whatever device the extractor runs on."""
    if extractor.instance is None or extractor.variant.text != "plan":
        raise ValueError("the probe needs a plan-reading extractor with a former (the embodiedgpt variant)")
    rows: dict[str, list[np.ndarray]] = {name: [] for name in FEATURE_SETS}
    targets, episodes, plans = [], [], []
    count = len(dataset) if config.max_episodes is None else min(config.max_episodes, len(dataset))
    if config.plans == "model":  # planned together; the loop finds them remembered
        extractor.plans(*first_frames(dataset, list(range(count)), view))
    for index in tqdm(range(count), desc=f"probe {view}", disable=not progress):
        episode = dataset.episode(index, [view])
        frames = episode.images[view]
        if config.plans == "model":
            plan = extractor.plan(frames[0], episode.task)
        elif config.plans == "expert":
            plan = expert_plan(dataset, index, task, episode.environment_state[0])
        else:
            plan = format_plan(dataset.recorded_plan(index))
        plans.append(plan)
        picked = np.arange(0, len(frames), config.stride)
        for start in range(0, len(picked), config.batch_size):
            chosen = picked[start : start + config.batch_size]
            observation = extractor.observe(frames[chosen], [plan] * len(chosen))
            assert observation.tokens is not None
            rows["z_instance + plan"].append(
                extractor.instance(observation.tokens, observation.text_ids, observation.text_mask).cpu().numpy()
            )
            rows["z_instance, no text"].append(extractor.instance(observation.tokens, None, None).cpu().numpy())
            rows["visual tokens"].append(pooled_tokens(observation.tokens.float(), config.token_grid).cpu().numpy())
            rows["z_global"].append(observation.global_features.float().cpu().numpy())
            rows["pixels"].append(small_pixels(frames[chosen], config.pixels))
        targets.append(targets_of(task, episode.environment_state)[picked])
        episodes.append(np.full(len(picked), index))
    return ProbeData(
        {name: np.concatenate(values).astype(np.float64) for name, values in rows.items()},
        np.concatenate(targets),
        np.concatenate(episodes),
        plans,
    )


def pooled_tokens(tokens: torch.Tensor, grid: int) -> torch.Tensor:
    """(B, 1 + P, D) ViT tokens of one frame (CLS first, then a square grid of P patches) -> (B, (1 + g^2) D): the
    CLS token and the patches average-pooled to g x g, g = min(grid, sqrt(P)), flattened."""
    side = round((tokens.shape[1] - 1) ** 0.5)
    if side * side != tokens.shape[1] - 1:
        raise ValueError(f"visual tokens of shape {tuple(tokens.shape)}: expected a CLS token and a square patch grid")
    patches = tokens[:, 1:].transpose(1, 2).reshape(tokens.shape[0], tokens.shape[2], side, side)
    pooled = F.adaptive_avg_pool2d(patches, min(grid, side)).flatten(2).transpose(1, 2)  # (B, g^2, D)
    return torch.cat([tokens[:, :1], pooled], dim=1).flatten(1)


def cross_validated_r2(
    features: np.ndarray, targets: np.ndarray, groups: np.ndarray, config: ProbeConfig
) -> tuple[np.ndarray, np.ndarray]:
    """R^2 per target (with its chosen ridge strength), from predictions made on held-out episodes only."""
    from sklearn.linear_model import Ridge
    from sklearn.metrics import r2_score
    from sklearn.model_selection import GroupKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    spread = float(np.sqrt(features.var(axis=0).sum()))
    features = features / (spread if spread > 0 else 1.0)  # the set as a whole at unit total variance
    folds = GroupKFold(n_splits=min(config.folds, len(np.unique(groups))))
    scores = []
    for alpha in config.alphas:
        model = make_pipeline(StandardScaler(with_std=False), Ridge(alpha=alpha))
        predicted = cross_val_predict(model, features, targets, groups=groups, cv=folds)
        scores.append(r2_score(targets, predicted, multioutput="raw_values"))
    table = np.stack(scores)  # (alphas, targets)
    best = table.argmax(0)
    return table[best, np.arange(table.shape[1])], np.asarray(config.alphas)[best]


def plan_effect(with_plan: np.ndarray, without_text: np.ndarray) -> dict[str, float]:
    """How much of z_instance + plan is no more than z_instance without text, shifted and scaled dimension by
    dimension: the variance-weighted mean over dimensions of the squared correlation between the two (the R^2 of
    the best per-dimension affine map; 1.0: the plan moves each feature by a constant and a scale, which the
    policy's BatchNorm removes, so it can carry nothing the image did not), and the median correlation. A task's
    plan is the same text in every episode, so it could only change what the queries read in the image."""
    a, b = with_plan - with_plan.mean(0), without_text - without_text.mean(0)
    norms = np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0)
    correlation = np.divide((a * b).sum(0), norms, out=np.zeros(a.shape[1]), where=norms > 0)
    variance = a.var(0)
    weighted = float((variance * correlation**2).sum() / variance.sum()) if variance.sum() > 0 else 1.0
    return {"affine_r2": weighted, "median_correlation": float(np.median(correlation))}


def probe_task(data: ProbeData, config: ProbeConfig) -> dict[str, Any]:
    """{feature set: {target: R^2}, ...} with the chosen ridge strengths, for one task, and the plan's effect."""
    if len(np.unique(data.episodes)) < 2:
        raise ValueError("the probe cross-validates by episode: it needs at least 2 episodes")
    result: dict[str, Any] = {"frames": len(data.targets), "episodes": len(np.unique(data.episodes))}
    result["plan_effect"] = plan_effect(data.features["z_instance + plan"], data.features["z_instance, no text"])
    for name, rows in data.features.items():
        r2, alphas = cross_validated_r2(rows, data.targets, data.episodes, config)
        result[name] = {
            "r2": dict(zip(TARGETS, map(float, r2), strict=True)),
            "alpha": dict(zip(TARGETS, map(float, alphas), strict=True)),
            "dim": int(rows.shape[1]),
        }
    return result


def probe_table(results: dict[str, dict[str, Any]]) -> str:
    """Markdown: one row per task and feature set, one column per target; then the plan's effect per task."""
    lines = ["| task | features | " + " | ".join(TARGETS) + " |", "|---|---|" + "---:|" * len(TARGETS)]
    for task, result in results.items():
        for name in FEATURE_SETS:
            r2 = result[name]["r2"]
            lines.append(f"| {task} | {name} | " + " | ".join(f"{r2[t]:.2f}" for t in TARGETS) + " |")
    effects = [
        f"{task} {result['plan_effect']['affine_r2']:.4f}"
        for task, result in results.items()
        if "plan_effect" in result
    ]
    if effects:
        lines += [
            "",
            "z_instance + plan explained by z_instance without text, per-dimension affine R^2: " + ", ".join(effects),
        ]
    return "\n".join(lines)


def plot_probe(results: dict[str, dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(results)
    figure, axes = plt.subplots(1, len(TARGETS), figsize=(4 * len(TARGETS), 3.2), sharey=True, squeeze=False)
    width = 0.8 / len(FEATURE_SETS)
    for column, target in enumerate(TARGETS):
        ax = axes[0, column]
        for k, name in enumerate(FEATURE_SETS):
            values = [max(results[t][name]["r2"][target], -0.2) for t in tasks]
            ax.bar(np.arange(len(tasks)) + k * width, values, width, label=name)
        ax.set_title(target)
        labels = [t.removesuffix("-v3") for t in tasks]
        ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, labels, fontsize=7, rotation=30, ha="right")
        ax.axhline(0, color="black", linewidth=0.5)
    axes[0, 0].set_ylabel("held-out R^2")
    axes[0, -1].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def run_probe(
    extractor: FeatureExtractor,
    datasets: dict[str, EpisodeDataset],
    view: str,
    config: ProbeConfig,
    out: str | Path,
    progress: bool = True,
) -> dict[str, Any]:
    """The probe on every task; writes probe.json, probe.md and probe.png to `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results, collected = {}, []
    for task, dataset in datasets.items():
        data = collect(extractor, task, dataset, view, config, progress)
        results[task] = probe_task(data, config) | {"plans": data.plans[:3]}
        collected.append(data)
    report = {"view": view, "config": config.to_dict(), "targets": list(TARGETS), "tasks": results}
    if len(collected) > 1:
        report[POOLED] = probe_task(ProbeData.pooled(collected), config)
    write_text_atomic(out / "probe.json", json.dumps(report, indent=2) + "\n")
    write_text_atomic(out / "probe.md", report_table(report) + "\n")
    plot_probe(with_pooled(report), out / "probe.png")
    return report


def with_pooled(report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The report's tasks and, where there were several, the one probe over all of them."""
    return report["tasks"] | ({POOLED: report[POOLED]} if POOLED in report else {})


def report_table(report: dict[str, Any]) -> str:
    return probe_table(with_pooled(report))


def summary(results: dict[str, dict[str, Any]], names: Sequence[str] = FEATURE_SETS) -> dict[str, float]:
    """Each feature set's R^2 averaged over tasks and targets."""
    return {name: float(np.mean([[r[name]["r2"][t] for t in TARGETS] for r in results.values()])) for name in names}
