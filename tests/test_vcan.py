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
VCAN_TESTS = 7  # the tests marked vcan below; all must pass inside UML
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
    from formation.agent import compiled

    compiled.prepare()  # the guest loads the host's kernel module: built inside UML, the run took 118-152 s, not 48-60
    start = time.monotonic()
    result = uml.run_in_uml(argv, cwd=ROOT, timeout=900,
                            env={"FORMATION_INSIDE_UML": "1", "PYTHONDONTWRITEBYTECODE": "1",
                                 "FORMATION_CACHE_DIR": str(compiled.cache_dir())})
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


VXCAN_DOC = ROOT / "docs" / "hosts-and-containers.md"
DOCKER_PID = "pid=$(docker inspect -f '{{.State.Pid}}' CONTAINER)"
# In the network namespace (the container's): its vcan0 sends a WheelCommand-sized frame, then waits for the host's.
CONTAINER_SIDE = """
import json, sys, can
seen = []
with can.Bus(interface="socketcan", channel="vcan0") as bus:
    bus.send(can.Message(arbitration_id=0x203, data=bytes(range(8)), is_extended_id=False))
    while (m := bus.recv(timeout=10)) is not None:
        seen.append(m.arbitration_id)
        if m.arbitration_id == 0x183:
            break
    while (m := bus.recv(timeout=0.3)) is not None:
        seen.append(m.arbitration_id)
print(json.dumps(seen))
"""


def _vxcan_recipe() -> str:
    """The documented per-container commands: the ``sh`` block of docs/hosts-and-containers.md that makes a vxcan."""
    from test_docs import _BLOCK  # what test_docs takes for a document's sh block

    return next(b for b in _BLOCK.findall(VXCAN_DOC.read_text()) if "type vxcan" in b)


@pytest.mark.vcan
@inside
def test_the_vxcan_recipe_joins_a_namespace_of_its_own_to_vcan0(tmp_path: Path) -> None:
    """docs/hosts-and-containers.md's commands for a container in a network namespace of its own, run as written,
    with a process in a namespace of its own standing in for the container (its pid for docker inspect's): a frame
    from inside reaches the host's vcan0, one from the host reaches inside, and inside hears its own once more
    through the host, as the document says."""
    import json
    import shutil

    import can

    if shutil.which("cangw") is None:
        pytest.fail("no cangw in the guest: apt-get install can-utils (the vxcan recipe of "
                    "docs/hosts-and-containers.md needs it)")
    recipe = _vxcan_recipe()
    assert DOCKER_PID in recipe, "the recipe's docker inspect line changed: update DOCKER_PID"
    # The guest's modprobe loads the UML kernel's modules (tools.launch.uml registers it with the kernel).
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "modprobe").symlink_to(Path("/proc/sys/kernel/modprobe").read_text().strip())
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}"}
    holder = subprocess.Popen(["unshare", "--net", "sleep", "120"])  # the container: a namespace of its own
    try:
        deadline = time.monotonic() + 10
        while os.readlink(f"/proc/{holder.pid}/ns/net") == os.readlink("/proc/self/ns/net"):
            assert time.monotonic() < deadline, "unshare --net made no namespace"
            time.sleep(0.01)
        script = recipe.replace(DOCKER_PID, f"pid={holder.pid}")
        done = subprocess.run(["bash", "-euo", "pipefail", "-c", script], env=env, capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 0, done.stderr
        with can.Bus(interface="socketcan", channel=CHANNEL) as host:
            inside = subprocess.Popen(["nsenter", "-t", str(holder.pid), "-n", sys.executable, "-c", CONTAINER_SIDE],
                                      stdout=subprocess.PIPE, text=True)
            got = host.recv(timeout=10)
            assert got is not None and got.arbitration_id == 0x203 and bytes(got.data) == bytes(range(8))
            host.send(can.Message(arbitration_id=0x183, data=b"\x07" * 8, is_extended_id=False))
            out, _ = inside.communicate(timeout=20)
        assert inside.returncode == 0
        seen = json.loads(out)
        assert 0x183 in seen and seen.count(0x203) == 1, seen  # the host's frame, and its own back once
    finally:
        holder.kill()
        holder.wait()
        subprocess.run(["ip", "link", "del", "vxcan-a3"], capture_output=True)  # both ends, and the rules on it
        subprocess.run(["cangw", "-F"], capture_output=True)
    assert sorted(os.listdir("/sys/class/net")) == ["lo", CHANNEL]
