"""Keyframes of a clip: 8 frames at the centres of equal segments of [start, end], decoded with PyAV after one
seek (no decode from the file's start), resized to size x size, as (8, 3, H, W) uint8 like the released EgoCOT."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from embodiedgpt.processing.video import VIDEO_SUFFIXES

NUM_KEYFRAMES = 8


def keyframe_times(start: float, end: float, num_frames: int = NUM_KEYFRAMES) -> list[float]:
    if end < start:
        raise ValueError(f"clip [{start}, {end}]: end before start")
    step = (end - start) / num_frames
    return [start + (i + 0.5) * step for i in range(num_frames)]


def find_video(videos: str | Path, video_uid: str) -> Path:
    """`<videos>/<video_uid>.<mp4|...>`; a video id that would resolve outside `videos` (`../x`, an absolute path,
    a link out of it) is refused."""
    root = Path(videos).resolve()
    for suffix in VIDEO_SUFFIXES:
        path = (root / f"{video_uid}{suffix}").resolve()
        if not path.is_relative_to(root):
            raise ValueError(f"video id {video_uid!r} resolves outside the videos folder {videos}: refused")
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"no video for {video_uid} in {videos} (looked for {video_uid}{{{','.join(VIDEO_SUFFIXES)}}})"
    )


def extract_keyframes(path: str | Path, start: float, end: float, size: int = 224) -> np.ndarray:
    """(8, 3, size, size) uint8. The frame shown at each keyframe time (the last one before the end of file)."""
    import av

    targets = keyframe_times(start, end)
    chosen: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if stream.time_base is not None:
                container.seek(int(max(0.0, start) / stream.time_base), stream=stream, backward=True)
            last = None
            for frame in container.decode(stream):
                if frame.time is None:
                    continue
                while len(chosen) < len(targets) and frame.time > targets[len(chosen)] + 1e-6:
                    chosen.append(last if last is not None else frame.to_ndarray(format="rgb24"))
                last = frame.to_ndarray(format="rgb24")
                if len(chosen) == len(targets):
                    break
    except (av.error.FFmpegError, ValueError) as error:
        raise ValueError(f"cannot decode video {path}: {error}") from error
    if last is None:
        raise ValueError(f"video {path} has no frames at or after {start:.2f} s")
    chosen += [last] * (len(targets) - len(chosen))
    frames = [np.asarray(Image.fromarray(f).resize((size, size), Image.Resampling.BILINEAR)) for f in chosen]
    return np.stack(frames).transpose(0, 3, 1, 2).copy()
