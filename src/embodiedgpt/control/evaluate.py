"""Closed-loop evaluation: success rate of a policy over fresh random resets, several envs at once.

Episodes run in rounds of `num_envs` (gymnasium's vector API, one worker process per env): every env of a round
is reset with its own seed (`seed + episode`), stepped until all are done, and the finished ones idle. A policy
with `batched = True` gets the batched observation, with `active` marking the rows still in their episode (the
others' actions are unused, so a policy may skip them); any other policy is copied once per env, so stateful
policies (the scripted experts, a policy with a history) keep one state per episode. Envs whose episode is over
render nothing until the next round (their images repeat), since rendering is most of a step's cost.

By default an episode ends at its first success ("success within the horizon"). R3M reported Meta-World success
at the last step of a 500-step episode: pass `terminate_on_success=False` and read `success_at_end`.
"""

from __future__ import annotations

import atexit
import copy
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from embodiedgpt.envs import make_env
from embodiedgpt.keys import ACTIVE, SUCCESS, TASK, image_key
from embodiedgpt.processing.video import VideoWriter
from embodiedgpt.runinfo import run_environment

EVAL_INFO = "eval_info.json"


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    success: bool  # at any step
    success_at_end: bool
    steps: int
    video: str | None = None


@dataclass
class EvalResult:
    suite: str
    task: str
    camera: str
    seed: int
    episodes: list[EpisodeResult] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes])) if self.episodes else 0.0

    @property
    def success_rate_at_end(self) -> float:
        return float(np.mean([e.success_at_end for e in self.episodes])) if self.episodes else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "suite": self.suite,
            "task": self.task,
            "camera": self.camera,
            "seed": self.seed,
            "num_episodes": len(self.episodes),
            "success_rate": self.success_rate,
            "success_rate_at_end": self.success_rate_at_end,
            "per_episode": [asdict(e) for e in self.episodes],
        }


class RandomPolicy:
    """Uniform actions in [-1, 1]: the floor every success rate is read against."""

    batched = True

    def __init__(self, action_dim: int, seed: int = 0) -> None:
        self.action_dim, self.rng = action_dim, np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        batch = len(next(v for k, v in obs.items() if k != TASK))
        return self.rng.uniform(-1.0, 1.0, size=(batch, self.action_dim))


def _unbatch(obs: dict[str, Any], index: int) -> dict[str, Any]:
    return {key: value[index] for key, value in obs.items()}


def evaluate(
    policy: Any,
    suite: str,
    task: str,
    camera: str = "left",
    episodes: int = 10,
    seed: int = 0,
    *,
    size: int = 224,
    num_envs: int = 2,
    out: str | Path | None = None,
    max_videos: int = 2,
    terminate_on_success: bool = True,
    horizon: int | None = None,
    progress: bool = True,
    keep_envs: bool = False,
) -> EvalResult:
    """Success rate of `policy` (`reset()` / `select_action(obs)`) on `episodes` fresh resets. With `out`, writes
    `eval_info.json` and the first `max_videos` rollouts as mp4 there. With `keep_envs`, the env processes stay for
    the next call with the same settings (every episode is reset with its seed, so results do not change; starting
    them costs seconds a call); `close_kept_envs` ends them, as does the interpreter's exit."""
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes {episodes} and num_envs {num_envs}: expected at least 1 each")
    num_envs = min(num_envs, episodes)
    options: dict[str, Any] = {"terminate_on_success": terminate_on_success}
    if horizon is not None:
        options["horizon"] = horizon
    key = (suite, task, camera, size, tuple(sorted(options.items())), num_envs)
    envs = _KEPT.get(key) if keep_envs else None
    if envs is None:
        envs = _vector_envs(partial(make_env, suite, task, camera, size, **options), num_envs)
        if keep_envs:
            close_kept_envs()  # one set kept at a time: each holds num_envs processes
            _KEPT[key] = envs
            # registered now, after mujoco's own exit handler (they run last-in first-out): an in-process
            # renderer must be closed before mujoco terminates EGL
            atexit.unregister(close_kept_envs)
            atexit.register(close_kept_envs)
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    batched = bool(getattr(policy, "batched", False))
    result = EvalResult(suite, task, camera, seed)
    try:
        fps = float(envs.get_attr("fps")[0])
        bar = tqdm(total=episodes, desc=f"evaluate {task} ({camera})", disable=not progress)
        for start in range(0, episodes, num_envs):
            count = min(num_envs, episodes - start)
            round_results = _run_round(envs, policy, batched, start, count, seed, camera, out_dir, max_videos, fps)
            result.episodes.extend(round_results)
            bar.update(count)
        bar.close()
    except BaseException:  # a round broken off leaves its envs mid-episode: never reuse them
        _KEPT.pop(key, None)
        envs.close()
        raise
    if not keep_envs:
        envs.close()
    if out_dir is not None:
        info = result.to_dict() | {"environment": run_environment(), "size": size, "horizon": horizon}
        (out_dir / EVAL_INFO).write_text(json.dumps(info, indent=2) + "\n")
    return result


