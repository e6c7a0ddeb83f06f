"""The HTTP API (FastAPI):

    POST /v1/chat/completions   OpenAI-compatible chat (text + one image or video), `stream: true` as SSE
    POST /v1/plan               image or frames + task -> plan text and its actions as JSON
    POST /v1/act                observation + task / plan -> action vector; per-session plan, batched steps
    GET  /v1/models, /healthz

Every error is a JSON body in OpenAI's shape {"error": {"message", "type", "param", "code"}}: 400 for bad input,
401 without the configured bearer token, 404 / 405 for unknown routes, 413 for oversized bodies, 503 with
Retry-After when the server is full. A handler that fails unexpectedly answers 500 and the server lives on.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import time
import uuid
from collections.abc import Iterator
from contextlib import ExitStack
from typing import Any

import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, StreamingResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from embodiedgpt.inference import GenerationOptions, Reply
from embodiedgpt.serving.actions import ActionServer
from embodiedgpt.serving.chat import chat_input, read_frames, token_budget, visual_from_frames
from embodiedgpt.serving.engine import Busy, Engine
from embodiedgpt.serving.inputs import (
    BadInput,
    Limits,
    PictureReader,
    array_from_json,
    checked_text,
    observation_image,
)
from embodiedgpt.serving.schemas import (
    ActRequest,
    ActResponse,
    ChatRequest,
    ParsedPlan,
    PlanRequest,
    PlanResponse,
)

PLAN_TOKENS = 160  # a plan's default length in tokens
LOG = logging.getLogger("embodiedgpt.serving")


def error_response(status: int, message: str, kind: str, headers: dict[str, str] | None = None) -> JSONResponse:
    body = {"error": {"message": message, "type": kind, "param": None, "code": status}}
    return JSONResponse(body, status_code=status, headers=headers)


class BodyLimit:
    """Refuses bodies over `limit` bytes with 413, by Content-Length and while a chunked body streams in."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        too_big = error_response(413, f"the request body is over {self.limit} bytes", "request_too_large")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await too_big(scope, receive, send)
            return
        seen = 0

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.limit:
                raise _BodyTooLarge
            return message

        try:
            await self.app(scope, counted, send)
        except _BodyTooLarge:
            await too_big(scope, receive, send)


class _BodyTooLarge(Exception):
    pass


