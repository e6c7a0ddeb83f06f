"""Request and response bodies. The chat body is OpenAI's chat-completions format (text and `image_url` parts,
plus a `video` part of frames). A field this server does not implement (`tools`, `response_format`, ...) is
refused with a 400 that names it, never silently ignored; `user`, `metadata` and `store` change no answer and are
accepted."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class ImageURL(BaseModel):
    url: str = Field(min_length=1)
    detail: str | None = None


class ContentPart(BaseModel):
    type: Literal["text", "image_url", "video"]
    text: str | None = None
    image_url: ImageURL | None = None
    frames: list[ImageURL] | None = Field(default=None, description="a `video` part: its frames, in order")


class ChatMessage(BaseModel):
    role: Literal["system", "developer", "user", "assistant"]  # developer: OpenAI's newer name for system
    content: str | list[ContentPart]
    name: str | None = None  # a participant's name: accepted, not used


class StreamOptions(BaseModel):
    include_usage: bool = False


class ChatRequest(BaseModel):
    model_config = ConfigDict(extra="allow")  # kept so that an unimplemented field is named and refused

    model: str
    messages: list[ChatMessage] = Field(min_length=1)
    temperature: float | None = Field(default=None, ge=0, le=2, description="unset or 0: greedy")
    top_p: float = Field(default=1.0, gt=0, le=1)
    max_tokens: int | None = Field(default=None, ge=1)
    max_completion_tokens: int | None = Field(default=None, ge=1)
    stop: str | list[str] | None = None
    stream: bool = False
    stream_options: StreamOptions | None = None
    n: int = Field(default=1, ge=1)
    seed: int | None = None
    logprobs: bool | None = None
    top_logprobs: int | None = Field(default=None, ge=0, le=20)
    presence_penalty: float | None = Field(default=None, description="only 0 (no penalty) is implemented")
    frequency_penalty: float | None = Field(default=None, description="only 0 (no penalty) is implemented")
    logit_bias: dict[str, float] | None = Field(default=None, description="only an empty bias is implemented")
    user: str | None = None  # these change no answer: accepted, not used
    metadata: dict[str, str] | None = None
    store: bool | None = None


class PlanRequest(BaseModel):
    task: str = Field(min_length=1, max_length=2000)
    image: str | None = Field(default=None, description="a data URL (or an allowed local path)")
    frames: list[ImageURL] | None = Field(
        default=None, description="a video as frames, in order: [{'url': data URL}, ...] as in a chat `video` part"
    )
    max_tokens: int | None = Field(default=None, ge=1)


class PlanAction(BaseModel):
    verb: str
    args: list[str]


class ParsedPlan(BaseModel):
    task: str
    plan: str
    actions: list[PlanAction]


class PlanResponse(BaseModel):
    plan: str
    parsed: ParsedPlan | None
    parse_error: str | None = None


class Observation(BaseModel):
    image: Any = Field(description="(H, W, 3) uint8 as json-numpy or nested lists, or a base64 PNG / JPEG")
    state: Any = Field(default=None, description="proprioception: a json-numpy vector or a list of numbers")


class ActRequest(BaseModel):
    session_id: str = Field(min_length=1, max_length=128)
    observation: Observation
    task: str | None = Field(default=None, max_length=2000, description="needed for the first step of a session")
    plan: str | None = Field(default=None, max_length=8000, description="a plan to use instead of generating one")
    reset: bool = Field(default=False, description="start the session over (a new episode)")


class ActResponse(BaseModel):
    session_id: str
    action: list[float]
    plan: str | None
    step: int