_KEPT: dict[tuple[Any, ...], Any] = {}  # settings -> the vector env kept by evaluate(keep_envs=True)


def close_kept_envs() -> None:
    while _KEPT:
        _KEPT.popitem()[1].close()


def _vector_envs(factory: Callable[[], Any], num_envs: int) -> Any:
    import gymnasium as gym

    vector_cls = gym.vector.AsyncVectorEnv if num_envs > 1 else gym.vector.SyncVectorEnv
    # spawn, not fork: a forked worker inherits the parent's EGL/OpenGL state and can hang on its first render.
    # Shared memory stays on: without it gymnasium 1.4's worker does not clear its autoreset flag on reset(), and
    # the first step of the next round would be an autoreset instead of a step.
    extra: dict[str, Any] = {"context": "spawn"} if num_envs > 1 else {}
    return vector_cls([factory] * num_envs, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP, **extra)


def _run_round(
    envs: Any,
    policy: Any,
    batched: bool,
    start: int,
    count: int,
    seed: int,
    camera: str,
    out_dir: Path | None,
    max_videos: int,
    fps: float,
) -> list[EpisodeResult]:
    n = envs.num_envs
    seeds = [seed + start + i for i in range(n)]
    tasks = np.array(envs.get_attr("task_text"))  # a shared-memory vector env hands back its text blank
    active = np.arange(n) < count
    envs.set_attr("render_images", list(active))  # idle and finished envs render nothing (their images repeat)
    obs, _ = envs.reset(seed=seeds)
    obs[TASK] = tasks
    policies = [policy] if batched else [copy.deepcopy(policy) for _ in range(count)]
    for p in policies:
        p.reset()
    success, last, steps = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, int)
    recording = [i for i in range(count) if out_dir is not None and start + i < max_videos]
    frames: dict[int, list[np.ndarray]] = {i: [obs[image_key(camera)][i]] for i in recording}
    action_dim = envs.single_action_space.shape[0]
    while active.any():
        if batched:  # the rows of finished episodes are marked: a policy may skip them (their actions are unused)
            actions = policies[0].select_action(obs | {ACTIVE: active.copy()})
            actions = np.asarray(actions, dtype=np.float32).reshape(n, action_dim)
        else:
            actions = np.zeros((n, action_dim), np.float32)
            for i in map(int, np.flatnonzero(active)):
                actions[i] = policies[i].select_action(_unbatch(obs, i))
        actions[~active] = 0.0
        obs, _, terminated, truncated, info = envs.step(actions)
        obs[TASK] = tasks
        step_success = np.asarray(info[SUCCESS], dtype=bool)
        was_active = active.copy()
        for i in map(int, np.flatnonzero(active)):
            steps[i] += 1
            success[i] |= step_success[i]
            last[i] = step_success[i]
            if i in frames:
                frames[i].append(obs[image_key(camera)][i])
            if terminated[i] or truncated[i]:
                active[i] = False
        if active.any() and (active != was_active).any():
            envs.set_attr("render_images", list(active))
    results = []
    for i in range(count):
        video = None
        if i in frames and out_dir is not None:
            video = f"episode_{start + i:03d}.mp4"
            with VideoWriter(out_dir / video, fps, frames[i][0].shape[:2]) as writer:
                for frame in frames[i]:
                    writer.write(frame)
        results.append(EpisodeResult(start + i, seeds[i], bool(success[i]), bool(last[i]), int(steps[i]), video))
    return results


def evaluate_tasks(
    make_policy: Callable[[str], Any],
    suite: str,
    tasks: Sequence[str],
    cameras: Sequence[str],
    out: str | Path,
    *,
    episodes: int = 20,
    seed: int = 0,
    size: int = 224,
    num_envs: int = 2,
    videos: int = 2,
) -> list[EvalResult]:
    """`evaluate` for every task and camera, with a fresh `make_policy(task)` each, into OUT/<task>/<camera>/."""
    results = []
    for task in tasks:
        for camera in cameras:
            policy, folder = make_policy(task), Path(out) / task / camera
            options: dict[str, Any] = {"size": size, "num_envs": num_envs, "out": folder, "max_videos": videos}
            results.append(evaluate(policy, suite, task, camera, episodes, seed, **options))
    return results
