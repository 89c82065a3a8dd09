"""What a schema cannot say, checked in one place that every receiver shares.

A schema says types and ranges of single fields. Whether a payload is small enough to
decode at all, whether a message's arrays agree with each other and with the scenario's
robot count, whether its ids name robots and obstacles of this run and whether its step is
one the run has: that depends on the scenario, and is checked here. Every process that
takes messages from the network (agents, recorder, launcher) goes through :func:`receive`;
the plant checks the ids in liveliness tokens with :func:`agent_of_token`.

Sizes are checked before any decoding, so a payload's cost is bounded by its limit
(:meth:`Limits.max_size`): a 10 MB msgpack array costs nothing but its length check.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from typing import TypeVar

from . import schemas
from .can_frames import FLAG_EXTENDED, FLAG_REMOTE
from .schemas import MessageError

M = TypeVar("M", bound=schemas.Message)

MAX_PAYLOAD = 16 << 20  # bytes: no message of any run is larger (a WorldState of 64 robots is ~10 KB)
POINT_BYTES = 40        # msgpack of a Point {"id", "x", "y"} with float64 coordinates is 32 bytes
CONTACT_BYTES = 64      # and of a Contact {"a", "b", "kind", "depth"} about 45
CAPTURE_FRAMES = 1024  # most frames in one CanCapture (the recorder writes at most recorder.BATCH)
CAPTURE_FRAME_BYTES = 40  # msgpack of one frame's columns: float64 time, id, flags, dlc, 8 data bytes ~ 26
CONTROL_BATCH = 64  # most controls in one ControlBatch (an agent sends agent.runtime.TELEMETRY_BATCH)
CONTROL_BYTES = 400  # msgpack of one Control with float64 fields ~ 250, and its stamp
SEQUENCE_MAX = (1 << 32) - 1  # MCAP's Message.sequence is a uint32
_SEQ = struct.Struct("<Q")


@dataclass(frozen=True)
class Limits:
    """The bounds of one run that messages must keep: robots 1..robots, obstacles 1..obstacles, steps 0..steps."""

    robots: int
    obstacles: int
    steps: int

    @classmethod
    def of(cls, sc) -> "Limits":
        """The limits of a scenario (:class:`formation.bus.scenario.Scenario`)."""
        return cls(robots=sc.n, obstacles=len(sc.obstacles), steps=sc.steps)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_sizes", {})  # max_size by message type, asked for every message

    def max_size(self, cls: type[schemas.Message]) -> int:
        """Most bytes a valid message of ``cls`` can take in this run (generous: field names, float64 everywhere)."""
        size = self._sizes.get(cls)  # type: ignore[attr-defined]
        if size is None:
            size = self._sizes[cls] = _max_size(self, cls)  # type: ignore[attr-defined]
        return size


def _max_size(lim: Limits, cls: type[schemas.Message]) -> int:
    n, m = lim.robots, lim.obstacles
    if cls is schemas.Perception:
        size = 512 + POINT_BYTES * (n + m)
    elif cls is schemas.WorldState:  # seven per-robot lists, and at most every pair in contact
        size = 1024 + 7 * 10 * n + CONTACT_BYTES * (n * (n - 1) // 2 + n * m)
    elif cls is schemas.PlantStatus:
        size = 512 + 4 * n
    elif cls is schemas.PlantStats:
        size = 8192 + 256 * n
    elif cls is schemas.CanCapture:
        size = 512 + CAPTURE_FRAME_BYTES * CAPTURE_FRAMES
    elif cls is schemas.ControlBatch:
        size = 512 + CONTROL_BYTES * CONTROL_BATCH
    else:  # Control, AgentStatus, FaultEvent, CanFrame: a few hundred bytes
        size = 4096
    return min(size, MAX_PAYLOAD)


def _robot(rid: int, lim: Limits, what: str) -> None:
    if not 1 <= rid <= lim.robots:
        raise MessageError("bad_id", f"{what} {rid} (robots 1..{lim.robots})")


def _step(step: int, lim: Limits) -> None:
    if step > lim.steps:
        raise MessageError("bad_step", f"step {step} beyond the run's last step {lim.steps}")


def _perception(msg: schemas.Perception, lim: Limits) -> None:
    _robot(msg.id, lim, "robot")
    for p in msg.neighbours:
        if not 1 <= p.id <= lim.robots or p.id == msg.id:
            raise MessageError("bad_neighbour", f"neighbour id {p.id} (robots 1..{lim.robots}, self {msg.id})")
    if len({p.id for p in msg.neighbours}) != len(msg.neighbours):
        raise MessageError("bad_neighbour", "a neighbour seen twice")
    for p in msg.obstacles:
        if not 1 <= p.id <= lim.obstacles:
            raise MessageError("bad_obstacle", f"obstacle id {p.id} (obstacles 1..{lim.obstacles})")
    _step(msg.step, lim)


def _truth(msg: schemas.WorldState, lim: Limits) -> None:
    lengths = {name: len(getattr(msg, name)) for name in ("x", "y", "theta", "v", "omega", "f1", "f2")}
    wrong = {k: v for k, v in lengths.items() if v != lim.robots}
    if wrong:
        raise MessageError("bad_length", f"per-robot lists of {', '.join(f'{k} {v}' for k, v in wrong.items())} "
                                         f"entries, the run has {lim.robots} robots")
    for c in msg.contacts:
        _robot(c.a, lim, "contact robot")
        top = lim.robots if c.kind == "robot" else lim.obstacles
        if not 1 <= c.b <= top:
            raise MessageError("bad_id", f"contact with {c.kind} {c.b} ({c.kind}s 1..{top})")
    _step(msg.step, lim)


def _plant_status(msg: schemas.PlantStatus, lim: Limits) -> None:
    if msg.steps != lim.steps:
        raise MessageError("bad_step", f"plant status of a run of {msg.steps} steps, this one has {lim.steps}")
    _step(msg.step, lim)
    for rid in msg.live_agents:
        _robot(rid, lim, "live agent")


def _plant_stats(msg: schemas.PlantStats, lim: Limits) -> None:
    if len(msg.robots) > lim.robots:
        raise MessageError("bad_length", f"timing of {len(msg.robots)} robots, the run has {lim.robots}")
    for r in msg.robots:
        _robot(r.id, lim, "robot")
    _step(msg.steps, lim)


def _control(msg: schemas.Control, lim: Limits) -> None:
    _robot(msg.id, lim, "robot")
    _step(msg.step, lim)


def _control_batch(msg: schemas.ControlBatch, lim: Limits) -> None:
    _robot(msg.id, lim, "robot")
    n = len(msg.controls)
    if not 1 <= n <= CONTROL_BATCH or len(msg.stamps) != n:
        raise MessageError("bad_length", f"control batch of {n} controls and {len(msg.stamps)} stamps "
                                         f"(1..{CONTROL_BATCH}, as many of each)")
    last = -1
    for c in msg.controls:
        if c.id != msg.id:
            raise MessageError("wrong_robot", f"control of robot {c.id} in robot {msg.id}'s batch")
        if c.step <= last:
            raise MessageError("bad_step", f"step {c.step} after step {last} in one batch (steps go up)")
        _step(c.step, lim)
        last = c.step


def _agent_status(msg: schemas.AgentStatus, lim: Limits) -> None:
    _robot(msg.id, lim, "robot")
    if not 0 <= msg.step <= lim.steps:
        raise MessageError("bad_step", f"step {msg.step} outside the run's 0..{lim.steps}")


def _can_capture(msg: schemas.CanCapture, lim: Limits) -> None:
    n = len(msg.t)
    if n > CAPTURE_FRAMES:
        raise MessageError("bad_length", f"CAN capture of {n} frames, at most {CAPTURE_FRAMES}")
    lengths = {name: len(getattr(msg, name)) for name in ("arbitration_id", "flags", "dlc", "data")}
    wrong = {k: v for k, v in lengths.items() if v != n}
    if wrong:
        raise MessageError("bad_length", f"CAN capture of {n} frame times with "
                                         f"{', '.join(f'{k} {v}' for k, v in wrong.items())} entries")
    for k, (can_id, flags, dlc, data) in enumerate(zip(msg.arbitration_id, msg.flags, msg.dlc, msg.data)):
        if not flags & FLAG_EXTENDED and can_id > 0x7FF:
            raise MessageError("bad_id", f"CAN capture frame {k}: standard id {can_id:#x} beyond 0x7ff")
        if len(data) != (0 if flags & FLAG_REMOTE else dlc):
            raise MessageError("bad_length", f"CAN capture frame {k}: {len(data)} data bytes for dlc {dlc}")


_CHECKS = {
    schemas.Perception: _perception,
    schemas.WorldState: _truth,
    schemas.PlantStatus: _plant_status,
    schemas.PlantStats: _plant_stats,
    schemas.Control: _control,
    schemas.ControlBatch: _control_batch,
    schemas.AgentStatus: _agent_status,
    schemas.CanCapture: _can_capture,
}


def check(msg: schemas.Message, lim: Limits) -> None:
    """Raise MessageError if a decoded message does not fit the run (ids, lengths, steps)."""
    fn = _CHECKS.get(type(msg))
    if fn is not None:
        fn(msg, lim)


def check_size(data: bytes | int, cls: type[schemas.Message], lim: Limits) -> None:
    """Raise MessageError if ``data`` (or a length) is larger than any valid ``cls`` of the run: before decoding."""
    size = data if isinstance(data, int) else len(data)
    top = lim.max_size(cls)
    if size > top:
        raise MessageError("too_large", f"{size} bytes, a {schemas.schema_name(cls)} of this run is at most {top}")


def receive(data: bytes, cls: type[M], lim: Limits, topic: str | None = None) -> M:
    """Size-check, decode and check a payload from the network as a ``cls`` of the run (on ``topic``); raise MessageError."""
    check_size(data, cls, lim)
    rid = None if topic is None else topic_robot(topic, lim)  # before decoding: a key no robot of the run has
    msg = schemas.decode(data, cls)
    if rid is not None and getattr(msg, "id", rid) != rid:
        raise MessageError("wrong_robot", f"message of robot {msg.id} on {topic}")
    check(msg, lim)
    return msg


def topic_robot(topic: str, lim: Limits) -> int | None:
    """The robot a topic names (``robot/<id>/<what>``), None for other topics; MessageError if it is none of the run's."""
    if not topic.startswith("robot"):
        return None
    return _topic_robot(topic, lim)


