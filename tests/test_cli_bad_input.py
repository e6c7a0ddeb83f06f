"""Hostile command lines: every expected error is one line `embodiedgpt: error: ...` naming what was wrong, with
exit status 2 and never a traceback."""

from __future__ import annotations

import json

import pytest

from embodiedgpt.cli import main

pytestmark = pytest.mark.bad_input


@pytest.fixture
def files(tmp_path):
    """Broken inputs of every kind the commands read."""
    (tmp_path / "list_model").mkdir()
    (tmp_path / "list_model/config.json").write_text("[1, 2]")
    (tmp_path / "null_layers").mkdir()
    (tmp_path / "null_layers/config.json").write_text(json.dumps({"language": {"num_hidden_layers": None}}))
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "videos").mkdir()
    (tmp_path / "videos/v.mp4").write_bytes(b"")
    (tmp_path / "no_videos").mkdir()
    (tmp_path / "narration.json").write_text(json.dumps({"v": {"narration_pass_1": {"narrations": []}}}))
    for name, text in {
        "lr.toml": 'lr = "abc"',
        "grad.toml": 'max_grad_norm = "x"',
        "betas.toml": "betas = 5",
        "betas1.toml": "betas = [0.9]",
        "model.toml": "model = 5",
        "data.toml": 'data = "coco:x"',
        "steps.toml": 'steps = "ten"',
        "unknown.toml": "learning_rate = 1.0",
        "broken.toml": "steps = = 3",
        "bench.toml": "[bc]\nsteps = 0",
    }.items():
        (tmp_path / name).write_text(text + "\n")
    return tmp_path


def _ego(files, *extra: str, narrations: str = "narration.json", videos: str = "videos") -> list[str]:
    llm = ["--llm-base-url", "http://127.0.0.1:9/v1", "--llm-model", "m"]
    paths = ["--narrations", str(files / narrations), "--videos", str(files / videos), "--out", str(files / "ego")]
    return ["egocot", "build", *paths, *llm, *extra]


CASES = [
    (
        lambda f: ["init", "--set", "vision.hidden_size=abc", "--out", str(f / "m")],
        "vision.hidden_size must be an integer",
    ),
    (lambda f: ["init", "--set", 'vision.hidden_size="32"', "--out", str(f / "m")], "got '32' (str)"),
    (lambda f: ["init", "--set", "vision.patch_size=0", "--out", str(f / "m")], "vision.patch_size must be >= 1"),
    (lambda f: ["init", "--set", "language.num_hidden_layers=null", "--out", str(f / "m")], "got None"),
    (lambda f: ["init", "--set", "wings=2", "--out", str(f / "m")], "unknown key 'wings'"),
    (lambda f: ["init", "--set", "vision.hidden_size", "--out", str(f / "m")], "expected KEY=VALUE"),
    (lambda f: ["info", "--model", str(f / "list_model")], "model must be a mapping, got [1, 2] (list)"),
    (lambda f: ["info", "--model", str(f / "null_layers")], "language.num_hidden_layers must be an integer"),
    (lambda f: ["info", "--model", str(f / "nowhere")], "config file not found"),
    (lambda f: ["train", "--config", str(f / "lr.toml")], "lr must be a finite number, got 'abc'"),
    (lambda f: ["train", "--config", str(f / "grad.toml")], "max_grad_norm must be a finite number"),
    (lambda f: ["train", "--config", str(f / "betas.toml")], "betas must be a list of 2"),
    (lambda f: ["train", "--config", str(f / "betas1.toml")], "got [0.9]"),
    (lambda f: ["train", "--config", str(f / "model.toml")], "model must be a mapping, got 5"),
    (lambda f: ["train", "--config", str(f / "data.toml")], "data must be a list of strings"),
    (lambda f: ["train", "--config", str(f / "steps.toml")], "steps must be an integer, got 'ten'"),
    (lambda f: ["train", "--config", str(f / "unknown.toml")], "unknown key 'learning_rate'"),
    (lambda f: ["train", "--config", str(f / "broken.toml")], "is not valid TOML"),
    (lambda f: ["train", "--set", "seed=1180591620717411303424"], "seed must be in 0..2**32 - 1"),
    (lambda f: ["train", "--set", "stage=7"], "stage must be one of 0, 1, 2, 3"),
    (lambda f: _ego(f, narrations="empty.csv"), "not an EgoClip table"),
    (lambda f: _ego(f, "--limit", "-1"), "limit must be >= 1, got -1"),
    (lambda f: _ego(f, "--size", "0"), "size must be >= 8, got 0"),
    (lambda f: _ego(f, "--shard-size", "0"), "shard_size must be >= 1, got 0"),
    (lambda f: _ego(f, videos="missing"), "videos folder not found"),
    (lambda f: _ego(f, videos="no_videos"), "holds no videos"),
    (
        lambda f: ["control", "benchmark", "--suite", "metaworld", "--set", "bc.steps=abc"],
        "bc.steps must be an integer",
    ),
    (lambda f: ["control", "benchmark", "--suite", "metaworld", "--set", "seeds=0"], "seeds must be >= 1, got 0"),
    (lambda f: ["control", "benchmark", "--suite", "metaworld", "--config", str(f / "bench.toml")], "bc.steps must be"),
    (lambda f: ["control", "benchmark", "--suite", "metaworld", "--set", "views=[]"], "must not be empty"),
    (
        lambda f: ["control", "benchmark", "--suite", "metaworld", "--device", "gpu"],
        "device must be 'cpu', 'cuda' or 'cuda:N', got 'gpu'",
    ),
    (lambda f: ["serve", "--model", str(f / "m"), "--device", "cuda:99"], "--device 'cuda:99': "),  # no such GPU
    (lambda f: ["demo", "--set", "bc_steps=-1", "--out", str(f / "d")], "bc_steps must be >= 1, got -1"),
    (lambda f: ["demo", "--set", "colour=red", "--out", str(f / "d")], "unknown key 'colour'"),
    (
        lambda f: ["record", "--suite", "metaworld", "--task", "t", "--out", str(f / "r"), "--set", "seed=-1"],
        "seed must be",
    ),
    (
        lambda f: ["plan", "--model", str(f / "nowhere"), "--image", str(f / "x.png")],
        "is not a saved EmbodiedGPT model",
    ),
]


@pytest.mark.parametrize(("argv", "message"), CASES)
def test_a_bad_command_line_is_one_named_error(files, capsys, argv, message):
    assert main(argv(files)) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("embodiedgpt: error: ") and captured.err.count("\n") == 1, captured.err
    assert message in captured.err and "Traceback" not in captured.err + captured.out
