"""Robot episodes in a LeRobotDataset v3.0 folder, laid out as lerobot's own writer lays it out (lerobot reads,
normalises, appends to and edits it), and readable without our code:

    meta/info.json                                  features (videos with their stream info), fps, totals, path
                                                    templates, chunk and file sizes (codebase v3.0)
    meta/tasks.parquet                              task_index, indexed by the task text (a pandas index)
    meta/episodes/chunk-000/file-000.parquet        one row per episode: length, frame range, files, its own
                                                    statistics (`stats/<feature>/<stat>`), seed, plan, phases
    meta/stats.json                                 min / max / mean / std / count / q01..q99 of every feature
    meta/embodiedgpt.json                           ours: suite, task, seed, horizon of the recording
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

from embodiedgpt.data.episode_stats import aggregate, flatten, image_stats, to_json, unflatten, vector_stats
from embodiedgpt.fileio import atomic_write, temporary_sibling, write_text_atomic
from embodiedgpt.keys import ACTION, NEXT_SUCCESS, OBS_ENV_STATE, OBS_STATE, image_key
from embodiedgpt.processing.plan_format import Plan
from embodiedgpt.processing.video import VideoWriter, decode_video

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000  # files per chunk folder
DATA_FILES_SIZE_IN_MB, VIDEO_FILES_SIZE_IN_MB = 100, 200  # lerobot's defaults (we write one episode per file)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
INFO_PATH, TASKS_PATH, STATS_PATH = "meta/info.json", "meta/tasks.parquet", "meta/stats.json"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
RECORDING_PATH = "meta/recording.json"  # our own: attempts made so far, so a resumed run draws new seeds
OURS_PATH = "meta/embodiedgpt.json"  # our own: what the recording was (lerobot ignores files it does not know)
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
        stream = {  # what lerobot's get_video_info reads from the file
            "video.height": self.image_size,
            "video.width": self.image_size,
            "video.codec": "h264",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": _number(self.fps),
            "video.channels": 3,
            "has_audio": False,
        }
        video = {
            image_key(c): {
                "dtype": "video",
                "shape": [self.image_size, self.image_size, 3],
                "names": ["height", "width", "channels"],
                "info": dict(stream),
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
        """info.json with the keys, in the order, that lerobot's `create_empty_dataset_info` writes."""
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": total_episodes,
            "total_frames": total_frames,
            "total_tasks": total_tasks,
            "chunks_size": CHUNK_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": _number(self.fps),
            "splits": {"train": f"0:{total_episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.cameras else None,
            "features": self.features(),
        }

    @classmethod
    def from_info(cls, info: dict[str, Any], ours: dict[str, Any] | None = None) -> DatasetSpec:
        """The spec of any v3.0 dataset: cameras are its video or image features (`observation.images.<cam>`),
        and a feature it lacks (environment state) has dimension 0. `ours`: meta/embodiedgpt.json, when there."""
        ours = dict(ours or info.get("embodiedgpt", {}))  # older folders kept it inside info.json
        features = info["features"]
        pictures = {
            key.removeprefix(IMAGES_PREFIX): feature
            for key, feature in features.items()
            if key.startswith(IMAGES_PREFIX) and feature.get("dtype") in ("video", "image")
        }
        cameras = tuple(ours.pop("cameras", pictures))
        size = ours.pop("image_size", None)
        if size is None:
            size = int(pictures[cameras[0]]["shape"][0]) if cameras else 0
        return cls(
            fps=float(info["fps"]),
            cameras=cameras,
            image_size=int(size),
            state_dim=_width(features, OBS_STATE),
            environment_state_dim=_width(features, OBS_ENV_STATE),
            action_dim=_width(features, ACTION),
            robot_type=str(info.get("robot_type") or ""),
            extra=ours,
        )

    def ours(self) -> dict[str, Any]:
        """What meta/embodiedgpt.json holds."""
        return {"image_size": self.image_size, "cameras": list(self.cameras), **self.extra}


IMAGES_PREFIX = "observation.images."


def _number(value: float) -> int | float:
    """An integral rate as an int, as lerobot writes it."""
    return int(value) if float(value).is_integer() else float(value)


def _width(features: dict[str, Any], key: str) -> int:
    return int(features[key]["shape"][0]) if key in features else 0


