"""Keep freed heap memory in the process for the next step, instead of handing it back to the kernel (glibc).

A training step, an encoder's batch or a decoding pass allocates the same tensors of a few MiB each time. glibc's
malloc returns freed memory at the top of its heap to the kernel once it exceeds a trim threshold that it adjusts
itself (twice the largest block it has mapped), and maps blocks above a threshold of its own directly: the next
step then takes a page fault for every 4 KiB page it writes (the demo preset's frozen ViT: 8000-12000 faults and
a quarter to two fifths of its time per batch of 32 on a 2-core machine). Fixing both thresholds keeps the
pages: the process holds on to its peak instead of going back to the kernel between steps.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys
from collections.abc import Mapping

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 2**20  # glibc's ceiling on 64-bit: blocks up to it come from the heap, larger ones are mapped
TRIM_THRESHOLD = 2**31 - 1  # the largest value mallopt takes: free memory at the heap's top is never trimmed
MALLOC_SETTINGS = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")
OPT_OUT = "EMBODIEDGPT_RETAIN_FREED_MEMORY"  # "0": glibc's own adaptive thresholds


def user_configured_malloc(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether the environment sets glibc's malloc thresholds itself: then they are the user's, left as they are."""
    return any(name in environ for name in MALLOC_SETTINGS) or "glibc.malloc." in environ.get("GLIBC_TUNABLES", "")


@functools.cache
def retain_freed_memory() -> bool:
    """Fix glibc's mmap and trim thresholds for this process (once); True when they were set. A no-op (False)
    off glibc (macOS, musl), where the environment configures malloc itself, and with
    EMBODIEDGPT_RETAIN_FREED_MEMORY=0."""
    if not sys.platform.startswith("linux") or user_configured_malloc() or os.environ.get(OPT_OUT) == "0":
        return False
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return False
    if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))


__all__ = ["OPT_OUT", "retain_freed_memory", "user_configured_malloc"]
