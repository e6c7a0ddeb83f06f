"""`embodiedgpt demo`: the whole EmbodiedGPT loop on a world the demo builds itself, in phases that each leave their
result in OUT/phases/<phase>.json (a rerun skips finished phases; every phase resumes its own partial work too).

    record    scripted-expert demonstrations in Meta-World (the standard scale records the control view alone, the
              large one two views), or in the Franka Kitchen (the kitchen scale), with each episode's plan
    egocot    EgoCOT and EgoVQA built from them by the project's builders (the expert's plans stand in for the LLM)
    train     a tokenizer and the model from scratch with the project's trainer: captions (stage-1 style), then
              chain-of-thought planning and VQA on the 8-keyframe clips (stage-3 style), and beside it the same
              stage 3 on the clips' captions alone (the - CoT / BLIP-2 [Ego4D] model); the vision encoder and
              the LLM train too, since no pretrained weights exist here
    plans     plans for the held-out demonstration videos: task and action-sequence accuracy, and whether the
              reach step names the direction the clip's grounded plan names
    control   the plan-queried policy by behaviour cloning on 10 and 25 demonstrations, beside the - closed-loop
              and - CoT ablations and the R3M-style baseline, evaluated on the same fresh resets; at the kitchen
              scale one policy for all five tasks of the one scene, where only the plan says which task
    report    report.md, demo.json, loss and success plots, rollout GIFs
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from embodiedgpt.configs import PRESETS as MODEL_PRESETS
from embodiedgpt.configuration import Config, at_least, greater_than, one_of, override, rule, seed_range, share
from embodiedgpt.control.bc import BCConfig
from embodiedgpt.control.record import RecordConfig, record
from embodiedgpt.data.lerobot import EpisodeDataset
from embodiedgpt.demo.world import (
    PLAN_QUERIES,
    ExpertPlanBackend,
    GroundedRows,
    Narrations,
    grounded_frames,
    grounded_narrations,
    recorded_plans,
    task_narrations,
    video_uid,
    write_episode_videos,
    write_narrations,
)
from embodiedgpt.envs.expert_plans import direction_correct
from embodiedgpt.fileio import write_text_atomic

PHASES = ("record", "egocot", "train", "plans", "probe", "control", "report")
CAPTION_VARIANTS = {"no-cot", "blip2"}  # the variants that read the captions-only model


@dataclass(frozen=True)
class DemoConfig(Config):
    suite: str = "metaworld"  # or "kitchen"
    section = "demo"
    tasks: tuple[str, ...] = ("drawer-open-v3", "button-press-topdown-v3", "hammer-v3")
    episodes: int = 25  # per task
    held_out: int = 5  # per task: the last episodes, never seen by the model's training
    views: tuple[str, ...] = ("left", "right")
    size: int = 112
    model_preset: str = "demo"
    model_overrides: dict[str, Any] = field(default_factory=dict)
    caption_steps: int = 120
    grounding_stride: int = 6  # every how many steps a frame is captioned from the simulator's state (stage 1)
    narration_moments: int = 1  # > 1: that many grounded narrations (and clips) per video, through the builders
    grounding_questions: int = 60  # held-out grounded questions asked after training
    former_only: float = 0.0  # the share of grounded and EgoVQA questions only the former reads (`DataSource`)
    plan_queries: str = "off"  # or a PLAN_QUERIES kind: train on grounded frames asked with the episode's plan
    probe_stride: int = 8
    probe_episodes: int = 15  # per task
    workers: int = 1  # control cells at once (spawned processes; on 2 cores 2 workers were no faster)
    plan_steps: int = 90
    batch_size: int = 16
    lr: float = 1e-3
    plan_tokens: int = 128
    bc_demos: tuple[int, ...] = (25,)  # the paper's 25-demonstration column (10 too at the large scale)
    bc_steps: int = 1000  # 600 was measured too few: r3m on drawer-open fell from 6 / 8 to 1 / 8 resets
    bc_eval_every: int | None = None  # None: only at the end (then the best is the final)
    eval_episodes: int = 8
    eval_envs: int = 4  # env processes at once: the policy's encoders run on batches this large
    horizon: int | None = 120  # None: the suite's (the kitchen's 50 / 80 steps per task)
    multitask: bool = False  # control: one policy for every task (the kitchen's: one scene, five tasks)
    control_view: str = "left"
    variants: tuple[str, ...] = ("embodiedgpt", "no-closed-loop", "no-cot", "r3m")
    control_tasks: tuple[str, ...] | None = ("drawer-open-v3", "button-press-topdown-v3")  # None: all tasks
    resnet_size: int = 64  # z_global's input size (ResNet-50's cost falls with the square of it)
    resnet_layout: str = "resnet50"
    input_norm: str = "block"  # the policy head's (models/policy_networks.py): "block" or R3M's "batchnorm"
    precision: str = "fp32"  # of the frozen encoders in the probe and the control loop (bf16 loses z_instance:
    # the probe's mean R² fell from 0.71 to 0.59 with the same model, and bf16 is 4x slower without AMX)
    seed: int = 0

    def problems(self) -> list[str]:
        problems = rule(
            0 < self.held_out < self.episodes,
            f"held_out must be between 1 and episodes - 1 ({self.episodes - 1}), got {self.held_out}",
        )
        problems += rule(
            bool(self.bc_demos) and max(self.bc_demos) <= self.episodes,
            f"bc_demos must be at most the {self.episodes} recorded episodes, got {self.bc_demos}",
        )
        problems += rule(
            self.control_view in self.views, f"control_view {self.control_view!r} is not among {self.views}"
        )
        counts = ("caption_steps", "plan_steps", "batch_size", "plan_tokens", "bc_steps", "eval_episodes", "eval_envs",
                  "grounding_stride", "grounding_questions", "probe_stride", "probe_episodes",
                  "workers", "narration_moments")  # fmt: skip
        problems += at_least(self, 1, *counts) + at_least(self, 8, "size", "resnet_size") + greater_than(self, 0, "lr")
        problems += one_of(self, "precision", ("fp32", "bf16")) + seed_range(self)
        problems += share(self, "former_only") + one_of(self, "plan_queries", ("off", *PLAN_QUERIES))
        problems += one_of(self, "suite", ("metaworld", "kitchen"))
        if self.horizon is not None:
            problems += at_least(self, 1, "horizon")
        return problems + one_of(self, "model_preset", sorted(MODEL_PRESETS))


# the demo's scales (named apart from the model presets: a scale picks the world, the steps and a model preset)
SCALES: dict[str, DemoConfig] = {
    # 10 minutes on 2 cores: two tasks (the third cost a third of recording and probing), 60 planning steps (90:
    # ~80 s more, hammer's action sequences right to the last step), z_global from 48 px (64: ~30 s more), the
    # control view alone (the right one cost 30 s of recording), control on one task with the three variants that
    # need no captions-only model (- CoT's model and cells cost ~135 s); the `cpu` protocol of `control benchmark`
    # is the measurement of all four methods on three tasks
    "standard": DemoConfig(
        tasks=("drawer-open-v3", "hammer-v3"),  # hammer: a task that needs vision (README, the cpu protocol)
        plan_steps=60,
        resnet_size=48,
        views=("left",),
        control_tasks=("drawer-open-v3",),
        variants=("embodiedgpt", "no-closed-loop", "r3m"),
        narration_moments=3,  # grounded clips: probe 0.60 -> 0.68, held-out "how far" and "state" answers up
        probe_episodes=10,
        eval_envs=8,  # the 8 test resets in one round
    ),
    "smoke": DemoConfig(
        tasks=("drawer-open-v3", "button-press-topdown-v3"),
        episodes=3,
        narration_moments=2,
        former_only=0.5,  # the CI test's scale runs that path too, and the plan queries'
        plan_queries="grounded",
        held_out=1,
        size=32,
        model_preset="tiny",
        caption_steps=20,
        plan_steps=30,
        batch_size=4,
        plan_tokens=24,
        bc_demos=(1, 2),
        bc_steps=40,
        bc_eval_every=None,
        eval_episodes=1,
        horizon=20,
        control_tasks=("drawer-open-v3",),
        resnet_size=32,
        resnet_layout="tiny",
        precision="fp32",
    ),
    "large": DemoConfig(  # issue 18's grounded corpus: 5 tasks x 60 episodes x 2 views x 4 grounded moments
        tasks=("drawer-open-v3", "button-press-topdown-v3", "hammer-v3", "assembly-v3", "bin-picking-v3"),
        episodes=60,
        narration_moments=4,
        size=224,
        caption_steps=1500,
        plan_steps=3000,
        bc_demos=(10, 25),
        bc_steps=20_000,
        bc_eval_every=1000,
        probe_episodes=30,
        eval_episodes=50,
        horizon=500,
        control_tasks=None,
        resnet_size=224,
    ),
    # beyond the paper (issue 18): the five kitchen tasks of one scene, seen from behind the arm; one policy for
    # all of them, told apart only by the plan (the variants without text can only guess)
    "kitchen": DemoConfig(
        suite="kitchen",
        tasks=("microwave", "slide-cabinet", "hinge-cabinet", "light-switch", "bottom-burner"),
        views=("overview",),
        control_view="overview",
        narration_moments=3,
        horizon=None,
        multitask=True,
        control_tasks=None,
        variants=("embodiedgpt", "no-closed-loop", "r3m"),
    ),
}


class Demo:
    def __init__(self, config: DemoConfig, out: str | Path, *, progress: bool = True, log: Callable = print) -> None:
        self.config, self.out, self.progress, self.log = config, Path(out), progress, log

    # --- bookkeeping ---------------------------------------------------------------------------------------------
    def _phase_file(self, name: str) -> Path:
        return self.out / "phases" / f"{name}.json"

    def run(self) -> dict[str, Any]:
        self.out.mkdir(parents=True, exist_ok=True)
        settings = json.loads(json.dumps(asdict(self.config)))
        saved = self.out / "demo_config.json"
        if saved.is_file() and json.loads(saved.read_text()) != settings:
            raise ValueError(f"{self.out} holds a demo with other settings; pass --fresh or choose another --out")
        write_text_atomic(saved, json.dumps(settings, indent=2) + "\n")
        results: dict[str, Any] = {}
        for name in PHASES:
            path = self._phase_file(name)
            if path.is_file():
                results[name] = json.loads(path.read_text())
                self.log(f"[{name}] done before ({results[name]['elapsed_s']:.1f} s then): reused")
                continue
            self.log(f"[{name}] ...")
            start = time.perf_counter()
            result = getattr(self, f"_{name}")(results)
            result["elapsed_s"] = time.perf_counter() - start
            path.parent.mkdir(exist_ok=True)
            write_text_atomic(path, json.dumps(result, indent=2) + "\n")
            results[name] = result
            self.log(f"[{name}] {result['elapsed_s']:.1f} s")
        return results

    # --- phases --------------------------------------------------------------------------------------------------
    def _record(self, results: dict[str, Any]) -> dict[str, Any]:
        c = self.config
        configs = [RecordConfig(c.suite, task, c.episodes, c.views, c.size, seed=c.seed) for task in c.tasks]
        # the job is control.record's own function: a worker imports that light module, not this one (torch)
        with ProcessPoolExecutor(min(2, len(configs)), mp_context=get_context("spawn")) as pool:
            list(pool.map(partial(record, progress=False), configs, [self.out / "demos" / t for t in c.tasks]))
        counts = {task: len(EpisodeDataset(self.out / "demos" / task)) for task in c.tasks}
        return {"episodes": counts, "views": list(c.views), "size": c.size}

    def _egocot(self, results: dict[str, Any]) -> dict[str, Any]:
        from embodiedgpt.egocot.pipeline import BuildConfig, Builder, Kind
        from embodiedgpt.llm_client import SampleCache, Sampler

        c, world = self.config, self.out / "world"
        splits: dict[str, list[tuple[str, Narrations]]] = {"train": [], "heldout": []}
        plans, scenes = {}, {}
        for task in c.tasks:
            dataset = EpisodeDataset(self.out / "demos" / task)
            text = dataset.episode(0, []).task
            train = list(range(c.episodes - c.held_out))
            plans[text] = [recorded_plans(dataset)[i] for i in train]
            narrated = [task_narrations(text)] * c.episodes  # per episode; the same for each of its views
            if c.narration_moments > 1:
                for i in range(c.episodes):
                    narrated[i], asked = grounded_narrations(dataset, task, i, c.narration_moments)
                    scenes.update(asked)
            for view in c.views:  # every recorded view is a video of its own
                named = None if view == c.control_view else view
                write_episode_videos(dataset, task, range(c.episodes), view, world / "videos", named)
                for i in range(c.episodes):
                    splits["train" if i in train else "heldout"].append((video_uid(task, i, named), narrated[i]))
        for split, entries in splits.items():
            write_narrations(entries, world / f"narrations_{split}.json")
        backend = ExpertPlanBackend(plans, scenes)
        sampler = Sampler(backend, SampleCache(world / "llm_cache"), concurrency=1)
        manifests = {}
        builds: tuple[tuple[Kind, str], ...] = (("egocot", "train"), ("egovqa", "train"), ("egocot", "heldout"))
        for kind, split in builds:
            build = BuildConfig(
                str(world / f"narrations_{split}.json"),
                str(world / "videos"),
                str(world / f"{kind}_{split}"),
                kind=kind,
                alpha=1.0,
                size=c.size,
            )
            manifests[f"{kind}_{split}"] = Builder(build, sampler).run(progress=self.progress).counts
        counts = {}
        plan_queries = () if c.plan_queries == "off" else (c.plan_queries,)
        for split, episodes in (
            ("train", range(c.episodes - c.held_out)),
            ("heldout", range(c.episodes - c.held_out, c.episodes)),
        ):
            rows = GroundedRows()
            for task in c.tasks:
                for view in c.views:  # grounded frames from every recorded view
                    rows.extend(grounded_frames(EpisodeDataset(self.out / "demos" / task), task, episodes, view,
                                                c.grounding_stride, world / "grounded" / "images",
                                                plan_queries))  # fmt: skip
            grounded = world / "grounded"
            lines = "".join(json.dumps(row) + "\n" for row in rows.captions)
            write_text_atomic(grounded / f"captions_{split}.jsonl", lines)
            write_text_atomic(grounded / f"questions_{split}.json", json.dumps(rows.questions) + "\n")
            for which, queries in rows.plan_queries.items():
                write_text_atomic(grounded / f"plan_queries_{which}_{split}.json", json.dumps(queries) + "\n")
            counts[split] = {"frames": len(rows.captions), "questions": len(rows.questions)}
        return {"builds": manifests, "grounded": counts}

    def _train(self, results: dict[str, Any]) -> dict[str, Any]:
        from embodiedgpt.training.config import TrainConfig
        from embodiedgpt.training.trainer import Trainer

        c, world, train_dir = self.config, self.out / "world", self.out / "train"
        images, former_only = f"root={world / 'grounded' / 'images'}", f"former_only={c.former_only:g}"
        questions = f"llava:{world / 'grounded' / 'questions_train.json'},{images},{former_only}"
        captions = f"image-text:{world / 'grounded' / 'captions_train.jsonl'},{images}"
        # the plan queries only the former reads (former_only=1): the LLM must find the scene in its queries
        plan_file = world / "grounded" / f"plan_queries_{c.plan_queries}_train.json"
        plan_queries = [f"llava:{plan_file},{images},former_only=1"] if c.plan_queries != "off" else []
        common: dict[str, Any] = {
            "batch_size": c.batch_size,
            "micro_batch_size": c.batch_size,
            "lr": c.lr,
            "seed": c.seed,
            "val_fraction": 0.1,
            "eval_every": 100,
            "save_every": 100,
            "tensorboard": False,
            "max_grad_norm": 1.0,
        }
        stage1 = TrainConfig(
            stage=1,
            out=str(train_dir / "captions"),
            preset=c.model_preset,
            model=dict(c.model_overrides),
            data=[captions, questions, *plan_queries],
            steps=c.caption_steps,
            extra_trainable=["vision", "language_model"],
            **common,
        )
        first = Trainer(stage1, progress=self.progress).run(resume=True)
        stage3 = TrainConfig(
            stage=3,
            out=str(train_dir / "plans"),
            init=str(first.final),
            data=[  # the grounded questions and captions stay in the mix, so that planning does not erase them
                f"egocot-shards:{world / 'egocot_train'}",
                f"egocot-shards:{world / 'egovqa_train'},weight=0.5,{former_only}",
                f"{questions},weight=0.15",
                f"{captions},weight=0.15",
                *(f"{source},weight=0.15" for source in plan_queries),
            ],
            steps=c.plan_steps,
            extra_trainable=["vision", "language_model"],  # the former keeps its stage-1 reading, as in the paper
            **common,
        )
        second = Trainer(stage3, progress=self.progress).run(resume=True)
        runs = {"captions": first, "plans": second}
        if CAPTION_VARIANTS & set(c.variants):  # BLIP-2 [Ego4D] / - CoT: the same stage 3 on the captions alone
            stage3_captions = replace(stage3, out=str(train_dir / "captions-only"),
                                      data=[f"egocot-captions:{world / 'egocot_train'}"])  # fmt: skip
            runs["captions-only"] = Trainer(stage3_captions, progress=self.progress).run(resume=True)
        folders = {"plans": self.out / "model", "captions-only": self.out / "caption_model"}
        for name, folder in folders.items():
            if name in runs:
                shutil.rmtree(folder, ignore_errors=True)
                shutil.copytree(runs[name].final, folder)
        losses = {name: [row["loss"] for row in result.history.get("train", [])] for name, result in runs.items()}
        val = {name: result.history.get("val", []) for name, result in runs.items()}
        return {"model": str(folders["plans"]), "train_loss": losses, "val_loss": val}

    def _plans(self, results: dict[str, Any]) -> dict[str, Any]:
        """Listing 1 alone on every held-out clip (the video must show the task), scored by the evaluation suite."""
        from embodiedgpt.data.records import read_egocot_shards
        from embodiedgpt.evaluation.tasks import score_planning
        from embodiedgpt.inference import GenerationOptions

        records = list(read_egocot_shards(self.out / "world" / "egocot_heldout"))
        options = GenerationOptions(max_new_tokens=self.config.plan_tokens)
        models = {"model": self.out / "model"}
        summary, rows = score_planning(models, records, self.out / "plans", options=options, progress=self.progress)
        scores = summary["model"]
        per_task = {
            task: {"count": row["count"], "task_accuracy": row["task_accuracy"], "action_accuracy": row["exact_match"]}
            for task, row in scores["per_task"].items()
        }
        plans = [
            {
                "video": row["video_uid"],
                "expected": row["reference"],
                "generated": row["model"]["plan"],
                "parsed": row["model"]["parsed"],
                "task_correct": row["model"]["task_correct"],
                "actions_correct": row["model"]["exact"],
                "action_f1": row["model"]["f1"],
                "direction_correct": direction_correct(row["reference"], row["model"]["plan"]),
            }
            for row in rows
        ]
        directions = [p["direction_correct"] for p in plans if p["direction_correct"] is not None]
        return {
            "count": scores["count"],
            "parsed": scores["parse_rate"],
            "task_accuracy": scores["task_accuracy"],
            "action_accuracy": scores["exact_match"],
            "action_f1": scores["mean_f1"],
            "direction_accuracy": sum(directions) / len(directions) if directions else None,
            "directions": len(directions),
            "per_task": per_task,
            "plans": plans,
            "grounding": self._grounding_accuracy(),
        }

    def _grounding_accuracy(self) -> dict[str, Any]:
        """The grounded questions and captions of held-out resets' frames (about `grounding_questions` questions,
        from evenly spaced frames, each frame with all its questions and its caption), answered greedily (in
        batches, kept as they are made: a killed phase resumes) and scored by exact match, per kind (where the
        object is, how far, its state; the caption whole, and its scene part): does the model say what the state
        says?"""
        from embodiedgpt.evaluation.runner import Job, generate_answers
        from embodiedgpt.inference import GenerationOptions, caption_prompt

        grounded = self.out / "world" / "grounded"
        questions = json.loads((grounded / "questions_heldout.json").read_text())
        captions = [json.loads(line) for line in (grounded / "captions_heldout.jsonl").read_text().splitlines()]
        frames = [row["image"] for row in captions]  # every few frames, each with all its questions and its caption
        chosen = set(frames[:: max(1, len(frames) * 3 // self.config.grounding_questions)])
        asked = [(row["image"], *(turn["value"].split("\n")[-1] for turn in row["conversations"]))
                 for row in questions if row["image"] in chosen]  # fmt: skip
        asked += [(row["image"], caption_prompt("image"), row["caption"]) for row in captions if row["image"] in chosen]
        answers: dict[str, str] = {}
        for is_caption, tokens in ((False, 16), (True, 48)):
            jobs = [Job(f"{image}|{question}", question, image=grounded / "images" / image)
                    for image, question, _ in asked if (question == caption_prompt("image")) == is_caption]  # fmt: skip
            answers |= generate_answers(
                self.out / "model", jobs, self.out / "plans" / f"grounding_{'captions' if is_caption else 'vqa'}.jsonl",
                GenerationOptions(max_new_tokens=tokens), progress=self.progress,
                transform=lambda text: text.strip().rstrip("."),
            )  # fmt: skip
        kinds: dict[str, list[bool]] = {}
        examples: list[dict[str, str]] = []
        for image, question, expected in asked:
            answer = answers[f"{image}|{question}"]
            is_caption = question == caption_prompt("image")
            if is_caption:
                kinds.setdefault("Caption, whole", []).append(answer == expected)
                scene = answer.split("; ", 1)[1] if "; " in answer else ""
                kinds.setdefault("Caption, the scene part", []).append(scene == expected.split("; ", 1)[1])
            else:
                kinds.setdefault(" ".join(question.split(" ")[0:2]), []).append(answer == expected)
            if len(examples) < 3 or (is_caption and len(examples) == 3):  # three answers and a caption
                examples.append({"question": question, "expected": expected, "answer": answer})
        accuracy = {kind: sum(hits) / len(hits) for kind, hits in kinds.items()}
        return {"accuracy": accuracy, "count": {k: len(v) for k, v in kinds.items()}, "examples": examples}

    def _probe(self, results: dict[str, Any]) -> dict[str, Any]:
        from embodiedgpt.control.policy import EmbodiedGPTPolicyConfig, build_extractor
        from embodiedgpt.control.probe import POOLED, ProbeConfig, run_probe, summary
        from embodiedgpt.models.policy_networks import NetworkConfig

        c = self.config
        networks = NetworkConfig(resnet_layout=c.resnet_layout, resnet_image_size=c.resnet_size)
        policy = EmbodiedGPTPolicyConfig(
            variant="embodiedgpt", camera=c.control_view, networks=networks, precision=c.precision,
            plan_tokens=c.plan_tokens, model=str(self.out / "model"),
        )  # fmt: skip
        datasets = {task: EpisodeDataset(self.out / "demos" / task) for task in c.tasks}
        config = ProbeConfig(stride=c.probe_stride, max_episodes=min(c.probe_episodes, c.episodes))
        report = run_probe(build_extractor(policy), datasets, c.control_view, config, self.out / "probe", self.progress)
        pooled = {POOLED: report[POOLED]} if POOLED in report else {}
        return {"tasks": report["tasks"], "summary": summary(report["tasks"]), **pooled}

    def _control(self, results: dict[str, Any]) -> dict[str, Any]:
        from embodiedgpt.control.benchmark import BenchmarkConfig, run_benchmark
        from embodiedgpt.models.policy_networks import NetworkConfig

        c = self.config
        config = BenchmarkConfig(
            c.suite,
            c.control_tasks or c.tasks,
            model=str(self.out / "model"),
            caption_model=str(self.out / "caption_model") if CAPTION_VARIANTS & set(c.variants) else None,
            variants=c.variants,
            demos=c.bc_demos,
            views=(c.control_view,),
            seeds=1,
            episodes=c.eval_episodes,
            num_envs=c.eval_envs,
            size=c.size,
            horizon=c.horizon,
            precision=c.precision,
            plan_tokens=c.plan_tokens,
            demos_dir=str(self.out / "demos"),
            bc=BCConfig(steps=c.bc_steps, eval_every=c.bc_eval_every or c.bc_steps, seed=c.seed),
            networks=NetworkConfig(
                resnet_layout=c.resnet_layout, resnet_image_size=c.resnet_size, input_norm=c.input_norm
            ),
            multitask=c.multitask,
        )
        report = run_benchmark(config, self.out / "control", progress=self.progress, workers=c.workers)
        return {"cells": report["cells"], "skipped": report["skipped"], "global_encoder": report["global_encoder"]}

    def _report(self, results: dict[str, Any]) -> dict[str, Any]:
        from embodiedgpt.demo.demo_report import write_report

        return write_report(results, self.config, self.out)


def run_demo(
    scale: str, out: str | Path, *, fresh: bool = False, progress: bool = True, overrides: dict[str, Any] | None = None
) -> dict:
    """The demo at `scale`, its settings changed by `overrides` (dotted keys, as `--set` gives them)."""
    if scale not in SCALES:
        raise ValueError(f"demo scale {scale!r}: expected one of {sorted(SCALES)}")
    config = override(SCALES[scale], overrides or {})
    if fresh:
        shutil.rmtree(out, ignore_errors=True)
    return Demo(config, out, progress=progress).run()


__all__ = ["PHASES", "SCALES", "Demo", "DemoConfig", "run_demo"]
