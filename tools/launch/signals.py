"""Stopping a process on SIGTERM/SIGINT through a ``threading.Event``, safely when signals come in bursts;
SIGTERM from the kernel when a process's parent dies (PR_SET_PDEATHSIG); every thread's stack on SIGUSR1."""

from __future__ import annotations

import ctypes
import faulthandler
import queue
import signal
import sys
import threading
from collections.abc import Iterable
from types import FrameType
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
STACKS_SIGNAL = signal.SIGUSR1  # `kill -USR1 PID`: where each Python thread of a process that hangs is
PR_SET_PDEATHSIG = 1


def prctl(option: int, arg: int | bytes) -> None:
    """Linux prctl(2) with one argument; nothing where libc has none."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(option, arg, 0, 0, 0)
    except OSError:
        pass


def die_with_parent() -> None:
    """SIGTERM to this process when its parent dies (in a child before exec: ``preexec_fn``)."""
    prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _stacks_on(signum: int) -> None:
    """Every thread's stack to the process's own standard error on ``signum`` (not to a test's captured one)."""
    if sys.__stderr__ is None:
        return
    try:
        faulthandler.register(signum, file=sys.__stderr__, all_threads=True)
    except (OSError, ValueError):  # a standard error without a file descriptor
        pass


def stop_on_signals(stop: threading.Event, signals: Iterable[int] = STOP_SIGNALS) -> dict[int, Any]:
    """From now on the first of ``signals`` sets ``stop`` and later ones do nothing, and STACKS_SIGNAL prints
    every Python thread's stack to standard error; returns the previous handlers of ``signals``.

    The handler takes no lock: it puts the signal on a ``queue.SimpleQueue`` (whose ``put``
    is reentrant, made for signal handlers), and a thread of its own sets ``stop``. A handler
    runs in the main thread between any two bytecodes, also while that thread holds the
    Event's lock (inside ``stop.wait`` or ``stop.set``), and ``Event.set`` there waited for
    the lock its own thread held: a hang, about one process in twenty under a burst of
    SIGTERMs. Bursts are real: the kernel sends PR_SET_PDEATHSIG once for every thread of a
    dying parent. The stacks come from faulthandler's C-level handler, so they show also a
    process whose main thread never returns to the interpreter (a hang in a native call).
    """
    _stacks_on(STACKS_SIGNAL)
    fired: queue.SimpleQueue[int] = queue.SimpleQueue()

    def set_stop() -> None:
        fired.get()
        stop.set()

    threading.Thread(target=set_stop, name="stop-on-signal", daemon=True).start()

    def handler(signum: int, _frame: FrameType | None) -> None:
        fired.put(signum)

    return {sig: signal.signal(sig, handler) for sig in signals}
