"""tools.heap: after keep_freed_blocks, a big array freed and allocated again costs no page faults (glibc only).

Each case runs in a process of its own: the allocator's settings are the process's.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="tools.heap changes glibc's malloc only")

PROBE = """
import json, resource, numpy as np
from formation.tools.heap import keep_freed_blocks
kept = keep_freed_blocks()
faults = []
for _ in range(12):  # a step of a big fleet, in short: 80 MB of arrays of 20 MB made, touched and freed
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    arrays = [np.empty(20 * 2**20 // 8) for _ in range(4)]
    for a in arrays:
        a[::512] = 1.0  # every page
    del arrays, a
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"kept": kept, "again": keep_freed_blocks(), "faults": faults}))
"""


def _probe(env_extra: dict[str, str]) -> dict:
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=60,
                         check=True)
    return json.loads(out.stdout)


def test_freed_blocks_are_reused_without_faults():
    got = _probe({})
    assert got["kept"] and got["again"]
    later = got["faults"][2:]  # the first rounds fault the heap in
    assert max(later) < 100, got["faults"]  # a round touches 20,480 pages (fewer faults where they are huge pages)


def test_without_it_the_same_rounds_fault_their_pages_in_again():
    """What it is for, and the check that the user's malloc settings stand (any MALLOC_ variable: not changed)."""
    got = _probe({"MALLOC_ARENA_MAX": "4"})
    assert not got["kept"] and not got["again"]
    later = got["faults"][2:]
    assert sorted(later)[len(later) // 2] > 1000, got["faults"]
