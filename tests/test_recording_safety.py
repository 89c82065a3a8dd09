"""The recording of a distributed run: complete and numbered, self-describing, and crash-safe.

Lockstep: every publisher's sequence numbers arrive without a gap. Every process's
description is metadata, the DBC and the resolved configuration are attachments. A
recorder killed with SIGKILL leaves a file that ``formation recover`` turns into a finished
one holding everything but the last second; SIGTERM finalizes the file itself.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from formation.bus import schemas
from formation.bus.can_frames import DBC_PATH
from formation.bus.recording import CONFIG_ATTACHMENT, DBC_ATTACHMENT, Recording, RecordingError
from formation.bus.scenario import read_scenario
from formation.tools.cli import main
from formation.tools.logs.info import recording_info
from formation.tools.launch.launcher import ChildFailed, Launcher

from conftest import SCENARIOS

pytestmark = pytest.mark.distributed


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 s run, made twice into one directory: the second with --force replaces the first."""
    out = tmp_path_factory.mktemp("lockstep")
    args = ["run", str(SCENARIOS / "formation.toml"), "-o", str(out), "-q", "--set", "duration=2"]
    assert main([*args, "--set", "duration=1"]) == 0
    assert main(args) == 2  # error: ... already holds a run
    assert main([*args, "--force", "--bitrate", "1000000"]) == 0
    rec = Recording(out)
    assert rec.scenario.duration == 2.0
    # --bitrate reaches every process: the plant's and the recorder's emulated wires, the agents' pacing
    stats = [r.message for r in rec.messages(["plant/stats"])][0]
    assert [c.bitrate for c in stats.can] == [1_000_000]
    assert [c["bitrate"] for c in json.loads(rec.metadata["recorder"]["can"])] == [1_000_000]
    for who in ["agent/1", "agent/5", "recorder/recorder"]:
        assert json.loads(rec.metadata[f"process/{who}"]["options"])["bitrate"] == 1_000_000, who
    return out


def test_report_and_plots_from_the_mcap_alone_match_the_run(lockstep_run: Path, tmp_path: Path) -> None:
    import shutil

    lone = tmp_path / "lone.mcap"
    shutil.copy(lockstep_run / "run.mcap", lone)  # nothing beside it: no logs, no report, no scenario file
    assert main(["report", str(lone), "-o", str(tmp_path / "report.json")]) == 0
    assert json.loads((tmp_path / "report.json").read_text()) == json.loads((lockstep_run / "report.json").read_text())
    assert main(["plot", str(lone), "-o", str(tmp_path / "plots")]) == 0
    made = sorted(p.name for p in (lockstep_run / "plots").glob("*.png"))
    assert made and made == sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    for name in made:
        assert (tmp_path / "plots" / name).read_bytes() == (lockstep_run / "plots" / name).read_bytes(), name


