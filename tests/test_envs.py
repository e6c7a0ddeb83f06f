"""The simulator wrappers: observation dict, seeding, cameras, horizon, kitchen randomisation and success."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from embodiedgpt.envs import make_env
from embodiedgpt.envs.rendering import CameraRenderer, CameraView, apply_render_quality, free_camera
from embodiedgpt.keys import OBS_ENV_STATE, OBS_STATE, TASK, image_key


@pytest.fixture(scope="module")
def drawer():
    env = make_env("metaworld", "drawer-open-v3", camera=["left", "right"], size=16)
    yield env
    env.close()


@pytest.fixture(scope="module")
def microwave():
    env = make_env("kitchen", "microwave", camera=["left", "right"], size=16)
    yield env
    env.close()


@pytest.mark.parametrize(
    ("fixture", "state_dim", "env_dim", "action_dim"), [("drawer", 4, 39, 4), ("microwave", 9, 62, 9)]
)
def test_observation_dict(request, fixture, state_dim, env_dim, action_dim):
    env = request.getfixturevalue(fixture)
    obs, info = env.reset(seed=0)
    assert info == {"success": False}
    for camera in ("left", "right"):
        image = obs[image_key(camera)]
        assert image.shape == (16, 16, 3) and image.dtype == np.uint8 and image.std() > 0
    assert obs[OBS_STATE].shape == (state_dim,) and obs[OBS_STATE].dtype == np.float32
    assert obs[OBS_ENV_STATE].shape == (env_dim,)
    assert isinstance(obs[TASK], str) and obs[TASK]
    assert env.action_space.shape == (action_dim,)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(np.zeros(action_dim))
    assert set(info) == {"success"} and reward == float(info["success"]) and not terminated and not truncated


def test_metaworld_state_is_hand_and_gripper_of_the_full_state(drawer):
    obs, _ = drawer.reset(seed=3)
    np.testing.assert_array_equal(obs[OBS_STATE], obs[OBS_ENV_STATE][:4])


def test_same_seed_same_layout_new_seed_new_layout(drawer):
    first, _ = drawer.reset(seed=7)
    again, _ = drawer.reset(seed=7)
    other, _ = drawer.reset(seed=8)
    np.testing.assert_array_equal(first[OBS_ENV_STATE], again[OBS_ENV_STATE])
    np.testing.assert_array_equal(first[image_key("left")], again[image_key("left")])
    objects = slice(4, 7)  # the drawer handle: re-drawn at every reset, not one of 50 fixed variations
    assert not np.allclose(first[OBS_ENV_STATE][objects], other[OBS_ENV_STATE][objects])


def test_layouts_are_not_a_fixed_list():
    env = make_env("metaworld", "button-press-topdown-v3", camera="left", size=8)
    positions = {tuple(np.round(env.reset(seed=s)[0][OBS_ENV_STATE][4:7], 4)) for s in range(60)}
    env.close()
    assert len(positions) == 60


def test_horizon_truncates_and_then_refuses():
    env = make_env("metaworld", "drawer-open-v3", camera="left", size=8, horizon=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(4))[3] for _ in range(3)]
    assert flags == [False, False, True]
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(4))
    env.close()


def test_bad_inputs_are_named(drawer):
    with pytest.raises(ValueError, match="suite 'atari'"):
        make_env("atari", "pong")
    with pytest.raises(ValueError, match="Meta-World task 'drawer-open-v9'"):
        make_env("metaworld", "drawer-open-v9")
    with pytest.raises(ValueError, match="kitchen task 'kettle'"):
        make_env("kitchen", "kettle")
    with pytest.raises(ValueError, match=r"camera 'top'.*corner3"):
        make_env("metaworld", "drawer-open-v3", camera="top", size=8)
    drawer.reset(seed=0)
    with pytest.raises(ValueError, match=r"action has shape \(9,\): expected \(4,\)"):
        drawer.step(np.zeros(9))
    with pytest.raises(ValueError, match="not finite"):
        drawer.step(np.array([0.0, np.nan, 0.0, 0.0]))


def test_stock_corner_cameras_are_turned_upright(drawer):
    drawer.reset(seed=0)
    raw = CameraRenderer(drawer.model, 16, {"c": CameraView("c", stock="corner3")})
    turned = CameraRenderer(drawer.model, 16, {"c": CameraView("c", stock="corner3", rotate_180=True)})
    np.testing.assert_array_equal(turned.render(drawer.data, "c"), raw.render(drawer.data, "c")[::-1, ::-1])
    raw.close()
    turned.close()


def test_free_camera_points_from_position_to_target():
    side = free_camera((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert side.distance == pytest.approx(1.0) and side.azimuth == pytest.approx(180.0)
    assert side.elevation == pytest.approx(0.0)
    above = free_camera((0.0, 0.0, 2.0), (0.0, 0.0, 0.0))
    assert above.distance == pytest.approx(2.0) and above.elevation == pytest.approx(-90.0)
    with pytest.raises(ValueError, match="its own position"):
        free_camera((1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="either a stock camera"):
        CameraView("x")


def test_fast_render_quality_is_set_on_the_model(drawer):
    model = drawer.model
    assert model.vis.quality.offsamples == 0 and not model.light_castshadow.any() and not model.mat_reflectance.any()
    with pytest.raises(ValueError, match="render quality 'ugly'"):
        apply_render_quality(model, "ugly")  # type: ignore[arg-type]


def test_kitchen_random_start_within_bounds(microwave):
    starts, offsets = [], []
    for seed in range(5):
        obs, _ = microwave.reset(seed=seed)
        offset = obs[OBS_ENV_STATE][-3:]
        assert np.all(np.abs(offset) <= microwave.desk_shift + 1e-6)
        offsets.append(offset)
        desk = microwave.model.body("desk").id
        np.testing.assert_allclose(microwave.model.body_pos[desk], microwave._desk_home + offset, atol=1e-6)
        arm = microwave.data.qpos[:7]
        home = microwave._arm_home
        assert np.all(np.abs(arm - home) <= np.abs(home) * microwave.joint_noise + 1e-9)
        starts.append(arm.copy())
    assert not np.allclose(starts[0], starts[1])
    assert microwave.desk_shift == 0.05 and np.abs(offsets).max() > 0.03  # the task's reach, past the old 3 cm


def test_kitchen_success_needs_more_than_five_steps_in_goal_and_others_untouched(microwave):
    microwave.reset(seed=0)
    joint = microwave.model.joint("microwave").qposadr[0]
    microwave.data.qpos[joint] = -0.75
    mujoco.mj_forward(microwave.model, microwave.data)
    assert microwave.task_in_goal() and microwave.others_left_alone()
    hold = np.zeros(9)
    successes = [microwave.step(hold)[4]["success"] for _ in range(7)]
    assert successes[:5] == [False] * 5 and successes[5] and successes[6]
    light = microwave.model.joint("light_switch").qposadr[0]
    microwave.data.qpos[light] -= 0.3  # another object moved: not a success any more
    assert not microwave.others_left_alone()
    assert not microwave.step(hold)[4]["success"]


def test_terminate_on_success_ends_the_episode():
    env = make_env("kitchen", "slide-cabinet", camera="left", size=8, terminate_on_success=True)
    env.reset(seed=0)
    joint = env.model.joint("slide_cabinet").qposadr[0]
    env.data.qpos[joint] = 0.37
    terminated = [env.step(np.zeros(9))[2] for _ in range(6)]
    env.close()
    assert terminated == [False] * 5 + [True]


def test_an_env_told_not_to_render_repeats_its_last_images_until_told_again(drawer):
    first, _ = drawer.reset(seed=4)
    drawer.unwrapped.render_images = False
    try:
        for _ in range(8):
            moved, *_ = drawer.step(np.array([1.0, 0.0, 1.0, 0.0]))
    finally:
        drawer.unwrapped.render_images = True
    assert not np.array_equal(moved[OBS_STATE], first[OBS_STATE])  # the arm moved
    for camera in ("left", "right"):
        np.testing.assert_array_equal(moved[image_key(camera)], first[image_key(camera)])
    again, *_ = drawer.step(np.zeros(4))
    np.testing.assert_array_equal(again[image_key("left")], drawer.render())  # rendered anew
    assert not np.array_equal(again[image_key("left")], first[image_key("left")])
