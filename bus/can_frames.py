"""The CAN layer between each robot's agent and its motor driver: DBC, codec, checksum, bus load.

One declaration below generates ``formation.dbc`` (``python -m formation.bus.can_frames``
rewrites it); the codec encodes and decodes through that file: cantools parses it, and
:class:`Codec` turns each message's signals into shifts and masks of the 8 data bytes, once,
so that a frame costs a few integer operations instead of a cantools pass (the same bytes
and values as cantools, tests/test_can_frames.py). IDs are
CANopen-style 11-bit standard IDs, function code + node id, node id = robot number 1..64.
All signals are little-endian (Intel); bit n is bit n % 8 of data byte n // 8.

``WheelCommand_<n>``, ID 0x200 + n (like RPDO1), agent n -> driver n, DLC 8::

    bits  0-15  F1        int16, 0.001 N   wheel 1 force
    bits 16-31  F2        int16, 0.001 N   wheel 2 force
    bits 32-47  Step      uint16           control step the command answers, mod 65536
    bits 48-51  Alive     uint4            +1 per frame, mod 16
    bit  52     Enable    1 bit            0 = safe stop: the driver applies zero force
    bits 53-55  reserved, sent as 0
    bits 56-63  Checksum  uint8            CRC-8 SAE J1850 of the ID (2 bytes LE) + bytes 0-6

``DriverStatus_<n>``, ID 0x180 + n (like TPDO1), driver n -> agent n, DLC 8, one per plant
step k, sent right after ``plant/truth`` of step k: what driver n applied over step k, the
forces that truth holds and the plant integrated from k to k + 1 (so the two agree for every
step, in realtime as in lockstep; docs/can.md), with the ``Step`` of the command those forces
came from and the faults at that moment. ``Step`` is cut to 12 bits so that an 8-bit fault
byte fits::

    bits  0-15  F1Applied  int16, 0.001 N  force applied to wheel 1
    bits 16-31  F2Applied  int16, 0.001 N  force applied to wheel 2
    bits 32-43  Step       uint12          Step of the command applied, mod 4096
    bits 44-47  Alive      uint4           plant step of this status, mod 16
    bits 48-55  one 1-bit signal per Fault flag, bit 48 + log2(flag) (see Fault)
    bits 56-63  Checksum   uint8           as above

Forces are clipped to +-FORCE_MAX before encoding (raw -32768 is never sent); cantools
turns a force f into round((f - 0) / 0.001) with Python's round (half to even on the
float quotient) and back into raw * 0.001 + 0, which ``quantize_force`` mirrors exactly.
"""

from __future__ import annotations

import functools
import math
import os
import sqlite3
from dataclasses import dataclass
from enum import IntFlag
from pathlib import Path
from typing import Callable, Literal

import can
import cantools
import numpy as np
from numpy.typing import ArrayLike

from ..agent.potential import FloatArray

DBC_PATH = Path(__file__).with_name("formation.dbc")
NODES = 64
BAUDRATE = 500_000
COMMAND_BASE = 0x200
STATUS_BASE = 0x180
DLC = 8
# A classic frame's kind as flag bits: the Zenoh CAN transport's wire format and the recorder's captures.
FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
FrameKind = Literal["command", "status"]
_BASES: dict[FrameKind, int] = {"command": COMMAND_BASE, "status": STATUS_BASE}
_MESSAGES: dict[FrameKind, str] = {"command": "WheelCommand", "status": "DriverStatus"}


class Fault(IntFlag):
    """DriverStatus fault bits: the first three describe the output now, the rest errors seen since the last status."""

    WATCHDOG = 1 << 0
    DISABLED = 1 << 1
    CLIPPED = 1 << 2
    CHECKSUM_ERROR = 1 << 3
    ALIVE_ERROR = 1 << 4
    ALIVE_SKIP = 1 << 5
    DLC_ERROR = 1 << 6
    STALE_COMMAND = 1 << 7


