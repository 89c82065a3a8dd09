"""A burst of SIGTERMs stops a process once and never deadlocks it.

The kernel sends PR_SET_PDEATHSIG once for every thread of a dying launcher, so a plant or an
agent gets several SIGTERMs within microseconds; a handler that calls ``Event.set`` each time
can be re-entered while it holds the Event's lock and hang the process for good.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

CHILD = """
import sys, threading
from formation.tools.launch.signals import stop_on_signals
stop = threading.Event()
stop_on_signals(stop)
print("ready", flush=True)
while not stop.wait(0.01):
    pass
print("stopped", flush=True)
"""


NESTED = """
import signal, threading
from formation.tools.launch.signals import stop_on_signals
stop = threading.Event()
stop_on_signals(stop)
handler = signal.getsignal(signal.SIGTERM)
handler(signal.SIGTERM, None)
with stop._cond:  # the lock the first handler holds inside Event.set when a second SIGTERM is handled
    handler(signal.SIGTERM, None)
print(stop.wait(5), flush=True)  # set once the handlers have returned and the lock is free
"""


FIRST_INSIDE_WAIT = """
import signal, threading
from formation.tools.launch.signals import stop_on_signals
stop = threading.Event()
stop_on_signals(stop)
handler = signal.getsignal(signal.SIGTERM)
with stop._cond:  # the lock the main thread holds between the sleeps of stop.wait(), where a signal can land
    handler(signal.SIGTERM, None)
print(stop.wait(5), flush=True)
"""


def test_the_first_signal_handled_while_the_main_thread_holds_the_events_lock_stops_it() -> None:
    """A handler that called ``stop.set()`` itself waited here for a lock its own thread held: the hang a
    clean-clone CI run met once in 20 bursts."""
    out = subprocess.run([sys.executable, "-c", FIRST_INSIDE_WAIT], capture_output=True, text=True, timeout=10)
    assert out.stdout == "True\n", out.stderr


def test_a_signal_handled_inside_the_first_ones_event_set_returns_at_once() -> None:
    out = subprocess.run([sys.executable, "-c", NESTED], capture_output=True, text=True, timeout=10)
    assert out.stdout == "True\n", out.stderr


def test_a_burst_of_sigterms_stops_the_process_every_time() -> None:
    hung = 0
    for _ in range(20):  # a handler that always sets the Event hung about 1 child in 20 here
        child = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout is not None and child.stdout.readline() == "ready\n"
            for _ in range(300):
                try:
                    os.kill(child.pid, signal.SIGTERM)
                except ProcessLookupError:
                    break
            out, _ = child.communicate(timeout=5)
            # It stopped through the Event; a SIGTERM still in flight may end the interpreter's exit.
            assert out == "stopped\n" and child.returncode in (0, -signal.SIGTERM), (child.returncode, out)
        except subprocess.TimeoutExpired:
            hung += 1
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
    assert hung == 0, f"{hung} of 20 hung"


STUCK = """
import ctypes, threading, time
from formation.tools.launch.signals import stop_on_signals
stop = threading.Event()
stop_on_signals(stop)
threading.Thread(target=lambda: stop.wait(30), name="waiter", daemon=True).start()
print("ready", flush=True)
libc = ctypes.CDLL(None)
while not stop.is_set():
    libc.usleep(50_000)  # a native call: the main thread is outside the interpreter nearly all the time
print("stopped", flush=True)
"""


def test_sigusr1_prints_every_threads_stack_and_the_process_goes_on() -> None:
    """A process that hangs says where: `kill -USR1 PID` (docs/faults.md), then SIGTERM still stops it."""
    child = subprocess.Popen([sys.executable, "-c", STUCK], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline() == "ready\n"
        os.kill(child.pid, signal.SIGUSR1)
        time.sleep(0.5)
        assert child.poll() is None, "SIGUSR1 ended it"
        child.terminate()
        out, err = child.communicate(timeout=5)
        assert out == "stopped\n" and child.returncode == 0, (child.returncode, out, err)
        # The main thread in its loop and the waiter inside Event.wait, each under its thread's header.
        assert "Current thread" in err and err.count("Thread 0x") >= 2, err
        main = err[err.index("Current thread"):]
        assert 'File "<string>"' in main.split("\n\n")[0] and "in wait" in err, err
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


LATE_SIGNAL = """
import queue, signal, sys, threading, time
from formation.agent.runtime import Inbox
def slow_handler(signum, frame):  # returns after the wait's deadline, as a descheduled process does
    t = time.monotonic()
    while time.monotonic() - t < 0.05:
        pass
signal.signal(signal.SIGUSR2, slow_handler)
inbox = Inbox() if sys.argv[1] == "Inbox" else queue.SimpleQueue()
main = threading.get_ident()
threading.Thread(target=lambda: (time.sleep(0.01), signal.pthread_kill(main, signal.SIGUSR2)), daemon=True).start()
threading.Thread(target=lambda: (time.sleep(5), inbox.put(b"late")), daemon=True).start()
t0 = time.monotonic()
try:
    got = inbox.get(timeout=0.02)
except queue.Empty:
    got = "empty"
print(got, round(time.monotonic() - t0, 2), flush=True)
"""


def test_a_signal_in_the_agents_inbox_wait_keeps_its_timeout() -> None:
    """The agent's main loop waits for perceptions 20 ms at a time and checks for safe stop and
    SIGTERM between: a signal handled there must not make the wait endless. On CPython 3.11 a
    ``SimpleQueue.get(timeout)`` interrupted by a signal that returns after the deadline waits
    forever (here: until the item put 5 s later), which left an agent deaf to SIGTERM."""
    out = subprocess.run([sys.executable, "-c", LATE_SIGNAL, "Inbox"], capture_output=True, text=True, timeout=20)
    got, took = out.stdout.split()
    assert got == "empty" and float(took) < 1.0, (out.stdout, out.stderr)


def test_the_inbox_hands_over_in_order_and_wakes_a_waiting_get() -> None:
    import queue
    import threading

    from formation.agent.runtime import Inbox

    inbox = Inbox()
    for item in (b"a", b"b", b"c"):
        inbox.put(item)
    assert inbox.qsize() == 3 and [inbox.get(0.1), inbox.get_nowait(), inbox.get(0.1)] == [b"a", b"b", b"c"]
    assert inbox.empty()
    t0 = time.monotonic()
    try:
        inbox.get(0.05)
        raise AssertionError("an empty inbox gave an item")
    except queue.Empty:
        assert 0.04 < time.monotonic() - t0 < 1.0
    threading.Timer(0.05, inbox.put, [b"d"]).start()
    t0 = time.monotonic()
    assert inbox.get(5.0) == b"d" and time.monotonic() - t0 < 1.0, "a put woke the waiting get"
