"""Gymnasium ids for every task: `gymnasium.make("embodiedgpt/metaworld-drawer-open-v3", camera="left")` and
`gymnasium.make("embodiedgpt/kitchen-microwave")` build `make_env`'s environments with its keyword options, and
`gymnasium.make_vec(id, n)` builds them in worker processes started by spawn (a forked worker inherits the
parent's OpenGL state and can hang on its first render)."""

from __future__ import annotations

import importlib.util
from typing import Any

NAMESPACE = "embodiedgpt"
# Meta-World's v3 tasks (metaworld.env_dict.ALL_V3_ENVIRONMENTS, tested equal), listed so that registering them
# does not import the simulator
METAWORLD_V3_TASKS = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3", "coffee-pull-v3",
    "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3", "door-open-v3",
    "door-unlock-v3", "hand-insert-v3", "drawer-close-v3", "drawer-open-v3", "faucet-open-v3", "faucet-close-v3",
    "hammer-v3", "handle-press-side-v3", "handle-press-v3", "handle-pull-side-v3", "handle-pull-v3",
    "lever-pull-v3", "pick-place-wall-v3", "pick-out-of-hole-v3", "pick-place-v3", "plate-slide-v3",
    "plate-slide-side-v3", "plate-slide-back-v3", "plate-slide-back-side-v3", "peg-insert-side-v3",
    "peg-unplug-side-v3", "soccer-v3", "stick-push-v3", "stick-pull-v3", "push-v3", "push-wall-v3", "push-back-v3",
    "reach-v3", "reach-wall-v3", "shelf-place-v3", "sweep-into-v3", "sweep-v3", "window-open-v3", "window-close-v3",
)  # fmt: skip


def env_id(suite: str, task: str) -> str:
    """The gymnasium id of a task: `embodiedgpt/metaworld-<task>` (its -v3 is gymnasium's version) or
    `embodiedgpt/kitchen-<task>`."""
    return f"{NAMESPACE}/{suite}-{task}"


def make_vector_env(num_envs: int, *, context: str = "spawn", **kwargs: Any) -> Any:
    """`gymnasium.make_vec`'s vector entry point: `num_envs` copies in worker processes (one env: in process)."""
    import gymnasium as gym

    from embodiedgpt.envs import make_env

    if context == "fork":
        raise ValueError(
            "context='fork': a forked simulator worker inherits the parent's OpenGL state and can hang on its first "
            "render; use 'spawn' (the default) or 'forkserver'"
        )
    kwargs.pop("max_episode_steps", None)  # the env has its own horizon (the `horizon` option)

    def factory() -> Any:
        return make_env(**kwargs)

    if num_envs == 1:
        return gym.vector.SyncVectorEnv([factory], autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
    return gym.vector.AsyncVectorEnv(
        [factory] * num_envs, context=context, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP
    )


def register_environments() -> list[str]:
    """Registers every task's id (once; a no-op without gymnasium) and returns the ids."""
    if importlib.util.find_spec("gymnasium") is None:
        return []
    import gymnasium as gym

    from embodiedgpt.envs import PAPER_TASKS

    tasks = [("metaworld", t) for t in METAWORLD_V3_TASKS] + [("kitchen", t) for t in PAPER_TASKS["kitchen"]]
    ids = []
    for suite, task in tasks:
        name = env_id(suite, task)
        ids.append(name)
        if name not in gym.registry:
            gym.register(
                name,
                entry_point="embodiedgpt.envs:make_env",
                vector_entry_point="embodiedgpt.envs.registration:make_vector_env",
                kwargs={"suite": suite, "task": task},
                disable_env_checker=True,  # checked in the tests (check_env on every id), not on every make
            )
    return ids
