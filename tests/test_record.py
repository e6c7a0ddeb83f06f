"""Recording demonstrations: kept episodes, plans, resume after a kill, and a clear error for a failing expert."""

from __future__ import annotations

import numpy as np
import pytest

import embodiedgpt.control.record as record_module
from embodiedgpt.control.record import RecordConfig, RecordingError, parse_cameras, record
from embodiedgpt.data.lerobot import EpisodeDataset, check_dataset
from embodiedgpt.envs import make_expert
from embodiedgpt.processing.plan_format import parse_plan

CONFIG = RecordConfig("metaworld", "button-press-topdown-v3", episodes=2, cameras=("left", "right"), size=16)


def test_record_keeps_successful_episodes_with_plans(tmp_path):
    writer = record(CONFIG, tmp_path, progress=False)
    assert writer.num_episodes == 2 and check_dataset(tmp_path) == []
    dataset = EpisodeDataset(tmp_path)
    assert dataset.spec.extra["task"] == CONFIG.task and dataset.info["fps"] == pytest.approx(80.0)
    for episode in dataset:
        assert episode.metadata["success"] and episode.success[-1]
        assert episode.success.sum() == CONFIG.steps_after_success + 1  # kept going a little after the goal
        plan = parse_plan(episode.metadata["plan"])
        assert [a.verb for a in plan.actions] == ["reach", "push"] and plan.task == episode.task
        assert len(episode.metadata["phases"]) == len(episode)
        assert episode.images["right"].shape == (len(episode), 16, 16, 3)
    seeds = [e["seed"] for e in dataset.episodes]
    assert len(set(seeds)) == 2


def test_the_same_seed_records_the_same_episodes(tmp_path):
    config = RecordConfig("metaworld", "drawer-open-v3", episodes=1, cameras=("left",), size=16, seed=3)
    for name in "ab":
        record(config, tmp_path / name, progress=False)
    a, b = (EpisodeDataset(tmp_path / name).episode(0, ["left"]) for name in "ab")
    np.testing.assert_array_equal(a.images["left"], b.images["left"])
    np.testing.assert_array_equal(a.action, b.action)
    assert a.metadata["plan"] == b.metadata["plan"]


class Interrupting:
    """The real expert, with the run killed at a chosen action."""

    def __init__(self, task: str, stop_at: int) -> None:
        self.expert, self.calls, self.stop_at = make_expert("metaworld", task), 0, stop_at

    def reset(self) -> None:
        self.expert.reset()

    @property
    def phase(self) -> str:
        return self.expert.phase

    def select_action(self, obs):
        self.calls += 1
        if self.calls == self.stop_at:
            raise KeyboardInterrupt
        return self.expert.select_action(obs)


def test_a_killed_recording_resumes_without_loss_or_duplicates(tmp_path, monkeypatch):
    config = RecordConfig("metaworld", "button-press-topdown-v3", episodes=3, cameras=("left",), size=16)
    monkeypatch.setattr(record_module, "make_expert", lambda suite, task: Interrupting(task, stop_at=150))
    with pytest.raises(KeyboardInterrupt):
        record(config, tmp_path, progress=False)
    assert check_dataset(tmp_path) == []
    done = EpisodeDataset(tmp_path).episodes
    assert 1 <= len(done) < 3
    monkeypatch.undo()
    record(config, tmp_path, progress=False)
    dataset = EpisodeDataset(tmp_path)
    seeds = [e["seed"] for e in dataset.episodes]
    assert len(dataset) == 3 and len(set(seeds)) == 3 and seeds[: len(done)] == [e["seed"] for e in done]
    assert seeds[len(done)] > done[-1]["seed"]  # the interrupted attempt's seed is not replayed
    assert not list(tmp_path.rglob(".*.tmp"))


class StandStill:
    phase = "reach"

    def reset(self) -> None:
        pass

    def select_action(self, obs):
        return np.zeros(9)


def test_failing_expert_is_a_clear_error_and_failures_can_be_kept(tmp_path, monkeypatch):
    monkeypatch.setattr(record_module, "make_expert", lambda suite, task: StandStill())
    config = RecordConfig("kitchen", "slide-cabinet", episodes=1, cameras=("left",), size=16, max_attempts=1)
    with pytest.raises(RecordingError, match="succeeded in 0 of 1 attempts"):
        record(config, tmp_path / "strict", progress=False)
    kept = RecordConfig("kitchen", "slide-cabinet", episodes=1, cameras=("left",), size=16, keep_failed=True)
    record(kept, tmp_path / "all", progress=False)
    episode = EpisodeDataset(tmp_path / "all").episode(0)
    assert not episode.metadata["success"] and len(episode) == 50  # the kitchen horizon


def test_config_errors():
    with pytest.raises(ValueError, match="episodes must be >= 1, got 0"):
        RecordConfig("metaworld", "drawer-open-v3", episodes=0)
    with pytest.raises(ValueError, match="cameras"):
        parse_cameras("left,,right")
    assert parse_cameras("left, right") == ("left", "right")
