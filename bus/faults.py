"""Fault injection at the sender, as the scenario's ``[faults]`` table declares it, each fault said as a FaultEvent.

Zenoh rules act on the messages a process publishes: the plant's ``perception`` and
``truth``, an agent's ``control`` (each telemetry batch, robot/<id>/controls, is one message) and
``status``. ``drop`` sends nothing but uses up the
message's sequence number (the recorder sees the gap), ``duplicate`` sends it twice with
one number, ``delay`` sends it ``delay`` + U(0, ``jitter``) s (wall time) later and
``reorder`` holds it ``delay`` s while the messages after it go out (one held at a time
per key, so with probability 1 every other message is overtaken). CAN rules act on an
agent's WheelCommand frames: ``drop``, ``corrupt`` (one byte flipped after encoding: the
checksum catches it), ``stale_alive`` (the previous frame's alive counter again),
``wrong_dlc`` (data cut to DLC 0..7); ``flood`` is the plant sending unrelated frames
(``flood_id``, DLC 8) at ``load`` of the bitrate while the window is open (``robots`` and
``probability`` do not apply to it, nor ``robots`` to ``truth``).

Windows [start, end) are in run time, the step time of the message or frame, so a
lockstep run injects the same faults every time; ``probability`` is drawn per message
from one RNG per rule, seeded with ``faults.seed``, the process and the rule's index.
A process with no rule for what it sends gets no :class:`Injector` and its send paths
stay as they are. Every injected fault is published on ``faults/<source>`` within
FLUSH_PERIOD; several of one kind in one step become one event with their ``count``.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import random
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import can
import msgpack
import zenoh

from . import schemas
from .can_frames import DLC, decode_frame, encode_command, frame_bits
from .keys import Keys
from .publisher import NumberedPublisher
from .scenario import CanFault, Scenario, ZenohFault

log = logging.getLogger("formation.faults")

KeyKind = Literal["perception", "control", "status", "truth"]
FLOOD_TICK = 0.005  # s between the flood thread's bursts
FLUSH_PERIOD = 0.05  # s a FaultLog gathers events before it publishes them


def stalls_lockstep(sc: Scenario) -> str | None:
    """Why the scenario's faults would hold a lockstep step forever without a lockstep timeout, else None.

    Windows are in run time, which stands still while the plant waits: a perception dropped,
    or a command spoiled, with probability 1 is dropped or spoiled again each time it is sent again.
    """
    lossy = [f"faults.zenoh[{i}] {f.action}" for i, f in enumerate(sc.faults.zenoh)
             if f.action == "drop" and "perception" in f.keys and f.probability >= 1.0]
    lossy += [f"faults.can[{i}] {f.action}" for i, f in enumerate(sc.faults.can)
              if f.action != "flood" and f.probability >= 1.0]
    if not lossy:
        return None
    return (f"{', '.join(lossy)} would hold a lockstep step forever (its window is in run time, which waits "
            "with the step): give --lockstep-timeout S to go on without the lost commands")


def _applies(robots: list[int], robot: int | None) -> bool:
    """Whether a rule's robot list covers ``robot`` (None: a message of no one robot, e.g. the truth)."""
    return robot is None or not robots or robot in robots


def _draw(rule: ZenohFault | CanFault, rng: random.Random) -> bool:
    return rule.probability >= 1.0 or rng.random() < rule.probability


@dataclass
class _Pending:
    """Faults of one kind in one step, not yet published."""

    t: float
    targets: list[str] = field(default_factory=list)
    details: list[str] = field(default_factory=list)
    count: int = 0


