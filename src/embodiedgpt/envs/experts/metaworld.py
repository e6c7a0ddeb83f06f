"""Meta-World's own scripted policies behind our expert interface, with the phase each step belongs to.

The scripted policies read Meta-World's 39-d state (hand, gripper, object, goal), which our envs expose as
`observation.environment_state`. Phases are read off that state by a small forward-only state machine per task:
a phase begins when its condition first holds and never ends before a later one begins.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from embodiedgpt.keys import OBS_ENV_STATE

Condition = Callable[[dict[str, np.ndarray]], bool]


def _gripping(s: dict[str, np.ndarray]) -> bool:
    return bool(s["effort"] > 0.0)


def _lifted(s: dict[str, np.ndarray]) -> bool:
    return bool(s["object"][2] - s["object_start"][2] > 0.02)


def _near(s: dict[str, np.ndarray]) -> bool:
    return bool(np.linalg.norm(s["hand"] - s["object"]) < 0.05)


def _towards_goal(s: dict[str, np.ndarray]) -> bool:
    """The object has covered half of its start distance to the goal (in the table plane)."""
    start = np.linalg.norm(s["object_start"][:2] - s["goal"][:2])
    return bool(np.linalg.norm(s["object"][:2] - s["goal"][:2]) < 0.5 * start)


def _moved(s: dict[str, np.ndarray]) -> bool:
    return bool(np.linalg.norm(s["object"] - s["object_start"]) > 0.02)


PICK_AND_PLACE: tuple[tuple[str, Condition | None], ...] = (
    ("reach", None),
    ("grasp", _gripping),
    ("lift", _lifted),
    ("place", _towards_goal),
)
TASK_PHASES: dict[str, tuple[tuple[str, Condition | None], ...]] = {
    "assembly-v3": PICK_AND_PLACE,
    "bin-picking-v3": PICK_AND_PLACE,
    "button-press-topdown-v3": (("reach", None), ("push", _near)),
    "drawer-open-v3": (("reach", None), ("pull", _near)),
    "hammer-v3": (("reach", None), ("grasp", _gripping), ("lift", _lifted), ("hit", _towards_goal)),
}
GENERIC_PHASES: tuple[tuple[str, Condition | None], ...] = (("reach", None), ("grasp", _gripping), ("move", _moved))


class MetaWorldExpert:
    """`reset()` / `select_action(obs)`; `phase` names what the last action was doing."""

    def __init__(self, task: str) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise ValueError(f"Meta-World task {task!r} has no scripted policy")
        self.task = task
        policy_class: Any = ENV_POLICY_MAP[task]
        self.policy = policy_class()
        self.phases = TASK_PHASES.get(task, GENERIC_PHASES)
        self.reset()

    def reset(self) -> None:
        self._index = 0
        self._object_start: np.ndarray | None = None

    @property
    def phase(self) -> str:
        return self.phases[self._index][0]

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        state = np.asarray(obs[OBS_ENV_STATE], dtype=np.float64)
        if state.shape != (39,):
            raise ValueError(f"{OBS_ENV_STATE} has shape {state.shape}: expected Meta-World's (39,)")
        with warnings.catch_warnings():  # "Constant(s) may be too high": the env clips, as intended
            warnings.simplefilter("ignore", UserWarning)
            action = np.asarray(self.policy.get_action(state), dtype=np.float32)
        if self._object_start is None:
            self._object_start = state[4:7].copy()
        facts = {
            "hand": state[:3],
            "object": state[4:7],
            "object_start": self._object_start,
            "goal": state[36:39],
            "effort": action[3],
        }
        if self._index + 1 < len(self.phases):
            condition = self.phases[self._index + 1][1]
            if condition is not None and condition(facts):
                self._index += 1  # one phase a step, so none is skipped in the plan
        return np.clip(action, -1.0, 1.0)
