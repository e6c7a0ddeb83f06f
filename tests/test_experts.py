"""Scripted experts on a handful of seeds (the 100-reset verification is `embodiedgpt verify-experts`)."""

from __future__ import annotations

import numpy as np
import pytest

from embodiedgpt.envs import PAPER_TASKS, make_env, make_expert
from embodiedgpt.envs.expert_plans import phase_actions
from embodiedgpt.envs.kitchen import kitchen_task


def run_expert(suite: str, task: str, seed: int) -> tuple[bool, list[str], int]:
    env = make_env(suite, task, camera="left", size=8, terminate_on_success=True)
    expert = make_expert(suite, task)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    phases, done, info = [], False, {"success": False}
    while not done:
        action = expert.select_action(obs)
        assert action.shape == env.action_space.shape and np.all(np.abs(action) <= 1.0)
        phases.append(expert.phase)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    env.close()
    return info["success"], phases, len(phases)


@pytest.mark.parametrize("task", PAPER_TASKS["metaworld"])
def test_metaworld_expert_solves_fresh_layouts(task):
    for seed in (11, 12):
        success, phases, _ = run_expert("metaworld", task, seed)
        assert success, f"{task} seed {seed}"
        assert phases[0] == "reach" and len(phase_actions(task, phases)) >= 2


@pytest.mark.parametrize("task", PAPER_TASKS["kitchen"])
def test_kitchen_expert_solves_most_random_starts_within_the_horizon(task):
    runs = [run_expert("kitchen", task, seed) for seed in (21, 22, 23)]
    assert sum(success for success, _, _ in runs) >= 2, [(s, n) for s, _, n in runs]  # measured 90-100 %
    horizon = kitchen_task(task).horizon
    for _, phases, steps in runs:
        assert phases[0] == "reach" and "move" in phases and steps <= horizon


def test_metaworld_phases_follow_the_task():
    _, phases, _ = run_expert("metaworld", "drawer-open-v3", 3)
    assert [a.verb for a in phase_actions("drawer-open-v3", phases)] == ["reach", "pull"]


def test_experts_reject_a_state_of_the_other_suite():
    with pytest.raises(ValueError, match=r"expected Meta-World's \(39,\)"):
        make_expert("metaworld", "drawer-open-v3").select_action({"observation.environment_state": np.zeros(62)})
    with pytest.raises(ValueError, match=r"expected \(62,\)"):
        make_expert("kitchen", "microwave").select_action({"observation.environment_state": np.zeros(39)})
