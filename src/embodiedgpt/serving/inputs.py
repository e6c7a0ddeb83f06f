"""Decoding what clients send: images as data URLs, allowed local paths, PNG/JPEG bytes in base64, or arrays in
the json-numpy layout ({"__numpy__": base64, "dtype": "|u1", "shape": [H, W, 3]}) or as nested lists; every
failure is a `BadInput` that names the field and what was expected."""

from __future__ import annotations

import base64
import binascii
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from embodiedgpt.configuration import Config, at_least


class BadInput(ValueError):
    """A request field that cannot be used; the message names the field (answered with 400)."""


@dataclass(frozen=True)
class Limits(Config):
    section = "server limits"
    max_image_side: int = 4096
    max_frames: int = 64
    max_new_tokens: int = 512
    max_body_bytes: int = 32 * 2**20
    local_image_root: Path | None = None  # local paths allowed under this folder; None: no local paths
    max_text_chars: int = 32_000  # per message, checked before any tokenising (the context is 256 tokens)
    max_stop_chars: int = 64  # per stop string (transformers' stop-string set-up grows with length x vocabulary)
    max_request_pixels: int = 2**26  # decoded pixels per request, all pictures together (8 keyframes of 2896^2)

    def problems(self) -> list[str]:
        names = (
            "max_image_side max_frames max_new_tokens max_body_bytes max_text_chars max_stop_chars max_request_pixels"
        )
        return at_least(self, 1, *names.split())


def checked_text(text: str, where: str, max_chars: int) -> str:
    """Text a tokenizer can take: valid Unicode (no lone surrogates) and at most `max_chars` characters."""
    if len(text) > max_chars:
        raise BadInput(f"{where}: {len(text)} characters; at most {max_chars}")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as error:
        raise BadInput(f"{where}: not valid Unicode text ({error.reason} at character {error.start})") from None
    return text


SERVED_FORMATS = ("PNG", "JPEG", "WEBP")  # what a client may send: never EPS / PS (Ghostscript) or another decoder


def _b64(text: str, where: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as error:
        raise BadInput(f"{where}: not valid base64 ({error})") from error


class PictureReader:
    """Decodes the pictures of one request. Each is checked against the side limit and, all together, against the
    request's pixel budget, both from the header before a pixel is decoded; with `size` (the model's input side) a
    large picture decodes small: JPEG by the decoder's own scaling (`draft`), others reduced by an integer factor
    right away, never below 2 x `size` on the short side."""

    def __init__(self, limits: Limits, size: int | None = None) -> None:
        self.limits, self.size = limits, size
        self.pixels_left = limits.max_request_pixels

    def picture(self, data: bytes, where: str) -> np.ndarray:
        """RGB pixels of PNG / JPEG / WebP bytes."""
        try:
            image = Image.open(io.BytesIO(data), formats=SERVED_FORMATS)
            width, height = image.size  # read from the header, before any pixel is decoded
        except Exception as error:
            raise BadInput(f"{where}: not a readable PNG / JPEG / WebP image ({error})") from error
        side = self.limits.max_image_side
        if max(width, height) > side:
            raise BadInput(f"{where}: {width}x{height} pixels; at most {side} per side")
        if width * height > self.pixels_left:
            raise BadInput(
                f"{where}: {width}x{height} pixels would take the request over {self.limits.max_request_pixels} "
                "decoded pixels in all; send smaller pictures"
            )
        self.pixels_left -= width * height
        try:
            factor = min(width, height) // (2 * self.size) if self.size else 0
            if factor >= 2 and image.format == "JPEG":
                image.draft("RGB", (width // factor, height // factor))
            rgb = image.convert("RGB")
            factor = min(rgb.size) // (2 * self.size) if self.size else 0
            return np.asarray(rgb.reduce(factor) if factor >= 2 else rgb)
        except Exception as error:
            raise BadInput(f"{where}: the image data is broken ({error})") from error

    def url(self, url: str, where: str) -> np.ndarray:
        """An OpenAI `image_url`: a data URL, or a local path (plain or file://) when local images are allowed."""
        if url.startswith("data:"):
            header, _, payload = url.partition(",")
            if ";base64" not in header or not payload:
                raise BadInput(f"{where}: a data URL must be 'data:image/...;base64,<data>'")
            return self.picture(_b64(payload, where), where)
        if url.startswith(("http://", "https://")):
            raise BadInput(f"{where}: remote URLs are not fetched; send the image as a data URL")
        root = self.limits.local_image_root
        if root is None:
            raise BadInput(f"{where}: local image paths are off (start the server with --allow-local-images DIR)")
        path = Path(url.removeprefix("file://")).expanduser().resolve()
        if not path.is_relative_to(root.resolve()):
            raise BadInput(f"{where}: {url!r} is outside the allowed folder")  # the client's words, not our paths
        if not path.is_file():
            raise BadInput(f"{where}: no file {url!r}")
        return self.picture(path.read_bytes(), where)


def array_from_json(value: Any, where: str) -> np.ndarray:
    """A json-numpy object or a nested list -> an array."""
    if isinstance(value, dict) and "__numpy__" in value:
        try:
            dtype = np.dtype(value["dtype"])
            shape = tuple(int(n) for n in value["shape"])
        except (KeyError, TypeError, ValueError) as error:
            raise BadInput(f"{where}: a json-numpy array needs 'dtype' and 'shape' ({error})") from error
        if dtype.kind not in "buif":
            raise BadInput(f"{where}: dtype {dtype} is not numeric")
        data = _b64(str(value["__numpy__"]), where)
        if len(data) != dtype.itemsize * int(np.prod(shape)):
            raise BadInput(f"{where}: {len(data)} bytes do not fill shape {list(shape)} of {dtype}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    try:
        array = np.asarray(value)
    except ValueError as error:
        raise BadInput(f"{where}: a ragged nested list ({error})") from error
    if array.dtype.kind not in "buif":
        raise BadInput(f"{where}: expected numbers, got {array.dtype}")
    return array


def array_to_json(array: np.ndarray) -> dict[str, Any]:
    """The json-numpy layout, for clients."""
    array = np.ascontiguousarray(array)
    return {"__numpy__": base64.b64encode(array.tobytes()).decode(), "dtype": array.dtype.str, "shape": array.shape}


def observation_image(value: Any, where: str, limits: Limits) -> np.ndarray:
    """An observation image: a json-numpy / nested-list (H, W, 3) array, or a base64 PNG / JPEG string."""
    if isinstance(value, str):
        data = value.partition(",")[2] if value.startswith("data:") else value
        return PictureReader(limits).picture(_b64(data, where), where)
    array = array_from_json(value, where)
    if array.ndim != 3 or array.shape[-1] != 3:
        raise BadInput(f"{where}: shape {list(array.shape)}; expected (H, W, 3)")
    if max(array.shape[:2]) > limits.max_image_side:
        raise BadInput(f"{where}: {array.shape[1]}x{array.shape[0]} pixels; at most {limits.max_image_side} per side")
    if min(array.shape[:2]) < 1:
        raise BadInput(f"{where}: shape {list(array.shape)} holds no pixels; expected (H, W, 3) with H, W >= 1")
    if array.dtype != np.uint8:
        if not np.isfinite(array).all():
            raise BadInput(f"{where}: values must be finite numbers in 0..255 (uint8 RGB), not NaN or infinity")
        if array.min() < 0 or array.max() > 255:
            raise BadInput(f"{where}: values must lie in 0..255 (uint8 RGB)")
        array = array.astype(np.uint8)
    return array
