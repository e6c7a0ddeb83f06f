"""`embodiedgpt eval ...` end to end on a tiny model: answers are generated, scored and reported, and a rerun
resumes from the saved answers instead of generating again."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from embodiedgpt.cli import main
from embodiedgpt.evaluation import runner

PLAN = "Task: open the drawer Plan: grasp the handle and pull it Actions: 1. grasp(handle) 2. pull(handle)"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    from embodiedgpt import EmbodiedGPTConfig
    from embodiedgpt.from_scratch import new_model

    new_model(EmbodiedGPTConfig.from_preset("tiny"), seed=0, corpus=[PLAN]).save_pretrained(root / "model")
    images = root / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    coco = {"images": [], "annotations": []}
    for i in range(3):
        name = f"COCO_val2014_{i:012d}.jpg"
        Image.fromarray(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)).save(images / name)
        coco["images"].append({"id": i, "file_name": name})
        coco["annotations"] += [{"image_id": i, "caption": c} for c in ("a robot arm opens the drawer", "a red cup")]
    (root / "captions.json").write_text(json.dumps(coco))
    (root / "predictions.json").write_text(json.dumps([{"image_id": i, "caption": "a red cup"} for i in range(3)]))
    questions = {"questions": [{"question_id": 10 + i, "image_id": i, "question": "What is it?"} for i in range(3)]}
    answers = {
        "annotations": [
            {"question_id": 10 + i, "image_id": i, "answer_type": "other", "answers": [{"answer": "cup"}] * 10}
            for i in range(3)
        ]
    }
    (root / "q.json").write_text(json.dumps(questions))
    (root / "a.json").write_text(json.dumps(answers))
    build = root / "build"
    (build / "clips").mkdir(parents=True)
    rows = []
    for i in range(2):
        np.save(build / "clips" / f"EGO_{i}.npy", rng.integers(0, 255, (8, 3, 32, 32), dtype=np.uint8))
        rows.append({"image": f"EGO_{i}.npy", "video_uid": f"v{i}", "plan_text": PLAN})
    rows.append({"image": "EGO_0.npy", "video_uid": "v0", "qa": [{"question": "What opens?", "answer": "drawer"}]})
    (build / "records-00000.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return root


def test_caption_evaluation_compares_a_model_and_a_prediction_file(world, tmp_path, capsys):
    out = tmp_path / "caption"
    code = main(
        [
            "eval",
            "caption",
            "--model",
            f"tiny={world / 'model'}",
            "--predictions",
            f"fixed={world / 'predictions.json'}",
            "--annotations",
            str(world / "captions.json"),
            "--images",
            str(world / "images"),
            "--out",
            str(out),
            "--max-new-tokens",
            "6",
            "--quiet",
        ]
    )
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results["summary"]) == {"tiny", "fixed"}
    assert results["summary"]["fixed"]["count"] == 3 and len(results["items"]) == 3
    assert results["items"][0]["fixed"]["caption"] == "a red cup"
    assert "| fixed |" in capsys.readouterr().out and (out / "bars.png").is_file()


def test_vqa_plan_and_egovqa_evaluations_write_their_reports(world, tmp_path, monkeypatch):
    common = ["--model", str(world / "model"), "--max-new-tokens", "4", "--quiet"]
    vqa = tmp_path / "vqa"
    assert (
        main(
            [
                "eval",
                "vqa",
                *common,
                "--questions",
                str(world / "q.json"),
                "--annotations",
                str(world / "a.json"),
                "--images",
                str(world / "images"),
                "--out",
                str(vqa),
            ]
        )
        == 0
    )
    summary = json.loads((vqa / "results.json").read_text())["summary"]["model"]
    assert summary["count"] == 3 and 0.0 <= summary["accuracy"] <= 1.0 and "other" in summary
    plan = tmp_path / "plan"
    data = ["--data", f"egocot-shards:{world / 'build'}"]
    assert main(["eval", "plan", *common, *data, "--out", str(plan), "--limit", "2"]) == 0
    items = json.loads((plan / "results.json").read_text())["items"]
    assert len(items) == 2 and items[0]["reference"] == PLAN and "f1" in items[0]["model"]
    ego = tmp_path / "egovqa"
    assert main(["eval", "egovqa", *common, *data, "--out", str(ego)]) == 0
    rows = json.loads((ego / "results.json").read_text())["items"]
    assert [r["reference"] for r in rows] == ["drawer"]

    def no_model(*args, **kwargs):
        raise AssertionError("the rerun must reuse the saved answers")

    monkeypatch.setattr(runner.EmbodiedGPTForConditionalGeneration, "from_pretrained", no_model)
    assert main(["eval", "plan", *common, *data, "--out", str(plan), "--limit", "2"]) == 0


def test_answer_store_drops_a_torn_last_line(tmp_path):
    path = tmp_path / "answers.jsonl"
    path.write_text('{"key": "1", "answer": "a cup"}\n{"key": "2", "ans')
    assert runner.AnswerStore(path).answers == {"1": "a cup"}
    path.write_text('{"key": "1", "ans\n{"key": "2", "answer": "x"}\n')
    with pytest.raises(ValueError, match="not JSON"):
        runner.AnswerStore(path)


def test_quality_collect_then_sheet(world, tmp_path):
    questions = tmp_path / "questions.jsonl"
    image = world / "images" / "COCO_val2014_000000000000.jpg"
    questions.write_text(
        json.dumps(
            {
                "item": "k1",
                "image": str(image),
                "question": "Plan: open the drawer.",
                "answers": {"human": "grasp the handle, pull"},
            }
        )
        + "\n"
    )
    answers = tmp_path / "answers.jsonl"
    assert (
        main(
            [
                "eval",
                "quality",
                "collect",
                "--model",
                f"tiny={world / 'model'}",
                "--questions",
                str(questions),
                "--out",
                str(answers),
                "--quiet",
            ]
        )
        == 0
    )
    row = json.loads(answers.read_text())
    assert set(row["answers"]) == {"human", "tiny"}
    assert main(["eval", "quality", "sheet", "--answers", str(answers), "--out", str(tmp_path / "sheet")]) == 0
    assert (tmp_path / "sheet" / "sheet.html").is_file()


def test_bad_evaluation_input_is_one_clear_error(world, tmp_path, capsys):
    assert (
        main(["eval", "caption", "--annotations", str(world / "q.json"), "--images", "x", "--out", str(tmp_path / "o")])
        == 2
    )
    assert "expected COCO captions" in capsys.readouterr().err
    assert (
        main(
            [
                "eval",
                "caption",
                "--annotations",
                str(world / "captions.json"),
                "--images",
                "x",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )
    assert "nothing to evaluate" in capsys.readouterr().err


def test_answers_generated_in_batches_equal_those_generated_one_at_a_time(world, tmp_path):
    from embodiedgpt import EmbodiedGPTConfig
    from embodiedgpt.from_scratch import new_model
    from embodiedgpt.inference import GenerationOptions

    model = new_model(EmbodiedGPTConfig.from_preset("tiny"), seed=0, corpus=["open the drawer", "a red cup"])
    assert model.adapter is not None
    with torch.no_grad():  # open gates: a model whose answers differ between some of the inputs below
        model.adapter.gates.copy_(torch.randn(model.adapter.gates.shape, generator=torch.Generator().manual_seed(0)))
    model.save_pretrained(tmp_path / "model")
    prompts = ["What is it?", "Plan the task.", "Hi", "Describe the scene in words."]
    images = sorted((world / "images").iterdir())
    jobs = [runner.Job(f"image-{i}", prompts[i], image=path) for i, path in enumerate(images)]
    jobs += [runner.Job(f"clip-{i}", prompts[3], video=world / "build/clips" / f"EGO_{i}.npy") for i in range(2)]
    jobs.insert(1, jobs.pop())  # a video amid the images: a batch of mixed shapes is split by shape
    options = GenerationOptions(max_new_tokens=12)
    alone = runner.generate_answers(tmp_path / "model", jobs, tmp_path / "alone.jsonl", options, batch_size=1)
    together = runner.generate_answers(tmp_path / "model", jobs, tmp_path / "together.jsonl", options, batch_size=4)
    assert together == alone and len(set(alone.values())) > 1
    assert set(runner.AnswerStore(tmp_path / "together.jsonl").answers) == {job.key for job in jobs}
    with pytest.raises(ValueError, match="batch_size 0: expected at least 1"):
        runner.generate_answers(tmp_path / "model", jobs, tmp_path / "none.jsonl", options, batch_size=0)
