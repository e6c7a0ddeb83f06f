"""`embodiedgpt demo` at the smoke scale: every phase leaves its artefacts, the report's numbers are demo.json's,
a second run with the same seed measures the same numbers, and a rerun reuses the finished phases."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace

import pytest

from embodiedgpt.cli import main
from embodiedgpt.demo.pipeline import PHASES, SCALES, Demo
from embodiedgpt.demo.world import ExpertPlanBackend
from embodiedgpt.egocot.generation import egocot_request, egovqa_request, parse_cot, parse_qa
from embodiedgpt.envs.expert_plans import plan_direction
from embodiedgpt.envs.grounding import Scene
from embodiedgpt.llm_client import Sampling
from embodiedgpt.processing.plan_format import Action, Plan

pytest.importorskip("metaworld")


def test_the_expert_backend_answers_the_builders_prompts_in_their_formats():
    plan = Plan("open the drawer", "reach it and pull it.", [Action("reach", ["drawer handle"]), Action("pull")])
    backend = ExpertPlanBackend({"open the drawer": [plan]})
    reply = backend.complete(egocot_request("C open the drawer"), Sampling(), 3)
    assert parse_cot(reply, "C open the drawer") == plan
    pairs = parse_qa(backend.complete(egovqa_request("C open the drawer"), Sampling(), 0))
    assert pairs[1] == ("Which object does the robot handle first?", "The drawer handle.")
    with pytest.raises(KeyError, match="no expert plan for the caption 'C fly'"):
        backend.complete(egocot_request("C fly"), Sampling(), 0)
    grounded = "C open the drawer; the drawer handle is near the gripper: to the left; the drawer is closed"
    scene = Scene("drawer handle", "to the left", "near", "the drawer is closed")
    plan = Plan("open the drawer", "To open the drawer, the robot should move the gripper to the drawer handle and "
                "then pull the drawer handle.", plan.actions)  # fmt: skip
    backend = ExpertPlanBackend({"open the drawer": [plan]}, {grounded: scene})
    assert parse_cot(backend.complete(egocot_request("C open the drawer"), Sampling(), 0), "C open the drawer") == plan
    grounded_plan = parse_cot(backend.complete(egocot_request(grounded), Sampling(), 0), grounded)
    assert grounded_plan.actions == plan.actions and plan_direction(grounded_plan.plan) == "to the left"
    assert "move the gripper to the drawer handle (to the left) and then pull" in grounded_plan.plan
    at_hand = {grounded: replace(scene, how_far="at the gripper")}
    reply = ExpertPlanBackend({"open the drawer": [plan]}, at_hand).complete(egocot_request(grounded), Sampling(), 0)
    assert plan_direction(reply) == "at the gripper"
    pairs = parse_qa(backend.complete(egovqa_request(grounded), Sampling(), 0))
    assert pairs[2:] == scene.questions()
    with pytest.raises(KeyError, match="no expert plan for the caption 'C open the drawer; it is gone'"):
        backend.complete(egovqa_request("C open the drawer; it is gone"), Sampling(), 0)  # a scene it was not told


@pytest.mark.slow
def test_tiny_demo_runs_every_phase_and_reports_its_own_numbers(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--scale", "smoke", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    for phase in PHASES:
        assert (out / "phases" / f"{phase}.json").is_file()
    summary = json.loads((out / "demo.json").read_text())
    assert summary["record"]["episodes"] == {"drawer-open-v3": 3, "button-press-topdown-v3": 3}
    builds = summary["egocot"]["builds"]
    assert builds["egocot_heldout"]["records"] == 8  # 2 tasks x 1 held-out episode x 2 views x 2 grounded moments
    narrations = json.loads((out / "world/narrations_heldout.json").read_text())
    assert sorted(narrations) == ["button-press-topdown-v3-002", "button-press-topdown-v3-002-right",
                                  "drawer-open-v3-002", "drawer-open-v3-002-right"]  # fmt: skip
    timed = narrations["drawer-open-v3-002"]["narration_pass_1"]["narrations"]
    assert [n["timestamp_sec"] for n in timed] == [0.25, 0.75]
    assert timed[0]["narration_text"].startswith("#C C open the drawer; the drawer handle is ")
    questions = [
        json.loads(line) for shard in (out / "world/egovqa_train").glob("records-*.jsonl") for line in shard.open()
    ]
    assert any("relative to the gripper" in json.dumps(row) for row in questions)  # the scene's own questions
    assert (out / "model/config.json").is_file() and list((out / "world/egocot_train/clips").glob("*.npy"))
    sources = json.loads((out / "train/captions/run.json").read_text())["data"]
    plan_queries = next(s for s in sources if "plan_queries_grounded_train.json" in s["source"])
    assert "former_only=1" in plan_queries["source"]  # the LLM reads no plan: the former must carry the scene
    assert plan_queries["records"] == summary["egocot"]["grounded"]["train"]["frames"]  # one per grounded frame
    assert all(len(losses) > 1 for losses in summary["train"]["train_loss"].values())
    report = (out / "report.md").read_text()
    plans = summary["plans"]
    assert f"task accuracy {100 * plans['task_accuracy']:.1f} %" in report
    assert f"action-sequence accuracy {100 * plans['action_accuracy']:.1f} %" in report
    references = [p["expected"] for p in plans["plans"]]  # the held-out clips' grounded plans name a direction
    assert plans["directions"] == sum(plan_direction(r) is not None for r in references) > 0
    right = [p["direction_correct"] for p in plans["plans"] if p["direction_correct"] is not None]
    assert plans["direction_accuracy"] == sum(right) / len(right)
    assert f"right in {100 * plans['direction_accuracy']:.1f} % of the {plans['directions']} plans" in report
    grounding = plans["grounding"]
    assert {"Where is", "How far", "What state", "Caption, whole", "Caption, the scene part"} == set(grounding["count"])
    assert grounding["count"]["Caption, whole"] == grounding["count"]["Caption, the scene part"] > 0
    whole = grounding["accuracy"]["Caption, whole"]
    assert whole <= grounding["accuracy"]["Caption, the scene part"] or whole == 0  # a whole match has its scene
    assert f"| Caption, whole | {grounding['count']['Caption, whole']} | {100 * whole:.1f} % |" in report
    pooled = summary["probe"]["all tasks, one probe"]  # both tasks' frames in one probe
    assert pooled["episodes"] == sum(summary["probe"]["tasks"][t]["episodes"] for t in summary["probe"]["tasks"])
    x_axis = pooled["z_instance + plan"]["r2"]["offset x"]
    assert f"| all tasks, one probe | z_instance + plan | {x_axis:.2f} |" in report
    kept = [json.loads(line) for kind in ("vqa", "captions") for line in (out / f"plans/grounding_{kind}.jsonl").open()]
    assert len(kept) == sum(
        grounding["count"][kind] for kind in ("Where is", "How far", "What state", "Caption, whole")
    )
    cells = summary["control"]["cells"]
    assert {(c["variant"], c["demos"]) for c in cells} == {
        (v, n) for v in ("embodiedgpt", "no-closed-loop", "no-cot", "r3m") for n in (1, 2)
    }
    assert (out / "caption_model/config.json").is_file() and "captions-only" in summary["train"]["train_loss"]
    for variant in ("embodiedgpt", "no-cot", "r3m"):
        row = re.search(rf"^\| {variant} \| (.+) \|$", report, re.M)
        assert row is not None
        values = [c["test_success"] for c in cells if c["variant"] == variant and c["demos"] == 1]
        assert row.group(1).startswith(f"{100 * sum(values) / len(values):.1f} [")
    for name in ("loss.png", "success_metaworld_1demos.png", "rollout_best.gif", "rollout_worst.gif"):
        assert (out / name).stat().st_size > 0, name
    assert "## Closed-loop control" in printed and "elapsed" in printed
    assert "The frozen encoders of the probe and the control loop ran in fp32." in report

    twin_out = tmp_path / "twin"  # the same seed on the first run's recordings and corpus (a seed's recording is
    # tested to repeat in test_record): training, plans and control again
    for folder in ("demos", "world"):
        shutil.copytree(out / folder, twin_out / folder)
    for phase in ("record", "egocot"):
        (twin_out / "phases").mkdir(exist_ok=True)
        shutil.copy(out / "phases" / f"{phase}.json", twin_out / "phases")
    twin = Demo(SCALES["smoke"], twin_out, progress=False, log=lambda _: None).run()
    assert twin["train"]["train_loss"] == summary["train"]["train_loss"]
    assert twin["plans"]["plans"] == plans["plans"]
    assert [c["test_success"] for c in twin["control"]["cells"]] == [c["test_success"] for c in cells]

    logs: list[str] = []
    again = Demo(SCALES["smoke"], out, progress=False, log=logs.append).run()
    assert all("reused" in line for line in logs) and again["plans"] == plans
    with pytest.raises(ValueError, match="holds a demo with other settings"):
        Demo(replace(SCALES["smoke"], bc_steps=41), out, progress=False).run()