def _location(episode_index: int) -> dict[str, int]:
    """One file per episode: file_index counts up to CHUNK_SIZE - 1 within a chunk, then the next chunk begins."""
    return {"chunk_index": episode_index // CHUNK_SIZE, "file_index": episode_index % CHUNK_SIZE}


def _episode_of(path: Path) -> int:
    """The episode index of a data or video file (chunk-XXX/file-YYY.*), or -1 for another name."""
    chunk, name = path.parent.name, path.stem
    if not (chunk.startswith("chunk-") and name.startswith("file-")):
        return -1
    return int(chunk.removeprefix("chunk-")) * CHUNK_SIZE + int(name.removeprefix("file-"))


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
        self._frames: dict[str, list[np.ndarray]] = {camera: [] for camera in spec.cameras}  # for image stats

    def __len__(self) -> int:
        return len(self._columns[ACTION])

    def add(self, obs: dict[str, Any], action: np.ndarray, success: bool) -> None:
        """One frame: the observation the action was chosen from, the action, and success after it."""
        for camera, (video, _, _) in self._videos.items():
            video.write(obs[image_key(camera)])
            self._frames[camera].append(np.asarray(obs[image_key(camera)], np.uint8))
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
        columns: dict[str, np.ndarray] = {
            NEXT_SUCCESS: np.asarray(self._columns[NEXT_SUCCESS], bool),
            "timestamp": np.arange(n, dtype=np.float32) / np.float32(writer.spec.fps),
            "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, self.episode_index, dtype=np.int64),
            "index": np.arange(start, start + n, dtype=np.int64),
            "task_index": np.full(n, task_index, dtype=np.int64),
        }
        table = pa.table(
            {
                **{key: pa.array(v.tolist(), pa.list_(pa.float32())) for key, v in vectors.items()},
                **{key: pa.array(values) for key, values in columns.items()},
            }
        )
        stats = {key: vector_stats(values) for key, values in (vectors | columns).items()}
        stats |= {image_key(camera): image_stats(np.stack(frames)) for camera, frames in self._frames.items()}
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
            "meta/episodes/chunk_index": 0,  # every episode's row is in meta/episodes/chunk-000/file-000
            "meta/episodes/file_index": 0,
        }
        for camera in writer.spec.cameras:
            key = image_key(camera)
            row |= {
                f"videos/{key}/chunk_index": location["chunk_index"],
                f"videos/{key}/file_index": location["file_index"],
                f"videos/{key}/from_timestamp": 0.0,
                f"videos/{key}/to_timestamp": n / writer.spec.fps,
            }
        writer._append_episode(row | flatten(stats) | metadata)


class DatasetWriter:
    """Creates a dataset folder, or reopens one to append to it (same spec required)."""

    def __init__(self, root: str | Path, spec: DatasetSpec) -> None:
        self.root, self.spec = Path(root), spec
        info_path = self.root / INFO_PATH
        if info_path.exists():
            existing = DatasetSpec.from_info(json.loads(info_path.read_text()), _read_ours(self.root))
            if existing != spec:
                raise ValueError(f"{self.root} holds a different recording ({existing}); use a new --out folder")
        self.episodes: list[dict[str, Any]] = read_episodes(self.root)
        self.tasks: list[str] = read_tasks(self.root)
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
            if path.name.startswith(".") or _episode_of(path) >= self.num_episodes:
                path.unlink()

    def _append_episode(self, row: dict[str, Any]) -> None:
        import pyarrow as pa

        self.episodes.append(row)
        for episode in self.episodes:  # all rows in one file (lerobot may have appended some in others)
            episode |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        _write_table(self.root / EPISODES_PATH, pa.Table.from_pylist(self.episodes))
        for other in self.root.glob("meta/episodes/*/*.parquet"):
            if other != self.root / EPISODES_PATH:
                other.unlink()
        self._write_stats()
        self._write_meta()

    def _write_meta(self) -> None:
        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        write_tasks(self.root, self.tasks)
        _write_json(self.root / OURS_PATH, self.spec.ours())
        info = self.spec.to_info(self.num_episodes, self.total_frames, len(self.tasks))
        _write_json(self.root / INFO_PATH, info)

    def _write_stats(self) -> None:
        """stats.json: every feature's statistics over all episodes, from the episodes' own (see episode_stats)."""
        per_episode = [unflatten(row) for row in self.episodes]
        features = per_episode[0].keys()
        _write_json(self.root / STATS_PATH, to_json({f: aggregate([e[f] for e in per_episode]) for f in features}))


def write_tasks(root: Path, tasks: Sequence[str]) -> None:
    """meta/tasks.parquet as lerobot writes it: a pandas frame of task_index indexed by the task text."""
    import pandas as pd

    frame = pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(list(tasks), name="task"))
    path = root / TASKS_PATH
    with atomic_write(path) as tmp:
        frame.to_parquet(tmp)


def read_tasks(root: Path) -> list[str]:
    """The task texts in task_index order: the table's pandas index (named "task" by lerobot's writer, unnamed
    after its dataset_tools), or a "task" column in our older folders."""
    import pandas as pd

    path = root / TASKS_PATH
    if not path.exists():
        return []
    frame = pd.read_parquet(path).sort_values("task_index")
    texts = frame["task"] if "task" in frame.columns else frame.index
    return [str(text) for text in texts]


