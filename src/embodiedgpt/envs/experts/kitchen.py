"""Scripted Franka Kitchen experts: differential inverse kinematics on the MuJoCo Jacobian.

Every task is "move a handle along its joint": reach in front of the handle, reach it, close the fingers on it
(or not, for a push), then move the hand as if rigidly attached to the handle while the handle's joint is driven
past its current value towards the goal, and hold. The hand's target pose at every step is the handle's pose at
`q + lead` (found by forward kinematics of a private copy of the kitchen, set from the privileged state) times the
hand-from-handle transform measured at contact. One rule serves hinges, slides, the switch and the knob.

The action is the env's: joint-velocity commands in [-1, 1] that the env integrates over dt = 0.08 s into position
targets (target = q + 0.16 a); a gravity feed-forward term keeps the servos from sagging.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from embodiedgpt.envs.kitchen import NUM_QPOS, NUM_QVEL, kitchen_task
from embodiedgpt.keys import OBS_ENV_STATE

ACTION_STEP = 0.16  # rad of target change per unit of action (2 rad/s * 0.08 s)
ARM = slice(0, 7)
FINGERS = slice(7, 9)
ROTATION_WEIGHT = 0.5  # metres per radian in the IK error
GAIN = 3.0  # the servos cover only part of a commanded step in one control period


@dataclass(frozen=True)
class Motion:
    """How the expert handles one task. Waypoints are offsets from the handle site, in world axes."""

    joint: str
    goal: float  # joint value to drive to (just past the env's goal region)
    lead: float  # how far ahead of the joint's current value the hand is sent each step
    waypoints: tuple[tuple[float, float, float], ...]  # the last one is the contact point
    grasp: bool  # open, reach, then close on the handle; otherwise fingers closed all along (hook or push)
    verb: str  # the phase name while moving the handle: pull, push, slide, turn
    turn_hand: bool = True  # turn the hand with the handle (a knob); a bar handle may turn inside the fingers
    damping: float = 0.05  # damped least squares: keeps IK steps bounded near singular poses


MOTIONS = {
    "microwave": Motion("microwave", -1.0, -0.3, ((0.0, -0.10, 0.04), (0.0, 0.0, 0.04)), True, "pull", False),
    "slide-cabinet": Motion("slide_cabinet", 0.30, 0.2, ((-0.06, -0.05, 0.0), (-0.06, 0.0, 0.0)), False, "slide"),
    "hinge-cabinet": Motion(
        "right_hinge_cabinet", 1.5, 0.35, ((0.0, -0.10, -0.08), (0.0, -0.01, -0.08)), True, "pull", False
    ),
    "light-switch": Motion("light_switch", -0.85, -0.35, ((0.05, -0.08, 0.0), (0.05, 0.0, 0.0)), False, "push"),
    "bottom-burner": Motion(
        "knob_Joint_2", -1.1, -0.40, ((0.0, -0.10, 0.0), (0.0, -0.02, 0.0)), True, "turn", damping=0.02
    ),
}
PHASES = ("reach", "approach", "grasp", "move", "hold")


def kitchen_model_path() -> Path:
    import gymnasium_robotics

    root = Path(gymnasium_robotics.__file__).parent
    return root / "envs/assets/kitchen_franka/kitchen_assets/kitchen_env_model.xml"


def robot_joint_bounds() -> np.ndarray:
    """(7, 2) position bounds the env clips the arm's targets to (its robot config file, not the model's ranges)."""
    from gymnasium_robotics.envs.franka_kitchen.utils import get_config_root_node, read_config_from_node

    config = kitchen_model_path().parents[1] / "franka_assets/franka_config.xml"
    root, _ = get_config_root_node(config_file_name=str(config))
    return np.array([read_config_from_node(root, f"qpos{i}", "pos_bound", float) for i in range(7)])


def _rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Axis-angle-like error (small-angle) that rotates `current` towards `target`, both 3x3."""
    return 0.5 * np.cross(current.T, target.T).sum(axis=0)


