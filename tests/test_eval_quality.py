"""The quality study: the rating-sheet round trip, aggregation with 95 % intervals, and the LLM judge against a
local OpenAI-protocol server with scripted replies."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from chat_server import ScriptedServer
from embodiedgpt.evaluation.judge import MalformedScores, judge, parse_scores, ratings_of, write_judgements
from embodiedgpt.evaluation.quality import (
    KEYS,
    aggregate,
    export_sheet,
    import_sheets,
    load_items,
    quality_report,
)
from embodiedgpt.llm_client import OpenAIChatBackend, SampleCache

MODELS = ("embodiedgpt", "llava-7b", "minigpt4")


@pytest.fixture
def answers(tmp_path):
    rows = []
    for i in range(6):
        Image.fromarray(np.full((16, 16, 3), 40 * i, np.uint8)).save(tmp_path / f"scene{i}.png")
        rows.append(
            {
                "item": f"q{i}",
                "image": f"scene{i}.png",
                "question": f"Plan task {i}.",
                "answers": {m: f"answer {i} number {j}" for j, m in enumerate(MODELS)},
            }
        )
    path = tmp_path / "answers.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def fill(sheet, out, rater, score_of, key):
    with sheet.open() as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        model = key[row["item"]][row["answer"]]
        row.update({"rater": rater, **{k: str(score_of(model, k)) for k in KEYS}})
    with out.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return out


def test_sheet_is_anonymised_and_shuffled_and_round_trips(answers, tmp_path):
    written = export_sheet(load_items(answers), tmp_path / "sheet", seed=3)
    page, table = written["html"].read_text(), written["csv"].read_text()
    assert all(m not in table for m in MODELS)
    assert "data:image/png;base64," in page and "Download ratings (CSV)" in page
    key = json.loads(written["key"].read_text())["key"]
    orders = {tuple(key[item][code] for code in sorted(key[item])) for item in key}
    assert len(orders) > 1  # not the same order for every item
    base = {"embodiedgpt": 8, "llava-7b": 7, "minigpt4": 5}
    sheets = [
        fill(written["csv"], tmp_path / f"r{r}.csv", f"rater{r}", lambda m, k, r=r: base[m] + r - 1, key)
        for r in range(3)
    ]
    ratings, problems = import_sheets(sheets, written["key"])
    assert not problems and len(ratings) == 3 * 6 * 3
    table = aggregate(ratings)
    cell = table["embodiedgpt"]["object"]
    # 18 ratings: six each of 7, 8, 9 -> mean 8, sd sqrt(12/17), t(17) = 2.1098
    half = 2.109816 * np.sqrt(12 / 17) / np.sqrt(18)
    assert cell["mean"] == pytest.approx(8) and cell["n"] == 18
    assert (cell["low"], cell["high"]) == pytest.approx((8 - half, 8 + half), abs=1e-4)
    summary = quality_report(table, ratings, problems, tmp_path / "report")
    assert summary["ratings"] == 54
    text = (tmp_path / "report" / "table.md").read_text()
    assert "Redundancy (↓)" in text and "| embodiedgpt | 8.0 [" in text
    assert (tmp_path / "report" / "bars.png").stat().st_size > 1000


def test_bad_sheet_scores_are_reported_not_filled_in(answers, tmp_path):
    written = export_sheet(load_items(answers), tmp_path / "sheet")
    key = json.loads(written["key"].read_text())["key"]
    sheet = fill(written["csv"], tmp_path / "r.csv", "ann", lambda m, k: 5, key)
    rows = list(csv.DictReader(sheet.open()))
    rows[0]["object"], rows[1]["spatial"], rows[2]["redundancy"] = "11", "", "good"
    rows.append(dict(rows[3]))  # the same answer rated twice
    with sheet.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    ratings, problems = import_sheets([sheet], written["key"])
    assert len(ratings) == 18 - 3
    assert any("'11' is not an integer from 1 to 10" in p for p in problems)
    assert any("spatial: empty" in p for p in problems) and any("'good' is not a number" in p for p in problems)
    assert any("twice" in p for p in problems)
    bad = tmp_path / "bad.csv"
    bad.write_text("rater,item\nx,q0\n")
    with pytest.raises(ValueError, match="columns"):
        import_sheets([bad], written["key"])


def test_judge_scores_are_parsed_strictly():
    good = parse_scores(
        'Here: ```json\n{"object": 8, "spatial": 7, "redundancy": 2, "reasonable": 9, "executable": 8}```'
    )
    assert good == {"object": 8, "spatial": 7, "redundancy": 2, "reasonable": 9, "executable": 8}
    for reply, message in [
        ("The answer is good, 8/10.", "no JSON object"),
        ('{"object": 8, "spatial": 7}', "missing scores"),
        ('{"object": 11, "spatial": 7, "redundancy": 2, "reasonable": 9, "executable": 8}', "object=11"),
        ('{"object": 7.5, "spatial": 7, "redundancy": 2, "reasonable": 9, "executable": 8}', "object=7.5"),
        ('{"object": "8", "spatial": 7, "redundancy": 2, "reasonable": 9, "executable": 8}', "object='8'"),
    ]:
        with pytest.raises(MalformedScores, match=message):
            parse_scores(reply)


def test_judge_against_a_local_server_reports_malformed_replies_and_resumes(answers, tmp_path):
    items = load_items(answers)[:2]
    server = ScriptedServer()
    valid = json.dumps(dict(zip(KEYS, (8, 7, 3, 9, 8), strict=True)))
    server.script = [valid, "I think it is an 8.", valid, '{"object": 12}', valid, valid]
    try:
        backend = OpenAIChatBackend(server.url, "judge-1", max_retries=0)
        cache = SampleCache(tmp_path / "cache")
        judgements = judge(items, backend, cache, concurrency=1)
        assert server.requests == 6
        body = server.bodies[0]
        assert body["messages"][0]["role"] == "system" and "Redundancy" in body["messages"][0]["content"]
        parts = body["messages"][1]["content"]
        assert parts[0]["image_url"]["url"].startswith("data:image/png;base64,")
        assert not any(m in json.dumps(body) for m in MODELS)  # the judge never sees which model answered
        ratings, problems = ratings_of(judgements, "judge-1")
        assert len(ratings) == 4 and len(problems) == 2
        assert all("malformed scores" in p for p in problems)
        write_judgements(judgements, tmp_path / "raw.jsonl")
        raw = [json.loads(line) for line in (tmp_path / "raw.jsonl").read_text().splitlines()]
        assert "I think it is an 8." in [r["reply"] for r in raw]
        again = judge(items, backend, cache, concurrency=1)  # every reply is cached: no new request
        assert server.requests == 6 and [j.reply for j in again] == [j.reply for j in judgements]
    finally:
        server.close()
