"""Log tools: CAN export through python-can's writers reads back with its readers; info counts and gaps."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from formation.bus.can_frames import (DriverStatus, Fault, WheelCommand, database, describe_frame, encode_command,
                                      encode_status)
from formation.bus.recording import TRUTH_TOPIC, Recorder, Recording
from formation.bus.schemas import CanFrame
from formation.tools.cli import main
from formation.tools.logs.export import SUFFIXES, export_can
from formation.tools.logs.info import info_table, recording_info
from formation.tools.sim import run_sim

from conftest import SCENARIOS, make_scenario

T0 = 1797190000.123456
STEPS = 120
NODES = 5


def _frame(msg: can.Message, channel: str, t: float) -> CanFrame:
    name, signals = describe_frame(msg)
    return CanFrame(t=t, channel=channel, arbitration_id=msg.arbitration_id, extended=msg.is_extended_id,
                    remote=msg.is_remote_frame, error=msg.is_error_frame, dlc=msg.dlc, data=list(msg.data),
                    name=name, signals=signals)


def _can_frames() -> list[CanFrame]:
    """Commands and statuses of 5 robots on can0 and robot 1's status again on can1, interleaved in time."""
    out = []
    for k in range(STEPS):
        for n in range(1, NODES + 1):
            t = T0 + k * 0.005 + n * 3.7e-6 + 1.3e-7  # sub-microsecond parts, rounded by the text formats
            f1, f2 = 0.01 * k - 0.3 * n, -0.02 * k + 0.25 * n
            out.append(_frame(encode_command(WheelCommand(n, f1, f2, k, k)), "can0", t))
            faults = Fault.CLIPPED if k % 7 == 0 else Fault(0)
            out.append(_frame(encode_status(DriverStatus(n, f1, f2, k, k, faults)), "can0", t + 0.0011))
        out.append(_frame(encode_status(DriverStatus(1, 0.5, -0.5, k, k)), "can1", T0 + k * 0.005 + 0.0021))
    return out


@pytest.fixture(scope="module")
def can_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[CanFrame]]:
    """A recording with CAN frames on two channels (log time = frame time + 50 us) and its frames by time."""
    path = tmp_path_factory.mktemp("can") / "run.mcap"
    frames = _can_frames()
    with Recorder(path, make_scenario("formation", duration=0.5), metadata={"mode": "distributed"}) as rec:
        for f in frames:
            rec.write(f"can/{f.channel}", f, int(f.t * 1e9) + 50_000)
    return path, sorted(frames, key=lambda f: f.t)


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sim") / "run.mcap"
    run_sim(make_scenario("formation", duration=0.5), path)
    return path


def _read(path: Path, **kwargs: object) -> list[can.Message]:
    return list(can.LogReader(path, **kwargs))


