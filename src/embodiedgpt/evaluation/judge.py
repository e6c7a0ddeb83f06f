"""An LLM judge for the quality study: any OpenAI-compatible endpoint, the appendix C rubric as its prompt, one
request per answer (the image inline, the answer anonymised), a JSON reply of five 1-10 scores. Replies are cached
(a rerun resumes) and kept raw; a reply that is not exactly such JSON is reported as malformed and left out,
never guessed."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from embodiedgpt.evaluation.quality import CRITERIA, KEYS, QualityItem, Rating, image_data_url
from embodiedgpt.fileio import write_text_atomic
from embodiedgpt.llm_client import ChatBackend, LLMError, SampleCache, Sampler, Sampling

JUDGE_SAMPLING = Sampling(temperature=0.0, top_p=1.0, num_samples=1, max_tokens=200)
RUBRIC = (
    "You rate one answer of a vision-language assistant about the image shown. Score it from 1 to 10 on each "
    "criterion:\n"
    + "\n".join(
        f'- "{c.key}": {c.title}. {c.rubric} ({"higher" if c.higher_is_better else "lower"} is better)'
        for c in CRITERIA
    )
    + "\nReply with one JSON object and nothing else, e.g. "
    + json.dumps(dict(zip(KEYS, (7, 6, 3, 8, 7), strict=True)))
    + ". Every value must be an integer from 1 to 10."
)
_OBJECT = re.compile(r"\{.*\}", re.DOTALL)


class MalformedScores(ValueError):
    """The judge's reply is not the five integer scores asked for."""


def parse_scores(reply: str) -> dict[str, int]:
    """The five scores of a reply (a JSON object, optionally inside a code fence); MalformedScores otherwise."""
    found = _OBJECT.search(reply)
    if found is None:
        raise MalformedScores("no JSON object in the reply")
    try:
        data = json.loads(found.group(0))
    except json.JSONDecodeError as error:
        raise MalformedScores(f"not valid JSON: {error}") from error
    if not isinstance(data, dict):
        raise MalformedScores("the JSON is not an object")
    missing = [k for k in KEYS if k not in data]
    if missing:
        raise MalformedScores(f"missing scores for {missing}")
    scores = {}
    for key in KEYS:
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 10:
            raise MalformedScores(f"{key}={value!r} is not an integer from 1 to 10")
        scores[key] = value
    return scores


def judge_messages(item: QualityItem, answer: str) -> list[dict]:
    url = image_data_url(item.image)
    text = f"Question or task: {item.question or '(describe the image)'}\n\nAnswer to rate:\n{answer}"
    return [
        {"role": "system", "content": RUBRIC},
        {"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}}, {"type": "text", "text": text}]},
    ]


@dataclass
class Judgement:
    item: str
    model: str
    reply: str  # the raw reply, or the request error
    scores: dict[str, int] | None
    problem: str = ""


def judge(
    items: Sequence[QualityItem], backend: ChatBackend, cache: SampleCache, *, concurrency: int = 4
) -> list[Judgement]:
    """A judgement per item and model answer, in order; failed requests and malformed replies carry a problem."""
    jobs = [(item, model) for item in items for model in sorted(item.answers)]
    sampler = Sampler(backend, cache, JUDGE_SAMPLING, concurrency=concurrency)
    replies = sampler.samples([judge_messages(item, item.answers[model]) for item, model in jobs])
    out = []
    for (item, model), (reply,) in zip(jobs, replies, strict=True):
        if isinstance(reply, LLMError):
            out.append(Judgement(item.item, model, str(reply), None, f"request failed: {reply}"))
            continue
        try:
            out.append(Judgement(item.item, model, reply, parse_scores(reply)))
        except MalformedScores as error:
            out.append(Judgement(item.item, model, reply, None, f"malformed scores: {error}"))
    return out


def ratings_of(judgements: Sequence[Judgement], judge_name: str) -> tuple[list[Rating], list[str]]:
    ratings = [Rating(judge_name, j.item, j.model, j.scores) for j in judgements if j.scores is not None]
    problems = [f"{j.item}/{j.model}: {j.problem}" for j in judgements if j.problem]
    return ratings, problems


def write_judgements(judgements: Sequence[Judgement], path: Path) -> None:
    """The judge's raw replies, one JSON line per answer, with the parsed scores or the problem."""
    lines = [json.dumps(asdict(j), ensure_ascii=False) + "\n" for j in judgements]
    write_text_atomic(path, "".join(lines))