_FAULT_COMMENTS: dict[Fault, str] = {
    Fault.WATCHDOG: "no valid command within the watchdog time: force zeroed",
    Fault.DISABLED: "the valid command has Enable = 0: force zeroed",
    Fault.CLIPPED: "the commanded force exceeds the driver's limit and is clipped",
    Fault.CHECKSUM_ERROR: "a command with a bad checksum was rejected since the last status",
    Fault.ALIVE_ERROR: "a command with a repeated or jumping alive counter was rejected since the last status",
    Fault.ALIVE_SKIP: "the alive counter skipped 1-2 frames (accepted) since the last status",
    Fault.DLC_ERROR: "a command with DLC != 8 was rejected since the last status",
    Fault.STALE_COMMAND: "a command older than the applied one was rejected since the last status",
}


def fault_signal(flag: Fault) -> str:
    """DBC signal name of a fault flag, e.g. ALIVE_SKIP -> AliveSkip."""
    return "".join(word.capitalize() for word in (flag.name or "").split("_"))


_FAULT_SIGNALS: tuple[tuple[int, str], ...] = tuple((int(f), fault_signal(f)) for f in Fault)


@dataclass(frozen=True)
class _Signal:
    """One DBC signal: Intel byte order, integer raw value."""

    name: str
    start: int
    length: int
    comment: str
    signed: bool = False
    scale: float = 1
    unit: str = ""
    values: tuple[tuple[int, str], ...] = ()

    @property
    def raw_range(self) -> tuple[int, int]:
        """Raw values sent; signed ones symmetric (the most negative raw value is never sent)."""
        top = (1 << (self.length - 1 if self.signed else self.length)) - 1
        return (-top if self.signed else 0), top


def _force(name: str, start: int, what: str) -> _Signal:
    return _Signal(name, start, 16, what, signed=True, scale=0.001, unit="N")


_CHECKSUM = _Signal("Checksum", 56, 8, "CRC-8 SAE J1850 over the frame ID (2 bytes, little-endian) and data bytes 0-6")
CHECKSUM_BYTE = _CHECKSUM.start // 8  # a whole byte (bits 56-63), so the CRC is written into the frame directly
_COMMAND = (
    _force("F1", 0, "wheel 1 force commanded"),
    _force("F2", 16, "wheel 2 force commanded"),
    _Signal("Step", 32, 16, "control step this command answers, mod 65536"),
    _Signal("Alive", 48, 4, "alive counter, +1 per frame, mod 16"),
    _Signal("Enable", 52, 1, "0 = safe stop: the driver applies zero force", values=((0, "SafeStop"), (1, "Enabled"))),
    _CHECKSUM,
)
_STATUS = (
    _force("F1Applied", 0, "force applied to wheel 1 over the plant step (as plant/truth f1 of that step)"),
    _force("F2Applied", 16, "force applied to wheel 2 over the plant step (as plant/truth f2 of that step)"),
    _Signal("Step", 32, 12, "Step of the command applied, mod 4096"),
    _Signal("Alive", 44, 4, "plant step of this status, mod 16"),
    *(
        _Signal(fault_signal(f), 48 + i, 1, _FAULT_COMMENTS[f], values=((0, "Ok"), (1, "Set")))
        for i, f in enumerate(Fault)
    ),
    _CHECKSUM,
)
_LAYOUTS: dict[FrameKind, tuple[_Signal, ...]] = {"command": _COMMAND, "status": _STATUS}
_SENDERS: dict[FrameKind, tuple[str, str]] = {"command": ("Agent", "Driver"), "status": ("Driver", "Agent")}
_MESSAGE_COMMENTS: dict[FrameKind, str] = {
    "command": "wheel forces of robot {n} for its motor driver, one frame per control step",
    "status": ("what motor driver {n} applied over one plant step (the forces of plant/truth for that step), "
               "sent by the plant once per step after that truth"),
}


def _num(x: float) -> str:
    return f"{x:.10g}"


def _signal_line(s: _Signal, receiver: str) -> str:
    lo, hi = s.raw_range
    return (
        f' SG_ {s.name} : {s.start}|{s.length}@1{"-" if s.signed else "+"} ({_num(s.scale)},0) '
        f'[{_num(lo * s.scale)}|{_num(hi * s.scale)}] "{s.unit}" {receiver}'
    )


