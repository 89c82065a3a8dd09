"""A run as arrays over time, read from its recording alone (truth and control channels)."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ...bus import schemas
from ...bus.recording import STATS_TOPIC, TRUTH_TOPIC, Recording, RecordingError
from ...bus.scenario import Scenario


@dataclass(frozen=True)
class RunSeries:
    """Ground truth of a run, shape (T, N) per quantity, plus contacts and control flags."""

    scenario: Scenario
    step: np.ndarray          # (T,) step index
    t: np.ndarray             # (T,) seconds
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    f1: np.ndarray            # applied wheel forces
    f2: np.ndarray
    contacts: list[list[schemas.Contact]]
    saturated: np.ndarray | None   # (T, N) bool, from control telemetry where recorded
    plant_stats: schemas.PlantStats | None = None  # distributed runs only
    rejections: dict[str, dict[str, int]] | None = None  # distributed runs: rejected input per process and kind
    faults_injected: dict[str, int] | None = None  # distributed runs: messages/frames hit per injected fault kind
    cpu_ms_per_step: dict[str, float] | None = None  # distributed runs: each process's CPU per plant step

    @property
    def positions(self) -> np.ndarray:
        """(T, N, 2) robot positions."""
        return np.stack([self.x, self.y], axis=-1)


def load_series(rec: Recording) -> RunSeries:
    """Collect the truth channel, the saturation flags of the control channels, the plant's stats,
    the agents' last status and the injected faults, in one pass over the file (each pass decodes
    every chunk: a 90 s run holds 300,000 records)."""
    n = rec.scenario.n
    control_topics = {t for t in rec.topics if t.startswith("robot/") and t.endswith("/control")}
    status_topics = {t for t in rec.topics if t.startswith("robot/") and t.endswith("/status")}
    fault_topics = {t for t in rec.topics if t.startswith("faults/")}
    wanted = [TRUTH_TOPIC, *sorted(control_topics | status_topics | fault_topics)]
    if STATS_TOPIC in rec.topics:
        wanted.append(STATS_TOPIC)
    rows: list[schemas.WorldState] = []
    controls: list[schemas.Control] = []
    statuses: list[schemas.AgentStatus] = []
    faults: list[schemas.FaultEvent] = []
    stats = None
    for r in rec.messages(wanted):
        m = r.message
        if r.topic == TRUTH_TOPIC:
            assert isinstance(m, schemas.WorldState)
            rows.append(m)
        elif r.topic in control_topics:
            assert isinstance(m, schemas.Control)
            controls.append(m)
        elif r.topic in status_topics:
            assert isinstance(m, schemas.AgentStatus)
            statuses.append(m)
        elif r.topic in fault_topics:
            assert isinstance(m, schemas.FaultEvent)
            faults.append(m)
        elif r.topic == STATS_TOPIC:
            stats = m
    if not rows:
        raise RecordingError(f"{rec.path}: no {TRUTH_TOPIC} messages")
    bad = [m.step for m in rows if len(m.x) != n]
    if bad:
        raise RecordingError(f"{rec.path}: {TRUTH_TOPIC} at step {bad[0]} has {len(rows[0].x)} robots, scenario has {n}")
    rows = sorted({m.step: m for m in rows}.values(), key=lambda m: m.step)  # a step received twice counts once
    step = np.array([m.step for m in rows])
    index = {s: i for i, s in enumerate(step.tolist())}

    def col(name: str) -> np.ndarray:
        return np.array([getattr(m, name) for m in rows], dtype=float)

    saturated = None
    if control_topics:
        saturated = np.zeros((len(rows), n), dtype=bool)
        for m in controls:
            i = index.get(m.step)
            if i is not None and 1 <= m.id <= n:
                saturated[i, m.id - 1] = m.saturated
    return RunSeries(
        scenario=rec.scenario, step=step, t=col("t"), x=col("x"), y=col("y"), theta=col("theta"),
        v=col("v"), omega=col("omega"), f1=col("f1"), f2=col("f2"),
        contacts=[m.contacts for m in rows], saturated=saturated, plant_stats=stats,
        rejections=_rejections(rec, stats, status_topics, statuses),
        faults_injected=_faults_injected(stats, fault_topics, faults),
        cpu_ms_per_step=_cpu_per_step(rec, stats, statuses),
    )


def _cpu_per_step(rec: Recording, stats: schemas.PlantStats | None,
                  statuses: list[schemas.AgentStatus]) -> dict[str, float] | None:
    """Each process's CPU per plant step (ms), from what each measured of itself: plant stats, agents' last status,
    the recorder's metadata."""
    if stats is None or stats.cpu_s is None or not stats.steps:
        return None
    cpu = {"plant": stats.cpu_s}
    meta = rec.metadata.get("recorder", {})
    for key, name in (("cpu_s", "recorder"), ("views_cpu_s", "recorder_views")):
        try:
            cpu[name] = float(meta[key])
        except (KeyError, ValueError):  # not measured (an older recorder, or it missed the run's start)
            pass
    agents = {}
    for m in statuses:  # in log-time order: the last one of each agent counts
        if m.cpu_s is not None:
            agents[f"agent/{m.id}"] = m.cpu_s
    cpu.update(sorted(agents.items()))
    out = {k: round(v / stats.steps * 1e3, 4) for k, v in cpu.items()}
    out["total"] = round(sum(v for k, v in out.items() if k != "recorder_views"), 4)
    return out


def _faults_injected(stats: schemas.PlantStats | None, topics: set[str],
                     events: list[schemas.FaultEvent]) -> dict[str, int] | None:
    """Messages or frames hit per kind of injected fault (scenario [faults]), from the recorded FaultEvents."""
    if stats is None and not topics:
        return None
    counts: dict[str, int] = {}
    for e in events:
        counts[e.kind] = counts.get(e.kind, 0) + e.count
    return dict(sorted(counts.items()))


def _rejections(rec: Recording, stats: schemas.PlantStats | None, status_topics: set[str],
                statuses: list[schemas.AgentStatus]) -> dict[str, dict[str, int]] | None:
    """Rejected input per process and kind: each agent's last status, the motor drivers, the recorder."""
    if stats is None and not status_topics:
        return None
    out: dict[str, dict[str, int]] = {}
    for m in statuses:  # in log-time order: the last one of each agent counts
        out[f"agent/{m.id}"] = dict(m.rejected)
    if stats is not None:
        out["plant/drivers"] = dict(stats.rejected)
    recorder = rec.metadata.get("recorder", {}).get("invalid")
    if recorder:
        out["recorder"] = {str(k): int(v) for k, v in json.loads(recorder).items()}
    return {k: v for k, v in sorted(out.items())}
