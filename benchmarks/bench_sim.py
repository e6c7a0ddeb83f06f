"""Simulation throughput: stepping, stepping + rendering (1 / 2 cameras, 84 / 224 px, fast / stock render
settings), and the demonstration recorder as a fraction of expert + stepping + rendering (goal >= 90 %).

    python benchmarks/bench_sim.py [--steps 150]

All rows run in this one process, so ratios compare like with like.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

import embodiedgpt  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from embodiedgpt.control.record import RecordConfig, record
from embodiedgpt.envs import make_env, make_expert

TASKS = {"metaworld": "drawer-open-v3", "kitchen": "slide-cabinet"}


def steps_per_second(suite: str, cameras: list[str], size: int, quality: str, steps: int) -> float:
    env = make_env(suite, TASKS[suite], camera=cameras, size=size, render_quality=quality, horizon=10_000)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    env.step(np.zeros(env.action_dim))  # warm-up: the first render builds the GL context
    start = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, env.action_dim))
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def expert_loop_fps(suite: str, cameras: list[str], size: int, episodes: int) -> float:
    """What the recorder does, minus the recording: expert, step, render until success + 10 steps. Timed from the
    construction of the env and the expert, as `recorder_fps` is (the recorder builds its own)."""
    start = time.perf_counter()
    env, expert = make_env(suite, TASKS[suite], camera=cameras, size=size), make_expert(suite, TASKS[suite])
    frames = 0
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        expert.reset()
        after = 0
        while True:
            obs, _, terminated, truncated, info = env.step(expert.select_action(obs))
            frames += 1
            after += int(info["success"] or after > 0)
            if terminated or truncated or after > 10:
                break
    elapsed = time.perf_counter() - start
    env.close()
    return frames / elapsed


def recorder_fps(suite: str, cameras: list[str], size: int, episodes: int) -> float:
    out = Path(tempfile.mkdtemp(prefix="bench-record-"))
    try:
        config = RecordConfig(suite, TASKS[suite], episodes=episodes, cameras=tuple(cameras), size=size)
        start = time.perf_counter()
        writer = record(config, out, progress=False)
        return writer.total_frames / (time.perf_counter() - start)
    finally:
        shutil.rmtree(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--episodes", type=int, default=4)
    args = parser.parse_args()
    print("| suite | cameras | size | render | steps/s |\n|---|---|---|---|---|")
    for suite in ("metaworld", "kitchen"):
        print(f"| {suite} | none | - | - | {steps_per_second(suite, [], 8, 'fast', 4 * args.steps):.0f} |")
        for size in (84, 224):
            for cameras in (["left"], ["left", "right"]):
                for quality in ("fast", "stock"):
                    n = args.steps if quality == "fast" else max(20, args.steps // 5)
                    rate = steps_per_second(suite, cameras, size, quality, n)
                    print(f"| {suite} | {len(cameras)} | {size} | {quality} | {rate:.1f} |")
    print("\n| suite | cameras, size | expert + step + render (frames/s) | recorder (frames/s) | ratio |")
    print("|---|---|---|---|---|")
    for suite in ("metaworld", "kitchen"):
        for size in (84, 224):
            baseline = expert_loop_fps(suite, ["left", "right"], size, args.episodes)
            recorded = recorder_fps(suite, ["left", "right"], size, args.episodes)
            print(f"| {suite} | 2 x {size} | {baseline:.1f} | {recorded:.1f} | {100 * recorded / baseline:.0f} % |")


if __name__ == "__main__":
    main()
