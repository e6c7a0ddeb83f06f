"""The environments as gymnasium knows them: an id per task after `import embodiedgpt.envs`, `make` / `make_vec`
with `make_env`'s options, `check_env` on every one, the simulators' own frame rates, and no forked renderer."""

from __future__ import annotations

import multiprocessing

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from embodiedgpt.envs import PAPER_TASKS, make_env
from embodiedgpt.envs.registration import METAWORLD_V3_TASKS, env_id, register_environments

IDS = register_environments()


def test_every_metaworld_v3_task_and_kitchen_task_has_an_id():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert list(METAWORLD_V3_TASKS) == list(ALL_V3_ENVIRONMENTS)
    assert len(IDS) == len(METAWORLD_V3_TASKS) + len(PAPER_TASKS["kitchen"]) == 55
    assert all(name in gym.registry for name in IDS)
    assert "embodiedgpt/metaworld-drawer-open-v3" in IDS and "embodiedgpt/kitchen-microwave" in IDS
    assert register_environments() == IDS  # registering again changes nothing


@pytest.mark.slow
@pytest.mark.parametrize("name", IDS)
def test_check_env_passes_on_every_id(name):
    env = gym.make(name, size=32)
    try:
        check_env(env.unwrapped, skip_render_check=False)
    finally:
        env.close()


def test_make_takes_make_envs_options_and_matches_it():
    by_id = gym.make(env_id("metaworld", "drawer-open-v3"), camera=["left", "right"], size=32, horizon=7)
    direct = make_env("metaworld", "drawer-open-v3", camera=["left", "right"], size=32, horizon=7)
    try:
        a, _ = by_id.reset(seed=3)
        b, _ = direct.reset(seed=3)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a if k != "task")
        action = np.full(4, 0.3, np.float32)
        steps = 0
        while True:
            _, _, terminated, truncated, _ = by_id.step(action)
            steps += 1
            if terminated or truncated:
                break
        assert steps == 7  # the env's own horizon, not a gymnasium TimeLimit
        with pytest.raises(ValueError, match="render_mode 'human'"):
            gym.make(env_id("kitchen", "microwave"), render_mode="human")
    finally:
        by_id.close()
        direct.close()


def test_render_fps_is_the_simulators_rate_so_recorded_videos_play_in_real_time():
    drawer = gym.make(env_id("metaworld", "drawer-open-v3"), size=32)
    kitchen = gym.make(env_id("kitchen", "microwave"), size=32)
    try:
        assert drawer.metadata["render_fps"] == pytest.approx(80.0)  # Meta-World: dt = 12.5 ms
        assert kitchen.metadata["render_fps"] == pytest.approx(12.5)  # Franka Kitchen: 80 ms per step
        assert drawer.unwrapped.fps == drawer.metadata["render_fps"]
    finally:
        drawer.close()
        kitchen.close()


@pytest.mark.slow
def test_make_vec_starts_spawned_workers_and_refuses_fork():
    envs = gym.make_vec(env_id("metaworld", "drawer-open-v3"), num_envs=2, size=32, horizon=5)
    try:
        assert isinstance(envs, gym.vector.AsyncVectorEnv)
        obs, _ = envs.reset(seed=[1, 2])
        assert obs["observation.images.left"].shape == (2, 32, 32, 3)
        _, rewards, *_ = envs.step(np.zeros((2, 4), np.float32))
        assert rewards.shape == (2,)
    finally:
        envs.close()
    with pytest.raises(ValueError, match="context='fork': a forked simulator worker"):
        gym.make_vec(env_id("metaworld", "drawer-open-v3"), num_envs=2, context="fork")


def _render_in_child(queue) -> None:
    env = make_env("metaworld", "drawer-open-v3", size=32)
    try:
        env.reset(seed=0)
        queue.put("rendered")
    except RuntimeError as error:
        queue.put(str(error))


def test_a_process_forked_after_rendering_is_refused_with_the_way_out():
    env = make_env("metaworld", "drawer-open-v3", size=32)
    env.reset(seed=0)  # the parent renders
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_render_in_child, args=(queue,))
    child.start()
    message = queue.get(timeout=60)
    child.join(timeout=60)
    env.close()
    assert "was forked from process" in message and "'spawn'" in message
