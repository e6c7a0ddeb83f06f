"""The trainer: exact resume, multi-process equivalence, checkpoints, bad records and bad configs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from embodiedgpt.cli import main
from embodiedgpt.data import examples as examples_module
from embodiedgpt.data.examples import ExampleError
from embodiedgpt.models import embodiedgpt as embodiedgpt_module
from embodiedgpt.training import trainer as trainer_module
from embodiedgpt.training.checkpoint import completed_checkpoints
from embodiedgpt.training.config import TrainConfig, resolve
from embodiedgpt.training.trainer import Trainer, TrainingInterrupted
from training_world import write_world


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, str]:
    return write_world(tmp_path_factory.mktemp("world"))


def _config(world: dict[str, str], out: Path, **overrides) -> TrainConfig:
    settings = {
        "stage": 0,
        "out": str(out),
        "data": [world["0"], world["1"] + ",weight=2"],  # text and images, augmented: every path of the loop
        "steps": 6,
        "batch_size": 4,
        "micro_batch_size": 2,
        "lr": 1e-3,
        "save_every": 2,
        "keep_last": 2,
        "eval_every": 3,
        "val_fraction": 0.1,
        "tensorboard": False,
        **overrides,
    }
    return TrainConfig(**settings)


def _assert_same_weights(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for name, tensor in want.items():
        torch.testing.assert_close(got[name], tensor, rtol=1e-4, atol=1e-6)


def _losses(result) -> list[float]:
    return [row["loss"] for row in result.history["train"]]


def test_interrupted_and_resumed_run_follows_the_uninterrupted_one(world, tmp_path):
    whole = Trainer(_config(world, tmp_path / "whole"), progress=False).run()

    def crash_after_step_3(info) -> None:
        if info.step == 3:
            raise KeyboardInterrupt

    interrupted = _config(world, tmp_path / "resumed")
    with pytest.raises(TrainingInterrupted, match="interrupted at step 3"):
        Trainer(interrupted, progress=False).run(callbacks=[crash_after_step_3])
    assert [p.name for p in completed_checkpoints(tmp_path / "resumed")] == ["step-00000002", "step-00000003"]
    (tmp_path / "resumed/checkpoints/step-00000004.partial").mkdir()  # a write killed half-way is ignored
    resumed = Trainer(interrupted, progress=False).run(resume=True)

    assert _losses(resumed) == pytest.approx(_losses(whole), rel=1e-6, abs=1e-7)
    assert [r["step"] for r in resumed.history["val"]] == [3, 6]
    final_whole, final_resumed = (load_file(str(r.final / "delta.safetensors")) for r in (whole, resumed))
    for name, tensor in final_whole.items():
        torch.testing.assert_close(final_resumed[name], tensor, rtol=1e-6, atol=1e-7)
    assert len(completed_checkpoints(tmp_path / "whole")) == 2  # keep_last
    assert (tmp_path / "whole/loss.png").stat().st_size > 0
    assert json.loads((tmp_path / "whole/metrics.json").read_text())["train"][-1]["step"] == 6


def test_a_run_with_a_trainable_parameter_that_never_had_a_gradient_resumes_exactly(world, tmp_path):
    # stage 1 on images alone with the vision tower trainable: the video embedding gets no gradient, so AdamW
    # holds (and the checkpoint saves) no state for it; the demo's stage 1 resumed after a kill was refused so
    settings = {"stage": 1, "data": [world["1"]], "extra_trainable": ["vision"], "steps": 3, "save_every": 1}
    whole = Trainer(_config(world, tmp_path / "whole", **settings), progress=False).run()

    def crash_after_step_2(info) -> None:
        if info.step == 2:
            raise KeyboardInterrupt

    interrupted = _config(world, tmp_path / "resumed", **settings)
    with pytest.raises(TrainingInterrupted):
        Trainer(interrupted, progress=False).run(callbacks=[crash_after_step_2])
    resumed = Trainer(interrupted, progress=False).run(resume=True)
    assert _losses(resumed) == pytest.approx(_losses(whole), rel=1e-6, abs=1e-7)
    again = Trainer(interrupted, progress=False).run(resume=True)  # a finished run, resumed: nothing to do
    assert _losses(again) == _losses(resumed)


def test_a_finished_run_is_not_overwritten_and_resume_refuses_changed_settings(world, tmp_path):
    config = _config(world, tmp_path / "run", steps=2)
    Trainer(config, progress=False).run()
    with pytest.raises(FileExistsError, match="already holds a training run; pass --resume"):
        Trainer(config, progress=False).run()
    with pytest.raises(ValueError, match=r"the run.s settings changed.*batch_size"):
        Trainer(_config(world, tmp_path / "run", steps=2, batch_size=8), progress=False).run(resume=True)


def _train_in_one_thread(args: list[str]) -> None:
    """`embodiedgpt train` in this process on one thread, as each of torchrun's processes runs (OMP_NUM_THREADS=1):
    the same sums in the same order, without a process's start (the CLI's imports, seconds)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["train", *args]) == 0
    finally:
        torch.set_num_threads(threads)


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["ddp", "fsdp"])
def test_two_gloo_processes_equal_one_process_with_the_same_global_batch(world, tmp_path, strategy):
    """Stage 0 trains all of the LLM: under FSDP each LLaMA layer is sharded over the two processes."""
    common = ["--stage", "0", "--steps", "3", "--batch-size", "4", "--micro-batch-size", "2", "--quiet"]
    data = ["--data", world["0"], "--data", world["1"], "--set", "tensorboard=false", "--set", "val_fraction=0"]
    common += [*data, "--set", f"strategy={strategy}", "--set", "save_every=2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    _train_in_one_thread(["--out", str(tmp_path / "one"), *common])
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    double = [*torchrun, "-m", "embodiedgpt.cli", "train", "--out", str(tmp_path / "two"), *common]
    done = subprocess.run(double, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    runs = [json.loads((tmp_path / name / "metrics.json").read_text())["train"] for name in ("one", "two")]
    assert [r["loss"] for r in runs[1]] == pytest.approx([r["loss"] for r in runs[0]], rel=1e-5)
    one, two = (load_file(str(tmp_path / name / "final/delta.safetensors")) for name in ("one", "two"))
    assert set(one) == set(two) and any(name.startswith("language_model.") for name in one)
    _assert_same_weights(two, one)
    assert json.loads((tmp_path / "two/run.json").read_text())["world_size"] == 2
    # the two-process checkpoint of step 2 holds whole tensors: one process resumes from it to the same end
    shutil.rmtree(tmp_path / "two/checkpoints/step-00000003")
    shutil.rmtree(tmp_path / "two/final")
    _train_in_one_thread(["--out", str(tmp_path / "two"), *common, "--resume"])
    _assert_same_weights(load_file(str(tmp_path / "two/final/delta.safetensors")), one)


def test_bad_records_stop_the_run_or_are_skipped_and_listed(world, tmp_path):
    pairs = Path(world["1"].split(":", 1)[1].split(",")[0])
    broken = tmp_path / "pairs.jsonl"
    broken.write_text(pairs.read_text() + json.dumps({"image": "missing.png", "caption": "gone"}) + "\n")
    spec = f"image-text:{broken},root={pairs.parent / 'images'}"
    with pytest.raises(ExampleError, match=r"pairs.jsonl:5: image not found"):
        Trainer(_config(world, tmp_path / "strict", data=[spec], steps=3, val_fraction=0), progress=False).run()
    lenient = _config(world, tmp_path / "lenient", data=[spec], steps=3, val_fraction=0, on_bad_record="skip")
    result = Trainer(lenient, progress=False).run()
    skipped = [json.loads(line) for line in (tmp_path / "lenient/skipped.jsonl").read_text().splitlines()]
    assert skipped and all("pairs.jsonl:5" in row["error"] for row in skipped)
    assert result.history["train"][-1]["step"] == 3


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"stage": 5}, "stage must be one of"),
        ({"precision": "fp8"}, "precision must be one of"),
        ({"steps": 0}, "steps must be >= 1, got 0"),
        ({"lr": -1.0}, "lr must be > 0, got -1.0"),
        ({"data": ["coco"]}, "expected FORMAT:PATH"),
        ({"init": "x", "model": {"vision.dtype": "bfloat16"}}, "a model from init keeps its saved config"),
        ({"learning_rate": 1.0}, "unknown key 'learning_rate'"),
        ({"lr": "abc"}, r"lr must be a finite number, got 'abc' \(str\)"),
        ({"max_grad_norm": "x"}, "max_grad_norm must be a finite number"),
        ({"betas": 5}, r"betas must be a list of 2 \(a finite number, a finite number\), got 5"),
        ({"betas": [0.9]}, r"betas must be a list of 2 .*got \[0\.9\]"),
        ({"betas": [0.9, 1.5]}, r"betas must each be in \[0, 1\)"),
        ({"model": 5}, "model must be a mapping, got 5"),
        ({"seed": 2**70}, r"seed must be in 0\.\.2\*\*32 - 1"),
        ({"data": "coco:x"}, r"data must be a list of strings, got 'coco:x' \(str\)"),
        ({"steps": "ten", "lr": "x"}, r"steps must be an integer, got 'ten' \(str\); lr must be a finite number"),
    ],
)
def test_bad_configs_are_named(settings, message):
    with pytest.raises(ValueError, match=message):
        resolve(settings, {})


