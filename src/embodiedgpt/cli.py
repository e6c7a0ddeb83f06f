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


# --- eval ------------------------------------------------------------------------------------------------------------
def _eval_options(args: argparse.Namespace) -> Any:
    from embodiedgpt.inference import GenerationOptions

    return GenerationOptions(max_new_tokens=args.max_new_tokens) if args.max_new_tokens else None


def _print_summary(out: str) -> None:
    print((Path(out) / "table.md").read_text())
    print(f"per-item results in {Path(out) / 'results.json'}")


def cmd_eval(args: argparse.Namespace) -> int:
    from embodiedgpt.evaluation import tasks
    from embodiedgpt.evaluation.runner import model_specs

    models, out = model_specs(args.model or []), Path(args.out)
    common = {"limit": args.limit, "options": _eval_options(args), "progress": not args.quiet}
    if args.task == "caption":
        predictions = {k: Path(v) for k, v in model_specs(args.predictions or []).items()}
        tasks.evaluate_captions(
            models,
            Path(args.annotations),
            Path(args.images),
            out,
            predictions=predictions,
            meteor=not args.no_meteor,
            spice=args.spice,
            **common,
        )
    elif args.task == "vqa":
        tasks.evaluate_vqa(
            models,
            Path(args.questions),
            Path(args.annotations),
            Path(args.images),
            out,
            image_pattern=args.image_pattern,
            **common,
        )
    elif args.task == "egovqa":
        tasks.evaluate_egovqa(models, args.data, out, **common)
    else:
        tasks.evaluate_planning(models, args.data, out, with_task=args.with_task, **common)
    _print_summary(args.out)
    return 0


def cmd_quality(args: argparse.Namespace) -> int:
    from embodiedgpt.evaluation import quality

    out = Path(args.out)
    if args.action == "collect":
        from embodiedgpt.evaluation.runner import model_specs
        from embodiedgpt.evaluation.tasks import collect_quality_answers

        collect_quality_answers(model_specs(args.model), Path(args.questions), out, progress=not args.quiet)
        print(f"wrote {out}")
        return 0
    if args.action == "sheet":
        written = quality.export_sheet(quality.load_items(args.answers), out, seed=args.seed)
        print(f"rating sheet: {written['html']} (form) and {written['csv']}; keep {written['key']} to yourself")
        return 0
    if args.action == "import":
        ratings, problems = quality.import_sheets(args.sheets, args.key)
    else:
        from embodiedgpt.egocot.llm import OpenAIChatBackend, SampleCache
        from embodiedgpt.evaluation.judge import judge, ratings_of, write_judgements

        backend = OpenAIChatBackend(args.base_url, args.judge_model)
        judgements = judge(quality.load_items(args.answers), backend, SampleCache(out / "cache"))
        write_judgements(judgements, out / "judge_raw.jsonl")
        ratings, problems = ratings_of(judgements, args.judge_model)
    for problem in problems:
        print(f"problem: {problem}", file=sys.stderr)
    quality.quality_report(quality.aggregate(ratings), ratings, problems, out)
    _print_summary(args.out)
    return 0


# --- serve / webui ---------------------------------------------------------------------------------------------------
TOKEN_VARIABLE = "EMBODIEDGPT_API_TOKEN"


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def server_token(host: str, no_auth: bool) -> str | None:
    """The bearer token from the environment; serving beyond loopback without one needs --no-auth."""
    import os

    token = os.environ.get(TOKEN_VARIABLE) or None
    if token is None and not no_auth and not _is_loopback(host):
        raise ValueError(f"serving on {host} without a token: set {TOKEN_VARIABLE} (or pass --no-auth)")
    return token


def _need(module: str, extra: str) -> None:
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise ImportError(f"{module} is not installed: pip install 'embodiedgpt[{extra}]'")


def cmd_serve(args: argparse.Namespace) -> int:
    _need("fastapi", "serve")
    _need("uvicorn", "serve")
    import uvicorn

    from embodiedgpt.serving.actions import ActionServer
    from embodiedgpt.serving.app import create_app
    from embodiedgpt.serving.engine import Engine
    from embodiedgpt.serving.inputs import Limits

    token = server_token(args.host, args.no_auth)
    engine = Engine.from_folder(args.model, device=args.device, max_waiting=args.queue)
    actions = None
    if args.policy:
        batch = 1 if args.no_batching else args.max_batch
        actions = ActionServer(engine, args.policy, max_batch=batch, queue_size=args.queue * 8)
    root = Path(args.allow_local_images) if args.allow_local_images else None
    limits = Limits(max_new_tokens=args.max_new_tokens, local_image_root=root)
    app = create_app(engine, actions=actions, limits=limits, token=token)
    print(f"serving {engine.name} on http://{args.host}:{args.port} (auth {'on' if token else 'off'})")
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0


