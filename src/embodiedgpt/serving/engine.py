"""The model behind the server: one generation at a time (the lock), a bound on the requests inside (a full house
answers 503 at once, before the request is decoded, instead of queueing forever), greedy replies of concurrent
requests generated together (`max_batch`: padded batches, each answer equal to its one-at-a-time answer), and
streaming through a transformers streamer."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path

import torch
from torch import Tensor

from embodiedgpt.devices import usable_device
from embodiedgpt.inference import (
    GenerationOptions,
    Reply,
    Visual,
    batchable,
    generate_batch,
    generate_from_inputs,
    plan_prompt,
    prepare_inputs,
)
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.models.fp32_products import match_openmp_threads
from embodiedgpt.processing.plan_format import Plan, try_parse_plan
from embodiedgpt.processing.processor import STOP_STRINGS, EmbodiedGPTProcessor, Message, first_stop
from embodiedgpt.serving.batching import Busy, MicroBatcher, Pending

__all__ = ["Admission", "Busy", "Engine", "streamed_text"]
Prepared = tuple[dict[str, Tensor], GenerationOptions]


class Admission:
    """At most `limit` requests inside (running or waiting); the next one is refused at once."""

    def __init__(self, limit: int) -> None:
        self.limit, self.inside = limit, 0
        self._lock = threading.Lock()

    @contextmanager
    def enter(self, what: str) -> Iterator[None]:
        with self._lock:
            if self.inside >= self.limit:
                raise Busy(what)
            self.inside += 1
        try:
            yield
        finally:
            with self._lock:
                self.inside -= 1


class Engine:
    """Generation for the server. A caller first takes a place (`admit`), before it decodes anything the client
    sent, so a full house refuses a request before it costs memory; text is tokenised under a lock of its own,
    and only generation holds the model's lock."""

    def __init__(
        self, model: EmbodiedGPTForConditionalGeneration, name: str, *, max_waiting: int = 8, max_batch: int = 8
    ) -> None:
        """`max_batch`: greedy replies generated together at most (1: one at a time)."""
        if model.processor is None:
            raise ValueError("the model has no processor (tokenizers): it cannot be served")
        self.model, self.name = model.eval(), name
        self.lock = threading.Lock()  # one generation at a time: the model is not re-entrant
        self.text_lock = threading.Lock()  # one tokenisation at a time: the fast tokenizers keep state
        self.admission = Admission(max_waiting)
        self.batcher: MicroBatcher[Prepared] | None = None
        if max_batch > 1:
            self.batcher = MicroBatcher(  # a reply takes 100s of ms: 20 ms for its batch to fill is cheap
                self._generate, "generation", max_batch=max_batch, wait_s=0.02, queue_size=max_waiting
            )

    @classmethod
    def from_folder(
        cls,
        directory: str | Path,
        *,
        device: str = "cpu",
        max_waiting: int = 8,
        max_batch: int = 8,
        compiled_decoding: bool = False,
    ) -> Engine:
        """`compiled_decoding`: lone replies decode through compiled steps (models/static_decoding.py): faster
        steps, and some seconds of compiling at the first reply of each prompt length class."""
        where = usable_device(device, "--device")  # before minutes of loading, not after
        model = EmbodiedGPTForConditionalGeneration.from_pretrained(directory).to(where)
        model.compiled_decoding = compiled_decoding
        return cls(model, Path(directory).name, max_waiting=max_waiting, max_batch=max_batch)

    @property
    def processor(self) -> EmbodiedGPTProcessor | None:
        return self.model.processor

    def admit(self, what: str = "generation") -> AbstractContextManager[None]:
        """A place among the requests inside; raises Busy at once when they are all taken."""
        return self.admission.enter(what)

    @contextmanager
    def generating(self) -> Iterator[None]:
        """The model's lock, without gradients, this thread's OpenMP team as torch's thread count (oneDNN's
        products read the calling thread's own setting: fp32_products.match_openmp_threads)."""
        with self.lock, torch.no_grad():
            match_openmp_threads()
            yield

    def _inputs(self, conversation: list[Message], visual: Visual | None, system: str | None) -> dict[str, Tensor]:
        assert self.processor is not None
        with self.text_lock:
            return prepare_inputs(self.processor, conversation, visual, system)

    @torch.no_grad()
    def reply(
        self, conversation: list[Message], visual: Visual | None, options: GenerationOptions, system: str | None = None
    ) -> Reply:
        inputs = self._inputs(conversation, visual, system)
        if self.batcher is not None and batchable(options) is not None:
            reply: Reply = self.batcher.submit((inputs, options)).result()
            return reply
        with self.generating():
            return generate_from_inputs(self.model, inputs, options)

    def _generate(self, batch: list[Pending[Prepared]]) -> None:
        """The batcher's work: one padded generation per group of requests that can share one (the same stop
        strings and visual shape); each request gets its reply or its group's error."""
        groups: dict[tuple, list[Pending[Prepared]]] = {}
        for pending in batch:
            inputs, wanted = pending.item
            pixels = inputs.get("pixel_values")
            key = (batchable(wanted), tuple(sorted(inputs)), None if pixels is None else tuple(pixels.shape))
            groups.setdefault(key, []).append(pending)
        for group in groups.values():
            try:
                prepared, options = [p.item[0] for p in group], [p.item[1] for p in group]
                with self.generating():
                    replies = generate_batch(self.model, prepared, options)
                for pending, reply in zip(group, replies, strict=True):
                    pending.future.set_result(reply)
                self.batcher.batches.append(len(group))  # type: ignore[union-attr]
            except Exception as error:  # the group's requests learn of it; the worker lives on
                for pending in group:
                    pending.future.set_exception(error)

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.close()

    def stream(
        self,
        conversation: list[Message],
        visual: Visual | None,
        options: GenerationOptions,
        system: str | None = None,
    ) -> Iterator[str | Reply]:
        """Text pieces as they are generated, then the whole Reply. The prompt is tokenised here, before the first
        piece, so a prompt that cannot be read fails before the response starts."""
        from transformers import TextIteratorStreamer

        assert self.processor is not None
        inputs = self._inputs(conversation, visual, system)
        streamer = TextIteratorStreamer(self.processor.tokenizer, skip_prompt=False, skip_special_tokens=True)
        result: list[Reply | BaseException] = []

        def run() -> None:
            try:
                with self.generating():
                    result.append(generate_from_inputs(self.model, inputs, options, streamer))
            except BaseException as error:  # handed to the consumer below
                result.append(error)
                streamer.end()

        def pieces() -> Iterator[str | Reply]:
            thread = threading.Thread(target=run, daemon=True)
            thread.start()
            yield from streamed_text(streamer, options.stop)
            thread.join()
            if isinstance(result[0], BaseException):
                raise result[0]
            yield result[0]

        return pieces()

    def plan(self, visual: Visual, task: str, options: GenerationOptions) -> tuple[str, Plan | None, str | None]:
        """The chain-of-thought plan for `task`, and its parse (or why it did not parse)."""
        reply = self.reply([Message("human", plan_prompt(task))], visual, options)
        return reply.text, *try_parse_plan(reply.text)


def streamed_text(streamer: Iterator[str], stop: tuple[str, ...]) -> Iterator[str]:
    """The streamer's text up to the template's separators and the stop strings, held back while a stop string
    may still be forming, so no piece of one is ever sent."""
    stops = [s for s in (*STOP_STRINGS, *stop) if s]
    sent, text = 0, ""
    for piece in streamer:
        text = (text + piece).lstrip()  # the reply starts after "Assistant:"; its leading space is not sent
        cut = first_stop(text, stops)
        if cut is not None:
            final = text[:cut].rstrip()
            if len(final) > sent:
                yield final[sent:]
            for _ in streamer:  # drain: generation stops by itself at the stop string
                pass
            return
        hold = max((len(s) - 1 for s in stops), default=0)
        safe = len(text) - hold
        if safe > sent:
            yield text[sent:safe]
            sent = safe
    rest = text.rstrip()
    if len(rest) > sent:
        yield rest[sent:]
