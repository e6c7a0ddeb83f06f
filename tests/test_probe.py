"""The ridge probe: targets from Meta-World's state, cross-validation that never sees a held-out episode, and the
command end to end on a tiny model and a tiny recording."""

from __future__ import annotations

import json

import numpy as np
import pytest

from embodiedgpt.cli import main
from embodiedgpt.control.probe import (
    FEATURE_SETS,
    TARGETS,
    ProbeConfig,
    ProbeData,
    cross_validated_r2,
    expert_plan,
    plan_effect,
    pooled_tokens,
    targets_of,
)
from embodiedgpt.data.lerobot import EpisodeDataset
from embodiedgpt.envs.expert_plans import plan_direction
from embodiedgpt.envs.grounding import describe
from embodiedgpt.processing.plan_format import format_plan


def test_targets_are_the_offset_to_the_object_and_its_travel():
    state = np.zeros((3, 39))
    state[:, 0:3] = [[0, 0, 0], [1, 0, 0], [1, 1, 0]]  # the hand
    state[:, 4:7] = [[2, 0, 0], [2, 0, 0], [2, 3, 4]]  # the object, moved at the last step
    np.testing.assert_allclose(targets_of("drawer-open-v3", state), [[2, 0, 0, 0], [1, 0, 0, 0], [1, 2, 4, 5]])
    with pytest.raises(ValueError, match="Meta-World's holds the hand"):
        targets_of("drawer-open-v3", np.zeros((2, 5)))
    with pytest.raises(ValueError, match="grounded descriptions exist for"):
        targets_of("reach-v3", state)


def test_cross_validation_keeps_episodes_apart():
    rng = np.random.default_rng(0)
    episodes = np.repeat(np.arange(10), 8)
    per_episode = rng.normal(size=(10, 1))
    targets = per_episode[episodes]  # constant within an episode, random across
    identity = np.eye(10)[episodes]  # features that name the episode and nothing else
    r2, _ = cross_validated_r2(identity, targets, episodes, ProbeConfig(folds=5))
    assert r2[0] < 0.05  # an unseen episode's id says nothing: no leakage between folds
    signal = np.concatenate([targets + 0.01 * rng.normal(size=targets.shape), rng.normal(size=(80, 3))], axis=1)
    r2, alphas = cross_validated_r2(signal, targets, episodes, ProbeConfig(folds=5))
    assert r2[0] > 0.95 and alphas[0] in ProbeConfig().alphas


def test_the_plan_effect_tells_a_shift_and_scale_from_new_information():
    rng = np.random.default_rng(0)
    without = rng.normal(size=(200, 6))
    shifted = 3.0 * without + rng.normal(size=6)  # each feature moved and scaled: nothing new
    assert plan_effect(shifted, without) == pytest.approx({"affine_r2": 1.0, "median_correlation": 1.0})
    mixed = without @ rng.normal(size=(6, 6))  # the dimensions mixed: linearly the same information, not affine
    assert plan_effect(mixed, without)["affine_r2"] < 0.6
    other = rng.normal(size=(200, 6))  # what the image alone did not give
    effect = plan_effect(other, without)
    assert effect["affine_r2"] < 0.05 and abs(effect["median_correlation"]) < 0.2
    half = np.concatenate([without[:, :3], other[:, 3:]], axis=1) * [1, 1, 1, 10, 10, 10]  # new where the variance is
    assert plan_effect(half, without)["affine_r2"] < 0.05
    constant = np.concatenate([without[:, :1], np.ones((200, 1))], axis=1)  # a dimension that never moves counts 0
    assert plan_effect(constant, without[:, :2] * 2)["affine_r2"] == pytest.approx(1.0)


def test_the_pooled_probe_keeps_every_tasks_episodes_apart_and_rewards_what_names_the_task():
    rng = np.random.default_rng(0)

    def task(offset: float, episodes: int, named: int) -> ProbeData:
        index = np.repeat(np.arange(episodes), 6)
        scene = rng.normal(size=(len(index), 2))  # what every task's frames show alike
        target = scene[:, :1] + offset  # the object of this task: the same scene, its own place
        text = np.zeros((len(index), 2))
        text[:, named] = 1.0  # a plan names the task
        features = {"with text": np.concatenate([scene, text], 1), "scene": scene}
        return ProbeData(features, target, index, [f"plan {named}"] * episodes)

    first, second = task(-2.0, 6, 0), task(2.0, 5, 1)
    pooled = ProbeData.pooled([first, second])
    np.testing.assert_array_equal(pooled.episodes, np.concatenate([first.episodes, second.episodes + 6]))
    np.testing.assert_array_equal(pooled.targets, np.concatenate([first.targets, second.targets]))
    assert pooled.features["scene"].shape == (66, 2) and pooled.plans == ["plan 0"] * 6 + ["plan 1"] * 5
    config = ProbeConfig(folds=5, alphas=(1e-4,))
    with_text, _ = cross_validated_r2(pooled.features["with text"], pooled.targets, pooled.episodes, config)
    scene_only, _ = cross_validated_r2(pooled.features["scene"], pooled.targets, pooled.episodes, config)
    assert with_text[0] > 0.99 and scene_only[0] < 0.3  # without the task's name the offset is a guess