def read_episodes(root: Path) -> list[dict[str, Any]]:
    """Every episode row of meta/episodes/*/*.parquet (lerobot starts new files as it appends), by index."""
    rows = [row for path in sorted(root.glob("meta/episodes/*/*.parquet")) for row in read_table_rows(path)]
    return sorted(rows, key=lambda row: row["episode_index"])


def _read_ours(root: Path) -> dict[str, Any] | None:
    path = root / OURS_PATH
    return json.loads(path.read_text()) if path.is_file() else None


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
        self.spec = DatasetSpec.from_info(self.info, _read_ours(self.root))
        self.episodes = read_episodes(self.root)
        self.tasks = read_tasks(self.root)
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

    def _row(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(f"episode {index}: the dataset has {len(self)} episodes")
        return self.episodes[index]

    def episode(self, index: int, cameras: Sequence[str] | None = None) -> Episode:
        row = self._row(index)
        table = self.frames(index)

        def vectors(key: str, width: int) -> np.ndarray:
            if key not in table.column_names:  # a dataset without it (lerobot's often lack the environment state)
                return np.zeros((table.num_rows, width), np.float32)
            return np.asarray(table.column(key).to_pylist(), dtype=np.float32).reshape(table.num_rows, -1)

        images = {}
        for camera in cameras if cameras is not None else self.spec.cameras:
            images[camera] = self._video_frames(row, camera)
        known = {"episode_index", "tasks"} | {k for k in row if k.startswith("stats/")}
        return Episode(
            index=int(row["episode_index"]),
            task=row["tasks"][0],
            state=vectors(OBS_STATE, self.spec.state_dim),
            environment_state=vectors(OBS_ENV_STATE, self.spec.environment_state_dim),
            action=vectors(ACTION, self.spec.action_dim),
            success=vectors(NEXT_SUCCESS, 1).reshape(-1).astype(bool),
            timestamp=np.asarray(table.column("timestamp").to_pylist(), dtype=np.float32),
            images=images,
            metadata={k: v for k, v in row.items() if k not in known},
        )

    def first_frame(self, index: int, camera: str) -> tuple[np.ndarray, str]:
        """An episode's first frame and its task, decoding its video only up to that frame."""
        row = self._row(index)
        return self._video_frames(row, camera, count=1)[0], row["tasks"][0]

    def recorded_plan(self, index: int) -> Plan:
        """The expert plan `embodiedgpt control record` stored with the episode (`plan_json`)."""
        recorded = self._row(index).get("plan_json")
        if not recorded:
            raise ValueError(
                f"episode {index} of {self.root} has no recorded expert plan (plan_json): expert plans come with "
                "demonstrations recorded by `embodiedgpt control record`"
            )
        return Plan.from_dict(json.loads(recorded))

    def _video_frames(self, row: dict[str, Any], camera: str, count: int | None = None) -> np.ndarray:
        """The episode's frames of `camera` (with `count`, its first `count`)."""
        key = image_key(camera)
        if camera not in self.spec.cameras:
            raise KeyError(f"camera {camera!r}: the dataset has {list(self.spec.cameras)}")
        location = {"chunk_index": row[f"videos/{key}/chunk_index"], "file_index": row[f"videos/{key}/file_index"]}
        start = round(row[f"videos/{key}/from_timestamp"] * self.spec.fps)
        length = int(row["length"]) if count is None else min(count, int(row["length"]))
        frames = decode_video(self.root / VIDEO_PATH.format(video_key=key, **location), limit=start + length)
        return frames[start : start + length]


def first_frames(dataset: EpisodeDataset, episodes: list[int], camera: str) -> tuple[list[np.ndarray], list[str]]:
    """The first frame of each episode and its task (for planning many episodes together before reading them)."""
    pairs = [dataset.first_frame(index, camera) for index in episodes]
    return [frame for frame, _ in pairs], [task for _, task in pairs]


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
        spec = DatasetSpec.from_info(info, _read_ours(root))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        return [f"{INFO_PATH} is not a dataset description: {error!r}"]
    columns = [k for k, f in info["features"].items() if f.get("dtype") not in ("video", "image")]
    for name in (TASKS_PATH, STATS_PATH):
        if not (root / name).is_file():
            problems.append(f"missing {name}")
    if not any(root.glob("meta/episodes/*/*.parquet")):
        problems.append(f"missing {EPISODES_PATH}")
    if problems:
        return problems
    episodes = read_episodes(root)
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
            missing = [k for k in columns if k not in table.column_names]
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
