"""Ground-truth plans from expert phases."""

from __future__ import annotations

import pytest

from embodiedgpt.envs.expert_plans import PARAPHRASES, demonstration_plan, phase_actions, plan_direction, with_direction
from embodiedgpt.processing.plan_format import format_plan, parse_plan


def test_phases_become_one_action_each():
    phases = ["reach"] * 5 + ["approach"] * 3 + ["grasp"] * 2 + ["move"] * 9 + ["hold"] * 4
    actions = phase_actions("microwave", phases)
    assert [str(a) for a in actions] == [
        "reach(microwave handle)",
        "grasp(microwave handle, gripper)",
        "move(microwave handle)",
    ]


def test_plan_round_trips_through_the_paper_format():
    phases = ["reach", "grasp", "lift", "place"]
    plan = demonstration_plan("assembly-v3", "pick up the nut and put it onto the peg", phases)
    parsed = parse_plan(format_plan(plan))
    assert parsed.task == plan.task and parsed.actions == plan.actions
    assert [str(a) for a in parsed.actions][-1] == "place(nut, peg)"
    assert "place the nut on the peg" in plan.plan


def test_variants_paraphrase_the_same_actions():
    plans = [demonstration_plan("drawer-open-v3", "open the drawer", ["reach", "pull"], v) for v in range(3)]
    assert len({p.plan for p in plans}) == len(PARAPHRASES) == 3
    assert all(p.actions == plans[0].actions for p in plans)


@pytest.mark.parametrize("variant", range(len(PARAPHRASES)))
def test_a_grounded_plan_names_the_direction_in_its_reach_step_and_reads_back(variant):
    plan = demonstration_plan("drawer-open-v3", "open the drawer", ["reach", "pull"], variant)
    grounded = with_direction(plan, "to the left, farther out and lower")
    assert grounded.actions == plan.actions and grounded.task == plan.task
    assert "move the gripper to the drawer handle (to the left, farther out and lower)" in grounded.plan
    assert grounded.plan.replace(" (to the left, farther out and lower)", "") == plan.plan
    parsed = parse_plan(format_plan(grounded))  # the paper's format still parses, actions unchanged
    assert parsed.actions == plan.actions and plan_direction(parsed.plan) == "to the left, farther out and lower"
    assert plan_direction(plan.plan) is None and plan_direction(format_plan(grounded)) is not None


def test_a_plan_without_a_reach_step_gets_no_direction():
    plan = demonstration_plan("microwave", "open the microwave", ["grasp", "move"])
    assert with_direction(plan, "to the left") == plan


def test_unknown_phase_and_empty_plan_are_errors():
    with pytest.raises(ValueError, match="phase 'dance'"):
        phase_actions("drawer-open-v3", ["reach", "dance"])
    with pytest.raises(ValueError, match="at least one phase"):
        demonstration_plan("microwave", "open it", ["approach", "hold"])


def test_other_metaworld_tasks_get_a_noun_from_their_name():
    assert str(phase_actions("door-open-v3", ["reach"])[0]) == "reach(open)"
