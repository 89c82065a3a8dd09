"""``formation verify``: re-drive today's agent code with a recording's perceptions, compare the commands.

A regression check for controller changes. Per robot, the perceptions the agent acted on
are re-driven, in order, through ``agent.program.RobotProgram`` (the agent's own code
path) and each produced command is compared with the recorded one:

- Distributed recordings: the WheelCommand frames (``can/<channel>``, id 0x200 + n) with
  Enable=1 tell which steps the agent commanded. In realtime mode an agent skips
  superseded perceptions, and its controller memory only sees those it acted on, so
  exactly those are re-driven. F1/F2 are compared in raw counts (exact), with Step and
  Enable. Enable=0 frames (safe stop, stop) are counted and listed, not re-driven.
- ``formation sim`` recordings (no CAN frames): the control telemetry
  ``robot/<n>/control`` gives the steps and forces; these are compared after the
  quantization the frame would apply (``quantize_force``).

A commanded step whose perception is not in the recording cannot be re-driven (the
memory after it is unknown): it is reported and the robot fails the check.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from rich import box

from ...agent.program import RobotProgram
from ...bus import can_frames, schemas
from ...bus.can_frames import FrameError, database, node_of, quantize_force
from ...bus.recording import SCENARIO_ATTACHMENT, Recording, RecordingError, control_topic, perception_topic
from ...bus.scenario import Scenario, apply_override, parse_scenario
from .report import fmt
from ..tables import Table

ProgressFn = Callable[[int, int], None]
MAX_LISTED = 20    # mismatch details and step lists kept per robot
_SOURCES = {"can": "WheelCommand frames (raw counts)", "control": "control telemetry (quantized as on the wire)",
            "none": "none"}


@dataclass(frozen=True, slots=True)
class Expected:
    """One recorded command to reproduce: full step, raw forces, and the frame's Step, Enable and Alive."""

    step: int
    f1: int                 # raw counts (0.001 N)
    f2: int
    frame_step: int         # Step signal as sent (mod 65536); = step for telemetry
    enable: int
    alive: int | None       # None: from telemetry, no frame


@dataclass
class RobotVerify:
    """The outcome of re-driving one robot."""

    robot: int
    source: str                                  # "can" (WheelCommand frames), "control" (telemetry) or "none"
    perceptions: int = 0                         # recorded perceptions of this robot
    compared: int = 0
    matched: int = 0
    mismatched: int = 0
    first_mismatch_step: int | None = None
    max_df: float = 0.0                          # largest |recorded - produced| wheel force, N
    disabled: int = 0                            # Enable=0 frames, not re-driven
    disabled_steps: list[int] = field(default_factory=list)
    no_perception: int = 0                       # commanded steps without a recorded perception
    no_perception_steps: list[int] = field(default_factory=list)
    mismatches: list[dict] = field(default_factory=list)

    @property
    def not_acted(self) -> int:
        """Recorded perceptions the agent did not command (superseded, rejected, or after the end)."""
        return max(self.perceptions - self.compared, 0)

    @property
    def ok(self) -> bool:
        """Every commanded step re-driven and reproduced."""
        return self.compared > 0 and self.mismatched == 0 and self.no_perception == 0

    def problem(self) -> str | None:
        """What failed, in one sentence, or None."""
        if self.source == "none":
            return f"robot {self.robot}: no WheelCommand frames and no control telemetry recorded"
        parts = []
        if self.mismatched:
            parts.append(f"{self.mismatched} of {self.compared} commands differ, first at step "
                         f"{self.first_mismatch_step}, largest |dF| {self.max_df:.4g} N")
        if self.no_perception:
            parts.append(f"{self.no_perception} commanded steps have no recorded perception "
                         f"(first: step {self.no_perception_steps[0]})")
        if not parts and self.compared == 0:
            parts.append("nothing to compare")
        return f"robot {self.robot}: " + "; ".join(parts) if parts else None

    def as_dict(self) -> dict:
        """Plain data for ``--json``."""
        return {**asdict(self), "not_acted": self.not_acted, "ok": self.ok}


@dataclass
class VerifyResult:
    """Every robot's outcome for one recording."""

    path: str
    scenario: str
    overrides: list[str]
    robots: list[RobotVerify]

    @property
    def ok(self) -> bool:
        """All robots reproduced."""
        return all(r.ok for r in self.robots)

    def as_dict(self) -> dict:
        """Plain data for ``--json``."""
        return {"path": self.path, "scenario": self.scenario, "overrides": self.overrides, "ok": self.ok,
                "robots": [r.as_dict() for r in self.robots]}


