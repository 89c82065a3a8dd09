"""``formation info``: what a recording holds, per channel and for the run, like ``ros2 bag info``.

One pass over the file with the mcap reader, payloads not decoded (only the first and last
``plant/truth`` message, for their steps). Sequence gaps: a message's MCAP sequence is its
publisher's number (bus.publisher) where it has one, else the recorder's count of the topic
(0, 1, 2, ...). A channel's missing count is ``last - first sequence + 1 - messages``: lost
between its first and last recorded message. ``first_sequence`` > 0 says that many were sent
before the recorder heard the publisher (a recorder started mid-run; an agent's first
status, published while it boots), kept apart because that is not a loss on the way.
Drops after the last message recorded cannot be seen. A channel whose messages all carry
sequence 0 (another writer) has ``missing`` None. Rates are ``(messages - 1) / duration``.
"""

from __future__ import annotations

import json
import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from rich.console import Group

from ...bus.meta import METADATA_PREFIX
from ...bus.recording import STATS_TOPIC, TRUTH_TOPIC, Recording, RecordingError
from ...bus.schemas import MessageError, PlantStats, WorldState, decode
from .report import fmt, recorder_can_loads
from ..tables import Table


def topic_counts(path: Path | Recording) -> dict[str, int]:
    """Messages per topic from the file's summary statistics (no pass over the messages)."""
    return (path if isinstance(path, Recording) else Recording(path)).channel_counts()


class _Channel:
    """Running statistics of one channel during the pass."""

    __slots__ = ("topic", "schema", "count", "first", "last", "min_seq", "max_seq")

    def __init__(self, topic: str, schema: str) -> None:
        self.topic, self.schema = topic, schema
        self.count, self.first, self.last, self.min_seq, self.max_seq = 0, 0, 0, 0, 0

    def add(self, log_time: int, sequence: int) -> None:
        if self.count == 0 or log_time < self.first:
            self.first = log_time
        self.last = max(self.last, log_time)
        self.min_seq = sequence if self.count == 0 else min(self.min_seq, sequence)
        self.max_seq = max(self.max_seq, sequence)
        self.count += 1

    def as_dict(self) -> dict[str, Any]:
        duration = (self.last - self.first) / 1e9
        detectable = self.max_seq > 0 or self.count <= 1
        return {
            "topic": self.topic, "schema": self.schema, "messages": self.count,
            "first_ns": self.first, "last_ns": self.last, "duration": duration,
            "rate": (self.count - 1) / duration if duration > 0 else None,
            "missing": max(self.max_seq - self.min_seq + 1 - self.count, 0) if detectable else None,
            "first_sequence": self.min_seq,
        }


def _truth(path: Path, first: bytes | None, last: bytes | None, count: int, every: int = 1) -> dict[str, Any] | None:
    """The truth's first and last step and how many steps are missing; ``every``: a decimated recording's K
    (formation sim --record-every: the truth of every K-th step and the last, so the others are not missing)."""
    if first is None or last is None:
        return None
    try:
        a, b = decode(first, WorldState), decode(last, WorldState)
    except MessageError as err:
        raise RecordingError(f"{path}: {TRUTH_TOPIC}: {err}") from None
    expected = b.step - a.step + 1
    if every > 1 and b.step >= a.step:  # the multiples of every in a..b, and the last step if it is not one
        expected = b.step // every - (a.step - 1) // every + (b.step % every != 0)
    return {"first_step": a.step, "last_step": b.step, "first_t": a.t, "last_t": b.t, "every": every,
            "missing_steps": max(expected - count, 0)}


def _every(meta: dict[str, str]) -> int:
    """The truth's decimation of a recording's metadata (1: every step; a value that is not a count: 1)."""
    try:
        return max(1, int(meta.get("record_every", "1")))
    except ValueError:
        return 1


