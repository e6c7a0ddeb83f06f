"""The REST API through FastAPI's TestClient: every endpoint, its errors, batching and back-pressure."""

from __future__ import annotations

import base64
import json
import threading

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from embodiedgpt.inference import GenerationOptions, Visual, respond
from embodiedgpt.processing.processor import Message
from embodiedgpt.serving.actions import ActionServer
from embodiedgpt.serving.app import create_app
from embodiedgpt.serving.engine import Busy, streamed_text
from embodiedgpt.serving.inputs import Limits, array_to_json
from serving_world import ACTION_DIM, STATE_DIM, image, png_data_url, served_world

TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
EPS = b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 8 8\nshowpage\n"
EPS_DATA_URL = "data:image/png;base64," + base64.b64encode(EPS).decode()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("serving")
    engine, actions, model_dir = served_world(root)
    (root / "images").mkdir()
    from PIL import Image

    Image.fromarray(image(5)).save(root / "images" / "scene.png")
    limits = Limits(max_new_tokens=16, max_body_bytes=2_000_000, max_image_side=512, local_image_root=root / "images")
    client = TestClient(create_app(engine, actions=actions, limits=limits, token=TOKEN), raise_server_exceptions=False)
    yield {"engine": engine, "actions": actions, "client": client, "root": root, "model_dir": model_dir}
    actions.close()


def chat(client, content, **extra):
    body = {"model": "model", "messages": [{"role": "user", "content": content}], "max_tokens": 6, **extra}
    return post_json(client, "/v1/chat/completions", body)


def post_json(client, path: str, body: dict):
    """JSON as a client sends it (ASCII with escapes), so that a lone surrogate reaches the server as "\\ud800"."""
    return client.post(path, content=json.dumps(body).encode(), headers={**AUTH, "Content-Type": "application/json"})


def image_message(url: str, text: str = "What is on the table?") -> list[dict]:
    return [{"type": "text", "text": text}, {"type": "image_url", "image_url": {"url": url}}]


