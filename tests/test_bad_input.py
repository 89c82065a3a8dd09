"""Bad input during a live run: rejected, counted per kind, logged once per kind, recorded, reported.

A lockstep V-A run while a stranger on the network puts garbage on robot 2's perception
key (undecodable bytes, the wrong shape, the wrong schema version, NaN, another robot's
perception, an unknown neighbour, old steps) and corrupt WheelCommand frames for robot 2 on
the CAN bus (bad checksum, wrong DLC). The run must not notice: it still equals
``formation sim`` bit for bit.
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import can
import msgpack
import numpy as np
import pytest

from formation.bus import schemas
from formation.bus.can_bus import open_can_bus
from formation.bus.can_frames import WheelCommand, encode_command
from formation.bus.keys import Keys
from formation.bus.recording import Recording
from formation.bus.scenario import read_scenario
from formation.bus.session import client_options, open_session
from formation.tools.cli import main
from formation.tools.launch.launcher import Launcher
from formation.tools.logs.timeseries import load_series

from conftest import SCENARIOS

pytestmark = pytest.mark.distributed
SETS = ["duration=3"]
PER_KIND = 40


def _perception(robot: int, step: int, **state: float) -> dict:
    return {"ver": 1, "step": step, "t": step * 0.005, "id": robot,
            "state": {"x": 1.0, "y": 1.0, "theta": 0.0, "v": 0.0, "omega": 0.0, **state},
            "neighbours": [], "obstacles": []}


BAD_PERCEPTIONS = {
    "undecodable": b"\xc1\xc1 not msgpack",
    "invalid": msgpack.packb({"step": "soon", "bogus": [1, 2]}),
    "version": msgpack.packb({**_perception(2, 10**6), "ver": 7}),
    "nan": msgpack.packb(_perception(2, 10**6, x=math.nan)),
    "wrong_robot": msgpack.packb(_perception(3, 10**6)),
    "bad_neighbour": msgpack.packb({**_perception(2, 10**6), "neighbours": [{"id": 99, "x": 0.0, "y": 0.0}]}),
    "old_step": msgpack.packb(_perception(2, 0)),
}


def _bad_frames() -> list[can.Message]:
    good = encode_command(WheelCommand(2, 1.0, -1.0, 5, 3, True))
    corrupt = bytearray(good.data)
    corrupt[0] ^= 0x55
    return [can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=bytes(corrupt), dlc=8),
            can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=bytes(good.data[:7]), dlc=7)]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bad")
    path = SCENARIOS / "formation.toml"
    sc, _ = read_scenario(path, SETS)
    launcher = Launcher(path, sc, SETS, out, mode="lockstep", can="auto")
    done = threading.Event()

    def attack() -> None:
        keys = Keys(launcher.run_id)
        session = open_session(client_options(launcher.endpoint, timeout=10))
        bus = None
        try:
            bus, _ = open_can_bus("zenoh:can0", run=launcher.run_id, session=session)
            for _ in range(PER_KIND):
                for payload in BAD_PERCEPTIONS.values():
                    session.put(keys.perception(2), payload)
                for frame in _bad_frames():
                    bus.send(frame)
        finally:
            if bus is not None:
                bus.shutdown()
            session.close()

    def on_status(st: schemas.PlantStatus) -> None:
        if st.step > 100 and not done.is_set():
            done.set()
            threading.Thread(target=attack, daemon=True).start()

    launcher.start()
    try:
        launcher.supervise(on_status)
    finally:
        launcher.stop_all()
    assert done.is_set()
    assert main(["report", str(out), "-o", str(out / "report.json")]) == 0
    return out


def test_the_run_does_not_notice(run: Path, tmp_path: Path) -> None:
    assert main(["sim", str(SCENARIOS / "formation.toml"), "-o", str(tmp_path), "-q", "--no-plots",
                 *(a for s in SETS for a in ("--set", s))]) == 0
    a, b = load_series(Recording(run)), load_series(Recording(tmp_path))
    assert np.array_equal(np.stack([a.x, a.y, a.theta]), np.stack([b.x, b.y, b.theta]))
    stats = [r.message for r in Recording(run).messages(["plant/stats"])][0]
    assert all(r.timeouts == 0 for r in stats.robots), "no garbage displaced a real perception"


def test_rejections_are_counted_per_kind_recorded_and_reported(run: Path) -> None:
    report = json.loads((run / "report.json").read_text())
    agent = report["rejections"]["agent/2"]
    for kind in ("undecodable", "invalid", "version", "wrong_robot", "bad_neighbour", "old_step"):
        assert agent.get(kind, 0) >= PER_KIND if kind != "invalid" else agent[kind] >= 2 * PER_KIND, (kind, agent)
    drivers = report["rejections"]["plant/drivers"]
    assert drivers.get("checksum", 0) >= PER_KIND and drivers.get("dlc", 0) >= PER_KIND, drivers
    assert report["rejections"]["recorder"]["undecodable"] >= PER_KIND  # it validates what it records too
    # A slow agent may see its step twice (the plant sends it again after RESEND s): not garbage.
    assert all(not kinds or set(kinds) <= {"superseded", "duplicate", "repeat"}
               for who, kinds in report["rejections"].items() if who.startswith("agent/") and who != "agent/2")


def test_each_kind_is_logged_once_not_per_message(run: Path) -> None:
    agent_log = (run / "logs" / "agent-2.log").read_text().splitlines()
    firsts = [line for line in agent_log if "robot 2 perception: rejected (" in line]
    kinds = {line.split("rejected (")[1].split(")")[0] for line in firsts}
    assert len(firsts) == len(kinds) >= 6, firsts
    summaries = [line for line in agent_log if "more rejected" in line]
    assert len(summaries) <= 2, "at most one summary per 10 s plus the one at exit"
    plant_log = (run / "logs" / "plant.log").read_text()
    assert plant_log.count("motor drivers: rejected (checksum)") == 1
    assert plant_log.count("motor drivers: rejected (dlc)") == 1
