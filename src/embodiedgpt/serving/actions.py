"""Per-step robot actions: a session keeps its plan across the control steps of an episode, and concurrent
`act` calls of all sessions go through one batched forward pass (features, then the policy head).

The batcher takes requests from a bounded queue: it waits for the first one, then up to `wait_s` for more, up to
`max_batch`, but only for as many as are in flight (submitted and not answered), so a lone robot never waits; a
full queue refuses new requests at once (503 with Retry-After), so nothing hangs."""

from __future__ import annotations

import queue
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from embodiedgpt.control.policy import EmbodiedGPTPolicy
from embodiedgpt.serving.engine import Busy, Engine
from embodiedgpt.serving.inputs import BadInput


@dataclass
class Session:
    task: str
    text: str | None  # what the former reads: the plan (or the task, for variants that read it)
    steps: int = 0
    last_seen: float = field(default_factory=time.monotonic)


@dataclass
class _Request:
    image: np.ndarray  # (H, W, 3) uint8
    text: str | None
    state: np.ndarray  # (S,) float32
    future: Future


class ActionServer:
    def __init__(
        self,
        engine: Engine,
        policy_dir: str | Path,
        *,
        max_batch: int = 16,
        wait_s: float = 0.005,
        queue_size: int = 64,
        max_sessions: int = 1024,
    ) -> None:
        self.engine = engine
        self.policy = EmbodiedGPTPolicy.from_pretrained(Path(policy_dir), engine.model)
        self.state_dim, self.action_dim = self.policy.config.state_dim, self.policy.config.action_dim
        self.max_batch, self.wait_s = max_batch, wait_s
        self.queue: queue.Queue[_Request] = queue.Queue(maxsize=queue_size)
        self.sessions: OrderedDict[str, Session] = OrderedDict()
        self.max_sessions = max_sessions
        self._sessions_lock = threading.Lock()
        self.batches: list[int] = []  # sizes of the batches run (for tests and the benchmark)
        self.in_flight = 0
        self._flight_lock = threading.Lock()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, daemon=True)
        self._worker.start()

    # --- sessions ------------------------------------------------------------------------------------------------
    def session(self, session_id: str, task: str | None, plan: str | None, image: np.ndarray, reset: bool) -> Session:
        """The session's state, planning on its first step (or after a reset / a new task or plan)."""
        with self._sessions_lock:
            current = self.sessions.get(session_id)
        fresh = current is None or reset or (task is not None and task != current.task) or plan is not None
        if not fresh:
            assert current is not None
            current.last_seen = time.monotonic()
            return current
        if task is None and current is None:
            raise BadInput(f"session {session_id!r} is new: its first step needs 'task'")
        goal = task if task is not None else current.task  # type: ignore[union-attr]
        if plan is not None:
            reads_plan = self.policy.extractor.variant.text == "plan"
            text: str | None = plan if reads_plan else self.policy.text_for(image, goal)
        else:
            with self.engine.admit("planning"), self.engine.lock:
                text = self.policy.text_for(image, goal)
        made = Session(goal, text)
        with self._sessions_lock:
            self.sessions[session_id] = made
            self.sessions.move_to_end(session_id)
            while len(self.sessions) > self.max_sessions:  # the longest idle sessions go first
                self.sessions.popitem(last=False)
        return made

    # --- batched steps -------------------------------------------------------------------------------------------
    def submit(self, image: np.ndarray, text: str | None, state: np.ndarray) -> Future:
        if state.shape != (self.state_dim,):
            raise BadInput(f"observation.state has {state.size} values; this policy expects {self.state_dim}")
        future: Future = Future()
        with self._flight_lock:
            self.in_flight += 1  # before the worker can see the request
        future.add_done_callback(self._landed)
        try:
            self.queue.put_nowait(_Request(image, text, state.astype(np.float32), future))
        except queue.Full:
            future.cancel()  # lands it
            raise Busy("act", retry_after=0.05) from None
        return future

    def _landed(self, _: Future) -> None:
        with self._flight_lock:
            self.in_flight -= 1

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                first = self.queue.get(timeout=0.1)
            except queue.Empty:
                continue
            batch = [first]
            deadline = time.monotonic() + self.wait_s
            while len(batch) < min(self.max_batch, self.in_flight):
                remaining = deadline - time.monotonic()
                try:
                    batch.append(
                        self.queue.get(timeout=max(0.0, remaining)) if remaining > 0 else self.queue.get_nowait()
                    )
                except queue.Empty:
                    break
            self._step(batch)

    def _step(self, batch: list[_Request]) -> None:
        """One forward pass per image size in the batch; each request gets its action or its error."""
        groups: dict[tuple[int, ...], list[_Request]] = {}
        for request in batch:
            groups.setdefault(request.image.shape, []).append(request)
        for group in groups.values():
            try:
                state = torch.as_tensor(np.stack([r.state for r in group]))
                with self.engine.lock:
                    actions = self.policy.act(np.stack([r.image for r in group]), [r.text for r in group], state)
                self.batches.append(len(group))
                for request, action in zip(group, actions, strict=True):
                    request.future.set_result(action)
            except Exception as error:  # the requests learn of it; the worker lives on
                for request in group:
                    request.future.set_exception(error)

    def close(self) -> None:
        self._stop.set()
        self._worker.join(timeout=2)
