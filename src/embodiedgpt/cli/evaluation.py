"""`eval`: captioning, VQA, EgoVQA and planning metrics over model folders, and the quality study (Table 1)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from embodiedgpt.inference import GenerationOptions


def _eval_options(args: argparse.Namespace) -> GenerationOptions | None:
    return GenerationOptions(max_new_tokens=args.max_new_tokens) if args.max_new_tokens else None


def _print_summary(out: str) -> None:
    print((Path(out) / "table.md").read_text())
    print(f"per-item results in {Path(out) / 'results.json'}")


def cmd_eval(args: argparse.Namespace) -> int:
    from embodiedgpt.evaluation import tasks
    from embodiedgpt.evaluation.runner import model_specs

    models, out = model_specs(args.model or []), Path(args.out)
    common = {"limit": args.limit, "options": _eval_options(args), "progress": not args.quiet}
    if args.task == "caption":
        predictions = {k: Path(v) for k, v in model_specs(args.predictions or []).items()}
        tasks.evaluate_captions(
            models,
            Path(args.annotations),
            Path(args.images),
            out,
            predictions=predictions,
            meteor=not args.no_meteor,
            spice=args.spice,
            **common,
        )
    elif args.task == "vqa":
        tasks.evaluate_vqa(
            models,
            Path(args.questions),
            Path(args.annotations),
            Path(args.images),
            out,
            image_pattern=args.image_pattern,
            **common,
        )
    elif args.task == "egovqa":
        tasks.evaluate_egovqa(models, args.data, out, **common)
    else:
        tasks.evaluate_planning(models, args.data, out, with_task=args.with_task, **common)
    _print_summary(args.out)
    return 0


def cmd_quality(args: argparse.Namespace) -> int:
    from embodiedgpt.evaluation import quality

    out = Path(args.out)
    if args.action == "collect":
        from embodiedgpt.evaluation.runner import model_specs
        from embodiedgpt.evaluation.tasks import collect_quality_answers

        collect_quality_answers(model_specs(args.model), Path(args.questions), out, progress=not args.quiet)
        print(f"wrote {out}")
        return 0
    if args.action == "sheet":
        written = quality.export_sheet(quality.load_items(args.answers), out, seed=args.seed)
        print(f"rating sheet: {written['html']} (form) and {written['csv']}; keep {written['key']} to yourself")
        return 0
    if args.action == "import":
        ratings, problems = quality.import_sheets(args.sheets, args.key)
    else:
        from embodiedgpt.evaluation.judge import judge, ratings_of, write_judgements
        from embodiedgpt.llm_client import OpenAIChatBackend, SampleCache

        backend = OpenAIChatBackend(args.base_url, args.judge_model)
        judgements = judge(quality.load_items(args.answers), backend, SampleCache(out / "cache"))
        write_judgements(judgements, out / "judge_raw.jsonl")
        ratings, problems = ratings_of(judgements, args.judge_model)
    for problem in problems:
        print(f"problem: {problem}", file=sys.stderr)
    quality.quality_report(quality.aggregate(ratings), ratings, problems, out)
    _print_summary(args.out)
    return 0


def register(sub: Any) -> None:
    evaluation = sub.add_parser("eval", help="captioning, VQA and planning metrics; the quality study")
    tasks = evaluation.add_subparsers(dest="task", required=True)
    for task, about in (
        ("caption", "BLEU, METEOR, ROUGE-L, CIDEr(-D) on COCO-format references"),
        ("vqa", "VQA accuracy on VQA v2 files"),
        ("egovqa", "exact match on question-answer records (EgoVQA)"),
        ("plan", "plan parse rate, (verb, argument) precision / recall / F1, exact match"),
    ):
        p = tasks.add_parser(task, help=about)
        p.add_argument("--model", action="append", help="DIR or NAME=DIR (repeat to compare models)")
        p.add_argument("--out", default=f"runs/eval-{task}")
        p.add_argument("--limit", type=int, help="only the first N items")
        p.add_argument("--max-new-tokens", type=int)
        p.add_argument("--quiet", action="store_true")
        p.set_defaults(handler=cmd_eval)
        if task == "caption":
            p.add_argument("--annotations", required=True, help="captions_val2014.json layout")
            p.add_argument("--images", required=True)
            p.add_argument("--predictions", action="append", help="NAME=FILE in the COCO results layout")
            p.add_argument("--no-meteor", action="store_true")
            p.add_argument("--spice", action="store_true", help="where Stanford CoreNLP's models are present")
        elif task == "vqa":
            p.add_argument("--questions", required=True)
            p.add_argument("--annotations", required=True)
            p.add_argument("--images", required=True)
            p.add_argument("--image-pattern", default="COCO_val2014_{image_id:012d}.jpg")
        else:
            p.add_argument("--data", action="append", required=True, help="FORMAT:PATH, e.g. egocot-shards:runs/b")
            if task == "plan":
                p.add_argument("--with-task", action="store_true", help="give the reference task in the prompt")
    p = tasks.add_parser("quality", help="the five-criterion study (Table 1): sheets for raters or an LLM judge")
    steps = p.add_subparsers(dest="action", required=True)
    q = steps.add_parser("collect", help="add models' answers to a questions file")
    q.add_argument("--model", action="append", required=True, help="DIR or NAME=DIR")
    q.add_argument("--questions", required=True, help='JSONL of {"item", "image", "question"}')
    q.add_argument("--out", required=True, help="the answers JSONL to write")
    q = steps.add_parser("sheet", help="an anonymised, shuffled rating sheet (HTML form + CSV) and its key")
    q.add_argument("--answers", required=True)
    q.add_argument("--out", default="runs/quality-sheet")
    q.add_argument("--seed", type=int, default=0)
    q = steps.add_parser("import", help="aggregate returned sheets into Table 1")
    q.add_argument("--key", required=True)
    q.add_argument("--sheets", nargs="+", required=True)
    q.add_argument("--out", default="runs/quality")
    q = steps.add_parser("judge", help="an LLM judge over an OpenAI-compatible endpoint (key from OPENAI_API_KEY)")
    q.add_argument("--answers", required=True)
    q.add_argument("--base-url", required=True)
    q.add_argument("--judge-model", required=True)
    q.add_argument("--out", default="runs/quality-judge")
    for q in steps.choices.values():
        q.add_argument("--quiet", action="store_true")
        q.set_defaults(handler=cmd_quality)
