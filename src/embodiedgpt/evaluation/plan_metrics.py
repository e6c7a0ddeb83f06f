"""Planning metrics: does the generated text parse as a plan, and how well do its actions match the reference's.

Actions compare as (verb, argument) pairs: `grasp(handle, gripper)` gives (grasp, handle) and (grasp, gripper), an
action without arguments (verb, ""). Precision, recall and F1 count pairs as multisets; arguments compare in lower
case without leading articles. Exact match asks for the same action sequence, in order.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from embodiedgpt.processing.plan_format import Plan, PlanParseError, parse_plan

_ARTICLE = re.compile(r"^(?:the|a|an)\s+", re.IGNORECASE)


def _argument(text: str) -> str:
    return _ARTICLE.sub("", " ".join(text.lower().split()))


def action_pairs(plan: Plan) -> Counter[tuple[str, str]]:
    pairs: Counter[tuple[str, str]] = Counter()
    for action in plan.actions:
        for argument in action.args or [""]:
            pairs[(action.verb, _argument(argument))] += 1
    return pairs


def _sequence(plan: Plan) -> list[tuple[str, tuple[str, ...]]]:
    return [(a.verb, tuple(_argument(x) for x in a.args)) for a in plan.actions]


@dataclass
class PlanScore:
    parsed: bool
    matched: int  # (verb, argument) pairs in both
    predicted: int
    expected: int
    exact: bool
    task_correct: bool = False  # parsed, and its task is the reference's (case, spaces and a final "." aside)
    error: str = ""

    @property
    def precision(self) -> float:
        return self.matched / self.predicted if self.predicted else 0.0

    @property
    def recall(self) -> float:
        return self.matched / self.expected if self.expected else 0.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "precision": self.precision, "recall": self.recall, "f1": self.f1}


def score_plan(generated: str, reference: str | Plan) -> PlanScore:
    """One generated plan against its reference (a plan text or a parsed Plan)."""
    expected = parse_plan(reference) if isinstance(reference, str) else reference
    want = action_pairs(expected)
    try:
        got = parse_plan(generated)
    except PlanParseError as error:
        return PlanScore(False, 0, 0, sum(want.values()), False, error=str(error))
    have = action_pairs(got)
    matched = sum((have & want).values())
    exact, same_task = _sequence(got) == _sequence(expected), _task(got) == _task(expected)
    return PlanScore(True, matched, sum(have.values()), sum(want.values()), exact, same_task)


def _task(plan: Plan) -> str:
    return plan.task.strip().lower().rstrip(".")


def summarise_plans(scores: Sequence[PlanScore]) -> dict[str, float]:
    """Parse rate, micro-averaged pair precision / recall / F1 (over all pairs), mean F1, exact-match rate and the
    share of plans that name the reference's task."""
    if not scores:
        raise ValueError("no plans to summarise")
    total = PlanScore(
        True, sum(s.matched for s in scores), sum(s.predicted for s in scores), sum(s.expected for s in scores), False
    )
    count = len(scores)
    return {
        "count": count,
        "parse_rate": sum(s.parsed for s in scores) / count,
        "precision": total.precision,
        "recall": total.recall,
        "f1": total.f1,
        "mean_f1": sum(s.f1 for s in scores) / count,
        "exact_match": sum(s.exact for s in scores) / count,
        "task_accuracy": sum(s.task_correct for s in scores) / count,
    }


def summarise_by_task(references: Sequence[Plan], scores: Sequence[PlanScore]) -> dict[str, dict[str, float]]:
    """`summarise_plans` per reference task, in the tasks' sorted order."""
    tasks = sorted({ref.task for ref in references})
    return {
        task: summarise_plans([s for ref, s in zip(references, scores, strict=True) if ref.task == task])
        for task in tasks
    }
