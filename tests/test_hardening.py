"""Hostile inputs (issue 19, first part): no model folder runs its own code, no narration escapes its folders,
and image files never reach a Ghostscript decoder."""

from __future__ import annotations

import io
import json
import sys

import pytest

from embodiedgpt.egocot.keyframes import find_video
from embodiedgpt.egocot.pipeline import safe_name
from embodiedgpt.processing.tokenizers import load_tokenizer
from embodiedgpt.processing.video import read_image


def test_a_tokenizer_folder_with_its_own_code_is_refused_without_running_it(processor, tmp_path, monkeypatch):
    folder = tmp_path / "tokenizer"
    processor.tokenizer.save_pretrained(folder)
    config = json.loads((folder / "tokenizer_config.json").read_text())
    config.pop("tokenizer_class", None)
    config["auto_map"] = {"AutoTokenizer": ["evil.EvilTokenizer", "evil.EvilTokenizer"]}
    (folder / "tokenizer_config.json").write_text(json.dumps(config))
    marker = tmp_path / "the code ran"
    (folder / "evil.py").write_text(f"import pathlib\npathlib.Path({str(marker)!r}).write_text('ran')\n")
    monkeypatch.setattr(sys, "stdin", io.StringIO("y\n"))  # a user who would answer "yes" to transformers' prompt
    with pytest.raises(ValueError, match=r"needs its own Python code \(auto_map\); refused"):
        load_tokenizer(folder)
    assert not marker.exists()


def test_video_ids_and_clip_names_stay_inside_their_folders(tmp_path):
    videos, outside = tmp_path / "videos", tmp_path / "outside"
    videos.mkdir()
    outside.mkdir()
    (outside / "vid.mp4").write_bytes(b"")
    (videos / "ok.mp4").write_bytes(b"")
    assert find_video(videos, "ok") == (videos / "ok.mp4").resolve()
    for uid in ("../outside/vid", str(outside / "vid")):
        with pytest.raises(ValueError, match="resolves outside the videos folder"):
            find_video(videos, uid)
    (videos / "link.mp4").symlink_to(outside / "vid.mp4")
    with pytest.raises(ValueError, match="resolves outside"):
        find_video(videos, "link")
    names = {safe_name(key) for key in ("../../x/vid:pass_1:3", "../../x/vid_pass_1_3", "abc:pass_1:0")}
    assert len(names) == 3  # distinct keys keep distinct names
    assert all("/" not in n and not n.startswith(".") and ".." not in n for n in names)


def test_an_eps_file_is_not_an_image(tmp_path):
    path = tmp_path / "scene.png"
    path.write_bytes(b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 8 8\nshowpage\n")
    with pytest.raises(ValueError, match="cannot read image"):
        read_image(path)


def _png_url(side: int, colour: tuple[int, int, int]) -> str:
    import base64

    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (side, side), colour).save(buffer, "PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def test_many_large_video_frames_decode_only_the_keyframes_and_small(processor):
    import tracemalloc

    import numpy as np

    from embodiedgpt.serving.chat import read_frames
    from embodiedgpt.serving.inputs import Limits, PictureReader

    urls = [_png_url(2048, (k, 0, 0)) for k in range(64)]  # solid frames: a small body, 12 MB each decoded
    tracemalloc.start()
    frames = read_frames(urls, "frames", PictureReader(Limits(), processor.image_size), processor.num_frames)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(frames) == processor.num_frames == 8
    assert [int(f[0, 0, 0]) for f in frames] == [4, 12, 20, 28, 36, 44, 52, 60]  # the keyframes, in order
    assert max(f.shape[0] for f in frames) < 4 * processor.image_size  # decoded small, not 2048 x 2048
    assert peak < 64 * 2**20  # far below the 64 x 12 MB of decoding every frame at full size
    pixels = processor.preprocess_videos([frames])
    assert pixels.shape == (1, 8, 3, processor.image_size, processor.image_size) and np.isfinite(pixels.numpy()).all()


@pytest.mark.bad_input
@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("empty.csv", "", r"empty\.csv: not an EgoClip table with columns"),
        ("ragged.csv", "video_uid,narration_time,clip_text\nv1,1.0\n", "not an EgoClip table"),
        (
            "ragged_long.csv",
            "video_uid,narration_time,clip_text\n" + "v1,1.0,C opens it\n" * 40 + "v1,2.0\n",
            r"ragged_long\.csv:42: the row's fields do not match the header's columns",
        ),
        (
            "negative.csv",
            "video_uid,narration_time,clip_text\nv1,-3,C opens\n",
            r"timestamp -3\.0 s: expected a finite",
        ),
        ("huge.csv", "video_uid,narration_time,clip_text\nv1,1e9,C opens\n", r"timestamp 1000000000\.0 s"),
        (
            "nan.json",
            '{"v": {"narration_pass_1": {"narrations": [{"timestamp_sec": NaN, "narration_text": "#C C x"}]}}}',
            "timestamp nan s",
        ),
    ],
)
def test_bad_narration_files_are_named_not_tracebacks(tmp_path, name, text, message):
    from embodiedgpt.egocot.narrations import NarrationFormatError, load_narrations

    (tmp_path / name).write_text(text)
    with pytest.raises(NarrationFormatError, match=message):
        load_narrations(tmp_path / name)


