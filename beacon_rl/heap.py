"""Keep freed memory in the process's heap instead of handing it back to the OS after every step (glibc only).

Why: torch's CPU allocator keeps no cache; each tensor is a malloc and a free. One particle-filter update
(B = 64 x N = 1000) allocates and frees ~9 MB of temporaries, and with glibc's defaults blocks over 128 KB are
mapped fresh and the heap's top is trimmed back, so every update touched ~1200 new pages: page faults cost
~1.3 ms of a ~6.5 ms update on the development machine (docs/benchmarks.md). Blocks up to `megabytes` then
come from the heap, and up to `megabytes` of free heap stay mapped. The numbers computed do not change.

It is a setting of the whole process, so importing beacon_rl leaves malloc alone: the `beacon` command
applies it (cli.main), as do the benchmarks; a library user may call keep_freed_memory() in their own
program. Rollout worker processes apply what their parent applied (applied_megabytes).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TOP_PAD, M_MMAP_THRESHOLD = -2, -3  # mallopt parameters, malloc.h
DEFAULT_MEGABYTES = 32
_applied = 0  # the megabytes keep_freed_memory set in this process: glibc has no getter for them


def keep_freed_memory(megabytes: int | None = None) -> bool:
    """Set glibc's mmap threshold and top pad to `megabytes` (default $BEACON_HEAP_SLACK_MB, else 32; 0 leaves
    glibc's defaults). Whether it was applied: not on other C libraries or systems."""
    if megabytes is None:
        megabytes = int(os.environ.get("BEACON_HEAP_SLACK_MB", DEFAULT_MEGABYTES))
    if megabytes <= 0 or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    size = megabytes * 1024 * 1024
    if not (mallopt(M_MMAP_THRESHOLD, size) and mallopt(M_TOP_PAD, size)):
        return False
    global _applied
    _applied = megabytes
    return True


def applied_megabytes() -> int:
    """What keep_freed_memory set in this process (0: glibc's defaults)."""
    return _applied
