"""Reading images and video clips from disk, and choosing keyframes.

Video decoding uses PyAV (extra `data`). Clips may also be `.npy` arrays as in the released EgoCOT
((8, 3, 224, 224) uint8) or (T, H, W, 3).
"""

from __future__ import annotations

import itertools
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".gif")


def keyframe_indices(num_total: int, num_frames: int = 8) -> list[int]:
    """Indices of `num_frames` frames at the centres of equal segments of a `num_total`-frame video."""
    if num_total < 1:
        raise ValueError(f"video has no frames (num_total={num_total})")
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    return [min(num_total - 1, int((i + 0.5) * num_total / num_frames)) for i in range(num_frames)]


# the decoders an image file may use: never EPS / PS / PDF (Pillow hands those to Ghostscript)
IMAGE_FORMATS = ("PNG", "JPEG", "WEBP", "BMP", "GIF", "TIFF")


def read_image(path: str | Path) -> Image.Image:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    try:
        with Image.open(path, formats=IMAGE_FORMATS) as image:
            return image.convert("RGB")
    except (UnidentifiedImageError, OSError) as error:
        raise ValueError(f"cannot read image {path}: {error}") from error


def read_video(path: str | Path, num_frames: int = 8) -> np.ndarray:
    """`num_frames` keyframes of a video file or `.npy` clip as (T, H, W, 3) uint8."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"video not found: {path}")
    frames = _read_npy(path) if path.suffix == ".npy" else decode_video(path)
    return frames[keyframe_indices(len(frames), num_frames)]


def _read_npy(path: Path) -> np.ndarray:
    try:
        clip = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise ValueError(f"cannot read clip {path}: {error}") from error
    if clip.ndim == 4 and clip.shape[1] == 3 and clip.shape[-1] != 3:
        clip = clip.transpose(0, 2, 3, 1)  # (T, 3, H, W) -> (T, H, W, 3)
    if clip.ndim != 4 or clip.shape[-1] != 3:
        raise ValueError(f"clip {path} has shape {clip.shape}; expected (T, 3, H, W) or (T, H, W, 3)")
    if clip.dtype != np.uint8:
        clip = np.clip(clip * 255.0 if clip.max() <= 1.0 else clip, 0, 255).astype(np.uint8)
    return clip


def _av() -> Any:
    try:
        import av
    except ImportError as error:  # pragma: no cover - depends on the installed extras
        raise ImportError("reading and writing video files needs PyAV: pip install 'embodiedgpt[data]'") from error
    return av


def decode_video(path: str | Path, limit: int | None = None) -> np.ndarray:
    """Every frame of a video file as (T, H, W, 3) uint8; with `limit`, only the first `limit` (decoding stops
    there)."""
    av = _av()
    path = Path(path)
    try:
        with av.open(str(path)) as container:
            decoded = itertools.islice(container.decode(video=0), limit)
            frames = [frame.to_ndarray(format="rgb24") for frame in decoded]
    except (av.error.FFmpegError, ValueError) as error:
        raise ValueError(f"cannot decode video {path}: {error}") from error
    if not frames:
        raise ValueError(f"video {path} has no frames")
    return np.stack(frames)


class VideoWriter:
    """Streams RGB frames into an H.264 mp4 (yuv420p, so width and height must be even). One encoder thread by
    default: x264's own threads compete with the software renderer for the few cores a recording runs on."""

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], crf: int = 18, preset: str = "ultrafast"):
        height, width = size
        if height % 2 or width % 2:
            raise ValueError(f"video size {height}x{width}: H.264 in yuv420p needs even sizes")
        av = _av()
        self.path, self.size = Path(path), (height, width)
        self._container = av.open(str(self.path), "w", format="mp4")
        self._stream = self._container.add_stream(
            "libx264",
            rate=Fraction(fps).limit_denominator(1000),
            options={"crf": str(crf), "preset": preset, "threads": "1"},
        )
        self._stream.width, self._stream.height, self._stream.pix_fmt = width, height, "yuv420p"
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != (*self.size, 3) or frame.dtype != np.uint8:
            raise ValueError(f"frame has shape {frame.shape} {frame.dtype}: expected {(*self.size, 3)} uint8")
        av = _av()
        for packet in self._stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
