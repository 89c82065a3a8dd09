"""From a recording to its report: metrics, ``report.json`` and the terminal table."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from ...bus.recording import Recording
from ...bus.schemas import ChannelLoad, PlantStats
from .metrics import Report, compute_report, formation_errors, lyapunov, rise_summary
from .timeseries import RunSeries, load_series
from ..tables import Table


@dataclass(frozen=True)
class Analysis:
    """A recording's series with the derived curves and the report built from them."""

    series: RunSeries
    errors: np.ndarray     # (T, 2) max and mean |q_ij|
    lyapunov: np.ndarray   # (T,) W_trans
    report: Report


def recorder_can_loads(rec: Recording) -> list[ChannelLoad]:
    """The recorder's view of each CAN channel (metadata ``recorder.can``), empty for older recordings."""
    try:
        return msgspec.convert(json.loads(rec.metadata.get("recorder", {}).get("can") or "[]"), list[ChannelLoad])
    except (ValueError, msgspec.ValidationError):
        return []


def analyse(path: str | Path) -> Analysis:
    """Read a recording (file or run directory) and compute everything from it alone."""
    rec = Recording(path)
    series = load_series(rec)
    errors = formation_errors(series)
    W = lyapunov(series)
    report = compute_report(series, errors=errors, W=W)
    if report.runtime is not None:  # the CAN channels as the recorder saw them, beside the plant's view
        runtime = msgspec.structs.replace(report.runtime, can=[*report.runtime.can, *recorder_can_loads(rec)])
        report = msgspec.structs.replace(report, runtime=runtime)
    return Analysis(series, errors, W, report)


def report_dict(report: Report) -> dict:
    """The report as plain data, keys in declaration order."""
    return msgspec.to_builtins(report)


def write_report(report: Report, path: Path) -> None:
    """Write ``report.json``."""
    path.write_text(json.dumps(report_dict(report), indent=2) + "\n")


def fmt(value: object) -> str:
    """A report value as short text."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def report_table(report: Report) -> Table:
    """The report as a rich table of keys and values (``formation report --keys`` explains them)."""
    table = Table(title=f"report: {report.scenario}")
    table.add_column("key", style="bold")
    table.add_column("value", justify="right")
    for key, value in report_dict(report).items():
        if key in ("runtime", "rejections", "faults_injected", "cpu_ms_per_step"):  # tables and notes of their own
            continue
        style = "red" if key == "outcome" and value in ("local_minimum", "not_settled") else None
        table.add_row(key, fmt(value), style=style)
    return table


def cpu_line(cpu: dict[str, float]) -> str:
    """Each process's CPU per step in one line: where a slow machine's time goes."""
    agents = [v for k, v in cpu.items() if k.startswith("agent/")]
    parts = [f"plant {cpu['plant']:.3g}"]
    if "recorder" in cpu:
        parts.append(f"recorder {cpu['recorder']:.3g}")
    if agents:
        parts.append(f"{len(agents)} agents {sum(agents):.3g} ({min(agents):.3g}-{max(agents):.3g} each)")
    views = f"; the recorder's Foxglove views after the run {cpu['recorder_views']:.3g}" if "recorder_views" in cpu else ""
    return f"CPU per step, ms: {', '.join(parts)}; in all {cpu['total']:.3g}{views}"


def runtime_table(stats: PlantStats, cpu: dict[str, float] | None = None) -> Table:
    """Per-robot timing of a distributed run, each process's CPU per step and the CAN load, as a rich table."""
    table = Table(title=f"runtime: {stats.mode}, {stats.steps} steps in {stats.wall_s:.1f} s, "
                        f"{stats.overruns} overruns")
    for col in ["robot", "commands", "p50 ms", "p99 ms", "max ms", "late", "missed", "timeouts"]:
        table.add_column(col, justify="right")
    for r in stats.robots:
        table.add_row(str(r.id), str(r.commands), fmt(r.latency_p50_ms), fmt(r.latency_p99_ms),
                      fmt(r.latency_max_ms), str(r.late), str(r.missed), str(r.timeouts))
    table.caption = "\n".join([*([cpu_line(cpu)] if cpu else []), *can_lines(stats)])
    return table


