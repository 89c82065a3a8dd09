"""Realtime scheduling for the processes with deadlines: the plant and the agents of a realtime run.

At normal priority every other task of the machine (the recorder, a build, a second test
worker) competes with the 5 ms loop for the same cores, and the loop misses its steps
(docs/bench.md, 2026-12-24 third session: a busy core took a 5-agent run from 0 to 3.2 %
missed). Under SCHED_FIFO the plant and the agents run first whenever they are ready and
everything else takes the rest; the kernel's RT throttling (95 % of each second by
default) still leaves the machine its share. Setting it needs root, CAP_SYS_NICE or an
``ulimit -r`` (RLIMIT_RTPRIO) of at least the priority; without them a run goes on at
normal priority and says so.
"""

from __future__ import annotations

import os
import threading

# Above every normal task, below the kernel's own realtime threads (50) and what a real robot's
# drivers would take: only the order among this run's processes and the rest of the machine matters.
DEFAULT_RT_PRIORITY = 10
MAX_RT_PRIORITY = 99


def set_realtime(priority: int) -> str | None:
    """Put the calling thread, and every thread it starts afterwards, under SCHED_FIFO ``priority``.

    Call it before the Zenoh session opens, so that Zenoh's threads inherit it. Returns None
    when done, else why not (the process keeps its normal priority).
    """
    if not 1 <= priority <= MAX_RT_PRIORITY:
        raise ValueError(f"realtime priority {priority}: 1..{MAX_RT_PRIORITY}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except AttributeError:
        return "SCHED_FIFO is not available on this system"
    except OSError as err:
        return (f"SCHED_FIFO {priority} not permitted ({err.strerror}: it needs root, CAP_SYS_NICE or "
                f"ulimit -r {priority})")
    return None


def realtime_permitted(priority: int) -> str | None:
    """Whether this process may give a child SCHED_FIFO ``priority``: None if so, else why not.

    Tried on a thread of its own that ends at once, so the caller's own scheduling is unchanged.
    """
    result: list[str | None] = []
    t = threading.Thread(target=lambda: result.append(set_realtime(priority)), name="rt-probe", daemon=True)
    t.start()
    t.join()
    return result[0] if result else "the probe thread failed"


def scheduling(pid: int = 0) -> tuple[str, int]:
    """(policy name, realtime priority) of thread or process ``pid`` (0: the calling thread)."""
    policy = os.sched_getscheduler(pid)
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR",
             getattr(os, "SCHED_IDLE", -1): "SCHED_IDLE", getattr(os, "SCHED_BATCH", -2): "SCHED_BATCH"}
    return names.get(policy, str(policy)), os.sched_getparam(pid).sched_priority
