"""Planning on held-out demonstration videos: the model sees the 8 keyframes and Listing 1 (no task given), and
its plan is read with the project's parser and compared with the expert's."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from embodiedgpt.evaluation.planning import score_plan
from embodiedgpt.inference import GenerationOptions, Visual, plan_prompt, respond
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing.plans import Plan, parse_plan
from embodiedgpt.processing.processor import Message


def _same_task(got: Plan, want: Plan) -> bool:
    return got.task.strip().lower().rstrip(".") == want.task.strip().lower().rstrip(".")


@torch.no_grad()
def evaluate_plans(model_dir: Path, build: Path, max_new_tokens: int, progress: bool = True) -> dict[str, Any]:
    """Task accuracy, action-sequence accuracy and (verb, argument) F1 (`evaluation.planning`) over every record of
    an EgoCOT build folder, with examples."""
    model = EmbodiedGPTForConditionalGeneration.from_pretrained(model_dir)
    processor = model.processor
    assert processor is not None
    rows = [
        json.loads(line) for shard in sorted(build.glob("records-*.jsonl")) for line in shard.read_text().splitlines()
    ]
    if not rows:
        raise ValueError(f"{build} holds no records to plan for")
    prompt = [Message("human", plan_prompt(None))]  # Listing 1 alone: the video must show the task
    results = []
    for row in tqdm(rows, desc="plans (held out)", disable=not progress):
        clip = np.load(build / "clips" / row["image"]).transpose(0, 2, 3, 1)  # (8, H, W, 3)
        visual = Visual(processor.preprocess_videos([list(clip)]), "video")
        text = respond(model, prompt, visual, GenerationOptions(max_new_tokens=max_new_tokens))
        expected = parse_plan(row["plan_text"])
        score = score_plan(text, expected)
        results.append(
            {
                "video": row["video_uid"],
                "expected": row["plan_text"],
                "generated": text,
                "parsed": score.parsed,
                "task_correct": score.parsed and _same_task(parse_plan(text), expected),
                "actions_correct": score.exact,
                "action_f1": score.f1,
            }
        )
    per_task: dict[str, dict[str, float]] = {}
    for task in sorted({parse_plan(r["expected"]).task for r in results}):
        mine = [r for r in results if parse_plan(r["expected"]).task == task]
        per_task[task] = {
            "count": len(mine),
            "task_accuracy": float(np.mean([r["task_correct"] for r in mine])),
            "action_accuracy": float(np.mean([r["actions_correct"] for r in mine])),
        }
    return {
        "count": len(results),
        "parsed": float(np.mean([r["parsed"] for r in results])),
        "task_accuracy": float(np.mean([r["task_correct"] for r in results])),
        "action_accuracy": float(np.mean([r["actions_correct"] for r in results])),
        "action_f1": float(np.mean([r["action_f1"] for r in results])),
        "per_task": per_task,
        "plans": results,
    }