def cmd_webui(args: argparse.Namespace) -> int:
    _need("gradio", "serve")
    from embodiedgpt.serving.engine import Engine
    from embodiedgpt.serving.webui import build_demo

    token = server_token(args.host, args.no_auth)  # with a token, Gradio asks for user "embodiedgpt" + the token
    engine = Engine.from_folder(args.model, device=args.device)
    auth = ("embodiedgpt", token) if token else None
    build_demo(engine).launch(server_name=args.host, server_port=args.port, share=False, auth=auth)
    return 0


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
    from embodiedgpt.models.policy_networks import NetworkConfig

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
    networks = config.networks
    if args.resnet or args.loss:
        networks = NetworkConfig(**{**networks.__dict__, "resnet_path": args.resnet or networks.resnet_path,
                                 "loss": args.loss or networks.loss})  # fmt: skip
    config = replace(config, bc=bc, networks=networks, **changes)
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

    evaluation = sub.add_parser("eval", help="captioning, VQA and planning metrics; the quality study")
    tasks = evaluation.add_subparsers(dest="task", required=True)
    for task, about in (
        ("caption", "BLEU, METEOR, ROUGE-L, CIDEr(-D) on COCO-format references"),
        ("vqa", "VQA accuracy on VQA v2 files"),
        ("egovqa", "exact match on question-answer records (EgoVQA)"),
        ("plan", "plan parse rate, (verb, argument) precision / recall / F1, exact match"),
    ):
        p = tasks.add_parser(task, help=about)
        p.add_argument("--model", action="append", help="DIR or NAME=DIR (repeat to compare models)")
        p.add_argument("--out", default=f"runs/eval-{task}")
        p.add_argument("--limit", type=int, help="only the first N items")
        p.add_argument("--max-new-tokens", type=int)
        p.add_argument("--quiet", action="store_true")
        p.set_defaults(handler=cmd_eval)
        if task == "caption":
            p.add_argument("--annotations", required=True, help="captions_val2014.json layout")
            p.add_argument("--images", required=True)
            p.add_argument("--predictions", action="append", help="NAME=FILE in the COCO results layout")
            p.add_argument("--no-meteor", action="store_true")
            p.add_argument("--spice", action="store_true", help="where Stanford CoreNLP's models are present")
        elif task == "vqa":
            p.add_argument("--questions", required=True)
            p.add_argument("--annotations", required=True)
            p.add_argument("--images", required=True)
            p.add_argument("--image-pattern", default="COCO_val2014_{image_id:012d}.jpg")
        else:
            p.add_argument("--data", action="append", required=True, help="FORMAT:PATH, e.g. egocot-shards:runs/b")
            if task == "plan":
                p.add_argument("--with-task", action="store_true", help="give the reference task in the prompt")
    p = tasks.add_parser("quality", help="the five-criterion study (Table 1): sheets for raters or an LLM judge")
    steps = p.add_subparsers(dest="action", required=True)
    q = steps.add_parser("collect", help="add models' answers to a questions file")
    q.add_argument("--model", action="append", required=True, help="DIR or NAME=DIR")
    q.add_argument("--questions", required=True, help='JSONL of {"item", "image", "question"}')
    q.add_argument("--out", required=True, help="the answers JSONL to write")
    q = steps.add_parser("sheet", help="an anonymised, shuffled rating sheet (HTML form + CSV) and its key")
    q.add_argument("--answers", required=True)
    q.add_argument("--out", default="runs/quality-sheet")
    q.add_argument("--seed", type=int, default=0)
    q = steps.add_parser("import", help="aggregate returned sheets into Table 1")
    q.add_argument("--key", required=True)
    q.add_argument("--sheets", nargs="+", required=True)
    q.add_argument("--out", default="runs/quality")
    q = steps.add_parser("judge", help="an LLM judge over an OpenAI-compatible endpoint (key from OPENAI_API_KEY)")
    q.add_argument("--answers", required=True)
    q.add_argument("--base-url", required=True)
    q.add_argument("--judge-model", required=True)
    q.add_argument("--out", default="runs/quality-judge")
    for q in steps.choices.values():
        q.add_argument("--quiet", action="store_true")
        q.set_defaults(handler=cmd_quality)

    p = sub.add_parser("serve", help="the REST API: OpenAI-compatible chat, /v1/plan, /v1/act (FastAPI + uvicorn)")
    p.add_argument("--model", required=True)
    p.add_argument("--policy", help="a saved policy folder, for /v1/act")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default="cpu")
    p.add_argument("--allow-local-images", metavar="DIR", help="let image_url name local files under DIR")
    p.add_argument("--max-new-tokens", type=int, default=512, help="the most tokens a request may ask for")
    p.add_argument("--max-batch", type=int, default=16, help="act calls per forward pass")
    p.add_argument("--no-batching", action="store_true")
    p.add_argument("--queue", type=int, default=8, help="generation requests waiting at most (then 503)")
    p.add_argument("--no-auth", action="store_true", help=f"serve beyond loopback without {TOKEN_VARIABLE}")
    p.set_defaults(handler=cmd_serve)

    p = sub.add_parser("webui", help="the Gradio web demo: chat about an image or video, plans as tables")
    p.add_argument("--model", required=True)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=7860)
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-auth", action="store_true", help=f"serve beyond loopback without {TOKEN_VARIABLE}")
    p.set_defaults(handler=cmd_webui)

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