def generate_dbc(nodes: int = NODES) -> str:
    """The DBC text of a bus with robots 1..nodes: the one declaration of every frame."""
    if not 1 <= nodes <= 0x7F:
        raise ValueError(f"nodes: {nodes} is not in 1..127")
    agents = [f"Agent_{n}" for n in range(1, nodes + 1)]
    drivers = [f"Driver_{n}" for n in range(1, nodes + 1)]
    head = [
        'VERSION ""', "", "", "NS_ :", "\tCM_", "\tBA_DEF_", "\tBA_DEF_DEF_", "\tBA_", "\tVAL_", "",
        "BS_:", "", "BU_: " + " ".join(agents + drivers), "", "",
    ]
    messages, comments, values = [], [f'CM_ "formation: wheel commands and driver status of {nodes} robots";'], []
    for n in range(1, nodes + 1):
        for kind, layout in _LAYOUTS.items():
            fid, name = _BASES[kind] + n, f"{_MESSAGES[kind]}_{n}"
            sender, receiver = (f"{role}_{n}" for role in _SENDERS[kind])
            messages += [f"BO_ {fid} {name}: {DLC} {sender}", *(_signal_line(s, receiver) for s in layout), ""]
            comments.append(f'CM_ BO_ {fid} "{_MESSAGE_COMMENTS[kind].format(n=n)}";')
            for s in layout:
                comments.append(f'CM_ SG_ {fid} {s.name} "{s.comment}";')
                if s.values:
                    values.append(f"VAL_ {fid} {s.name} " + " ".join(f'{v} "{t}"' for v, t in s.values) + " ;")
    attributes = [
        'BA_DEF_  "BusType" STRING ;',
        'BA_DEF_  "Baudrate" INT 0 1000000;',
        'BA_DEF_  "DBName" STRING ;',
        'BA_DEF_DEF_  "BusType" "CAN";',
        'BA_DEF_DEF_  "Baudrate" 500000;',
        'BA_DEF_DEF_  "DBName" "";',
        'BA_ "BusType" "CAN";',
        f'BA_ "Baudrate" {BAUDRATE};',
        'BA_ "DBName" "formation";',
    ]
    return "\n".join(head + messages + ["", *comments, *attributes, *values, ""])


def write_dbc(path: Path = DBC_PATH) -> Path:
    """Rewrite the DBC file from the declaration."""
    path.write_text(generate_dbc(), encoding="ascii", newline="\n")
    return path


def dbc_cache_dir() -> Path:
    """Where cantools keeps the parsed DBC: ``$FORMATION_CACHE_DIR``, else the user's cache directory."""
    env = os.environ.get("FORMATION_CACHE_DIR")
    if env:
        return Path(env) / "cantools"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "formation" / "cantools"


@functools.cache
def database() -> cantools.database.can.Database:
    """The checked-in DBC, loaded once per process.

    Parsing it takes 0.3 s, in every agent, plant and recorder of a run; cantools' disk cache
    (keyed by path and modification time) makes that a 60 ms unpickle after the first process.
    Without a writable cache directory it is parsed as before.
    """
    try:
        cache = dbc_cache_dir()
        cache.mkdir(parents=True, exist_ok=True)
        db = cantools.database.load_file(DBC_PATH, database_format="dbc", cache_dir=str(cache))
    except (OSError, sqlite3.Error):  # read-only home, full disk, a damaged cache: parse it
        db = cantools.database.load_file(DBC_PATH, database_format="dbc")
    assert isinstance(db, cantools.database.can.Database)
    return db


def _message(fid: int) -> cantools.database.can.Message:
    return database().get_message_by_frame_id(fid)


@dataclass(frozen=True, slots=True)
class _Field:
    """One signal as bits of the frame read as a little-endian integer."""

    name: str
    shift: int
    mask: int
    sign: int              # the sign bit's value for a signed signal, else 0
    scale: float | None    # None: the raw integer is the value (scale 1, offset 0)
    offset: float


