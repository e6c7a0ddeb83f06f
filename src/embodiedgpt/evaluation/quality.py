"""The quality study of Table 1 (appendix C): answers of several models rated 1-10 on five criteria, by people
through a rating sheet (CSV or a self-contained HTML form) or by an LLM judge, then aggregated into means with
95 % t-intervals. Raters see the answers anonymised (letters) and shuffled per item; the key stays with the
organiser."""

from __future__ import annotations

import base64
import csv
import html
import json
import math
import mimetypes
import random
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from embodiedgpt.fileio import read_json, read_jsonl, write_text_atomic


@dataclass(frozen=True)
class Criterion:
    key: str
    title: str
    higher_is_better: bool
    rubric: str


CRITERIA = (
    Criterion("object", "Object recognition", True, "Are the objects in the image identified correctly?"),
    Criterion(
        "spatial",
        "Spatial relationships",
        True,
        "Are the relative positions, orientations and distances of the objects described correctly?",
    ),
    Criterion(
        "redundancy",
        "Redundancy",
        False,
        "How much unnecessary or repeated information does the answer hold? (1 = concise, 10 = very redundant)",
    ),
    Criterion("reasonable", "Plan reasonability", True, "Is the plan logically coherent and appropriate for the goal?"),
    Criterion(
        "executable", "Plan executability", True, "Could the plan be carried out successfully in the real world?"
    ),
)
KEYS = tuple(c.key for c in CRITERIA)
SHEET_COLUMNS = ("rater", "item", "answer", *KEYS, "comment")


@dataclass
class QualityItem:
    item: str
    image: Path
    question: str
    answers: dict[str, str]  # model -> answer


@dataclass
class Rating:
    rater: str
    item: str
    model: str
    scores: dict[str, int]  # criterion key -> 1..10


