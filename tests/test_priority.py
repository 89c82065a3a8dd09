"""Realtime scheduling (tools/launch/priority.py): the plant and the agents of a realtime run under SCHED_FIFO.

The run tests read every thread's policy from /proc while the fleet runs, and what the
recording says each process got; a machine that does not permit SCHED_FIFO gets one
warning and a run at normal priority (shown by dropping CAP_SYS_NICE with setpriv).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from formation.bus.recording import Recording
from formation.tools.launch.priority import (DEFAULT_RT_PRIORITY, realtime_permitted, scheduling,
                                             set_realtime)

from conftest import SCENARIOS, fleet_processes

VA = SCENARIOS / "formation.toml"
PERMITTED = realtime_permitted(DEFAULT_RT_PRIORITY) is None
NO_SYS_NICE = ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice"]
FORMATION = [sys.executable, "-m", "formation.tools.cli"]


def _policy_of_threads(pid: int) -> set[tuple[str, int]]:
    """(policy, priority) of every thread of process ``pid``."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add(scheduling(int(tid)))
        except OSError:  # the thread ended meanwhile
            pass
    return out


def _options(run_dir: Path, process: str) -> dict:
    return json.loads(Recording(run_dir / "run.mcap").metadata[f"process/{process}"]["options"])


def test_a_priority_out_of_range_is_refused() -> None:
    for bad in (0, 100, -1):
        with pytest.raises(ValueError, match=r"1\.\.99"):
            set_realtime(bad)


def test_the_probe_leaves_the_caller_as_it_was() -> None:
    before = scheduling()
    realtime_permitted(DEFAULT_RT_PRIORITY)
    assert scheduling() == before == ("SCHED_OTHER", 0)


@pytest.mark.skipif(not PERMITTED, reason="SCHED_FIFO is not permitted here (root, CAP_SYS_NICE or ulimit -r)")
def test_threads_started_after_it_inherit_the_priority() -> None:
    code = ("import threading; from formation.tools.launch.priority import set_realtime, scheduling\n"
            "assert set_realtime(7) is None\n"
            "got = []; t = threading.Thread(target=lambda: got.append(scheduling())); t.start(); t.join()\n"
            "print(scheduling(), got[0])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["('SCHED_FIFO',", "7)", "('SCHED_FIFO',", "7)"]


@pytest.mark.skipif(shutil.which("setpriv") is None, reason="no setpriv (util-linux) to drop CAP_SYS_NICE")
def test_without_the_privilege_it_says_why_and_changes_nothing() -> None:
    code = ("from formation.tools.launch.priority import realtime_permitted, set_realtime, scheduling\n"
            "print(realtime_permitted(10)); print(set_realtime(10)); print(scheduling())")
    r = subprocess.run([*NO_SYS_NICE, sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    probe, applied, now = r.stdout.splitlines()
    assert probe == applied
    assert "SCHED_FIFO 10 not permitted" in applied and "CAP_SYS_NICE" in applied and "ulimit -r 10" in applied
    assert now == "('SCHED_OTHER', 0)"


def test_lockstep_refuses_a_realtime_priority(tmp_path: Path) -> None:
    r = subprocess.run([*FORMATION, "run", str(VA), "--rt-priority", "5", "-o", str(tmp_path / "r")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--rt-priority is for --mode realtime" in r.stderr, r.stderr
    assert not (tmp_path / "r").exists()
    r = subprocess.run([*FORMATION, "agent", "--id", "1", "--rt-priority", "100"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "--rt-priority" in r.stderr and "0..99" in r.stderr, r.stderr


@pytest.mark.distributed
@pytest.mark.skipif(not PERMITTED, reason="SCHED_FIFO is not permitted here (root, CAP_SYS_NICE or ulimit -r)")
def test_a_realtime_run_puts_every_thread_of_the_plant_and_agents_under_sched_fifo(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    proc = subprocess.Popen([*FORMATION, "run", str(VA), "--mode", "realtime", "--set", "duration=4", "-o", str(out),
                             "-q", "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        procs = {p.name(): p.pid for p in fleet_processes(proc, 5, time.monotonic() + 60, out)}
        for name, pid in procs.items():
            got = _policy_of_threads(pid)
            if name == "plant" or name.startswith("agent-"):
                assert got == {("SCHED_FIFO", DEFAULT_RT_PRIORITY)}, (name, got)
            else:  # the recorder has queues, not deadlines; the fork server starts the others
                assert got == {("SCHED_OTHER", 0)}, (name, got)
        # The plant and agents go first anyway: at nice 10 the recorder would fall behind a busy machine's other work.
        assert os.getpriority(os.PRIO_PROCESS, procs["recorder"]) == 0
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "warning" not in err, err
    assert _options(out, "plant/plant")["rt_priority"] == DEFAULT_RT_PRIORITY
    assert all(_options(out, f"agent/{i}")["rt_priority"] == DEFAULT_RT_PRIORITY for i in range(1, 6))
    # --rt-priority 0: all of them at normal priority
    off = tmp_path / "off"
    r = subprocess.run([*FORMATION, "run", str(VA), "--mode", "realtime", "--rt-priority", "0", "--set",
                        "duration=0.5", "-o", str(off), "-q", "--no-plots"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert _options(off, "plant/plant")["rt_priority"] == 0 and _options(off, "agent/1")["rt_priority"] == 0


@pytest.mark.distributed
@pytest.mark.skipif(shutil.which("setpriv") is None, reason="no setpriv (util-linux) to drop CAP_SYS_NICE")
def test_a_realtime_run_where_sched_fifo_is_not_permitted_warns_once_and_runs(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    r = subprocess.run([*NO_SYS_NICE, *FORMATION, "run", str(VA), "--mode", "realtime", "--set", "duration=0.5",
                        "-o", str(out), "-q", "--no-plots"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert warnings == [f"warning: SCHED_FIFO {DEFAULT_RT_PRIORITY} not permitted (Operation not permitted: it needs "
                        f"root, CAP_SYS_NICE or ulimit -r {DEFAULT_RT_PRIORITY}): the plant and the agents run at "
                        "normal priority"], r.stderr
    assert _options(out, "plant/plant")["rt_priority"] == 0
    assert "not permitted" not in (out / "logs" / "plant.log").read_text()  # not asked for: the launcher knew