class FaultLog:
    """The FaultEvents of one process on ``faults/<source>``, sent every FLUSH_PERIOD; a step's faults of one
    kind become one event."""

    def __init__(self, session: zenoh.Session, keys: Keys, source: str) -> None:
        self.source = source
        self._pub = NumberedPublisher(session, keys.faults(source))
        self._lock = threading.Lock()
        self._pending: dict[tuple[int, str], _Pending] = {}
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self.counts: Counter[str] = Counter()

    def note(self, t: float, step: int, kind: str, target: str, detail: str = "", count: int = 1) -> None:
        """Record ``count`` messages or frames hit by a fault of ``kind`` at run time ``t`` (step ``step``)."""
        with self._lock:
            self.counts[kind] += count
            p = self._pending.setdefault((step, kind), _Pending(t))
            if target not in p.targets:
                p.targets.append(target)
            if detail and len(p.details) < 3:
                p.details.append(detail)
            p.count += count
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="fault-log", daemon=True)
                self._thread.start()
        self._wake.set()

    def _run(self) -> None:
        while not self._closing.is_set():
            self._wake.wait()
            self._closing.wait(FLUSH_PERIOD)  # what else this moment brings goes into the same events
            self._wake.clear()
            self._publish()

    def _publish(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        for (step, kind), p in sorted(pending.items()):
            more = p.count - len(p.details)
            detail = "; ".join(p.details) + (f"; +{more} more" if p.details and more > 0 else "")
            self._pub.put(schemas.encode(schemas.FaultEvent(t=p.t, step=step, source=self.source, kind=kind,
                                                            target=",".join(p.targets), detail=detail,
                                                            count=p.count)))

    def close(self) -> None:
        """Publish what is pending and withdraw the publisher."""
        self._closing.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
        self._publish()
        self._pub.undeclare()


class _Entry:
    """A message to send later with the sequence number it was given when it was published."""

    __slots__ = ("pub", "payload", "seq", "sent")

    def __init__(self, pub: NumberedPublisher, payload: bytes, seq: int) -> None:
        self.pub, self.payload, self.seq, self.sent = pub, payload, seq, False


class _Later:
    """Sends delayed and held messages from one thread when they are due; ``close`` sends the rest at once."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, _Entry]] = []
        self._order = itertools.count()
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    def send(self, wait: float, pub: NumberedPublisher, payload: bytes, seq: int) -> _Entry:
        """Send ``payload`` numbered ``seq`` on ``pub`` ``wait`` s from now."""
        entry = _Entry(pub, payload, seq)
        with self._cond:
            if self._closed:
                self._put(entry)
                return entry
            heapq.heappush(self._heap, (time.monotonic() + wait, next(self._order), entry))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="fault-later", daemon=True)
                self._thread.start()
            self._cond.notify()
        return entry

    @staticmethod
    def _put(entry: _Entry) -> None:
        try:
            entry.pub.put_numbered(entry.payload, entry.seq)
        except zenoh.ZError as err:  # the session is closing: the message is lost like any other
            log.warning("faults: a delayed message on %s was not sent: %s", entry.pub.key, err)
        entry.sent = True

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cond.wait(self._heap[0][0] - time.monotonic() if self._heap else None)
                if self._closed:
                    return
                entry = heapq.heappop(self._heap)[2]
            self._put(entry)

    def close(self) -> None:
        """Stop the thread and send every message still waiting, in due order."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join()
        while self._heap:
            self._put(heapq.heappop(self._heap)[2])


class ZenohFaults:
    """The Zenoh rules of one process: which message of (key kind, robot, run time) gets which fault."""

    def __init__(self, rules: list[tuple[int, ZenohFault]], source: str, seed: int, log: FaultLog, dt: float) -> None:
        self._rules = [(rule, random.Random(f"{seed}:{source}:zenoh:{i}")) for i, rule in rules]
        self.log = log
        self.dt = dt
        self.later = _Later()

    def covers(self, kind: KeyKind, robot: int | None) -> bool:
        """Whether any rule may ever hit messages of this key kind and robot."""
        return any(kind in rule.keys and _applies(rule.robots, robot) for rule, _ in self._rules)

    def decide(self, kind: KeyKind, robot: int | None, t: float) -> tuple[ZenohFault, random.Random] | None:
        """The rule (and its RNG) that hits a message at run time ``t``, the first whose draw succeeds; None: none."""
        for rule, rng in self._rules:
            if kind in rule.keys and rule.start <= t < rule.end and _applies(rule.robots, robot) and _draw(rule, rng):
                return rule, rng
        return None

    def wrap(self, pub: NumberedPublisher, kind: KeyKind, robot: int | None, topic: str
             ) -> NumberedPublisher | FaultyPublisher:
        """``pub`` itself if no rule may hit it, else a FaultyPublisher around it."""
        return FaultyPublisher(pub, kind, robot, topic, self) if self.covers(kind, robot) else pub


class FaultyPublisher:
    """A NumberedPublisher whose messages go through the Zenoh rules of its key kind and robot."""

    def __init__(self, pub: NumberedPublisher, kind: KeyKind, robot: int | None, topic: str,
                 faults: ZenohFaults) -> None:
        self.key = pub.key
        self._pub, self._kind, self._robot, self._topic, self._faults = pub, kind, robot, topic, faults
        self._held: _Entry | None = None

    def _stamp(self, payload: bytes) -> tuple[float, int]:
        """Run time and step of a message: its ``t`` and ``step`` (status: step x dt; a batch: its first record's)."""
        msg = msgpack.unpackb(payload, raw=False)
        if "controls" in msg:
            msg = msg["controls"][0]
        step = int(msg.get("step", 0))
        return float(msg.get("t", step * self._faults.dt)), step

    def put(self, payload: bytes, count: int = 1) -> None:
        """Publish ``payload`` (a batch of ``count`` records) with the next sequence number, or do what a rule says."""
        t, step = self._stamp(payload)
        hit = self._faults.decide(self._kind, self._robot, t)
        if hit is None:
            self._pub.put(payload, count)
            return
        rule, rng = hit
        seq = self._pub.take(count)
        detail = f"seq {seq}"
        if rule.action == "duplicate":
            self._pub.put_numbered(payload, seq)
            self._pub.put_numbered(payload, seq)
        elif rule.action == "delay":
            wait = rule.delay + (rng.uniform(0.0, rule.jitter) if rule.jitter else 0.0)
            self._faults.later.send(wait, self._pub, payload, seq)
            detail += f" {wait * 1e3:.1f} ms late"
        elif rule.action == "reorder":
            if self._held is not None and not self._held.sent:
                self._pub.put_numbered(payload, seq)  # it overtakes the one held: not a fault itself
                return
            self._held = self._faults.later.send(rule.delay, self._pub, payload, seq)
            detail += f" held {rule.delay * 1e3:.1f} ms"
        self._faults.log.note(t, step, f"zenoh.{rule.action}", self._topic, detail)

    def undeclare(self) -> None:
        """Withdraw the publisher (its delayed messages went out with the Injector's close)."""
        self._pub.undeclare()


class CanFaults:
    """The WheelCommand rules of one agent: which frame of run time t is dropped or spoiled, and how."""

    def __init__(self, rules: list[tuple[int, CanFault]], source: str, seed: int, log: FaultLog) -> None:
        self._rules = [(rule, random.Random(f"{seed}:{source}:can:{i}")) for i, rule in rules]
        self.log = log

    def apply(self, frame: can.Message, alive: int, t: float, step: int) -> tuple[can.Message | None, int]:
        """What to send instead of ``frame`` (alive counter ``alive``, answering ``step`` at run time ``t``;
        None: nothing) and the alive counter the agent goes on from (stale_alive: the previous one, it stalls)."""
        hit = next(((r, rng) for r, rng in self._rules if r.start <= t < r.end and _draw(r, rng)), None)
        if hit is None:
            return frame, alive
        rule, rng = hit
        out: can.Message | None = None
        detail = ""
        if rule.action == "corrupt":
            data = bytearray(frame.data)
            i, mask = rng.randrange(DLC), rng.randrange(1, 256)
            data[i] ^= mask
            out = can.Message(arbitration_id=frame.arbitration_id, data=data, is_extended_id=False, dlc=DLC)
            detail = f"byte {i} ^ 0x{mask:02X}"
        elif rule.action == "stale_alive":
            alive = (alive - 1) % 16
            out = encode_command(replace(decode_frame(frame), alive=alive))
            detail = f"alive {alive} again"
        elif rule.action == "wrong_dlc":
            dlc = rng.randrange(DLC)
            out = can.Message(arbitration_id=frame.arbitration_id, data=frame.data[:dlc], is_extended_id=False,
                              dlc=dlc)
            detail = f"DLC {dlc}"
        self.log.note(t, step, f"can.{rule.action}", f"0x{frame.arbitration_id:03X}", detail)
        return out, alive


class Flood:
    """The plant's flood: frames of ``flood_id`` on the bus at ``load`` of the bitrate while a window is open."""

    def __init__(self, rules: list[CanFault], bus: can.BusABC, bitrate: int,
                 clock: Callable[[], tuple[float, int]], log: FaultLog) -> None:
        best, worst = frame_bits(DLC)
        self._rules = [(rule, rule.load * bitrate * 2 / (best + worst)) for rule in rules]  # frames per second
        self._bus, self._clock, self.log = bus, clock, log
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="can-flood", daemon=True)

    def start(self) -> None:
        """Begin watching the windows."""
        self._thread.start()

    def _run(self) -> None:
        owed = [0.0] * len(self._rules)
        last = time.monotonic()
        while not self._stop.wait(FLOOD_TICK):
            now = time.monotonic()
            elapsed, last = now - last, now
            t, step = self._clock()
            for i, (rule, rate) in enumerate(self._rules):
                if not rule.start <= t < rule.end:
                    owed[i] = 0.0
                    continue
                owed[i] += rate * elapsed
                n, owed[i] = int(owed[i]), owed[i] - int(owed[i])
                for _ in range(n):
                    frame = can.Message(arbitration_id=rule.flood_id, data=(self.sent % 2**64).to_bytes(8, "little"),
                                        is_extended_id=False, dlc=DLC)
                    try:
                        self._bus.send(frame)
                    except (can.CanError, ValueError) as err:
                        log.warning("faults: flood frame not sent: %s", err)
                        break
                    self.sent += 1
                if n:
                    self.log.note(t, step, "can.flood", f"0x{rule.flood_id:03X}", f"{rate:.0f} frames/s", count=n)

    def stop(self) -> None:
        """Stop flooding (before the bus shuts down)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


class Injector:
    """What one process injects (its Zenoh rules, its CAN rules or flood) and the FaultLog that says so."""

    def __init__(self, sc: Scenario, source: str, session: zenoh.Session, keys: Keys,
                 zenoh_rules: list[tuple[int, ZenohFault]], can_rules: list[tuple[int, CanFault]]) -> None:
        """Rules come with their index in the scenario's lists, which seeds their RNGs."""
        self.log = FaultLog(session, keys, source)
        self.keys = keys
        self.zenoh = ZenohFaults(zenoh_rules, source, sc.faults.seed, self.log, sc.dt) if zenoh_rules else None
        spoil = [(i, r) for i, r in can_rules if r.action != "flood"]
        self.can = CanFaults(spoil, source, sc.faults.seed, self.log) if spoil else None
        self._floods = [r for _, r in can_rules if r.action == "flood"]
        self.flood: Flood | None = None

    @classmethod
    def for_plant(cls, sc: Scenario, session: zenoh.Session, keys: Keys) -> Injector | None:
        """The plant's injector (perception and truth rules, floods), None if the scenario has none."""
        zr = [(i, r) for i, r in enumerate(sc.faults.zenoh) if {"perception", "truth"} & set(r.keys)]
        cr = [(i, r) for i, r in enumerate(sc.faults.can) if r.action == "flood"]
        return cls(sc, "plant", session, keys, zr, cr) if zr or cr else None

    @classmethod
    def for_agent(cls, sc: Scenario, robot: int, session: zenoh.Session, keys: Keys) -> Injector | None:
        """Agent ``robot``'s injector (its control, status and WheelCommand rules), None if it has none."""
        zr = [(i, r) for i, r in enumerate(sc.faults.zenoh)
              if {"control", "status"} & set(r.keys) and _applies(r.robots, robot)]
        cr = [(i, r) for i, r in enumerate(sc.faults.can) if r.action != "flood" and _applies(r.robots, robot)]
        return cls(sc, f"agent/{robot}", session, keys, zr, cr) if zr or cr else None

    def wrap(self, pub: NumberedPublisher, kind: KeyKind, robot: int | None = None
             ) -> NumberedPublisher | FaultyPublisher:
        """``pub``, or a FaultyPublisher if a Zenoh rule may hit its messages."""
        return pub if self.zenoh is None else self.zenoh.wrap(pub, kind, robot, self.keys.topic(pub.key))

    def start_flood(self, bus: can.BusABC, bitrate: int, clock: Callable[[], tuple[float, int]]) -> None:
        """Start the flood thread on ``bus`` if there are flood rules; ``clock`` gives run time and step."""
        if self._floods:
            self.flood = Flood(self._floods, bus, bitrate, clock, self.log)
            self.flood.start()

    def stop_flood(self) -> int:
        """Stop flooding; return the frames the flood sent."""
        if self.flood is None:
            return 0
        self.flood.stop()
        return self.flood.sent

    def close(self) -> None:
        """Stop the flood, send every delayed message, publish the pending events (before the session closes)."""
        self.stop_flood()
        if self.zenoh is not None:
            self.zenoh.later.close()
        self.log.close()

    undeclare = close  # the plant releases it with its other handles
