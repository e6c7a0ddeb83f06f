"""Franka Kitchen (gymnasium-robotics `FrankaKitchen-v1`), one task per env, with R3M-style random starts.

The stock env starts every episode from the same pose. Like R3M's "random desk" we shift the whole kitchen (the
`desk` body and the free kettle) by up to `desk_shift` metres per axis (R3M: 10 cm; here per task as far as the
scripted expert still solves 90 % of resets: `KitchenTask.desk_shift`, 10 / 5 / 3 cm) and scale the arm's start
joints by 1 ± `joint_noise` at each reset. The shift is a change of the model, not of the state, so it is appended
to the privileged state: a policy or expert that is given `observation.environment_state` sees all there is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

from embodiedgpt.envs.base import SimEnv
from embodiedgpt.envs.rendering import CameraView

KITCHEN_TASK_NAMES = ("microwave", "slide-cabinet", "hinge-cabinet", "light-switch", "bottom-burner")
NUM_ROBOT_JOINTS = 9  # 7 arm joints + 2 fingers
NUM_QPOS, NUM_QVEL = 30, 29
STEPS_IN_GOAL = 5  # success: in the goal region on MORE than this many steps (R3M)
OTHER_JOINT_TOLERANCE = 0.1  # rad or m an untouched articulated object may move
KETTLE_TOLERANCE = 0.05  # m the kettle may move
KETTLE_QPOS = slice(23, 30)  # a free joint: position (3) then quaternion (4)
KETTLE_POSITION = slice(23, 26)


@dataclass(frozen=True)
class KitchenTask:
    """One task of the kitchen: which env task checks it, where its handle is, how long an episode lasts."""

    name: str
    env_task: str  # gymnasium-robotics task name: its qpos indices, goal and 0.3 tolerance
    handle_site: str
    text: str
    horizon: int = 50
    # the random desk's reach, metres per axis: as close to R3M's 10 cm as the scripted expert still solves >= 90 %
    # of resets (measured, 40 resets: at 10 cm slide cabinet 100 %, bottom burner 82 %; at 5 cm microwave 95 %,
    # hinge cabinet 85 %, light switch 88 %; at 3 cm all >= 95 % over 100)
    desk_shift: float = 0.03


KITCHEN_TASKS = {
    t.name: t
    for t in (
        KitchenTask("microwave", "microwave", "microhandle_site", "open the microwave door", desk_shift=0.05),
        KitchenTask("slide-cabinet", "slide cabinet", "slide_site", "slide the cabinet door open", desk_shift=0.1),
        # The env's "hinge cabinet" goal is on the RIGHT door (joint 21); its docstring says left. From the start
        # pose the door cannot be swung far enough in 50 steps (a scripted expert needs ~60): 80 steps.
        KitchenTask("hinge-cabinet", "hinge cabinet", "hinge_site2", "open the right door of the hinge cabinet", 80),
        KitchenTask("light-switch", "light switch", "light_site", "turn on the light switch"),
        KitchenTask("bottom-burner", "bottom burner", "knob2_site", "turn the bottom left burner knob on"),
    )
}


DESK_SHIFT = slice(NUM_QPOS + NUM_QVEL, NUM_QPOS + NUM_QVEL + 3)  # in `observation.environment_state`
GRIPPER_SITE = "end_effector"


def kitchen_task(name: str) -> KitchenTask:
    if name not in KITCHEN_TASKS:
        raise ValueError(f"kitchen task {name!r}: expected one of {', '.join(KITCHEN_TASK_NAMES)}")
    return KITCHEN_TASKS[name]


def _site_position(data: Any, site: str) -> tuple[float, float, float]:
    return tuple(float(v) for v in data.site(site).xpos)  # type: ignore[return-value]


def kitchen_views(data: Any) -> dict[str, CameraView]:
    """R3M's left_cap2 (looking at the burner knobs) and right_cap2 (looking at the microwave), the stock
    `left_cap` / `right_cap`, and `overview` from behind the arm, which sees all five tasks' objects and the
    gripper (for one policy of every task). Placed once from the unshifted kitchen, so the camera stays put when
    the desk moves. left_cap2 is raised from z 1.8 to 2.6: in this kitchen the counter's edge hides the scene from
    1.8."""
    return {
        "left": CameraView("left", position=(-1.4, -1.0, 2.6), target=_site_position(data, "knob2_site")),
        "right": CameraView("right", position=(1.3, -0.7, 3.4), target=_site_position(data, "microhandle_site")),
        "overview": CameraView("overview", position=(-0.3, -0.9, 2.9), target=(-0.35, 0.5, 2.3)),
        **{name: CameraView(name, stock=name) for name in ("left_cap", "right_cap")},
    }


class KitchenEnv(SimEnv):
    """One Franka Kitchen task. Observation: `observation.state` (9 robot joints, with the env's sensor noise),
    `observation.environment_state` (exact qpos 30, qvel 29, desk shift 3), camera images, `task`."""

    suite = "kitchen"
    state_dim = NUM_ROBOT_JOINTS
    environment_state_dim = NUM_QPOS + NUM_QVEL + 3
    action_dim = 9

    def __init__(
        self,
        task: str,
        cameras: Sequence[str] = ("left",),
        size: int = 224,
        render_quality: str = "fast",
        terminate_on_success: bool = False,
        horizon: int | None = None,
        desk_shift: float | None = None,  # None: the task's (KitchenTask.desk_shift)
        joint_noise: float = 0.05,
    ) -> None:
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import (
            BONUS_THRESH,
            OBS_ELEMENT_GOALS,
            OBS_ELEMENT_INDICES,
        )
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import KitchenEnv as _Kitchen

        self.spec_task = kitchen_task(task)
        desk_shift = self.spec_task.desk_shift if desk_shift is None else desk_shift
        if desk_shift < 0 or joint_noise < 0:
            raise ValueError(f"desk_shift {desk_shift} and joint_noise {joint_noise} must be non-negative")
        self._env = _Kitchen(
            tasks_to_complete=[self.spec_task.env_task],
            terminate_on_tasks_completed=False,
            remove_task_when_completed=False,
        )
        model, data = self._env.model, self._env.data
        self._goal_index = OBS_ELEMENT_INDICES[self.spec_task.env_task]
        self._goal = OBS_ELEMENT_GOALS[self.spec_task.env_task]
        self._goal_tolerance = BONUS_THRESH
        articulated = np.arange(NUM_ROBOT_JOINTS, KETTLE_QPOS.start)
        self._other_joints = np.setdiff1d(articulated, self._goal_index)
        self._desk_id = model.body("desk").id
        self._desk_home = model.body_pos[self._desk_id].copy()
        self._arm_home = self._env.robot_env.init_qpos[:7].copy()
        self.desk_shift, self.joint_noise = desk_shift, joint_noise
        self._offset = np.zeros(3)
        super().__init__(
            model,
            data,
            task_text=self.spec_task.text,
            cameras=cameras,
            views=kitchen_views(data),
            size=size,
            render_quality=render_quality,
            terminate_on_success=terminate_on_success,
            horizon=horizon or self.spec_task.horizon,
            fps=1.0 / self._env.robot_env.dt,
        )

    # --- SimEnv hooks ----------------------------------------------------------------------------------------------
    def _reset_sim(self, rng: np.random.Generator) -> None:
        import mujoco

        env_seed = int(rng.integers(2**31))
        self._env.reset(seed=env_seed)
        model, data = self._env.model, self._env.data
        self._offset = rng.uniform(-self.desk_shift, self.desk_shift, size=3)
        model.body_pos[self._desk_id] = self._desk_home + self._offset
        data.qpos[KETTLE_POSITION] += self._offset
        arm = self._arm_home * (1.0 + rng.uniform(-self.joint_noise, self.joint_noise, size=7))
        bounds = self._env.robot_env.robot_pos_bound[:7]
        data.qpos[:7] = np.clip(arm, bounds[:, 0], bounds[:, 1])  # the env clips its servo targets to these
        data.qvel[:] = 0.0
        data.ctrl[:NUM_ROBOT_JOINTS] = data.qpos[:NUM_ROBOT_JOINTS]
        mujoco.mj_forward(model, data)
        self._robot_obs = self._env.robot_env._get_obs()  # also refreshes the env's last observed joints
        self._start_qpos = data.qpos.copy()
        self._steps_in_goal = 0

    def _step_sim(self, action: np.ndarray) -> None:
        obs, *_ = self._env.step(action)
        self._robot_obs = obs["observation"][: 2 * NUM_ROBOT_JOINTS]
        if self.task_in_goal():
            self._steps_in_goal += 1

    def _state(self) -> np.ndarray:
        return self._robot_obs[:NUM_ROBOT_JOINTS]

    def _environment_state(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel, self._offset])

    def _success(self) -> bool:
        return self._steps_in_goal > STEPS_IN_GOAL and self.others_left_alone()

    # --- task checks ------------------------------------------------------------------------------------------------
    def task_in_goal(self) -> bool:
        """The env's own task check: the task's joints within 0.3 (L2) of their goal."""
        distance = np.linalg.norm(self.data.qpos[self._goal_index] - self._goal)
        return bool(distance < self._goal_tolerance)

    def others_left_alone(self) -> bool:
        """No other articulated object moved more than 0.1 and the kettle no more than 5 cm since reset."""
        moved = np.abs(self.data.qpos[self._other_joints] - self._start_qpos[self._other_joints])
        kettle = np.linalg.norm(self.data.qpos[KETTLE_POSITION] - self._start_qpos[KETTLE_POSITION])
        return bool(moved.max(initial=0.0) < OTHER_JOINT_TOLERANCE and kettle < KETTLE_TOLERANCE)

    def close(self) -> None:
        super().close()
        self._env.close()


class KitchenKinematics:
    """Where the gripper and a task's handle are in a recorded environment state (qpos, qvel, desk shift): forward
    kinematics of the env's own model, so grounding and the probe read positions without a running simulation."""

    def __init__(self) -> None:
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import KitchenEnv as _Kitchen

        self._env = _Kitchen(tasks_to_complete=["microwave"])
        self.model, self.data = self._env.model, self._env.data
        self._desk_id = self.model.body("desk").id
        self._desk_home = self.model.body_pos[self._desk_id].copy()

    def positions(self, states: np.ndarray, site: str) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) gripper and (T, 3) `site` positions of (T, D) environment states."""
        import mujoco

        states = np.atleast_2d(states)
        if states.shape[1] != KitchenEnv.environment_state_dim:
            raise ValueError(
                f"kitchen environment states have {KitchenEnv.environment_state_dim} values (qpos, qvel, desk "
                f"shift), got {states.shape[1]}"
            )
        gripper, thing = np.empty((len(states), 3)), np.empty((len(states), 3))
        for t, state in enumerate(states):
            self.model.body_pos[self._desk_id] = self._desk_home + state[DESK_SHIFT]
            self.data.qpos[:] = state[:NUM_QPOS]
            mujoco.mj_kinematics(self.model, self.data)
            gripper[t], thing[t] = self.data.site(GRIPPER_SITE).xpos, self.data.site(site).xpos
        return gripper, thing


@cache
def kitchen_kinematics() -> KitchenKinematics:
    """One model for every caller in this process (building it costs about a second)."""
    return KitchenKinematics()


def kitchen_in_goal(task: str, states: np.ndarray) -> np.ndarray:
    """(T,) whether the task's joints are within the env's tolerance of their goal (its own success check)."""
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    env_task = kitchen_task(task).env_task
    joints = np.atleast_2d(states)[:, OBS_ELEMENT_INDICES[env_task]]
    return np.linalg.norm(joints - OBS_ELEMENT_GOALS[env_task], axis=1) < BONUS_THRESH
