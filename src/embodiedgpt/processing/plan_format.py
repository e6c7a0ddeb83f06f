"""Chain-of-thought plan text <-> structured plans.

The canonical text is the paper's schema (Listing 1):

    Task: open the drawer
    Plan: grasp the handle with the gripper and pull it Actions: 1. grasp(handle, gripper) 2. pull(handle)

`parse_plan` also reads what LLMs write instead: `plans:`/`actions:` in any case, markdown bold, numbering as
"1.", "1)", "(1)", "1:", "Step 1:", bullets, one action per line or all inline, missing or unclosed
parentheses, quoted arguments, prose before, between and after the sections. What it cannot read raises
`PlanParseError` with the reason and the offending text.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any


class PlanParseError(ValueError):
    """The text holds no readable plan; the message says which part could not be parsed."""


@dataclass
class Action:
    verb: str
    args: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.verb = self.verb.lower()  # verbs compare case-insensitively ("Grasp" == "grasp")

    def __str__(self) -> str:
        return f"{self.verb}({', '.join(self.args)})" if self.args else self.verb


@dataclass
class Plan:
    task: str = ""
    plan: str = ""
    actions: list[Action] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "plan": self.plan,
            "actions": [{"verb": a.verb, "args": a.args} for a in self.actions],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Plan:
        actions = [Action(str(a["verb"]), [str(x) for x in a.get("args", [])]) for a in data.get("actions", [])]
        return cls(str(data.get("task", "")), str(data.get("plan", "")), actions)


_HEADER = re.compile(
    r"(?im)(?:^|(?<=[\s;.,]))(?P<name>task(?:\s+description)?|plans?(?:\s+with\s+chain[- ]of[- ]thoughts?)?"
    r"|actions?(?:\s+(?:list|sequence))?|steps)\s*[:：]"
)
_NUMBERED = re.compile(r"(?:^|(?<=[\s;,]))(?:\(?\d{1,2}[.):]|step\s*\d{1,2}\s*[:.)]?)(?=\s*[A-Za-z\"'])", re.I)
_BULLET = re.compile(r"(?m)^\s*[-*•]\s+")
_ITEM = re.compile(r"^(?P<verb>[^()\[\]]+?)\s*[(\[](?P<args>[^)\]]*)[)\]]?")
_QUOTES = "\"'`“”‘’"


def _clean(text: str) -> str:
    text = text.replace("\r\n", "\n").replace("**", "").replace("__", "")
    text = re.sub(r"\{([^{}\n]*)\}", r"\1", text)  # the schema's own braces: {grasp}({handle}) -> grasp(handle)
    return re.sub(r"[ \t]+", " ", text)


def _strip_value(text: str) -> str:
    text = " ".join(text.split())
    return text.strip(" ;,").strip(_QUOTES + "{}").strip(" ;,")


def _sections(text: str) -> dict[str, str]:
    found: dict[str, str] = {}
    matches = list(_HEADER.finditer(text))
    for i, match in enumerate(matches):
        end = matches[i + 1].start() if i + 1 < len(matches) else len(text)
        name = match.group("name").lower()
        key = "task" if name.startswith("task") else "plan" if name.startswith("plan") else "actions"
        found.setdefault(key, text[match.end() : end])
    return found


def _split_items(body: str) -> list[str]:
    numbered = list(_NUMBERED.finditer(body))
    if numbered:
        ends = [m.start() for m in numbered[1:]] + [len(body)]
        before = body[: numbered[0].start()]  # kept so that an unreadable first item is reported, not dropped
        return [before] + [body[m.end() : end] for m, end in zip(numbered, ends, strict=True)]
    if _BULLET.search(body):
        return [part for part in _BULLET.split(body) if part.strip()]
    lines = [line for line in re.split(r"[\n;]", body) if line.strip()]
    if len(lines) == 1:  # "grasp(handle), pull(handle)": split at commas outside parentheses
        lines = re.split(r"(?<=[)\]])\s*,\s*", lines[0])
    with_parentheses = [line for line in lines if re.search(r"[(\[]", line)]
    return with_parentheses or lines


def _parse_item(item: str) -> Action:
    item = item.strip()
    match = _ITEM.match(item)
    if match:
        verb = match.group("verb")
        args = [_strip_value(a) for a in match.group("args").split(",")]
        args = [a for a in args if a]
    else:
        verb, args = item.split("\n", 1)[0], []
    verb = _strip_value(verb).rstrip(".:").lower()
    if not re.search(r"[a-z]", verb) or re.search(r"[()\[\]]", verb):
        raise PlanParseError(f"action {item!r} has no verb")
    return Action(verb, args)


def parse_plan(text: str) -> Plan:
    """Read a plan in the paper's schema (or an LLM's messy version of it) into a `Plan`."""
    if not isinstance(text, str) or not text.strip():
        raise PlanParseError("plan text is empty")
    sections = _sections(_clean(text))
    body = sections.get("actions")
    if body is None:
        raise PlanParseError(f"no 'Actions:' section found in {text[:200]!r}")
    items = [item for item in _split_items(body) if item.strip(" .\n")]
    if not items:
        raise PlanParseError(f"the 'Actions:' section is empty in {text[:200]!r}")
    actions = [_parse_item(item) for item in items]
    return Plan(_strip_value(sections.get("task", "")), _strip_value(sections.get("plan", "")), actions)


def _check_field(value: str, what: str) -> None:
    if _HEADER.search(value) or "\n" in value:
        raise ValueError(f"{what} {value!r} contains a line break or a section header; it would not parse back")


def format_plan(plan: Plan, *, include_task: bool = True) -> str:
    """The canonical text of a plan; `parse_plan(format_plan(p)) == p` for every plan it accepts."""
    if not plan.actions:
        raise ValueError("a plan needs at least one action")
    numbered = []
    for number, action in enumerate(plan.actions, start=1):
        for part in (action.verb, *action.args):
            if not part or re.search(r"[(),\[\]{}\n]", part) or part != _strip_value(part):
                raise ValueError(f"action part {part!r} is empty or holds a bracket, comma or edge punctuation")
        numbered.append(f"{number}. {action}")
    _check_field(plan.plan, "plan")
    lines = []
    if include_task:
        _check_field(plan.task, "task")
        lines.append(f"Task: {plan.task}")
    lines.append(f"Plan: {plan.plan} Actions: " + " ".join(numbered))
    return "\n".join(lines)


def try_parse_plan(text: str) -> tuple[Plan | None, str | None]:
    """(the parsed plan, None), or (None, why it did not parse): for callers that report instead of failing."""
    try:
        return parse_plan(text), None
    except PlanParseError as error:
        return None, str(error)
