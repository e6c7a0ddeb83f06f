"""Simulation: `record` expert demonstrations, `check-dataset`, `evaluate` a policy, `verify-experts`."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from embodiedgpt.cli.common import add_set
from embodiedgpt.configuration import override, parse_assignments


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
    writer = record(override(config, parse_assignments(args.set)), args.out)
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


def _evaluate_and_report(args: argparse.Namespace, tasks: Sequence[str], make_policy: Callable[[str], Any]) -> list:
    from embodiedgpt.control.benchmark_report import success_bar_chart, success_table
    from embodiedgpt.control.evaluate import evaluate_tasks
    from embodiedgpt.control.record import parse_cameras

    results = evaluate_tasks(
        make_policy, args.suite, tasks, parse_cameras(args.cameras), args.out, episodes=args.episodes,
        seed=args.seed, size=args.size, num_envs=args.num_envs, videos=args.videos,
    )  # fmt: skip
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

    _evaluate_and_report(args, args.task, make_policy)
    return 0


def cmd_verify_experts(args: argparse.Namespace) -> int:
    from embodiedgpt.envs import PAPER_TASKS, make_expert

    tasks = args.task or PAPER_TASKS[args.suite]
    results = _evaluate_and_report(args, tasks, lambda task: make_expert(args.suite, task))
    below = [r.task for r in results if r.success_rate < args.target]
    if below:
        print(f"below the {100 * args.target:.0f} % target: {', '.join(below)}")
    return 1 if below else 0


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


def register(sub: Any) -> None:
    p = sub.add_parser("record", help="record scripted-expert demonstrations (LeRobot v3 layout, resumable)")
    _add_sim(p)
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--cameras", default="left,right")
    p.add_argument("--out", required=True)
    p.add_argument("--keep-failed", action="store_true", help="keep episodes the expert did not solve")
    p.add_argument("--steps-after-success", type=int, default=10)
    p.add_argument("--render-quality", choices=["fast", "stock"], default="fast")
    add_set(p, "recording")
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