def load_items(path: str | Path) -> list[QualityItem]:
    """A JSONL of {"item", "image", "question", "answers": {model: text}}; images relative to the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"quality items not found: {path}")
    items, seen = [], set()
    for where, row in read_jsonl(path, "'item', 'image', 'question' and 'answers'"):
        answers = row.get("answers")
        if not isinstance(answers, dict) or not answers or not all(isinstance(v, str) for v in answers.values()):
            raise ValueError(f"{where}: needs 'answers': {{model: text}} with at least one answer")
        item = str(row.get("item", where))
        if item in seen:
            raise ValueError(f"{where}: item {item!r} appears twice")
        seen.add(item)
        image = path.parent / str(row.get("image", ""))
        if not image.is_file():
            raise FileNotFoundError(f"{where}: image {image} not found")
        items.append(QualityItem(item, image, str(row.get("question", "")), dict(answers)))
    if not items:
        raise ValueError(f"{path} holds no items")
    return items


def shuffled_codes(items: Sequence[QualityItem], seed: int) -> dict[str, dict[str, str]]:
    """item -> answer letter -> model, in a seeded random order per item."""
    rng = random.Random(seed)
    key = {}
    for item in items:
        models = sorted(item.answers)
        rng.shuffle(models)
        key[item.item] = {chr(ord("A") + i): model for i, model in enumerate(models)}
    return key


def image_data_url(path: Path) -> str:
    """An image file as a data URL (inline in the rating form and in the judge's request)."""
    kind = mimetypes.guess_type(path.name)[0] or "image/png"
    return f"data:{kind};base64,{base64.b64encode(path.read_bytes()).decode()}"


def export_sheet(items: Sequence[QualityItem], out: str | Path, *, seed: int = 0) -> dict[str, Path]:
    """sheet.csv (one row per item and answer, score columns empty), sheet.html (the same as a form that saves a
    filled CSV), and key.json (letters -> models, for the organiser only)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    key = shuffled_codes(items, seed)
    rows = [
        {"rater": "", "item": item.item, "answer": code, **dict.fromkeys(KEYS, ""), "comment": ""}
        for item in items
        for code in key[item.item]
    ]
    with (out / "sheet.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, SHEET_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    write_text_atomic(out / "sheet.html", _form(items, key))
    write_text_atomic(out / "key.json", json.dumps({"seed": seed, "key": key}, indent=2) + "\n")
    return {"csv": out / "sheet.csv", "html": out / "sheet.html", "key": out / "key.json"}


def _form(items: Sequence[QualityItem], key: dict[str, dict[str, str]]) -> str:
    """A self-contained page: images inline, one 1-10 field per answer and criterion, a button that downloads the
    filled sheet as CSV (the columns of sheet.csv)."""
    head = "".join(f"<th title='{html.escape(c.rubric)}'>{html.escape(c.title)}</th>" for c in CRITERIA)
    blocks = []
    for item in items:
        answers = []
        for code, model in key[item.item].items():
            cells = "".join(
                f"<td><input type='number' min='1' max='10' required data-item='{html.escape(item.item)}' "
                f"data-answer='{code}' data-criterion='{c.key}'></td>"
                for c in CRITERIA
            )
            text = html.escape(item.answers[model]).replace("\n", "<br>")
            answers.append(f"<tr><th>{code}</th><td class='answer'>{text}</td>{cells}</tr>")
        blocks.append(
            f"<section><h2>Item {html.escape(item.item)}</h2><img src='{image_data_url(item.image)}' alt='item image'>"
            f"<p class='question'>{html.escape(item.question)}</p><table><tr><th></th><th>answer</th>{head}</tr>"
            f"{''.join(answers)}</table></section>"
        )
    rubric = "".join(
        f"<li><b>{html.escape(c.title)}</b> ({'higher' if c.higher_is_better else 'lower'} is better): "
        f"{html.escape(c.rubric)}</li>"
        for c in CRITERIA
    )
    columns = json.dumps(list(SHEET_COLUMNS))
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>EmbodiedGPT quality study</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}} img{{max-width:360px}}
table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:4px;vertical-align:top}}
td.answer{{max-width:420px}} input{{width:3.5em}}</style></head>
<body><h1>Rate the answers</h1><p>Score each answer from 1 to 10 on every criterion. The answers come from
different systems, in random order.</p><ul>{rubric}</ul>
<p><label>Your name or rater id: <input id="rater" style="width:14em"></label></p>
{"".join(blocks)}
<p><button id="save">Download ratings (CSV)</button> <span id="status"></span></p>
<script>
document.getElementById('save').onclick = () => {{
  const rater = document.getElementById('rater').value.trim();
  const inputs = [...document.querySelectorAll('input[data-item]')];
  const empty = inputs.filter(i => !i.checkValidity() || i.value === '');
  if (!rater || empty.length) {{
    document.getElementById('status').textContent = !rater ? 'enter a rater id' : empty.length + ' scores missing';
    return;
  }}
  const rows = new Map();
  for (const i of inputs) {{
    const id = i.dataset.item + '\\u0000' + i.dataset.answer;
    if (!rows.has(id)) rows.set(id, {{rater, item: i.dataset.item, answer: i.dataset.answer, comment: ''}});
    rows.get(id)[i.dataset.criterion] = i.value;
  }}
  const columns = {columns};
  const quote = v => '"' + String(v ?? '').replaceAll('"', '""') + '"';
  const text = [columns.join(',')].concat([...rows.values()].map(r => columns.map(c => quote(r[c])).join(',')));
  const link = document.createElement('a');
  link.href = URL.createObjectURL(new Blob([text.join('\\n') + '\\n'], {{type: 'text/csv'}}));
  link.download = 'ratings-' + rater + '.csv';
  link.click();
}};
</script></body></html>
"""


def _score(value: str, where: str, problems: list[str]) -> int | None:
    text = value.strip()
    if not text:
        problems.append(f"{where}: empty")
        return None
    try:
        number = float(text)
    except ValueError:
        problems.append(f"{where}: {text!r} is not a number")
        return None
    if number != int(number) or not 1 <= number <= 10:
        problems.append(f"{where}: {text!r} is not an integer from 1 to 10")
        return None
    return int(number)


def import_sheets(paths: Iterable[str | Path], key_path: str | Path) -> tuple[list[Rating], list[str]]:
    """Ratings from returned sheets (CSV, the columns of sheet.csv) and the problems found: a row with any bad or
    empty score is left out and named, never filled in."""
    data = read_json(key_path, "key file")
    key: dict[str, dict[str, str]] = data["key"] if isinstance(data, dict) and "key" in data else {}
    if not key:
        raise ValueError(f"{key_path}: not a key.json written by the sheet export")
    ratings, problems, seen = [], [], set()
    for path in map(Path, paths):
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            missing = set(SHEET_COLUMNS) - {"comment"} - set(reader.fieldnames or [])
            if missing:
                raise ValueError(f"{path}: columns {sorted(missing)} are missing; expected {list(SHEET_COLUMNS)}")
            for number, row in enumerate(reader, start=2):
                where = f"{path.name}:{number}"
                rater, item, code = row["rater"].strip(), row["item"].strip(), row["answer"].strip()
                model = key.get(item, {}).get(code)
                if not rater or model is None:
                    problems.append(f"{where}: {'no rater' if not rater else f'unknown item/answer {item}/{code}'}")
                    continue
                if (rater, item, code) in seen:
                    problems.append(f"{where}: {rater} rated {item}/{code} twice; the first rating is kept")
                    continue
                row_problems: list[str] = []
                scores = {k: _score(row[k], f"{where} {k}", row_problems) for k in KEYS}
                problems.extend(row_problems)
                if not row_problems:
                    seen.add((rater, item, code))
                    ratings.append(Rating(rater, item, model, {k: v for k, v in scores.items() if v is not None}))
    return ratings, problems


def t_quantile(df: int) -> float:
    from scipy.stats import t

    return float(t.ppf(0.975, df))


def aggregate(ratings: Sequence[Rating]) -> dict[str, dict[str, dict[str, float]]]:
    """model -> criterion -> {mean, low, high, n}: the mean and its 95 % t-interval over all ratings."""
    if not ratings:
        raise ValueError("no valid ratings to aggregate")
    table: dict[str, dict[str, dict[str, float]]] = {}
    for model in sorted({r.model for r in ratings}):
        table[model] = {}
        for criterion in KEYS:
            values = [r.scores[criterion] for r in ratings if r.model == model and criterion in r.scores]
            n = len(values)
            mean = sum(values) / n
            half = 0.0
            if n > 1:
                sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
                half = t_quantile(n - 1) * sd / math.sqrt(n)
            table[model][criterion] = {"mean": mean, "low": mean - half, "high": mean + half, "n": n}
    return table


def quality_table(table: dict[str, dict[str, dict[str, float]]]) -> str:
    """Table 1's layout: a row per model, a column per criterion, mean [95 % interval]."""
    arrows = {c.key: "↑" if c.higher_is_better else "↓" for c in CRITERIA}
    head = " | ".join(f"{c.title} ({arrows[c.key]})" for c in CRITERIA)
    lines = [f"| model | {head} |", "|---" * (len(CRITERIA) + 1) + "|"]
    for model, row in table.items():
        cells = " | ".join(f"{row[k]['mean']:.1f} [{row[k]['low']:.1f}, {row[k]['high']:.1f}]" for k in KEYS)
        lines.append(f"| {model} | {cells} |")
    return "\n".join(lines)


def quality_report(
    table: dict[str, dict[str, dict[str, float]]], ratings: Sequence[Rating], problems: Sequence[str], out: Path
) -> dict[str, Any]:
    """results.json, table.md and bars.png of an aggregated study."""
    from embodiedgpt.evaluation.metrics_report import write_report

    series = {m: {c.title: row[c.key]["mean"] for c in CRITERIA} for m, row in table.items()}
    errors = {m: {c.title: row[c.key]["high"] - row[c.key]["mean"] for c in CRITERIA} for m, row in table.items()}
    summary = {"table": table, "ratings": len(ratings), "problems": list(problems)}
    items = [{"rater": r.rater, "item": r.item, "model": r.model, **r.scores} for r in ratings]
    notes = [f"{len(ratings)} ratings; {len(problems)} problems (listed in results.json)"]
    chart = (list(series[next(iter(series))]), series, errors, "score (1-10)", 10.5)
    write_report(out, "Generation quality (appendix C criteria)", summary, items, quality_table(table), notes, chart)
    return summary
