"""The EgoCOT / EgoVQA build end to end: synthetic videos and narrations, a scripted LLM server, a tiny CLIP."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.json as pa_json
import pytest
from transformers import CLIPConfig, CLIPModel

import embodiedgpt.egocot.pipeline as pipeline_module
from chat_server import ScriptedServer
from embodiedgpt.cli import main
from embodiedgpt.egocot.clip_filter import ClipScorer
from embodiedgpt.egocot.generation import egocot_request
from embodiedgpt.egocot.pipeline import BuildConfig, Builder, PendingClips
from embodiedgpt.llm_client import OpenAIChatBackend, SampleCache, Sampler
from embodiedgpt.processing.tokenizers import train_tokenizer
from embodiedgpt.processing.video import VideoWriter, decode_video

NARRATIONS = {
    "vid_a": {
        "narration_pass_1": {
            "narrations": [
                {"timestamp_sec": 1.0, "narration_text": "#C C opens the drawer"},
                {"timestamp_sec": 3.0, "narration_text": "#C C picks up the cup"},
                {"timestamp_sec": 5.0, "narration_text": "#C C walks around"},
                {"timestamp_sec": 7.0, "narration_text": "#C C wipes the table"},
            ]
        }
    },
    "vid_gone": {"narration_pass_1": {"narrations": [{"timestamp_sec": 1.0, "narration_text": "#C C cuts bread"}]}},
}
PLAN = "plans: grasp the {0} with the gripper and pull it\nActions:\n1. grasp({0}, gripper)\n2. pull({0})"


def reply(body: dict) -> str:
    """A good plan for most captions, garbage for the cup, a question/answer pair for EgoVQA."""
    prompt = body["messages"][-1]["content"]
    if "input:" in prompt:
        return "question: What does C open?\nanswer: The drawer"
    if "Task: C picks up the cup" in prompt:
        return "I cannot help with that."
    return PLAN.format("drawer handle" if "drawer" in prompt else "cloth")


@pytest.fixture
def world(tmp_path):
    (tmp_path / "narration.json").write_text(json.dumps(NARRATIONS))
    (tmp_path / "videos").mkdir()
    with VideoWriter(tmp_path / "videos/vid_a.mp4", 10, (32, 32)) as writer:
        for k in range(90):
            writer.write(np.full((32, 32, 3), (2 * k, 100, 50), np.uint8))
    tokenizer = train_tokenizer(["C opens the drawer", "grasp the drawer handle with the gripper"], 300)
    text = {"vocab_size": len(tokenizer), "hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1}
    text |= {"num_attention_heads": 2, "max_position_embeddings": 64, "pad_token_id": 0, "bos_token_id": 1}
    vision = {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2}
    vision |= {"image_size": 32, "patch_size": 16}
    CLIPModel(CLIPConfig(text_config=text | {"eos_token_id": 2}, vision_config=vision)).save_pretrained(
        tmp_path / "clip"
    )
    tokenizer.save_pretrained(tmp_path / "clip")
    server = ScriptedServer(reply)
    yield tmp_path, server
    server.close()


def build(tmp_path, server, kind="egocot", scorer=True, threshold=-1.0, out="out"):
    config = BuildConfig(
        str(tmp_path / "narration.json"),
        str(tmp_path / "videos"),
        str(tmp_path / out),
        kind=kind,
        size=32,
        shard_size=2,
        caption_threshold=threshold,
        plan_threshold=threshold,
    )
    backend = OpenAIChatBackend(server.url, "scripted", api_key="", backoff=0.001)
    sampler = Sampler(backend, SampleCache(tmp_path / out / "cache"), concurrency=2)
    return Builder(config, sampler, ClipScorer(tmp_path / "clip") if scorer else None).run(progress=False), sampler


def test_build_writes_both_schemas_rejects_and_a_manifest(world):
    tmp_path, server = world
    manifest, sampler = build(tmp_path, server)
    out = tmp_path / "out"
    released = [json.loads(line) for f in sorted(out.glob("egocot-*.jsonl")) for line in f.read_text().splitlines()]
    assert [r["caption"] for r in released] == ["C opens the drawer", "C wipes the table"]
    assert set(released[0]) == {"image", "caption", "planing", "score"}  # the release's spelling
    assert "grasp(drawer handle, gripper)" in released[0]["planing"] and isinstance(released[0]["score"], float)
    frames = np.load(out / "clips" / released[0]["image"])
    assert frames.shape == (8, 3, 32, 32) and frames.dtype == np.uint8
    rich = [json.loads(line) for f in sorted(out.glob("records-*.jsonl")) for line in f.read_text().splitlines()]
    assert rich[0]["actions"] == [
        {"verb": "grasp", "args": ["drawer handle", "gripper"]},
        {"verb": "pull", "args": ["drawer handle"]},
    ]
    assert len(rich[0]["plan_scores"]) == 5 and rich[0]["clip_end"] > rich[0]["clip_start"]
    reasons = {
        json.loads(line)["key"]: json.loads(line)["reason"] for line in (out / "rejects.jsonl").read_text().splitlines()
    }
    assert reasons == {
        "vid_a:narration_pass_1:1": "unparsable",
        "vid_a:narration_pass_1:2": "no_interaction",
        "vid_gone:narration_pass_1:0": "video",
    }
    saved = json.loads((out / "manifest.json").read_text())
    assert saved["counts"] == {"narrations": 5, "after_first_cleaning": 4, "clips": 4, "records": 2}
    assert saved["rejected"] == {"no_interaction": 1, "unparsable": 1, "video": 1, "sample_unparsable": 5}
    samples = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines() if "sample" in line]
    assert [r["sample"] for r in samples] == [0, 1, 2, 3, 4] and samples[0]["text"] == "I cannot help with that."
    assert saved["alpha"] == pytest.approx(2.0) and manifest.clip_model == "clip"
    assert server.requests == sampler.requests == 15  # 3 clips with a video x 5 samples
    table = pa_json.read_json(out / "egocot-00000.jsonl")  # readable by pyarrow / datasets loaders
    assert table.column_names == ["image", "caption", "planing", "score"]


def test_a_second_run_pays_for_nothing_and_writes_the_same(world):
    tmp_path, server = world
    build(tmp_path, server)
    first = {f.name: f.read_text() for f in (tmp_path / "out").glob("*.jsonl")}
    _, sampler = build(tmp_path, server)
    assert sampler.requests == 0 and server.requests == 15
    assert {f.name: f.read_text() for f in (tmp_path / "out").glob("*.jsonl")} == first


def test_killed_build_resumes_with_every_record_once(world, monkeypatch):
    tmp_path, server = world
    original = pipeline_module.Builder._shard
    calls = {"n": 0}

    def dies_in_second_shard(self, clips, name):
        calls["n"] += 1
        if calls["n"] == 2:
            self.sampler.samples([egocot_request(clips[0].narration.caption)])  # one clip's samples finished
            raise KeyboardInterrupt
        return original(self, clips, name)

    monkeypatch.setattr(pipeline_module.Builder, "_shard", dies_in_second_shard)
    with pytest.raises(KeyboardInterrupt):
        build(tmp_path, server)
    assert (tmp_path / "out/records-00000.jsonl").is_file() and not (tmp_path / "out/records-00001.jsonl").exists()
    before = server.requests
    monkeypatch.undo()
    build(tmp_path, server)
    rich = [
        json.loads(line)
        for f in sorted((tmp_path / "out").glob("records-*.jsonl"))
        for line in f.read_text().splitlines()
    ]
    assert [r["key"] for r in rich] == ["vid_a:narration_pass_1:0", "vid_a:narration_pass_1:3"]
    assert server.requests == 15 and before > 0  # nothing finished was asked again


def test_clip_threshold_and_missing_clip(world):
    tmp_path, server = world
    manifest, _ = build(tmp_path, server, threshold=1.01, out="strict")
    assert manifest.counts["records"] == 0 and manifest.rejected["clip_caption"] == 2
    unscored, _ = build(tmp_path, server, scorer=False, out="plain")
    rows = [json.loads(line) for line in (tmp_path / "plain/egocot-00000.jsonl").read_text().splitlines()]
    assert unscored.clip_model is None and rows[0]["score"] is None


def test_keyframes_as_mp4_and_cleaning_percentages(world):
    tmp_path, server = world
    config = BuildConfig(
        str(tmp_path / "narration.json"), str(tmp_path / "videos"), str(tmp_path / "mp4"), size=32, clip_format="mp4"
    )
    sampler = Sampler(OpenAIChatBackend(server.url, "scripted", api_key=""), SampleCache(tmp_path / "mp4/cache"))
    manifest = Builder(config, sampler).run(progress=False)
    clips = sorted((tmp_path / "mp4/clips").glob("*.mp4"))
    assert len(clips) == 3 and decode_video(clips[0]).shape == (8, 32, 32, 3)
    assert manifest.first_cleaning_percent["no_interaction"] == pytest.approx(20.0)
    again = Builder(config, Sampler(sampler.backend, sampler.cache)).run(progress=False)  # frames read back
    assert again.counts == manifest.counts


def test_egovqa_build(world):
    tmp_path, server = world
    manifest, _ = build(tmp_path, server, kind="egovqa", out="vqa")
    rows = [
        json.loads(line)
        for f in sorted((tmp_path / "vqa").glob("records-*.jsonl"))
        for line in f.read_text().splitlines()
    ]
    assert manifest.counts["records"] == 3 and rows[0]["qa"][0]["question"] == "What does C open?"
    assert not list((tmp_path / "vqa").glob("egocot-*.jsonl"))


def test_cli_build_and_its_errors(world, capsys):
    tmp_path, server = world
    argv = ["egocot", "build", "--narrations", str(tmp_path / "narration.json"), "--videos", str(tmp_path / "videos")]
    argv += ["--out", str(tmp_path / "cli"), "--size", "32", "--clip", str(tmp_path / "clip")]
    argv += ["--caption-threshold", "-1", "--plan-threshold", "-1"]  # a random CLIP scores anything
    assert main([*argv, "--llm-base-url", server.url, "--llm-model", "scripted"]) == 0
    printed = capsys.readouterr().out
    assert "| records | 2 |" in printed and "| rejected: video | 1 |" in printed
    assert main(argv) == 2
    assert "either --llm-base-url" in capsys.readouterr().err


@pytest.mark.slow
def test_a_real_kill_loses_nothing_and_repeats_no_finished_request(world):
    """SIGKILL a running `embodiedgpt egocot build` after its first shard, run it again, compare."""
    import collections
    import os
    import signal
    import subprocess
    import sys
    import time

    tmp_path, server = world
    many = {"vid_a": {"narration_pass_1": {"narrations": []}}}
    for i in range(8):
        many["vid_a"]["narration_pass_1"]["narrations"].append(
            {"timestamp_sec": 0.5 + i, "narration_text": f"#C C opens drawer number {i}"}
        )
    (tmp_path / "narration.json").write_text(json.dumps(many))

    def slow_reply(body):
        time.sleep(0.05)
        return reply(body)

    server.responder = slow_reply
    out = tmp_path / "killed"
    argv = [
        sys.executable,
        "-m",
        "embodiedgpt.cli",
        "egocot",
        "build",
        "--narrations",
        str(tmp_path / "narration.json"),
    ]
    argv += ["--videos", str(tmp_path / "videos"), "--out", str(out), "--size", "32", "--shard-size", "2"]
    argv += ["--llm-base-url", server.url, "--llm-model", "scripted", "--concurrency", "2"]
    env = os.environ | {"OPENAI_API_KEY": ""}
    process = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (out / "records-00001.jsonl").exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert (out / "records-00000.jsonl").exists() and not (out / "manifest.json").exists()
    subprocess.run(argv, env=env, check=True, capture_output=True, timeout=300)
    keys = [json.loads(line)["key"] for f in sorted(out.glob("records-*.jsonl")) for line in f.read_text().splitlines()]
    assert keys == [f"vid_a:narration_pass_1:{i}" for i in range(8)]  # every record exactly once, in order
    asked = collections.Counter((b["messages"][-1]["content"], b["seed"]) for b in server.bodies)
    assert len(asked) == 8 * 5
    assert sum(n - 1 for n in asked.values()) <= 2  # only requests in flight at the kill (concurrency 2) are repeated


@pytest.mark.slow
def test_ray_runner_gives_the_same_records(world):
    """The shards as Ray Data tasks on a local Ray cluster: same outputs as the in-process runner."""
    import ray

    from embodiedgpt.egocot.pipeline import Services

    tmp_path, server = world
    build(tmp_path, server, out="local")
    config = BuildConfig(
        str(tmp_path / "narration.json"),
        str(tmp_path / "videos"),
        str(tmp_path / "ray"),
        size=32,
        shard_size=2,
        caption_threshold=-1.0,
        plan_threshold=-1.0,
    )
    services = Services(llm_base_url=server.url, llm_model="scripted", clip=str(tmp_path / "clip"), concurrency=2)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        manifest = Builder(config, services.sampler(config.out), services.scorer()).run(False, ray_services=services)
    finally:
        ray.shutdown()
    assert manifest.counts["records"] == 2
    for name in ("egocot-00000.jsonl", "egocot-00001.jsonl", "rejects.jsonl"):
        assert (tmp_path / "ray" / name).read_text() == (tmp_path / "local" / name).read_text()


def test_an_llm_that_is_down_loses_no_clip_and_a_rerun_builds_each_exactly_once(world):
    tmp_path, server = world
    down = {"now": True}
    server.responder = lambda body: "500" if down["now"] else reply(body)
    with pytest.raises(PendingClips, match=r"^3 clips are waiting for the LLM \(vid_a:") as waiting:
        build(tmp_path, server, scorer=False)
    assert waiting.value.count == 3  # the clips with a video; vid_gone's is rejected for good (no video)
    out = tmp_path / "out"
    assert not list(out.glob("records-*.jsonl"))  # no shard counts as finished
    assert json.loads((out / "manifest.json").read_text())["pending"] == 3
    down["now"] = False
    manifest, sampler = build(tmp_path, server, scorer=False)
    assert manifest.pending == 0 and sampler.requests == 3 * 5  # exactly the waiting clips' samples, once each
    keys = [json.loads(line)["key"] for f in sorted(out.glob("records-*.jsonl")) for line in f.read_text().splitlines()]
    reference, _ = build(tmp_path, server, scorer=False, out="reference")  # the same build with the LLM up all along
    expected = [
        json.loads(line)["key"]
        for f in sorted((tmp_path / "reference").glob("records-*.jsonl"))
        for line in f.read_text().splitlines()
    ]
    assert keys == expected and len(set(keys)) == len(keys)
    assert manifest.rejected == reference.rejected
