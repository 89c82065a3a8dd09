"""The recorder process: every Zenoh message of a run and every CAN frame, into one MCAP file.

Zenoh messages keep their msgpack payload; their topic is the key without
``formation/<run>/`` (the topics ``formation sim`` records), log time is the receive time
(when the writer takes the message from its subscription) and publish time the sender's
Zenoh timestamp. One thread does all the work: it takes in turn what waits in the
subscriptions' queues (held by Zenoh: no Python callback thread per subscription), on the
CAN bus and from the metadata queries, and sleeps 1 ms when nothing does. What is derived
from what came is made once the run is over, not while it needs the CPU, and written before
the file is finished, so a finished file has every channel (``formation recover`` makes
them for a recorder that was killed): CAN frames are recorded live as they came, in one
``formation.CanCapture`` per pass on ``capture/can/<channel>``, and decoded through the DBC
into ``can/<channel>`` (formation.CanFrame) afterwards (bus.can_capture); the Foxglove views
(``viz/``, bus.foxglove) are derived from the plant truths, spooled meanwhile (bus.spool).
Every message is checked as every receiver checks it (bus.checks: size, schema, ids,
lengths, steps, sequence number); one that fails is counted by kind and kept as it came
on the ``quarantine`` channel (schemas.Quarantined), so nothing sent is lost and nothing
sent can end the recording. The recording ends when the plant reports the run finished (after a short drain) or on
SIGTERM/Ctrl-C.
"""

from __future__ import annotations

import gc
import json
import logging
from collections import deque
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import msgspec
import zenoh

from . import checks, schemas
from .can_bus import open_can_bus
from .can_capture import CaptureSpool, capture, capture_topic, drain_frames, view_topic
from .can_frames import BAUDRATE, bus_load, database
from .foxglove import FoxgloveViz, TruthSpool
from .keys import Keys
from .meta import METADATA_PREFIX, InfoServer, ask, config_json, describe
from .rejections import Rejections
from .recording import CONFIG_ATTACHMENT, TRUTH_TOPIC, Recorder
from .session import ZenohOptions, fetch_scenario, open_session
from .zenoh_can import ZenohCanBus

log = logging.getLogger("formation.recorder")
RCVBUF = 8 << 20
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux; Python does not export it
# Samples a subscription holds for the writer; when full, Zenoh waits (back-pressure, nothing dropped).
SUBSCRIPTION_CAPACITY = 1 << 16
BATCH = 256  # most items taken from one source in one pass
IDLE_SLEEP = 0.001  # s the writer sleeps when nothing waits
MAX_ROUTES = 4096  # keys whose topic and type the writer remembers
QUARANTINE_TOPIC = "quarantine"  # refused messages, as they came (schemas.Quarantined)
# Truths whose derived channels a recorder stopped by SIGTERM or Ctrl-C still writes (15 s of a run at 5 ms: for
# 5 robots about 1 s, 0.6 s of it decoding their 30,000 CAN frames): a stop must be quick. Beyond, the file is
# finished without them and ``formation recover`` adds them.
VIEWS_ON_STOP = 3000

# Which schema each recorded topic carries, by the last element of its key.
_BY_SUFFIX: dict[str, type[schemas.Message]] = {
    "perception": schemas.Perception,
    "control": schemas.Control,
    "controls": schemas.ControlBatch,  # written as one robot/<id>/control per entry
    "status": schemas.AgentStatus,
    "truth": schemas.WorldState,
    "stats": schemas.PlantStats,
}


def schema_of(topic: str) -> type[schemas.Message] | None:
    """The message type of a recorded topic, or None for keys that are not data (CAN transport)."""
    if topic.startswith(("can/", "alive/")) or topic == "scenario":
        return None
    if topic == "plant/status":
        return schemas.PlantStatus
    if topic.startswith("faults/"):
        return schemas.FaultEvent
    return _BY_SUFFIX.get(topic.rsplit("/", 1)[-1])


@dataclass
class RecorderOptions:
    """What the recorder needs for a run."""

    run: str
    out: Path
    zenoh: ZenohOptions
    can: str = "auto"
    bitrate: int = BAUDRATE  # of the CAN bus: the Zenoh transport's emulated wire, the bus-load figures
    drain: float = 0.5
    boot_timeout: float = 60.0
    scenario_digest: str | None = None  # take only the plant's scenario with this sha256 (Scenario.digest)
    views_on_stop: int = VIEWS_ON_STOP  # stopped by a signal, the most truths whose views are still written
    metadata: dict[str, str] = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)


