"""Micro-batching for the server: requests wait in a bounded queue and one worker thread answers them in groups.

The worker waits for the first request, then for more, up to `max_batch`, for `wait_s` or a quarter of the last
batch's run time, whichever is longer (so that waiting costs at most a quarter of the throughput when nobody
comes, and the clients of a batch that takes half a second have time to send again), but only for as many as
are in flight (submitted and not answered) or were in play when the last batch ended: that batch's own (their
clients are likely sending their next requests, a few milliseconds apart) and those that queued while it ran. So
a lone client never waits, and groups of clients that fell out of step (8 chat clients served as batches of 3 and 5
in turn, each group queueing while the other's batch ran) are gathered again into one batch. A full queue refuses
a request at once (Busy: 503 with Retry-After), so nothing hangs. `run_batch` answers every request's future
(result or error)."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")
WAIT_FRACTION = 0.25  # of the last batch's run time: the longest wait for company, unless wait_s is longer


class Busy(RuntimeError):
    """Too many requests wait already; the client should retry after `retry_after` seconds."""

    def __init__(self, what: str, retry_after: float = 1.0) -> None:
        super().__init__(f"{what}: the server is busy, retry later")
        self.retry_after = retry_after


@dataclass
class Pending(Generic[T]):
    item: T
    future: Future


class MicroBatcher(Generic[T]):
    def __init__(
        self,
        run_batch: Callable[[list[Pending[T]]], None],
        what: str,
        *,
        max_batch: int = 16,
        wait_s: float = 0.005,
        queue_size: int = 64,
        retry_after: float = 0.05,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch {max_batch}: expected at least 1")
        self.run_batch, self.what, self.retry_after = run_batch, what, retry_after
        self.max_batch, self.wait_s = max_batch, wait_s
        self.queue: queue.Queue[Pending[T]] = queue.Queue(maxsize=queue_size)
        self.batches: list[int] = []  # sizes of the batches run (for tests and the benchmarks)
        self.in_flight = 0
        self._demand = 1  # requests in play when the last batch ended: its own and those queued meanwhile
        self._run_s = 0.0  # how long the last batch ran
        self._flight_lock = threading.Lock()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, daemon=True)
        self._worker.start()

    def submit(self, item: T) -> Future:
        future: Future = Future()
        with self._flight_lock:
            self.in_flight += 1  # before the worker can see the request
        future.add_done_callback(self._landed)
        try:
            self.queue.put_nowait(Pending(item, future))
        except queue.Full:
            future.cancel()  # lands it
            raise Busy(self.what, retry_after=self.retry_after) from None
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
            deadline = time.monotonic() + max(self.wait_s, WAIT_FRACTION * self._run_s)
            while len(batch) < min(self.max_batch, max(self.in_flight, self._demand)):
                remaining = deadline - time.monotonic()
                try:
                    batch.append(
                        self.queue.get(timeout=max(0.0, remaining)) if remaining > 0 else self.queue.get_nowait()
                    )
                except queue.Empty:
                    break
            started = time.monotonic()
            try:
                self.run_batch(batch)
            except Exception as error:  # whatever run_batch left unanswered learns of it; the worker lives on
                for pending in batch:
                    if not pending.future.done():
                        pending.future.set_exception(error)
            self._demand = len(batch) + self.queue.qsize()
            self._run_s = time.monotonic() - started

    def close(self) -> None:
        self._stop.set()
        self._worker.join(timeout=2)
