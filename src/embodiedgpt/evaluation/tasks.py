"""The evaluations end to end: generate with each model (resumably), score, and write the report."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from embodiedgpt.data.records import Record
from embodiedgpt.data.sources import DataSource
from embodiedgpt.evaluation.captions import METRICS, load_coco_captions, load_coco_results, score_captions
from embodiedgpt.evaluation.metrics_report import metric_table, write_report
from embodiedgpt.evaluation.plan_metrics import score_plan, summarise_by_task, summarise_plans
from embodiedgpt.evaluation.runner import Job, generate_answers
from embodiedgpt.evaluation.vqa import exact_match, load_vqa, vqa_accuracy
from embodiedgpt.fileio import read_jsonl
from embodiedgpt.inference import GenerationOptions, caption_prompt, plan_prompt
from embodiedgpt.processing.plan_format import parse_plan

VQA_SUFFIX = " Answer the question using a single word or phrase."


def _answers(
    models: dict[str, Path], jobs: Sequence[Job], out: Path, options: GenerationOptions, progress: bool
) -> dict[str, dict[str, str]]:
    return {
        name: generate_answers(d, jobs, out / f"answers-{name}.jsonl", options, progress=progress)
        for name, d in models.items()
    }


def _chart(scores: dict[str, dict[str, float]], metrics: Sequence[str], ylabel: str) -> Any:
    series = {m: {k: 100 * row[k] for k in metrics if k in row} for m, row in scores.items()}
    top = max((v for row in series.values() for v in row.values()), default=1.0)
    return list(metrics), series, None, ylabel, max(1.0, top) * 1.1


def evaluate_captions(
    models: dict[str, Path],
    annotations: Path,
    images: Path,
    out: Path,
    *,
    predictions: dict[str, Path] | None = None,
    limit: int | None = None,
    options: GenerationOptions | None = None,
    meteor: bool = True,
    spice: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """COCO-style caption metrics of each model (and of prediction files in the COCO results layout)."""
    files, references = load_coco_captions(annotations)
    ids = sorted(references)[:limit]
    jobs = [Job(str(i), caption_prompt("image"), image=images / files[i]) for i in ids]
    generated = _answers(models, jobs, out, options or GenerationOptions(max_new_tokens=40), progress)
    outputs = {name: {int(k): v for k, v in answers.items()} for name, answers in generated.items()}
    chosen = set(ids)
    for name, path in (predictions or {}).items():
        loaded = load_coco_results(path)
        outputs[name] = {i: c for i, c in loaded.items() if limit is None or i in chosen}
    if not outputs:
        raise ValueError("nothing to evaluate: give --model and/or --predictions")
    summary: dict[str, Any] = {}
    per_image: dict[int, dict[str, Any]] = {}
    for name, captions in outputs.items():
        scores = score_captions(references, captions, meteor=meteor, spice=spice)
        summary[name] = {
            "count": len(captions),
            **scores.corpus,
            "skipped": scores.skipped,
            "tokenizer": scores.tokenizer,
            "notes": scores.notes,
        }
        for image_id, values in scores.per_item.items():
            row = per_image.setdefault(image_id, {"image_id": image_id, "references": references[image_id]})
            row[name] = {"caption": captions[image_id], **values}
    metrics = [m for m in METRICS if any(m in row for row in summary.values())]
    corpus = {name: {m: row[m] for m in metrics if m in row} for name, row in summary.items()}
    skipped = {m: why for row in summary.values() for m, why in row["skipped"].items()}
    notes = [f"{m} skipped: {why}" for m, why in skipped.items()]
    notes += sorted({note for row in summary.values() for note in row["notes"]})
    notes.append(f"tokenizer: {next(iter(summary.values()))['tokenizer']}; scores x 100")
    shown = [m for m in ("BLEU-4", "METEOR", "ROUGE-L", "CIDEr") if m in metrics]
    write_report(
        out,
        "Captioning",
        summary,
        [per_image[i] for i in sorted(per_image)],
        metric_table(corpus, metrics),
        notes,
        _chart(corpus, shown, "score x 100"),
    )
    return summary


def evaluate_vqa(
    models: dict[str, Path],
    questions: Path,
    annotations: Path,
    images: Path,
    out: Path,
    *,
    image_pattern: str = "COCO_val2014_{image_id:012d}.jpg",
    limit: int | None = None,
    options: GenerationOptions | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """The VQA accuracy of each model, overall and per answer type."""
    items = load_vqa(questions, annotations)[:limit]
    jobs = [
        Job(
            str(q.question_id),
            q.question.strip() + VQA_SUFFIX,
            image=images / image_pattern.format(image_id=q.image_id),
        )
        for q in items
    ]
    generated = _answers(models, jobs, out, options or GenerationOptions(max_new_tokens=10), progress)
    summary: dict[str, Any] = {}
    rows = []
    for q in items:
        row: dict[str, Any] = {
            "question_id": q.question_id,
            "question": q.question,
            "answers": q.answers,
            "answer_type": q.answer_type,
        }
        for name, answers in generated.items():
            answer = answers[str(q.question_id)]
            row[name] = {"answer": answer, "accuracy": vqa_accuracy(answer, q.answers)}
        rows.append(row)
    types = sorted({q.answer_type for q in items if q.answer_type})
    for name in generated:
        summary[name] = {"count": len(rows), "accuracy": sum(r[name]["accuracy"] for r in rows) / len(rows)}
        for kind in types:
            mine = [r[name]["accuracy"] for r in rows if r["answer_type"] == kind]
            summary[name][kind] = sum(mine) / len(mine)
    metrics = ["accuracy", *types]
    write_report(
        out,
        "VQA accuracy",
        summary,
        rows,
        metric_table(summary, metrics),
        ["accuracy: mean over the 10 leave-one-out subsets of min(#humans / 3, 1), in %"],
        _chart(summary, metrics, "accuracy (%)"),
    )
    return summary


def _records(data: Sequence[str], limit: int | None) -> list[Record]:
    records = [r for spec in data for r in DataSource.parse(spec).records()]
    if not records:
        raise ValueError(f"no records in {list(data)}")
    return records[:limit]


def _visual(record: Record) -> dict[str, Path]:
    if record.video is not None:
        return {"video": record.video}
    if isinstance(record.image, Path):
        return {"image": record.image}
    raise ValueError(f"{record.source}: the evaluation needs an image file or a video clip")


def evaluate_egovqa(
    models: dict[str, Path],
    data: Sequence[str],
    out: Path,
    *,
    limit: int | None = None,
    options: GenerationOptions | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Exact match (normalised) on question-answer records such as EgoVQA's."""
    records = [r for r in _records(data, None) if len(r.conversation) >= 2 and r.conversation[0].role == "human"]
    records = records[:limit]
    if not records:
        raise ValueError(f"no question-answer records in {list(data)}")
    jobs = [Job(str(i), r.conversation[0].content, **_visual(r)) for i, r in enumerate(records)]
    generated = _answers(models, jobs, out, options or GenerationOptions(max_new_tokens=32), progress)
    rows, summary = [], {}
    for i, record in enumerate(records):
        reference = record.conversation[1].content
        row: dict[str, Any] = {
            "source": record.source,
            "question": record.conversation[0].content,
            "reference": reference,
        }
        for name, answers in generated.items():
            row[name] = {"answer": answers[str(i)], "exact": exact_match(answers[str(i)], reference)}
        rows.append(row)
    for name in generated:
        summary[name] = {"count": len(rows), "exact_match": sum(r[name]["exact"] for r in rows) / len(rows)}
    write_report(
        out,
        "EgoVQA exact match",
        summary,
        rows,
        metric_table(summary, ["exact_match"]),
        ["answers compared after VQA normalisation, in %"],
        _chart(summary, ["exact_match"], "exact (%)"),
    )
    return summary


