"""SocketCAN for real: python-can's ``socketcan`` interface on a ``vcan0`` inside user-mode Linux.

The host kernel may have no CAN at all, so the tests marked ``vcan`` run only inside a UML
guest (``FORMATION_INSIDE_UML=1``, set by ``formation.tools.launch.uml``) and are skipped
elsewhere. On the host, ``test_socketcan_tests_pass_inside_uml`` boots UML and runs them
there, so the plain test command covers them. It skips when UML cannot run here, and fails
instead when ``FORMATION_REQUIRE_VCAN=1`` (CI sets it, so this path is never silently lost).
"""

from __future__ import annotations

import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from formation.tools.launch import uml

ROOT = Path(__file__).resolve().parent.parent
INSIDE_UML = os.environ.get("FORMATION_INSIDE_UML") == "1"
REQUIRE_VCAN = os.environ.get("FORMATION_REQUIRE_VCAN") == "1"
CHANNEL = "vcan0"
VCAN_TESTS = 6  # the tests marked vcan below; all must pass inside UML
UML_DURATION = 2.0  # s of V-A in lockstep inside UML: 401 steps, enough for bit equality (10 s took about 50 s)
FRAMES = 200

inside = pytest.mark.skipif(not INSIDE_UML, reason="runs inside UML (FORMATION_INSIDE_UML=1), "
                            "started by test_socketcan_tests_pass_inside_uml")
host = pytest.mark.skipif(INSIDE_UML, reason="host-side test")


def _require_uml() -> None:
    """Skip (or fail, under FORMATION_REQUIRE_VCAN=1) when UML cannot run here."""
    reason = uml.available()
    if reason is None:
        return
    if REQUIRE_VCAN:
        pytest.fail(f"FORMATION_REQUIRE_VCAN=1 but UML cannot run: {reason}")
    pytest.skip(reason)


# --- host side ---------------------------------------------------------------------------

@host
def test_socketcan_tests_pass_inside_uml() -> None:
    """Boot UML and run this file's vcan tests against a real vcan0 there: all pass, none skip."""
    _require_uml()
    argv = [sys.executable, "-m", "pytest", "-q", "-n", "0", "-m", "vcan", "-p", "no:cacheprovider",
            "tests/test_vcan.py"]
    start = time.monotonic()
    result = uml.run_in_uml(argv, cwd=ROOT, timeout=900,
                            env={"FORMATION_INSIDE_UML": "1", "PYTHONDONTWRITEBYTECODE": "1"})
    took = time.monotonic() - start
    print(f"UML run of the vcan tests: {took:.1f} s\n{result.output}")
    assert result.returncode == 0, result.output
    summary = result.output.strip().splitlines()[-1]
    passed = re.search(r"(\d+) passed", summary)
    assert passed and int(passed.group(1)) == VCAN_TESTS, result.output
    assert not re.search(r"skipped|failed|error", summary), result.output


@host
def test_uml_timeout_kills_uml_and_cleans_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """A command still running at the timeout: UmlTimeout, and no process or temp dir is left."""
    _require_uml()
    made: list[str] = []
    mkdtemp = tempfile.mkdtemp

    def spy(*args: object, **kwargs: object) -> str:
        path = mkdtemp(*args, **kwargs)  # type: ignore[call-overload]
        made.append(path)
        return path

    monkeypatch.setattr(uml.tempfile, "mkdtemp", spy)
    with pytest.raises(uml.UmlTimeout):
        uml.run_in_uml(["sleep", "600"], cwd=ROOT, timeout=5)
    monkeypatch.undo()
    assert made and not any(os.path.exists(p) for p in made)
    for entry in os.scandir("/proc"):
        try:
            cmdline = Path(entry.path, "cmdline").read_bytes() if entry.name.isdigit() else b""
        except OSError:
            continue
        assert not any(p.encode() in cmdline for p in made), cmdline


def test_vcan_marker_is_registered(pytestconfig: pytest.Config) -> None:
    """The vcan marker is declared (conftest.py), so `-m vcan` selects and never warns."""
    assert any(m.startswith("vcan:") for m in pytestconfig.getini("markers"))


# --- inside UML ------------------------------------------------------------------------------

def _bus(**kwargs: object):
    import can

    return can.Bus(interface="socketcan", channel=CHANNEL, **kwargs)


@pytest.mark.vcan
@inside
def test_guest_has_only_lo_and_vcan() -> None:
    """The UML guest has no network device but lo and vcan0: nothing can leave the machine."""
    assert sorted(os.listdir("/sys/class/net")) == ["lo", CHANNEL]
    assert Path(f"/sys/class/net/{CHANNEL}/type").read_text().strip() == "280"  # ARPHRD_CAN


@pytest.mark.vcan
@inside
def test_two_buses_send_and_receive() -> None:
    """Two python-can socketcan buses on vcan0 see each other's frames, not their own."""
    import can

    with _bus() as a, _bus() as b:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False))
        got = b.recv(timeout=2)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02\x03"
        b.send(can.Message(arbitration_id=0x1ABCDE, data=b"ok", is_extended_id=True))
        back = a.recv(timeout=2)
        assert back is not None and back.is_extended_id and back.arbitration_id == 0x1ABCDE
        assert bytes(back.data) == b"ok"
        assert a.recv(timeout=0.05) is None and b.recv(timeout=0.05) is None


