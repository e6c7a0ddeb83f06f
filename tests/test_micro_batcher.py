"""The server's micro-batcher (serving/batching.py): a lone client never waits, and clients that fell out of step
are gathered into one batch again."""

from __future__ import annotations

import threading
import time

from embodiedgpt.serving.batching import MicroBatcher, Pending


class GatedRun:
    """A batcher's work that records each batch's size and holds the first `len(gates)` batches until released."""

    def __init__(self, gates: int) -> None:
        self.sizes: list[int] = []
        self.gates = [threading.Event() for _ in range(gates)]

    def __call__(self, batch: list[Pending[int]]) -> None:
        index = len(self.sizes)
        self.sizes.append(len(batch))
        if index < len(self.gates):
            assert self.gates[index].wait(timeout=10)
        for pending in batch:
            pending.future.set_result(pending.item)


def _until(condition, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_groups_out_of_step_are_gathered_into_one_batch():
    """Group A (3 clients) is served while group B (5) queues; when A's batch ends, B's requests are there at once
    and A's clients send their next ones a little later. Counting only the requests in flight, the next batch would
    be B's 5 alone (and A's 3 the one after, for ever: 8 chat clients measured 3, 5, 3, 5 ...); counting A's too,
    it waits for them."""
    run = GatedRun(gates=2)
    batcher = MicroBatcher(run, "test", max_batch=8, wait_s=5.0)
    first = batcher.submit(1)
    _until(lambda: len(run.sizes) == 1)  # batch 0 runs, held
    others = [batcher.submit(2 + i) for i in range(2)]
    run.gates[0].set()
    group_a = [batcher.submit(first.result(timeout=10)), *others]  # its client asks again, the others join it
    _until(lambda: len(run.sizes) == 2)  # batch A runs, held
    group_b = [batcher.submit(4 + i) for i in range(5)]
    _until(lambda: batcher.queue.qsize() == 5)
    run.gates[1].set()
    assert [f.result(timeout=10) for f in group_a] == [1, 2, 3]
    time.sleep(0.2)  # A's clients read their answers and send again
    again = [batcher.submit(1 + i) for i in range(3)]
    assert [f.result(timeout=10) for f in (*group_b, *again)] == [4, 5, 6, 7, 8, 1, 2, 3]
    batcher.close()
    assert run.sizes == [1, 3, 8]


def test_a_lone_client_never_waits_for_company():
    run = GatedRun(gates=0)
    batcher = MicroBatcher(run, "test", max_batch=8, wait_s=5.0)
    start = time.monotonic()
    for i in range(5):
        assert batcher.submit(i).result(timeout=10) == i
        time.sleep(0.01)
    batcher.close()
    assert run.sizes == [1] * 5
    assert time.monotonic() - start < 2.0  # one wait for company would take five seconds
