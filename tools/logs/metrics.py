"""Metrics of a run, computed from its recording alone, and the ``report.json`` they fill.

The report is declared once as :class:`Report`: its field descriptions are the
documentation of ``report.json`` (``formation report --keys`` prints them, the table in
docs/recording.md is checked against them) and its JSON Schema comes from the same declaration.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
import numpy as np

from ...bus.schemas import PlantStats
from ...plant import energy
from ...plant.energy import linked_pairs
from ...plant.sensing import DENSE_LIMIT
from .timeseries import RunSeries

# W_trans has risen where it exceeds the lowest value it had reached before (its running
# minimum) by more than this share of that minimum. Measured (docs/lyapunov.md): the 5 ms
# zero-order hold alone rises by below 1e-9 of it, the 0.001 N force quantization ripples
# by up to 0.5 % while a group settles and climbs 2.1-2.3x late in V-B and V-C. A running
# minimum catches a rise however slow; a per-step threshold misses one made of small steps.
LYAPUNOV_RISE_TOLERANCE = 0.01
# The running minimum is floored at this share of W_trans's initial value (round-off level),
# so that a W_trans that has fallen to round-off does not turn round-off into large ratios.
LYAPUNOV_FLOOR = 1e-9


def _f(description: str) -> object:
    return msgspec.Meta(description=description)


Outcome = Literal["formed", "reached", "reached_not_formed", "local_minimum", "not_settled"]


class Report(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Metrics of one run. Quantities that do not apply (no target, no obstacle) are null."""

    scenario: Annotated[str, _f("scenario name")]
    robots: Annotated[int, _f("number of robots")]
    duration: Annotated[float, _f("simulated time covered by the recording, s")]
    steps: Annotated[int, _f("number of recorded plant steps")]
    outcome: Annotated[Outcome, _f(
        "formed / reached (target reached, formation held) / reached_not_formed / "
        "local_minimum (ended at rest, goal not met) / not_settled (still moving, goal not met)")]
    local_minimum: Annotated[bool, _f("ended at rest with the formation (or target) not reached")]
    ended_at_rest: Annotated[bool, _f("all |v| < rest_speed and |omega| < rest_turn_rate over the last rest_window")]
    formation_threshold: Annotated[float, _f("max |q_ij| below which the formation counts as formed, m")]
    formation_error_final: Annotated[float | None, _f("max |q_ij| over linked pairs at the end, m")]
    formation_error_max: Annotated[float | None, _f("largest max |q_ij| over the run, m")]
    formation_error_mean: Annotated[float | None, _f("mean |q_ij| over linked pairs and time, m")]
    time_first_formed: Annotated[float | None, _f("first time max |q_ij| < threshold, s")]
    time_to_form: Annotated[float | None, _f("first time after which max |q_ij| stays < threshold, s")]
    formation_error_max_after_formed: Annotated[float | None, _f(
        "largest max |q_ij| after time_first_formed (e.g. while travelling), m")]
    min_robot_distance: Annotated[float | None, _f("smallest centre-to-centre distance of any two robots, m")]
    min_obstacle_clearance: Annotated[float | None, _f("smallest robot-surface to obstacle-surface gap, m")]
    contacts: Annotated[int, _f("number of contact onsets (robot-robot and robot-obstacle overlaps)")]
    contact_steps: Annotated[int, _f("number of (pair, step) samples in overlap")]
    leader_target_distance_final: Annotated[float | None, _f("leader's distance to the target at the end, m")]
    time_to_reach: Annotated[float | None, _f("first time the leader is within the target tolerance, s")]
    lyapunov_initial: Annotated[float, _f("W_trans at the start, J")]
    lyapunov_final: Annotated[float, _f("W_trans at the end, J")]
    lyapunov_rises: Annotated[int, _f(
        f"climbs of W_trans more than {LYAPUNOV_RISE_TOLERANCE:.0%} above the lowest value it had reached "
        "before (its running minimum), each counted once until W_trans reaches a new low; 0: it never rose")]
    lyapunov_max_rise: Annotated[float, _f(
        "largest ratio of W_trans to the lowest value it had reached before (1: it never rose)")]
    saturated_fraction: Annotated[float | None, _f("share of robot-steps whose wheel command hit the force limit")]
    runtime: Annotated[PlantStats | None, _f(
        "distributed runs: the plant's statistics (per-robot latency p50/p99/max, late, missed, timeouts; "
        "motor-driver rejections; CAN frames and bus load); null for formation sim")] = None
    rejections: Annotated[dict[str, dict[str, int]] | None, _f(
        "distributed runs: input rejected per process (agent/<id>: perceptions, plant/drivers: CAN frames, "
        "recorder: messages) and kind (undecodable, invalid, version, old_step, superseded, checksum, dlc, ...); "
        "null for formation sim")] = None
    faults_injected: Annotated[dict[str, int] | None, _f(
        "distributed runs: faults injected on purpose (scenario [faults]) per kind (zenoh.drop, zenoh.delay, "
        "can.corrupt, can.flood, ...), in messages or frames, from the recorded FaultEvents; null for formation sim"
        )] = None
    cpu_ms_per_step: Annotated[dict[str, float] | None, _f(
        "distributed runs: CPU per plant step, ms, by process (plant with its Zenoh router, recorder, agent/<id>; "
        "all threads, as each process measured itself over the run) and in all (total); the recorder's derived "
        "channels (decoded CAN frames, Foxglove views), made after the run, are recorder_views; null for "
        "formation sim")] = None


