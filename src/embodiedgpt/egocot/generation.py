"""What is asked of the LLM for each caption (Listings 2 and 3, verbatim) and how its replies are read."""

from __future__ import annotations

import re

from embodiedgpt.llm_client import Messages, user_message
from embodiedgpt.processing.plan_format import Plan, PlanParseError, parse_plan
from embodiedgpt.processing.prompts import EGOCOT_PROMPT, EGOVQA_PROMPT

PROMPT_VERSION = "listing2-listing3-v1"
_QA = re.compile(r"question\s*\d*\s*[:：]\s*(?P<q>.+?)\s*\n+\s*(?:\d+[.)]\s*)?answer\s*\d*\s*[:：]\s*(?P<a>.+)", re.I)


def egocot_request(caption: str) -> Messages:
    """Listing 2 with its few-shot example, then the caption as the next task."""
    return user_message(f"{EGOCOT_PROMPT}\n\nTask: {caption}\n")


def egovqa_request(caption: str) -> Messages:
    return user_message(f"{EGOVQA_PROMPT}\n\ninput: {caption}\n")


def parse_cot(text: str, caption: str) -> Plan:
    """The plan in one reply; the task is the caption when the reply does not repeat it."""
    plan = parse_plan(text)
    if not plan.plan:
        raise PlanParseError(f"no 'plans:' text in {text[:200]!r}")
    return Plan(plan.task or caption, plan.plan, plan.actions)


def parse_qa(text: str) -> list[tuple[str, str]]:
    """Every "question: ... / answer: ..." pair in one reply, in order."""
    pairs = []
    for match in _QA.finditer(text):
        question = match.group("q").strip().rstrip("?") + "?"
        answer = match.group("a").strip().splitlines()[0].strip()
        if question != "?" and answer:
            pairs.append((question, answer))
    if not pairs:
        raise ValueError(f"no question/answer pair in {text[:200]!r}")
    return pairs