def test_accumulation_must_divide_the_global_batch():
    config = TrainConfig(batch_size=6, micro_batch_size=4)
    with pytest.raises(ValueError, match="batch_size 6 is not a multiple of micro_batch_size x processes"):
        config.accumulation_steps(1)
    assert TrainConfig(batch_size=8, micro_batch_size=2).accumulation_steps(2) == 2


def test_cli_reads_a_toml_config_overrides_it_and_reports_errors(world, tmp_path, capsys):
    config_file = tmp_path / "train.toml"
    data = ", ".join(json.dumps(s) for s in (world["0"],))
    config_file.write_text(f"stage = 0\nsteps = 50\nbatch_size = 2\nmicro_batch_size = 2\ndata = [{data}]\n")
    out = tmp_path / "cli"
    args = ["train", "--config", str(config_file), "--out", str(out), "--steps", "2", "--quiet"]
    assert main([*args, "--set", "tensorboard=false"]) == 0
    assert json.loads((out / "run.json").read_text())["config"]["steps"] == 2
    assert "final training loss" in capsys.readouterr().out
    assert main([*args, "--set", "model.vision.hidden_size=48"]) == 2  # the run exists: refused before the model
    assert "already holds a training run" in capsys.readouterr().err
    assert main(["train", "--config", str(tmp_path / "none.toml")]) == 2
    assert "training config file not found" in capsys.readouterr().err


