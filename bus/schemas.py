"""Message schemas, declared once: msgpack encoding, validation and JSON Schema derive from here.

Each message is a msgspec struct carrying ``ver`` (the schema version). On the wire and in
recordings a message is the msgpack encoding of its plain-data form; :func:`decode`
validates before anything uses it and raises :class:`MessageError` naming what is wrong.
Robots and obstacles are numbered from 1 on the wire, as in the paper.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal, TypeVar

import msgpack
import msgspec

SCHEMA_VERSION = 1

Real = Annotated[float, msgspec.Meta(ge=-1e12, le=1e12, description="finite real number")]
Step = Annotated[int, msgspec.Meta(ge=0, description="control step index")]
RobotId = Annotated[int, msgspec.Meta(ge=1, le=65535, description="robot number, 1-based")]
Version = Literal[1]
Byte = Annotated[int, msgspec.Meta(ge=0, le=255)]


class Message(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Base of every wire message."""

    ver: Version = SCHEMA_VERSION


class RobotState(msgspec.Struct, forbid_unknown_fields=True):
    """State of one robot (Eq. 1): position, heading, speed and turn rate."""

    x: Real
    y: Real
    theta: Real
    v: Real
    omega: Real


class Point(msgspec.Struct, forbid_unknown_fields=True):
    """A perceived point: a neighbour robot, or a robot's projection onto an obstacle."""

    id: RobotId
    x: Real
    y: Real


class Contact(msgspec.Struct, forbid_unknown_fields=True):
    """An overlap: robot ``a`` with robot or obstacle ``b`` by ``depth`` metres."""

    a: RobotId
    b: RobotId
    kind: Literal["robot", "obstacle"]
    depth: Real


class Perception(Message):
    """Plant to agent: a robot's own state and what its sensors see within range (Eq. 4)."""

    step: Step
    t: Real
    id: RobotId
    state: RobotState
    neighbours: list[Point]
    obstacles: list[Point]


class Control(Message):
    """Agent telemetry: what the control law computed and the wheel forces it commanded."""

    step: Step
    t: Real
    id: RobotId
    fx: Real
    fy: Real
    phi: Real
    phi_held: bool
    dphi: Real
    ddphi: Real
    e: Real
    u: Real
    tau: Real
    f1: Real
    f2: Real
    saturated: bool
    escaping: bool = False  # leaving a local minimum (scenario [controller] escape); absent in older recordings


class ControlBatch(Message):
    """Agent telemetry of consecutive steps in one message: what an agent publishes, every few steps.

    One message a step per robot was a quarter of a run's Zenoh traffic (bus.keys
    ``robot/<id>/controls``). The recorder writes each entry as a ``robot/<id>/control``
    message of its own (publish time its ``stamps`` entry), so a recording reads as before.
    Not in SCHEMAS, not recorded as such.
    """

    id: RobotId
    controls: list[Control]
    stamps: list[Annotated[int, msgspec.Meta(ge=0)]]  # when each was computed, ns since the epoch (time.time_ns)


class WorldState(Message):
    """Plant truth at one step: every robot's state, the wheel forces applied, overlaps."""

    step: Step
    t: Real
    x: list[Real]
    y: list[Real]
    theta: list[Real]
    v: list[Real]
    omega: list[Real]
    f1: list[Real]
    f2: list[Real]
    contacts: list[Contact]


AgentState = Literal["booting", "waiting", "running", "safe_stop", "stopped"]


class AgentStatus(Message):
    """An agent's state machine, published on every change and periodically."""

    id: RobotId
    state: AgentState
    reason: str
    step: int
    perceptions: int
    commands: int
    rejected: dict[str, int]
    cpu_s: Annotated[Real | None, msgspec.Meta(
        description="CPU seconds the agent process used (all threads) since its first perception; null before")] = None


class PlantStatus(Message):
    """The plant's progress, published periodically and on every change of state."""

    state: Literal["waiting", "running", "finished", "stopped"]
    mode: Literal["lockstep", "realtime"]
    step: Step
    steps: Step
    t: Real
    live_agents: list[RobotId]