def report_keys() -> dict[str, str]:
    """Each report key with its description, in declaration order."""
    props = msgspec.json.schema(Report)["$defs"]["Report"]["properties"]
    return {k: v.get("description", "") for k, v in props.items()}


def formation_errors(s: RunSeries) -> np.ndarray:
    """(T, 2): max and mean |q_ij| over linked pairs at every step (NaN without pairs)."""
    i, j = linked_pairs(s.scenario)
    if len(i) == 0:
        return np.full((len(s.t), 2), np.nan)
    q = energy.link_errors(s.positions, i, j, s.scenario.pair_terms(i, j)[0])
    return np.stack([q.max(axis=1), q.mean(axis=1)], axis=1)


def lyapunov(s: RunSeries) -> np.ndarray:
    """W_trans(t) of a run: potentials of the pairs in range, target and visible obstacles, plus kinetic energy."""
    return energy.lyapunov(s.scenario, s.positions, s.v)


def lyapunov_rises(W: np.ndarray) -> tuple[int, float]:
    """The climbs of W_trans above its running minimum and the largest ratio to it: a Lyapunov function never climbs."""
    low = np.minimum.accumulate(W)
    ratio = 1.0 + (W - low) / np.maximum(low, max(LYAPUNOV_FLOOR * float(W[0]), np.finfo(float).tiny))
    episode = np.cumsum(W <= low)  # a new low ends a climb
    return len(np.unique(episode[ratio > 1.0 + LYAPUNOV_RISE_TOLERANCE])), float(ratio.max())


def rise_summary(rises: int, max_rise: float) -> str:
    """How W_trans climbed, in words, for the report's notes and the Lyapunov figure."""
    return (f"climbed {rises} time{'s' if rises != 1 else ''} above the lowest value it had reached, "
            f"at most to {max_rise:.3g}x it")


def _first(mask: np.ndarray, t: np.ndarray) -> float | None:
    idx = np.flatnonzero(mask)
    return float(t[idx[0]]) if len(idx) else None


def _stays_from(mask: np.ndarray, t: np.ndarray) -> float | None:
    """First time after which ``mask`` holds to the end."""
    if not len(mask) or not mask[-1]:
        return None
    bad = np.flatnonzero(~mask)
    return float(t[bad[-1] + 1]) if len(bad) else float(t[0])


def _count_contacts(s: RunSeries) -> tuple[int, int]:
    onsets, samples, before = 0, 0, set()
    for hits in s.contacts:
        now = {(c.kind, c.a, c.b) for c in hits}
        onsets += len(now - before)
        samples += len(now)
        before = now
    return onsets, samples