class KitchenExpert:
    """`reset()` / `select_action(obs)`; `phase` names what the last action was doing."""

    def __init__(self, task: str) -> None:
        import mujoco

        self.task = kitchen_task(task)
        self.motion = MOTIONS[task]
        self.model = mujoco.MjModel.from_xml_path(str(kitchen_model_path()))
        self.data = mujoco.MjData(self.model)
        self._desk_id = self.model.body("desk").id
        self._desk_home = self.model.body_pos[self._desk_id].copy()
        self._site = self.model.site(self.task.handle_site).id
        self._ee = self.model.site("end_effector").id
        joint = self.model.joint(self.motion.joint)
        self._qadr = int(joint.qposadr[0])
        self._range = self.model.jnt_range[joint.id].copy()
        self._kp = self.model.actuator_gainprm[:7, 0].copy()
        self._bounds = robot_joint_bounds()
        self.reset()

    def reset(self) -> None:
        self.phase = PHASES[0]
        self._phase_steps = 0
        self._waypoint = 0
        self._hand_from_handle: np.ndarray | None = None
        self._contact_rotation = np.eye(3)
        self._home_rotation: np.ndarray | None = None
        self._last_distance = np.inf
        self._stalled = 0
        self._reach_joints: np.ndarray | None = None

    # --- kinematics on the private model ----------------------------------------------------------------------------
    def _load_state(self, state: np.ndarray) -> None:
        import mujoco

        if state.shape != (NUM_QPOS + NUM_QVEL + 3,):
            raise ValueError(f"{OBS_ENV_STATE} has shape {state.shape}: expected ({NUM_QPOS + NUM_QVEL + 3},)")
        self.model.body_pos[self._desk_id] = self._desk_home + state[NUM_QPOS + NUM_QVEL :]
        self.data.qpos[:] = state[:NUM_QPOS]
        self.data.qvel[:] = state[NUM_QPOS : NUM_QPOS + NUM_QVEL]
        mujoco.mj_forward(self.model, self.data)

    def _site_pose(self, site: int) -> np.ndarray:
        pose = np.eye(4)
        pose[:3, :3] = self.data.site_xmat[site].reshape(3, 3)
        pose[:3, 3] = self.data.site_xpos[site]
        return pose

    def _handle_pose_at(self, q: float) -> np.ndarray:
        """The handle site's pose with the task joint at `q` (other joints as they are)."""
        import mujoco

        saved = self.data.qpos[self._qadr]
        self.data.qpos[self._qadr] = np.clip(q, *self._range)
        mujoco.mj_kinematics(self.model, self.data)
        pose = self._site_pose(self._site)
        self.data.qpos[self._qadr] = saved
        mujoco.mj_kinematics(self.model, self.data)
        return pose

    def _arm_step(self, target: np.ndarray) -> np.ndarray:
        """Joint steps (7,) that move the hand towards the 4x4 `target` pose: damped least squares."""
        import mujoco

        jacp, jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, self.data, jacp, jacr, self._ee)
        hand = self._site_pose(self._ee)
        error = np.concatenate(
            [target[:3, 3] - hand[:3, 3], ROTATION_WEIGHT * _rotation_error(hand[:3, :3], target[:3, :3])]
        )
        jac = np.vstack([jacp[:, ARM], ROTATION_WEIGHT * jacr[:, ARM]])
        q = self.data.qpos[ARM]
        free = np.ones(7, dtype=bool)
        for _ in range(3):  # joints at a bound that the step would push further are taken out, then solve again
            j = jac * free
            step = j.T @ np.linalg.solve(j @ j.T + self.motion.damping**2 * np.eye(6), error)
            blocked = ((q + step < self._bounds[:, 0] + 0.02) & (step < 0)) | (
                (q + step > self._bounds[:, 1] - 0.02) & (step > 0)
            )
            if not (blocked & free).any():
                break
            free &= ~blocked
        return step

    # --- the policy -------------------------------------------------------------------------------------------------
    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        self._load_state(np.asarray(obs[OBS_ENV_STATE], dtype=np.float64))
        motion, hand, handle = self.motion, self._site_pose(self._ee), self._site_pose(self._site)
        if self._home_rotation is None:
            self._home_rotation = hand[:3, :3].copy()
        q = float(self.data.qpos[self._qadr])
        close = not motion.grasp
        if self.phase in ("reach", "approach"):
            target = self._pose_with(handle, motion.waypoints[self._waypoint])
            distance = float(np.linalg.norm(target[:3, 3] - hand[:3, 3]))
            # no progress: pressed against the handle, or the IK solution was off; as close as it gets
            self._stalled = self._stalled + 1 if self._last_distance - distance < 0.002 else 0
            self._last_distance = distance
            last = self._waypoint == len(motion.waypoints) - 1
            if (
                distance < (0.01 if last else 0.04)
                or (distance < 0.03 and self._stalled)
                or (self._stalled >= 3 and distance < 0.06)
            ):
                if last:
                    self._advance("grasp" if motion.grasp else "move")
                else:
                    self._waypoint += 1
                    self._advance("approach")
        elif self.phase == "grasp":
            target, close = self._pose_with(handle, motion.waypoints[-1]), True
            if self._phase_steps >= 2:
                self._advance("move")
        else:
            close = True
            if self._hand_from_handle is None:
                self._hand_from_handle = np.linalg.inv(handle) @ hand
                self._contact_rotation = hand[:3, :3].copy()
            done = (q - motion.goal) * np.sign(motion.lead) >= 0
            if done and self.phase == "move":
                self._advance("hold")
            lead = 0.0 if self.phase == "hold" else motion.lead
            target = self._handle_pose_at(q + lead) @ self._hand_from_handle
            if not motion.turn_hand:  # a bar handle turns inside the closed fingers: keep the hand's orientation
                target[:3, :3] = self._contact_rotation
        self._phase_steps += 1
        if self.phase == "reach":  # far away: straight in joint space, every joint at its own speed
            if self._reach_joints is None:
                self._reach_joints = self._solve_ik(target)
            step = self._reach_joints - self.data.qpos[ARM]
        else:
            step = self._arm_step(target)
        arm = GAIN * step + self.data.qfrc_bias[ARM] / self._kp
        action = np.zeros(9)
        action[ARM] = arm / ACTION_STEP
        peak = np.abs(action[ARM]).max()
        if peak > 1.0:
            action[ARM] /= peak  # keep the direction; the servos are slower than the commands anyway
        action[FINGERS] = -1.0 if close else 1.0
        return action

    def _solve_ik(self, target: np.ndarray, iterations: int = 100) -> np.ndarray:
        """Joint positions (7,) that put the hand at `target`, iterated from the current ones within the bounds."""
        import mujoco

        saved = self.data.qpos.copy()
        for _ in range(iterations):
            q = self.data.qpos[ARM] + np.clip(self._arm_step(target), -0.1, 0.1)
            self.data.qpos[ARM] = np.clip(q, self._bounds[:, 0], self._bounds[:, 1])
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_comPos(self.model, self.data)
        solution = self.data.qpos[ARM].copy()
        self.data.qpos[:] = saved
        mujoco.mj_forward(self.model, self.data)
        return solution

    def _pose_with(self, handle: np.ndarray, offset: tuple[float, float, float]) -> np.ndarray:
        assert self._home_rotation is not None
        target = handle.copy()
        target[:3, :3] = self._home_rotation
        target[:3, 3] = handle[:3, 3] + np.asarray(offset)
        return target

    def _advance(self, phase: str) -> None:
        self.phase, self._phase_steps = phase, 0
