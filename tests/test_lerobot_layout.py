"""The dataset folder as lerobot itself lays it out (lerobot 0.4's `LeRobotDatasetMetadata`, `compute_stats`,
`dataset_tools`), in both directions: what we write has lerobot's tables, columns and statistics, and a folder
written the way lerobot writes it (no files of ours) reads back through our reader and `check_dataset`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from embodiedgpt.data import lerobot
from embodiedgpt.data.episode_stats import image_stats, sample_indices
from embodiedgpt.data.lerobot import DatasetSpec, DatasetWriter, EpisodeDataset, check_dataset
from embodiedgpt.keys import ACTION, OBS_ENV_STATE, OBS_STATE, image_key
from embodiedgpt.processing.video import VideoWriter

EXTRA = {"suite": "metaworld", "task": "drawer-open-v3"}
SPEC = DatasetSpec(fps=10.0, cameras=("left", "right"), image_size=16, state_dim=2, environment_state_dim=3,
                   action_dim=2, robot_type="sawyer", extra=EXTRA)  # fmt: skip
# create_empty_dataset_info's keys (lerobot 0.4, datasets/utils.py), and get_video_info's
INFO_KEYS = {
    "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features",
}  # fmt: skip
VIDEO_INFO_KEYS = {
    "video.height", "video.width", "video.codec", "video.pix_fmt", "video.is_depth_map", "video.fps",
    "video.channels", "has_audio",
}  # fmt: skip
STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def _frame(t: int, camera: str) -> np.ndarray:
    return np.full((16, 16, 3), (10 * t + (40 if camera == "right" else 0)) % 250, np.uint8)


def _record(root: Path, lengths=(5, 7), tasks=("open the drawer", "close the drawer")) -> None:
    writer = DatasetWriter(root, SPEC)
    rng = np.random.default_rng(0)
    for length, task in zip(lengths, tasks, strict=True):
        buffer = writer.start_episode()
        for t in range(length):
            obs = {image_key(c): _frame(t, c) for c in SPEC.cameras}
            obs |= {OBS_STATE: rng.normal(size=2), OBS_ENV_STATE: rng.normal(size=3)}
            buffer.add(obs, rng.uniform(-1, 1, 2), success=t == length - 1)
        buffer.commit(task, seed=len(writer.episodes))


def test_info_json_has_lerobots_keys_and_video_stream_info(tmp_path):
    _record(tmp_path)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert set(info) == INFO_KEYS
    assert info["fps"] == 10 and isinstance(info["fps"], int)  # an integral rate as lerobot writes it
    video = info["features"][image_key("left")]
    assert set(video["info"]) == VIDEO_INFO_KEYS
    assert video["info"]["video.height"] == video["info"]["video.width"] == 16 and video["info"]["has_audio"] is False
    ours = json.loads((tmp_path / "meta/embodiedgpt.json").read_text())
    assert ours["cameras"] == ["left", "right"] and ours["suite"] == "metaworld"


def test_tasks_are_a_pandas_table_indexed_by_the_task_text(tmp_path):
    _record(tmp_path)
    tasks = pd.read_parquet(tmp_path / "meta/tasks.parquet")  # as lerobot's load_tasks reads it
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert tasks.loc["close the drawer"].task_index == 1  # lerobot's get_task_index
    assert tasks.iloc[0].name == "open the drawer"  # what lerobot's __getitem__ returns as "task"


def test_episode_rows_carry_lerobots_columns_and_their_own_statistics(tmp_path):
    _record(tmp_path)
    rows = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for row in rows:
        assert row["meta/episodes/chunk_index"] == 0 and row["meta/episodes/file_index"] == 0
        features = {column.split("/")[1] for column in row if column.startswith("stats/")}
        info = json.loads((tmp_path / "meta/info.json").read_text())
        assert features == set(info["features"])  # every feature, as lerobot's compute_episode_stats does
    second = rows[1]
    assert np.asarray(second[f"stats/{image_key('left')}/mean"]).shape == (3, 1, 1)
    frames = np.stack([_frame(t, "left") for t in range(7)])
    expected = frames[sample_indices(7)].reshape(-1, 3).mean(0) / 255
    np.testing.assert_allclose(np.asarray(second[f"stats/{image_key('left')}/mean"]).reshape(3), expected)
    assert second["stats/index/min"] == [5.0] and second["stats/index/max"] == [11.0]


def test_stats_json_aggregates_the_episodes_as_lerobot_does(tmp_path):
    _record(tmp_path)
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert set(stats) == set(info["features"])
    assert all(set(values) == STAT_KEYS for values in stats.values())
    left = stats[image_key("left")]
    assert np.asarray(left["mean"]).shape == (3, 1, 1) and np.asarray(left["q99"]).shape == (3, 1, 1)
    assert 0.0 <= np.min(left["min"]) <= np.max(left["max"]) <= 1.0
    table = pa.concat_tables([pq.read_table(p) for p in sorted(tmp_path.glob("data/*/*.parquet"))])
    actions = np.asarray(table.column(ACTION).to_pylist(), np.float64)
    np.testing.assert_allclose(stats[ACTION]["mean"], actions.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats[ACTION]["std"], actions.std(0), atol=1e-6)
    assert stats[ACTION]["count"] == [12]
    rows = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    lower = np.minimum(*(np.asarray(r[f"stats/{ACTION}/q01"]) for r in rows))
    np.testing.assert_allclose(stats[ACTION]["q01"], lower)  # lerobot's envelope of the episodes' quantiles


def test_image_stats_subsample_large_frames_as_lerobot_does():
    frames = np.zeros((3, 320, 320, 3), np.uint8)
    frames[:, ::2, ::2] = 255  # every other pixel white: a step of 2 keeps only the white ones
    stats = image_stats(frames)
    assert stats["count"].tolist() == [3] and np.allclose(stats["mean"], 1.0)
    assert sample_indices(500) == np.round(np.linspace(0, 499, 105)).astype(int).tolist()


def test_file_index_starts_over_in_each_chunk(tmp_path, monkeypatch):
    monkeypatch.setattr(lerobot, "CHUNK_SIZE", 2)
    _record(tmp_path, lengths=(3, 4, 5), tasks=("a", "b", "a"))
    rows = EpisodeDataset(tmp_path).episodes
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [(0, 0), (0, 1), (1, 0)]
    assert (tmp_path / "data/chunk-001/file-000.parquet").is_file()
    assert check_dataset(tmp_path) == []
    assert len(EpisodeDataset(tmp_path).episode(2)) == 5
    DatasetWriter(tmp_path, SPEC)  # reopening keeps the third episode's files (chunk 1, file 0)
    assert (tmp_path / "videos" / image_key("left") / "chunk-001/file-000.mp4").is_file()


def _write_as_lerobot(root: Path, lengths=(4, 6), fps: int = 10, *, as_edited: bool = False) -> None:
    """A dataset laid out as lerobot's writer lays it out, with nothing of ours: state, action and one video
    camera, no environment state and no success column. `as_edited`: as lerobot leaves it after appending an
    episode (its row in a second meta/episodes file) and after dataset_tools (tasks with an unnamed index)."""
    camera = "observation.images.top"
    features = {
        camera: {"dtype": "video", "shape": [16, 16, 3], "names": ["height", "width", "channels"],
                 "info": {"video.height": 16, "video.width": 16, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                          "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}},
        OBS_STATE: {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
        ACTION: {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
        **{key: {"dtype": dtype, "shape": [1], "names": None} for key, dtype in (
            ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
            ("task_index", "int64"))},
    }  # fmt: skip
    rows, start = [], 0
    for episode, length in enumerate(lengths):
        table = pa.table({
            OBS_STATE: pa.array(np.full((length, 3), episode, np.float32).tolist(), pa.list_(pa.float32())),
            ACTION: pa.array(np.full((length, 2), -episode, np.float32).tolist(), pa.list_(pa.float32())),
            "timestamp": pa.array(np.arange(length, dtype=np.float32) / fps),
            "frame_index": pa.array(np.arange(length)),
            "episode_index": pa.array(np.full(length, episode)),
            "index": pa.array(np.arange(start, start + length)),
            "task_index": pa.array(np.zeros(length, np.int64)),
        })  # fmt: skip
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / f"data/chunk-000/file-{episode:03d}.parquet")
        video = root / f"videos/{camera}/chunk-000/file-{episode:03d}.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        writer = VideoWriter(video, fps, (16, 16))
        for t in range(length):
            writer.write(np.full((16, 16, 3), 20 * t, np.uint8))
        writer.close()
        rows.append({
            "episode_index": episode, "tasks": ["push the block"], "length": length,
            "data/chunk_index": 0, "data/file_index": episode, "dataset_from_index": start,
            "dataset_to_index": start + length, f"videos/{camera}/chunk_index": 0,
            f"videos/{camera}/file_index": episode, f"videos/{camera}/from_timestamp": 0.0,
            f"videos/{camera}/to_timestamp": length / fps, "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0, "stats/action/mean": [-float(episode)] * 2,
        })  # fmt: skip
        start += length
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    if as_edited:
        rows[-1] |= {"meta/episodes/file_index": 1}
        pd.DataFrame(rows[-1:]).to_parquet(root / "meta/episodes/chunk-000/file-001.parquet")
        rows = rows[:-1]
    pd.DataFrame(rows).to_parquet(root / "meta/episodes/chunk-000/file-000.parquet")
    index = pd.Index(["push the block"], name=None if as_edited else "task")
    pd.DataFrame({"task_index": [0]}, index=index).to_parquet(root / "meta/tasks.parquet")
    (root / "meta/stats.json").write_text(json.dumps({ACTION: {"mean": [0.0, 0.0]}}))
    info = {"codebase_version": "v3.0", "robot_type": "so100", "total_episodes": len(lengths), "total_frames": start,
            "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "fps": fps, "splits": {"train": f"0:{len(lengths)}"}, "data_path": lerobot.DATA_PATH,
            "video_path": lerobot.VIDEO_PATH, "features": features}  # fmt: skip
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))


@pytest.mark.parametrize("as_edited", [False, True])
def test_a_dataset_lerobot_wrote_reads_back(tmp_path, as_edited):
    _write_as_lerobot(tmp_path, as_edited=as_edited)
    assert check_dataset(tmp_path) == []
    dataset = EpisodeDataset(tmp_path)
    assert dataset.spec.cameras == ("top",) and dataset.spec.image_size == 16 and dataset.spec.robot_type == "so100"
    assert dataset.spec.environment_state_dim == 0 and dataset.tasks == ["push the block"]
    episode = dataset.episode(1)
    assert episode.task == "push the block" and len(episode) == 6
    assert episode.state.shape == (6, 3) and np.all(episode.state == 1) and np.all(episode.action == -1)
    assert episode.environment_state.shape == (6, 0) and not episode.success.any()
    assert episode.images["top"].shape == (6, 16, 16, 3)
    assert "stats/action/mean" not in episode.metadata


def test_check_dataset_names_a_missing_declared_column(tmp_path):
    _write_as_lerobot(tmp_path)
    pq.write_table(pq.read_table(tmp_path / "data/chunk-000/file-001.parquet").drop(["action"]),
                   tmp_path / "data/chunk-000/file-001.parquet")  # fmt: skip
    assert any("episode 1: file-001.parquet lacks columns ['action']" in p for p in check_dataset(tmp_path))
    with pytest.raises(lerobot.DatasetFormatError, match="lacks columns"):
        EpisodeDataset(tmp_path)


def test_our_writer_appends_to_a_folder_lerobot_edited(tmp_path):
    _record(tmp_path, lengths=(3, 4), tasks=("a", "b"))
    rows = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    rows[-1] |= {"meta/episodes/file_index": 1}  # as if lerobot had appended the second episode in a new file
    pq.write_table(pa.Table.from_pylist(rows[:-1]), tmp_path / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.Table.from_pylist(rows[-1:]), tmp_path / "meta/episodes/chunk-000/file-001.parquet")
    writer = DatasetWriter(tmp_path, SPEC)
    assert writer.num_episodes == 2
    buffer = writer.start_episode()
    for t in range(5):
        obs = {image_key(c): _frame(t, c) for c in SPEC.cameras} | {OBS_STATE: np.zeros(2), OBS_ENV_STATE: np.zeros(3)}
        buffer.add(obs, np.zeros(2), success=False)
    buffer.commit("c")
    assert sorted(p.name for p in tmp_path.glob("meta/episodes/*/*.parquet")) == ["file-000.parquet"]
    assert check_dataset(tmp_path) == [] and [len(e) for e in EpisodeDataset(tmp_path)] == [3, 4, 5]


def test_image_stats_from_histograms_equal_numpys_on_the_pixels():
    from embodiedgpt.data.episode_stats import vector_stats

    frames = np.random.default_rng(3).integers(0, 256, (37, 20, 24, 3), dtype=np.uint8)
    frames[:, :5] = 9  # many ties
    fast = image_stats(frames)
    direct = vector_stats(frames[sample_indices(37)].reshape(-1, 3).astype(np.float64) / 255)
    for key, value in direct.items():
        if key != "count":
            np.testing.assert_allclose(fast[key].reshape(3), value, rtol=1e-12, atol=1e-12)