def test_health_and_models_and_auth(world):
    client = world["client"]
    assert client.get("/healthz").json() == {"status": "ok", "model": "model", "policy": True}
    denied = client.get("/v1/models")
    assert denied.status_code == 401 and denied.json()["error"]["type"] == "authentication_error"
    assert client.get("/v1/models", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.get("/v1/models", headers=AUTH).json()["data"][0]["id"] == "model"


def test_chat_answers_what_the_library_answers(world):
    engine, client = world["engine"], world["client"]
    picture = image(1)
    response = chat(client, image_message(png_data_url(picture)))
    assert response.status_code == 200
    body = response.json()
    assert body["object"] == "chat.completion" and body["choices"][0]["finish_reason"] in ("stop", "length")
    assert body["usage"]["completion_tokens"] <= 6 and body["usage"]["prompt_tokens"] > 4
    visual = Visual(engine.processor.preprocess_images(picture), "image")
    expected = respond(
        engine.model,
        [Message("human", "<image>\nWhat is on the table?")],
        visual,
        GenerationOptions(max_new_tokens=6, top_k=0, top_p=1.0),
    )
    assert body["choices"][0]["message"]["content"] == expected


def test_streaming_sends_the_same_text_as_server_sent_events(world):
    client, url = world["client"], png_data_url(image(2))
    whole = chat(client, image_message(url)).json()["choices"][0]["message"]["content"]
    response = chat(client, image_message(url), stream=True)
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/event-stream")
    events = [line.removeprefix("data: ") for line in response.text.splitlines() if line.startswith("data: ")]
    assert events[-1] == "[DONE]"
    chunks = [json.loads(e) for e in events[:-1]]
    assert chunks[0]["choices"][0]["delta"]["role"] == "assistant"
    assert "".join(c["choices"][0]["delta"].get("content", "") for c in chunks) == whole
    assert chunks[-1]["choices"][0]["finish_reason"] in ("stop", "length")


def test_streamed_text_never_sends_a_piece_of_a_stop_string():
    assert "".join(streamed_text(iter([" Hel", "lo #", "## Human: more"]), ())) == "Hello"
    assert "".join(streamed_text(iter(["grasp(cup) ", "THEN", " lift"]), ("THEN",))) == "grasp(cup)"
    assert "".join(streamed_text(iter(["a b", " c"]), ())) == "a b c"


def test_multi_turn_system_and_local_images(world):
    client, root = world["client"], world["root"]
    body = {
        "model": "model",
        "max_tokens": 4,
        "messages": [
            {"role": "system", "content": "Answer briefly."},
            {"role": "user", "content": image_message(str(root / "images" / "scene.png"))},
            {"role": "assistant", "content": "A cup."},
            {"role": "user", "content": "And its colour?"},
        ],
    }
    assert client.post("/v1/chat/completions", json=body, headers=AUTH).status_code == 200
    outside = chat(client, image_message("/etc/hostname"))
    assert outside.status_code == 400 and "outside the allowed folder" in outside.json()["error"]["message"]


@pytest.mark.bad_input
@pytest.mark.parametrize(
    ("content", "extra", "message"),
    [
        (image_message("https://example.com/a.png"), {}, "remote URLs are not fetched"),
        (image_message("data:image/png;base64,!!!"), {}, "not valid base64"),
        (image_message("data:image/png;base64,aGVsbG8="), {}, "not a readable"),
        (image_message(png_data_url(image(1))) * 2, {}, "one image"),
        ("hi", {"max_tokens": 999}, "over this server's limit of 16"),
        ("hi", {"n": 2}, "only one choice"),
        ("hi", {"stop": ["", "x"]}, "non-empty strings"),
        ("write <image> here", {}, "may not contain <image>"),
        ("", {}, "the message is empty"),
        ("hi", {"temperature": 5}, "temperature"),
        (image_message(EPS_DATA_URL), {}, "not a readable PNG / JPEG / WebP image"),  # no Ghostscript
        ("\ud800 x", {}, "not valid Unicode text"),
        ("a" * 32_001, {}, "32001 characters; at most 32000"),
        ("hi", {"stop": ["x" * 65]}, "stop[0]: 65 characters; at most 64"),
    ],
)
def test_bad_chat_requests_get_a_400_that_says_why(world, content, extra, message):
    response = chat(world["client"], content, **extra)
    assert response.status_code == 400, response.text
    assert message in response.json()["error"]["message"]


def test_other_bad_requests(world):
    client = world["client"]
    big = image_message(png_data_url(image(0, size=600)))
    assert "at most 512 per side" in chat(client, big).json()["error"]["message"]
    wrong = client.post(
        "/v1/chat/completions", json={"model": "gpt-4", "messages": [{"role": "user", "content": "hi"}]}, headers=AUTH
    )
    assert wrong.status_code == 404 and "not served here" in wrong.json()["error"]["message"]
    last = {"model": "model", "messages": [{"role": "user", "content": "a"}, {"role": "assistant", "content": "b"}]}
    assert "last message" in client.post("/v1/chat/completions", json=last, headers=AUTH).json()["error"]["message"]
    broken = client.post(
        "/v1/chat/completions", content=b"{not json", headers={**AUTH, "content-type": "application/json"}
    )
    assert broken.status_code == 400 and broken.json()["error"]["type"] == "invalid_request_error"
    huge = client.post("/v1/chat/completions", content=b"x" * 2_000_001, headers=AUTH)
    assert huge.status_code == 413
    assert client.get("/v1/chat/completions", headers=AUTH).status_code == 405
    assert client.get("/nowhere").json()["error"]["type"] == "not_found"


def test_plan_from_an_image_or_frames(world):
    client, url = world["client"], png_data_url(image(3))
    response = client.post("/v1/plan", json={"task": "open the drawer", "image": url, "max_tokens": 8}, headers=AUTH)
    assert response.status_code == 200
    body = response.json()
    assert isinstance(body["plan"], str) and (body["parsed"] is not None or body["parse_error"])
    frames = client.post(
        "/v1/plan", json={"task": "open it", "frames": [{"url": url}] * 8, "max_tokens": 4}, headers=AUTH
    )
    assert frames.status_code == 200
    both = client.post("/v1/plan", json={"task": "x", "image": url, "frames": [{"url": url}]}, headers=AUTH)
    assert both.status_code == 400 and "exactly one" in both.json()["error"]["message"]
    blank = client.post("/v1/plan", json={"task": "   ", "image": url, "max_tokens": 4}, headers=AUTH)
    assert (
        blank.status_code == 400 and blank.json()["error"]["message"] == "task: it is blank; give the task to plan for"
    )
    many = client.post("/v1/plan", json={"task": "x", "frames": [{"url": url}] * 65, "max_tokens": 4}, headers=AUTH)
    assert "at most 64" in many.json()["error"]["message"]


def test_act_keeps_the_session_plan_and_matches_the_policy(world, monkeypatch):
    client, actions = world["client"], world["actions"]
    picture, state = image(4), np.arange(STATE_DIM, dtype=np.float32)
    first = client.post(
        "/v1/act",
        json={
            "session_id": "robot-1",
            "task": "open the drawer",
            "observation": {"image": array_to_json(picture), "state": state.tolist()},
        },
        headers=AUTH,
    )
    assert first.status_code == 200, first.text
    body = first.json()
    assert body["step"] == 1 and len(body["action"]) == ACTION_DIM and body["plan"]
    with torch.no_grad():
        features = actions.policy.extractor.features(actions.policy.extractor.observe(picture[None], [body["plan"]]))
        expected = actions.policy.head.act(torch.cat([features, torch.as_tensor(state)[None]], dim=1)).numpy()[0]
    np.testing.assert_allclose(body["action"], expected, rtol=1e-4, atol=1e-6)

    planned = []
    monkeypatch.setattr(actions.policy.extractor, "text_for", lambda *a: planned.append(a) or "new plan")
    as_png = png_data_url(picture).partition(",")[2]
    second = client.post(
        "/v1/act",
        json={"session_id": "robot-1", "observation": {"image": as_png, "state": array_to_json(state)}},
        headers=AUTH,
    ).json()
    assert second["step"] == 2 and second["plan"] == body["plan"] and not planned  # no re-planning mid-episode
    np.testing.assert_allclose(second["action"], body["action"], rtol=1e-5)  # PNG and json-numpy: same image
    reset = client.post(
        "/v1/act",
        json={
            "session_id": "robot-1",
            "reset": True,
            "observation": {"image": picture.tolist(), "state": state.tolist()},
        },
        headers=AUTH,
    ).json()
    assert reset["step"] == 1 and reset["plan"] == "new plan" and len(planned) == 1


@pytest.mark.bad_input
@pytest.mark.parametrize(
    ("body", "message"),
    [
        ({"session_id": "new", "observation": {"image": image(0).tolist(), "state": [0] * STATE_DIM}}, "needs 'task'"),
        (
            {"session_id": "s", "task": "t", "observation": {"image": image(0).tolist(), "state": [0, 1]}},
            f"this policy expects {STATE_DIM}",
        ),
        ({"session_id": "s", "task": "t", "observation": {"image": [[1, 2]], "state": [0] * 4}}, "expected (H, W, 3)"),
        (
            {
                "session_id": "s",
                "task": "t",
                "observation": {"image": {"__numpy__": "AAAA", "dtype": "|u1", "shape": [9, 9, 3]}},
            },
            "do not fill shape",
        ),
        (
            {"session_id": "s", "task": "t", "observation": {"image": image(0).tolist(), "state": ["a"]}},
            "expected numbers",
        ),
        ({"session_id": "", "task": "t", "observation": {"image": 1}}, "session_id"),
        (
            {"session_id": "s", "task": "t", "observation": {"image": np.zeros((0, 5, 3)).tolist()}},
            "expected (H, W, 3)",
        ),
        (
            {"session_id": "s", "task": "t", "observation": {"image": array_to_json(np.zeros((0, 5, 3), np.uint8))}},
            "holds no pixels",
        ),
        (
            {"session_id": "s", "task": "t", "observation": {"image": array_to_json(np.full((4, 4, 3), np.nan))}},
            "not NaN or infinity",
        ),
        (
            {"session_id": "s", "task": "\udfff", "observation": {"image": image(0).tolist()}},
            "task: Input should be a valid string",
        ),
    ],
)
def test_bad_act_requests(world, body, message):
    response = post_json(world["client"], "/v1/act", body)
    assert response.status_code == 400 and message in response.json()["error"]["message"]


def test_concurrent_steps_share_one_forward_pass(world):
    actions = world["actions"]
    before = len(actions.batches)
    images = [image(10 + i) for i in range(12)]
    state = np.zeros(STATE_DIM, np.float32)
    with world["engine"].lock:  # hold the worker until all 12 requests are queued
        futures = [actions.submit(img, "a plan", state) for img in images]
    results = [f.result(timeout=30) for f in futures]
    assert max(actions.batches[before:]) > 1 and sum(actions.batches[before:]) == 12
    with torch.no_grad():
        extractor = actions.policy.extractor
        features = extractor.features(extractor.observe(np.stack(images), ["a plan"] * 12))
        expected = actions.policy.head.act(torch.cat([features, torch.zeros(12, STATE_DIM)], dim=1)).numpy()
    np.testing.assert_allclose(np.stack(results), expected, rtol=1e-4, atol=1e-6)


def test_a_full_server_answers_503_with_retry_after(world, tmp_path):
    engine, client = world["engine"], world["client"]
    engine.admission.inside = engine.admission.limit  # every generation slot taken
    try:
        response = chat(client, "hi")
        streamed = chat(client, "hi", stream=True)  # refused before the stream starts, not inside it
    finally:
        engine.admission.inside = 0
    assert response.status_code == 503 and response.headers["retry-after"] == "1"
    assert streamed.status_code == 503 and streamed.json()["error"]["type"] == "server_busy"
    assert chat(client, "hi", stream=True).status_code == 200  # the slot was given back
    small = ActionServer(engine, world["root"] / "policy", queue_size=2)
    try:
        with engine.lock, pytest.raises(Busy):  # the worker holds one batch at most; the queue fills up
            for _ in range(2 + small.max_batch + 1):
                small.submit(image(0), None, np.zeros(STATE_DIM, np.float32))
    finally:
        small.close()


def test_without_a_policy_act_is_404_and_the_server_has_no_token_by_default(world):
    client = TestClient(create_app(world["engine"]))
    body = {"session_id": "s", "task": "t", "observation": {"image": image(0).tolist()}}
    response = client.post("/v1/act", json=body)
    assert response.status_code == 404 and "--policy" in response.json()["error"]["message"]
    assert client.get("/v1/models").status_code == 200


def test_serving_beyond_loopback_needs_a_token(monkeypatch):
    from embodiedgpt.serving.auth import server_token

    monkeypatch.delenv("EMBODIEDGPT_API_TOKEN", raising=False)
    assert server_token("127.0.0.1", no_auth=False) is None
    with pytest.raises(ValueError, match="without a token"):
        server_token("0.0.0.0", no_auth=False)
    assert server_token("0.0.0.0", no_auth=True) is None
    monkeypatch.setenv("EMBODIEDGPT_API_TOKEN", "t")
    assert server_token("0.0.0.0", no_auth=False) == "t"


def test_engine_serialises_generation(world):
    engine = world["engine"]
    order = []

    def one(tag):
        engine.reply([Message("human", "hi")], None, GenerationOptions(max_new_tokens=3))
        order.append(tag)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(order) == [0, 1, 2]


def test_serve_command_refuses_an_open_public_server(monkeypatch, capsys, tmp_path):
    from embodiedgpt.cli import main

    monkeypatch.delenv("EMBODIEDGPT_API_TOKEN", raising=False)
    assert main(["serve", "--model", str(tmp_path), "--host", "0.0.0.0"]) == 2
    assert "without a token: set EMBODIEDGPT_API_TOKEN" in capsys.readouterr().err
    assert main(["serve", "--model", str(tmp_path / "none")]) == 2
    assert "not a saved EmbodiedGPT model" in capsys.readouterr().err


def test_a_missing_serving_package_names_the_extra(monkeypatch, capsys, tmp_path):
    import importlib.util

    from embodiedgpt.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "gradio" else real(name, *a))
    assert main(["webui", "--model", str(tmp_path)]) == 2
    assert "gradio is not installed: pip install 'embodiedgpt[serve]'" in capsys.readouterr().err


def test_stop_strings_cut_the_served_answer(world):
    client = world["client"]
    whole = chat(client, "Describe the scene.", max_tokens=16).json()["choices"][0]["message"]["content"]
    assert len(whole) >= 4, whole  # greedy: the same text every time
    stop = whole[len(whole) // 2 :][:2]
    cut = chat(client, "Describe the scene.", max_tokens=16, stop=[stop]).json()["choices"][0]["message"]["content"]
    assert cut == whole[: whole.find(stop)].rstrip()
    streamed = chat(client, "Describe the scene.", max_tokens=16, stop=stop, stream=True).text
    pieces = [json.loads(line[6:]) for line in streamed.splitlines() if line.startswith("data: {")]
    assert "".join(p["choices"][0]["delta"].get("content", "") for p in pieces) == cut


def test_the_schema_and_its_pages_need_the_token_when_one_is_set(world):
    client = world["client"]
    for path in ("/openapi.json", "/docs"):
        assert client.get(path).status_code == 401
        assert client.get(path, headers=AUTH).status_code == 200
    assert "/v1/chat/completions" in client.get("/openapi.json", headers=AUTH).json()["paths"]
    assert client.get("/redoc").status_code == 404
