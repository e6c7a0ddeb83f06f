"""The paper's control protocol (section 4.3, after R3M): for every variant x task x view x number of
demonstrations x seed, behaviour cloning on that many expert demonstrations, then success rate over fresh resets.
Cell by cell, resumable: a cell with its result.json is never run again.

    OUT/demos/<task>/                 the expert demonstrations (recorded once, all views, resumable)
    OUT/cache/<task>/<fingerprint>/   per-episode features of one variant and view
    OUT/cache/<task>/{tokens,global}/<digest>/   encoder outputs the variants share (bc.SharedParts)
    OUT/cells/<variant>/<task>/<view>/demos-<n>/seed-<s>/   result.json, policy/, eval/ (its final rollouts)
    OUT/cells/<variant>/multitask/...  with `multitask`: one policy on `n` demonstrations of every task, evaluated
                                       on each (eval/<task>/); only the former's text (the plan) says which task
    OUT/config.json, weights.json     the settings (a --config to run it again) and the digest of every model read
    OUT/table.md, table.csv, results.json, success_<suite>.png, videos/{best,worst}.mp4
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from embodiedgpt.configuration import Config, a_device, at_least, one_of, rule
from embodiedgpt.control.bc import (
    BCConfig,
    Demonstrations,
    SharedParts,
    demonstration_features,
    evaluation_steps,
    fingerprint,
    train_policy,
)
from embodiedgpt.control.benchmark_report import write_benchmark_report
from embodiedgpt.control.cell_runners import run_cells
from embodiedgpt.control.evaluate import close_kept_envs, evaluate
from embodiedgpt.control.features import FINETUNE, VARIANTS, FeatureExtractor, check_former_reads_text, variant
from embodiedgpt.control.policy import EmbodiedGPTPolicy, EmbodiedGPTPolicyConfig, build_extractor
from embodiedgpt.control.record import RecordConfig, record
from embodiedgpt.data.lerobot import EpisodeDataset
from embodiedgpt.envs import PAPER_TASKS
from embodiedgpt.fileio import content_digest, write_text_atomic
from embodiedgpt.models.policy_networks import NetworkConfig
from embodiedgpt.runinfo import run_environment

# settings that only add cells, so a finished benchmark can be extended in place
GROWABLE = ("tasks", "variants", "demos", "views", "seeds", "model", "caption_model", "demos_dir")
# how cells run, not what they measure: an evaluation's resets and their results do not depend on how many envs
# step at once (tests/test_evaluate.py), so a benchmark resumes with another number
EXECUTION = ("num_envs",)
EVAL_SEED = 10_000  # test resets never reuse a recording seed (those count up from 0) ...
VALIDATION_SEED = 20_000  # ... nor the validation resets on which the checkpoint is chosen


@dataclass(frozen=True)
class BenchmarkConfig(Config):
    section = "benchmark"
    suite: str
    tasks: tuple[str, ...]
    model: str | None = None  # the EmbodiedGPT folder (embodiedgpt, no-closed-loop)
    caption_model: str | None = None  # a captions-only folder (no-cot, blip2)
    variants: tuple[str, ...] = ("embodiedgpt", "no-closed-loop", "no-cot", "blip2", "r3m")
    demos: tuple[int, ...] = (10, 25)
    views: tuple[str, ...] = ("left", "right")
    seeds: int = 5
    episodes: int = 50  # test resets of the chosen policy
    validation_episodes: int | None = None  # resets of each evaluation that chooses the checkpoint (None: episodes)
    size: int = 224
    horizon: int | None = None  # None: the suite's (Meta-World 500, kitchen 50 / 80)
    terminate_on_success: bool = True  # False: every episode runs its whole horizon (the paper's protocol)
    proprioception: bool = True  # False: the policy sees only visual observations (the paper's protocol)
    demo_steps_after_success: int | None = 10  # None: demonstrations run their whole horizon (appendix A)
    num_envs: int = 2
    precision: str = "fp32"  # of the frozen encoders: fp32 or bf16
    device: str = "cpu"  # where the encoders and the policies run (the simulators step on the CPU)
    pooling: str = "flatten"
    projected: bool = False  # z_instance after the language mapping layer (z') instead of the former's z
    finetune: str = "none"  # or "queries" / "queries+projection": trained with the policy (frozen by default)
    plan_tokens: int = 96
    demos_dir: str | None = None  # <dir>/<task>: demonstrations recorded already (default: OUT/demos, recorded here)
    bc: BCConfig = field(default_factory=BCConfig)
    networks: NetworkConfig = field(default_factory=NetworkConfig)
    r3m_path: str | None = None  # R3M's released r3m_50/model.pt: the r3m variant's ResNet (the others keep theirs)
    multitask: bool = False  # one policy for every task (of one scene: the kitchen), told apart only by the plan

    def problems(self) -> list[str]:
        problems = one_of(self, "suite", sorted(PAPER_TASKS))
        problems += [f"variant {name!r}: expected one of {', '.join(VARIANTS)}" for name in self.variants
                     if name not in VARIANTS]  # fmt: skip
        problems += rule(bool(self.tasks and self.demos and self.views), "tasks, demos and views must not be empty")
        problems += at_least(self, 1, "seeds", "episodes", "num_envs", "plan_tokens") + at_least(self, 8, "size")
        if self.validation_episodes is not None:
            problems += at_least(self, 1, "validation_episodes")
        problems += rule(all(n >= 1 for n in self.demos), f"demos must each be >= 1, got {self.demos}")
        if self.horizon is not None:
            problems += at_least(self, 1, "horizon")
        problems += one_of(self, "finetune", FINETUNE) + one_of(self, "pooling", ("flatten", "mean"))
        problems += rule(not self.multitask or len(self.tasks) >= 2, "multitask needs at least two tasks")
        return problems + one_of(self, "precision", ("fp32", "bf16")) + a_device(self)


PROTOCOLS = ("paper", "cpu", "quick")
MULTITASK = "multitask"  # the task of a multitask cell: all of the benchmark's tasks
CPU_TASKS = ("drawer-open-v3", "button-press-topdown-v3", "hammer-v3")  # hammer needs vision; the others barely


def protocol(name: str, suite: str, **overrides: Any) -> BenchmarkConfig:
    """`paper`: the full protocol; `cpu`: the protocol at CPU scale (issue 18: 3 Meta-World tasks, one of which
    needs vision, 10 and 25 demonstrations, 3 seeds, 25 test resets, checkpoints chosen on 25 validation resets,
    the paper's four methods; checkpoints after 750 and 1500 steps chosen on 10 validation resets; 72 cells of
    10-18 minutes each on 2 AMX cores beside other work, 25-45 without AMX, measured); `quick`: two tasks, one
    view and seed, a few demonstrations, minutes on CPU."""
    tasks = PAPER_TASKS.get(suite, ())
    if name == "paper":
        config = BenchmarkConfig(  # section 4.3 and appendix A: 100 random evaluations, only visual observations,
            suite, tuple(tasks), episodes=100, terminate_on_success=False, proprioception=False,
            demo_steps_after_success=None,  # demonstrations of the whole horizon (Meta-World 500, kitchen 50)
        )  # fmt: skip
    elif name == "cpu":
        config = BenchmarkConfig(
            suite, CPU_TASKS if suite == "metaworld" else tuple(tasks[:3]),
            variants=("embodiedgpt", "no-closed-loop", "no-cot", "r3m"), views=("left",), seeds=3, episodes=25,
            validation_episodes=10, num_envs=5, size=112, horizon=150 if suite == "metaworld" else None,
            plan_tokens=128, bc=BCConfig(steps=1500, eval_every=750),
            networks=NetworkConfig(resnet_image_size=64),
        )  # fmt: skip
    elif name == "quick":
        config = BenchmarkConfig(
            suite, tuple(tasks[:2]), demos=(5,), views=("left",), seeds=1, episodes=4, size=64, plan_tokens=32,
            bc=BCConfig(steps=400, eval_every=200), networks=NetworkConfig(resnet_image_size=64),
        )  # fmt: skip
    else:
        raise ValueError(f"benchmark protocol {name!r}: expected one of {', '.join(PROTOCOLS)}")
    return replace(config, **overrides)


@dataclass
class Cell:
    variant: str
    task: str
    view: str
    demos: int
    seed: int

    def path(self, out: Path) -> Path:
        return out / "cells" / self.variant / self.task / self.view / f"demos-{self.demos}" / f"seed-{self.seed}"


def cells(config: BenchmarkConfig) -> list[Cell]:
    """Every cell, in table order (seed by seed). The runners run them in `cell_runners.interleaved` order: the
    first demonstration count and seed of every variant and task first, so a benchmark stopped part-way holds
    whole tables, every variant side by side on the same resets."""
    return [
        Cell(v, t, view, n, s)
        for s in range(config.seeds)
        for n in config.demos
        for t in ((MULTITASK,) if config.multitask else config.tasks)
        for view in config.views
        for v in config.variants
    ]


def policy_config(config: BenchmarkConfig, name: str, view: str = "left") -> EmbodiedGPTPolicyConfig:
    """The policy of variant `name` in this benchmark (its dimensions and task are set per cell)."""
    folder = config.caption_model if variant(name).caption_model else config.model
    networks = config.networks
    if name == "r3m" and config.r3m_path is not None:
        networks = replace(networks, resnet_path=None, r3m_path=config.r3m_path)
    return EmbodiedGPTPolicyConfig(
        variant=name, camera=view, networks=networks, pooling=config.pooling, projected=config.projected,
        finetune=config.finetune if variant(name).uses_former else "none", precision=config.precision,
        plan_tokens=config.plan_tokens, model=folder if variant(name).uses_former else None, device=config.device,
    )  # fmt: skip


def _extractor(config: BenchmarkConfig, name: str) -> tuple[FeatureExtractor | None, str]:
    """The variant's feature extractor (shared by its cells), or None and why it cannot run."""
    spec = variant(name)
    if spec.uses_former and (config.caption_model if spec.caption_model else config.model) is None:
        flag = "--caption-model" if spec.caption_model else "--model"
        return None, f"variant {name} needs {flag} (a saved EmbodiedGPT folder)"
    return build_extractor(policy_config(config, name)), ""


