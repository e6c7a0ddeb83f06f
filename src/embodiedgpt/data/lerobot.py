"""Robot episodes in a LeRobotDataset-v3-style folder, readable without our code:

    meta/info.json                                  features, fps, totals, path templates (codebase v3.0)
    meta/tasks.parquet                              task text -> task_index
    meta/episodes/chunk-000/file-000.parquet        one row per episode: length, frame range, files, seed, plan
    meta/stats.json                                 mean / std / min / max of every numeric feature
    data/chunk-XXX/file-YYY.parquet                 frames: state, action, timestamps, indices
    videos/<image key>/chunk-XXX/file-YYY.mp4       one H.264 video per camera

We write one data file and one video per camera for each episode (v3 lets a file hold any number of episodes),
so an episode is committed by renaming its files into place and then rewriting the small metadata files: a run
killed at any moment leaves either a whole episode or none, and `DatasetWriter` resumes after the last one.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from embodiedgpt.fileio import atomic_write, temporary_sibling, write_text_atomic
from embodiedgpt.keys import ACTION, NEXT_SUCCESS, OBS_ENV_STATE, OBS_STATE, image_key
from embodiedgpt.processing.video import VideoWriter, decode_video

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
INFO_PATH, TASKS_PATH, STATS_PATH = "meta/info.json", "meta/tasks.parquet", "meta/stats.json"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
RECORDING_PATH = "meta/recording.json"  # our own: attempts made so far, so a resumed run draws new seeds
VECTOR_FEATURES = (OBS_STATE, OBS_ENV_STATE, ACTION)


class DatasetFormatError(ValueError):
    """A folder that is not a well-formed episode dataset; the message lists every problem found."""


@dataclass(frozen=True)
class DatasetSpec:
    """What every frame of a dataset holds."""

    fps: float
    cameras: tuple[str, ...]
    image_size: int
    state_dim: int
    environment_state_dim: int
    action_dim: int
    robot_type: str = ""
    extra: dict[str, Any] = field(default_factory=dict)  # suite, task, ... written into info.json

    def features(self) -> dict[str, Any]:
        def vector(dim: int) -> dict[str, Any]:
            return {"dtype": "float32", "shape": [dim], "names": None}

        scalar = {"shape": [1], "names": None}
        video = {
            image_key(c): {
                "dtype": "video",
                "shape": [self.image_size, self.image_size, 3],
                "names": ["height", "width", "channels"],
                "info": {"video.fps": self.fps, "video.codec": "h264", "video.pix_fmt": "yuv420p"},
            }
            for c in self.cameras
        }
        return {
            **video,
            OBS_STATE: vector(self.state_dim),
            OBS_ENV_STATE: vector(self.environment_state_dim),
            ACTION: vector(self.action_dim),
            NEXT_SUCCESS: {"dtype": "bool", **scalar},
            "timestamp": {"dtype": "float32", **scalar},
            "frame_index": {"dtype": "int64", **scalar},
            "episode_index": {"dtype": "int64", **scalar},
            "index": {"dtype": "int64", **scalar},
            "task_index": {"dtype": "int64", **scalar},
        }

    def to_info(self, total_episodes: int, total_frames: int, total_tasks: int) -> dict[str, Any]:
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "fps": self.fps,
            "total_episodes": total_episodes,
            "total_frames": total_frames,
            "total_tasks": total_tasks,
            "chunks_size": CHUNK_SIZE,
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "splits": {"train": f"0:{total_episodes}"},
            "features": self.features(),
            "embodiedgpt": {"image_size": self.image_size, "cameras": list(self.cameras), **self.extra},
        }

    @classmethod
    def from_info(cls, info: dict[str, Any]) -> DatasetSpec:
        ours = dict(info.get("embodiedgpt", {}))
        features = info["features"]
        return cls(
            fps=float(info["fps"]),
            cameras=tuple(ours.pop("cameras")),
            image_size=int(ours.pop("image_size")),
            state_dim=int(features[OBS_STATE]["shape"][0]),
            environment_state_dim=int(features[OBS_ENV_STATE]["shape"][0]),
            action_dim=int(features[ACTION]["shape"][0]),
            robot_type=str(info.get("robot_type", "")),
            extra=ours,
        )


def _location(episode_index: int) -> dict[str, int]:
    return {"chunk_index": episode_index // CHUNK_SIZE, "file_index": episode_index}


def _write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def _write_table(path: Path, table: Any) -> None:
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        pq.write_table(table, tmp)


class EpisodeBuffer:
    """One episode being recorded: frames go to temporary files; `commit` or `discard` ends it."""

    def __init__(self, writer: DatasetWriter, episode_index: int) -> None:
        self.writer, self.episode_index = writer, episode_index
        spec = writer.spec
        self._videos = {}
        for camera in spec.cameras:
            path = writer.root / VIDEO_PATH.format(video_key=image_key(camera), **_location(episode_index))
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = temporary_sibling(path)  # renamed into place by commit()
            self._videos[camera] = (VideoWriter(tmp, spec.fps, (spec.image_size, spec.image_size)), tmp, path)
        self._columns: dict[str, list[Any]] = {key: [] for key in (*VECTOR_FEATURES, NEXT_SUCCESS)}

    def __len__(self) -> int:
        return len(self._columns[ACTION])

    def add(self, obs: dict[str, Any], action: np.ndarray, success: bool) -> None:
        """One frame: the observation the action was chosen from, the action, and success after it."""
        for camera, (video, _, _) in self._videos.items():
            video.write(obs[image_key(camera)])
        self._columns[OBS_STATE].append(np.asarray(obs[OBS_STATE], np.float32))
        self._columns[OBS_ENV_STATE].append(np.asarray(obs[OBS_ENV_STATE], np.float32))
        self._columns[ACTION].append(np.asarray(action, np.float32))
        self._columns[NEXT_SUCCESS].append(bool(success))

    def discard(self) -> None:
        for video, tmp, _ in self._videos.values():
            video.close()
            tmp.unlink(missing_ok=True)

    def commit(self, task: str, **metadata: Any) -> None:
        """Put the episode's files in place and append its row to the metadata."""
        import pyarrow as pa

        if not len(self):
            raise ValueError(f"episode {self.episode_index} has no frames")
        writer, n = self.writer, len(self)
        task_index = writer.task_index(task)
        start = writer.total_frames
        vectors = {key: np.stack(self._columns[key]) for key in VECTOR_FEATURES}
        table = pa.table(
            {
                **{key: pa.array(v.tolist(), pa.list_(pa.float32())) for key, v in vectors.items()},
                NEXT_SUCCESS: pa.array(self._columns[NEXT_SUCCESS], pa.bool_()),
                "timestamp": pa.array(np.arange(n, dtype=np.float32) / np.float32(writer.spec.fps)),
                "frame_index": pa.array(np.arange(n, dtype=np.int64)),
                "episode_index": pa.array(np.full(n, self.episode_index, dtype=np.int64)),
                "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
                "task_index": pa.array(np.full(n, task_index, dtype=np.int64)),
            }
        )
        location = _location(self.episode_index)
        _write_table(writer.root / DATA_PATH.format(**location), table)
        for video, tmp, path in self._videos.values():
            video.close()
            os.replace(tmp, path)
        row: dict[str, Any] = {
            "episode_index": self.episode_index,
            "tasks": [task],
            "length": n,
            "data/chunk_index": location["chunk_index"],
            "data/file_index": location["file_index"],
            "dataset_from_index": start,
            "dataset_to_index": start + n,
        }
        for camera in writer.spec.cameras:
            key = image_key(camera)
            row |= {
                f"videos/{key}/chunk_index": location["chunk_index"],
                f"videos/{key}/file_index": location["file_index"],
                f"videos/{key}/from_timestamp": 0.0,
                f"videos/{key}/to_timestamp": n / writer.spec.fps,
            }
        writer._append_episode(row | metadata, vectors)


