"""What both suites share: the observation dict, cameras, horizon, success and seeding, as a `gymnasium.Env`.

A suite fills in five hooks (`_reset_sim`, `_step_sim`, `_state`, `_environment_state`, `_success`); everything
a policy, the recorder or the evaluation harness touches is here, so the two suites cannot drift apart.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from embodiedgpt.envs.rendering import CameraRenderer, CameraView, apply_render_quality
from embodiedgpt.keys import OBS_ENV_STATE, OBS_STATE, SUCCESS, TASK, image_key


class SimEnv(gym.Env):
    """Base of `MetaWorldEnv` and `KitchenEnv`. `render()` returns the first camera's image."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}  # noqa: RUF012 (each env sets its own fps)
    suite: ClassVar[str]
    state_dim: ClassVar[int]
    environment_state_dim: ClassVar[int]
    action_dim: ClassVar[int]

    def __init__(
        self,
        model: Any,
        data: Any,
        *,
        task_text: str,
        cameras: Sequence[str],
        views: dict[str, CameraView],
        size: int,
        render_quality: str,
        terminate_on_success: bool,
        horizon: int,
        fps: float,
    ) -> None:
        if isinstance(cameras, str):
            cameras = [cameras]
        if horizon < 1:
            raise ValueError(f"horizon {horizon}: expected at least 1 step")
        stock = [model.camera(i).name for i in range(model.ncam)]
        chosen = {}
        for name in cameras:
            if name in views:
                chosen[name] = views[name]
            elif name in stock:
                chosen[name] = CameraView(name, stock=name)
            else:
                raise ValueError(f"camera {name!r}: expected one of {sorted(set(views) | set(stock))}")
        apply_render_quality(model, render_quality)  # type: ignore[arg-type]
        self.model, self.data = model, data
        self.task_text, self.cameras, self.size, self.horizon = task_text, list(chosen), size, horizon
        self.terminate_on_success = terminate_on_success
        self.fps = fps  # control steps per second of simulated time
        self.metadata = {**type(self).metadata, "render_fps": fps}  # so RecordVideo writes at the sim's rate
        self.render_mode = "rgb_array"
        self._renderer = CameraRenderer(model, size, chosen)
        # False: observations repeat the last rendered images (rendering is most of a step's cost); for an env whose
        # episode the caller no longer reads, as the evaluation harness's finished envs of a round
        self.render_images = True
        self._images: dict[str, np.ndarray] = {}
        self._t = 0
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), dtype=np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                **{image_key(c): gym.spaces.Box(0, 255, (size, size, 3), dtype=np.uint8) for c in self.cameras},
                OBS_STATE: gym.spaces.Box(-np.inf, np.inf, (self.state_dim,), dtype=np.float32),
                OBS_ENV_STATE: gym.spaces.Box(-np.inf, np.inf, (self.environment_state_dim,), dtype=np.float32),
                TASK: gym.spaces.Text(max_length=256, charset=gym.spaces.text.alphanumeric | frozenset(" ,.'-")),
            }
        )

    # --- hooks ------------------------------------------------------------------------------------------------------
    def _reset_sim(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _step_sim(self, action: np.ndarray) -> None:
        raise NotImplementedError

    def _state(self) -> np.ndarray:
        raise NotImplementedError

    def _environment_state(self) -> np.ndarray:
        raise NotImplementedError

    def _success(self) -> bool:
        raise NotImplementedError

    # --- gymnasium API ----------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict]:
        super().reset(seed=seed)
        self._reset_sim(self.np_random)
        self._t = 0
        return self._observation(), {SUCCESS: False}

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action has shape {action.shape}: expected ({self.action_dim},) for {self.suite}")
        if not np.isfinite(action).all():
            raise ValueError(f"action {action.tolist()} is not finite")
        if self._t >= self.horizon:
            raise RuntimeError(f"episode is over after {self.horizon} steps: call reset()")
        self._step_sim(np.clip(action, -1.0, 1.0))
        self._t += 1
        success = self._success()
        terminated = success and self.terminate_on_success
        truncated = self._t >= self.horizon
        return self._observation(), float(success), terminated, truncated, {SUCCESS: success}

    def render(self) -> np.ndarray:
        return self._renderer.render(self.data, self.cameras[0])

    def close(self) -> None:
        self._renderer.close()

    # --- observation ------------------------------------------------------------------------------------------------
    def _observation(self) -> dict[str, Any]:
        if self.render_images or not self._images:
            self._images = {image_key(c): self._renderer.render(self.data, c) for c in self.cameras}
        obs: dict[str, Any] = dict(self._images)
        obs[OBS_STATE] = np.asarray(self._state(), dtype=np.float32)
        obs[OBS_ENV_STATE] = np.asarray(self._environment_state(), dtype=np.float32)
        obs[TASK] = self.task_text
        return obs