@pytest.mark.vcan
@inside
def test_a_send_only_bus_is_passed_nothing_by_the_kernel() -> None:
    """open_can_bus(receive=False), as the agent opens it: its frames go out, none come in."""
    import can

    from formation.bus.can_bus import open_can_bus

    quiet, _ = open_can_bus(f"socketcan:{CHANNEL}", run="vcan-test", receive=False)
    with quiet, _bus() as b:
        quiet.send(can.Message(arbitration_id=0x201, data=b"cmd", is_extended_id=False))
        got = b.recv(timeout=2)
        assert got is not None and bytes(got.data) == b"cmd"
        b.send(can.Message(arbitration_id=0x181, data=b"status", is_extended_id=False))
        assert quiet.recv(timeout=0.2) is None


@pytest.mark.vcan
@inside
def test_wheel_command_sized_frame_arrives_unchanged() -> None:
    """An 8-byte standard frame with ID 0x201 (WheelCommand_1) keeps its ID, DLC and data."""
    import can

    data = bytes([0x10, 0x27, 0xF0, 0xD8, 0x2A, 0x00, 0x13, 0xC5])
    with _bus() as tx, _bus() as rx:
        tx.send(can.Message(arbitration_id=0x201, data=data, is_extended_id=False))
        got = rx.recv(timeout=2)
    assert got is not None
    assert (got.arbitration_id, got.is_extended_id, got.dlc, bytes(got.data)) == (0x201, False, 8, data)
    assert not got.is_remote_frame and not got.is_error_frame and got.channel == CHANNEL


ECHO = f"""
import sys
import can

bus = can.Bus(interface="socketcan", channel={CHANNEL!r},
              can_filters=[{{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}}])
print("ready", flush=True)
for i in range({FRAMES}):
    msg = bus.recv(timeout=10)
    if msg is None or int.from_bytes(msg.data, "little") != i:
        print("out of order at", i, msg, flush=True)
        sys.exit(1)
    bus.send(can.Message(arbitration_id=0x180, data=msg.data, is_extended_id=False))
bus.shutdown()
print("received", {FRAMES}, "in order", flush=True)
"""


@pytest.mark.vcan
@inside
def test_frames_between_two_processes_in_order(capsys: pytest.CaptureFixture[str]) -> None:
    """Another process receives 200 frames in order and echoes each one; report the RTT median."""
    import can

    with _bus(can_filters=[{"can_id": 0x180, "can_mask": 0x7FF, "extended": False}]) as bus:
        echo = subprocess.Popen([sys.executable, "-c", ECHO], stdout=subprocess.PIPE, text=True)
        try:
            assert echo.stdout is not None and echo.stdout.readline().strip() == "ready"
            rtts = []
            for i in range(FRAMES):
                data = i.to_bytes(2, "little")
                sent = time.perf_counter()
                bus.send(can.Message(arbitration_id=0x100, data=data, is_extended_id=False))
                back = bus.recv(timeout=5)
                rtts.append(time.perf_counter() - sent)
                assert back is not None and back.arbitration_id == 0x180 and bytes(back.data) == data
            out, _ = echo.communicate(timeout=30)
        finally:
            if echo.poll() is None:
                echo.kill()
                echo.wait()
    assert echo.returncode == 0 and f"received {FRAMES} in order" in out, out
    median = statistics.median(rtts) * 1e3
    with capsys.disabled():
        print(f"\nsocketcan {CHANNEL} round trip between two processes in UML, {FRAMES} frames: "
              f"median {median:.3f} ms, max {max(rtts) * 1e3:.3f} ms")


@pytest.mark.vcan
@inside
def test_lockstep_run_on_vcan0_equals_sim(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """V-A distributed in lockstep with the wheel-force frames on vcan0: equals formation sim bit
    for bit, and every frame on the bus decodes through the DBC."""
    import numpy as np

    from formation.bus.can_frames import decode_frame
    from formation.bus.recording import Recording
    from formation.tools.cli import main
    from formation.tools.logs.timeseries import load_series

    scenario = str(ROOT / "scenarios" / "formation.toml")
    start = time.monotonic()
    assert main(["run", scenario, "--mode", "lockstep", "--can", f"socketcan:{CHANNEL}", "-o",
                 str(tmp_path / "run"), "-q", "--no-plots", "--set", f"duration={UML_DURATION}"]) == 0
    took = time.monotonic() - start
    assert main(["sim", scenario, "-o", str(tmp_path / "sim"), "-q", "--no-plots",
                 "--set", f"duration={UML_DURATION}"]) == 0

    def truth(d: Path) -> np.ndarray:
        s = load_series(Recording(d))
        return np.stack([s.x, s.y, s.theta, s.v, s.omega, s.f1, s.f2], axis=-1)

    run, sim = truth(tmp_path / "run"), truth(tmp_path / "sim")
    assert run.shape == sim.shape and np.array_equal(run, sim)
    rec = Recording(tmp_path / "run")
    assert f"can/{CHANNEL}" in rec.topics
    frames = [r.message for r in rec.messages([f"can/{CHANNEL}"])]
    import can

    names = set()
    for f in frames:
        msg = can.Message(arbitration_id=f.arbitration_id, data=bytes(f.data), is_extended_id=f.extended)
        decode_frame(msg)  # raises FrameError for anything the DBC does not describe
        names.add(f.name.split("_")[0])
    assert names == {"WheelCommand", "DriverStatus"}
    assert len(frames) >= 2 * rec.scenario.n * (rec.scenario.steps + 1)
    assert "SocketCAN vcan0" in (tmp_path / "run" / "logs" / "plant.log").read_text()
    with capsys.disabled():
        print(f"\nlockstep V-A ({UML_DURATION} s, {rec.scenario.steps + 1} steps) on {CHANNEL} in UML: {took:.1f} s, "
              f"{len(frames)} frames")
