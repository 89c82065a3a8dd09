"""glibc's allocator told to keep the big blocks a process frees, for the processes that run big fleets.

A step of a big fleet allocates tens of megabytes of numpy arrays and frees them again (at
100,000 robots: the neighbour list, its positions and edge constants, the controller's block,
the next state). glibc serves blocks from 128 KB up with fresh ``mmap`` pages, or trims its heap
when they are freed, so every step faulted its memory in again and the kernel zeroed it: about
800 page faults and 3 ms of system time a step at 100,000 robots, 90 faults at 10,000
(docs/bench.md, issue 19 tenth session). :func:`keep_freed_blocks` sets the thresholds once
(``mallopt``), so that blocks up to 32 MB come from the heap and the heap keeps what is freed
for the next step: memory is not given back to the system until the process ends, which is
what a run that allocates the same sizes every step wants. Every thread allocates from that one
heap (one arena): the shards' threads (tools.shards) make their own big arrays each step, and an
arena of a thread's own maps and trims its memory on its own terms (at 100,000 robots on two
threads: 430-1,000 faults a step with them, 270-290 without, most of those the k-d tree's).

It changes nothing where the C library is not glibc, or where the user set glibc's malloc
settings already (``MALLOC_*_`` variables or ``GLIBC_TUNABLES``): theirs stand.
"""

from __future__ import annotations

import ctypes
import os
import platform

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -3, -8  # glibc's <malloc.h>
MMAP_THRESHOLD = 32 * 2**20  # the largest glibc takes (HEAP_MAX_SIZE / 2 on 64-bit)
TRIM_THRESHOLD = 2**31 - 1  # free memory at the top of the heap kept up to this (an int)
_ENV = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_ARENA_MAX")

_done: bool | None = None


def keep_freed_blocks() -> bool:
    """Make glibc keep freed blocks up to MMAP_THRESHOLD for reuse (once per process); whether it is so now."""
    global _done
    if _done is None:
        _done = False
        user_set = any(v in os.environ for v in _ENV) or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", "")
        if platform.libc_ver()[0] == "glibc" and not user_set:
            try:
                libc = ctypes.CDLL(None)
                _done = all(libc.mallopt(option, value) for option, value in (
                    (M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD), (M_ARENA_MAX, 1)))
            except (OSError, AttributeError):  # no mallopt in this process's C library
                _done = False
    return _done