def evaluate_planning(
    models: dict[str, Path],
    data: Sequence[str],
    out: Path,
    *,
    limit: int | None = None,
    with_task: bool = False,
    options: GenerationOptions | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Plan metrics on held-out plan records (EgoCOT-style): the model sees the clip and Listing 1 (plus the task
    with `with_task`); its reply is parsed and compared with the record's plan."""
    summary, rows = score_planning(models, _records(data, limit), out, with_task=with_task, options=options,
                                   progress=progress)  # fmt: skip
    metrics = ["parse_rate", "precision", "recall", "f1", "exact_match", "task_accuracy"]
    write_report(
        out,
        "Planning",
        summary,
        rows,
        metric_table(summary, metrics),
        ["precision / recall / F1 over (verb, argument) pairs, micro-averaged, in %"],
        _chart(summary, metrics, "%"),
    )
    return summary


def score_planning(
    models: dict[str, Path],
    records: Sequence[Record],
    out: Path,
    *,
    with_task: bool = False,
    options: GenerationOptions | None = None,
    progress: bool = True,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(per model: `summarise_plans` with a `per_task` breakdown, per record: the reference and each model's plan
    with its score); answers are cached in OUT/answers-<model>.jsonl, so a rerun generates only what is missing."""
    references = [parse_plan(r.conversation[-1].content) for r in records]
    jobs = [
        Job(str(i), plan_prompt(ref.task if with_task and ref.task else None), **_visual(r))
        for i, (r, ref) in enumerate(zip(records, references, strict=True))
    ]
    generated = _answers(models, jobs, out, options or GenerationOptions(max_new_tokens=160), progress)
    rows: list[dict[str, Any]] = [
        {"source": r.source, **r.meta, "reference": r.conversation[-1].content} for r in records
    ]
    summary = {}
    for name, answers in generated.items():
        scores = [score_plan(answers[str(i)], ref) for i, ref in enumerate(references)]
        for i, (row, score) in enumerate(zip(rows, scores, strict=True)):
            row[name] = {"plan": answers[str(i)], **score.to_dict()}
        summary[name] = summarise_plans(scores) | {"per_task": summarise_by_task(references, scores)}
    return summary, rows


def collect_quality_answers(
    models: dict[str, Path],
    questions: Path,
    out: Path,
    *,
    options: GenerationOptions | None = None,
    progress: bool = True,
) -> Path:
    """The quality study's answers file: each line of `questions` ({"item", "image", "question"}, answers of other
    systems optional) with every model's answer added under its name."""
    from embodiedgpt.fileio import write_text_atomic

    rows = _jsonl_rows(questions)
    jobs = [
        Job(str(row["item"]), row.get("question") or caption_prompt("image"), image=questions.parent / row["image"])
        for row in rows
    ]
    generated = _answers(models, jobs, out.parent / f".{out.name}-answers", options or GenerationOptions(), progress)
    for row in rows:
        row["answers"] = {**row.get("answers", {}), **{name: a[str(row["item"])] for name, a in generated.items()}}
    write_text_atomic(out, "".join(json.dumps(row, ensure_ascii=False) + "\n" for row in rows))
    return out


def _jsonl_rows(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"questions file not found: {path}")
    rows = []
    for where, row in read_jsonl(path, "'item' and 'image' (and optionally 'question')"):
        if "item" not in row or not isinstance(row.get("image"), str):
            raise ValueError(f"{where}: needs 'item' and 'image' (and optionally 'question')")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path} holds no questions")
    return rows
