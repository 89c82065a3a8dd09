"""A run as arrays over time, read from its recording alone (truth and control channels)."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..bus import schemas
from ..bus.recording import STATS_TOPIC, TRUTH_TOPIC, Recording, RecordingError
from ..bus.scenario import Scenario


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

    @property
    def positions(self) -> np.ndarray:
        """(T, N, 2) robot positions."""
        return np.stack([self.x, self.y], axis=-1)


def load_series(rec: Recording) -> RunSeries:
    """Collect the truth channel (and the saturation flags of the control channels)."""
    rows: list[schemas.WorldState] = []
    for r in rec.messages([TRUTH_TOPIC]):
        assert isinstance(r.message, schemas.WorldState)
        rows.append(r.message)
    if not rows:
        raise RecordingError(f"{rec.path}: no {TRUTH_TOPIC} messages")
    n = rec.scenario.n
    bad = [m.step for m in rows if len(m.x) != n]
    if bad:
        raise RecordingError(f"{rec.path}: {TRUTH_TOPIC} at step {bad[0]} has {len(rows[0].x)} robots, scenario has {n}")
    rows = sorted({m.step: m for m in rows}.values(), key=lambda m: m.step)  # a step received twice counts once
    step = np.array([m.step for m in rows])
    index = {s: i for i, s in enumerate(step.tolist())}

    def col(name: str) -> np.ndarray:
        return np.array([getattr(m, name) for m in rows], dtype=float)

    saturated = None
    control_topics = [t for t in rec.topics if t.startswith("robot/") and t.endswith("/control")]
    if control_topics:
        saturated = np.zeros((len(rows), n), dtype=bool)
        for r in rec.messages(control_topics):
            m = r.message
            assert isinstance(m, schemas.Control)
            i = index.get(m.step)
            if i is not None and 1 <= m.id <= n:
                saturated[i, m.id - 1] = m.saturated
    stats = None
    if STATS_TOPIC in rec.topics:
        for r in rec.messages([STATS_TOPIC]):
            stats = r.message
    rejections = _rejections(rec, stats)
    faults = _faults_injected(rec, stats)
    return RunSeries(
        scenario=rec.scenario, step=step, t=col("t"), x=col("x"), y=col("y"), theta=col("theta"),
        v=col("v"), omega=col("omega"), f1=col("f1"), f2=col("f2"),
        contacts=[m.contacts for m in rows], saturated=saturated, plant_stats=stats, rejections=rejections,
        faults_injected=faults,
    )


def _faults_injected(rec: Recording, stats: schemas.PlantStats | None) -> dict[str, int] | None:
    """Messages or frames hit per kind of injected fault (scenario [faults]), from the recorded FaultEvents."""
    topics = [t for t in rec.topics if t.startswith("faults/")]
    if stats is None and not topics:
        return None
    counts: dict[str, int] = {}
    for r in rec.messages(topics) if topics else ():
        assert isinstance(r.message, schemas.FaultEvent)
        counts[r.message.kind] = counts.get(r.message.kind, 0) + r.message.count
    return dict(sorted(counts.items()))


def _rejections(rec: Recording, stats: schemas.PlantStats | None) -> dict[str, dict[str, int]] | None:
    """Rejected input per process and kind: each agent's last status, the motor drivers, the recorder."""
    status_topics = [t for t in rec.topics if t.startswith("robot/") and t.endswith("/status")]
    if stats is None and not status_topics:
        return None
    out: dict[str, dict[str, int]] = {}
    for r in rec.messages(status_topics) if status_topics else ():  # an empty list would mean every topic
        assert isinstance(r.message, schemas.AgentStatus)
        out[f"agent/{r.message.id}"] = dict(r.message.rejected)
    if stats is not None:
        out["plant/drivers"] = dict(stats.rejected)
    recorder = rec.metadata.get("recorder", {}).get("invalid")
    if recorder:
        out["recorder"] = {str(k): int(v) for k, v in json.loads(recorder).items()}
    return {k: v for k, v in sorted(out.items())}
