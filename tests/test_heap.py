"""Freed heap memory kept for the next step (embodiedgpt/heap.py): glibc's page faults counted in fresh processes."""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys

import pytest

from embodiedgpt import heap
from embodiedgpt.cli import main
from embodiedgpt.training import trainer
from embodiedgpt.training.config import TrainConfig

GLIBC = sys.platform.startswith("linux") and hasattr(ctypes.CDLL(None), "gnu_get_libc_version")

# Three 8 MiB blocks written and freed, 10 times after 3 warm-ups: the minor page faults of one round, and whether
# retain_freed_memory set the thresholds. Raw malloc, so that no other allocation sits between the blocks and the
# heap's top (torch's tensors interleave small allocations, which makes glibc's trimming depend on their history).
ROUNDS = """
import ctypes, json, resource, sys
from embodiedgpt.heap import retain_freed_memory
retained = retain_freed_memory() if sys.argv[1] == "retain" else None
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_size_t], [ctypes.c_void_p]
size = 8 * 2**20
def one_round():
    blocks = [libc.malloc(size) for _ in range(3)]
    for block in blocks:
        ctypes.memset(block, 1, size)
    for block in blocks:
        libc.free(block)
for _ in range(3):
    one_round()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    one_round()
print(json.dumps([retained, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10]))
"""
PAGES_PER_ROUND = 3 * 8 * 2**20 // 4096


def faults_per_round(mode: str, **environ: str) -> tuple[bool | None, float]:
    clean = {k: v for k, v in os.environ.items() if not heap.user_configured_malloc({k: v})}
    done = subprocess.run(
        [sys.executable, "-c", ROUNDS, mode], env=clean | environ, capture_output=True, text=True, check=True
    )
    retained, faults = json.loads(done.stdout)
    return retained, faults


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only")
def test_freed_blocks_are_reused_without_page_faults() -> None:
    _, default = faults_per_round("default")
    retained, kept = faults_per_round("retain")
    assert default > PAGES_PER_ROUND / 2  # glibc trims the heap's top after each round: every page faults again
    assert retained is True
    assert kept < PAGES_PER_ROUND / 100


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only")
def test_the_opt_out_keeps_glibcs_own_thresholds() -> None:
    retained, faults = faults_per_round("retain", **{heap.OPT_OUT: "0"})
    assert retained is False
    assert faults > PAGES_PER_ROUND / 2


def test_a_user_setting_of_malloc_is_left_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    heap.retain_freed_memory.cache_clear()
    try:
        assert heap.retain_freed_memory() is False
    finally:
        heap.retain_freed_memory.cache_clear()


def test_which_environments_configure_malloc() -> None:
    assert heap.user_configured_malloc({"MALLOC_TRIM_THRESHOLD_": "131072"})
    assert heap.user_configured_malloc({"MALLOC_MMAP_THRESHOLD_": "65536"})
    assert heap.user_configured_malloc({"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2:glibc.malloc.hugetlb=1"})
    assert not heap.user_configured_malloc({"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2"})
    assert not heap.user_configured_malloc({"PATH": "/usr/bin"})


def test_the_trainer_and_every_command_retain_freed_memory(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    calls: list[str] = []
    monkeypatch.setattr(trainer, "retain_freed_memory", lambda: calls.append("trainer"))
    monkeypatch.setattr("embodiedgpt.cli.retain_freed_memory", lambda: calls.append("cli"))
    trainer.Trainer(TrainConfig(out=str(tmp_path / "run")), progress=False)
    assert main(["info", "--preset", "tiny"]) == 0
    assert calls == ["trainer", "cli"]