class Codec:
    """A DBC message's signals as shifts and masks of its data bytes read as one little-endian integer.

    Derived from the parsed DBC, so the DBC stays the one declaration; refused (ValueError)
    for what it cannot carry: big-endian, float or multiplexed signals. Values and bytes are
    cantools' own: raw = round((value - offset) / scale), value = raw * scale + offset, and
    the raw integer itself where scale is 1 and offset 0.
    """

    def __init__(self, message: cantools.database.can.Message) -> None:
        self.length: int = message.length
        self.fields: tuple[_Field, ...] = _fields(message)
        self.encode, self.decode = self._compile()

    @staticmethod
    def _packed(f: _Field, i: int, value: str, env: dict[str, object]) -> str:
        """The expression of field f's bits in the frame integer for the value expression ``value``."""
        env[f"s{i}"], env[f"o{i}"] = f.scale, f.offset
        raw = f"round({value})" if f.scale is None else f"round(({value} - o{i}) / s{i})"
        return f"(({raw}) & {f.mask}) << {f.shift}"

    @staticmethod
    def _unpacked(f: _Field, i: int, env: dict[str, object]) -> tuple[list[str], str]:
        """The statements that take field f's raw value ``r{i}`` out of the frame integer ``w``, and its value."""
        env[f"s{i}"], env[f"o{i}"] = f.scale, f.offset
        steps = [f"    r{i} = (w >> {f.shift}) & {f.mask}"]
        if f.sign:
            steps.append(f"    if r{i} & {f.sign}: r{i} -= {f.mask + 1}")
        return steps, f"r{i}" if f.scale is None else f"r{i} * s{i} + o{i}"

    def _compile(self) -> tuple[Callable[[dict[str, float | int]], bytes], Callable[[bytes], dict[str, float | int]]]:
        """encode and decode as one Python expression each, generated from the fields (a loop costs 6x more)."""
        env: dict[str, object] = {}
        packed, unpacked, steps = [], [], []
        for i, f in enumerate(self.fields):
            packed.append(self._packed(f, i, f"v[{f.name!r}]", env))
            field_steps, value = self._unpacked(f, i, env)
            steps += field_steps
            unpacked.append(f"{f.name!r}: {value}")
        source = "\n".join([
            "def encode(v):",
            f"    return ({' | '.join(packed) or '0'}).to_bytes({self.length}, 'little')",
            "def decode(data):",
            "    w = int.from_bytes(data, 'little')",
            *steps,
            f"    return {{{', '.join(unpacked)}}}",
        ])
        exec(compile(source, f"<codec of {self.length}-byte frames>", "exec"), env)  # noqa: S102 - our own text
        return env["encode"], env["decode"]  # type: ignore[return-value]

    def packer(self, names: tuple[str, ...]) -> Callable[..., int]:
        """The bits of the signals ``names`` (the others 0) as one integer, from their values in that order.

        encode's own arithmetic for a part of the frame: the frame integer is the OR of its
        signals' bits, so ORing packers of disjoint signals gives encode's integer.
        """
        by_name = {f.name: f for f in self.fields}
        env: dict[str, object] = {}
        args = [f"a{i}" for i in range(len(names))]
        packed = [self._packed(by_name[name], i, args[i], env) for i, name in enumerate(names)]
        source = f"def pack({', '.join(args)}):\n    return {' | '.join(packed) or '0'}"
        exec(compile(source, f"<packer of {', '.join(names)}>", "exec"), env)  # noqa: S102 - our own text
        return env["pack"]  # type: ignore[return-value]

    def unpacker(self, names: tuple[str, ...]) -> Callable[[bytes], tuple[float | int, ...]]:
        """The values of the signals ``names``, in that order, from a frame's data: decode's own arithmetic."""
        by_name = {f.name: f for f in self.fields}
        env: dict[str, object] = {}
        steps, values = [], []
        for i, name in enumerate(names):
            field_steps, value = self._unpacked(by_name[name], i, env)
            steps += field_steps
            values.append(value)
        source = "\n".join(["def unpack(data):", "    w = int.from_bytes(data, 'little')", *steps,
                            f"    return ({', '.join(values)},)"])
        exec(compile(source, f"<unpacker of {', '.join(names)}>", "exec"), env)  # noqa: S102 - our own text
        return env["unpack"]  # type: ignore[return-value]


def _fields(message: cantools.database.can.Message) -> tuple[_Field, ...]:
    """A message's signals as fields; ValueError for what a Codec cannot carry."""
    fields = []
    for sig in message.signals:
        if sig.byte_order != "little_endian" or sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
            raise ValueError(f"{message.name}.{sig.name}: only little-endian integer signals, no multiplexing")
        if sig.start + sig.length > 8 * message.length:
            raise ValueError(f"{message.name}.{sig.name}: bits {sig.start}+{sig.length} beyond the DLC")
        identity = sig.scale == 1 and sig.offset == 0
        fields.append(_Field(sig.name, sig.start, (1 << sig.length) - 1, 1 << (sig.length - 1) if sig.is_signed else 0,
                             None if identity else sig.scale, sig.offset))
    return tuple(fields)