def _validation_message(error: RequestValidationError) -> str:
    parts = []
    for item in error.errors()[:5]:
        where = ".".join(str(x) for x in item.get("loc", ()) if x != "body") or "body"
        parts.append(f"{where}: {item.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


def create_app(
    engine: Engine, *, actions: ActionServer | None = None, limits: Limits | None = None, token: str | None = None
) -> FastAPI:
    limits = limits or Limits()
    processor = engine.processor
    assert processor is not None
    # the schema and its pages are routes of ours below, behind the same token as the API
    app = FastAPI(title="EmbodiedGPT", version="0.1.0", description=__doc__, docs_url=None, redoc_url=None,
                  openapi_url=None)  # fmt: skip
    app.add_middleware(BodyLimit, limit=limits.max_body_bytes)

    @app.exception_handler(RequestValidationError)
    async def invalid(_: Request, error: RequestValidationError) -> JSONResponse:
        return error_response(400, _validation_message(error), "invalid_request_error")

    @app.exception_handler(BadInput)
    async def bad_input(_: Request, error: BadInput) -> JSONResponse:
        return error_response(400, str(error), "invalid_request_error")

    @app.exception_handler(ValueError)
    async def bad_value(_: Request, error: ValueError) -> JSONResponse:  # e.g. a prompt over max_length
        return error_response(400, str(error), "invalid_request_error")

    @app.exception_handler(Busy)
    async def busy(_: Request, error: Busy) -> JSONResponse:
        return error_response(503, str(error), "server_busy", {"Retry-After": f"{max(1, round(error.retry_after))}"})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, error: StarletteHTTPException) -> JSONResponse:
        kind = {401: "authentication_error", 404: "not_found", 405: "method_not_allowed"}.get(
            error.status_code, "error"
        )
        return error_response(error.status_code, str(error.detail), kind, dict(error.headers or {}))

    @app.exception_handler(Exception)
    async def unexpected(_: Request, error: Exception) -> JSONResponse:
        reference = uuid.uuid4().hex[:12]  # the details stay in the server's log: they may name its files
        LOG.error("internal error %s", reference, exc_info=error)
        return error_response(500, f"internal error ({type(error).__name__}); the server's log has it as {reference}",
                              "server_error")  # fmt: skip

    async def authorised(request: Request) -> None:  # async: a header check needs no worker thread
        if token is None:
            return
        given = request.headers.get("authorization", "")
        if not hmac.compare_digest(given.encode(), f"Bearer {token}".encode()):
            raise StarletteHTTPException(
                401, "a valid 'Authorization: Bearer <token>' header is needed", headers={"WWW-Authenticate": "Bearer"}
            )

    guarded = [Depends(authorised)]

    @app.get("/openapi.json", dependencies=guarded, include_in_schema=False)
    def openapi() -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", dependencies=guarded, include_in_schema=False)
    def docs() -> HTMLResponse:
        """Swagger UI; with a token set, the page's own request for the schema needs it too (send the header)."""
        return get_swagger_ui_html(openapi_url="/openapi.json", title="EmbodiedGPT API")

    @app.get("/healthz")
    def healthz() -> dict[str, Any]:
        return {"status": "ok", "model": engine.name, "policy": actions is not None}

    @app.get("/v1/models", dependencies=guarded)
    def models() -> dict[str, Any]:
        return {
            "object": "list",
            "data": [{"id": engine.name, "object": "model", "created": 0, "owned_by": "embodiedgpt"}],
        }

    def _check_model(name: str) -> None:
        if name != engine.name:
            raise StarletteHTTPException(404, f"model {name!r} is not served here; this server has {engine.name!r}")

    def _usage(reply: Reply) -> dict[str, int]:
        return {
            "prompt_tokens": reply.prompt_tokens,
            "completion_tokens": reply.completion_tokens,
            "total_tokens": reply.prompt_tokens + reply.completion_tokens,
        }

    def _completion(reply: Reply, request_id: str) -> dict[str, Any]:
        logprobs = None
        if reply.logprobs is not None:
            logprobs = {"content": [token.to_openai() for token in reply.logprobs], "refusal": None}
        return {
            "id": request_id,
            "object": "chat.completion",
            "created": int(time.time()),
            "model": engine.name,
            "choices": [
                {
                    "index": 0,
                    "message": {"role": "assistant", "content": reply.text, "refusal": None},
                    "logprobs": logprobs,
                    "finish_reason": "length" if reply.hit_length_limit else "stop",
                }
            ],
            "usage": _usage(reply),
        }

    def _chunk(request_id: str, choices: list[dict[str, Any]], usage: Any = ...) -> str:
        """One server-sent event; with `stream_options.include_usage`, every chunk carries `usage` (null until the
        last, which has no choices), as OpenAI sends them."""
        body = {
            "id": request_id,
            "object": "chat.completion.chunk",
            "created": int(time.time()),
            "model": engine.name,
            "choices": choices,
        }
        if usage is not ...:
            body["usage"] = usage
        return f"data: {json.dumps(body)}\n\n"

    def _choice(delta: dict[str, Any], finish: str | None = None) -> list[dict[str, Any]]:
        return [{"index": 0, "delta": delta, "logprobs": None, "finish_reason": finish}]

    @app.post("/v1/chat/completions", dependencies=guarded, response_model=None)  # no response validation (a
    def chat(body: ChatRequest) -> Any:  # worker thread's turn per reply): the body is built here, in OpenAI's shape
        _check_model(body.model)
        request_id = f"chatcmpl-{uuid.uuid4().hex[:24]}"
        place = ExitStack()
        place.enter_context(engine.admit())  # a full house refuses before anything is decoded
        try:
            given = chat_input(body, processor, limits)
            if not body.stream:
                with place:
                    reply = engine.reply(given.conversation, given.visual, given.options, given.system)
                return JSONResponse(_completion(reply, request_id))  # plain JSON: no jsonable_encoder walk
            pieces = engine.stream(given.conversation, given.visual, given.options, given.system)
        except BaseException:
            place.close()
            raise

        with_usage: Any = None if body.stream_options and body.stream_options.include_usage else ...

        def events() -> Iterator[str]:
            with place:  # held until the last piece is sent
                yield _chunk(request_id, _choice({"role": "assistant", "content": ""}), with_usage)
                try:
                    for piece in pieces:
                        if isinstance(piece, str):
                            yield _chunk(request_id, _choice({"content": piece}), with_usage)
                            continue
                        finish = "length" if piece.hit_length_limit else "stop"
                        yield _chunk(request_id, _choice({}, finish), with_usage)
                        if with_usage is None:
                            yield _chunk(request_id, [], _usage(piece))
                except Exception as error:  # the status line is sent already: the error goes into the stream
                    reference = uuid.uuid4().hex[:12]
                    LOG.error("internal error %s while streaming", reference, exc_info=error)
                    message = f"internal error ({type(error).__name__}); the server's log has it as {reference}"
                    yield f"data: {json.dumps({'error': {'message': message, 'type': 'server_error'}})}\n\n"
                yield "data: [DONE]\n\n"

        return StreamingResponse(events(), media_type="text/event-stream")

    @app.post("/v1/plan", dependencies=guarded, response_model=PlanResponse)
    def plan(body: PlanRequest) -> PlanResponse:
        if (body.image is None) == (body.frames is None):
            raise BadInput("give exactly one of 'image' and 'frames'")
        task = checked_text(body.task, "task", limits.max_text_chars).strip()
        if not task:
            raise BadInput("task: it is blank; give the task to plan for")
        max_tokens = token_budget(body.max_tokens, PLAN_TOKENS, limits)
        with engine.admit():  # before anything is decoded
            reader = PictureReader(limits, processor.image_size)
            image = None if body.image is None else reader.url(body.image, "image")
            urls = None if body.frames is None else [frame.url for frame in body.frames]
            frames = None if urls is None else read_frames(urls, "frames", reader, processor.num_frames)
            visual = visual_from_frames(processor, frames, image)
            assert visual is not None
            text, parsed, problem = engine.plan(visual, task, GenerationOptions(max_new_tokens=max_tokens))
        return PlanResponse(
            plan=text, parsed=None if parsed is None else ParsedPlan(**parsed.to_dict()), parse_error=problem
        )

    @app.post("/v1/act", dependencies=guarded, response_model=ActResponse)
    async def act(body: ActRequest) -> ActResponse:
        if actions is None:
            raise StarletteHTTPException(404, "no policy is loaded: start the server with --policy DIR")
        image = observation_image(body.observation.image, "observation.image", limits)
        state = (
            np.zeros(0, np.float32)
            if body.observation.state is None
            else array_from_json(body.observation.state, "observation.state").astype(np.float32).reshape(-1)
        )
        if not np.isfinite(state).all():
            raise BadInput("observation.state: values must be finite")
        for name in ("task", "plan"):
            if getattr(body, name) is not None:
                checked_text(getattr(body, name), name, limits.max_text_chars)
        task = body.task.strip() if body.task and body.task.strip() else None
        session = await run_in_threadpool(actions.session, body.session_id, task, body.plan, image, body.reset)
        action = await asyncio.wrap_future(actions.submit(image, session.text, state))
        session.steps += 1
        return ActResponse(
            session_id=body.session_id, action=[float(x) for x in action], plan=session.text, step=session.steps
        )

    return app