def can_lines(stats: PlantStats) -> list[str]:
    """One line per CAN channel: frames, rate and bus load, and only what was lost or refused (all of it is in
    report.json, runtime.can and runtime.rejected)."""
    lines = []
    for channel in dict.fromkeys(ch.channel for ch in stats.can):
        seen = [ch for ch in stats.can if ch.channel == channel]
        top = max(seen, key=lambda ch: ch.frames)  # the plant's view when it has one: it sees every frame
        lost = [f"{ch.receiver} {what} {n}" for ch in seen
                for what, n in (("bus overload", ch.dropped_overload), ("queue full", ch.dropped_queue_full),
                                ("not sent", ch.send_failed), ("malformed", ch.malformed)) if n]
        lines.append(f"CAN {channel} ({re.split(r' on | via | [(]', top.transport)[0]}): {top.frames} frames, "
                     f"{top.frames_per_s:.0f}/s, {top.load_min:.0%}-{top.load_max:.0%} of {top.bitrate // 1000} "
                     f"kbit/s; " + ("dropped: " + ", ".join(lost) if lost else "nothing dropped"))
    rejected = dict(stats.rejected)
    if rejected:
        lines.append(f"motor drivers refused: {', '.join(f'{k} {n}' for k, n in sorted(rejected.items()))}")
    return lines


OVERRUN_NOTE = 0.1  # share of realtime steps overrun beyond which a report says the machine did not keep up


def kept_up(rt: PlantStats) -> str | None:
    """None if a realtime run kept its period, else how it did not: the plant overran, or the agents' commands came late.

    Over OVERRUN_NOTE of the steps either way, the loop ran with steps of delay: what the
    paper's gains are tuned for no longer holds (the realtime tests then do not compare the outcome).
    """
    if rt.mode != "realtime" or not rt.steps:
        return None
    missed = sum(r.missed for r in rt.robots)
    if rt.overruns > OVERRUN_NOTE * rt.steps:
        return f"the plant overran {rt.overruns} of {rt.steps} steps (more than {OVERRUN_NOTE:.0%})"
    if rt.robots and missed > OVERRUN_NOTE * rt.steps * len(rt.robots):
        return (f"{missed} of {rt.steps * len(rt.robots)} commands missed their step "
                f"(more than {OVERRUN_NOTE:.0%})")
    return None


def notes(report: Report) -> list[str]:
    """Sentences a reader must not miss: local minima, unfinished runs, an overloaded CAN bus."""
    out = []
    if report.outcome == "local_minimum":
        err = report.formation_error_final
        out.append("ended at rest with the goal not reached: a local minimum of the potential"
                   + (f" (largest |q_ij| {err:.3g} m)" if err is not None else ""))
    elif report.outcome == "not_settled":
        out.append("still moving at the end with the goal not reached: a longer duration may be needed")
    elif report.outcome == "reached_not_formed":
        out.append("the leader reached the target but the formation is not within the threshold")
    if report.lyapunov_rises:
        out.append(f"W_trans {rise_summary(report.lyapunov_rises, report.lyapunov_max_rise)}: wheel saturation, "
                   "the 0.001 N force quantization or a pair coming into sensing range can raise it (docs/lyapunov.md)")
    if report.faults_injected:  # the cause, right before its effects
        out.append("faults injected (scenario [faults]): "
                   + ", ".join(f"{k} {n}" for k, n in report.faults_injected.items()))
    rejected = {who: kinds for who, kinds in (report.rejections or {}).items()
                if sum(n for k, n in kinds.items() if k != "superseded")}
    if rejected:
        out.append("rejected input: " + "; ".join(
            f"{who} " + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())) for who, kinds in rejected.items()))
    rt = report.runtime
    if rt is not None and (why := kept_up(rt)) is not None:
        out.append(f"realtime: {why}: this machine did not keep the {report.duration / max(rt.steps, 1) * 1e3:.3g} ms "
                   "period, so the loop ran steps behind and the outcome may differ from formation sim's")
    for ch in report.runtime.can if report.runtime is not None else []:
        # Lockstep runs as fast as its bus carries (plant.runtime): its wall-clock rate says nothing of the fleet's.
        if rt.mode == "realtime" and (note := ch.overload()) is not None:
            out.append(note)
        if (note := ch.losses()) is not None:
            out.append(note)
    return out
