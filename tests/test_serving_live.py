"""The server on a real loopback socket: the `openai` client library, schemathesis against the OpenAPI schema, a
bounded load test, and the Gradio web demo in headless Chromium."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
from contextlib import contextmanager

import httpx
import numpy as np
import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

from embodiedgpt.serving.app import create_app
from embodiedgpt.serving.inputs import Limits
from serving_world import STATE_DIM, image, png_data_url, served_world

TOKEN = "live-token"


@contextmanager
def live(app):
    """`app` served by uvicorn on a free loopback port; yields the base URL."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="error"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    engine, actions, _ = served_world(tmp_path_factory.mktemp("live"), max_waiting=64)
    app = create_app(engine, actions=actions, limits=Limits(max_new_tokens=8), token=TOKEN)
    yield {"engine": engine, "actions": actions, "app": app}
    actions.close()


def test_the_openai_client_talks_to_the_server(served):
    import openai

    with live(served["app"]) as url:
        client = openai.OpenAI(base_url=f"{url}/v1", api_key=TOKEN, max_retries=0)
        assert [m.id for m in client.models.list()] == ["model"]
        content = [
            {"type": "text", "text": "What is this?"},
            {"type": "image_url", "image_url": {"url": png_data_url(image(1))}},
        ]
        completion = client.chat.completions.create(
            model="model", messages=[{"role": "user", "content": content}], max_tokens=5
        )
        text = completion.choices[0].message.content
        assert completion.usage.completion_tokens <= 5 and isinstance(text, str)
        stream = client.chat.completions.create(
            model="model", messages=[{"role": "user", "content": content}], max_tokens=5, stream=True
        )
        assert "".join(chunk.choices[0].delta.content or "" for chunk in stream) == text
        with pytest.raises(openai.AuthenticationError):
            openai.OpenAI(base_url=f"{url}/v1", api_key="wrong", max_retries=0).models.list()
        with pytest.raises(openai.BadRequestError, match="over this server's limit"):
            client.chat.completions.create(model="model", messages=[{"role": "user", "content": "hi"}], max_tokens=99)


def test_the_openai_clients_remaining_parts(served):
    """The developer role, usage in the stream, logprobs, and a named refusal of what is not implemented."""
    import openai

    with live(served["app"]) as url:
        client = openai.OpenAI(base_url=f"{url}/v1", api_key=TOKEN, max_retries=0)
        user = {"role": "user", "content": "What is on the table?"}
        as_system = client.chat.completions.create(
            model="model", messages=[{"role": "system", "content": "Be brief."}, user], max_tokens=5
        )
        as_developer = client.chat.completions.create(
            model="model", messages=[{"role": "developer", "content": "Be brief."}, user], max_tokens=5
        )
        assert as_developer.choices[0].message.content == as_system.choices[0].message.content
        chunks = list(
            client.chat.completions.create(
                model="model", messages=[user], max_tokens=5, stream=True, stream_options={"include_usage": True}
            )
        )
        plain = client.chat.completions.create(model="model", messages=[user], max_tokens=5)
        assert chunks[-1].choices == [] and chunks[-1].usage.model_dump() == plain.usage.model_dump()
        assert all(chunk.usage is None for chunk in chunks[:-1])
        assert "".join(c.choices[0].delta.content or "" for c in chunks[:-1]) == plain.choices[0].message.content
        scored = client.chat.completions.create(
            model="model", messages=[user], max_tokens=5, logprobs=True, top_logprobs=3
        )
        content = scored.choices[0].logprobs.content
        assert "".join(t.token for t in content).strip() == scored.choices[0].message.content
        for token in content:  # greedy: each token is its position's most likely one
            assert len(token.top_logprobs) == 3 and token.top_logprobs[0].token == token.token
            assert token.logprob == pytest.approx(token.top_logprobs[0].logprob) and token.logprob <= 0
            assert bytes(token.bytes).decode() == token.token
        for extra, name in (
            ({"tools": [{"type": "function", "function": {"name": "f"}}]}, "tools"),
            ({"response_format": {"type": "json_object"}}, "response_format"),
            ({"presence_penalty": 0.5}, "presence_penalty"),
        ):
            with pytest.raises(openai.BadRequestError, match=f"{name}: this server does not implement"):
                client.chat.completions.create(model="model", messages=[user], max_tokens=2, **extra)


