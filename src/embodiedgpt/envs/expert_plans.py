"""Ground-truth chain-of-thought plans for demonstrations, built from the phases a scripted expert went through.

Each phase maps to one action in the paper's format (`verb(object, ...)`), and the plan sentence is one of a few
paraphrases, so the text a demonstration carries says what the robot actually did, step by step. A grounded plan
(`with_direction`) also says where the object is from the gripper at the moment it is planned from ("move the
gripper to the drawer handle (to the left and lower)"), so that plans of one task differ from reset to reset as
the scene does (issue 18: "plans whose steps name the object and the direction to move").
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from embodiedgpt.envs.grounding import describe
from embodiedgpt.processing.plan_format import Action, Plan

# The objects each task's actions are about: (the thing handled, where it goes or what it acts on).
TASK_OBJECTS: dict[str, tuple[str, str]] = {
    "assembly-v3": ("nut", "peg"),
    "bin-picking-v3": ("puck", "target bin"),
    "button-press-topdown-v3": ("button", "button"),
    "drawer-open-v3": ("drawer handle", "drawer"),
    "hammer-v3": ("hammer", "nail"),
    "microwave": ("microwave handle", "microwave door"),
    "slide-cabinet": ("cabinet handle", "sliding door"),
    "hinge-cabinet": ("cabinet handle", "right cabinet door"),
    "light-switch": ("light switch", "light switch"),
    "bottom-burner": ("burner knob", "burner knob"),
}
SKIPPED_PHASES = {"approach", "hold"}  # part of the reach before them, or of the move before them

PARAPHRASES = (
    "To {task}, the robot should {steps}.",
    "First {steps}; that will {task}.",
    "I will {steps}, so as to {task}.",
)
PHRASES = {
    "reach": "move the gripper to the {0}",
    "grasp": "grasp the {0}",
    "lift": "lift the {0}",
    "place": "place the {0} on the {1}",
    "hit": "swing the {0} against the {1}",
    "push": "push the {0}",
    "pull": "pull the {0}",
    "slide": "slide the {1} open with the {0}",
    "turn": "turn the {0}",
    "move": "move the {0}",
}


def _objects(task: str) -> tuple[str, str]:
    if task in TASK_OBJECTS:
        return TASK_OBJECTS[task]
    noun = task.removesuffix("-v3").split("-")[-1]
    return noun, noun


def phase_actions(task: str, phases: Sequence[str]) -> list[Action]:
    """One action per phase (consecutive repeats and bookkeeping phases dropped)."""
    thing, place = _objects(task)
    arguments = {
        "reach": [thing],
        "grasp": [thing, "gripper"],
        "place": [thing, place],
        "hit": [place, thing],
        "slide": [place],
    }
    actions: list[Action] = []
    for phase in phases:
        if phase in SKIPPED_PHASES or (actions and actions[-1].verb == phase):
            continue
        if phase not in PHRASES:
            raise ValueError(f"phase {phase!r} of task {task!r}: expected one of {sorted(PHRASES)}")
        actions.append(Action(phase, arguments.get(phase, [thing])))
    return actions


def demonstration_plan(task: str, task_text: str, phases: Sequence[str], variant: int = 0) -> Plan:
    """The plan of one demonstration; `variant` picks the paraphrase (any int, wrapped around)."""
    actions = phase_actions(task, phases)
    if not actions:
        raise ValueError(f"task {task!r}: a plan needs at least one phase, got {list(phases)!r}")
    thing, place = _objects(task)
    steps = [PHRASES[a.verb].format(thing, place) for a in actions]
    joined = steps[0] if len(steps) == 1 else ", then ".join(steps[:-1]) + " and then " + steps[-1]
    sentence = PARAPHRASES[variant % len(PARAPHRASES)].format(task=task_text, steps=joined)
    return Plan(task=task_text, plan=sentence[0].upper() + sentence[1:], actions=actions)


_DIRECTION = re.compile(r"move the gripper to the [^()]+? \((?P<where>[^()]+)\)")


def with_direction(plan: Plan, where: str) -> Plan:
    """The plan with its reach step saying where its object is from the gripper (`where`: envs.grounding's
    words, e.g. "to the left and lower", or "at the gripper"); a plan without a reach step is returned as it is."""
    reach = next((a for a in plan.actions if a.verb == "reach" and a.args), None)
    phrase = PHRASES["reach"].format(reach.args[0]).lower() if reach else ""
    start = plan.plan.lower().find(phrase) if phrase else -1
    if start < 0:
        return plan
    end = start + len(phrase)
    return replace(plan, plan=f"{plan.plan[:end]} ({where}){plan.plan[end:]}")


def grounded_on(plan: Plan, task: str, state: np.ndarray) -> Plan:
    """The plan with its reach step saying where `task`'s object is from the gripper in environment `state`
    (what a planner that is never wrong would say of that moment)."""
    return with_direction(plan, describe(task, state, state).direction)


def plan_direction(text: str) -> str | None:
    """The direction a grounded plan's reach step names (`with_direction`), or None when it names none."""
    match = _DIRECTION.search(text)
    return match.group("where").strip() if match else None


def direction_correct(reference: str, generated: str) -> bool | None:
    """Whether a generated plan names the direction its reference names (None when the reference names none)."""
    expected = plan_direction(reference)
    return None if expected is None else plan_direction(generated) == expected