def recording_info(path: Path) -> dict[str, Any]:
    """Plain-data summary of a recording (file or run directory): run, metadata, channels, truth steps."""
    rec = Recording(path)
    sc = rec.scenario
    channels: dict[int, _Channel] = {}
    truth_first: tuple[int, bytes] | None = None
    truth_last: tuple[int, bytes] | None = None
    stats: bytes | None = None
    for schema, channel, msg in rec.raw_messages(log_time_order=False):
        ch = channels.get(channel.id)
        if ch is None:
            ch = channels[channel.id] = _Channel(channel.topic, schema.name if schema else "")
        ch.add(msg.log_time, msg.sequence)
        if channel.topic == TRUTH_TOPIC:
            if truth_first is None or msg.log_time < truth_first[0]:
                truth_first = (msg.log_time, msg.data)
            if truth_last is None or msg.log_time >= truth_last[0]:
                truth_last = (msg.log_time, msg.data)
        elif channel.topic == STATS_TOPIC:
            stats = msg.data
    can = _can_loads(rec, stats)
    rows = sorted((c.as_dict() for c in channels.values()), key=lambda c: c["topic"])
    for row in rows:  # CAN frames carry no sequence number: what the recorder's bus dropped is what is missing
        lost = [c["lost"] for c in can if c["receiver"] == "recorder" and row["topic"] == f"can/{c['channel']}"]
        if lost:
            row["missing"] = lost[0]
    start = min((c["first_ns"] for c in rows), default=0)
    end = max((c["last_ns"] for c in rows), default=0)
    truth_count = sum(c["messages"] for c in rows if c["topic"] == TRUTH_TOPIC)
    return {
        "path": str(rec.path), "file_size": rec.path.stat().st_size,
        "scenario": sc.name, "robots": sc.n, "duration": sc.duration, "dt": sc.dt, "steps": sc.steps,
        "obstacles": [{"center": list(o.center), "radius": o.radius} for o in sc.obstacles],
        "target": None if sc.target is None else {"position": list(sc.target.position),
                                                  "tolerance": sc.target.tolerance},
        "metadata": dict(rec.metadata.get("formation", {})),
        "processes": {name[len(METADATA_PREFIX):]: meta for name, meta in sorted(rec.metadata.items())
                      if name.startswith(METADATA_PREFIX)},
        "attachments": rec.attachment_names,
        "messages": sum(c["messages"] for c in rows),
        "start_ns": start, "end_ns": end, "recorded_duration": (end - start) / 1e9,
        "channels": rows,
        "can": can,
        "truth": _truth(rec.path, truth_first and truth_first[1], truth_last and truth_last[1], truth_count,
                        _every(rec.metadata.get("formation", {}))),
    }


def _can_loads(rec: Recording, stats: bytes | None) -> list[dict[str, Any]]:
    """Each receiver's view of each CAN channel: the plant's (plant/stats) and the recorder's (its metadata)."""
    loads = []
    if stats is not None:
        try:
            loads += decode(stats, PlantStats).can
        except MessageError:
            pass  # an invalid stats message: the recorder's view is still worth showing
    loads += recorder_can_loads(rec)
    return [{"channel": c.channel, "receiver": c.receiver, "transport": c.transport, "bitrate": c.bitrate,
             "frames": c.frames, "received": c.received, "dropped_overload": c.dropped_overload,
             "dropped_queue_full": c.dropped_queue_full, "send_failed": c.send_failed, "malformed": c.malformed,
             "lost": c.lost()} for c in loads]


def _can_table(info: dict[str, Any]) -> Table:
    table = Table(title="CAN channels (plant/stats, metadata recorder.can)")
    for col in ("channel", "receiver", "bitrate", "frames", "received", "bus overload", "queue full", "not sent",
                "malformed"):
        table.add_column(col, justify="left" if col in ("channel", "receiver") else "right")
    for c in info["can"]:
        table.add_row(c["channel"], c["receiver"], f"{c['bitrate'] // 1000} kbit/s", str(c["frames"]),
                      str(c["received"]), str(c["dropped_overload"]), str(c["dropped_queue_full"]),
                      str(c["send_failed"]), str(c["malformed"]), style="red" if c["lost"] else None)
    table.caption = ("bus overload: frames the receiver's emulated wire could not carry in time (a real bus never "
                     "delivers them); queue full: delivered while its receive queue was full (docs/can.md)")
    return table


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return ""


