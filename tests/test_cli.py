import json

import numpy as np
import pytest
from PIL import Image

from embodiedgpt.cli import main


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("model")
    assert main(["init", "--preset", "tiny", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def image_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("img") / "scene.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (48, 48, 3), dtype=np.uint8)).save(path)
    return path


@pytest.fixture(scope="module")
def clip_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("clip") / "EGO_1.npy"
    np.save(path, np.random.default_rng(0).integers(0, 256, (8, 3, 32, 32), dtype=np.uint8))
    return path


def test_caption_vqa_and_chat_run_on_a_saved_model(model_dir, image_file, clip_file, capsys):
    assert main(["caption", "--model", str(model_dir), "--image", str(image_file), "--max-new-tokens", "4"]) == 0
    assert (
        main(
            [
                "vqa",
                "--model",
                str(model_dir),
                "--video",
                str(clip_file),
                "--question",
                "What?",
                "--ground",
                "--max-new-tokens",
                "4",
                "--sample",
                "--seed",
                "1",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "chat",
                "--model",
                str(model_dir),
                "--image",
                str(image_file),
                "--message",
                "Hi",
                "--message",
                "And then?",
                "--max-new-tokens",
                "3",
            ]
        )
        == 0
    )
    assert capsys.readouterr().out.count("assistant> ") == 2


def test_plan_prints_text_and_json(model_dir, clip_file, capsys):
    assert (
        main(
            [
                "plan",
                "--model",
                str(model_dir),
                "--video",
                str(clip_file),
                "--task",
                "open the drawer",
                "--max-new-tokens",
                "4",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    payload = json.loads(out[out.index("{") :])
    assert set(payload) >= {"text", "plan"}
    # a random model writes no parseable plan: the reason is reported, never a made-up plan
    assert payload["plan"] is None and "parse_error" in payload


def test_info_reports_parameters(capsys):
    assert main(["info", "--preset", "paper"]) == 0
    assert "| language_model | 6,738,432,000 | 0 |" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--image", "missing.png"], "image not found: missing.png"),
        (["--video", "missing.mp4"], "video not found"),
        (["--image", "{clip}"], "looks like a video"),
        (["--image", "{bad}"], "cannot read image"),
        (["--video", "{wrong}"], "expected (T, 3, H, W)"),
    ],
)
def test_bad_inputs_get_one_line_errors(model_dir, clip_file, tmp_path, capsys, args, message):
    (tmp_path / "bad.png").write_bytes(b"nope")
    np.save(tmp_path / "wrong.npy", np.zeros((8, 5)))
    names = {"{clip}": str(clip_file), "{bad}": str(tmp_path / "bad.png"), "{wrong}": str(tmp_path / "wrong.npy")}
    args = [names.get(a, a) for a in args]
    assert main(["caption", "--model", str(model_dir), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("embodiedgpt: error:") and message in err and "\n" not in err


def test_empty_prompts_and_missing_model_are_reported(model_dir, image_file, tmp_path, capsys):
    assert main(["vqa", "--model", str(model_dir), "--image", str(image_file), "--question", " "]) == 2
    assert "--question is empty" in capsys.readouterr().err
    assert main(["plan", "--model", str(model_dir), "--image", str(image_file), "--task", ""]) == 2
    assert "--task is empty" in capsys.readouterr().err
    assert main(["caption", "--model", str(tmp_path), "--image", str(image_file)]) == 2
    assert "not a saved EmbodiedGPT model" in capsys.readouterr().err
    assert main(["init", "--out", str(tmp_path / "m"), "--set", "vision.width=3"]) == 2
    assert "unknown key 'vision.width'" in capsys.readouterr().err


def test_chat_reads_turns_from_stdin_until_exit(model_dir, image_file, monkeypatch, capsys):
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO("Hello\n\nWhat now?\nexit\nnever sent\n"))
    assert main(["chat", "--model", str(model_dir), "--image", str(image_file), "--max-new-tokens", "2"]) == 0
    assert capsys.readouterr().out.count("assistant> ") == 2


def test_record_check_and_evaluate_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "demos"
    argv = ["record", "--suite", "metaworld", "--task", "drawer-open-v3", "--episodes", "1", "--cameras", "left"]
    assert main([*argv, "--size", "16", "--out", str(out)]) == 0
    assert "1 episodes" in capsys.readouterr().out
    assert main(["check-dataset", str(out)]) == 0
    assert "well formed" in capsys.readouterr().out
    (out / "meta/stats.json").unlink()
    assert main(["check-dataset", str(out)]) == 1
    assert "missing meta/stats.json" in capsys.readouterr().out
    evaluation = tmp_path / "eval"
    argv = ["evaluate", "--suite", "kitchen", "--task", "microwave", "--policy", "random", "--episodes", "1"]
    assert main([*argv, "--size", "16", "--num-envs", "1", "--out", str(evaluation)]) == 0
    assert "| kitchen | microwave | left | 1 | 0 % | 0 % |" in capsys.readouterr().out
    assert (evaluation / "success.png").is_file() and (evaluation / "microwave/left/eval_info.json").is_file()


def test_verify_experts_fails_below_target(tmp_path, capsys):
    argv = ["verify-experts", "--suite", "metaworld", "--task", "button-press-topdown-v3", "--episodes", "1"]
    assert main([*argv, "--size", "16", "--num-envs", "1", "--out", str(tmp_path)]) == 0
    assert main([*argv, "--size", "16", "--num-envs", "1", "--out", str(tmp_path), "--target", "1.01"]) == 1
    assert "below the 101 % target: button-press-topdown-v3" in capsys.readouterr().out


def test_simulation_errors_are_one_line(capsys):
    assert main(["record", "--suite", "kitchen", "--task", "kettle", "--out", "x", "--episodes", "1"]) == 2
    assert "embodiedgpt: error: kitchen task 'kettle'" in capsys.readouterr().err
