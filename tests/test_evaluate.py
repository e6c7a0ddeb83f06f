"""The evaluation harness: vector envs, experts near their success rate, random near zero, outputs on disk."""

from __future__ import annotations

import json

import numpy as np
import pytest

from embodiedgpt.control import evaluate as evaluation
from embodiedgpt.control.benchmark_report import success_bar_chart, success_table
from embodiedgpt.control.evaluate import EVAL_INFO, EpisodeResult, EvalResult, RandomPolicy, evaluate
from embodiedgpt.envs import make_expert
from embodiedgpt.keys import ACTIVE, image_key
from embodiedgpt.processing.video import decode_video


def test_expert_succeeds_and_outputs_are_written(tmp_path):
    expert = make_expert("metaworld", "drawer-open-v3")
    result = evaluate(expert, "metaworld", "drawer-open-v3", "left", 3, seed=5, size=16, out=tmp_path, progress=False)
    assert result.success_rate == 1.0 and [e.seed for e in result.episodes] == [5, 6, 7]
    info = json.loads((tmp_path / EVAL_INFO).read_text())
    assert info["success_rate"] == 1.0 and len(info["per_episode"]) == 3 and info["environment"]["mujoco"]
    first = result.episodes[0]
    video = decode_video(tmp_path / first.video)
    assert video.shape == (first.steps + 1, 16, 16, 3)  # the reset frame and one frame per step
    assert result.episodes[2].video is None  # max_videos=2


def test_random_policy_fails():
    result = evaluate(RandomPolicy(9), "kitchen", "microwave", "left", 2, size=8, progress=False)
    assert result.success_rate == 0.0 and all(e.steps == 50 for e in result.episodes)


class Counting:
    """Stateful per-env policy: every copy must see only its own episode."""

    def __init__(self) -> None:
        self.steps = 0

    def reset(self) -> None:
        self.steps = 0

    def select_action(self, obs):
        self.steps += 1
        assert obs["observation.state"].shape == (4,)
        return np.zeros(4)


def test_per_env_policies_are_copies_and_results_match_a_single_env():
    policy = Counting()
    two = evaluate(policy, "metaworld", "drawer-open-v3", "left", 3, size=8, horizon=7, num_envs=2, progress=False)
    one = evaluate(policy, "metaworld", "drawer-open-v3", "left", 3, size=8, horizon=7, num_envs=1, progress=False)
    assert policy.steps == 0  # the original was copied, never stepped
    assert [e.steps for e in two.episodes] == [7, 7, 7]
    assert [(e.seed, e.success) for e in two.episodes] == [(e.seed, e.success) for e in one.episodes]


class BatchedExperts:
    """A batched policy of one scripted expert per row, acting on the rows marked active; it keeps every mask and
    image it is given."""

    batched = True

    def __init__(self, task: str, rows: int) -> None:
        self.experts = [make_expert("metaworld", task) for _ in range(rows)]
        self.masks: list[np.ndarray] = []
        self.images: list[np.ndarray] = []

    def reset(self) -> None:
        for expert in self.experts:
            expert.reset()

    def select_action(self, obs):
        self.masks.append(obs[ACTIVE])
        self.images.append(obs[image_key("left")].copy())
        actions = np.zeros((len(self.experts), 4))
        for i in np.flatnonzero(obs[ACTIVE]):
            actions[i] = self.experts[i].select_action({key: value[i] for key, value in obs.items() if key != ACTIVE})
        return actions


def test_a_batched_policy_is_told_which_rows_are_done_and_done_envs_stop_rendering():
    task, settings = "button-press-topdown-v3", {"seed": 0, "size": 16, "horizon": 80, "progress": False}
    alone = evaluate(make_expert("metaworld", task), "metaworld", task, "left", 3, num_envs=1, **settings)
    policy = BatchedExperts(task, 2)
    batched = evaluate(policy, "metaworld", task, "left", 3, num_envs=2, **settings)  # the second round: one env
    expected = [(e.seed, e.steps, e.success) for e in alone.episodes]
    assert [(e.seed, e.steps, e.success) for e in batched.episodes] == expected
    first_round = max(e.steps for e in batched.episodes[:2])
    masks, images = np.array(policy.masks), np.array(policy.images)
    repeated = 0
    for row, episode in enumerate(batched.episodes[:2]):
        assert masks[:first_round, row].tolist() == [True] * episode.steps + [False] * (first_round - episode.steps)
        after = images[episode.steps + 1 : first_round, row]  # the observations after its last step's
        assert (after == images[min(episode.steps, first_round - 1), row]).all()  # that one's images, repeated
        repeated += len(after)
    assert repeated >= 2
    assert masks[first_round:, 1].sum() == 0  # the last round's second env has no episode: idle from the start
    assert masks[first_round:, 0].sum() == batched.episodes[2].steps


def test_kept_envs_are_reused_and_give_the_fresh_envs_results():
    expert = make_expert("metaworld", "drawer-open-v3")
    settings = {"size": 16, "horizon": 60, "num_envs": 2, "progress": False}
    fresh = evaluate(expert, "metaworld", "drawer-open-v3", "left", 3, seed=3, **settings)
    try:
        kept = [evaluate(expert, "metaworld", "drawer-open-v3", "left", 3, seed=s, keep_envs=True, **settings)
                for s in (9, 3)]  # fmt: skip
        assert len(evaluation._KEPT) == 1
        envs = next(iter(evaluation._KEPT.values()))
        evaluate(expert, "metaworld", "drawer-open-v3", "left", 2, seed=3, keep_envs=True, **settings)
        assert next(iter(evaluation._KEPT.values())) is envs  # the same processes, a third time
    finally:
        evaluation.close_kept_envs()
    assert not evaluation._KEPT
    steps = [(e.seed, e.steps, e.success) for e in fresh.episodes]
    assert [(e.seed, e.steps, e.success) for e in kept[1].episodes] == steps  # after other resets: no trace of them
    assert [e.seed for e in kept[0].episodes] == [9, 10, 11]


def test_bad_counts_are_errors():
    with pytest.raises(ValueError, match="episodes 0"):
        evaluate(RandomPolicy(4), "metaworld", "drawer-open-v3", episodes=0)


def test_table_and_chart(tmp_path):
    results = [
        EvalResult(
            "metaworld", task, camera, 0, [EpisodeResult(0, 0, ok, ok, 10), EpisodeResult(1, 1, False, False, 9)]
        )
        for task, ok in (("drawer-open-v3", True), ("hammer-v3", False))
        for camera in ("left", "right")
    ]
    table = success_table(results)
    assert "| metaworld | drawer-open-v3 | left | 2 | 50 % | 50 % |" in table and table.count("\n") == 5
    chart = success_bar_chart(results, tmp_path / "chart.png")
    assert chart.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and chart.stat().st_size > 5000
