"""The server's hostile-input corpus: every request below is refused with a 4xx whose message names what was
wrong, and none gives a 5xx. Each case is (name, method, path, body, status, words the error must contain); a body
that is `bytes` is sent as it is, anything else as JSON the way a client encodes it (ASCII with escapes)."""

from __future__ import annotations

import base64
import io
import json
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from embodiedgpt.serving.app import create_app
from embodiedgpt.serving.inputs import Limits, array_to_json
from serving_world import STATE_DIM, image, png_data_url, served_world

pytestmark = pytest.mark.bad_input

TOKEN = "c0rpus"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SIDE = 256  # the corpus server's max_image_side


def _encoded(array: np.ndarray, kind: str, **options: Any) -> str:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, kind, **options)
    return f"data:image/{kind.lower()};base64," + base64.b64encode(buffer.getvalue()).decode()


def _b64(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode()


PNG = png_data_url(image(1))
TRUNCATED_PNG = _b64(base64.b64decode(png_data_url(image(2, size=64)).partition(",")[2])[:200])
WIDE = png_data_url(np.zeros((8, SIDE + 1, 3), np.uint8))
EPS = _b64(b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 8 8\nshowpage\n")
GIF = _encoded(image(3), "GIF")
BMP = _encoded(image(3), "BMP")
TIFF = _encoded(image(3), "TIFF")
TEXT = _b64(b"hello, world")


def _text(content: Any, **extra: Any) -> dict[str, Any]:
    return {"model": "model", "messages": [{"role": "user", "content": content}], "max_tokens": 4, **extra}


def _chat(*messages: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {"model": "model", "messages": list(messages), "max_tokens": 4, **extra}


def _picture(url: str, text: str = "What is it?") -> list[dict[str, Any]]:
    return [{"type": "text", "text": text}, {"type": "image_url", "image_url": {"url": url}}]


def _video(urls: list[str], text: str = "What happens?") -> list[dict[str, Any]]:
    return [{"type": "text", "text": text}, {"type": "video", "frames": [{"url": u} for u in urls]}]


def _user(content: Any) -> dict[str, Any]:
    return {"role": "user", "content": content}


def _act(observation: dict[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"session_id": "s", "task": "open the drawer", **extra}
    body["observation"] = (
        {"image": image(0).tolist(), "state": [0.0] * STATE_DIM} if observation is None else observation
    )
    return body


def _plan(frames: list[str] | None = None, **fields: Any) -> dict[str, Any]:
    body = {"task": "open the drawer", "max_tokens": 4, **fields}
    return body if frames is None else body | {"frames": [{"url": u} for u in frames]}


CHAT = "/v1/chat/completions"
LONG_PROMPT = " ".join(["drawer"] * 400)  # under the character limit, over the 256-token context

CASES: list[tuple[str, str, str, Any, int, str]] = [
    # --- the body itself ---
    ("not-json", "POST", CHAT, b"{not json", 400, "JSON decode error"),
    ("empty-body", "POST", CHAT, b"", 400, "body"),
    ("json-array", "POST", CHAT, [1, 2], 400, "body"),
    ("json-string", "POST", CHAT, "hello", 400, "body"),
    ("too-large", "POST", CHAT, b"x" * 300_001, 413, "over 300000 bytes"),
    ("no-model", "POST", CHAT, {"messages": [_user("hi")]}, 400, "model: Field required"),
    ("model-not-string", "POST", CHAT, {"model": 5, "messages": [_user("hi")]}, 400, "model"),
    ("other-model", "POST", CHAT, {"model": "gpt-4", "messages": [_user("hi")]}, 404, "not served here"),
    ("no-messages", "POST", CHAT, {"model": "model"}, 400, "messages: Field required"),
    ("messages-empty", "POST", CHAT, {"model": "model", "messages": []}, 400, "messages"),
    ("messages-object", "POST", CHAT, {"model": "model", "messages": {"role": "user"}}, 400, "messages"),
    # --- messages ---
    ("role-unknown", "POST", CHAT, _chat({"role": "wizard", "content": "hi"}), 400, "role"),
    ("role-missing", "POST", CHAT, _chat({"content": "hi"}), 400, "role"),
    ("content-missing", "POST", CHAT, _chat({"role": "user"}), 400, "content"),
    ("content-number", "POST", CHAT, _text(5), 400, "content"),
    ("part-type-unknown", "POST", CHAT, _text([{"type": "audio", "text": "x"}]), 400, "type"),
    ("part-not-object", "POST", CHAT, _text([5]), 400, "content"),
    ("text-part-without-text", "POST", CHAT, _text([{"type": "text"}]), 400, "a text part needs 'text'"),
    ("image-part-without-url", "POST", CHAT, _text([{"type": "image_url"}]), 400, "needs 'image_url'"),
    ("image-url-empty", "POST", CHAT, _text(_picture("")), 400, "url"),
    ("image-url-not-string", "POST", CHAT, _text([{"type": "image_url", "image_url": {"url": 5}}]), 400, "url"),
    ("empty-content", "POST", CHAT, _text(""), 400, "the message is empty"),
    ("blank-content", "POST", CHAT, _text("   \n\t"), 400, "the message is empty"),
    ("no-parts", "POST", CHAT, _text([]), 400, "the message is empty"),
    ("image-token-in-text", "POST", CHAT, _text("look <image> here"), 400, "may not contain <image>"),
    ("video-token-in-text", "POST", CHAT, _text("look <video> here"), 400, "may not contain <image> / <video>"),
    (
        "starts-with-assistant",
        "POST",
        CHAT,
        _chat({"role": "assistant", "content": "hi"}, _user("x")),
        400,
        "must start with a user message",
    ),
    ("only-system", "POST", CHAT, _chat({"role": "system", "content": "be brief"}), 400, "must start with a user"),
    (
        "ends-with-assistant",
        "POST",
        CHAT,
        _chat(_user("a"), {"role": "assistant", "content": "b"}),
        400,
        "the last message must be the user's",
    ),
    ("lone-surrogate", "POST", CHAT, _text("\ud800 x"), 400, "not valid Unicode text"),
    (
        "surrogate-in-system",
        "POST",
        CHAT,
        _chat({"role": "system", "content": "\udfff"}, _user("hi")),
        400,
        "messages[0].content: not valid Unicode",
    ),
    ("surrogate-in-part", "POST", CHAT, _text([{"type": "text", "text": "\udbff"}]), 400, "not valid Unicode"),
    ("text-too-long", "POST", CHAT, _text("a" * 32_001), 400, "32001 characters; at most 32000"),
    ("prompt-over-context", "POST", CHAT, _text(LONG_PROMPT), 400, "more than max_length=256"),
    # --- pictures ---
    ("remote-http", "POST", CHAT, _text(_picture("http://example.com/a.png")), 400, "remote URLs are not fetched"),
    ("remote-https", "POST", CHAT, _text(_picture("https://example.com/a.png")), 400, "remote URLs are not fetched"),
    ("data-url-no-base64", "POST", CHAT, _text(_picture("data:image/png,abc")), 400, "a data URL must be"),
    ("data-url-no-payload", "POST", CHAT, _text(_picture("data:image/png;base64,")), 400, "a data URL must be"),
    ("bad-base64", "POST", CHAT, _text(_picture("data:image/png;base64,!!!")), 400, "not valid base64"),
    ("base64-of-text", "POST", CHAT, _text(_picture(TEXT)), 400, "not a readable PNG / JPEG / WebP image"),
    ("eps", "POST", CHAT, _text(_picture(EPS)), 400, "not a readable PNG / JPEG / WebP image"),
    ("gif", "POST", CHAT, _text(_picture(GIF)), 400, "not a readable PNG / JPEG / WebP image"),
    ("bmp", "POST", CHAT, _text(_picture(BMP)), 400, "not a readable PNG / JPEG / WebP image"),
    ("tiff", "POST", CHAT, _text(_picture(TIFF)), 400, "not a readable PNG / JPEG / WebP image"),
    ("truncated-png", "POST", CHAT, _text(_picture(TRUNCATED_PNG)), 400, "the image data is broken"),
    ("too-wide", "POST", CHAT, _text(_picture(WIDE)), 400, f"{SIDE + 1}x8 pixels; at most {SIDE} per side"),
    ("local-outside", "POST", CHAT, _text(_picture("/etc/hostname")), 400, "is outside the allowed folder"),
    ("local-traversal", "POST", CHAT, _text(_picture("images/../../secret.png")), 400, "outside the allowed folder"),
    ("file-url-outside", "POST", CHAT, _text(_picture("file:///etc/passwd")), 400, "outside the allowed folder"),
    ("ftp-url", "POST", CHAT, _text(_picture("ftp://example.com/a.png")), 400, "outside the allowed folder"),
    ("two-images", "POST", CHAT, _text(_picture(PNG) + _picture(PNG)), 400, "one image or video per conversation"),
    (
        "images-in-two-turns",
        "POST",
        CHAT,
        _chat(_user(_picture(PNG)), {"role": "assistant", "content": "ok"}, _user(_picture(PNG))),
        400,
        "one image or video per conversation",
    ),
    ("image-and-video", "POST", CHAT, _text(_picture(PNG) + _video([PNG])[1:]), 400, "one image or video"),
    (
        "image-from-assistant",
        "POST",
        CHAT,
        _chat(_user("hi"), {"role": "assistant", "content": _picture(PNG)}, _user("x")),
        400,
        "only user messages",
    ),
    (
        "image-from-system",
        "POST",
        CHAT,
        _chat({"role": "system", "content": _picture(PNG)}, _user("x")),
        400,
        "only user messages may carry images",
    ),
    ("video-without-frames", "POST", CHAT, _text([{"type": "video"}]), 400, "a video needs at least one frame"),
    ("video-no-frames", "POST", CHAT, _text(_video([])), 400, "a video needs at least one frame"),
    ("video-too-many-frames", "POST", CHAT, _text(_video([PNG] * 9)), 400, "9 frames; at most 8"),
    ("video-broken-frame", "POST", CHAT, _text(_video([PNG, TEXT])), 400, "frames[1]: not a readable"),
    ("video-remote-frame", "POST", CHAT, _text(_video(["https://x/y.png"])), 400, "frames[0]: remote URLs"),
    ("video-frame-not-object", "POST", CHAT, _text([{"type": "video", "frames": [5]}]), 400, "frames"),
    # --- options ---
    ("max-tokens-zero", "POST", CHAT, _text("hi", max_tokens=0), 400, "max_tokens"),
    ("max-tokens-negative", "POST", CHAT, _text("hi", max_tokens=-5), 400, "max_tokens"),
    ("max-tokens-text", "POST", CHAT, _text("hi", max_tokens="many"), 400, "max_tokens"),
    ("max-tokens-over", "POST", CHAT, _text("hi", max_tokens=999), 400, "over this server's limit of 16"),
    ("max-completion-over", "POST", CHAT, _text("hi", max_completion_tokens=99), 400, "over this server's limit"),
    ("temperature-high", "POST", CHAT, _text("hi", temperature=5), 400, "temperature"),
    ("temperature-negative", "POST", CHAT, _text("hi", temperature=-1), 400, "temperature"),
    ("temperature-text", "POST", CHAT, _text("hi", temperature="hot"), 400, "temperature"),
    ("top-p-zero", "POST", CHAT, _text("hi", top_p=0), 400, "top_p"),
    ("top-p-over-one", "POST", CHAT, _text("hi", top_p=1.5), 400, "top_p"),
    ("n-two", "POST", CHAT, _text("hi", n=2), 400, "only one choice per request"),
    ("n-zero", "POST", CHAT, _text("hi", n=0), 400, "n"),
    ("stop-empty", "POST", CHAT, _text("hi", stop=["", "x"]), 400, "up to 4 non-empty strings"),
    ("stop-five", "POST", CHAT, _text("hi", stop=list("abcde")), 400, "up to 4 non-empty strings"),
    ("stop-long", "POST", CHAT, _text("hi", stop="x" * 1_000), 400, "stop[0]: 1000 characters; at most 64"),
    ("stop-surrogate", "POST", CHAT, _text("hi", stop=["\ud800"]), 400, "stop[0]: not valid Unicode"),
    ("stop-number", "POST", CHAT, _text("hi", stop=5), 400, "stop"),
    ("stream-not-bool", "POST", CHAT, _text("hi", stream="maybe"), 400, "stream"),
    ("seed-text", "POST", CHAT, _text("hi", seed="lucky"), 400, "seed"),
    # --- OpenAI parameters this server does not implement: named, never silently ignored ---
    (
        "tools",
        "POST",
        CHAT,
        _text("hi", tools=[{"type": "function", "function": {"name": "f"}}]),
        400,
        "tools: this server does not implement the 'tools' parameter",
    ),
    ("tool-choice", "POST", CHAT, _text("hi", tool_choice="auto"), 400, "tool_choice: this server does not implement"),
    (
        "response-format",
        "POST",
        CHAT,
        _text("hi", response_format={"type": "json_object"}),
        400,
        "response_format: this server does not implement",
    ),
    ("functions", "POST", CHAT, _text("hi", functions=[{"name": "f"}]), 400, "functions: this server does not"),
    ("audio", "POST", CHAT, _text("hi", audio={"voice": "alloy"}), 400, "audio: this server does not implement"),
    ("presence-penalty", "POST", CHAT, _text("hi", presence_penalty=0.5), 400, "presence_penalty: this server does"),
    ("frequency-penalty", "POST", CHAT, _text("hi", frequency_penalty=-1), 400, "frequency_penalty: this server"),
    ("logit-bias", "POST", CHAT, _text("hi", logit_bias={"5": 10}), 400, "logit_bias: this server does not"),
    ("top-logprobs-alone", "POST", CHAT, _text("hi", top_logprobs=2), 400, "top_logprobs: needs 'logprobs': true"),
    ("top-logprobs-over-20", "POST", CHAT, _text("hi", logprobs=True, top_logprobs=21), 400, "top_logprobs"),
    (
        "logprobs-streamed",
        "POST",
        CHAT,
        _text("hi", logprobs=True, stream=True),
        400,
        "logprobs: not available with 'stream': true",
    ),
    (
        "stream-options-unstreamed",
        "POST",
        CHAT,
        _text("hi", stream_options={"include_usage": True}),
        400,
        "stream_options: only with 'stream': true",
    ),
    (
        "role-tool",
        "POST",
        CHAT,
        _chat({"role": "tool", "content": "42", "tool_call_id": "x"}, _user("hi")),
        400,
        "role",
    ),
    (
        "image-from-developer",
        "POST",
        CHAT,
        _chat({"role": "developer", "content": _picture(PNG)}, _user("x")),
        400,
        "only user messages may carry images",
    ),
    # --- routes and auth ---
    ("no-token", "POST-NOAUTH", CHAT, _text("hi"), 401, "Authorization: Bearer"),
    ("wrong-token", "POST-WRONG", CHAT, _text("hi"), 401, "Authorization: Bearer"),
    ("schema-no-token", "GET-NOAUTH", "/openapi.json", None, 401, "Authorization: Bearer"),
    ("docs-no-token", "GET-NOAUTH", "/docs", None, 401, "Authorization: Bearer"),
    ("models-no-token", "GET-NOAUTH", "/v1/models", None, 401, "Authorization: Bearer"),
    ("get-chat", "GET", CHAT, None, 405, "Method Not Allowed"),
    ("post-models", "POST", "/v1/models", {}, 405, "Method Not Allowed"),
    ("unknown-route", "GET", "/v1/embeddings", None, 404, "Not Found"),
    # --- /v1/plan ---
    ("plan-no-visual", "POST", "/v1/plan", _plan(), 400, "give exactly one of 'image' and 'frames'"),
    ("plan-both-visuals", "POST", "/v1/plan", _plan(image=PNG, frames=[PNG]), 400, "exactly one of"),
    ("plan-no-task", "POST", "/v1/plan", {"image": PNG}, 400, "task: Field required"),
    ("plan-empty-task", "POST", "/v1/plan", _plan(task="", image=PNG), 400, "task"),
    ("plan-blank-task", "POST", "/v1/plan", _plan(task="   ", image=PNG), 400, "task: it is blank"),
    ("plan-task-too-long", "POST", "/v1/plan", _plan(task="x" * 2001, image=PNG), 400, "task"),
    ("plan-task-surrogate", "POST", "/v1/plan", _plan(task="\ud800", image=PNG), 400, "task"),
    ("plan-broken-image", "POST", "/v1/plan", _plan(image=TEXT), 400, "image: not a readable PNG / JPEG / WebP"),
    ("plan-remote-image", "POST", "/v1/plan", _plan(image="https://x/y.png"), 400, "remote URLs are not fetched"),
    ("plan-no-frames", "POST", "/v1/plan", _plan(frames=[]), 400, "a video needs at least one frame"),
    ("plan-too-many-frames", "POST", "/v1/plan", _plan(frames=[PNG] * 9), 400, "9 frames; at most 8"),
    ("plan-broken-frame", "POST", "/v1/plan", _plan(frames=[PNG, EPS]), 400, "frames[1]: not a readable"),
    ("plan-max-tokens-over", "POST", "/v1/plan", _plan(image=PNG, max_tokens=999), 400, "over this server's limit"),
    (
        "plan-frames-as-strings",
        "POST",
        "/v1/plan",
        _plan(task="t") | {"frames": [PNG]},
        400,
        "frames.0: Input should be a valid dictionary",
    ),
    ("plan-max-tokens-zero", "POST", "/v1/plan", _plan(image=PNG, max_tokens=0), 400, "max_tokens"),
    # --- /v1/act ---
    ("act-no-observation", "POST", "/v1/act", {"session_id": "s", "task": "t"}, 400, "observation: Field required"),
    ("act-no-image", "POST", "/v1/act", _act({"state": [0.0] * STATE_DIM}), 400, "observation.image"),
    ("act-session-too-long", "POST", "/v1/act", _act(session_id="s" * 129), 400, "session_id"),
    ("act-plan-too-long", "POST", "/v1/act", _act(plan="x" * 8001), 400, "plan"),
    ("act-reset-not-bool", "POST", "/v1/act", _act(reset="sometimes"), 400, "reset"),
    ("act-image-2d", "POST", "/v1/act", _act({"image": [[1, 2], [3, 4]]}), 400, "expected (H, W, 3)"),
    (
        "act-image-4-channels",
        "POST",
        "/v1/act",
        _act({"image": np.zeros((4, 4, 4)).tolist()}),
        400,
        "expected (H, W, 3)",
    ),
    ("act-image-ragged", "POST", "/v1/act", _act({"image": [[[1, 2, 3]], [[1, 2]]]}), 400, "ragged"),
    ("act-image-text", "POST", "/v1/act", _act({"image": [["a", "b", "c"]]}), 400, "observation.image"),
    (
        "act-image-over-255",
        "POST",
        "/v1/act",
        _act({"image": np.full((4, 4, 3), 300.0).tolist()}),
        400,
        "values must lie in 0..255",
    ),
    (
        "act-image-negative",
        "POST",
        "/v1/act",
        _act({"image": np.full((4, 4, 3), -1.0).tolist()}),
        400,
        "values must lie in 0..255",
    ),
    (
        "act-image-too-big",
        "POST",
        "/v1/act",
        _act({"image": array_to_json(np.zeros((4, SIDE + 1, 3), np.uint8))}),
        400,
        f"{SIDE + 1}x4 pixels; at most {SIDE}",
    ),
    (
        "act-numpy-no-shape",
        "POST",
        "/v1/act",
        _act({"image": {"__numpy__": "AAAA", "dtype": "|u1"}}),
        400,
        "needs 'dtype' and 'shape'",
    ),
    (
        "act-numpy-bad-dtype",
        "POST",
        "/v1/act",
        _act({"image": {"__numpy__": "AAAA", "dtype": "nope", "shape": [1]}}),
        400,
        "needs 'dtype' and 'shape'",
    ),
    (
        "act-numpy-strings",
        "POST",
        "/v1/act",
        _act({"image": {"__numpy__": "AAAA", "dtype": "<U1", "shape": [1]}}),
        400,
        "is not numeric",
    ),
    (
        "act-numpy-bad-base64",
        "POST",
        "/v1/act",
        _act({"image": {"__numpy__": "!!", "dtype": "|u1", "shape": [1, 1, 3]}}),
        400,
        "not valid base64",
    ),
    (
        "act-numpy-short",
        "POST",
        "/v1/act",
        _act({"image": {"__numpy__": "AAAA", "dtype": "|u1", "shape": [9, 9, 3]}}),
        400,
        "do not fill shape",
    ),
    (
        "act-numpy-inf",
        "POST",
        "/v1/act",
        _act({"image": array_to_json(np.full((4, 4, 3), np.inf))}),
        400,
        "not NaN or infinity",
    ),
    ("act-png-string-broken", "POST", "/v1/act", _act({"image": "bm90IGFuIGltYWdl"}), 400, "not a readable"),
    ("act-png-string-bad-base64", "POST", "/v1/act", _act({"image": "%%%"}), 400, "not valid base64"),
    ("act-eps-string", "POST", "/v1/act", _act({"image": EPS}), 400, "not a readable PNG / JPEG / WebP"),
    (
        "act-state-short",
        "POST",
        "/v1/act",
        _act({"image": image(0).tolist(), "state": [0.0]}),
        400,
        f"this policy expects {STATE_DIM}",
    ),
    (
        "act-state-text",
        "POST",
        "/v1/act",
        _act({"image": image(0).tolist(), "state": ["x"] * STATE_DIM}),
        400,
        "expected numbers",
    ),
    (
        "act-state-nan",
        "POST",
        "/v1/act",
        _act({"image": image(0).tolist(), "state": array_to_json(np.full(STATE_DIM, np.nan))}),
        400,
        "observation.state: values must be finite",
    ),
    (
        "act-new-session-no-task",
        "POST",
        "/v1/act",
        {"session_id": "fresh", "observation": {"image": image(0).tolist()}},
        400,
        "needs 'task'",
    ),
    ("act-plan-surrogate", "POST", "/v1/act", _act(plan="\ud800"), 400, "plan"),
]


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    engine, actions, _ = served_world(root)
    (root / "images").mkdir()
    limits = Limits(
        max_new_tokens=16, max_body_bytes=300_000, max_image_side=SIDE, max_frames=8, local_image_root=root / "images"
    )
    app = create_app(engine, actions=actions, limits=limits, token=TOKEN)
    yield TestClient(app, raise_server_exceptions=False)
    actions.close()


def _send(client: TestClient, method: str, path: str, body: Any):
    verb, _, auth = method.partition("-")
    headers = {"NOAUTH": {}, "WRONG": {"Authorization": "Bearer wrong"}}.get(auth, AUTH)
    if verb == "GET":
        return client.get(path, headers=headers)
    content = body if isinstance(body, bytes) else json.dumps(body).encode()
    return client.post(path, content=content, headers={**headers, "Content-Type": "application/json"})


@pytest.mark.parametrize(
    ("method", "path", "body", "status", "words"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_a_hostile_request_gets_a_named_4xx(client, method, path, body, status, words):
    response = _send(client, method, path, body)
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert words in error["message"], error
    assert error["code"] == status and error["type"] != "server_error"


def test_the_corpus_names_each_case_once():
    names = [c[0] for c in CASES]
    assert len(names) == len(set(names))
