import pytest

from embodiedgpt.processing import prompts


def test_listing_1_is_verbatim():
    assert prompts.COT_PRETRAIN_PROMPT.splitlines() == [
        "Watch this video, identify the actions and devise a plan using chain-of-thought. Extract detailed actions "
        "using this schema:",
        'Task: {"task description"}',
        "Plan: {\"plan with chain-of-thought\"} Actions: {{\"number\"}: {'verb'}({'noun'})}.",
    ]
    assert prompts.COT_PROMPTS[0] == prompts.COT_PRETRAIN_PROMPT


def test_paraphrases_keep_the_schema_and_differ_in_wording():
    assert len(set(prompts.COT_PROMPTS)) == len(prompts.COT_PROMPTS) >= 5
    for prompt in prompts.COT_PROMPTS:
        assert prompt.endswith(
            'Task: {"task description"}\nPlan: {"plan with chain-of-thought"} Actions: '
            "{{\"number\"}: {'verb'}({'noun'})}."
        )


def test_listings_2_and_3_are_verbatim_with_their_few_shot_examples():
    assert prompts.EGOCOT_PROMPT.startswith("You need to generate plans with chain of thought for each task")
    assert prompts.EGOCOT_PROMPT.endswith("Actions:\n1. grasp(handle of the cup, gripper)\n2. lift up(cup)")
    assert "accroding" in prompts.EGOVQA_PROMPT and "therefor" in prompts.EGOVQA_PROMPT  # the paper's spelling
    assert prompts.EGOVQA_PROMPT.endswith("question: What is the object the man is picking up\nanswer: The cup")
    assert len(prompts.EGOCOT_PROMPT.splitlines()) == 10 and len(prompts.EGOVQA_PROMPT.splitlines()) == 7


def test_pick_cycles_reproducibly():
    assert [prompts.pick(prompts.CAPTION_PROMPTS, i) for i in range(6)][5] == prompts.CAPTION_PROMPTS[0]
    with pytest.raises(ValueError, match="empty"):
        prompts.pick((), 0)


def test_grounding_and_plan_question():
    assert prompts.grounded("What is on the table?") == "In the scene shown in this image, what is on the table?"
    assert prompts.grounded("Where is the cup", "video").startswith("In the scene shown in this video, where")
    assert prompts.plan_question("C opens a drawer.") == "How to do the task that c opens a drawer?"
    with pytest.raises(ValueError, match="modality"):
        prompts.grounded("x", "audio")
    with pytest.raises(ValueError, match="empty"):
        prompts.plan_question("  ")