class DatasetWriter:
    """Creates a dataset folder, or reopens one to append to it (same spec required)."""

    def __init__(self, root: str | Path, spec: DatasetSpec) -> None:
        self.root, self.spec = Path(root), spec
        info_path = self.root / INFO_PATH
        if info_path.exists():
            existing = DatasetSpec.from_info(json.loads(info_path.read_text()))
            if existing != spec:
                raise ValueError(f"{self.root} holds a different recording ({existing}); use a new --out folder")
        self.episodes: list[dict[str, Any]] = read_table_rows(self.root / EPISODES_PATH)
        self.tasks: list[str] = [r["task"] for r in read_table_rows(self.root / TASKS_PATH)]
        recording = self.root / RECORDING_PATH
        self.attempts = json.loads(recording.read_text())["attempts"] if recording.exists() else 0
        self.attempts = max([self.attempts, *[int(e.get("attempt", -1)) + 1 for e in self.episodes]])
        self._remove_unfinished()
        self._write_meta()

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def total_frames(self) -> int:
        return sum(int(e["length"]) for e in self.episodes)

    def task_index(self, task: str) -> int:
        if task not in self.tasks:
            self.tasks.append(task)
        return self.tasks.index(task)

    def start_episode(self) -> EpisodeBuffer:
        return EpisodeBuffer(self, self.num_episodes)

    def note_attempt(self) -> None:
        """Count one attempt (kept or not), so that a resumed run does not replay its seed."""
        self.attempts += 1
        _write_json(self.root / RECORDING_PATH, {"attempts": self.attempts})

    def _remove_unfinished(self) -> None:
        """Temporary files, and files of episodes whose metadata row was never written (killed mid-commit)."""
        for path in [*self.root.glob("data/*/*"), *self.root.glob("videos/*/*/*")]:
            index = int(path.stem.split("-")[-1]) if path.stem.startswith("file-") else -1
            if path.name.startswith(".") or index >= self.num_episodes:
                path.unlink()

    def _append_episode(self, row: dict[str, Any], vectors: dict[str, np.ndarray]) -> None:
        import pyarrow as pa

        self.episodes.append(row)
        _write_table(self.root / EPISODES_PATH, pa.Table.from_pylist(self.episodes))
        self._update_stats(vectors)
        self._write_meta()

    def _write_meta(self) -> None:
        import pyarrow as pa

        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        tasks = pa.table({"task_index": list(range(len(self.tasks))), "task": self.tasks})
        _write_table(self.root / TASKS_PATH, tasks)
        info = self.spec.to_info(self.num_episodes, self.total_frames, len(self.tasks))
        _write_json(self.root / INFO_PATH, info)

    def _update_stats(self, vectors: dict[str, np.ndarray]) -> None:
        """Running sums in stats.json, so that a new episode costs its own frames only."""
        path = self.root / STATS_PATH
        stats = json.loads(path.read_text()) if path.exists() else {}
        for key in VECTOR_FEATURES:
            values = vectors[key].astype(np.float64)
            old = stats.get(key)
            count = values.shape[0] + (old["count"][0] if old else 0)
            total = values.sum(0) + (np.asarray(old["sum"]) if old else 0.0)
            squares = (values**2).sum(0) + (np.asarray(old["sum_squares"]) if old else 0.0)
            mean = total / count
            stats[key] = {
                "mean": mean.tolist(),
                "std": np.sqrt(np.maximum(squares / count - mean**2, 0.0)).tolist(),
                "min": np.minimum(values.min(0), old["min"] if old else np.inf).tolist(),
                "max": np.maximum(values.max(0), old["max"] if old else -np.inf).tolist(),
                "count": [int(count)],
                "sum": total.tolist(),
                "sum_squares": squares.tolist(),
            }
        _write_json(path, stats)