def _same_frames(got: list[can.Message], want: list[CanFrame]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert (g.arbitration_id, bytes(g.data), g.dlc, g.is_extended_id) == \
               (w.arbitration_id, bytes(w.data), w.dlc, w.extended)


# channel each reader gives back: names for candump, none in CSV, ASC/BLF readers subtract the 1 their writers add
READ_CHANNEL: dict[str, Callable[[str], object]] = {
    ".log": lambda name: name,
    ".csv": lambda name: None,
    ".asc": lambda name: {"can0": 0, "can1": 1}[name],
    ".blf": lambda name: {"can0": 0, "can1": 1}[name],
    ".trc": lambda name: {"can0": 1, "can1": 2}[name],
}


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_export_reads_back_with_python_can(suffix: str, can_run: tuple[Path, list[CanFrame]], tmp_path: Path) -> None:
    path, frames = can_run
    out = tmp_path / f"frames{suffix}"
    assert export_can(path, out) == len(frames) == STEPS * (2 * NODES + 1)
    got = _read(out)
    _same_frames(got, frames)
    assert [g.channel for g in got] == [READ_CHANNEL[suffix](f.channel) for f in frames]
    if suffix == ".asc":  # stored relative to the first frame, which is 0.0 for the reader by default
        assert max(abs(g.timestamp - (f.t - frames[0].t)) for g, f in zip(got, frames)) < 1e-6
        absolute = _read(out, relative_timestamp=False)  # from "Begin Triggerblock": the first frame's time, to the ms
        assert max(abs(g.timestamp - f.t) for g, f in zip(absolute, frames)) < 1e-3
        head = out.read_text().splitlines()
        assert head[0].removeprefix("date ") == head[3].removeprefix("Begin Triggerblock "), "date = measurement start"
    else:
        assert max(abs(g.timestamp - f.t) for g, f in zip(got, frames)) < 1e-6
    assert all(g.timestamp <= h.timestamp for g, h in zip(got, got[1:])), "channels merged in time order"


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_exported_frames_decode_to_the_recorded_signals(suffix: str, can_run: tuple[Path, list[CanFrame]],
                                                        tmp_path: Path) -> None:
    path, frames = can_run
    out = tmp_path / f"frames{suffix}"
    export_can(path, out)
    db = database()
    for g, f in zip(_read(out), frames):
        decoded = db.decode_message(g.arbitration_id, bytes(g.data), decode_choices=False)
        assert f.signals and decoded == f.signals
        forces = ("F1", "F2") if f.name.startswith("WheelCommand") else ("F1Applied", "F2Applied")
        assert all(decoded[s] == f.signals[s] for s in forces)


def test_candump_lines(can_run: tuple[Path, list[CanFrame]], tmp_path: Path) -> None:
    path, frames = can_run
    out = tmp_path / "frames.log"
    export_can(path, out)
    lines = out.read_text().splitlines()
    assert len(lines) == len(frames)
    line = re.compile(r"^\((\d{10}\.\d{6})\) (can[01]) ([0-9A-F]{3})#([0-9A-F]{16})( [RT])?$")
    for text, f in zip(lines, frames):
        m = line.match(text)
        assert m, text
        assert (m[2], int(m[3], 16), bytes.fromhex(m[4])) == (f.channel, f.arbitration_id, bytes(f.data))
        assert abs(float(m[1]) - f.t) < 1e-6
    assert lines[0].startswith("(1797190000.123460) can0 201#")


def test_export_one_channel_progress_and_refusals(can_run: tuple[Path, list[CanFrame]], sim_run: Path,
                                                  tmp_path: Path) -> None:
    path, frames = can_run
    out = tmp_path / "can1.blf"
    assert export_can(path, out, channel="can1") == STEPS
    assert {(m.arbitration_id, m.channel) for m in _read(out)} == {(0x181, 0)}  # the only channel: number 1
    with pytest.raises(FileExistsError):
        export_can(path, out)
    calls: list[tuple[int, int]] = []
    assert export_can(path, out, force=True, progress=lambda done, total: calls.append((done, total))) == len(frames)
    assert calls == [(1000, len(frames)), (len(frames), len(frames))]
    with pytest.raises(ValueError, match=r"\.log, \.asc, \.blf, \.csv, \.trc"):
        export_can(path, tmp_path / "frames.pcap")
    with pytest.raises(ValueError, match="has no CAN frames on channel 'vcan9'"):
        export_can(path, tmp_path / "x.log", channel="vcan9")
    with pytest.raises(ValueError, match="has no CAN frames"):
        export_can(sim_run, tmp_path / "sim.log")
    assert not (tmp_path / "x.log").exists() and not (tmp_path / "sim.log").exists()


def test_info_of_a_sim_recording(sim_run: Path) -> None:
    sc = make_scenario("formation", duration=0.5)
    info = recording_info(sim_run)
    json.dumps(info)  # plain data
    assert {c["topic"] for c in info["channels"]} == set(Recording(sim_run).topics)
    data = [c for c in info["channels"] if not c["topic"].startswith("viz/")]  # viz/: tests/test_foxglove.py
    assert len(data) == 1 + 2 * sc.n
    for c in data:
        assert c["messages"] == sc.steps + 1 and c["missing"] == 0, c
        assert c["duration"] == pytest.approx(sc.steps * sc.dt) and c["rate"] == pytest.approx(1 / sc.dt)
    schemas = {c["topic"]: c["schema"] for c in info["channels"]}
    assert schemas[TRUTH_TOPIC] == "formation.WorldState" and schemas["robot/3/control"] == "formation.Control"
    viz = sum(c["messages"] for c in info["channels"] if c["topic"].startswith("viz/"))
    assert viz > 0 and all(c["missing"] == 0 for c in info["channels"])
    assert info["messages"] == (1 + 2 * sc.n) * (sc.steps + 1) + viz == Recording(sim_run).message_count
    assert info["truth"] == {"first_step": 0, "last_step": sc.steps, "first_t": 0.0,
                             "last_t": pytest.approx(0.5), "every": 1, "missing_steps": 0}
    assert (info["scenario"], info["robots"], info["dt"], info["steps"]) == ("formation", 5, 0.005, 100)
    assert info["metadata"]["mode"] == "sim" and info["file_size"] == sim_run.stat().st_size
    assert info["obstacles"] == [] and info["target"] is None


def _copy(src: Path, dst: Path, keep: Callable[[str, int], bool], sequence: Callable[[int], int] = int) -> None:
    """Copy a recording message by message with the mcap Writer, dropping some and renumbering their sequence."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader, writer = make_reader(f), Writer(g)
        writer.start()
        for a in reader.iter_attachments():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages():
            if channel.id not in channels:
                if schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id])
            if keep(channel.topic, msg.sequence):
                writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time,
                                   sequence(msg.sequence))
        writer.finish()


def test_info_of_a_decimated_truth_counts_only_the_steps_it_should_hold(tmp_path: Path, capsys) -> None:
    """--record-every 20 of 101 steps: steps 0, 20, ..., 100 (no extra last); of 95 steps also 94, the last."""
    for duration, steps in ((0.5, 6), (0.47, 6)):
        run = tmp_path / f"d{duration}"
        assert main(["sim", str(SCENARIOS / "formation.toml"), "--set", f"duration={duration}", "--record",
                     "truth", "--record-every", "20", "-o", str(run), "-q", "--no-plots"]) == 0
        truth = recording_info(run)["truth"]
        assert (truth["every"], truth["missing_steps"]) == (20, 0), truth
        assert sum(1 for _ in Recording(run).raw_messages([TRUTH_TOPIC])) == steps
        _copy(run / "run.mcap", tmp_path / "lossy.mcap", lambda topic, seq: (topic, seq) != (TRUTH_TOPIC, 2))
        assert recording_info(tmp_path / "lossy.mcap")["truth"]["missing_steps"] == 1
    assert main(["info", str(run)]) == 0
    assert "1 in 20 and the last, 0 missing" in capsys.readouterr().out


def test_info_reports_dropped_messages(sim_run: Path, tmp_path: Path) -> None:
    lossy = tmp_path / "lossy.mcap"
    drops = {(TRUTH_TOPIC, 3), (TRUTH_TOPIC, 4), (TRUTH_TOPIC, 5), ("robot/2/perception", 0),
             ("robot/2/perception", 7)}
    _copy(sim_run, lossy, lambda topic, seq: (topic, seq) not in drops)
    info = recording_info(lossy)
    missing = {c["topic"]: c["missing"] for c in info["channels"]}
    first = {c["topic"]: c["first_sequence"] for c in info["channels"]}
    # Message 0 lost looks like a recorder that joined after it: first_sequence 1, not a gap.
    assert missing.pop(TRUTH_TOPIC) == 3 and missing.pop("robot/2/perception") == 1
    assert first.pop("robot/2/perception") == 1 and set(first.values()) == {0}
    assert set(missing.values()) == {0}
    assert info["truth"]["missing_steps"] == 3 and info["truth"]["last_step"] == 100
    no_seq = tmp_path / "no_sequence.mcap"
    _copy(sim_run, no_seq, lambda topic, seq: True, lambda seq: 0)
    assert {c["missing"] for c in recording_info(no_seq)["channels"] if c["messages"] > 1} == {None}, \
        "not detectable"


def test_info_table_renders(sim_run: Path) -> None:
    from rich.console import Console
    console = Console(record=True, width=160)
    console.print(info_table(recording_info(sim_run)))
    text = console.export_text()
    assert "robot/5/perception" in text and "formation.WorldState" in text and "0..100" in text


@pytest.mark.distributed
def test_export_and_info_of_a_distributed_run(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert main(["run", str(SCENARIOS / "formation.toml"), "-o", str(run), "-q", "--no-plots",
                 "--set", "duration=0.3"]) == 0
    rec = Recording(run)
    recorded = [r.message for r in rec.messages(["can/can0"])]
    # Frame times follow the wire's order (two clock reads per frame once made them go back a little).
    assert all(a.t <= b.t for a, b in zip(recorded, recorded[1:]))
    frames = sorted(recorded, key=lambda f: f.t)
    assert len(frames) >= 2 * 5 * 61, "a command and a status per robot and step"
    for suffix in (".log", ".blf"):
        out = tmp_path / f"run{suffix}"
        assert export_can(run, out) == len(frames)
        got = _read(out)
        _same_frames(got, frames)
        assert max(abs(g.timestamp - f.t) for g, f in zip(got, frames)) < 1e-6
    info = recording_info(run)
    by_topic = {c["topic"]: c for c in info["channels"]}
    assert by_topic["can/can0"]["messages"] == len(frames) and by_topic[TRUTH_TOPIC]["messages"] == 61
    assert all(c["missing"] == 0 for c in info["channels"])
    assert info["truth"]["missing_steps"] == 0 and info["metadata"]["mode"] == "distributed"


def test_a_realtime_run_that_overran_says_so_and_one_that_kept_up_does_not(tmp_path: Path) -> None:
    """The overload path of the realtime tests is for machines that cannot keep up: the report then says so."""
    import msgspec

    from formation.bus import schemas
    from formation.tools.logs.report import OVERRUN_NOTE, analyse, notes

    run_sim(make_scenario("formation", duration=0.5), tmp_path / "run.mcap")
    report = analyse(tmp_path).report
    stats = schemas.PlantStats(mode="realtime", steps=100, wall_s=0.5, overruns=0, robots=[], rejected={}, can=[])
    kept = msgspec.structs.replace(report, runtime=stats)
    late = msgspec.structs.replace(report, runtime=msgspec.structs.replace(stats, overruns=int(OVERRUN_NOTE * 100) + 1))
    assert not any("overran" in n for n in notes(kept))
    assert [n for n in notes(late) if "overran" in n] == [
        "realtime: the plant overran 11 of 100 steps (more than 10%): this machine did not keep the 5 ms period, "
        "so the loop ran steps behind and the outcome may differ from formation sim's"]
    timing = schemas.RobotTiming(id=1, commands=80, latency_p50_ms=4.0, latency_p99_ms=9.0, latency_max_ms=12.0,
                                 late=30, missed=11, timeouts=0)
    behind = msgspec.structs.replace(report, runtime=msgspec.structs.replace(stats, robots=[timing]))
    assert [n for n in notes(behind) if "missed" in n] == [
        "realtime: 11 of 100 commands missed their step (more than 10%): this machine did not keep the 5 ms "
        "period, so the loop ran steps behind and the outcome may differ from formation sim's"]