class RobotTiming(msgspec.Struct, forbid_unknown_fields=True):
    """Per robot: perception-to-command latency and how commands kept up with the steps."""

    id: RobotId
    commands: int
    latency_p50_ms: Real | None
    latency_p99_ms: Real | None
    latency_max_ms: Real | None
    late: int
    missed: int
    timeouts: int
    resent: int = 0   # lockstep: perceptions the plant sent again while it waited for this robot


class ChannelLoad(msgspec.Struct, forbid_unknown_fields=True):
    """One receiver's view of one CAN channel: the frames on it, the share of the bus they take, and every loss.

    ``frames`` counts what the receiver knows went over the channel (the plant: received,
    sent, flooded; the recorder: recorded). The drop counts are of this receiver's bus
    (docs/can.md): ``dropped_overload`` frames its emulated wire could not have carried in
    time (a real bus never delivers them), ``dropped_queue_full`` frames delivered while its
    receive queue was full, ``malformed`` samples on the channel that were no frame,
    ``send_failed`` frames it could not send. Older recordings lack them (0).
    """

    channel: str
    transport: str
    bitrate: int
    frames: int
    frames_per_s: Real
    load_min: Real
    load_max: Real
    receiver: str = "plant"
    received: int = 0
    dropped_overload: int = 0
    dropped_queue_full: int = 0
    malformed: int = 0
    send_failed: int = 0

    def lost(self) -> int:
        """Frames this receiver lost or could not send."""
        return self.dropped_overload + self.dropped_queue_full + self.send_failed

    def losses(self) -> str | None:
        """One line on what this receiver lost on the channel, None if nothing (malformed samples included)."""
        if not self.lost() and not self.malformed:
            return None
        return (f"CAN {self.channel} ({self.receiver}): {self.dropped_overload} frames dropped as bus overload "
                f"(more than {self.bitrate // 1000} kbit/s carries), {self.dropped_queue_full} with its receive "
                f"queue full, {self.send_failed} not sent, {self.malformed} malformed samples")

    def overload(self) -> str | None:
        """What to say when these frames cannot fit on one classic CAN bus at its bitrate (else None)."""
        if self.load_max <= 1.0:
            return None
        return (f"CAN {self.channel} carried {self.frames_per_s:.0f} frames/s = {self.load_min:.0%}-"
                f"{self.load_max:.0%} of a {self.bitrate // 1000} kbit/s bus: this configuration cannot fit on "
                "one classic CAN channel (use one channel per robot or a faster bus)")


class PlantStats(Message):
    """End-of-run statistics of the plant: timing per robot, driver rejections, bus load."""

    mode: Literal["lockstep", "realtime"]
    steps: Step
    wall_s: Real
    overruns: int
    robots: list[RobotTiming]
    rejected: dict[str, int]
    can: list[ChannelLoad]
    cpu_s: Annotated[Real | None, msgspec.Meta(
        description="CPU seconds the plant process used (all threads, its Zenoh router's included) over the steps")] = None


class CanFrame(Message):
    """A CAN frame seen on a channel, raw and as decoded through the DBC (empty if unknown)."""

    t: Real
    channel: str
    arbitration_id: int
    extended: bool
    remote: bool
    error: bool
    dlc: int
    data: list[Byte]
    name: str
    signals: dict[str, Real]


class CanCapture(Message):
    """CAN frames as the recorder's bus delivered them, in one batch, raw: the live record of a channel.

    The recorder keeps frames this way while the run needs the CPU (one record per pass,
    no DBC decoding); the per-frame ``can/<channel>`` view (CanFrame) is derived from these
    after the run, and by ``formation recover``. Columns of equal length, one entry per
    frame; ``flags`` as the Zenoh CAN transport's (1 extended, 2 remote, 4 error frame).
    Not in SCHEMAS: readers, replay and verify read the derived view, not this.
    """

    channel: str
    t: list[Real]                       # when the frame was on the bus, time.time() seconds
    arbitration_id: list[Annotated[int, msgspec.Meta(ge=0, le=0x1FFF_FFFF)]]
    flags: list[Annotated[int, msgspec.Meta(ge=0, le=7)]]
    dlc: list[Annotated[int, msgspec.Meta(ge=0, le=8)]]
    data: list[bytes]


