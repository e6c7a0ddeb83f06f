"""VQA accuracy as the VQA challenge defines it, and exact match for EgoVQA.

An answer is normalised (lower case, punctuation rules, number words to digits, articles dropped, common
contractions restored); its accuracy is the mean, over the ten leave-one-out subsets of the human answers, of
min(#humans in the subset who gave it / 3, 1). With fewer human answers the same average runs over what there is.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from embodiedgpt.fileio import read_json

NUMBERS = {
    w: str(i)
    for i, w in enumerate(["none", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten"])
}
ARTICLES = {"a", "an", "the"}
CONTRACTIONS = {
    word.replace("'", ""): word
    for word in [
        "aren't",
        "can't",
        "couldn't",
        "didn't",
        "doesn't",
        "don't",
        "hadn't",
        "hasn't",
        "haven't",
        "isn't",
        "mightn't",
        "mustn't",
        "shouldn't",
        "wasn't",
        "weren't",
        "won't",
        "wouldn't",
        "i'd",
        "i'll",
        "i'm",
        "i've",
        "it's",
        "let's",
        "she's",
        "he's",
        "that's",
        "there's",
        "they're",
        "they've",
        "we're",
        "we've",
        "what's",
        "where's",
        "who's",
        "you're",
        "you've",
        "y'all",
        "ma'am",
        "o'clock",
    ]
}
PUNCTUATION = [";", "/", "[", "]", '"', "{", "}", "(", ")", "=", "+", "\\", "_", "-", ">", "<", "@", "`", ",", "?", "!"]
_DIGIT_COMMA = re.compile(r"(\d)(,)(\d)")
_LONE_PERIOD = re.compile(r"(?<!\d)\.(?!\d)")


def normalize_answer(answer: str) -> str:
    """The challenge's normalisation: "Two dogs." -> "2 dogs", "the red one" -> "red 1", "dont" -> "don't"."""
    text = answer.replace("\n", " ").replace("\t", " ").strip().lower()
    for mark in PUNCTUATION:
        if f"{mark} " in text or f" {mark}" in text or _DIGIT_COMMA.search(text):
            text = text.replace(mark, "")
        else:
            text = text.replace(mark, " ")
    text = _LONE_PERIOD.sub("", text)
    words = []
    for word in text.split():
        word = NUMBERS.get(word, word)
        if word not in ARTICLES:
            words.append(CONTRACTIONS.get(word, word))
    return " ".join(words)


def vqa_accuracy(prediction: str, answers: Sequence[str]) -> float:
    """The leave-one-out VQA accuracy of `prediction` against the human `answers`."""
    if not answers:
        raise ValueError("VQA accuracy needs at least one human answer")
    got = normalize_answer(prediction)
    given = [normalize_answer(a) for a in answers]
    if len(given) == 1:
        return float(got == given[0])
    scores = []
    for left_out in range(len(given)):
        matches = sum(1 for i, a in enumerate(given) if i != left_out and a == got)
        scores.append(min(1.0, matches / 3))
    return sum(scores) / len(scores)


def exact_match(prediction: str, reference: str) -> float:
    """EgoVQA: 1 when the normalised answers are equal."""
    return float(normalize_answer(prediction) == normalize_answer(reference))


@dataclass
class VQAQuestion:
    question_id: Any
    image_id: Any
    question: str
    answers: list[str]
    answer_type: str = ""


def load_vqa(questions: str | Path, annotations: str | Path) -> list[VQAQuestion]:
    """VQA v2 files: {"questions": [...]} and {"annotations": [{"question_id", "answers": [{"answer"}]}]}."""
    q = read_json(questions, "VQA questions file")
    a = read_json(annotations, "VQA annotations file")
    if not isinstance(q, dict) or not isinstance(q.get("questions"), list):
        raise ValueError(f"{questions}: expected {{'questions': [...]}}")
    if not isinstance(a, dict) or not isinstance(a.get("annotations"), list):
        raise ValueError(f"{annotations}: expected {{'annotations': [...]}}")
    by_id = {row.get("question_id"): row for row in a["annotations"] if isinstance(row, dict)}
    out = []
    for index, row in enumerate(q["questions"]):
        if not isinstance(row, dict) or not isinstance(row.get("question"), str):
            raise ValueError(f"{questions}: question {index} needs 'question_id', 'image_id' and 'question'")
        annotation = by_id.get(row.get("question_id"))
        if annotation is None:
            raise ValueError(f"{annotations}: no annotation for question_id {row.get('question_id')}")
        answers = [str(x["answer"]) for x in annotation.get("answers", []) if isinstance(x, dict) and "answer" in x]
        if not answers:
            raise ValueError(f"{annotations}: question_id {row['question_id']} has no answers")
        out.append(
            VQAQuestion(
                row["question_id"], row["image_id"], row["question"], answers, annotation.get("answer_type", "")
            )
        )
    return out