@functools.lru_cache(maxsize=4096)  # the run's few topics, looked up per message; a bad one raises (never cached)
def _topic_robot(topic: str, lim: Limits) -> int | None:
    parts = topic.split("/")
    if parts[0] != "robot":
        return None
    if len(parts) != 3 or not parts[1].isdigit() or len(parts[1]) > 6:
        raise MessageError("bad_key", f"topic {topic!r}: expected robot/<id>/<what>")
    rid = int(parts[1])
    _robot(rid, lim, f"topic {topic!r}: robot")
    return rid


def sequence(attachment: bytes | None) -> int | None:
    """A sample's sequence number (8 bytes little-endian, bus.publisher), None without one; MessageError if unusable.

    Any other attachment, or a number MCAP cannot hold (uint32), is refused rather than guessed at.
    """
    if attachment is None:
        return None
    if len(attachment) != _SEQ.size:
        raise MessageError("bad_sequence", f"attachment of {len(attachment)} bytes, a sequence number has 8")
    seq = _SEQ.unpack(attachment)[0]
    if seq > SEQUENCE_MAX:
        raise MessageError("bad_sequence", f"sequence number {seq} beyond {SEQUENCE_MAX} (MCAP's uint32)")
    return seq


def records_fit(seq: int, n: int) -> None:
    """Raise MessageError unless the numbers ``seq`` .. ``seq + n - 1`` of a batch's ``n`` records all fit MCAP's uint32."""
    if seq + n - 1 > SEQUENCE_MAX:
        raise MessageError("bad_sequence", f"a batch of {n} records from sequence number {seq} goes beyond "
                                           f"{SEQUENCE_MAX} (MCAP's uint32)")


