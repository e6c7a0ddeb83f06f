"""What the simulator's state says in words, for grounded embodied pre-training (issue 18): the Ego4D narrations
the paper builds on name objects and where they are ("C picks the cup on the left"); a simulated scene can say the
same exactly, from its state. Meta-World's environment state holds the hand (0:3) and the object (4:7).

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


@dataclass(frozen=True)
class Scene:
    """One moment of an episode, in words."""

    thing: str  # the object's name
    where: str  # relative to the gripper, e.g. "to the left and below"
    how_far: str
    state: str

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


def describe(task: str, environment_state: np.ndarray, start: np.ndarray) -> Scene:
    """The scene of one Meta-World frame; `start`: the episode's first environment state."""
    if task not in STATES:
        raise ValueError(f"task {task!r}: grounded descriptions exist for {', '.join(sorted(STATES))}")
    thing, before, after, moved = STATES[task]
    hand, position = environment_state[HAND], environment_state[OBJECT]
    travel = float(np.linalg.norm(position - start[OBJECT]))
    return Scene(thing, where(hand, position), how_far(hand, position), after if travel > moved else before)