@pytest.mark.slow
def test_visual_tokens_keep_cls_and_pool_the_patch_grid():
    import torch

    tokens = torch.randn(2, 1 + 16, 3)  # CLS and a 4 x 4 grid, row by row
    grid = tokens[:, 1:].reshape(2, 4, 4, 3).numpy()
    blocks = grid.reshape(2, 2, 2, 2, 2, 3).mean(axis=(2, 4)).reshape(2, 4, 3)  # 2 x 2 blocks, row by row
    expected = np.concatenate([tokens[:, :1].numpy(), blocks], axis=1).reshape(2, -1)
    np.testing.assert_allclose(pooled_tokens(tokens, 2).numpy(), expected, rtol=1e-6, atol=1e-6)
    assert torch.equal(pooled_tokens(tokens, 4), tokens.flatten(1)) and torch.equal(
        pooled_tokens(tokens, 9), tokens.flatten(1)
    )
    with pytest.raises(ValueError, match=r"visual tokens of shape \(2, 16, 3\): expected a CLS token and a square"):
        pooled_tokens(tokens[:, 1:], 2)


def test_probe_command_end_to_end(model, tmp_path, capsys):
    from embodiedgpt.control.record import RecordConfig, record

    recording = RecordConfig("metaworld", "drawer-open-v3", episodes=3, cameras=("left",), size=32)
    record(recording, tmp_path / "demos/drawer-open-v3", progress=False)
    model.save_pretrained(tmp_path / "model")
    args = ["control", "probe", "--model", str(tmp_path / "model"), "--demos", str(tmp_path / "demos"),
            "--stride", "10", "--folds", "3", "--pixels", "8", "--resnet-size", "32", "--plan-tokens", "4",
            "--precision", "fp32", "--out", str(tmp_path / "probe"), "--quiet"]  # fmt: skip
    assert main(args) == 0
    report = json.loads((tmp_path / "probe/probe.json").read_text())
    result = report["tasks"]["drawer-open-v3"]
    assert result["episodes"] == 3 and result["frames"] > 10
    for name in FEATURE_SETS:
        assert set(result[name]["r2"]) == set(TARGETS) and all(np.isfinite(list(result[name]["r2"].values())))
    assert result["pixels"]["dim"] == 8 * 8 * 3
    assert "all tasks, one probe" not in report  # one task: nothing to pool
    assert 0.0 <= result["plan_effect"]["affine_r2"] <= 1.0 + 1e-9
    assert (tmp_path / "probe/probe.png").stat().st_size > 1000
    out = capsys.readouterr().out
    assert "| drawer-open-v3 | z_instance + plan |" in out and "per-dimension affine R^2: drawer-open-v3 " in out
    assert main(["control", "probe", "--model", str(tmp_path / "model"), "--demos", str(tmp_path / "probe")]) == 2
    assert "no recorded task folders" in capsys.readouterr().err
    # the expert's plans, grounded on each episode's first frame, instead of the model's
    assert main([*args[:-3], "--plans", "expert", "--out", str(tmp_path / "expert"), "--quiet"]) == 0
    expert = json.loads((tmp_path / "expert/probe.json").read_text())
    assert expert["config"]["plans"] == "expert" and report["config"]["plans"] == "model"
    dataset = EpisodeDataset(tmp_path / "demos/drawer-open-v3")
    for index, text in enumerate(expert["tasks"]["drawer-open-v3"]["plans"]):
        first = dataset.episode(index, []).environment_state[0]
        where = describe("drawer-open-v3", first, first).direction
        assert text.startswith("Task: open the drawer") and plan_direction(text) == where
        assert text == expert_plan(dataset, index, "drawer-open-v3", first)
    assert main([*args[:-3], "--plans", "recorded", "--out", str(tmp_path / "recorded"), "--quiet"]) == 0
    recorded = json.loads((tmp_path / "recorded/probe.json").read_text())["tasks"]["drawer-open-v3"]["plans"]
    assert recorded == [format_plan(dataset.recorded_plan(i)) for i in range(len(recorded))]
    assert all(plan_direction(text) is None for text in recorded)  # the plans as recorded name no direction
    dataset.episodes[0].pop("plan_json")
    with pytest.raises(ValueError, match=r"episode 0 of .* has no recorded expert plan"):
        expert_plan(dataset, 0, "drawer-open-v3", first)
