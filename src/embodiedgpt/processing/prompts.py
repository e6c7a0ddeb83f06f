"""Prompt sets: the paper's prompts verbatim, plus paraphrases with the same meaning (the paper trains stage 3
with "a prompt set that has different instructions with the same meaning" to avoid overfitting).

Listings 1-3 are quoted from the paper exactly, typos included ("accroding", "therefor"), because the released
data was generated with them. `pick` chooses a paraphrase deterministically from an index, so a dataset gives each
example its own phrasing while staying reproducible.
"""

from __future__ import annotations

from collections.abc import Sequence

# Listing 1: the chain-of-thought pre-training prompt (stage 3).
COT_PRETRAIN_PROMPT = (
    "Watch this video, identify the actions and devise a plan using chain-of-thought. "
    "Extract detailed actions using this schema:\n"
    'Task: {"task description"}\n'
    "Plan: {\"plan with chain-of-thought\"} Actions: {{\"number\"}: {'verb'}({'noun'})}."
)

COT_PROMPTS: tuple[str, ...] = (
    COT_PRETRAIN_PROMPT,
    "Look at this video, recognise what is being done and write a step-by-step plan with chain-of-thought. "
    "Answer in this schema:\n"
    'Task: {"task description"}\n'
    "Plan: {\"plan with chain-of-thought\"} Actions: {{\"number\"}: {'verb'}({'noun'})}.",
    "Observe the video, work out the task being performed and reason out a plan step by step. "
    "Then list the actions in this format:\n"
    'Task: {"task description"}\n'
    "Plan: {\"plan with chain-of-thought\"} Actions: {{\"number\"}: {'verb'}({'noun'})}.",
    "From this video, infer the task, think through how to accomplish it, and extract the detailed actions "
    "following this schema:\n"
    'Task: {"task description"}\n'
    "Plan: {\"plan with chain-of-thought\"} Actions: {{\"number\"}: {'verb'}({'noun'})}.",
    "Study the clip, identify the actions in it and devise a chain-of-thought plan. "
    "Write the result with this schema:\n"
    'Task: {"task description"}\n'
    "Plan: {\"plan with chain-of-thought\"} Actions: {{\"number\"}: {'verb'}({'noun'})}.",
)

# Section 3: planning posed as VQA, "how to do the task that + original caption".
PLAN_QUESTION_TEMPLATE = "How to do the task that {caption}"
# what the LLM reads in place of a question that only the Embodied-former reads (a source's former_only share)
FORMER_ONLY_PROMPT = "Answer the question."

# Listing 2: the prompt used to create EgoCOT with an LLM (its few-shot example included).
EGOCOT_PROMPT = (
    "You need to generate plans with chain of thought for each task, and then extract  detailed actions "
    "(collocation of nouns and verbs) from the plan. \n"
    "The action can be of the following form:\n"
    "[action_name], eg., turn left;\n"
    "[action_name] argument1, eg., pick up(apple);\n"
    "[action_name] argument1 argument2, eg., put(apple, table)\n"
    "Task: pick up a cup on the table\n"
    "plans: grasp the handle of the cup with the gripper and lift it up\n"
    "Actions:\n"
    "1. grasp(handle of the cup, gripper)\n"
    "2. lift up(cup)"
)

# Listing 3: the prompt used to create EgoVQA.
EGOVQA_PROMPT = (
    "Please ask some questions accroding to the verbs and nouns in the sentence. \n"
    'For example, in this sentence "a man is picking up a cup", the verb is picking up and the noun is cup, '
    'therefor questions can be "what is the object the man is picking up?" or "what operation is performed on '
    'the cup?". \n'
    "Then You need to give the answer.\n"
    "\n"
    "input: a man is picking up a cup\n"
    "question: What is the object the man is picking up\n"
    "answer: The cup"
)

CAPTION_PROMPTS: tuple[str, ...] = (
    "Describe this image.",
    "Write a short description of this image.",
    "What does this image show? Answer briefly.",
    "Give a one-sentence caption for this image.",
    "Briefly describe the scene in this image.",
)

VIDEO_CAPTION_PROMPTS: tuple[str, ...] = (
    "Describe this video.",
    "Write a short description of what happens in this video.",
    "What is happening in this video? Answer briefly.",
    "Give a one-sentence caption for this video.",
)

VQA_PROMPTS: tuple[str, ...] = (
    "{question}",
    "Answer the question about this image: {question}",
    "Question: {question} Short answer:",
    "Look at the image and answer: {question}",
)

# Appendix D: prompts that direct the model to the visual content.
GROUNDING_PREFIXES: dict[str, str] = {
    "image": "In the scene shown in this image, ",
    "video": "In the scene shown in this video, ",
}


def pick(prompts: Sequence[str], index: int) -> str:
    """The paraphrase for example `index` (cycling), so phrasing varies per example yet reproducibly."""
    if not prompts:
        raise ValueError("prompt set is empty")
    return prompts[index % len(prompts)]


def grounded(question: str, modality: str = "image") -> str:
    """Prefix a question with the appendix's visual-grounding phrase ("In the scene shown in this image, ...")."""
    if modality not in GROUNDING_PREFIXES:
        raise ValueError(f"modality must be one of {sorted(GROUNDING_PREFIXES)}, got {modality!r}")
    question = question.strip()
    if not question:
        raise ValueError("question is empty")
    return GROUNDING_PREFIXES[modality] + question[0].lower() + question[1:]


def plan_question(caption: str) -> str:
    """The planning question of section 3 for a caption such as "C opens a drawer"."""
    caption = caption.strip().rstrip(".")
    if not caption:
        raise ValueError("caption is empty")
    return PLAN_QUESTION_TEMPLATE.format(caption=caption[0].lower() + caption[1:]) + "?"