def _ns(ts: zenoh.Timestamp | None, fallback: int) -> int:
    if ts is None:
        return fallback
    return ts.get_time_as_ntp64().as_nanos()  # not get_time(): a datetime per message, and microseconds only


class RecorderNode:
    """Subscribes to the whole run and writes it; ``run()`` returns when the file is finalized."""

    def __init__(self, opts: RecorderOptions) -> None:
        self.opts = opts
        self.keys = Keys(opts.run)
        self._q: deque[tuple] = deque()  # the processes' descriptions, from the threads that ask for them
        self.finished = False  # the plant reported the run finished or stopped (only the writer sets and reads it)
        self.counts: dict[str, int] = {}
        self.rejections = Rejections(log, "recorder: messages")
        self._truths: TruthSpool | None = None
        self._captures: CaptureSpool | None = None
        self._routes: dict[str, tuple[str, type[schemas.Message] | None]] = {}  # key -> topic, message type
        self.gaps: dict[str, int] = {}
        self.first_seq: dict[str, int] = {}
        self.reordered: dict[str, int] = {}
        self._last_seq: dict[str, int] = {}
        self.processes: dict[tuple[str, str], dict[str, str]] = {}
        self.described: dict[str, dict[str, str]] = {}
        self._session: zenoh.Session | None = None
        self.can_errors = 0
        self.limits: checks.Limits | None = None  # the run's, once its scenario is known
        self.max_processes = 16
        self.quarantined = 0
        self._can_bus: can.BusABC | None = None  # the CAN bus and channel _drain reads, for _summarise
        self._can_channel = ""
        self._can_span = (0, 0)  # receive times (ns) of the first and last CAN frame recorded
        self._cpu_start: float | None = None  # process CPU time at the plant's first "running" status
        self.cpu_s: float | None = None  # CPU seconds from the plant's "running" to its "finished" (all threads)
        self.views_cpu_s = 0.0  # CPU seconds the Foxglove views took after the run
        self.views = "none"  # written, skipped (and why) or none (no truth recorded)

    def _item(self, sample: zenoh.Sample) -> tuple:
        """A Zenoh sample as the writer's item; its log time is now, when the writer takes it."""
        recv = time.time_ns()
        att = sample.attachment
        return ("zenoh", str(sample.key_expr), sample.payload.to_bytes(), recv,
                (_ns(sample.timestamp, recv), None if att is None else att.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        """A process came alive: ask who it is (off the Zenoh callback thread, which must not block)."""
        if sample.kind != zenoh.SampleKind.PUT or self._session is None:
            return
        role, name = str(sample.key_expr).rsplit("/", 2)[-2:]
        if (role, name) in self.processes:
            return
        if len(self.processes) >= self.max_processes:  # a flood of tokens must not start a thread each
            self.rejections.reject("too_many_processes", f"token {role}/{name}: {len(self.processes)} known already")
            return
        self.processes[(role, name)] = {}
        session = self._session

        def ask_it() -> None:
            info = ask(session, self.keys.info(role, name))
            if info is not None:
                self._q.append(("meta", f"{role}/{name}", info, time.time_ns(), None))

        threading.Thread(target=ask_it, name=f"ask-{role}-{name}", daemon=True).start()

    def _drain(self, rec: Recorder, subs: list[zenoh.Subscriber], bus: can.BusABC, channel: str) -> int:
        """Write what waits on the subscriptions, the CAN bus and the metadata queue; return how many.

        At most BATCH from each source per pass, so a flood on one cannot hold back the others.
        """
        n = 0
        for sub in subs:
            for _ in range(BATCH):
                sample = sub.try_recv()
                if sample is None:
                    break
                self._take(rec, self._item(sample))
                n += 1
        try:
            frames = drain_frames(bus, BATCH)
        except can.CanError as err:  # a bus error must not end the recording of everything else
            frames = []
            self.can_errors += 1
            if self.can_errors == 1:
                log.error("recorder: CAN receive failed: %s (further failures are counted)", err)
        if frames:
            now = time.time_ns()
            self._can_span = (self._can_span[0] or now, now)
            self._take(rec, ("can", channel, frames, now, None))
            n += len(frames)
        q = self._q
        while q:
            self._take(rec, q.popleft())
            n += 1
        return n

    def run(self) -> int:
        """Record until the run ends; return a process exit code."""
        o = self.opts
        session = bus = None
        try:
            log.info("recorder: starting in run %s, connecting to %s", o.run, ", ".join(o.zenoh.connect))
            try:
                self._session = session = open_session(o.zenoh, o.stop)
            except InterruptedError:  # SIGTERM or Ctrl-C while connecting: no run, no file
                log.info("recorder: stopped while connecting")
                return 0
            me = describe("recorder", "recorder", options=o, zenoh_options=o.zenoh, output=str(o.out))
            info = InfoServer(session, self.keys, "recorder", "recorder", me)
            try:
                sc = fetch_scenario(session, self.keys, o.boot_timeout, o.stop, o.scenario_digest)
            except TimeoutError as err:
                log.error("recorder: %s", err)
                return 2
            except InterruptedError:  # SIGTERM or Ctrl-C before the plant answered: no run, no file
                log.info("recorder: stopped while waiting for the plant's scenario")
                return 0
            self.limits = checks.Limits.of(sc)
            self.max_processes = sc.n + 16  # plant, recorder, agents and a few tools
            subs = [session.declare_subscriber(key, zenoh.handlers.FifoChannel(SUBSCRIPTION_CAPACITY))
                    for key in self.keys.recorded]
            self.processes[("recorder", "recorder")] = me
            alive = session.liveliness().declare_subscriber(self.keys.alive_all, self._on_alive, history=True)
            # Polled: no Python thread woken per frame (15 % of the recorder's CPU), its wire on the senders' clock.
            bus, transport = open_can_bus(o.can, run=o.run, zenoh_options=o.zenoh, session=session, bitrate=o.bitrate,
                                          polled="record")
            info.update(can=transport)
            self._q.append(("meta", "recorder/recorder", info.info, time.time_ns(), None))
            channel = str(getattr(bus, "channel", None) or "can")
            self._can_bus, self._can_channel = bus, channel
            sock = getattr(bus, "socket", None)
            if sock is not None:  # SocketCAN: room for seconds of frames while the writer is busy
                try:  # beyond net.core.rmem_max needs CAP_NET_ADMIN
                    sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RCVBUF)
                except OSError:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
            database()  # parse the DBC before the plant starts on this token, not at the first frame
            token = session.liveliness().declare_token(self.keys.alive("recorder", "recorder"))
            meta = {"mode": "distributed", "run": o.run, "can": transport, **o.metadata}
            log.info("recorder: run %s -> %s (CAN %s)", o.run, o.out, transport)
            gc.collect()
            gc.freeze()  # what boot made is never scanned again (a full collection of it: tens of ms)
            with Recorder(o.out, sc, metadata=meta) as rec:
                self._truths, self._captures = TruthSpool(), CaptureSpool()
                quiet_since = None
                while not o.stop.is_set():  # checked in busy passes too: SIGTERM ends even a flood
                    if self._drain(rec, subs, bus, channel):
                        quiet_since = None
                        continue
                    rec.maybe_flush()
                    if self.finished:
                        quiet_since = quiet_since or time.monotonic()
                        if time.monotonic() - quiet_since > o.drain:
                            break
                    time.sleep(IDLE_SLEEP)
                last = time.monotonic() + o.drain  # stopped: what already waits, not a stream without end
                while self._drain(rec, subs, bus, channel) and time.monotonic() < last:
                    pass
                self._write_views(rec, sc)
                self._summarise(rec)
            for sub in subs:
                sub.undeclare()
            alive.undeclare()
            info.undeclare()
            token.undeclare()
            log.info("recorder: wrote %d messages (%s); %s", sum(self.counts.values()),
                     ", ".join(f"{k} {v}" for k, v in sorted(self.rejections.counts.items())) or "none invalid",
                     ", ".join(f"{t}: {n} missing" for t, n in sorted(self.gaps.items()) if n)
                     or "no sequence gaps")
            if self.can_errors:
                log.error("recorder: %d CAN receive failures", self.can_errors)
            return 0
        finally:
            for spool in (self._truths, self._captures):
                if spool is not None:
                    spool.close()
            if bus is not None:
                bus.shutdown()
            if session is not None:
                session.close()

    def _write_views(self, rec: Recorder, sc) -> None:
        """The channels derived from what was recorded, written after the run: decoded CAN frames, Foxglove views."""
        truths, captures = self._truths, self._captures
        n_truths = truths.count if truths is not None else 0
        n_captures = captures.count if captures is not None else 0
        if not n_truths and not n_captures:
            return
        if self.opts.stop.is_set() and n_truths > self.opts.views_on_stop:
            self.views = f"skipped: stopped by a signal after {n_truths} truths; formation recover adds them"
            log.warning("recorder: stopped: the decoded CAN frames and the Foxglove views of %d truths are not "
                        "written, so that the file is finished at once; `formation recover %s -o FILE` writes a "
                        "copy with them", n_truths, self.opts.out)
            return
        self.views = "written"
        t0, cpu0 = time.monotonic(), time.process_time()
        if captures is not None and n_captures:
            try:
                frames = captures.write_view(rec)
            except Exception as err:  # noqa: BLE001 - the captures are recorded; only their view is missing
                self.rejections.reject("can_view", f"{type(err).__name__}: {err}")
            else:
                log.info("recorder: %d CAN frames decoded in %.2f s", frames, time.monotonic() - t0)
        if truths is not None and n_truths:
            t1 = time.monotonic()
            viz = FoxgloveViz(sc, rec)
            try:
                truths.write_views(viz)
            except Exception as err:  # noqa: BLE001 - the truths are recorded; only their views are missing
                self.rejections.reject("viz", f"{type(err).__name__}: {err}")
            log.info("recorder: Foxglove views of %d truths written in %.2f s", n_truths, time.monotonic() - t1)
        self.views_cpu_s = time.process_time() - cpu0

    def _count(self, topic: str, seq: int, n: int = 1) -> None:
        """Track the publisher's numbering of ``topic`` (``n`` records from ``seq`` on): gaps are records sent
        but never received."""
        last = self._last_seq.get(topic)
        if last is None:
            self.first_seq[topic] = seq
            self.gaps.setdefault(topic, 0)
        elif seq > last + 1:
            self.gaps[topic] = self.gaps.get(topic, 0) + seq - last - 1
        elif seq <= last:
            self.reordered[topic] = self.reordered.get(topic, 0) + 1
            return
        self._last_seq[topic] = seq + n - 1

    def _write_controls(self, rec: Recorder, topic: str, batch: schemas.ControlBatch, recv_ns: int,
                        seq: int | None) -> None:
        """A telemetry batch as the per-step ``robot/<id>/control`` messages a reader expects.

        Each keeps its own publish time (when the agent computed it) and sequence number (the
        batch's is its first entry's); the log time is the batch's receipt.
        """
        single = topic[:-1]  # robot/<id>/controls -> robot/<id>/control
        n = len(batch.controls)
        if seq is not None:
            self._count(single, seq, n)
        for k, (control, stamp) in enumerate(zip(batch.controls, batch.stamps)):
            rec.write_encoded(single, schemas.Control, schemas.encode(control), recv_ns, stamp,
                              None if seq is None else seq + k)
        self.counts[single] = self.counts.get(single, 0) + n

    def _summarise(self, rec: Recorder) -> None:
        """What the recorder saw of the publishers' numbering, and every process's description."""
        loads = self._can_loads()
        rec.add_metadata("recorder", {
            "received": json.dumps(self.counts, sort_keys=True),
            "gaps": json.dumps(self.gaps, sort_keys=True),
            "first_sequence": json.dumps(self.first_seq, sort_keys=True),
            "reordered": json.dumps(self.reordered, sort_keys=True),
            "invalid": json.dumps(self.rejections.as_dict(), sort_keys=True),
            "can_errors": str(self.can_errors),
            "quarantined": str(self.quarantined),
            "can": json.dumps([msgspec.to_builtins(load) for load in loads]),
            "cpu_s": "" if self.cpu_s is None else f"{self.cpu_s:.3f}",
            "views_cpu_s": f"{self.views_cpu_s:.3f}",
            "views": self.views,
        })
        for load in loads:
            log.info("recorder: CAN %s: %d frames recorded, at most %.3f s after they were sent", load.channel,
                     load.frames, getattr(self._can_bus, "lag_max", 0.0))
            if (note := load.losses()) is not None:
                log.warning("recorder: %s", note)
        rec.add_attachment(CONFIG_ATTACHMENT, "application/json", config_json(self.described))

    def _take(self, rec: Recorder, item: tuple) -> None:
        """Write one item; whatever goes wrong with it is counted and the recording goes on."""
        try:
            self._write(rec, item)
        except Exception as err:  # noqa: BLE001 - one message must never end the recording of the run
            self.rejections.reject("internal", f"{item[0]} {item[1]}: {type(err).__name__}: {err}")
            if item[0] == "zenoh":
                kind, where, data, recv_ns, (pub_ns, att) = item
                self._quarantine(rec, where, schemas.MessageError("internal", f"{type(err).__name__}: {err}"),
                                 data, att, recv_ns, pub_ns)

    def _quarantine(self, rec: Recorder, key: str, err: schemas.MessageError, data: bytes, att: bytes | None,
                    recv_ns: int, pub_ns: int) -> None:
        """Keep a refused message on the ``quarantine`` channel, as it came (its first QUARANTINE_KEEP bytes)."""
        self.rejections.reject(err.kind, f"{key}: {err.detail}")
        q = schemas.Quarantined(key=key, kind=err.kind, detail=err.detail[:1000], size=len(data),
                                attachment=(att or b"")[:64], payload=data[:schemas.QUARANTINE_KEEP])
        rec.write_encoded(QUARANTINE_TOPIC, schemas.Quarantined, schemas.encode(q), recv_ns, pub_ns)
        self.quarantined += 1

    def _can_loads(self) -> list[schemas.ChannelLoad]:
        """The recorder's view of its CAN channel: frames recorded and what its bus dropped (docs/can.md)."""
        bus = self._can_bus
        if bus is None:
            return []
        frames = self.counts.get(view_topic(self._can_channel), 0)
        span = (self._can_span[1] - self._can_span[0]) / 1e9
        rate = (frames - 1) / span if span > 0 else 0.0
        bitrate = int(getattr(bus, "bitrate", None) or BAUDRATE)
        lo, hi = bus_load(rate, bitrate)
        counts = getattr(bus, "counts", dict)()  # the Zenoh transport's; other buses count nothing
        return [schemas.ChannelLoad(
            channel=self._can_channel, transport=(f"Zenoh transport on {bus.key}" if isinstance(bus, ZenohCanBus)
                                                  else str(getattr(bus, "channel_info", "") or type(bus).__name__)),
            bitrate=bitrate, frames=frames, frames_per_s=rate, load_min=lo, load_max=hi, receiver="recorder",
            received=counts.get("received", frames), dropped_overload=counts.get("dropped_overload", 0),
            dropped_queue_full=counts.get("dropped_queue_full", 0), malformed=counts.get("malformed", 0))]

    def _write(self, rec: Recorder, item: tuple) -> None:
        kind, where, data, recv_ns, extra = item
        if kind == "meta":
            self.described[where] = data
            rec.add_metadata(METADATA_PREFIX + where, data)
            return
        if kind == "can":  # a pass's frames: as they came now, their decoded view after the run
            payload = schemas.encode(capture(where, data))
            rec.write_encoded(capture_topic(where), schemas.CanCapture, payload, recv_ns)
            if self._captures is not None:
                self._captures.add(recv_ns, payload)
            topic = view_topic(where)
            self.counts[topic] = self.counts.get(topic, 0) + len(data)
            return
        else:
            pub_ns, att = extra
            route = self._routes.get(where)
            if route is None:
                topic = self.keys.topic(where)
                route = (topic, schema_of(topic))
                if len(self._routes) < MAX_ROUTES:  # a flood of made-up keys must not grow it
                    self._routes[where] = route
            topic, cls = route
            try:
                if cls is None:
                    raise schemas.MessageError("unknown_key", f"no message of this project is published on {topic}")
                seq = checks.sequence(att)
                lim = self.limits
                assert lim is not None  # subscribed only once the scenario is known
                msg = checks.receive(data, cls, lim, topic=topic)
                if cls is schemas.ControlBatch and seq is not None:
                    checks.records_fit(seq, len(msg.controls))  # before any of them is written
            except schemas.MessageError as err:
                self._quarantine(rec, where, err, data, att, recv_ns, pub_ns)
                return
            if cls is schemas.ControlBatch:
                self._write_controls(rec, topic, msg, recv_ns, seq)
                return
            if seq is not None:
                self._count(topic, seq)
            rec.write_encoded(topic, cls, data, recv_ns, pub_ns, seq)
            if cls is schemas.PlantStatus:
                if msg.state == "running" and self._cpu_start is None:
                    self._cpu_start = time.process_time()
                elif msg.state in ("finished", "stopped"):
                    self.finished = True
                    if self._cpu_start is not None and self.cpu_s is None:
                        self.cpu_s = time.process_time() - self._cpu_start
            if topic == TRUTH_TOPIC and self._truths is not None:
                self._truths.add(recv_ns, data)
        self.counts[topic] = self.counts.get(topic, 0) + 1