def test_lockstep_recording_has_every_published_message(lockstep_run: Path) -> None:
    info = recording_info(lockstep_run)
    channels = {c["topic"]: c for c in info["channels"]}
    steps = 401
    for topic in ["plant/truth", *(f"robot/{i}/{k}" for i in range(1, 6) for k in ("perception", "control"))]:
        c = channels[topic]
        assert (c["messages"], c["first_sequence"], c["missing"]) == (steps, 0, 0), topic
    with open(lockstep_run / "run.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    gaps = json.loads(meta["recorder"]["gaps"])
    assert gaps and all(n == 0 for n in gaps.values()), gaps
    assert json.loads(meta["recorder"]["received"])["plant/truth"] == steps


def test_the_publishers_numbers_are_the_mcap_sequence(lockstep_run: Path) -> None:
    with open(lockstep_run / "run.mcap", "rb") as f:
        seqs = [m.sequence for _, _, m in make_reader(f).iter_messages(topics=["robot/3/perception"])]
    assert seqs == list(range(len(seqs)))


def test_every_process_describes_itself_and_the_config_and_dbc_are_attached(lockstep_run: Path) -> None:
    rec = Recording(lockstep_run)
    procs = {k.removeprefix("process/"): v for k, v in rec.metadata.items() if k.startswith("process/")}
    assert set(procs) == {"plant/plant", "recorder/recorder", *(f"agent/{i}" for i in range(1, 6))}
    for name, meta in procs.items():
        assert meta["version"] == rec.metadata["formation"]["version"], name
        assert meta["host"] and int(meta["pid"]) > 0, name
        assert meta["can"].startswith(("Zenoh transport", "SocketCAN")), name
        assert json.loads(meta["zenoh"])["mode"] == ("router" if name == "plant/plant" else "client")
    assert procs["plant/plant"]["mode"] == "lockstep"
    with open(lockstep_run / "run.mcap", "rb") as f:
        attachments = {a.name: a.data for a in make_reader(f).iter_attachments()}
    assert attachments[DBC_ATTACHMENT] == DBC_PATH.read_bytes()
    config = json.loads(attachments[CONFIG_ATTACHMENT])["processes"]
    assert config["plant/plant"]["options"]["mode"] == "lockstep"
    assert config["agent/2"]["options"]["robot_id"] == 2


def _launch(tmp_path: Path, duration: float, mode: str = "lockstep") -> Launcher:
    path = SCENARIOS / "formation.toml"
    sets = [f"duration={duration}"]
    sc, _ = read_scenario(path, sets)
    return Launcher(path, sc, sets, tmp_path, mode=mode, can="auto")


def test_a_recorder_killed_with_sigkill_is_recovered_up_to_the_last_second(tmp_path: Path) -> None:
    launcher = _launch(tmp_path, 20)
    killed_at: list[int] = []

    def on_status(st: schemas.PlantStatus) -> None:
        if st.step > 800 and not killed_at:
            killed_at.append(time.time_ns())
            launcher.recorder.proc.send_signal(signal.SIGKILL)

    launcher.start()
    try:
        with pytest.raises(ChildFailed, match="recorder exited with code -9"):
            launcher.supervise(on_status)
    finally:
        launcher.stop_all()
    src = tmp_path / "run.mcap"
    with pytest.raises(RecordingError, match="formation recover"):
        Recording(src)
    out = tmp_path / "recovered.mcap"
    assert main(["recover", str(src), "-o", str(out), "-q"]) == 0
    with open(out, "rb") as f:  # the standard reader, nothing of ours
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        truth = [m for _, _, m in reader.iter_messages(topics=["plant/truth"])]
    last = max(m.log_time for m in truth)
    print(f"recovered {len(truth)} truth steps, up to {(killed_at[0] - last) / 1e9:.3f} s before the kill")
    assert last >= killed_at[0] - 1_000_000_000, f"lost {(killed_at[0] - last) / 1e9:.2f} s before the kill"
    steps = [schemas.decode(m.data, schemas.WorldState).step for m in truth]
    assert steps == list(range(len(steps))), "a gapless prefix of the run"
    rec = Recording(out)  # our reader too: scenario, DBC still attached
    assert rec.scenario.n == 5 and DBC_ATTACHMENT in rec.attachment_names
    # The recorder kept CAN frames live as raw captures only: their decoded view is derived in the copy.
    counts = rec.channel_counts()
    with open(out, "rb") as f:
        captured = [schemas.decode(m.data, schemas.CanCapture)
                    for _, _, m in make_reader(f).iter_messages(topics=["capture/can/can0"])]
    frames = [(t, i, d) for c in captured for t, i, d in zip(c.t, c.arbitration_id, c.data)]
    assert len(frames) >= 8 * len(truth) and counts["can/can0"] == len(frames)
    view = [m.message for m in rec.messages(["can/can0"])]
    assert [(f.t, f.arbitration_id, bytes(f.data)) for f in view] == frames
    assert {f.name for f in view} == {f"{kind}_{n}" for kind in ("WheelCommand", "DriverStatus") for n in range(1, 6)}


@pytest.mark.parametrize("mode, views_on_stop", [("lockstep", 10_000), ("realtime", 100)])
def test_a_recorder_stopped_with_sigterm_finalizes_its_file(mode: str, views_on_stop: int, tmp_path: Path) -> None:
    """Within its --views-on-stop the file gets its Foxglove views; beyond, it is finished without them, and
    formation recover adds them. In realtime the recorder runs at nice 10 where the plant and the agents cannot be
    put under SCHED_FIFO (with it they go first anyway: nice 0), in lockstep at the others' priority."""
    launcher = _launch(tmp_path, 20, mode)
    launcher.recorder_args = ["--views-on-stop", str(views_on_stop)]
    stopped = threading.Event()
    signalled: list[float] = []
    niceness: list[int] = []

    def on_status(st: schemas.PlantStatus) -> None:
        if st.step > 400 and not stopped.is_set():
            stopped.set()
            niceness.append(os.getpriority(os.PRIO_PROCESS, launcher.recorder.proc.pid) - os.getpriority(
                os.PRIO_PROCESS, 0))
            signalled.append(time.monotonic())
            launcher.recorder.proc.send_signal(signal.SIGTERM)

    launcher.start()
    try:
        deadline = time.monotonic() + 60
        stop = threading.Event()
        t = threading.Thread(target=lambda: launcher.supervise(on_status, stop), daemon=True)
        t.start()
        while launcher.recorder.proc.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        took = time.monotonic() - signalled[0]
        stop.set()
        t.join(timeout=5)
    finally:
        launcher.stop_all()
    assert launcher.recorder.proc.returncode == 0
    assert niceness == [10 if mode == "realtime" and not launcher.rt_priority else 0]
    assert took < 2.0, f"the recorder took {took:.2f} s to finish after SIGTERM"
    rec = Recording(tmp_path)  # finished: summary and index present
    assert rec.message_count and rec.message_count > 400
    truths = rec.channel_counts()["plant/truth"]
    views = rec.metadata["recorder"]["views"]
    frames = rec.channel_counts()["capture/can/can0"] and rec.metadata["recorder"]["received"]
    frames = json.loads(frames)["can/can0"]
    # Past step 400: in lockstep each step's five commands and five DriverStatus frames. In realtime the recorder
    # runs behind the plant and agents (SCHED_FIFO, or nice 10 without it) and takes in what had reached it by the
    # SIGTERM, which on a busy machine is far behind the plant (clean-clone runs: 3,617 and 1,539 frames at step
    # 400): that its frames are all kept is checked below.
    assert frames >= 10 * 400 if mode == "lockstep" else frames > 0
    if views_on_stop > truths:
        assert views == "written" and rec.channel_counts()["viz/robot/1/state"] == truths
        assert rec.channel_counts()["can/can0"] == frames
        return
    assert views.startswith("skipped") and not any(t.startswith(("viz/", "can/")) for t in rec.topics)
    copy = tmp_path / "with-views.mcap"
    assert main(["recover", str(tmp_path / "run.mcap"), "-o", str(copy)]) == 0
    assert Recording(copy).channel_counts()["viz/robot/1/state"] == truths
    assert Recording(copy).channel_counts()["can/can0"] == frames


def test_a_failing_can_bus_does_not_stop_the_recording(endpoint: str, tmp_path: Path) -> None:
    """The writer counts a CAN receive error and goes on writing the Zenoh messages and the metadata."""
    import can
    import zenoh

    from formation.bus import checks
    from formation.bus.meta import METADATA_PREFIX
    from formation.bus.publisher import NumberedPublisher
    from formation.bus.recorder import RecorderNode, RecorderOptions
    from formation.bus.recording import Recorder
    from formation.bus.session import client_options, open_session

    sc, _ = read_scenario(SCENARIOS / "formation.toml", ["duration=0.1"])  # 20 steps: the status's 3 is one
    opts = client_options(endpoint)
    node = RecorderNode(RecorderOptions(run="canerr", out=tmp_path / "run.mcap", zenoh=opts))
    node.limits = checks.Limits.of(sc)  # as run() sets them from the plant's scenario
    session = open_session(opts)
    broken = can.Bus(interface="virtual", channel="canerr")
    broken.shutdown()  # every recv now raises CanOperationError, as on a bus whose interface went away
    try:
        sub = session.declare_subscriber(node.keys.recorded[0], zenoh.handlers.FifoChannel(16))
        pub = NumberedPublisher(session, node.keys.agent_status(1))  # same session: delivered locally
        status = schemas.AgentStatus(id=1, state="running", reason="test", step=3, perceptions=3, commands=3,
                                     rejected={})
        for _ in range(3):
            pub.put(schemas.encode(status))
        node._q.append(("meta", "agent/1", {"role": "agent"}, time.time_ns(), None))
        with Recorder(tmp_path / "run.mcap", sc) as rec:
            deadline = time.monotonic() + 10
            while node.counts.get("robot/1/status", 0) < 3:
                assert time.monotonic() < deadline, f"written: {node.counts}"
                node._drain(rec, [sub], broken, "canerr")
                time.sleep(0.01)
            node._summarise(rec)
        sub.undeclare()
    finally:
        session.close()
    assert node.can_errors >= 1
    rec = Recording(tmp_path / "run.mcap")
    assert rec.metadata["recorder"]["can_errors"] == str(node.can_errors)
    assert [r.message.state for r in rec.messages(["robot/1/status"])] == ["running"] * 3
    assert rec.metadata[METADATA_PREFIX + "agent/1"] == {"role": "agent"}


def test_sigterm_ends_a_recorder_that_cannot_keep_up(tmp_path: Path) -> None:
    """Under a flood it cannot keep up with, SIGTERM still ends the recorder soon, with a finished file."""
    import subprocess
    import sys

    from formation.tools.launch.launcher import free_port

    run, endpoint, out = "flood-sigterm", f"tcp/127.0.0.1:{free_port()}", tmp_path / "run.mcap"
    flood = subprocess.Popen([sys.executable, "-m", "formation.tools.bench", "_flood", endpoint, run, "2000000", "20",
                              "recorder"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recorder = subprocess.Popen([sys.executable, "-m", "formation.tools.cli", "record", "--run", run, "--connect",
                                 endpoint, "--can", "zenoh:can0", "-o", str(out)], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        # The flood is being written: beyond the attachments a file starts with (the DBC alone is 192 KB).
        while not out.exists() or out.stat().st_size < 600_000:
            assert recorder.poll() is None and time.monotonic() < deadline, "the recorder never got the flood"
            time.sleep(0.05)
        recorder.send_signal(signal.SIGTERM)
        sent = time.monotonic()
        _, err = recorder.communicate(timeout=30)
        took = time.monotonic() - sent
        assert flood.poll() is None, "the flood was over before the signal: nothing tested"
    finally:
        for p in (recorder, flood):
            if p.poll() is None:
                p.kill()
            p.wait()
    assert recorder.returncode == 0, err.decode()
    assert took < 10, f"the recorder took {took:.1f} s after SIGTERM"
    rec = Recording(out)  # finished: summary and index present
    assert rec.message_count and rec.message_count > 1000