def agent_of_token(key: str, lim: Limits) -> int | None:
    """The robot of a liveliness token ``.../alive/agent/<id>``; None for other roles; MessageError for a bad id."""
    role, name = key.rsplit("/", 2)[-2:]
    if role != "agent":
        return None
    if not name.isdigit() or len(name) > 6 or not 1 <= int(name) <= lim.robots:
        raise MessageError("bad_id", f"liveliness token {key!r}: agent ids are 1..{lim.robots}")
    return int(name)


def plausible_ahead(elapsed: float, dt: float, *, margin: int = 50, speed: float = 20.0, grace: float = 1.0) -> int:
    """Most steps a run can have advanced in ``elapsed`` s: ``margin`` steps, 2x real time for the
    first ``grace`` s, ``speed`` x real time after that.

    A plant runs faster than real time only in lockstep, and there only once it stopped waiting
    for this agent: its liveliness token gone, which takes a Zenoh lease (1 s at the shortest,
    tools/launch/process_faults.py), and lockstep runs a few times faster than real time at most
    (docs/bench.md). Within ``grace`` s a realtime plant goes at real time (2x leaves room for a
    short lockstep timeout). A perception further ahead than this is not the plant's and is
    rejected, so it cannot make every later one look old: an agent kept busy for a tenth of a
    second (by a flood of garbage, on a loaded machine) is not open to a step far in the future.
    """
    e = max(elapsed, 0.0)
    return margin + int(math.ceil((2.0 * min(e, grace) + speed * max(e - grace, 0.0)) / dt))