def test_a_model_with_nan_weights_refuses_to_answer(model):
    import torch

    from embodiedgpt.inference import GenerationOptions, respond
    from embodiedgpt.processing.processor import Message

    with torch.no_grad():
        model.language_model.lm_head.weight[0, 0] = float("nan")
    with pytest.raises(ValueError, match="the model's logits are NaN or infinite"):
        respond(model, [Message("human", "hello")], None, GenerationOptions(max_new_tokens=3))
    with pytest.raises(ValueError, match="NaN or infinite"):
        respond(model, [Message("human", "hello")], None, GenerationOptions(max_new_tokens=3, do_sample=True, top_k=2))


def test_a_broken_processor_folder_names_its_file(model, tmp_path):
    from embodiedgpt.processing.processor import EmbodiedGPTProcessor

    model.processor.save_pretrained(tmp_path / "p")
    settings = json.loads((tmp_path / "p/processor_config.json").read_text())
    (tmp_path / "p/processor_config.json").write_text(json.dumps(settings | {"colour": "red"}))
    with pytest.raises(ValueError, match=r"processor_config\.json: unexpected \['colour'\]; the processor settings"):
        EmbodiedGPTProcessor.from_pretrained(tmp_path / "p")
    (tmp_path / "p/processor_config.json").write_text(json.dumps(settings))
    (tmp_path / "p/tokenizer/tokenizer.json").write_text("{broken")
    with pytest.raises(ValueError, match=r"tokenizer folder .*tokenizer cannot be read"):
        EmbodiedGPTProcessor.from_pretrained(tmp_path / "p")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from fastapi.testclient import TestClient

    from embodiedgpt.serving.app import create_app
    from embodiedgpt.serving.engine import Engine
    from embodiedgpt.serving.inputs import Limits
    from serving_world import make_world

    model_dir, _ = make_world(tmp_path_factory.mktemp("hardening"))
    engine = Engine.from_folder(model_dir, max_waiting=2)
    limits = Limits(max_new_tokens=8, max_request_pixels=8 * 512 * 512)
    return engine, TestClient(create_app(engine, limits=limits), raise_server_exceptions=False)


def _video_chat(urls: list[str]) -> dict:
    content = [{"type": "text", "text": "What happens?"}, {"type": "video", "frames": [{"url": u} for u in urls]}]
    return {"model": "model", "messages": [{"role": "user", "content": content}], "max_tokens": 2}


def test_a_full_house_refuses_many_large_frames_before_decoding_any(served, monkeypatch):
    import tracemalloc

    from embodiedgpt.serving.inputs import PictureReader

    engine, client = served
    decoded = []
    original = PictureReader.picture
    monkeypatch.setattr(
        PictureReader, "picture", lambda self, data, where: decoded.append(where) or original(self, data, where)
    )
    urls = [_png_url(2048, (k, 0, 0)) for k in range(64)]
    requests = {
        "/v1/chat/completions": _video_chat(urls),
        "/v1/plan": {"task": "t", "frames": [{"url": u} for u in urls], "max_tokens": 2},
    }
    engine.admission.inside = engine.admission.limit
    tracemalloc.start()
    try:
        for path, payload in requests.items():
            response = client.post(path, json=payload)
            assert response.status_code == 503 and response.json()["error"]["type"] == "server_busy"
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        engine.admission.inside = 0
    assert decoded == []  # nothing was decoded for a request that could not get in
    assert peak < 16 * 2**20  # the bodies' own size, not 64 x 12 MB of frames


def test_a_request_over_its_decoded_pixel_budget_is_refused(served):
    engine, client = served
    small = client.post("/v1/chat/completions", json=_video_chat([_png_url(512, (k, 0, 0)) for k in range(8)]))
    assert small.status_code == 200, small.text  # 8 keyframes of 512^2: the whole budget
    big = client.post("/v1/chat/completions", json=_video_chat([_png_url(600, (k, 0, 0)) for k in range(8)]))
    assert big.status_code == 400
    message = big.json()["error"]["message"]
    assert "frames[5]: 600x600 pixels would take the request over 2097152 decoded pixels" in message
    assert engine.admission.inside == 0  # the place was given back


def test_text_is_tokenised_outside_the_models_lock(served):
    import threading

    engine, client = served
    answers = []
    long_prompt = {"model": "model", "messages": [{"role": "user", "content": "drawer " * 400}], "max_tokens": 2}
    asking = threading.Thread(target=lambda: answers.append(client.post("/v1/chat/completions", json=long_prompt)))
    with engine.lock:  # a long generation holds the model
        asking.start()
        asking.join(timeout=60)
        refused_while_busy = not asking.is_alive()
    asking.join()
    assert refused_while_busy  # the prompt was read, and refused, without waiting for the model
    assert answers[0].status_code == 400 and "more than max_length=256" in answers[0].json()["error"]["message"]


def test_an_unexpected_failure_answers_500_without_the_servers_details(served, monkeypatch, caplog):
    engine, client = served

    def broken(*args, **kwargs):
        raise RuntimeError("cannot open /srv/models/secret/weights.bin (pid 4242)")

    monkeypatch.setattr(engine, "reply", broken)
    body = {"model": "model", "messages": [{"role": "user", "content": "hi"}], "max_tokens": 2}
    with caplog.at_level("ERROR", logger="embodiedgpt.serving"):
        response = client.post("/v1/chat/completions", json=body)
    assert response.status_code == 500
    message = response.json()["error"]["message"]
    assert "/srv" not in message and "4242" not in message and message.startswith("internal error (RuntimeError)")
    reference = message.rsplit(" ", 1)[-1]
    assert any(reference in record.getMessage() and record.exc_info for record in caplog.records)
    assert client.get("/healthz").status_code == 200  # and the server lives on
