"""Grounding from the simulator's state: the kitchen's gripper and handle positions from forward kinematics of a
recorded state equal the live simulation's, and an expert's rollout is described as the env's own checks say."""

from __future__ import annotations

import numpy as np
import pytest

from embodiedgpt.envs import make_env, make_expert
from embodiedgpt.envs.expert_plans import plan_direction, with_direction
from embodiedgpt.envs.grounding import KITCHEN_STATES, describe, positions
from embodiedgpt.envs.kitchen import GRIPPER_SITE, kitchen_task
from embodiedgpt.keys import OBS_ENV_STATE
from embodiedgpt.processing.plan_format import format_plan


def expert_rollout(task: str, seed: int) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]], bool]:
    """Environment states of an expert episode, the live sites (gripper, handle) at each, and its success."""
    import mujoco

    env = make_env("kitchen", task, camera="left", size=8, terminate_on_success=True)
    expert = make_expert("kitchen", task)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    site, sim = kitchen_task(task).handle_site, env.unwrapped
    states, live, done, info = [], [], False, {"success": False}
    while not done:
        states.append(np.asarray(obs[OBS_ENV_STATE], dtype=np.float64))
        mujoco.mj_kinematics(sim.model, sim.data)  # a step leaves the sites of the state before its integration
        live.append((sim.data.site(GRIPPER_SITE).xpos.copy(), sim.data.site(site).xpos.copy()))
        obs, _, terminated, truncated, info = env.step(expert.select_action(obs))
        done = terminated or truncated
    env.close()
    return states, live, bool(info["success"])


@pytest.mark.parametrize("task", ["microwave", "light-switch"])
def test_kitchen_positions_from_a_recorded_state_equal_the_simulations(task):
    states, live, success = expert_rollout(task, seed=21)
    hand, thing = positions(task, np.stack(states))
    np.testing.assert_allclose(hand, np.stack([g for g, _ in live]), atol=1e-4)  # states are stored as float32
    np.testing.assert_allclose(thing, np.stack([h for _, h in live]), atol=1e-4)
    assert success
    first, last = describe(task, states[0], states[0]), describe(task, states[-1], states[0])
    thing_name, before, after = KITCHEN_STATES[task]
    assert (first.thing, first.state, last.state) == (thing_name, before, after)
    assert first.how_far == "far" and last.how_far in {"at the gripper", "near"}  # the expert ends at the handle


def test_kitchen_states_of_the_wrong_width_are_refused():
    with pytest.raises(ValueError, match="kitchen environment states have 62 values"):
        positions("microwave", np.zeros((2, 39)))


def test_a_kitchen_recording_gives_grounded_narrations_frames_and_questions(tmp_path):
    from embodiedgpt.control.record import RecordConfig, record
    from embodiedgpt.data.lerobot import EpisodeDataset
    from embodiedgpt.demo.world import grounded_frames, grounded_narrations

    record(RecordConfig("kitchen", "light-switch", 1, ("overview",), 16, seed=21), tmp_path / "demos", progress=False)
    dataset = EpisodeDataset(tmp_path / "demos")
    narrations, scenes = grounded_narrations(dataset, "light-switch", 0, 2)
    assert [when for when, _ in narrations] == [0.25, 0.75]
    first, last = (caption for _, caption in narrations)
    assert first.startswith("C turn on the light switch; the light switch is ") and first.endswith("the light is off")
    assert "near the gripper" in last  # three quarters in, the gripper is at the switch
    states = dataset.episode(0, []).environment_state
    assert describe("light-switch", states[-1], states[0]).state == "the light is on"  # it ends in the goal
    assert scenes[first].questions()[2] == ("What state is the light switch in?", "the light is off")
    rows = grounded_frames(dataset, "light-switch", [0], "overview", 10, tmp_path / "images", ("grounded", "plain"))
    captions = rows.captions
    assert len(rows.questions) == 3 * len(captions) and (tmp_path / "images" / captions[0]["image"]).is_file()
    assert captions[0]["caption"].startswith("a robot arm about to turn on the light switch; the light switch is far")
    # a plan query per frame: the episode's plan grounded on its first frame, answered with the frame's scene
    first_scene = describe("light-switch", states[0], states[0])
    plans = {"grounded": format_plan(with_direction(dataset.recorded_plan(0), first_scene.direction)),
             "plain": format_plan(dataset.recorded_plan(0))}  # fmt: skip
    assert f"({first_scene.direction})" in plans["grounded"] and plan_direction(plans["plain"]) is None
    for kind, plan in plans.items():
        assert [row["image"] for row in rows.plan_queries[kind]] == [row["image"] for row in captions]
        for row, caption in zip(rows.plan_queries[kind], captions, strict=True):
            question, answer = row["conversations"]
            assert question == {"from": "human", "value": f"<image>\n{plan}"}
            assert answer["from"] == "gpt" and caption["caption"].endswith("; " + answer["value"])
    assert grounded_frames(dataset, "light-switch", [0], "overview", 10, tmp_path / "images").plan_queries == {}
    with pytest.raises(ValueError, match=r"plan queries \['aloud'\]: expected some of"):
        grounded_frames(dataset, "light-switch", [0], "overview", 10, tmp_path / "images", ("aloud",))


def test_the_kitchen_demo_is_one_policy_for_the_five_tasks_seen_from_one_view():
    from embodiedgpt.demo.pipeline import SCALES
    from embodiedgpt.envs.kitchen import KITCHEN_TASK_NAMES

    kitchen = SCALES["kitchen"]
    assert kitchen.suite == "kitchen" and kitchen.multitask and set(kitchen.tasks) == set(KITCHEN_TASK_NAMES)
    assert kitchen.views == ("overview",) == (kitchen.control_view,) and "embodiedgpt" in kitchen.variants
    assert kitchen.horizon is None  # each task's own
