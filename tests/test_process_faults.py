"""Process faults of a distributed run and its shutdown: what the scenario's [[faults.process]] does.

An agent killed and restarted rejoins lockstep at the plant's current step; a stopped one
is noticed through its Zenoh lease and resumes; a killed recorder leaves a file that
``formation recover`` salvages; a killed plant leaves the agents in safe stop (zero force,
Enable=0) until they exit. None of these is a failure of the run, every one is a recorded
FaultEvent. SIGTERM, Ctrl-C or SIGKILL of the launcher ends every process within 2 s.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from mcap.reader import make_reader

from formation.agent.runtime import TELEMETRY_BATCH
from formation.bus import schemas
from formation.bus.recording import Recording, RecordingError
from formation.bus.scenario import read_scenario
from formation.tools.cli import main
from formation.tools.launch.launcher import Launcher
from formation.tools.launch.process_faults import PLANT_LOST_EXIT, parse_fault

from conftest import SCENARIOS, fleet_processes, leftover_children

pytestmark = pytest.mark.distributed
FORMATION = SCENARIOS / "formation.toml"


def _run(out: Path, *extra: str) -> None:
    assert main(["run", str(FORMATION), "-o", str(out), "-q", "--no-plots", *extra]) == 0


def _events(rec: Recording) -> list[tuple[schemas.FaultEvent, int]]:
    """The launcher's FaultEvents with their publish times (ns)."""
    return [(r.message, r.publish_time_ns) for r in rec.messages(["faults/launcher"])]


def _collapse(items: list[str]) -> list[str]:
    return [x for i, x in enumerate(items) if i == 0 or items[i - 1] != x]


def _no_children_left() -> None:
    assert leftover_children() == []


def test_the_command_line_form_of_a_fault() -> None:
    f = parse_fault("kill:3@5+2")
    assert (f.action, f.robot, f.at, f.restart_after, f.resume_after) == ("kill", 3, 5.0, 2.0, None)
    assert parse_fault("stop:2@4.5+3").resume_after == 3.0 and parse_fault("kill_plant@8").robot is None
    for bad in ["kill@3", "kill_recorder:2@3", "kill_plant@8+1", "stop:2", "boom:1@2"]:
        with pytest.raises(ValueError):
            parse_fault(bad)


def test_a_killed_agent_is_restarted_and_rejoins_lockstep(tmp_path: Path) -> None:
    _run(tmp_path, "--set", "duration=8", "--fault", "kill:3@2+1")
    _no_children_left()
    rec = Recording(tmp_path)
    (kill, _), (restart, _) = _events(rec)
    assert (kill.kind, kill.target, restart.kind, restart.target) == \
        ("process.kill", "agent-3", "process.restart", "agent-3")
    states = _collapse([r.message.state for r in rec.messages(["robot/3/status"])])
    second = states.index("booting", states.index("running"))  # its second life
    assert "running" in states[:second] and states[second:] == ["booting", "waiting", "running", "stopped"]
    steps = [r.message.step for r in rec.messages(["robot/3/control"])]
    last, rejoin = next((a, b) for a, b in zip(steps, steps[1:]) if b > a + 1)  # the gap it was gone for
    assert last >= kill.step - 60 and rejoin >= restart.step, "the gap is the kill's (status is 0.25 s behind)"
    assert steps[-1] == rec.scenario.steps, "it acts again up to the last step"
    stats = next(r.message for r in rec.messages(["plant/stats"]))
    r3 = stats.robots[2]
    # The control gap is the kill's plus the telemetry the killed agent had not sent (its commands went): up to a
    # full batch, when the kill lands between the batch's last command frame and its put (seen in CI: 10 steps).
    assert r3.missed >= rejoin - last - 2 - TELEMETRY_BATCH
    assert all(r.missed == 0 for i, r in enumerate(stats.robots) if i != 2)
    live = [r.message.live_agents for r in rec.messages(["plant/status"]) if r.message.state == "running"]
    assert any(3 not in x for x in live) and live[-1] == [1, 2, 3, 4, 5], "lockstep went on without it, then with it"
    frames = [r.message for t in rec.topics if t.startswith("can/") for r in rec.messages([t])]
    dog = [int(f.signals["Step"]) for f in frames if f.name == "DriverStatus_3" and f.signals["Watchdog"] == 1]
    assert dog, "its driver's watchdog zeroed it while it was gone"
    last3 = [f for f in frames if f.name == "DriverStatus_3"][-1]
    assert last3.signals["Watchdog"] == 0, "its driver applies its commands again"
    plant_log = (tmp_path / "logs" / "plant.log").read_text()
    assert "agent 3 left" in plant_log and "agent 3 joined" in plant_log
    print(f"\nkill at step {kill.step} (last command step {last}), restart at step {restart.step}, rejoined at "
          f"step {rejoin}; "
          f"missed {r3.missed}, lockstep timeouts {r3.timeouts}, watchdog in {len(dog)} driver status frames")