def _check_models_read_text(config: BenchmarkConfig) -> None:
    from embodiedgpt.configs import EmbodiedGPTConfig
    from embodiedgpt.models.embodiedgpt import CONFIG_NAME

    for name in config.variants:
        folder = policy_config(config, name).model
        if folder is not None and (Path(folder) / CONFIG_NAME).is_file():
            text_input = EmbodiedGPTConfig.load(Path(folder) / CONFIG_NAME).former.text_input
            check_former_reads_text(variant(name), text_input)


def run_benchmark(
    config: BenchmarkConfig,
    out: str | Path,
    *,
    progress: bool = True,
    workers: int = 1,
    runner: str = "local",
    report_only: bool = False,
) -> dict[str, Any]:
    """Runs every missing cell (in this process, in `workers` spawned processes, or as Ray tasks: see
    cell_runners), then writes the tables, plots, videos and results.json; returns the results. `report_only`:
    the tables of the cells finished so far (while another process runs the rest, say), running none."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = _jsonable(config)
    if (out / "config.json").is_file():
        before = json.loads((out / "config.json").read_text())
        defaults = {f.name: f.default for f in fields(BenchmarkConfig)}  # of settings added since it was written
        changed = sorted(
            k for k in settings if before.get(k, defaults.get(k)) != settings[k] and k not in GROWABLE + EXECUTION
        )
        if changed:
            raise ValueError(f"{out} holds a benchmark with other {', '.join(changed)}; choose another --out")
    weights = _same_weights(out / "weights.json", _weights(config))  # checked before anything is written
    write_text_atomic(out / "config.json", json.dumps(settings, indent=2) + "\n")  # a --config to run it again
    skipped: dict[str, str] = {}
    if not report_only:
        _check_models_read_text(config)  # before hours of recording, not after
        for task in config.tasks:  # recorded (or checked) once, before any cell
            _demonstrations(config, task, out, progress)
        todo = [c for c in cells(config) if not (c.path(out) / "result.json").is_file()]
        try:
            skipped = run_cells(run_one_cell, config, todo, out, workers=workers, runner=runner, progress=progress)
        finally:
            close_kept_envs()  # the sequential runner's (a worker's close when it exits)
    results = [json.loads((c.path(out) / "result.json").read_text()) for c in cells(config)
               if (c.path(out) / "result.json").is_file()]  # fmt: skip
    encoder = (
        f"ResNet from {config.networks.resnet_path}"
        if config.networks.resnet_path
        else f"a randomly initialised {config.networks.resnet_layout} (no pretrained weights given: --resnet DIR)"
    )
    if config.r3m_path is not None:
        encoder += f"; the r3m variant's is R3M's ResNet-50 from {config.r3m_path}"
    report: dict[str, Any] = {"config": settings, "weights": weights, "environment": run_environment()}
    report |= {"global_encoder": encoder, "skipped": skipped, "cells": results}
    write_text_atomic(out / "results.json", json.dumps(report, indent=2) + "\n")
    write_benchmark_report(report, out)
    return report


_EXTRACTORS: dict[tuple[str, str], tuple[FeatureExtractor | None, str]] = {}  # per process: built once


def run_one_cell(config: BenchmarkConfig, cell: Cell, out: Path) -> str:
    """One cell, in whatever process a runner chose; the variant's extractor is built once per process. Returns
    why the variant cannot run ("" when the cell ran)."""
    key = (json.dumps(_jsonable(config), sort_keys=True), cell.variant)
    if key not in _EXTRACTORS:
        _EXTRACTORS[key] = _extractor(config, cell.variant)
    extractor, why = _EXTRACTORS[key]
    if extractor is not None:
        _run_cell(config, cell, extractor, out, False)
    return why


def _demos_folder(config: BenchmarkConfig, out: Path) -> Path:
    return Path(config.demos_dir) if config.demos_dir is not None else out / "demos"


def _demonstrations(config: BenchmarkConfig, task: str, out: Path, progress: bool) -> EpisodeDataset:
    if config.demos_dir is not None:
        dataset = EpisodeDataset(Path(config.demos_dir) / task)
        if len(dataset) < max(config.demos) or not set(config.views) <= set(dataset.spec.cameras):
            raise ValueError(
                f"{config.demos_dir}/{task} holds {len(dataset)} episodes with cameras {dataset.spec.cameras}; "
                f"the benchmark needs {max(config.demos)} with {config.views}"
            )
        return dataset
    folder = out / "demos" / task
    record_config = RecordConfig(
        config.suite, task, episodes=max(config.demos), cameras=config.views, size=config.size,
        steps_after_success=config.demo_steps_after_success,
    )  # fmt: skip
    record(record_config, folder, progress=progress)
    return EpisodeDataset(folder)


def _run_cell(config: BenchmarkConfig, cell: Cell, extractor: FeatureExtractor, out: Path, progress: bool) -> None:
    tasks = config.tasks if cell.task == MULTITASK else (cell.task,)
    settings = policy_config(config, cell.variant, cell.view)
    identity = {
        "model": config.model,
        "caption_model": config.caption_model,
        "encoder": settings.networks.encoder_identity(),
    }
    tune = config.finetune != "none" and extractor.instance is not None
    datasets = {task: EpisodeDataset(_demos_folder(config, out) / task) for task in tasks}
    demos = Demonstrations.concatenate([
        demonstration_features(
            dataset, list(range(cell.demos)), cell.view, extractor,
            out / "cache" / task / fingerprint(extractor, cell.view, identity), parts=tune,
            shared=_shared_parts(config, settings, extractor, out / "cache" / task), progress=progress,
        )
        for task, dataset in datasets.items()
    ])  # fmt: skip
    policy_settings = replace(
        settings, finetune=config.finetune if tune else "none",
        state_dim=demos.state.shape[1] if config.proprioception else 0, action_dim=demos.action.shape[1],
        task="" if len(tasks) > 1 else datasets[tasks[0]].episode(0, []).task,  # "": each env's own task text
    )  # fmt: skip
    policy = EmbodiedGPTPolicy(policy_settings, extractor=extractor)
    directory = cell.path(out)
    test_seed, validation_seed = EVAL_SEED + 1000 * cell.seed, VALIDATION_SEED + 1000 * cell.seed
    bc = replace(config.bc, seed=cell.seed)
    select = len(evaluation_steps(bc)) > 1  # a choice among checkpoints is made on validation resets only

    def run(trained: EmbodiedGPTPolicy, seed: int, folder: Path, episodes: int) -> dict[str, list[int]]:
        """The policy's successes (1 / 0) on `episodes` resets from `seed`, per task."""
        outcomes = {}
        for task in tasks:
            result = evaluate(
                trained, config.suite, task, cell.view, episodes, seed, size=config.size,
                num_envs=config.num_envs, out=folder / task if len(tasks) > 1 else folder, max_videos=1,
                horizon=config.horizon, progress=False, terminate_on_success=config.terminate_on_success,
                keep_envs=True,
            )  # fmt: skip
            outcomes[task] = [int(e.success) for e in result.episodes]
        return outcomes

    shutil.rmtree(directory / "evals", ignore_errors=True)
    shutil.rmtree(directory / "eval", ignore_errors=True)
    rollouts: list[Path] = []  # one folder of videos per evaluation, in order
    outcomes: list[dict[str, list[int]]] = []  # and its successes

    def evaluate_policy(trained: EmbodiedGPTPolicy) -> float:
        rollouts.append(directory / "evals" / f"{len(rollouts):03d}")
        if select:
            outcomes.append(run(trained, validation_seed, rollouts[-1], config.validation_episodes or config.episodes))
        else:
            outcomes.append(run(trained, test_seed, rollouts[-1], config.episodes))
        return float(np.mean(_flat(outcomes[-1])))

    result = train_policy(policy, demos, bc, evaluate_policy, progress=progress)
    if select:  # the chosen (best on validation) policy, once, on the test resets
        per_task = run(policy, test_seed, directory / "eval", config.episodes)
    else:  # one evaluation: nothing was chosen, it ran on the test resets
        rollouts[-1].rename(directory / "eval")
        per_task = outcomes[-1]
    test_episodes = _flat(per_task)
    shutil.rmtree(directory / "evals")
    policy.save_pretrained(directory / "policy")
    row = asdict(cell) | result.to_dict() | {"test_success": float(np.mean(test_episodes))}
    row["test_episodes"] = test_episodes
    if len(tasks) > 1:
        row["per_task"] = per_task
    row["plans"] = demos.texts[:3] if len(tasks) == 1 else [demos.texts[i * cell.demos] for i in range(len(tasks))]
    row["folder"] = str(directory.relative_to(out))
    write_text_atomic(directory / "result.json", json.dumps(row, indent=2) + "\n")  # last: marks the cell done