def override_scenario(sc: Scenario, overrides: Sequence[str], source: str) -> Scenario:
    """The scenario with ``--set`` overrides applied, validated as when reading a file."""
    if not overrides:
        return sc
    data = sc.to_dict()
    for assignment in overrides:
        apply_override(data, assignment)
    return parse_scenario(data, source)


def _raw(arbitration_id: int, data: bytes) -> dict[str, int]:
    """A frame's raw (unscaled) signal values through the DBC."""
    return database().decode_message(arbitration_id, bytes(data), decode_choices=False, scaling=False)


def _counts(f: float) -> int:
    """Raw F1/F2 counts the wheel-command frame carries for a force in N."""
    return int(np.rint(float(quantize_force(f)) / can_frames.FORCE_SCALE))


def _unwrap(step16: int, last: int) -> int:
    """The full step of a 16-bit Step signal, the first one after ``last``."""
    full = last - last % 65536 + step16
    return full + 65536 if full <= last else full


def _recorded_commands(rec: Recording, ids: set[int]) -> tuple[dict[int, list[Expected]], dict[int, list[int]]]:
    """Per robot, the enabled WheelCommand frames in recorded order, and the Step of every Enable=0 frame."""
    enabled: dict[int, list[Expected]] = {}
    disabled: dict[int, list[int]] = {}
    last: dict[int, int] = {}
    topics = [t for t in rec.topics if t.startswith("can/")]
    for r in rec.messages(topics) if topics else ():
        f = r.message
        if not isinstance(f, schemas.CanFrame) or f.extended or f.remote or f.error:
            continue
        try:
            kind, node = node_of(f.arbitration_id)
        except FrameError:
            continue
        if kind != "command" or node not in ids:
            continue
        raw = _raw(f.arbitration_id, bytes(f.data))
        if not raw["Enable"]:
            disabled.setdefault(node, []).append(int(raw["Step"]))
            continue
        step = _unwrap(int(raw["Step"]), last.get(node, -1))
        last[node] = step
        enabled.setdefault(node, []).append(Expected(step, int(raw["F1"]), int(raw["F2"]), int(raw["Step"]),
                                                     1, int(raw["Alive"])))
    return enabled, disabled


def _recorded_telemetry(rec: Recording, ids: set[int]) -> dict[int, list[Expected]]:
    """Per robot, the control telemetry as the commands the frames would have carried, by step."""
    out: dict[int, list[Expected]] = {}
    topics = [control_topic(n) for n in sorted(ids) if control_topic(n) in rec.topics]
    for r in rec.messages(topics) if topics else ():
        m = r.message
        if isinstance(m, schemas.Control) and m.id in ids:
            out.setdefault(m.id, []).append(Expected(m.step, _counts(m.f1), _counts(m.f2), m.step, 1, None))
    for rows in out.values():
        rows.sort(key=lambda e: e.step)
    return out


def _compare(res: RobotVerify, program: RobotProgram, want: Expected, msg: schemas.Perception) -> None:
    """Re-drive one perception and compare the produced command with the recorded one."""
    cmd = program.step(msg)
    if want.alive is None:
        got = {"F1": _counts(cmd.f1), "F2": _counts(cmd.f2), "Step": msg.step, "Enable": 1}
    else:
        frame = cmd.frame(want.alive)
        got = {k: int(v) for k, v in _raw(frame.arbitration_id, bytes(frame.data)).items()}
    expected = {"F1": want.f1, "F2": want.f2, "Step": want.frame_step, "Enable": want.enable}
    res.compared += 1
    df = round(max(abs(got["F1"] - want.f1), abs(got["F2"] - want.f2)) * can_frames.FORCE_SCALE, 9)
    res.max_df = max(res.max_df, df)
    if all(got[k] == v for k, v in expected.items()):
        res.matched += 1
        return
    res.mismatched += 1
    if res.first_mismatch_step is None:
        res.first_mismatch_step = want.step
    if len(res.mismatches) < MAX_LISTED:
        res.mismatches.append({"step": want.step, "recorded": expected, "produced": {k: got[k] for k in expected},
                               "df": df})