class FaultEvent(Message):
    """A fault injected on purpose (scenario [faults]), said by the process that did it, so reports show cause and effect."""

    t: Real                 # run time of the step it happened at
    step: int
    source: str             # who injected it: plant, agent/<id>, launcher
    kind: str               # e.g. zenoh.drop, can.corrupt, process.kill
    target: str             # what it hit: a key, a CAN id, a process
    detail: str = ""
    count: Annotated[int, msgspec.Meta(ge=1)] = 1   # messages or frames it stands for (one event per step and kind)


class Quarantined(Message):
    """A message the recorder refused, kept as it came: its key, why, its attachment and its bytes.

    Not a message of the run: it has its own channel (``quarantine``) and is not in SCHEMAS,
    so readers, replay and verify never take it for one.
    """

    key: str
    kind: str               # the MessageError kind, e.g. too_large, bad_length, bad_sequence
    detail: str
    size: int               # bytes of the payload as sent
    attachment: bytes
    payload: bytes          # the payload, up to QUARANTINE_KEEP bytes of it


QUARANTINE_KEEP = 1 << 20  # bytes of a refused payload kept (what is larger than any message is garbage)


SCHEMAS: dict[str, type[Message]] = {
    "formation.Perception": Perception,
    "formation.Control": Control,
    "formation.WorldState": WorldState,
    "formation.AgentStatus": AgentStatus,
    "formation.PlantStatus": PlantStatus,
    "formation.PlantStats": PlantStats,
    "formation.CanFrame": CanFrame,
    "formation.FaultEvent": FaultEvent,
}

M = TypeVar("M", bound=Message)


class MessageError(ValueError):
    """A payload that is not a valid message of the expected schema."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


def schema_name(cls: type[Message]) -> str:
    """The schema's registered name, e.g. ``formation.Perception``."""
    return f"formation.{cls.__name__}"


def json_schema(cls: type[Message]) -> dict:
    """JSON Schema (draft 2020-12) of a message type, self-contained."""
    schema = msgspec.json.schema(cls)
    root = schema["$defs"][cls.__name__]
    out = {"$schema": "https://json-schema.org/draft/2020-12/schema", **root, "title": schema_name(cls)}
    defs = {k: v for k, v in schema["$defs"].items() if k != cls.__name__}
    if defs:
        out["$defs"] = defs
    return out


def json_schema_bytes(cls: type[Message]) -> bytes:
    """The JSON Schema as UTF-8 bytes (for MCAP schema records)."""
    return json.dumps(json_schema(cls), sort_keys=True).encode()


_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {}


def encode(msg: Message) -> bytes:
    """msgpack bytes of a message: its fields as a map, in declaration order.

    msgspec encodes the struct directly; the bytes are those of ``msgpack.packb`` of its
    plain-data form (``msgspec.to_builtins``): checked on a whole run and by the decoder property tests.
    """
    return _ENCODER.encode(msg)


def decode(data: bytes, cls: type[M]) -> M:
    """Validate msgpack bytes as a message of type ``cls``; raise MessageError otherwise."""
    decoder = _DECODERS.get(cls)
    if decoder is None:
        decoder = _DECODERS[cls] = msgspec.msgpack.Decoder(cls)
    try:
        return decoder.decode(data)  # one pass, bytes to a validated struct
    except (msgspec.DecodeError, msgspec.ValidationError):
        pass  # not a valid message: the steps below say which way, in the same words as ever
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types for bad bytes
        raise MessageError("undecodable", f"not msgpack: {err}") from None
    if isinstance(obj, dict) and obj.get("ver", SCHEMA_VERSION) != SCHEMA_VERSION:
        raise MessageError("version", f"schema version {obj.get('ver')!r}, expected {SCHEMA_VERSION}")
    try:
        return msgspec.convert(obj, cls)
    except msgspec.ValidationError as err:
        raise MessageError("invalid", f"not a valid {schema_name(cls)}: {err}") from None
