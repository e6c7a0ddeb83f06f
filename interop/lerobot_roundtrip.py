"""The round trip through the real lerobot (run by `make interop`, in lerobot's own environment): a dataset that
`embodiedgpt record` wrote is loaded, normalised in MEAN_STD and QUANTILES modes, has an episode deleted and one
appended by lerobot's own tools; `embodiedgpt check-dataset` then reads what lerobot wrote (the Makefile does).

    python interop/lerobot_roundtrip.py DATASET OUT
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.datasets.dataset_tools import delete_episodes
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import dataset_to_policy_features
from lerobot.processor import NormalizerProcessorStep, TransitionKey

BACKEND = "torchcodec"  # needs FFmpeg 4-7 shared libraries: the Makefile installs Debian's (apt)


def check(condition: bool, what: str) -> None:
    print(("ok   " if condition else "FAIL ") + what)
    if not condition:
        raise SystemExit(1)


def main(source: Path, out: Path) -> None:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    work = out / "recorded"
    shutil.copytree(source, work)
    dataset = LeRobotDataset("embodiedgpt/recorded", root=work, video_backend=BACKEND)
    fps = dataset.fps
    item = dataset[0]
    task = dataset.meta.episodes[0]["tasks"][0]
    check(isinstance(item["task"], str) and item["task"] == task, f"ds[0]['task'] is the instruction: {item['task']!r}")
    cameras = dataset.meta.video_keys
    check(all(item[key].shape[0] == 3 for key in cameras), f"frames decode: {[tuple(item[k].shape) for k in cameras]}")
    delta = {"action": [0.0, 1 / fps, 2 / fps]}
    windowed = LeRobotDataset("embodiedgpt/recorded", root=work, delta_timestamps=delta, video_backend=BACKEND)
    check(windowed[0]["action"].shape[0] == 3, "delta_timestamps give 3 actions")

    features = dataset_to_policy_features(dataset.meta.features)
    observation = {key: item[key].unsqueeze(0) for key in features if key in item and key != "action"}
    for mode in (NormalizationMode.MEAN_STD, NormalizationMode.QUANTILES):
        norm_map = {FeatureType.VISUAL: mode, FeatureType.STATE: mode, FeatureType.ACTION: mode}
        step = NormalizerProcessorStep(features=features, norm_map=norm_map, stats=dataset.meta.stats)
        transition = {TransitionKey.OBSERVATION: dict(observation), TransitionKey.ACTION: item["action"][None]}
        normalised = step(transition)[TransitionKey.OBSERVATION]
        changed = [key for key in cameras if not torch.allclose(normalised[key], observation[key])]
        check(changed == list(cameras), f"{mode.value}: every camera's images are normalised ({len(changed)})")

    kept = delete_episodes(dataset, [0], output_dir=out / "deleted", repo_id="embodiedgpt/deleted")
    check(
        kept.meta.total_episodes == dataset.meta.total_episodes - 1, f"delete_episodes: {kept.meta.total_episodes} left"
    )

    appended = LeRobotDataset("embodiedgpt/recorded", root=work, video_backend=BACKEND)
    first = appended[0]
    for _ in range(4):
        frame = {
            key: first[key]
            for key in appended.meta.features
            if key in first and key not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
        }
        frame = {  # as a robot hands frames over: images (H, W, C), every other feature of shape (1,) or (D,)
            key: value.permute(1, 2, 0) if key in cameras else value.reshape(-1) for key, value in frame.items()
        }
        frame["task"] = "an appended episode"
        appended.add_frame(frame)
    appended.save_episode()
    appended.finalize() if hasattr(appended, "finalize") else None
    again = LeRobotDataset("embodiedgpt/recorded", root=work, video_backend=BACKEND)
    check(again.meta.total_episodes == dataset.meta.total_episodes + 1, "add_frame + save_episode appended one")
    check(again[len(again) - 1]["task"] == "an appended episode", "the appended episode has its task")
    print(f"lerobot wrote {out / 'deleted'} and appended to {work}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