@functools.cache
def codec(kind: FrameKind) -> Codec:
    """The codec of a frame kind, derived from the DBC; every node's message must have the same layout."""
    db = database()
    first = Codec(db.get_message_by_frame_id(_BASES[kind] + 1))
    for node in range(2, NODES + 1):
        message = db.get_message_by_frame_id(_BASES[kind] + node)
        if message.length != first.length or _fields(message) != first.fields:
            raise ValueError(f"{_MESSAGES[kind]}_{node}: its signals differ from {_MESSAGES[kind]}_1's")
    return first


FORCE_SCALE: float  # N per count of F1/F2, read from the DBC on first use (module __getattr__)
FORCE_MAX: float  # largest force sent, N (32767 counts)


@functools.cache
def _force_range() -> tuple[float, float]:
    signal = _message(COMMAND_BASE + 1).get_signal_by_name("F1")
    return float(signal.scale), float(signal.conversion.raw_to_scaled(_COMMAND[0].raw_range[1]))


def __getattr__(name: str) -> float:
    if name == "FORCE_SCALE":
        return _force_range()[0]
    if name == "FORCE_MAX":
        return _force_range()[1]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@functools.cache
def force_quantum() -> tuple[float, float, float, float]:
    """How a WheelCommand frame carries a force (the DBC's F1): offset, scale, -FORCE_MAX, FORCE_MAX."""
    conv = _message(COMMAND_BASE + 1).get_signal_by_name("F1").conversion
    top = _force_range()[1]
    return float(conv.offset), float(conv.scale), -top, top


def quantize_force(f: ArrayLike) -> FloatArray:
    """The force f becomes on the wire (clip to +-FORCE_MAX, cantools encode + decode), bit for bit."""
    offset, scale, low, top = force_quantum()
    x = np.asarray(f, dtype=np.float64)
    # cantools: raw = round((x - offset) / scale) with Python's round (half to even, as np.rint): plant.kernel
    from ..agent.controller import _kernel, load_kernel  # not at import: the frames' code needs no kernel

    flat = x.reshape(-1)  # a number too: the same arithmetic for one force and for a fleet's
    out = np.empty(flat.shape)
    (_kernel or load_kernel()).quantize(flat, offset, scale, low, top, out)
    return out.reshape(x.shape)


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_J1850 = _crc8_table(0x1D)


def _crc8_update(crc: int, data: bytes) -> int:
    """The CRC-8 SAE J1850 state ``crc`` after ``data`` (no final xor)."""
    for byte in data:
        crc = _CRC8_J1850[crc ^ byte]
    return crc


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected): the frames' checksum."""
    return _crc8_update(0xFF, data) ^ 0xFF


_ID_CRC: dict[int, int] = {}  # per frame ID, the CRC state after its two bytes (every frame of that ID starts with them)


def _checksum(fid: int, data: bytes) -> int:
    """crc8_j1850 of the ID (2 bytes, little-endian) and data bytes 0-6."""
    crc = _ID_CRC.get(fid)
    if crc is None:
        crc = _ID_CRC[fid] = _crc8_update(0xFF, fid.to_bytes(2, "little"))
    return _crc8_update(crc, data[:7]) ^ 0xFF


class FrameError(ValueError):
    """A frame that is not a valid frame of this bus; kind is unknown_id, dlc, checksum or frame_type."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


@dataclass(frozen=True)
class WheelCommand:
    """Agent n's wheel forces (N) for the control step `step`, with its alive counter."""

    node: int
    f1: float
    f2: float
    step: int
    alive: int
    enable: bool = True


@dataclass(frozen=True)
class DriverStatus:
    """What driver n applies (N), the Step of that command (mod 4096) and its fault flags."""

    node: int
    f1: float
    f2: float
    step: int
    alive: int
    faults: Fault = Fault(0)


def command_filter(node: int) -> dict:
    """python-can filter that passes exactly node's WheelCommand frames."""
    return {"can_id": COMMAND_BASE + node, "can_mask": 0x7FF, "extended": False}


def status_filter(node: int) -> dict:
    """python-can filter that passes exactly node's DriverStatus frames."""
    return {"can_id": STATUS_BASE + node, "can_mask": 0x7FF, "extended": False}