def test_a_stopped_agent_is_noticed_through_its_lease_and_resumes(tmp_path: Path) -> None:
    _run(tmp_path, "--set", "duration=8", "--set", 'faults.process=[{action="stop", robot=2, at=2.0, resume_after=2.0}]')
    _no_children_left()
    assert json.loads((tmp_path / "zenoh" / "agent-2.json5").read_text().split("\n", 1)[1]) == \
        {"transport": {"link": {"tx": {"lease": 1000, "keep_alive": 4}}}}
    rec = Recording(tmp_path)
    (stop, stop_ns), (cont, cont_ns) = _events(rec)
    assert (stop.kind, cont.kind, stop.target) == ("process.stop", "process.continue", "agent-2")
    status = [(r.log_time_ns, r.message) for r in rec.messages(["plant/status"]) if r.message.state == "running"]
    gone = next(ns for ns, m in status if ns > stop_ns and 2 not in m.live_agents)
    back = next(ns for ns, m in status if ns > cont_ns and 2 in m.live_agents)
    detected = (gone - stop_ns) / 1e9
    assert detected < 2.0, f"noticed {detected:.2f} s after SIGSTOP (lease 1 s)"
    steps = [r.message.step for r in rec.messages(["robot/2/control"])]
    assert steps[-1] == rec.scenario.steps, "it acts again up to the last step"
    plant_log = (tmp_path / "logs" / "plant.log").read_text()
    left = re.search(r"agent 2 left \(liveliness token gone\) at step (\d+)", plant_log)
    assert left and "agent 2 joined" in plant_log
    stats = next(r.message for r in rec.messages(["plant/stats"]))
    print(f"\nSIGSTOP at step {stop.step}: plant status without it {detected:.2f} s later (left at step "
          f"{left.group(1)}), back {(back - cont_ns) / 1e9:.2f} s after SIGCONT; missed {stats.robots[1].missed}, "
          f"lockstep timeouts {stats.robots[1].timeouts}")


def test_a_killed_recorder_leaves_a_recoverable_file_and_the_run_completes(tmp_path: Path) -> None:
    _run(tmp_path, "--set", "duration=6", "--fault", "kill_recorder@2")
    _no_children_left()
    assert "plant: finished" in (tmp_path / "logs" / "plant.log").read_text()
    with pytest.raises(RecordingError, match="unfinished"):
        Recording(tmp_path)
    assert main(["recover", str(tmp_path), "-q"]) == 0
    rec = Recording(tmp_path / "run.recovered.mcap")
    [(event, _)] = _events(rec)
    assert event.kind == "process.kill_recorder" and event.target == "recorder"
    truth = [r.message.step for r in rec.messages(["plant/truth"])]
    assert truth[0] == 0 and truth[-1] >= event.step


