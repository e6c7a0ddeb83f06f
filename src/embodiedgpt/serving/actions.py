"""Per-step robot actions: a session keeps its plan across the control steps of an episode, and concurrent
`act` calls of all sessions go through one batched forward pass (features, then the policy head).

The steps go through a `MicroBatcher` (serving/batching.py): a lone robot never waits, a full queue refuses at
once (503 with Retry-After)."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from embodiedgpt.control.policy import EmbodiedGPTPolicy
from embodiedgpt.serving.batching import MicroBatcher, Pending
from embodiedgpt.serving.engine import Engine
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
        device = str(next(engine.model.parameters()).device)  # the served model's, whatever the policy was trained on
        self.policy = EmbodiedGPTPolicy.from_pretrained(Path(policy_dir), engine.model, device=device)
        self.state_dim, self.action_dim = self.policy.config.state_dim, self.policy.config.action_dim
        self.max_batch = max_batch
        self.batcher = MicroBatcher(self._step, "act", max_batch=max_batch, wait_s=wait_s, queue_size=queue_size)
        self.sessions: OrderedDict[str, Session] = OrderedDict()
        self.max_sessions = max_sessions
        self._sessions_lock = threading.Lock()

    @property
    def batches(self) -> list[int]:
        """Sizes of the batches run (for tests and the benchmark)."""
        return self.batcher.batches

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
            with self.engine.admit("planning"), self.engine.generating():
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
        return self.batcher.submit(_Request(image, text, state.astype(np.float32)))

    def _step(self, batch: list[Pending[_Request]]) -> None:
        """One forward pass per image size in the batch; each request gets its action or its error."""
        groups: dict[tuple[int, ...], list[Pending[_Request]]] = {}
        for pending in batch:
            groups.setdefault(pending.item.image.shape, []).append(pending)
        for group in groups.values():
            try:
                requests = [p.item for p in group]
                state = torch.as_tensor(np.stack([r.state for r in requests]))
                with self.engine.generating():
                    images = np.stack([r.image for r in requests])
                    actions = self.policy.act(images, [r.text for r in requests], state)
                self.batches.append(len(group))
                for pending, action in zip(group, actions, strict=True):
                    pending.future.set_result(action)
            except Exception as error:  # the requests learn of it; the worker lives on
                for pending in group:
                    pending.future.set_exception(error)

    def close(self) -> None:
        self.batcher.close()