def _ids() -> dict[int, tuple[FrameKind, int]]:
    """Kind and node of every standard ID of this bus: function code << 7 | node id."""
    ids: dict[int, tuple[FrameKind, int]] = {}
    for arbitration_id in range(0x800):
        function, node = arbitration_id >> 7, arbitration_id & 0x7F
        for kind, base in _BASES.items():
            if function == base >> 7 and 1 <= node <= NODES:
                ids[arbitration_id] = kind, node
    return ids


_IDS = _ids()


def node_of(arbitration_id: int) -> tuple[FrameKind, int]:
    """Kind and node of a standard ID of this bus (function code << 7 | node id), else FrameError unknown_id."""
    found = _IDS.get(arbitration_id)
    if found is None:
        raise FrameError("unknown_id", f"0x{arbitration_id:X} is no WheelCommand or DriverStatus ID")
    return found


def _frame(kind: FrameKind, node: int, data: bytes) -> can.Message:
    """The frame of node's ``kind`` with the data bytes ``data`` and their checksum."""
    if not 1 <= node <= NODES:
        raise ValueError(f"node: {node} is not in 1..{NODES}")
    fid = _BASES[kind] + node
    frame = bytearray(data)
    frame[CHECKSUM_BYTE] = _checksum(fid, frame)
    return can.Message(arbitration_id=fid, data=frame, is_extended_id=False, dlc=DLC)


def _forces(f1: float, f2: float) -> tuple[float, float]:
    """Both forces clipped to +-FORCE_MAX, as Python floats (min(max(f, -top), top), its comparisons written out)."""
    if math.isnan(f1) or math.isnan(f2):
        raise ValueError(f"forces must not be NaN: f1={f1}, f2={f2}")
    top = _force_range()[1]
    low = -top
    return (low if f1 < low else top if f1 > top else float(f1)), (low if f2 < low else top if f2 > top else float(f2))


def encode_command(cmd: WheelCommand) -> can.Message:
    """The WheelCommand frame (forces clipped to +-FORCE_MAX, step mod 65536, alive mod 16); ValueError on NaN."""
    return command_frame(cmd.node, cmd.f1, cmd.f2, cmd.step, cmd.alive, cmd.enable)


@functools.cache
def _command_packer() -> Callable[[float, float, int, int, int], int]:
    """WheelCommand's codec for its forces, Step, Alive and Enable (the Checksum's bits 0 until _frame sets them)."""
    return codec("command").packer(("F1", "F2", "Step", "Alive", "Enable"))


def command_frame(node: int, f1: float, f2: float, step: int, alive: int, enable: bool) -> can.Message:
    """:func:`encode_command` of the fields, without building a WheelCommand (an agent sends one every step).

    The same bytes as encoding the dict of its signals (the codec's packer, tests/test_can_frames.py).
    """
    f1, f2 = _forces(f1, f2)
    word = _command_packer()(f1, f2, step % 65536, alive % 16, 1 if enable else 0)
    return _frame("command", node, word.to_bytes(DLC, "little"))


def encode_status(st: DriverStatus) -> can.Message:
    """The DriverStatus frame (forces clipped to +-FORCE_MAX, step mod 4096, alive mod 16); ValueError on NaN."""
    return status_frame(st.node, st.f1, st.f2, st.step, st.alive, int(st.faults))


@functools.cache
def _fault_flags(bits: int) -> dict[str, int]:
    return {name: int(bits & bit != 0) for bit, name in _FAULT_SIGNALS}


@functools.cache
def _status_packers() -> tuple[Callable[[float, float, int, int], int], Callable[..., int]]:
    """DriverStatus's codec for its forces, Step and Alive, and for its fault signals."""
    status = codec("status")
    return status.packer(("F1Applied", "F2Applied", "Step", "Alive")), status.packer(tuple(_fault_flags(0)))


@functools.cache
def _status_fault_bits(bits: int) -> int:
    """The fault signals' bits of a DriverStatus frame for Fault bits ``bits``."""
    return _status_packers()[1](*_fault_flags(bits).values())


def status_frame(node: int, f1: float, f2: float, step: int, alive: int, faults: int) -> can.Message:
    """:func:`encode_status` of the fields, without building a DriverStatus (the plant sends one per robot and step).

    The same bytes as encoding the dict of its signals: the fault signals' bits are kept per value.
    """
    f1, f2 = _forces(f1, f2)
    word = _status_packers()[0](f1, f2, step % 4096, alive % 16) | _status_fault_bits(faults & 0xFF)
    return _frame("status", node, word.to_bytes(DLC, "little"))