def test_a_killed_plant_leaves_the_agents_in_safe_stop_then_they_exit(tmp_path: Path) -> None:
    sets = ["duration=20", 'faults.process=[{action="kill_plant", at=2.0}]']
    sc, _ = read_scenario(FORMATION, sets)
    launcher = Launcher(FORMATION, sc, sets, tmp_path, mode="lockstep", can="auto")
    launcher.start()
    try:
        launcher.supervise()  # no ChildFailed: the plant's death and the agents' exits were asked for
    finally:
        launcher.stop_all()
    codes = {c.name: c.proc.returncode for c in launcher.children}
    assert codes == {"plant": -9, "recorder": 0, **{f"agent-{i}": PLANT_LOST_EXIT for i in range(1, 6)}}
    for i in range(1, 6):
        log = (tmp_path / "logs" / f"agent-{i}.log").read_text()
        assert "running -> safe_stop (plant lost: zero force)" in log and "safe_stop -> stopped (plant lost)" in log
        zero = int(re.search(r"(\d+) of them zero force with Enable=0", log).group(1))
        assert zero >= 10, f"agent {i}: Enable=0 frames all through its safe stop, got {zero}"
    rec = Recording(tmp_path)  # finalized: the launcher stopped the recorder once the agents were gone
    [(event, _)] = _events(rec)
    assert event.kind == "process.kill_plant"
    _no_children_left()


def _start_launcher(out: Path) -> tuple[subprocess.Popen, list[psutil.Process]]:
    """``formation run`` in its own session, once it records; with its seven children."""
    proc = subprocess.Popen([sys.executable, "-m", "formation.tools.cli", "run", str(FORMATION), "--set", "duration=60",
                             "-o", str(out), "-q", "--no-plots"], start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 60
    while not (out / "run.mcap").exists() or (out / "run.mcap").stat().st_size < 200_000:
        assert time.monotonic() < deadline and proc.poll() is None, "run did not start"
        time.sleep(0.1)
    # The agents start once the plant says the recorder is subscribed.
    return proc, fleet_processes(proc, 5, deadline, out)


def _gone_after(children: list[psutil.Process], since: float, limit: float = 5.0) -> float:
    """Seconds from ``since`` until the last of ``children`` ended (zombies count as ended)."""
    def alive(p: psutil.Process) -> bool:
        try:
            return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    while any(alive(p) for p in children) and time.monotonic() - since < limit:
        time.sleep(0.01)
    assert not any(alive(p) for p in children), [p.pid for p in children if alive(p)]
    return time.monotonic() - since


def _finalized(path: Path) -> bool:
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # no footer: not finished
            return False
    return summary is not None and summary.statistics.message_count > 0


@pytest.mark.parametrize("how", ["sigterm", "ctrl-c"])
def test_sigterm_or_ctrl_c_ends_every_process_within_2_s_with_the_recording_finalized(how: str, tmp_path: Path) -> None:
    proc, children = _start_launcher(tmp_path)
    try:
        t0 = time.monotonic()
        if how == "sigterm":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        out, _ = proc.communicate(timeout=10)
        launcher_s = time.monotonic() - t0
        children_s = _gone_after(children, t0)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130 and "interrupted" in out
    assert children_s <= 2.0 and launcher_s <= 2.0, (children_s, launcher_s)
    assert _finalized(tmp_path / "run.mcap")
    print(f"\n{how}: children gone {children_s:.2f} s, launcher {launcher_s:.2f} s")


def test_sigkill_of_the_launcher_leaves_no_orphan(tmp_path: Path) -> None:
    proc, children = _start_launcher(tmp_path)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    gone = _gone_after(children, t0)  # PR_SET_PDEATHSIG: each got SIGTERM from the kernel
    assert gone <= 2.0, gone
    path = tmp_path / "run.mcap"
    assert _finalized(path) or main(["recover", str(path), "-q"]) == 0
    print(f"\nSIGKILL of the launcher: children gone {gone:.2f} s, recording finalized {_finalized(path)}")
