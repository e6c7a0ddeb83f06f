"""Offscreen camera images from a MuJoCo model: named stock cameras and cameras placed by position and target.

Software rendering (EGL on Mesa llvmpipe) spends most of its time on shadow maps and multisampling; the "fast"
setting turns those off on the model itself (changing a viewer's scene flags gave black frames for a second env
in the same process), before any renderer is made.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

RenderQuality = Literal["fast", "stock"]


@dataclass(frozen=True)
class CameraView:
    """One camera: either a camera of the model (`stock`), or a free camera at `position` looking at `target`."""

    name: str
    stock: str | None = None
    position: tuple[float, float, float] | None = None
    target: tuple[float, float, float] | None = None
    rotate_180: bool = False  # some stock cameras render upside down

    def __post_init__(self) -> None:
        placed = self.position is not None and self.target is not None
        if (self.stock is None) == (not placed):
            raise ValueError(f"camera {self.name!r}: give either a stock camera name or a position and a target")


def free_camera(position: tuple[float, float, float], target: tuple[float, float, float]) -> Any:
    """An `MjvCamera` at `position` looking at `target` (MuJoCo's free camera is parameterised by its target)."""
    import mujoco

    offset = np.asarray(target, dtype=float) - np.asarray(position, dtype=float)
    distance = float(np.linalg.norm(offset))
    if distance == 0.0:
        raise ValueError("a camera cannot look at its own position")
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = target
    camera.distance = distance
    camera.azimuth = math.degrees(math.atan2(offset[1], offset[0]))
    camera.elevation = math.degrees(math.asin(offset[2] / distance))
    return camera


def apply_render_quality(model: Any, quality: RenderQuality) -> None:
    """Set the model's render cost: "fast" = no shadow casting, no reflections, no offscreen multisampling."""
    if quality == "stock":
        return
    if quality != "fast":
        raise ValueError(f"render quality {quality!r}: expected 'fast' or 'stock'")
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0
    model.vis.quality.offsamples = 0


_RENDERING_PROCESS: int | None = None  # the process that made this module's first GL context


def _refuse_forked_rendering() -> None:
    """A process forked from one that rendered inherits its OpenGL / EGL state, and its first render can hang for
    ever: refuse it at once, with the way out."""
    global _RENDERING_PROCESS
    if _RENDERING_PROCESS is not None and os.getpid() != _RENDERING_PROCESS:
        raise RuntimeError(
            f"this process ({os.getpid()}) was forked from process {_RENDERING_PROCESS} after that one had rendered: "
            "its OpenGL state is not usable here. Start simulator workers with the 'spawn' context "
            "(gymnasium.vector.AsyncVectorEnv(..., context='spawn'), multiprocessing.get_context('spawn'))"
        )
    _RENDERING_PROCESS = os.getpid()


class CameraRenderer:
    """Square RGB images of one model from several cameras; one GL context, made on first use."""

    def __init__(self, model: Any, size: int, views: dict[str, CameraView]) -> None:
        if size < 8:
            raise ValueError(f"image size {size}: expected at least 8 pixels")
        stock = {model.camera(i).name for i in range(model.ncam)}
        for view in views.values():
            if view.stock is not None and view.stock not in stock:
                raise ValueError(f"camera {view.name!r}: the model has no camera {view.stock!r} (has {sorted(stock)})")
        self.model, self.size, self.views = model, size, views
        self._free = {name: free_camera(v.position, v.target) for name, v in views.items() if v.stock is None}  # type: ignore[arg-type]
        self._renderer: Any = None

    def render(self, data: Any, camera: str) -> np.ndarray:
        """(H, W, 3) uint8, upright."""
        import mujoco

        if self._renderer is None:
            _refuse_forked_rendering()
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, self.size)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, self.size)
            self._renderer = mujoco.Renderer(self.model, self.size, self.size)
        view = self.views[camera]
        self._renderer.update_scene(data, camera=self._free.get(camera, view.stock))
        image = self._renderer.render()
        return np.ascontiguousarray(image[::-1, ::-1]) if view.rotate_180 else image.copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
