"""Recording scripted-expert demonstrations into a LeRobot-v3-style folder, resumable.

Attempt k of a recording resets the env with seed `seed + k`; only successful episodes are kept (unless asked),
each carrying its seed, the expert's phases and a chain-of-thought plan in the paper's format. The attempt counter
lives in the folder, so a killed run resumes with the next unseen seed: no episode is lost or recorded twice.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from embodiedgpt.configuration import Config, at_least, one_of, rule, seed_range
from embodiedgpt.data.lerobot import DatasetSpec, DatasetWriter
from embodiedgpt.envs import make_env, make_expert
from embodiedgpt.envs.expert_plans import demonstration_plan
from embodiedgpt.keys import SUCCESS
from embodiedgpt.processing.plan_format import format_plan


class RecordingError(RuntimeError):
    """The expert could not produce the episodes asked for."""


@dataclass(frozen=True)
class RecordConfig(Config):
    section = "recording"
    suite: str
    task: str
    episodes: int = 25
    cameras: tuple[str, ...] = ("left", "right")
    size: int = 224
    seed: int = 0
    keep_failed: bool = False
    # so that a policy also sees what follows the goal (see the notes on drawer-open); None: every step of the
    # horizon, success or not (appendix A: Meta-World demonstrations of 500 steps, Franka Kitchen of 50)
    steps_after_success: int | None = 10
    render_quality: str = "fast"
    max_attempts: int | None = None  # default: 2 x episodes + 10

    def problems(self) -> list[str]:
        problems = at_least(self, 1, "episodes") + at_least(self, 8, "size")
        if self.steps_after_success is not None:
            problems += at_least(self, 0, "steps_after_success")
        problems += rule(bool(self.cameras), "cameras must name at least one camera") + seed_range(self)
        problems += one_of(self, "render_quality", ("fast", "stock"))
        if self.max_attempts is not None:
            problems += at_least(self, 1, "max_attempts")
        return problems


def record(config: RecordConfig, out: str | Path, progress: bool = True) -> DatasetWriter:
    """Record until `out` holds `config.episodes` episodes; returns the writer (its `episodes` rows)."""
    env = make_env(  # the episode's end is the loop's to decide: steps after success, or the horizon
        config.suite, config.task, camera=list(config.cameras), size=config.size,
        render_quality=config.render_quality, terminate_on_success=False,
    )  # fmt: skip
    try:
        spec = DatasetSpec(
            fps=env.fps,
            cameras=tuple(config.cameras),
            image_size=config.size,
            state_dim=env.state_dim,
            environment_state_dim=env.environment_state_dim,
            action_dim=env.action_dim,
            robot_type="sawyer" if config.suite == "metaworld" else "franka",
            extra={"suite": config.suite, "task": config.task, "seed": config.seed, "horizon": env.horizon},
        )
        writer = DatasetWriter(out, spec)
        expert = make_expert(config.suite, config.task)
        max_attempts = config.max_attempts or 2 * config.episodes + 10
        bar = tqdm(
            total=config.episodes, initial=writer.num_episodes, desc=f"record {config.task}", disable=not progress
        )
        while writer.num_episodes < config.episodes:
            if writer.attempts >= max_attempts:
                raise RecordingError(
                    f"the {config.task} expert succeeded in {writer.num_episodes} of {writer.attempts} attempts; "
                    f"{config.episodes} episodes were asked for (raise max_attempts or pass keep_failed)"
                )
            kept = _record_attempt(env, expert, writer, config)
            writer.note_attempt()
            bar.update(int(kept))
        bar.close()
        return writer
    finally:
        env.close()


def _record_attempt(env: Any, expert: Any, writer: DatasetWriter, config: RecordConfig) -> bool:
    attempt = writer.attempts
    seed = config.seed + attempt
    obs, _ = env.reset(seed=seed)
    expert.reset()
    episode = writer.start_episode()
    phases: list[str] = []
    success, steps_since_success = False, 0
    try:
        while True:
            action = expert.select_action(obs)
            phases.append(expert.phase)
            next_obs, _, terminated, truncated, info = env.step(action)
            episode.add(obs, action, bool(info[SUCCESS]))
            obs = next_obs
            success = success or bool(info[SUCCESS])
            steps_since_success += int(success)
            after = config.steps_after_success
            if terminated or truncated or (after is not None and steps_since_success > after):
                break
    except BaseException:
        episode.discard()
        raise
    if not (success or config.keep_failed):
        episode.discard()
        return False
    plan = demonstration_plan(config.task, env.task_text, phases, variant=attempt)
    episode.commit(
        env.task_text,
        seed=seed,
        attempt=attempt,
        success=success,
        plan=format_plan(plan),
        plan_json=json.dumps(plan.to_dict()),
        phases=phases,
    )
    return True


def parse_cameras(text: str | Sequence[str]) -> tuple[str, ...]:
    names = [c.strip() for c in text.split(",")] if isinstance(text, str) else list(text)
    if not names or not all(names):
        raise ValueError(f"cameras {text!r}: expected a comma-separated list such as left,right")
    return tuple(names)
