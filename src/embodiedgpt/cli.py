"""The `embodiedgpt` command. Each subcommand is a thin `main` over the library; bad input ends in one line
`embodiedgpt: error: ...` and exit status 2, never a stack trace."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

from embodiedgpt.configs import PRESETS, EmbodiedGPTConfig
from embodiedgpt.control.record import RecordingError
from embodiedgpt.processing.plans import PlanParseError

Handler = Callable[[argparse.Namespace], int]


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _overrides(pairs: Sequence[str]) -> dict[str, Any]:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE, e.g. vision.hidden_size=64")
        out[key] = _parse_value(value)
    return out


def _config(args: argparse.Namespace) -> EmbodiedGPTConfig:
    return EmbodiedGPTConfig.from_preset(args.preset).with_overrides(_overrides(args.set))


# --- init / info ---------------------------------------------------------------------------------------------------
def cmd_init(args: argparse.Namespace) -> int:
    from embodiedgpt.factory import new_model

    model = new_model(_config(args), seed=args.seed)
    model.save_pretrained(args.out)
    print(f"wrote a randomly initialised {args.preset!r} model (seed {args.seed}) to {args.out}")
    return 0


def parameter_table(config: EmbodiedGPTConfig) -> str:
    """Parameter counts per module, built on the meta device (no memory, any size)."""
    from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration

    with torch.device("meta"):
        model = EmbodiedGPTForConditionalGeneration(config, load_pretrained_llm=False)
    counts = model.parameter_counts()
    rows = ["| module | parameters | trainable |", "|---|---:|---:|"]
    for name, c in counts.items():
        rows.append(f"| {name} | {c['total']:,} | {c['trainable']:,} |")
    total = sum(c["total"] for c in counts.values())
    trainable = sum(c["trainable"] for c in counts.values())
    rows.append(f"| **total** | {total:,} | {trainable:,} |")
    return "\n".join(rows)


def cmd_info(args: argparse.Namespace) -> int:
    if args.model:
        from embodiedgpt.models.embodiedgpt import CONFIG_NAME

        config = EmbodiedGPTConfig.load(Path(args.model) / CONFIG_NAME)
    else:
        config = _config(args)
    print(parameter_table(config))
    return 0


# --- generation commands -------------------------------------------------------------------------------------------
def _load(args: argparse.Namespace) -> tuple[Any, Any]:
    from embodiedgpt.inference import load_visual
    from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration

    model = EmbodiedGPTForConditionalGeneration.from_pretrained(args.model)
    if model.processor is None:
        raise ValueError(f"model folder {args.model} has no processor files (tokenizer/, processor_config.json)")
    return model, load_visual(model.processor, image=args.image, video=args.video)


def _options(args: argparse.Namespace) -> Any:
    from embodiedgpt.inference import GenerationOptions

    return GenerationOptions(
        max_new_tokens=args.max_new_tokens,
        do_sample=args.sample,
        temperature=args.temperature,
        top_p=args.top_p,
        top_k=args.top_k,
        seed=args.seed,
    )


def _single_turn(args: argparse.Namespace, prompt: str) -> str:
    from embodiedgpt.inference import respond
    from embodiedgpt.processing.processor import Message

    model, visual = _load(args)
    return respond(model, [Message("human", prompt)], visual, _options(args))


def cmd_caption(args: argparse.Namespace) -> int:
    from embodiedgpt.inference import caption_prompt

    print(_single_turn(args, args.prompt or caption_prompt("image" if args.image else "video")))
    return 0


def cmd_vqa(args: argparse.Namespace) -> int:
    from embodiedgpt.inference import vqa_prompt

    print(_single_turn(args, vqa_prompt(args.question, "image" if args.image else "video", ground=args.ground)))
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from embodiedgpt.inference import plan_prompt
    from embodiedgpt.processing.plans import parse_plan

    text = _single_turn(args, plan_prompt(args.task))
    result: dict[str, Any] = {"text": text}
    try:
        result["plan"] = parse_plan(text).to_dict()
    except PlanParseError as error:
        result["plan"], result["parse_error"] = None, str(error)
    print(text)
    print(json.dumps(result, indent=2))
    return 0


def cmd_chat(args: argparse.Namespace) -> int:
    from embodiedgpt.inference import respond
    from embodiedgpt.processing.processor import Message

    model, visual = _load(args)
    conversation: list[Message] = []
    for text in args.message or _typed_lines("you> "):
        if text.strip().lower() in ("exit", "quit"):
            break
        if not text.strip():
            continue
        conversation.append(Message("human", text))
        reply = respond(model, conversation, visual, _options(args))
        conversation.append(Message("assistant", reply or "..."))
        print(f"assistant> {reply}", flush=True)
    return 0


def _typed_lines(prompt: str) -> Iterator[str]:
    """Lines typed at `prompt` until end of input."""
    while True:
        try:
            yield input(prompt)
        except EOFError:
            return


# --- convert ---------------------------------------------------------------------------------------------------------
def cmd_convert(args: argparse.Namespace) -> int:
    from embodiedgpt.convert import convert, write

    if Path(args.out).exists() and not args.force:  # before the (long) conversion, not after it
        raise FileExistsError(f"{args.out} exists; pass --force to replace it")
    converted = convert(
        args.source, args.src, llm=args.llm, adapter=not args.no_adapter, allow_partial=args.allow_partial
    )
    write(converted, args.out, overwrite=args.force)
    print(converted.report.summary())
    print(f"wrote {args.out} (per-tensor report in {Path(args.out) / 'conversion.json'})")
    return 0


# --- demo ------------------------------------------------------------------------------------------------------------
def cmd_demo(args: argparse.Namespace) -> int:
    """The whole loop on a world the demo builds itself (see embodiedgpt/demo/pipeline.py)."""
    from embodiedgpt.demo.pipeline import run_demo

    start = time.perf_counter()
    results = run_demo(args.preset, args.out, fresh=args.fresh, progress=not args.quiet, seed=args.seed)
    print()
    print(results["report"]["tables"])
    print(f"report {results['report']['report']}; every number in {Path(args.out) / 'demo.json'}")
    print(f"elapsed {time.perf_counter() - start:.1f} s")
    return 0


# --- simulation -----------------------------------------------------------------------------------------------------
def cmd_record(args: argparse.Namespace) -> int:
    from embodiedgpt.control.record import RecordConfig, parse_cameras, record

    config = RecordConfig(
        suite=args.suite,
        task=args.task,
        episodes=args.episodes,
        cameras=parse_cameras(args.cameras),
        size=args.size,
        seed=args.seed,
        keep_failed=args.keep_failed,
        steps_after_success=args.steps_after_success,
        render_quality=args.render_quality,
    )
    writer = record(config, args.out)
    print(f"{args.out}: {writer.num_episodes} episodes, {writer.total_frames} frames ({writer.attempts} attempts)")
    return 0


def cmd_check_dataset(args: argparse.Namespace) -> int:
    from embodiedgpt.data.lerobot import check_dataset

    problems = check_dataset(args.path)
    for problem in problems:
        print(f"{args.path}: {problem}")
    if not problems:
        print(f"{args.path}: well formed")
    return 1 if problems else 0


def _evaluate_all(args: argparse.Namespace, tasks: Sequence[str], make_policy: Callable[[str], Any]) -> list[Any]:
    from embodiedgpt.control.evaluate import evaluate
    from embodiedgpt.control.record import parse_cameras
    from embodiedgpt.control.report import success_bar_chart, success_table

    results = []
    for task in tasks:
        for camera in parse_cameras(args.cameras):
            out = Path(args.out) / task / camera
            results.append(
                evaluate(
                    make_policy(task),
                    args.suite,
                    task,
                    camera,
                    args.episodes,
                    args.seed,
                    size=args.size,
                    num_envs=args.num_envs,
                    out=out,
                    max_videos=args.videos,
                )
            )
    print(success_table(results))
    chart = success_bar_chart(results, Path(args.out) / "success.png", title=f"{args.suite}: success rate")
    print(f"per-episode results in {args.out}/<task>/<camera>/eval_info.json; chart {chart}")
    return results


def cmd_evaluate(args: argparse.Namespace) -> int:
    from embodiedgpt.control.evaluate import RandomPolicy
    from embodiedgpt.envs import make_expert
    from embodiedgpt.envs.kitchen import KitchenEnv
    from embodiedgpt.envs.metaworld import MetaWorldEnv

    action_dim = (MetaWorldEnv if args.suite == "metaworld" else KitchenEnv).action_dim

    def make_policy(task: str) -> Any:
        if args.policy == "expert":
            return make_expert(args.suite, task)
        return RandomPolicy(action_dim, seed=args.seed)

    _evaluate_all(args, args.task, make_policy)
    return 0


def cmd_verify_experts(args: argparse.Namespace) -> int:
    from embodiedgpt.envs import PAPER_TASKS, make_expert

    results = _evaluate_all(args, args.task or PAPER_TASKS[args.suite], lambda task: make_expert(args.suite, task))
    below = [r.task for r in results if r.success_rate < args.target]
    if below:
        print(f"below the {100 * args.target:.0f} % target: {', '.join(below)}")
    return 1 if below else 0


# --- EgoCOT / EgoVQA ------------------------------------------------------------------------------------------------
def cmd_ego_build(args: argparse.Namespace) -> int:
    from embodiedgpt.egocot.pipeline import BuildConfig, Builder, Services

    services = Services(
        args.llm_base_url, args.llm_model, args.llm_local, args.clip, args.concurrency, args.budget, args.clip_bf16
    )
    sampler = services.sampler(args.out)  # checks the LLM options before anything runs
    config = BuildConfig(
        narrations=args.narrations,
        videos=args.videos,
        out=args.out,
        kind=args.kind,
        alpha=args.alpha,
        limit=args.limit,
        size=args.size,
        clip_format=args.clip_format,
        shard_size=args.shard_size,
        caption_threshold=args.caption_threshold,
        plan_threshold=args.plan_threshold,
    )
    builder = Builder(config, sampler, services.scorer())
    manifest = builder.run(ray_services=services if args.runner == "ray" else None)
    print("| stage | count |\n|---|---|")
    for name, count in manifest.counts.items():
        print(f"| {name} | {count} |")
    for reason, count in sorted(manifest.rejected.items()):
        print(f"| rejected: {reason} | {count} |")
    print(f"alpha {manifest.alpha:.2f} s; {sampler.requests} LLM requests this run; manifest {args.out}/manifest.json")
    return 0


# --- training ------------------------------------------------------------------------------------------------------
TRAIN_FLAGS = ("stage", "preset", "init", "out", "steps", "batch_size", "micro_batch_size", "lr", "precision", "seed")


def cmd_train(args: argparse.Namespace) -> int:
    from embodiedgpt.training.config import TrainConfig, resolve
    from embodiedgpt.training.distributed import init_distributed, shutdown_distributed
    from embodiedgpt.training.trainer import Trainer, TrainingInterrupted

    settings = TrainConfig.load(args.config) if args.config else {}
    flags = {name: getattr(args, name) for name in TRAIN_FLAGS if getattr(args, name) is not None}
    if args.data:
        flags["data"] = args.data
    config = resolve(settings, {**flags, **_overrides(args.set)})
    dist = init_distributed()
    try:
        result = Trainer(config, dist=dist, progress=not args.quiet).run(resume=args.resume)
    except TrainingInterrupted as interrupted:
        print(f"embodiedgpt: {interrupted}", file=sys.stderr)
        return 130
    finally:
        shutdown_distributed()
    if dist.is_main:
        loss = result.history["train"][-1]["loss"]
        print(f"stage {config.stage}: {len(result.trained)} trained tensors; final training loss {loss:.4f}")
        print(f"model {result.final}; curves {result.out / 'loss.png'}; metrics {result.out / 'metrics.json'}")
    return 0


# --- closed-loop control --------------------------------------------------------------------------------------------
def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(","))
    if not all(names):
        raise ValueError(f"{text!r}: expected a comma-separated list without empty entries")
    return names


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError as error:
        raise ValueError(f"{text!r}: expected comma-separated integers such as 10,25") from error


def cmd_control_benchmark(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from embodiedgpt.control.bc import BCConfig
    from embodiedgpt.control.benchmark import preset, run_benchmark
    from embodiedgpt.control.report import benchmark_table
    from embodiedgpt.models.policy import PolicyConfig

    config = preset(args.preset, args.suite)
    changes: dict[str, Any] = {"model": args.model, "caption_model": args.caption_model, "projected": args.projected}
    for name in ("seeds", "episodes", "size", "horizon", "num_envs", "precision", "pooling", "finetune"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    for name in ("tasks", "variants", "views"):
        if getattr(args, name):
            changes[name] = _names(getattr(args, name))
    if args.demos:
        changes["demos"] = _ints(args.demos)
    bc = config.bc
    if args.steps or args.eval_every:
        bc = BCConfig(steps=args.steps or bc.steps, eval_every=args.eval_every or bc.eval_every, lr=bc.lr)
    policy = config.policy
    if args.resnet or args.loss:
        policy = PolicyConfig(**{**policy.__dict__, "resnet_path": args.resnet or policy.resnet_path,
                                 "loss": args.loss or policy.loss})  # fmt: skip
    config = replace(config, bc=bc, policy=policy, **changes)
    report = run_benchmark(config, args.out, progress=not args.quiet)
    if report["cells"]:
        print(benchmark_table(report["cells"], config.suite)[0])
    for name, why in report["skipped"].items():
        print(f"skipped {name}: {why}")
    print(f"global features: {report['global_encoder']}")
    print(f"results {args.out}/results.json; table {args.out}/table.md; plots {args.out}/success_*.png")
    return 0


# --- parser ----------------------------------------------------------------------------------------------------------
def _add_preset(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")


def _add_generation(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="a saved model folder")
    visual = parser.add_mutually_exclusive_group(required=True)
    visual.add_argument("--image", help="an image file")
    visual.add_argument("--video", help="a video file or an .npy clip (T, 3, H, W)")
    parser.add_argument("--max-new-tokens", type=int, default=128)
    parser.add_argument("--sample", action="store_true", help="sample instead of greedy decoding")
    parser.add_argument("--temperature", type=float, default=0.7)
    parser.add_argument("--top-p", type=float, default=0.9)
    parser.add_argument("--top-k", type=int, default=20)
    parser.add_argument("--seed", type=int, default=None)


def _add_sim(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", choices=["metaworld", "kitchen"], required=True)
    parser.add_argument("--size", type=int, default=224, help="square image size in pixels")
    parser.add_argument("--seed", type=int, default=0)


def _add_evaluation(parser: argparse.ArgumentParser, episodes: int = 20) -> None:
    parser.add_argument("--cameras", default="left", help="comma-separated; each is evaluated on its own")
    parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--num-envs", type=int, default=2, help="worker processes")
    parser.add_argument("--videos", type=int, default=2, help="rollout videos kept per task and camera")
    parser.add_argument("--out", default="runs/eval")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="embodiedgpt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("init", help="write a randomly initialised model folder")
    _add_preset(p)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=cmd_init)

    p = sub.add_parser("info", help="parameter counts per module")
    _add_preset(p)
    p.add_argument("--model", help="read the config of a saved model folder instead of a preset")
    p.set_defaults(handler=cmd_info)

    p = sub.add_parser("caption", help="describe an image or video")
    _add_generation(p)
    p.add_argument("--prompt", help="replace the default caption prompt")
    p.set_defaults(handler=cmd_caption)

    p = sub.add_parser("vqa", help="answer a question about an image or video")
    _add_generation(p)
    p.add_argument("--question", required=True)
    p.add_argument("--ground", action="store_true", help='prefix "In the scene shown in this image, ..."')
    p.set_defaults(handler=cmd_vqa)

    p = sub.add_parser("plan", help="chain-of-thought embodied plan, printed and as JSON")
    _add_generation(p)
    p.add_argument("--task", help="the task, when the visual input does not show it")
    p.set_defaults(handler=cmd_plan)

    p = sub.add_parser("chat", help="multi-turn chat about an image or video")
    _add_generation(p)
    p.add_argument("--message", action="append", help="scripted human turns (otherwise read from stdin)")
    p.set_defaults(handler=cmd_chat)

    p = sub.add_parser("record", help="record scripted-expert demonstrations (LeRobot v3 layout, resumable)")
    _add_sim(p)
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--cameras", default="left,right")
    p.add_argument("--out", required=True)
    p.add_argument("--keep-failed", action="store_true", help="keep episodes the expert did not solve")
    p.add_argument("--steps-after-success", type=int, default=10)
    p.add_argument("--render-quality", choices=["fast", "stock"], default="fast")
    p.set_defaults(handler=cmd_record)

    p = sub.add_parser("check-dataset", help="check that a recorded folder is well formed")
    p.add_argument("path")
    p.set_defaults(handler=cmd_check_dataset)

    p = sub.add_parser("evaluate", help="success rate of a policy over fresh random resets")
    _add_sim(p)
    _add_evaluation(p)
    p.add_argument("--task", action="append", required=True, help="a task (repeat for several)")
    p.add_argument("--policy", choices=["expert", "random"], default="expert")
    p.set_defaults(handler=cmd_evaluate)

    p = sub.add_parser("verify-experts", help="the scripted experts' success over many resets, as a table")
    _add_sim(p)
    _add_evaluation(p, episodes=100)
    p.add_argument("--task", action="append", help="a task (default: the paper's five of the suite)")
    p.add_argument("--target", type=float, default=0.9, help="exit status 1 below this success rate")
    p.set_defaults(handler=cmd_verify_experts)

    for kind in ("egocot", "egovqa"):
        group = sub.add_parser(kind, help=f"{'EgoCOT' if kind == 'egocot' else 'EgoVQA'} builder")
        p = group.add_subparsers(dest="action", required=True).add_parser("build", help=f"build {kind} from narrations")
        p.add_argument("--narrations", required=True, help="Ego4D narration.json or EgoClip .csv")
        p.add_argument("--videos", required=True, help="folder of <video_uid>.mp4")
        p.add_argument("--out", required=True)
        p.add_argument("--llm-base-url", help="an OpenAI-compatible endpoint (key from OPENAI_API_KEY)")
        p.add_argument("--llm-model")
        p.add_argument("--llm-local", help="a local transformers causal LM folder instead")
        p.add_argument("--clip", help="a local CLIP folder; without it the CLIP filter is skipped")
        p.add_argument("--limit", type=int)
        p.add_argument("--alpha", type=float, help="clip scale in seconds (default: computed; paper 4.9)")
        p.add_argument("--size", type=int, default=224)
        p.add_argument("--clip-format", choices=["npy", "mp4"], default="npy", help="how keyframes are stored")
        p.add_argument("--shard-size", type=int, default=256)
        p.add_argument("--concurrency", type=int, default=4)
        p.add_argument("--budget", type=int, help="at most this many LLM requests in this run")
        p.add_argument("--caption-threshold", type=float, default=0.2)
        p.add_argument("--plan-threshold", type=float, default=0.2)
        p.add_argument("--clip-bf16", action="store_true", help="CLIP under bf16 autocast (faster on AMX CPUs)")
        p.add_argument("--runner", choices=["local", "ray"], default="local", help="ray: shards as Ray Data tasks")
        p.set_defaults(handler=cmd_ego_build, kind=kind)

    p = sub.add_parser("train", help="one training stage (0-3); runs under torchrun for several processes")
    p.add_argument("--config", help="a .json or .toml file of training settings (flags and --set override it)")
    p.add_argument("--stage", type=int, choices=[0, 1, 2, 3])
    p.add_argument("--data", action="append", help="FORMAT:PATH[,root=DIR][,weight=W] (repeat to mix)")
    p.add_argument("--preset", choices=sorted(PRESETS), help="a fresh model of this preset (default tiny)")
    p.add_argument("--init", help="start from this saved model folder, e.g. the previous stage's OUT/final")
    p.add_argument("--out")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", type=int, help="global batch per optimiser step")
    p.add_argument("--micro-batch-size", type=int, help="per process per forward (accumulation fills the rest)")
    p.add_argument("--lr", type=float)
    p.add_argument("--precision", choices=["fp32", "bf16", "fp16"])
    p.add_argument("--seed", type=int)
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any training setting; model.* too")
    p.set_defaults(handler=cmd_train)

    control = sub.add_parser("control", help="closed-loop control: behaviour cloning and the paper's protocol")
    p = control.add_subparsers(dest="action", required=True).add_parser(
        "benchmark", help="train and evaluate every variant x task x view x demos x seed cell (resumable)"
    )
    p.add_argument("--suite", choices=["metaworld", "kitchen"], required=True)
    p.add_argument("--preset", choices=["paper", "quick"], default="paper")
    p.add_argument("--tasks", help="comma-separated (default: the paper's five of the suite)")
    p.add_argument("--variants", help="comma-separated: embodiedgpt,no-closed-loop,no-cot,blip2,r3m")
    p.add_argument("--demos", help="numbers of demonstrations, e.g. 10,25")
    p.add_argument("--views", help="cameras, e.g. left,right")
    p.add_argument("--seeds", type=int)
    p.add_argument("--episodes", type=int, help="evaluation episodes at each evaluation")
    p.add_argument("--model", help="the EmbodiedGPT model folder (embodiedgpt, no-closed-loop)")
    p.add_argument("--caption-model", help="a captions-only model folder (no-cot, blip2)")
    p.add_argument("--resnet", help="a local transformers ResNet-50 folder (default: random weights, said so)")
    p.add_argument("--loss", choices=["gaussian", "mse"])
    p.add_argument("--steps", type=int, help="behaviour-cloning steps")
    p.add_argument("--eval-every", type=int)
    p.add_argument("--size", type=int)
    p.add_argument("--horizon", type=int)
    p.add_argument("--num-envs", type=int)
    p.add_argument("--precision", choices=["fp32", "bf16"])
    p.add_argument("--pooling", choices=["flatten", "mean"])
    p.add_argument("--projected", action="store_true", help="z_instance after the language mapping layer (z')")
    p.add_argument("--finetune", choices=["none", "queries", "queries+projection"], help="default: frozen")
    p.add_argument("--out", default="runs/control")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=cmd_control_benchmark)

    p = sub.add_parser("convert", help="InstructBLIP / BLIP-2 / the paper's release weights into this layout")
    p.add_argument("source", choices=["instructblip", "blip2", "release"], help="the layout of SRC")
    p.add_argument("src", help="a local Hugging Face model folder")
    p.add_argument("out", help="the folder to write (config.json, model.safetensors, tokenizers, conversion.json)")
    p.add_argument("--llm", help="a local LLaMA / Vicuna folder to use as the frozen LLM instead of SRC's")
    p.add_argument("--allow-partial", action="store_true", help="fill unmapped tensors freshly instead of failing")
    p.add_argument("--no-adapter", action="store_true", help="leave the prefix adapter out")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    p.set_defaults(handler=cmd_convert)

    p = sub.add_parser("demo", help="the main job: the whole EmbodiedGPT loop on its own small world (resumable)")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--preset", choices=["tiny", "demo", "large"], default="demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="start over instead of reusing finished phases")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except (FileNotFoundError, FileExistsError, ValueError, ImportError, PlanParseError, RecordingError) as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        print(f"embodiedgpt: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
