"""Meta-World and Franka Kitchen behind one observation dict, and their scripted experts.

    env = make_env("metaworld", "drawer-open-v3", camera="left", size=224)
    expert = make_expert("metaworld", "drawer-open-v3")
    env = gymnasium.make("embodiedgpt/metaworld-drawer-open-v3", camera="left")  # the same, by gymnasium id

Needs the `sim` extra (metaworld, mujoco, gymnasium, gymnasium-robotics); importing this package does not.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from typing import Any, Literal, Protocol

import numpy as np

Suite = Literal["metaworld", "kitchen"]
SUITES = ("metaworld", "kitchen")
PAPER_TASKS = {
    "metaworld": ("assembly-v3", "bin-picking-v3", "button-press-topdown-v3", "drawer-open-v3", "hammer-v3"),
    "kitchen": ("microwave", "slide-cabinet", "hinge-cabinet", "light-switch", "bottom-burner"),
}


class Policy(Protocol):
    """What the recorder and the evaluation harness drive: experts and learned policies alike."""

    def reset(self) -> None: ...

    def select_action(self, obs: dict[str, Any]) -> np.ndarray: ...


def require_sim() -> None:
    """A clear error instead of an ImportError deep inside a wrapper."""
    missing = [m for m in ("mujoco", "metaworld", "gymnasium", "gymnasium_robotics") if not importlib.util.find_spec(m)]
    if missing:
        raise ImportError(f"simulation needs {', '.join(missing)}: pip install 'embodiedgpt[sim]'")


def _check_suite(suite: str) -> None:
    if suite not in SUITES:
        raise ValueError(f"suite {suite!r}: expected one of {', '.join(SUITES)}")


def make_env(
    suite: str,
    task: str,
    camera: str | Sequence[str] = "left",
    size: int = 224,
    **options: Any,
) -> Any:
    """A `gymnasium.Env` for one task. `camera`: "left", "right", a stock camera name, or several of them.
    Options: `render_quality` ("fast" | "stock"), `terminate_on_success`, `horizon`; kitchen also `desk_shift`,
    `joint_noise`."""
    _check_suite(suite)
    require_sim()
    render_mode = options.pop("render_mode", "rgb_array")  # gymnasium.make passes it
    if render_mode != "rgb_array":
        raise ValueError(f"render_mode {render_mode!r}: these environments render 'rgb_array' only")
    cameras = [camera] if isinstance(camera, str) else list(camera)
    if suite == "metaworld":
        from embodiedgpt.envs.metaworld import MetaWorldEnv

        return MetaWorldEnv(task, cameras=cameras, size=size, **options)
    from embodiedgpt.envs.kitchen import KitchenEnv

    return KitchenEnv(task, cameras=cameras, size=size, **options)


def make_expert(suite: str, task: str) -> Any:
    """The scripted expert of one task: `reset()`, `select_action(obs)`, and `phase` after each action."""
    _check_suite(suite)
    require_sim()
    if suite == "metaworld":
        from embodiedgpt.envs.experts.metaworld import MetaWorldExpert

        return MetaWorldExpert(task)
    from embodiedgpt.envs.experts.kitchen import KitchenExpert

    return KitchenExpert(task)


from embodiedgpt.envs.registration import register_environments  # noqa: E402 (needs PAPER_TASKS above)

register_environments()

__all__ = ["PAPER_TASKS", "SUITES", "Policy", "Suite", "make_env", "make_expert", "require_sim"]