def _flat(per_task: dict[str, list[int]]) -> list[int]:
    return [outcome for outcomes in per_task.values() for outcome in outcomes]


def _shared_parts(
    config: BenchmarkConfig, settings: EmbodiedGPTPolicyConfig, extractor: FeatureExtractor, root: Path
) -> SharedParts:
    """The folders of the encoder outputs this variant shares: z_global with every variant on the same global
    encoder, the visual tokens with the other variants that read the same model (kept only where one does: they
    are the large part)."""
    precision = {"camera": settings.camera, "dtype": str(extractor.dtype)}
    folders = [policy_config(config, v).model for v in config.variants if variant(v).uses_former]
    tokens = None
    if extractor.model is not None and folders.count(settings.model) > 1:
        tokens = root / "tokens" / _digest(precision | {"model": settings.model})
    return SharedParts(
        tokens, root / "global" / _digest(precision | {"networks": settings.networks.encoder_identity()})
    )


def _digest(key: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _weights(config: BenchmarkConfig) -> dict[str, str]:
    """The digest of every model the benchmark reads: its cells, caches and tables belong to those weights,
    wherever they lie, so a retrained model (or another machine's) cannot resume them."""
    folders = {"model": config.model, "caption_model": config.caption_model, "r3m_path": config.r3m_path,
               "resnet_path": config.networks.resnet_path}  # fmt: skip
    return {name: content_digest(path) for name, path in folders.items() if path is not None and Path(path).exists()}


def _same_weights(path: Path, now: dict[str, str]) -> dict[str, str]:
    """Records the digests in `path` (weights.json), after checking that no model changed since the first run."""
    before = json.loads(path.read_text()) if path.is_file() else {}
    changed = sorted(name for name in now if name in before and before[name] != now[name])
    if changed:
        raise ValueError(
            f"{path.parent} holds cells computed from other weights of {', '.join(changed)} (the files changed"
            " since: retrained?); choose another --out, or delete it to start over"
        )
    write_text_atomic(path, json.dumps(before | now, indent=2) + "\n")
    return before | now


def _jsonable(config: BenchmarkConfig) -> dict[str, Any]:
    return json.loads(json.dumps(asdict(config), default=str))