def verify_recording(path: str | Path, overrides: Sequence[str] = (), robots: Sequence[int] | None = None,
                     progress: ProgressFn | None = None) -> VerifyResult:
    """Re-drive every selected robot of a recording through today's agent program and compare."""
    rec = Recording(path)
    held = rec.recorded_robots()
    if held is None and not any(t.startswith("can/") for t in rec.topics):
        raise RecordingError(f"{rec.path}: no WheelCommand frames and no control telemetry to compare with")
    if held != rec.scenario.n:  # before anything is built per robot (a scenario.json may claim millions)
        holds = str(held) if held is not None else "none (no plant/truth, no robot/<n>/ topics)"
        raise RecordingError(f"{rec.path}: the {SCENARIO_ATTACHMENT} attachment says {rec.scenario.n} robots, the "
                             f"recorded data holds {holds}: not the scenario this run was recorded with")
    sc = override_scenario(rec.scenario, overrides, f"{rec.path}:{SCENARIO_ATTACHMENT} with --set")
    if sc.n != rec.scenario.n:
        raise RecordingError(f"{rec.path}: --set changes the number of robots ({rec.scenario.n} -> {sc.n}); "
                             "verify re-drives the recorded robots")
    ids = sorted(set(robots)) if robots else list(range(1, sc.n + 1))
    unknown = [n for n in ids if not 1 <= n <= sc.n]
    if unknown:
        raise RecordingError(f"{rec.path}: --robots {unknown[0]} is not in the recording (robots 1..{sc.n})")
    enabled, disabled = _recorded_commands(rec, set(ids))
    telemetry = _recorded_telemetry(rec, set(ids) - set(enabled)) if len(enabled) < len(ids) else {}
    if not enabled and not telemetry:
        raise RecordingError(f"{rec.path}: no WheelCommand frames and no control telemetry to compare with")
    perceptions: dict[int, dict[int, schemas.Perception]] = {n: {} for n in ids}
    topics = [perception_topic(n) for n in ids if perception_topic(n) in rec.topics]
    for r in rec.messages(topics) if topics else ():
        m = r.message
        if isinstance(m, schemas.Perception) and m.id in perceptions:
            perceptions[m.id][m.step] = m

    results = []
    total = sum(len(enabled.get(n, telemetry.get(n, []))) for n in ids)
    done = 0
    for n in ids:
        expected = enabled.get(n) or telemetry.get(n) or []
        source = "can" if n in enabled else "control" if n in telemetry else "none"
        res = RobotVerify(robot=n, source=source, perceptions=len(perceptions[n]))
        res.disabled_steps = disabled.get(n, [])[:MAX_LISTED]
        res.disabled = len(disabled.get(n, []))
        program = RobotProgram(sc, n)
        for want in expected:
            msg = perceptions[n].get(want.step)
            if msg is None:
                res.no_perception += 1
                if len(res.no_perception_steps) < MAX_LISTED:
                    res.no_perception_steps.append(want.step)
            else:
                _compare(res, program, want, msg)
            done += 1
            if progress is not None and (done % 250 == 0 or done == total):
                progress(done, total)
        results.append(res)
    return VerifyResult(str(rec.path), sc.name, list(overrides), results)


def verify_table(result: VerifyResult) -> Table:
    """Per-robot comparison as a rich table."""
    title = f"verify: {result.scenario}" + (f" with {' '.join(result.overrides)}" if result.overrides else "")
    table = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True)
    for col in ["robot", "compared", "matched", "mis-\nmatched", "first\nmismatch", "max\n|dF| N", "not\nacted",
                "Enable\n=0", "no\npercept."]:
        table.add_column(col, justify="right")
    for r in result.robots:
        table.add_row(str(r.robot), str(r.compared), str(r.matched), str(r.mismatched), fmt(r.first_mismatch_step),
                      fmt(r.max_df), str(r.not_acted), str(r.disabled), str(r.no_perception),
                      style=None if r.ok else "red")
    sources = {r.source for r in result.robots}
    recorded = ", ".join(f"{_SOURCES[s]}" + ("" if len(sources) == 1 else
                                             f" (robots {','.join(str(r.robot) for r in result.robots if r.source == s)})")
                         for s in sorted(sources))
    table.caption = (f"recorded commands: {recorded}. not acted: recorded perceptions without an enabled command "
                     "(superseded in realtime, or after the last one); Enable=0: safe-stop/stop frames, not re-driven")
    return table