def test_schemathesis_finds_no_server_error(served):
    """Schema-generated requests for every operation (valid and invalid ones); none may get a 5xx."""
    auth = {"Authorization": f"Bearer {TOKEN}"}  # with a token set, the schema itself is behind it
    schema = schemathesis.openapi.from_asgi("/openapi.json", served["app"], headers=auth)
    failures, tested = [], []
    for result in schema.get_all_operations():
        operation = result.ok()

        @settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        @given(case=operation.as_strategy())
        def check(case) -> None:
            case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"}, checks=[not_a_server_error])

        try:
            check()
        except Exception as error:  # schemathesis raises its own failure type, with the request to reproduce
            failures.append(f"{operation.label}: {error}")
        tested.append(operation.label)
    assert {"POST /v1/chat/completions", "POST /v1/plan", "POST /v1/act", "GET /healthz"} <= set(tested)
    assert not failures, "\n".join(failures)


def test_concurrent_clients_get_no_errors_under_load(served, tmp_path, record_property):
    picture = image(7).tolist()
    latencies: list[float] = []
    problems: list[str] = []
    lock = threading.Lock()

    def client_loop(index: int, url: str, until: float) -> None:
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30) as client:
            step = 0
            while time.monotonic() < until and step < 40:
                body = {"session_id": f"robot-{index}", "observation": {"image": picture, "state": [0.0] * STATE_DIM}}
                if step == 0:
                    body["task"] = "open the drawer"
                    body["plan"] = "Plan: pull. Actions: 1. pull(handle)"
                start = time.perf_counter()
                response = client.post("/v1/act", json=body)
                elapsed = time.perf_counter() - start
                with lock:
                    latencies.append(elapsed)
                    if response.status_code != 200:
                        problems.append(f"{response.status_code}: {response.text[:100]}")
                step += 1

    with live(served["app"]) as url:
        until = time.monotonic() + 4.0
        threads = [threading.Thread(target=client_loop, args=(i, url, until)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
    assert not problems, problems[:3]
    assert len(latencies) >= 8
    p50, p99 = (float(q) for q in np.percentile(latencies, [50, 99]))  # plain floats: xdist sends them
    (tmp_path / "load.json").write_text(json.dumps({"requests": len(latencies), "p50_s": p50, "p99_s": p99}))
    record_property("act_requests", len(latencies))  # in the JUnit report, beside the printed line
    record_property("act_p50_ms", round(1000 * p50, 1))
    record_property("act_p99_ms", round(1000 * p99, 1))
    print(f"load test: {len(latencies)} act requests from 8 clients, p50 {1000 * p50:.1f} ms, p99 {1000 * p99:.1f} ms")
    assert p99 < 30


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium is not installed (apt-get install chromium)")
def test_the_web_demo_renders_its_main_elements_in_chromium(served, tmp_path):
    from PIL import Image

    from embodiedgpt.serving.webui import build_demo

    demo = build_demo(served["engine"])
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    demo.launch(server_name="127.0.0.1", server_port=port, prevent_thread_lock=True, share=False, quiet=True)
    try:
        url = f"http://127.0.0.1:{port}/"
        flags = [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--virtual-time-budget=15000",
            "--window-size=1280,1400",
        ]
        dom = subprocess.run([*flags, "--dump-dom", url], capture_output=True, text=True, timeout=120).stdout
        shot = tmp_path / "webui.png"
        subprocess.run([*flags, f"--screenshot={shot}", url], capture_output=True, timeout=120)
    finally:
        demo.close()
    for element in ("EmbodiedGPT", "Chat", "Send", "Plan", "Image", "Video", "Actions", "Examples"):
        assert element in dom, f"{element!r} is not on the page"
    pixels = np.asarray(Image.open(shot).convert("L"))
    assert pixels.shape == (1400, 1280) and pixels.std() > 5  # a rendered page, not a blank one
