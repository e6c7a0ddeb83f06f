"""Episode datasets on disk: write, read back, resume after a kill, and name what is broken."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from embodiedgpt.data.lerobot import (
    DATA_PATH,
    DatasetFormatError,
    DatasetSpec,
    DatasetWriter,
    EpisodeDataset,
    check_dataset,
    first_frames,
)
from embodiedgpt.keys import OBS_ENV_STATE, OBS_STATE, image_key

SPEC = DatasetSpec(fps=10.0, cameras=("left",), image_size=16, state_dim=2, environment_state_dim=3, action_dim=2)


def synthetic_episode(writer: DatasetWriter, length: int, seed: int, task: str = "open the drawer"):
    rng = np.random.default_rng(seed)
    buffer = writer.start_episode()
    states, actions = rng.normal(size=(length, 2)), rng.uniform(-1, 1, size=(length, 2))
    for t in range(length):
        image = np.full((16, 16, 3), 10 * t % 250, np.uint8)
        obs = {image_key("left"): image, OBS_STATE: states[t], OBS_ENV_STATE: np.arange(3) + t}
        buffer.add(obs, actions[t], success=t == length - 1)
    return buffer, states, actions


def test_write_then_read_back(tmp_path):
    writer = DatasetWriter(tmp_path, SPEC)
    expected = []
    for k, length in enumerate((5, 8)):
        buffer, states, actions = synthetic_episode(writer, length, seed=k)
        buffer.commit("open the drawer", seed=k, plan="Task: open the drawer")
        expected.append((states, actions))
    assert check_dataset(tmp_path) == []
    dataset = EpisodeDataset(tmp_path)
    assert len(dataset) == 2 and dataset.tasks == ["open the drawer"]
    assert dataset.info["total_frames"] == 13 and dataset.info["codebase_version"] == "v3.0"
    episode = dataset.episode(1)
    np.testing.assert_allclose(episode.state, expected[1][0].astype(np.float32))
    np.testing.assert_allclose(episode.action, expected[1][1].astype(np.float32))
    np.testing.assert_allclose(episode.timestamp, np.arange(8) / 10.0, atol=1e-6)
    assert episode.success.tolist() == [False] * 7 + [True]
    assert episode.images["left"].shape == (8, 16, 16, 3)
    brightness = episode.images["left"].reshape(8, -1).mean(axis=1)
    np.testing.assert_allclose(brightness, [10 * t for t in range(8)], atol=3)  # lossy video, flat frames
    assert episode.metadata["seed"] == 1 and episode.metadata["dataset_from_index"] == 5
    tensors = episode.tensors()
    assert tuple(tensors[image_key("left")].shape) == (8, 3, 16, 16) and tensors["action"].dtype == torch.float32
    assert torch.equal(tensors[OBS_STATE], torch.from_numpy(episode.state))
    frames = pq.read_table(tmp_path / DATA_PATH.format(chunk_index=0, file_index=1))
    assert frames.column("index").to_pylist() == list(range(5, 13))


def test_first_frames_are_the_episodes_own_decoded_only_that_far(tmp_path):
    writer = DatasetWriter(tmp_path, SPEC)
    for k, (length, task) in enumerate(((5, "open the drawer"), (8, "press the button"))):
        buffer, _, _ = synthetic_episode(writer, length, seed=k)
        buffer.commit(task)
    dataset = EpisodeDataset(tmp_path)
    frames, tasks = first_frames(dataset, [1, 0], "left")
    assert tasks == ["press the button", "open the drawer"]
    for frame, index in zip(frames, (1, 0), strict=True):
        np.testing.assert_array_equal(frame, dataset.episode(index).images["left"][0])
    assert first_frames(dataset, [], "left") == ([], [])
    with pytest.raises(IndexError, match="episode 2: the dataset has 2 episodes"):
        dataset.first_frame(2, "left")
    with pytest.raises(KeyError, match="camera 'right'"):
        dataset.first_frame(0, "right")


def test_stats_are_the_statistics_of_all_frames(tmp_path):
    writer = DatasetWriter(tmp_path, SPEC)
    all_actions = []
    for k in range(3):
        buffer, _, actions = synthetic_episode(writer, 4 + k, seed=k)
        buffer.commit("t")
        all_actions.append(actions.astype(np.float32))
    stats = json.loads((tmp_path / "meta/stats.json").read_text())["action"]
    values = np.concatenate(all_actions).astype(np.float64)
    np.testing.assert_allclose(stats["mean"], values.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["std"], values.std(0), atol=1e-6)
    np.testing.assert_allclose(stats["max"], values.max(0), atol=1e-6)
    assert stats["count"] == [len(values)]


def test_resume_after_a_kill_keeps_whole_episodes_only(tmp_path):
    writer = DatasetWriter(tmp_path, SPEC)
    buffer, _, _ = synthetic_episode(writer, 5, seed=0)
    buffer.commit("t", attempt=0)
    writer.note_attempt()
    _unfinished, _, _ = synthetic_episode(writer, 3, seed=1)  # killed while recording: temporary files only
    orphan = tmp_path / DATA_PATH.format(chunk_index=0, file_index=1)  # killed mid-commit: data but no row
    orphan.write_bytes(b"partial")
    reopened = DatasetWriter(tmp_path, SPEC)
    assert reopened.num_episodes == 1 and reopened.attempts == 1
    assert not orphan.exists() and not list(tmp_path.rglob(".*.tmp"))
    assert check_dataset(tmp_path) == []
    buffer, _, _ = synthetic_episode(reopened, 4, seed=2)
    buffer.commit("t")
    assert EpisodeDataset(tmp_path).episode(1).metadata["dataset_from_index"] == 5


def test_discard_leaves_nothing(tmp_path):
    writer = DatasetWriter(tmp_path, SPEC)
    buffer, _, _ = synthetic_episode(writer, 3, seed=0)
    buffer.discard()
    assert not [p for p in tmp_path.rglob("*") if p.is_file() and "meta" not in p.parts]


def test_reopening_with_another_spec_is_refused(tmp_path):
    DatasetWriter(tmp_path, SPEC)
    other = DatasetSpec(fps=10.0, cameras=("right",), image_size=16, state_dim=2, environment_state_dim=3, action_dim=2)
    with pytest.raises(ValueError, match="different recording"):
        DatasetWriter(tmp_path, other)


def test_check_names_every_problem(tmp_path):
    assert check_dataset(tmp_path) == [f"missing {tmp_path / 'meta/info.json'}"]
    writer = DatasetWriter(tmp_path, SPEC)
    for k in range(2):
        buffer, _, _ = synthetic_episode(writer, 4, seed=k)
        buffer.commit("t")
    next(tmp_path.glob("videos/*/chunk-000/file-001.mp4")).unlink()
    info = json.loads((tmp_path / "meta/info.json").read_text())
    info["total_frames"] = 99
    (tmp_path / "meta/info.json").write_text(json.dumps(info))
    problems = check_dataset(tmp_path)
    assert any("episode 1: missing videos/observation.images.left" in p for p in problems)
    assert any("99 frames" in p for p in problems)
    with pytest.raises(DatasetFormatError, match="not a well-formed dataset"):
        EpisodeDataset(tmp_path)


def test_reader_errors(tmp_path):
    writer = DatasetWriter(tmp_path, SPEC)
    buffer, _, _ = synthetic_episode(writer, 2, seed=0)
    buffer.commit("t")
    dataset = EpisodeDataset(tmp_path)
    with pytest.raises(IndexError, match="has 1 episodes"):
        dataset.episode(3)
    with pytest.raises(KeyError, match="camera 'right'"):
        dataset.episode(0, cameras=["right"])
    with pytest.raises(ValueError, match="no frames"):
        writer.start_episode().commit("t")