def read_table_rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


@dataclass
class Episode:
    """One episode as arrays: `images[camera]` (T, H, W, 3) uint8, vectors (T, D) float32."""

    index: int
    task: str
    state: np.ndarray
    environment_state: np.ndarray
    action: np.ndarray
    success: np.ndarray
    timestamp: np.ndarray
    images: dict[str, np.ndarray]
    metadata: dict[str, Any]

    def __len__(self) -> int:
        return len(self.action)

    def tensors(self) -> dict[str, Any]:
        """The episode as torch tensors under the shared keys; images (T, 3, H, W) uint8."""
        import torch

        out: dict[str, Any] = {
            image_key(camera): torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))
            for camera, frames in self.images.items()
        }
        out[OBS_STATE] = torch.from_numpy(self.state)
        out[OBS_ENV_STATE] = torch.from_numpy(self.environment_state)
        out[ACTION] = torch.from_numpy(self.action)
        out[NEXT_SUCCESS] = torch.from_numpy(self.success)
        out["timestamp"] = torch.from_numpy(self.timestamp)
        return out


class EpisodeDataset:
    """Reads a dataset folder; `check_dataset` first, so a broken folder fails with every problem named."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        problems = check_dataset(self.root)
        if problems:
            raise DatasetFormatError(f"{self.root} is not a well-formed dataset:\n  " + "\n  ".join(problems))
        self.info = json.loads((self.root / INFO_PATH).read_text())
        self.spec = DatasetSpec.from_info(self.info)
        self.episodes = read_table_rows(self.root / EPISODES_PATH)
        self.tasks = [r["task"] for r in read_table_rows(self.root / TASKS_PATH)]
        self.stats = json.loads((self.root / STATS_PATH).read_text())

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return (self.episode(i) for i in range(len(self)))

    def frames(self, index: int) -> Any:
        """The parquet table of one episode."""
        import pyarrow.parquet as pq

        row = self.episodes[index]
        location = {"chunk_index": row["data/chunk_index"], "file_index": row["data/file_index"]}
        table = pq.read_table(self.root / DATA_PATH.format(**location))
        return table.filter(pa_equal(table, "episode_index", row["episode_index"]))

    def episode(self, index: int, cameras: Sequence[str] | None = None) -> Episode:
        if not 0 <= index < len(self):
            raise IndexError(f"episode {index}: the dataset has {len(self)} episodes")
        row = self.episodes[index]
        table = self.frames(index)

        def vectors(key: str) -> np.ndarray:
            return np.asarray(table.column(key).to_pylist(), dtype=np.float32)

        images = {}
        for camera in cameras if cameras is not None else self.spec.cameras:
            images[camera] = self._video_frames(row, camera)
        known = {"episode_index", "tasks"}
        return Episode(
            index=int(row["episode_index"]),
            task=row["tasks"][0],
            state=vectors(OBS_STATE),
            environment_state=vectors(OBS_ENV_STATE),
            action=vectors(ACTION),
            success=np.asarray(table.column(NEXT_SUCCESS).to_pylist(), dtype=bool),
            timestamp=np.asarray(table.column("timestamp").to_pylist(), dtype=np.float32),
            images=images,
            metadata={k: v for k, v in row.items() if k not in known},
        )

    def _video_frames(self, row: dict[str, Any], camera: str) -> np.ndarray:
        key = image_key(camera)
        if camera not in self.spec.cameras:
            raise KeyError(f"camera {camera!r}: the dataset has {list(self.spec.cameras)}")
        location = {"chunk_index": row[f"videos/{key}/chunk_index"], "file_index": row[f"videos/{key}/file_index"]}
        frames = decode_video(self.root / VIDEO_PATH.format(video_key=key, **location))
        start = round(row[f"videos/{key}/from_timestamp"] * self.spec.fps)
        return frames[start : start + int(row["length"])]


def pa_equal(table: Any, column: str, value: int) -> Any:
    import pyarrow.compute as pc

    return pc.equal(table.column(column), value)


def pc_sum(mask: Any) -> int:
    import pyarrow.compute as pc

    return int(pc.sum(mask).as_py() or 0)


def check_dataset(root: str | Path) -> list[str]:
    """Every problem that keeps `root` from being a well-formed dataset (an empty list when there is none)."""
    root = Path(root)
    info_path = root / INFO_PATH
    if not info_path.is_file():
        return [f"missing {info_path}"]
    problems: list[str] = []
    try:
        info = json.loads(info_path.read_text())
        spec = DatasetSpec.from_info(info)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        return [f"{INFO_PATH} is not a dataset description: {error!r}"]
    for name in (EPISODES_PATH, TASKS_PATH, STATS_PATH):
        if not (root / name).is_file():
            problems.append(f"missing {name}")
    if problems:
        return problems
    episodes = read_table_rows(root / EPISODES_PATH)
    if info["total_episodes"] != len(episodes):
        problems.append(f"info.json says {info['total_episodes']} episodes, meta/episodes has {len(episodes)}")
    frames = 0
    for expected, row in enumerate(episodes):
        name = f"episode {row.get('episode_index')}"
        if row.get("episode_index") != expected:
            problems.append(f"{name}: episode indices must run 0, 1, 2 ...; expected {expected}")
        if row.get("dataset_from_index") != frames:
            problems.append(f"{name}: starts at frame {row.get('dataset_from_index')}, expected {frames}")
        length = int(row.get("length", 0))
        frames += length
        data = root / DATA_PATH.format(chunk_index=row.get("data/chunk_index"), file_index=row.get("data/file_index"))
        if not data.is_file():
            problems.append(f"{name}: missing {data.relative_to(root)}")
        else:
            import pyarrow.parquet as pq

            table = pq.read_table(data)
            missing = [
                k for k in (*VECTOR_FEATURES, "timestamp", "frame_index", "index") if k not in table.column_names
            ]
            rows = (
                int(pc_sum(pa_equal(table, "episode_index", expected))) if "episode_index" in table.column_names else 0
            )
            if missing:
                problems.append(f"{name}: {data.name} lacks columns {missing}")
            if rows != length:
                problems.append(f"{name}: {length} frames in meta/episodes, {rows} in {data.name}")
        for camera in spec.cameras:
            key = image_key(camera)
            video = root / VIDEO_PATH.format(
                video_key=key,
                chunk_index=row.get(f"videos/{key}/chunk_index"),
                file_index=row.get(f"videos/{key}/file_index"),
            )
            if not video.is_file():
                problems.append(f"{name}: missing {video.relative_to(root)}")
    if info["total_frames"] != frames:
        problems.append(f"info.json says {info['total_frames']} frames, the episodes hold {frames}")
    return problems