def _none(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def compute_report(s: RunSeries, *, errors: np.ndarray | None = None, W: np.ndarray | None = None) -> Report:
    """All metrics of a run (``errors`` and ``W`` may be passed in when already computed)."""
    sc = s.scenario
    t, m = s.t, sc.metrics
    thr = m.formation_threshold
    errors = formation_errors(s) if errors is None else errors
    W = lyapunov(s) if W is None else W
    has_pairs = bool(np.isfinite(errors[:, 0]).all()) and len(errors) > 0
    formed = errors[:, 0] < thr if has_pairs else np.zeros(len(t), dtype=bool)
    t_first = _first(formed, t) if has_pairs else None
    after = errors[t >= t_first, 0] if t_first is not None else np.zeros(0)

    pos = s.positions
    n = sc.n
    if n > DENSE_LIMIT:  # nearest neighbour per step through a k-d tree, not all pairs
        from scipy.spatial import cKDTree

        min_dist = float(min(cKDTree(p).query(p, k=2)[0][:, 1].min() for p in pos))
    elif n >= 2:
        i, j = np.triu_indices(n, 1)
        min_dist = float(np.hypot(*(pos[:, j] - pos[:, i]).transpose(2, 0, 1)).min())
    else:
        min_dist = None
    clearance = None
    if sc.obstacles:
        centers = np.array([o.center for o in sc.obstacles], dtype=float)
        radii = np.array([o.radius for o in sc.obstacles], dtype=float)
        gap = np.hypot(*(pos[:, :, None, :] - centers[None, None]).transpose(3, 0, 1, 2))
        clearance = float((gap - radii - sc.robot_param("radius")[None, :, None]).min())

    lead_final = t_reach = None
    reached = True
    if sc.target is not None and sc.leader_index is not None:
        dist = np.hypot(*(pos[:, sc.leader_index] - np.asarray(sc.target.position)).T)
        lead_final = float(dist[-1])
        t_reach = _first(dist <= sc.target.tolerance, t)
        reached = lead_final <= sc.target.tolerance

    window = t >= t[-1] - m.rest_window
    at_rest = bool((np.abs(s.v[window]) < m.rest_speed).all() and (np.abs(s.omega[window]) < m.rest_turn_rate).all())
    formed_final = bool(formed[-1]) if has_pairs else True
    if sc.target is not None:
        goal = reached and formed_final
        outcome = "reached" if goal else ("reached_not_formed" if reached and at_rest else None)
    else:
        goal = formed_final
        outcome = "formed" if goal else None
    if outcome is None:
        outcome = "local_minimum" if at_rest else "not_settled"
    contacts, contact_steps = _count_contacts(s)
    rises, max_rise = lyapunov_rises(W)
    return Report(
        scenario=sc.name, robots=n, duration=float(t[-1] - t[0]), steps=len(t), outcome=outcome,
        local_minimum=at_rest and not goal, ended_at_rest=at_rest, formation_threshold=thr,
        formation_error_final=_none(errors[-1, 0]) if has_pairs else None,
        formation_error_max=_none(errors[:, 0].max()) if has_pairs else None,
        formation_error_mean=_none(errors[:, 1].mean()) if has_pairs else None,
        time_first_formed=t_first, time_to_form=_stays_from(formed, t) if has_pairs else None,
        formation_error_max_after_formed=_none(after.max()) if len(after) else None,
        min_robot_distance=min_dist, min_obstacle_clearance=clearance,
        contacts=contacts, contact_steps=contact_steps,
        leader_target_distance_final=lead_final, time_to_reach=t_reach,
        lyapunov_initial=float(W[0]), lyapunov_final=float(W[-1]), lyapunov_rises=rises,
        lyapunov_max_rise=max_rise,
        saturated_fraction=float(s.saturated.mean()) if s.saturated is not None else None,
        runtime=s.plant_stats, rejections=s.rejections, faults_injected=s.faults_injected,
        cpu_ms_per_step=s.cpu_ms_per_step,
    )
