"""Meta-World v3, one task per env, with object and goal positions re-drawn at every reset (as R3M did).

Meta-World's MT1 benchmark samples among 50 pre-drawn variations; we instead let the env draw a fresh random
vector from its own seeded generator at each `reset(seed=...)`, so every episode is a new layout and the same seed
gives the same layout. The goal is observable in the privileged 39-d state (the scripted experts need it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from embodiedgpt.envs.base import SimEnv
from embodiedgpt.envs.rendering import CameraView

METAWORLD_TASK_NAMES = ("assembly-v3", "bin-picking-v3", "button-press-topdown-v3", "drawer-open-v3", "hammer-v3")
METAWORLD_HORIZON = 500
TABLE = (0.0, 0.6, 0.0)  # the `tablelink` body R3M's cameras look at
UPSIDE_DOWN = ("corner", "corner2", "corner3", "corner4")

TASK_TEXT = {
    "assembly-v3": "pick up the nut and put it onto the peg",
    "bin-picking-v3": "pick up the puck and place it in the other bin",
    "button-press-topdown-v3": "press the button from the top",
    "drawer-open-v3": "open the drawer",
    "hammer-v3": "pick up the hammer and hammer the nail into the wall",
}

VIEWS = {
    "left": CameraView("left", position=(-0.5, 0.0, 0.4), target=TABLE),  # R3M left_cap2
    "right": CameraView("right", position=(0.3, 0.0, 0.5), target=TABLE),  # R3M right_cap2
    **{name: CameraView(name, stock=name, rotate_180=True) for name in UPSIDE_DOWN},
}


def task_text(task: str) -> str:
    return TASK_TEXT.get(task, task.removesuffix("-v3").replace("-", " "))


class MetaWorldEnv(SimEnv):
    """One Meta-World v3 task. Observation: `observation.state` (hand xyz + gripper opening, 4),
    `observation.environment_state` (Meta-World's 39-d state with the goal), camera images, `task`."""

    suite = "metaworld"
    state_dim = 4
    environment_state_dim = 39
    action_dim = 4

    def __init__(
        self,
        task: str,
        cameras: Sequence[str] = ("left",),
        size: int = 224,
        render_quality: str = "fast",
        terminate_on_success: bool = False,
        horizon: int = METAWORLD_HORIZON,
    ) -> None:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        if task not in ALL_V3_ENVIRONMENTS:
            raise ValueError(f"Meta-World task {task!r}: expected a v3 task such as {', '.join(METAWORLD_TASK_NAMES)}")
        env = ALL_V3_ENVIRONMENTS[task]()
        env._partially_observable = False  # goal in the state
        del env.sawyer_observation_space  # cached for the old observability
        env._freeze_rand_vec = False  # a fresh layout at every reset ...
        env.seeded_rand_vec = True  # ... drawn from the env's own seeded generator
        env._set_task_called = True
        env.max_path_length = max(env.max_path_length, horizon)
        self.task = task
        self._env = env
        self._obs39 = np.zeros(39)
        self._info: dict[str, Any] = {}
        super().__init__(
            env.model,
            env.data,
            task_text=task_text(task),
            cameras=cameras,
            views=VIEWS,
            size=size,
            render_quality=render_quality,
            terminate_on_success=terminate_on_success,
            horizon=horizon,
            fps=1.0 / env.dt,
        )

    def _reset_sim(self, rng: np.random.Generator) -> None:
        self._env.seed(int(rng.integers(2**31)))
        self._obs39, _ = self._env.reset()
        self._info = {}

    def _step_sim(self, action: np.ndarray) -> None:
        self._obs39, _, _, _, self._info = self._env.step(action.astype(np.float32))

    def _state(self) -> np.ndarray:
        return self._obs39[:4]

    def _environment_state(self) -> np.ndarray:
        return self._obs39

    def _success(self) -> bool:
        return bool(self._info.get("success", 0.0))

    def close(self) -> None:
        super().close()
        self._env.close()
