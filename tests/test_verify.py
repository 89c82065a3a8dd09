"""formation verify: today's agent program re-driven with recorded perceptions reproduces the recorded commands.

Sim recordings are checked against their control telemetry, distributed ones against the
WheelCommand frames; a changed gain or changed controller code makes it fail. Realtime
runs skip superseded perceptions, so only the perceptions the agent acted on are re-driven.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from formation.agent import program
from formation.agent.controller import F1, ControlOutput
from formation.agent.program import RobotProgram, wheel_frame
from formation.bus import schemas
from formation.bus.can_frames import describe_frame
from formation.bus.recording import Recorder, Recording, perception_topic
from formation.tools.cli import main
from formation.tools.sim import run_sim
from formation.tools.logs.verify import verify_recording

from conftest import SCENARIOS, make_scenario

GAIN = ["--set", "gains.k_p=3.0"]  # the scenario has k_p = 4


def _verify(path: Path, *extra: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, dict, str]:
    code = main(["verify", str(path), "--json", *extra])
    out, err = capsys.readouterr()
    return code, json.loads(out) if out else {}, err


def _distributed(out: Path, *extra: str) -> Path:
    assert main(["run", str(SCENARIOS / "formation.toml"), "-o", str(out), "-q", "--no-plots", *extra]) == 0
    return out / "run.mcap"


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("verify-sim") / "run.mcap"
    run_sim(make_scenario("formation", duration=1.0), path)
    return path


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _distributed(tmp_path_factory.mktemp("verify-lockstep"), "--set", "duration=1")


REORDER = 'faults.zenoh=[{action="reorder", robots=[2], delay=0.02, start=1.5, end=1.505}]'


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # One of robot 2's perceptions held back mid-run, so at least one is never acted on (it
    # arrives after a newer one) however fast the machine is; on a busy one more are superseded.
    return _distributed(tmp_path_factory.mktemp("verify-realtime"), "--mode", "realtime", "--set", "duration=3",
                        "--set", REORDER)


def test_a_sim_recording_verifies(sim_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, result, _ = _verify(sim_run, capsys=capsys)
    assert code == 0 and result["ok"]
    steps = Recording(sim_run).scenario.steps + 1
    for r in result["robots"]:
        assert r["source"] == "control"
        assert r["compared"] == r["matched"] == r["perceptions"] == steps
        assert r["mismatched"] == 0 and r["max_df"] == 0 and r["first_mismatch_step"] is None
    assert main(["verify", str(sim_run), "-q"]) == 0
    assert "verified: 1005 commands reproduced" in capsys.readouterr().out


def test_a_changed_gain_fails(sim_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, result, err = _verify(sim_run, *GAIN, capsys=capsys)
    assert code == 1 and not result["ok"] and result["overrides"] == ["gains.k_p=3.0"]
    assert all(r["mismatched"] > 0 and r["max_df"] > 0 for r in result["robots"])
    assert "mismatch: robot 1:" in err and "commands differ, first at step" in err
    code, result, _ = _verify(sim_run, *GAIN, "--robots", "2,4", capsys=capsys)
    assert code == 1 and [r["robot"] for r in result["robots"]] == [2, 4]


def test_changed_controller_code_fails(sim_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    original = program.control_step

    def scaled(cfg, mem, p):  # a "regression": 1 % more force on wheel 1
        out, mem = original(cfg, mem, p)
        values = out.values.copy()  # the output's rows (ControlOutput), not the memory's: mem keeps its own
        values[F1] *= 1.01
        return ControlOutput(out.force, values, out.flags), mem

    monkeypatch.setattr(program, "control_step", scaled)
    result = verify_recording(sim_run)
    assert not result.ok
    assert all(r.mismatched > 0 and r.first_mismatch_step is not None for r in result.robots)
    monkeypatch.undo()
    assert verify_recording(sim_run).ok


def test_bad_input_exits_2(sim_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["verify", str(tmp_path / "nothing.mcap"), "-q"]) == 2
    assert main(["verify", str(sim_run), "-q", "--robots", "9"]) == 2
    assert "--robots 9 is not in the recording" in capsys.readouterr().err
    assert main(["verify", str(sim_run), "-q", "--robots", "one"]) == 2
    assert main(["verify", str(sim_run), "-q", "--set", "gains.k_p=fast"]) == 2
    assert "gains.k_p" in capsys.readouterr().err
    truth_only = tmp_path / "truth.mcap"
    with Recorder(truth_only, Recording(sim_run).scenario):
        pass
    assert main(["verify", str(truth_only), "-q"]) == 2
    assert "no WheelCommand frames and no control telemetry" in capsys.readouterr().err


def _frame(msg, t: float) -> schemas.CanFrame:
    name, signals = describe_frame(msg)
    return schemas.CanFrame(t=t, channel="can0", arbitration_id=msg.arbitration_id, extended=False, remote=False,
                            error=False, dlc=msg.dlc, data=list(msg.data), name=name, signals=signals)


def test_only_the_perceptions_acted_on_are_re_driven(sim_run: Path, tmp_path: Path) -> None:
    """A recording made as a realtime agent behaves: every 7th perception superseded, a stop frame at the end."""
    rec = Recording(sim_run)
    path = tmp_path / "skips.mcap"
    skipped = {n: {k for k in range(1, rec.scenario.steps) if (k + n) % 7 == 0} for n in range(1, 6)}
    lost = (3, 50)  # robot 3 commanded step 50, but its perception is not in the recording
    with Recorder(path, rec.scenario, metadata={"mode": "distributed"}) as out:
        programs = {n: RobotProgram(rec.scenario, n) for n in range(1, 6)}
        alive = dict.fromkeys(programs, 0)
        for r in rec.messages([perception_topic(n) for n in range(1, 6)]):
            m = r.message
            if m.step in skipped[m.id]:
                out.write(r.topic, m, r.log_time_ns)
                continue
            alive[m.id] = (alive[m.id] + 1) % 16
            frame = programs[m.id].step(m).frame(alive[m.id])
            if (m.id, m.step) != lost:
                out.write(r.topic, m, r.log_time_ns)
            out.write("can/can0", _frame(frame, r.log_time_ns / 1e9), r.log_time_ns + 1000)
        for n in programs:
            stop = wheel_frame(n, 0.0, 0.0, rec.scenario.steps, (alive[n] + 1) % 16, enable=False)
            out.write("can/can0", _frame(stop, 99.0), 99_000_000_000 + n)
    result = verify_recording(path)
    by_id = {r.robot: r for r in result.robots}
    for n, r in by_id.items():
        acted = rec.scenario.steps + 1 - len(skipped[n])
        assert r.source == "can" and r.disabled == 1 and r.disabled_steps == [rec.scenario.steps]
        if n == 3:
            assert r.no_perception == 1 and r.no_perception_steps == [50] and not r.ok
            assert r.compared == acted - 1 and r.not_acted == len(skipped[n])
        else:
            assert r.ok and r.compared == r.matched == acted and r.not_acted == len(skipped[n])
    assert "1 commanded steps have no recorded perception (first: step 50)" in by_id[3].problem()


@pytest.mark.distributed
def test_a_lockstep_run_verifies_and_a_changed_gain_fails(lockstep_run: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    code, result, _ = _verify(lockstep_run, capsys=capsys)
    assert code == 0 and result["ok"]
    steps = Recording(lockstep_run).scenario.steps + 1
    for r in result["robots"]:
        assert r["source"] == "can" and r["compared"] == r["matched"] == steps
        assert r["disabled"] >= 1, "the stop frame (Enable=0) is counted, not re-driven"
    code, result, _ = _verify(lockstep_run, *GAIN, capsys=capsys)
    assert code == 1 and all(r["mismatched"] > 0 for r in result["robots"])


@pytest.mark.distributed
def test_a_realtime_run_verifies(realtime_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, result, _ = _verify(realtime_run, capsys=capsys)
    assert code == 0 and result["ok"], result
    rec = Recording(realtime_run)
    enabled: dict[int, list[int]] = {}
    for r in rec.messages(["can/can0"]):
        f = r.message
        if f.name.startswith("WheelCommand_") and f.signals["Enable"] == 1:
            enabled.setdefault(f.arbitration_id - 0x200, []).append(int(f.signals["Step"]))
    status = {r.message.id: r.message for r in rec.messages([f"robot/{n}/status" for n in range(1, 6)])}
    for r in result["robots"]:
        assert r["compared"] == len(enabled[r["robot"]]) > 0.5 * rec.scenario.steps
        superseded = status[r["robot"]].rejected.get("superseded", 0)
        assert r["not_acted"] >= superseded, "every superseded perception was left out"
    held = next(r for r in result["robots"] if r["robot"] == 2)
    assert held["not_acted"] >= 1, "the perception held back arrived after a newer one and was not acted on"
    # Re-driving every perception instead gives different commands once one left out mid-run is fed in.
    naive = 0
    for n, steps in enabled.items():
        prog, want = RobotProgram(rec.scenario, n), set(steps)
        frames = {int(f.signals["Step"]): f for f in (x.message for x in rec.messages(["can/can0"]))
                  if f.arbitration_id == 0x200 + n and f.signals["Enable"] == 1}
        for m in sorted((x.message for x in rec.messages([perception_topic(n)])), key=lambda m: m.step):
            cmd = prog.step(m)
            if m.step in want and list(cmd.frame(int(frames[m.step].signals["Alive"])).data) != frames[m.step].data:
                naive += 1
    assert naive > 0
