"""What the simulator's state says in words, for grounded embodied pre-training (issue 18): the Ego4D narrations
the paper builds on name objects and where they are ("C picks the cup on the left"); a simulated scene can say the
same exactly, from its state. Meta-World's environment state holds the hand (0:3) and the object (4:7); the
kitchen's holds the joints, from which forward kinematics gives the gripper and the task's handle
(`KitchenKinematics`), and a kitchen object's state is the env's own goal check (the door open, the light on).

    where(hand, object)        "to the left, farther out and lower": the object relative to the gripper, per
                               world axis (x: left / right, y: nearer the robot / farther out, z: lower /
                               higher), each said only when it is more than LEVEL away on that axis
    how_far(hand, object)      "at the gripper" / "near" / "far"
    state_of(task, travel)     "closed" / "open" (drawer), "not pressed" / "pressed" (button), ... from how far
                               the object has moved since the episode began
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HAND, OBJECT = slice(0, 3), slice(4, 7)
LEVEL = 0.02  # metres: closer than this on an axis, the axis is not mentioned
AXES = (("to the left", "to the right"), ("nearer the robot", "farther out"), ("lower", "higher"))  # -/+ x, y, z
# the object's state words per task (before, after it moved more than `moved` metres), and its name
STATES = {
    "drawer-open-v3": ("drawer handle", "the drawer is closed", "the drawer is open", 0.03),
    "drawer-close-v3": ("drawer handle", "the drawer is open", "the drawer is closed", 0.03),
    "button-press-topdown-v3": ("button", "the button is not pressed", "the button is pressed", 0.02),
    "button-press-v3": ("button", "the button is not pressed", "the button is pressed", 0.02),
    "hammer-v3": ("hammer", "the hammer lies on the table", "the hammer is lifted", 0.03),
    "assembly-v3": ("wrench", "the wrench lies on the table", "the wrench is lifted", 0.03),
    "bin-picking-v3": ("cube", "the cube is in its bin", "the cube has been picked up", 0.03),
}
# the kitchen's: the handle's name (as the expert plans say it), the state before and once in the goal
KITCHEN_STATES = {
    "microwave": ("microwave handle", "the microwave door is closed", "the microwave door is open"),
    "slide-cabinet": ("cabinet handle", "the sliding door is closed", "the sliding door is open"),
    "hinge-cabinet": ("cabinet handle", "the right cabinet door is closed", "the right cabinet door is open"),
    "light-switch": ("light switch", "the light is off", "the light is on"),
    "bottom-burner": ("burner knob", "the burner is off", "the burner is on"),
}


@dataclass(frozen=True)
class Scene:
    """One moment of an episode, in words."""

    thing: str  # the object's name
    where: str  # relative to the gripper, e.g. "to the left and below"
    how_far: str
    state: str

    @property
    def direction(self) -> str:
        """Where a grounded plan's reach step says the object is: its place from the gripper, or at it."""
        return "at the gripper" if self.how_far == "at the gripper" else self.where

    def caption(self) -> str:
        if self.how_far == "at the gripper":
            return f"the {self.thing} is at the gripper; {self.state}"
        place = "near the gripper" if self.how_far == "near" else "far from the gripper"
        return f"the {self.thing} is {place}: {self.where}; {self.state}"

    def questions(self) -> list[tuple[str, str]]:
        return [
            (f"Where is the {self.thing} relative to the gripper?", self.where),
            (f"How far is the {self.thing} from the gripper?", self.how_far),
            (f"What state is the {self.thing} in?", self.state),
        ]


def where(hand: np.ndarray, thing: np.ndarray) -> str:
    """The object's direction from the gripper, axis by axis ("level with it" when no axis stands out)."""
    words = [pair[int(d > 0)] for d, pair in zip(thing - hand, AXES, strict=True) if abs(d) > LEVEL]
    if not words:
        return "level with it"
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def how_far(hand: np.ndarray, thing: np.ndarray) -> str:
    distance = float(np.linalg.norm(thing - hand))
    return "at the gripper" if distance < 0.03 else "near" if distance < 0.12 else "far"


def positions(task: str, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) gripper and (T, 3) object positions of a task's (T, D) environment states."""
    states = np.atleast_2d(states)
    if task in KITCHEN_STATES:
        from embodiedgpt.envs.kitchen import kitchen_kinematics, kitchen_task

        return kitchen_kinematics().positions(states, kitchen_task(task).handle_site)
    if task not in STATES:
        raise ValueError(f"task {task!r}: grounded descriptions exist for {', '.join(sorted(STATES | KITCHEN_STATES))}")
    if states.shape[1] < OBJECT.stop:
        raise ValueError(
            f"environment state has {states.shape[1]} values; Meta-World's holds the hand (0:3) and the object (4:7)"
        )
    return states[:, HAND], states[:, OBJECT]


def describe(task: str, environment_state: np.ndarray, start: np.ndarray) -> Scene:
    """The scene of one frame of `task` (Meta-World or kitchen); `start`: the episode's first environment state."""
    (hand, position), (_, origin) = positions(task, environment_state), positions(task, start)
    hand, position = hand[0], position[0]
    if task in KITCHEN_STATES:
        from embodiedgpt.envs.kitchen import kitchen_in_goal

        thing, before, after = KITCHEN_STATES[task]
        done = bool(kitchen_in_goal(task, environment_state)[0])
    else:
        thing, before, after, moved = STATES[task]
        done = float(np.linalg.norm(position - origin[0])) > moved
    return Scene(thing, where(hand, position), how_far(hand, position), after if done else before)