def _frame_data(msg: can.Message) -> tuple[FrameKind, int, bytes]:
    """Kind, node and data bytes of a frame of this bus, its checksum not yet checked."""
    if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
        raise FrameError("frame_type", f"0x{msg.arbitration_id:X}: not a classic standard data frame")
    kind, node = node_of(msg.arbitration_id)
    data = bytes(msg.data or b"")
    if msg.dlc != DLC or len(data) != DLC:
        raise FrameError("dlc", f"0x{msg.arbitration_id:X}: DLC {msg.dlc} with {len(data)} data bytes, expected {DLC}")
    return kind, node, data


def _signals(msg: can.Message) -> tuple[FrameKind, int, dict[str, float | int]]:
    """Kind, node and signal values of a frame of this bus, its checksum not yet checked."""
    kind, node, data = _frame_data(msg)
    return kind, node, codec(kind).decode(data)


@functools.cache
def _command_unpacker() -> Callable[[bytes], tuple[float | int, ...]]:
    """WheelCommand's codec for F1, F2, Step, Alive, Enable and Checksum, in that order."""
    return codec("command").unpacker(("F1", "F2", "Step", "Alive", "Enable", "Checksum"))


def _check(msg: can.Message, checksum: float | int, data: bytes) -> None:
    """FrameError checksum unless the frame's Checksum signal is the CRC of its ID and data."""
    if checksum != _checksum(msg.arbitration_id, data):
        raise FrameError("checksum", f"0x{msg.arbitration_id:X}: checksum 0x{int(checksum):02X} does not match")


def decode_frame(msg: can.Message) -> WheelCommand | DriverStatus:
    """The command or status a frame carries; FrameError (unknown_id, dlc, checksum, frame_type) for anything else."""
    kind, node, data = _frame_data(msg)
    if kind == "command":  # the plant's drivers decode one per robot and step: its fields without a dict
        f1, f2, step, alive, enable, checksum = _command_unpacker()(data)
        _check(msg, checksum, data)
        return WheelCommand(node, f1, f2, int(step), int(alive), bool(enable))
    v = codec(kind).decode(data)
    _check(msg, v["Checksum"], data)
    faults = Fault(sum(bit for bit, name in _FAULT_SIGNALS if v[name]))
    return DriverStatus(node, v["F1Applied"], v["F2Applied"], int(v["Step"]), int(v["Alive"]), faults)


def describe_frame(msg: can.Message) -> tuple[str, dict[str, float]]:
    """DBC message name and signal values of a frame, checksum unchecked, for recordings; ("", {}) if not of this bus."""
    try:
        kind, node, values = _signals(msg)
    except FrameError:
        return "", {}
    return f"{_MESSAGES[kind]}_{node}", {name: float(v) for name, v in values.items()}


def frame_flags(msg: can.Message) -> int:
    """A python-can message's kind (extended id, remote frame, error frame) as FLAG_* bits."""
    return ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
            | (FLAG_ERROR if msg.is_error_frame else 0))


def frame_bits(dlc: int = DLC, extended: bool = False) -> tuple[int, int]:
    """Bits a classic CAN data frame occupies incl. the 3-bit interframe space: unstuffed and worst-case stuffed."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"dlc: {dlc} is not in 0..8")
    arbitration = 11 + 1 + 1 + 18 + 1 if extended else 11 + 1  # ID (+ SRR, IDE, ID extension), RTR
    control = 1 + 1 + 4  # IDE and r0 (extended: r1 and r0), DLC
    stuffable = 1 + arbitration + control + 8 * dlc + 15  # SOF through the CRC sequence
    fixed = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, interframe space
    return stuffable + fixed, stuffable + fixed + (stuffable - 1) // 4


def bus_load(frames_per_second: float, bitrate: int, dlc: int = DLC) -> tuple[float, float]:
    """Share of a bus that standard frames take at a rate: best (unstuffed) and worst (stuffed) case."""
    best, worst = frame_bits(dlc)
    return frames_per_second * best / bitrate, frames_per_second * worst / bitrate


if __name__ == "__main__":
    print(write_dbc())
