import pytest

from embodiedgpt.processing.plan_format import Action, Plan, PlanParseError, format_plan, parse_plan

CUP = [Action("grasp", ["handle of the cup", "gripper"]), Action("lift up", ["cup"])]
HANDLE = [Action("grasp", ["handle", "gripper"]), Action("pull", ["handle"])]

VARIANTS = [
    # the paper's schema, inline
    (
        "Task: pick up a cup\nPlan: grasp the handle of the cup with the gripper and lift it up Actions: "
        "1. grasp(handle of the cup, gripper) 2. lift up(cup)",
        "pick up a cup",
        CUP,
    ),
    # the paper's section-3 example
    (
        "plans: grasp the handle with the gripper and pull the handle; "
        "actions: 1. grasp(handle, gripper) 2. pull(handle).",
        "",
        HANDLE,
    ),
    # Listing 2's few-shot layout, one action per line
    (
        "Task: pick up a cup\nplans: grasp the handle of the cup with the gripper and lift it up\nActions:\n"
        "1. grasp(handle of the cup, gripper)\n2. lift up(cup)",
        "pick up a cup",
        CUP,
    ),
    # numbering with parentheses
    ("Plan: grasp and pull\nActions:\n1) grasp(handle, gripper)\n2) pull(handle)", "", HANDLE),
    ("Plan: grasp and pull\nActions: (1) grasp(handle, gripper) (2) pull(handle)", "", HANDLE),
    # the schema's "{number}: verb(noun)"
    ("Plan: grasp and pull Actions: 1: grasp(handle, gripper) 2: pull(handle)", "", HANDLE),
    # "Step N:"
    ("Plan: grasp and pull\nActions:\nStep 1: grasp(handle, gripper)\nStep 2: pull(handle)", "", HANDLE),
    # bullets
    ("Plan: grasp and pull\nActions:\n- grasp(handle, gripper)\n- pull(handle)", "", HANDLE),
    ("Plan: grasp and pull\nActions:\n* grasp(handle, gripper)\n* pull(handle)", "", HANDLE),
    # markdown bold headers and capitalised verbs
    (
        "**Task:** pick up a cup\n**Plan:** grasp the handle of the cup with the gripper and lift it up\n**Actions:**\n"
        "1. Grasp(handle of the cup, gripper)\n2. Lift up(cup)",
        "pick up a cup",
        CUP,
    ),
    # prose before and after
    (
        "Sure! Here is a plan for you.\nPlan: grasp and pull\nActions:\n1. grasp(handle, gripper)\n2. pull(handle)\n\n"
        "I hope this helps!",
        "",
        HANDLE,
    ),
    # trailing prose after a closed action on the same line
    ("Plan: grasp and pull Actions: 1. grasp(handle, gripper) 2. pull(handle). This completes the task.", "", HANDLE),
    # quoted arguments and a quoted task
    (
        'Task: "pick up a cup"\nPlan: grasp the handle of the cup with the gripper and lift it up\nActions: '
        "1. grasp('handle of the cup', 'gripper') 2. lift up(\"cup\")",
        "pick up a cup",
        CUP,
    ),
    # a missing closing parenthesis
    ("Plan: grasp and pull\nActions:\n1. grasp(handle, gripper\n2. pull(handle)", "", HANDLE),
    # square brackets instead of parentheses
    ("Plan: grasp and pull\nActions: 1. grasp[handle, gripper] 2. pull[handle]", "", HANDLE),
    # no numbering, comma separated
    ("Plan: grasp and pull\nActions: grasp(handle, gripper), pull(handle)", "", HANDLE),
    # no numbering, semicolons
    ("Plan: grasp and pull\nActions: grasp(handle, gripper); pull(handle)", "", HANDLE),
    # "Action:" singular, "Plans:" plural, upper case
    (
        "TASK: pick up a cup\nPLANS: grasp the handle of the cup with the gripper and lift it up\nACTION: "
        "1. grasp(handle of the cup, gripper) 2. lift up(cup)",
        "pick up a cup",
        CUP,
    ),
    # "Plan with chain-of-thought:" header, Windows newlines, extra spaces
    (
        "Task:  pick up a cup\r\nPlan with chain-of-thought:   grasp the handle of the cup with the gripper "
        "and lift it up\r\nActions:\r\n1.   grasp( handle of the cup ,  gripper )\r\n2. lift   up(cup)",
        "pick up a cup",
        [Action("grasp", ["handle of the cup", "gripper"]), Action("lift up", ["cup"])],
    ),
    # actions without arguments
    (
        "Plan: turn and walk\nActions:\n1. turn left\n2. walk forward(2 meters)",
        "",
        [Action("turn left"), Action("walk forward", ["2 meters"])],
    ),
    # "Task description:" header and numbers without a space after the dot
    (
        "Task description: pick up a cup\nPlan: grasp the handle of the cup with the gripper and lift it up Actions: "
        "1.grasp(handle of the cup, gripper) 2.lift up(cup)",
        "pick up a cup",
        CUP,
    ),
    # full-width colon
    ("Plan：grasp and pull Actions：1. grasp(handle, gripper) 2. pull(handle)", "", HANDLE),
    # curly braces from the schema's own notation
    ("Plan: grasp and pull Actions: 1: {grasp}({handle}, {gripper}) 2: {pull}({handle})", "", HANDLE),
]


@pytest.mark.parametrize(("text", "task", "actions"), VARIANTS)
def test_messy_variants_parse(text, task, actions):
    plan = parse_plan(text)
    assert plan.task == task
    assert plan.actions == actions
    assert plan.plan  # every variant has a plan sentence


def test_plan_sentence_is_kept_without_trailing_separator():
    plan = parse_plan(VARIANTS[1][0])
    assert plan.plan == "grasp the handle with the gripper and pull the handle"


@pytest.mark.parametrize("text", [v[0] for v in VARIANTS])
def test_canonical_text_round_trips(text):
    plan = parse_plan(text)
    assert parse_plan(format_plan(plan)) == plan
    assert format_plan(parse_plan(format_plan(plan))) == format_plan(plan)


def test_format_matches_the_papers_schema():
    plan = Plan("pick up a cup", "grasp the handle of the cup with the gripper and lift it up", CUP)
    assert format_plan(plan) == (
        "Task: pick up a cup\nPlan: grasp the handle of the cup with the gripper and lift it up Actions: "
        "1. grasp(handle of the cup, gripper) 2. lift up(cup)"
    )
    assert Plan.from_dict(plan.to_dict()) == plan


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("Plan: grasp the handle and pull it", "no 'Actions:' section"),
        ("Plan: grasp\nActions:   \n", "'Actions:' section is empty"),
        ("Actions: 1. (handle) 2. pull(handle)", "has no verb"),
    ],
)
def test_unparseable_text_says_why(text, message):
    with pytest.raises(PlanParseError, match=message):
        parse_plan(text)


@pytest.mark.parametrize(
    "plan",
    [
        Plan("t", "p", []),
        Plan("t", "p", [Action("grasp", ["a, b"])]),
        Plan("t", "p", [Action("grasp", ["a(b)"])]),
        Plan("t", "first line\nsecond", [Action("grasp")]),
        Plan("t", "p Actions: sneaky", [Action("grasp")]),
    ],
)
def test_format_refuses_plans_that_would_not_parse_back(plan):
    with pytest.raises(ValueError):
        format_plan(plan)