def _process_table(info: dict[str, Any]) -> Table:
    table = Table(title="processes (metadata process/<role>/<name>)")
    for col in ("process", "version", "host", "pid", "mode", "CAN", "zenoh"):
        table.add_column(col)
    for name, meta in info["processes"].items():
        can = re.split(r" on | \(| via ", meta.get("can", "-"))[0]
        try:
            z = json.loads(meta.get("zenoh", "{}"))
            zenoh = f"{z.get('mode', '?')} {' '.join(z.get('listen', []) or z.get('connect', []))}"
        except ValueError:
            zenoh = meta.get("zenoh", "-")
        table.add_row(name, meta.get("version", "-"), meta.get("host", "-"), meta.get("pid", "-"),
                      meta.get("mode", "-"), can, zenoh)
    return table


def _summary_table(info: dict[str, Any]) -> Table:
    table = Table(title=f"recording: {info['path']}", show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value")
    obstacles = ", ".join(f"({o['center'][0]:g}, {o['center'][1]:g}) r {o['radius']:g}" for o in info["obstacles"])
    target = info["target"]
    rows = [
        ("scenario", info["scenario"]), ("robots", info["robots"]),
        ("duration", f"{info['duration']:g} s ({info['steps']} steps of dt {info['dt']:g} s)"),
        ("obstacles", obstacles or "none"),
        ("target", "none" if target is None else
         f"({target['position'][0]:g}, {target['position'][1]:g}) within {target['tolerance']:g} m"),
        *((f"metadata.{k}", v) for k, v in info["metadata"].items()),
        ("attachments", ", ".join(info["attachments"]) or "none"),
        ("messages", info["messages"]),
        ("recorded", f"{info['recorded_duration']:.3f} s from "
                     f"{datetime.fromtimestamp(info['start_ns'] / 1e9, timezone.utc):%Y-%m-%d %H:%M:%S.%f} UTC"),
        ("file size", _size(info["file_size"])),
    ]
    truth = info["truth"]
    if truth is not None:
        rows.append(("truth steps", f"{truth['first_step']}..{truth['last_step']} "
                                    f"(t {truth['first_t']:g}..{truth['last_t']:g} s), "
                                    + (f"1 in {truth['every']} and the last, " if truth["every"] > 1 else "")
                                    + f"{truth['missing_steps']} missing"))
    for key, value in rows:
        table.add_row(key, str(value))
    return table


def _channel_table(info: dict[str, Any]) -> Table:
    table = Table(title="channels")
    for col, justify in [("topic", "left"), ("schema", "left"), ("messages", "right"), ("first", "right"),
                         ("last", "right"), ("duration s", "right"), ("rate /s", "right"), ("missing", "right"),
                         ("first seq", "right")]:
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    start = info["start_ns"]
    for c in info["channels"]:
        missing = c["missing"]
        table.add_row(c["topic"], c["schema"], str(c["messages"]), f"+{(c['first_ns'] - start) / 1e9:.3f}",
                      f"+{(c['last_ns'] - start) / 1e9:.3f}", f"{c['duration']:.3f}", fmt(c["rate"]),
                      fmt(missing), str(c["first_sequence"]), style="red" if missing else None)
    table.caption = ("first/last: log time after the recording's first message, s; missing: sequence numbers "
                     "never received (can/<channel>: frames the recorder's bus dropped); first seq > 0: sent before the recorder heard the publisher")
    return table


def info_table(info: dict[str, Any]) -> Group:
    """The summary and the per-channel table of :func:`recording_info`, as one rich renderable."""
    parts = [_summary_table(info), _channel_table(info)]
    if info.get("can"):
        parts.append(_can_table(info))
    if info["processes"]:
        parts.append(_process_table(info))
    return Group(*parts)