@pytest.mark.parametrize("stage", range(4))
def test_the_shipped_stage_configs_resolve(stage):
    path = Path(__file__).parents[1] / "configs" / "train" / f"stage{stage}.toml"
    config = resolve(TrainConfig.load(path), {})
    assert config.stage == stage and config.sources and config.optim.betas == (0.9, 0.98)


def test_half_precision_frozen_towers_train_under_autocast_only(world, tmp_path):
    half = {"vision.dtype": "bfloat16", "language.dtype": "bfloat16"}
    settings = {"stage": 2, "data": [world["2"]], "steps": 3, "model": half, "val_fraction": 0.0}
    with pytest.raises(ValueError, match=r"language.dtype=bfloat16: train it with precision bf16"):
        Trainer(_config(world, tmp_path / "fp32", **settings), progress=False).run()
    result = Trainer(_config(world, tmp_path / "bf16", precision="bf16", **settings), progress=False).run()
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in result.history["train"])
    delta = load_file(str(result.final / "delta.safetensors"))
    assert {t.dtype for t in delta.values()} == {torch.float32}  # fp32 master weights of the trained parts


def test_the_loss_before_issue_21_is_a_switch_away_and_trains_the_same(world, tmp_path, monkeypatch):
    """transformers' full logits (`lean_loss=false`) give the lean pass's losses up to float rounding."""
    settings = {"stage": 1, "data": [world["1"]], "steps": 3, "eval_every": 10}
    now = Trainer(_config(world, tmp_path / "now", **settings), progress=False).run()
    monkeypatch.setattr(embodiedgpt_module, "summed_answer_loss", None)  # the lean pass must not run
    before = Trainer(_config(world, tmp_path / "before", lean_loss=False, **settings), progress=False).run()
    assert _losses(before) == pytest.approx(_losses(now), rel=1e-5)


def test_training_batches_are_collated_in_the_data_thread_and_validation_inputs_once_before_it(
    world, tmp_path, monkeypatch
):
    """Off the step's path, and never two threads in the tokenizers at once: the validation inputs are collated
    once, in the loop's thread, before the data thread is given any batch, and every validation reuses them."""
    collate, submit = trainer_module.collate, ThreadPoolExecutor.submit
    submitted, calls = [], []

    def recording(examples, processor):
        in_main = threading.current_thread() is threading.main_thread()
        calls.append((in_main, in_main and not submitted))
        return collate(examples, processor)

    def tracked(self, *args, **kwargs):
        submitted.append(submit(self, *args, **kwargs))
        return submitted[-1]

    monkeypatch.setattr(trainer_module, "collate", recording)
    monkeypatch.setattr(ThreadPoolExecutor, "submit", tracked)
    trainer = Trainer(_config(world, tmp_path / "run", steps=4, eval_every=2), progress=False)
    result = trainer.run()
    assert sum(not in_main for in_main, _ in calls) == 4 * 2  # every step's two micro-batches, in the data thread
    validation = [before_the_thread for in_main, before_the_thread in calls if in_main]
    assert validation and all(validation)
    assert len(validation) == len(trainer.val_inputs)  # once, for the validations at steps 2 and 4 alike
    assert len(result.history["val"]) == 2


def test_the_frame_cache_decodes_each_file_once_and_trains_the_same(world, tmp_path, monkeypatch):
    """Later epochs read the kept frames: the same losses to the bit, each image decoded once with the cache on."""
    decode, decoded = examples_module._decode, []

    def counting(record, num_frames):
        decoded.append(record.image)
        return decode(record, num_frames)

    monkeypatch.setattr(examples_module, "_decode", counting)
    settings = {"stage": 1, "data": [world["1"]], "steps": 8, "eval_every": 100, "save_every": 100}
    kept = Trainer(_config(world, tmp_path / "kept", **settings), progress=False).run()
    reads_kept, decoded[:] = list(decoded), []
    fresh = Trainer(_config(world, tmp_path / "fresh", frame_cache_mib=0, **settings), progress=False).run()
    assert _losses(kept) == _losses(fresh)
    assert len(reads_kept) == len(set(reads_kept)) < len(decoded)  # 32 examples of fewer files
