"""``formation bench``: the performance suite, every figure next to a baseline measured in the same run.

The machines this runs on are small and shared, so an absolute figure says little on its
own; each one is measured together with a baseline of the same kind, in the same run, on
the same machine, and the ratio is the result. The items (``--only``):

- ``lockstep``: simulated steps/s of ``formation run --mode lockstep`` for N agents (the
  plant's PlantStats) against the bare round trip of the same transport: one Zenoh put
  fanned out to N subscriber processes, each answering with one message and one CAN frame
  (ZenohCanBus), no controller (:func:`bare_driver`, :func:`echo`). Three pairs of bare and
  runtime runs alternate per N (one with ``--quick``) and the figures are their medians: the
  bare round trip's own CPU per step moves by a quarter between runs here.
- ``realtime``: per-robot latency perception publish -> command receipt (p50/p99/max) and
  the share of missed 5 ms deadlines of ``--mode realtime`` runs, against the same bare
  round trip paced at 200 Hz.
- ``live``: missed deadlines of realtime runs of 5 agents with ``--live`` and a client
  subscribed to every channel, against the same runs without, alternating; the live view's
  CPU per step against the whole run's.
- ``recording``: messages/s the recorder sustains with nothing lost (a flood of numbered
  perceptions) against a bare subscriber that only counts them, and the recorder's CPU
  share during a realtime run with the largest N.
- ``scale``: ``formation sim`` of lattice formations of 100, 1,000 and 10,000 robots with
  a finite sensing radius, nothing recorded: steps/s and peak RSS, one subprocess per N,
  against a bare numpy pass over the same robots and edges; the exponent of cost in N;
  a cProfile excerpt of the largest N.
- ``can``: frames/s through the Zenoh CAN transport against python-can's ``virtual`` bus
  in the same process, through ``vcan`` inside user-mode Linux (optional), and the bus
  load of each configuration at 500 kbit/s and 1 Mbit/s.

The helpers that run in subprocesses are ``python -m formation.tools.bench _scale|_can|
_echo|_bare|_flood|_count ...``; each prints one JSON line. Zenoh sessions all go through
bus.session (loopback endpoints, no scouting, no gossip).
"""

from __future__ import annotations

import json
import os
import platform
import queue
import resource
import secrets
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .signals import stop_on_signals

ITEMS = ("lockstep", "realtime", "live", "recording", "scale", "can")
SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "lattice.toml"
DT = 0.005
LOCKSTEP_PAIRS = 3             # lockstep: bare and runtime runs, alternating, per fleet size (--quick: 1)
LOCKSTEP_CPU_GOAL = 2.0        # whole-run CPU per lockstep step, x the bare round trip's, 5 agents (issue 15)
LOCKSTEP_CPU_GOAL_LARGE = 2.5  # the same for 10 and 20 agents
REALTIME_P99_GOAL = 2.5        # realtime 5 agents: p99 latency, x the bare round trip's p99
PING_BYTES = 160      # about a perception of one robot with a few neighbours, msgpack
CHANNEL = "can0"


# -- results ---------------------------------------------------------------------------------

@dataclass
class Figure:
    """One measured figure with the baseline it is judged against (same run, same machine)."""

    item: str
    name: str
    value: float | None
    unit: str
    baseline_name: str
    baseline: float | None
    ratio: float | None = None          # value / baseline (or as ``ratio_is`` says)
    ratio_is: str = "value / baseline"
    goal: str | None = None
    met: bool | None = None
    detail: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.ratio is None and self.value is not None and self.baseline:
            self.ratio = self.value / self.baseline


@dataclass
class BenchOptions:
    """What one ``formation bench`` run measures and where it writes."""

    only: tuple[str, ...] = ITEMS
    quick: bool = False
    output: Path = Path("bench.json")
    sizes: tuple[int, ...] | None = None     # scale: fleet sizes
    agents: tuple[int, ...] | None = None    # lockstep/realtime: agent counts
    vcan: bool | None = None                 # can: also vcan in UML (default: not with --quick)
    profile: bool = False                    # also cProfile a lockstep plant and agent
    keep: Path | None = None                 # keep the distributed runs' directories here


def parse_list(text: str | None, name: str) -> tuple[int, ...] | None:
    """``"5,10,20"`` as (5, 10, 20); ValueError naming ``name`` otherwise."""
    if text is None:
        return None
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--{name}: expected numbers separated by commas, got {text!r}") from None
    if not values or min(values) < 1:
        raise ValueError(f"--{name}: expected positive numbers, got {text!r}")
    return values


def parse_only(text: str | None) -> tuple[str, ...]:
    """The items named in ``--only`` (default all), in suite order."""
    if not text:
        return ITEMS
    names = {t.strip() for t in text.split(",") if t.strip()}
    bad = sorted(names - set(ITEMS))
    if bad:
        raise ValueError(f"--only: unknown item(s) {', '.join(bad)}; choose from {', '.join(ITEMS)}")
    return tuple(i for i in ITEMS if i in names)


def _percentiles(values_ms: list[float]) -> tuple[float | None, float | None, float | None]:
    if not values_ms:
        return None, None, None
    p50, p99, top = np.percentile(np.asarray(values_ms), [50, 99, 100])
    return float(p50), float(p99), float(top)


def cpu_per_step(cpu_s: dict[str, float | None], steps: int) -> dict[str, float]:
    """CPU ms per step by role (agent-N and echo-N summed as agents/echoes), and in all."""
    out: dict[str, float] = {}
    for name, sec in cpu_s.items():
        if sec is None:
            continue
        role = "agents" if name.startswith("agent-") else "echoes" if name.startswith("echo-") else name
        out[role] = out.get(role, 0.0) + 1e3 * sec / max(1, steps)
    out["total"] = sum(out.values())
    return out


def _python(*args: str) -> list[str]:
    return [sys.executable, "-m", "formation.tools.bench", *args]


def _json_line(text: str) -> dict:
    """The last JSON object line a helper printed."""
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"helper printed no result: {text[-500:]}")


# -- process helpers ---------------------------------------------------------------------------

class Children:
    """Subprocesses of one measurement, each with a log; all stopped on exit, by their pid."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, argv: list[str], stdout: int | None = None) -> subprocess.Popen:
        """Start ``argv`` with stderr (and stdout unless piped) in ``<logs>/<name>.log``."""
        self.logs.mkdir(parents=True, exist_ok=True)
        log = open(self.logs / f"{name}.log", "wb")
        proc = subprocess.Popen(argv, stdout=stdout if stdout is not None else log, stderr=log,
                                stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        log.close()
        self.procs.append((name, proc))
        return proc

    def stop(self, grace: float = 3.0) -> None:
        """SIGTERM the ones still running, SIGKILL what is left after ``grace`` seconds."""
        for _, p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for _, p in self.procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def tail(self, name: str, lines: int = 12) -> str:
        """The end of a child's log."""
        try:
            return "\n".join((self.logs / f"{name}.log").read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a live process, from /proc (None once it is gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuSampler:
    """CPU time of a run's processes between two marks (the plant's running and finished states)."""

    def __init__(self, pids: Callable[[], dict[str, int]]) -> None:
        self.pids = pids
        self.start: dict[str, float] | None = None
        self.end: dict[str, float] | None = None
        self.t_start = self.t_end = 0.0

    def _now(self) -> dict[str, float]:
        return {name: cpu for name, pid in self.pids().items() if (cpu := cpu_seconds(pid)) is not None}

    def on_state(self, state: str) -> None:
        """Mark on the plant's first ``running`` status and on its end."""
        if state == "running" and self.start is None:
            self.start, self.t_start = self._now(), time.monotonic()
        elif state in ("finished", "stopped") and self.start is not None and self.end is None:
            self.end, self.t_end = self._now(), time.monotonic()

    def used(self) -> dict[str, float]:
        """CPU seconds per process between the marks."""
        if self.start is None or self.end is None:
            return {}
        return {k: self.end[k] - self.start.get(k, 0.0) for k in self.end}


def _median_by_key(rows: list[dict[str, float]]) -> dict[str, float]:
    """Per key, the median over the rows that have it (CPU per step by process over repeated runs)."""
    keys = dict.fromkeys(k for row in rows for k in row)
    return {k: float(np.median([row[k] for row in rows if k in row])) for k in keys}


# -- the bare round trip: echo processes and the driver -----------------------------------------

def _ping_key(run: str) -> str:
    return f"formation/{run}/bench/ping"


def bitrate_for(n: int) -> int:
    """The CAN bitrate of the runs with n agents, the bare ones too: 500 kbit/s up to 5, else classic CAN's 1 Mbit/s.

    10 robots' commands and drivers' status frames at 200 Hz are 4,000 frames/s, 89-108 % of a
    500 kbit/s bus: no software could keep such a run's deadlines (formation run warns of it).
    """
    return 500_000 if n <= 5 else 1_000_000


def echo(connect: str, run: str, rid: int, bitrate: int = 500_000) -> int:
    """An agent without a controller: every ping is answered with one message and one CAN frame."""
    import can

    from ..bus.keys import Keys
    from ..bus.publisher import NumberedPublisher
    from ..bus.session import client_options, open_session
    from ..bus.zenoh_can import ZenohCanBus

    stop = threading.Event()
    stop_on_signals(stop, [signal.SIGTERM])
    keys = Keys(run)
    session = open_session(client_options(connect, timeout=60.0))
    bus = ZenohCanBus(CHANNEL, run=run, session=session, receive=False, bitrate=bitrate)  # as the agent's
    inbox: queue.Queue[bytes] = queue.Queue()
    sub = session.declare_subscriber(_ping_key(run), lambda s: inbox.put(s.payload.to_bytes()))
    pong = NumberedPublisher(session, f"{keys.root}/bench/pong/{rid}")
    token = session.liveliness().declare_token(keys.alive("agent", rid))
    cpu0 = None
    try:
        while not stop.is_set():
            try:
                payload = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            while not inbox.empty():  # as the agent does: act on the newest only
                payload = inbox.get_nowait()
            if payload == b"stop":
                break
            step = struct.unpack_from("<I", payload)[0]
            if cpu0 is None and step == 0:
                cpu0 = time.process_time()
            bus.send(can.Message(arbitration_id=0x200 + rid, is_extended_id=False,
                                 data=struct.pack("<IHH", step, rid, 0)))
            pong.put(payload[:16])
    finally:
        cpu = time.process_time() - cpu0 if cpu0 is not None else None
        token.undeclare()
        sub.undeclare()
        bus.shutdown()
        session.close()
    print(json.dumps({"echo": rid, "cpu_s": cpu}), flush=True)
    return 0


def bare_driver(listen: str, run: str, robots: int, steps: int, mode: str, dt: float = DT,
                timeout: float = 1.0, boot_timeout: float = 120.0, bitrate: int = 500_000) -> dict:
    """The plant without a world: put one ping per step, collect N CAN frames; timing as the plant's."""
    from ..bus.keys import Keys
    from ..bus.session import open_session, router_options
    from ..bus.zenoh_can import ZenohCanBus
    from ..bus.can_frames import command_filter

    import zenoh

    keys = Keys(run)
    session = open_session(router_options(listen))
    bus = ZenohCanBus(CHANNEL, run=run, session=session, bitrate=bitrate,
                      can_filters=[command_filter(i) for i in range(1, robots + 1)])
    ping = session.declare_publisher(_ping_key(run), congestion_control=zenoh.CongestionControl.BLOCK)
    cond = threading.Condition()
    got: dict[int, set[int]] = {}
    published: dict[int, float] = {}
    latency: list[list[float]] = [[] for _ in range(robots)]
    stop = threading.Event()

    def reader() -> None:
        while not stop.is_set():
            frame = bus.recv(timeout=0.05)
            if frame is None:
                continue
            now = time.monotonic()
            step, rid = struct.unpack_from("<IH", bytes(frame.data))
            with cond:
                seen = got.setdefault(step, set())
                if rid not in seen and 1 <= rid <= robots:
                    seen.add(rid)
                    if step in published:
                        latency[rid - 1].append((now - published[step]) * 1e3)
                    cond.notify_all()

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    pad = b"\0" * (PING_BYTES - 4)
    try:
        deadline = time.monotonic() + boot_timeout
        while len(list(session.liveliness().get(keys.alive_all, timeout=1.0))) < robots:
            if time.monotonic() > deadline:
                raise TimeoutError(f"not all {robots} echo processes came up within {boot_timeout:.0f} s")
            time.sleep(0.1)
        warm = 0xFFFF_FFFF
        while True:  # until every echo's subscription and frames flow
            ping.put(struct.pack("<I", warm) + pad)
            with cond:
                cond.wait_for(lambda: len(got.get(warm, ())) == robots, timeout=0.3)
                if len(got.get(warm, ())) == robots:
                    break
            if time.monotonic() > deadline:
                raise TimeoutError("the echo processes do not answer")
        first = time.time()  # the first round trip through every echo: the bare start-up ends here
        timeouts = missed = 0
        cpu0 = time.process_time()
        t0 = time.monotonic()
        for k in range(steps):
            if mode == "lockstep":
                with cond:
                    published[k] = time.monotonic()
                ping.put(struct.pack("<I", k) + pad)
                with cond:
                    if not cond.wait_for(lambda: len(got.get(k, ())) == robots, timeout=timeout):
                        timeouts += robots - len(got.get(k, ()))
            else:
                left = t0 + k * dt - time.monotonic()
                if left > 0:
                    time.sleep(left)
                with cond:
                    if k > 0:
                        missed += robots - len(got.get(k - 1, ()))
                    published[k] = time.monotonic()
                ping.put(struct.pack("<I", k) + pad)
        if mode != "lockstep":
            time.sleep(dt)
            with cond:
                missed += robots - len(got.get(steps - 1, ()))
        wall = time.monotonic() - t0
        cpu = time.process_time() - cpu0
        ping.put(b"stop")
        time.sleep(0.2)
    finally:
        stop.set()
        thread.join(timeout=1.0)
        bus.shutdown()
        session.close()
    per_robot = [_percentiles(lat) for lat in latency]
    return {"mode": mode, "robots": robots, "steps": steps, "wall_s": wall, "steps_per_s": steps / wall,
            "timeouts": timeouts, "missed": missed, "cpu_s": {"driver": cpu}, "first_round_trip": first,
            "latency_ms": [{"p50": a, "p99": b, "max": c} for a, b, c in per_robot]}


# -- the recorder flood ----------------------------------------------------------------------

def flood(listen: str, run: str, messages: int, robots: int, listener: str, boot_timeout: float = 60.0) -> dict:
    """A plant stand-in that serves a scenario and publishes ``messages`` numbered perceptions as fast as it can."""
    from ..bus import schemas
    from ..bus.keys import Keys
    from ..bus.publisher import NumberedPublisher
    from ..bus.scenario import read_scenario
    from ..bus.session import open_session, router_options

    keys = Keys(run)
    sc, _ = read_scenario(SCENARIO, [f"formation.lattice.count={robots}"])
    session = open_session(router_options(listen))
    scenario_json = json.dumps(sc.to_dict()).encode()
    q = session.declare_queryable(keys.scenario, lambda query: query.reply(keys.scenario, scenario_json))
    pubs = [NumberedPublisher(session, keys.perception(i + 1)) for i in range(robots)]
    status = NumberedPublisher(session, keys.plant_status)
    payloads = [schemas.encode(schemas.Perception(
        step=0, t=0.0, id=i + 1, state=schemas.RobotState(1.0 * i, 2.0, 0.1, 0.2, 0.3),
        neighbours=[schemas.Point((i + d) % robots + 1, 1.0 * d, 2.0) for d in (1, 2, 3, 4)], obstacles=[]))
        for i in range(robots)]
    token_key = keys.alive(listener, listener)
    deadline = time.monotonic() + boot_timeout
    while not list(session.liveliness().get(token_key, timeout=1.0)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {listener} came up within {boot_timeout:.0f} s")
        time.sleep(0.1)
    time.sleep(0.3)
    start = time.time()
    for k in range(messages):
        pubs[k % robots].put(payloads[k % robots])
    end = time.time()
    for _ in range(3):
        status.put(schemas.encode(schemas.PlantStatus(state="finished", mode="lockstep", step=0, steps=0, t=0.0,
                                                      live_agents=[])))
        time.sleep(0.05)
    while list(session.liveliness().get(token_key, timeout=1.0)) and time.monotonic() < deadline + 600:
        time.sleep(0.1)  # stay the router until the listener is done
    q.undeclare()
    session.close()
    return {"messages": messages, "start": start, "end": end, "publish_rate": messages / (end - start)}


def count(connect: str, run: str, messages: int) -> dict:
    """The bare listener: subscribe to the whole run and count numbered messages, no decode, no file."""
    from ..bus.keys import Keys
    from ..bus.publisher import sequence_of
    from ..bus.session import client_options, open_session

    keys = Keys(run)
    session = open_session(client_options(connect, timeout=60.0))
    done = threading.Event()
    state = {"n": 0, "gaps": 0, "last": None}
    last_seq: dict[str, int] = {}
    perception = "/perception"

    def on_sample(sample) -> None:
        key = str(sample.key_expr)
        if key == keys.plant_status:  # the flood is over: whatever is missing by now is lost
            threading.Timer(2.0, done.set).start()
        if not key.endswith(perception):
            return
        seq = sequence_of(sample)
        prev = last_seq.get(key)
        if prev is not None and seq is not None and seq > prev + 1:
            state["gaps"] += seq - prev - 1
        if seq is not None:
            last_seq[key] = seq
        state["n"] += 1
        if state["n"] >= messages:
            state["last"] = time.time()
            done.set()

    sub = session.declare_subscriber(keys.everything, on_sample)
    token = session.liveliness().declare_token(keys.alive("counter", "counter"))
    done.wait(timeout=600)
    token.undeclare()
    sub.undeclare()
    session.close()
    return {"received": state["n"], "gaps": state["gaps"], "last": state["last"]}


# -- CAN frames/s ----------------------------------------------------------------------------

def can_rate(kind: str, frames: int) -> dict:
    """Frames/s from one bus to another of the same kind in this process (zenoh, virtual, socketcan:IFACE)."""
    import can

    from ..bus.session import client_options, open_session, router_options
    from ..bus.zenoh_can import ZenohCanBus
    from .launcher import free_port

    sessions = []
    if kind == "zenoh":
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        run = f"bench-{secrets.token_hex(3)}"
        router = open_session(router_options(endpoint))
        a_s, b_s = (open_session(client_options(endpoint, timeout=10.0)) for _ in range(2))
        sessions = [a_s, b_s, router]
        tx = ZenohCanBus(CHANNEL, run=run, session=a_s, can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF,
                                                                       "extended": False}])
        rx = ZenohCanBus(CHANNEL, run=run, session=b_s, rx_queue_size=frames + 10)
    elif kind == "virtual":
        channel = f"bench-{secrets.token_hex(3)}"
        tx = can.Bus(interface="virtual", channel=channel)
        rx = can.Bus(interface="virtual", channel=channel)
    elif kind.startswith("socketcan:"):
        iface = kind.partition(":")[2]
        tx = can.Bus(interface="socketcan", channel=iface)
        rx = can.Bus(interface="socketcan", channel=iface)
    else:
        raise ValueError(f"unknown CAN kind {kind!r}")
    received = 0
    last = [0.0]
    done = threading.Event()

    def reader() -> None:
        nonlocal received
        while received < frames and not done.is_set():
            msg = rx.recv(timeout=0.5)
            if msg is None:
                continue
            if msg.arbitration_id == 0x201:
                received += 1
                last[0] = time.perf_counter()

    try:
        # A first frame proves the path (a Zenoh subscription must have reached the sender).
        probe = can.Message(arbitration_id=0x202, is_extended_id=False, data=b"\0" * 8)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            tx.send(probe)
            if rx.recv(timeout=0.2) is not None:
                break
        while rx.recv(timeout=0.05) is not None:
            pass
        thread = threading.Thread(target=reader, daemon=True)
        thread.start()
        msg = can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(range(8)))
        t0 = time.perf_counter()
        for _ in range(frames):
            tx.send(msg)
        sent = time.perf_counter()
        thread.join(timeout=60)
        done.set()
        wall = (last[0] or time.perf_counter()) - t0
    finally:
        tx.shutdown()
        rx.shutdown()
        for s in sessions:
            s.close()
    return {"kind": kind, "frames": frames, "received": received, "wall_s": wall,
            "send_s": sent - t0, "frames_per_s": received / wall if wall > 0 else None,
            "dropped": getattr(rx, "dropped", 0)}


def codec_rate(frames: int) -> dict:
    """Encode + decode of WheelCommand and DriverStatus signal values per second: the DBC-derived codec and cantools."""
    from ..bus.can_frames import COMMAND_BASE, STATUS_BASE, codec, database

    db = database()
    cases = []
    for kind, fid in (("command", COMMAND_BASE + 1), ("status", STATUS_BASE + 1)):
        message = db.get_message_by_frame_id(fid)
        values = {s.name: (0.0 if s.scale != 1 else 0) for s in message.signals}
        values.update({"F1": 1.234, "F2": -0.5} if kind == "command" else {"F1Applied": 1.234, "F2Applied": -0.5})
        cases.append((codec(kind), message, values))
    out = {}
    for name in ("codec", "cantools"):
        t0 = time.perf_counter()
        for _ in range(frames // 2):
            for c, message, values in cases:
                if name == "codec":
                    c.decode(c.encode(values))
                else:
                    message.decode(message.encode(values, padding=False, strict=False), decode_choices=False)
        wall = time.perf_counter() - t0
        out[name] = (frames // 2) * 2 / wall
    return out


# -- in-process scale ---------------------------------------------------------------------------

def lattice_scenario(robots: int, steps: int, kind: str = "square"):
    """The shipped lattice scenario with ``robots`` robots, ``steps`` steps long."""
    from ..bus.scenario import read_scenario

    sc, _ = read_scenario(SCENARIO, [f"formation.lattice.count={robots}", f"formation.lattice.kind=\"{kind}\"",
                                     f"duration={steps * DT!r}"])
    return sc


def bare_pass(pos: np.ndarray, i: np.ndarray, j: np.ndarray, steps: int, dt: float = DT) -> float:
    """Steps/s of the least any numpy step must do for these robots and edges: gather, distance, force, sum, update."""
    n = len(pos)
    state = np.zeros((n, 5))
    state[:, :2] = pos
    d0 = np.ones(len(i))
    t0 = time.perf_counter()
    for _ in range(steps):
        x, y = state[:, 0].copy(), state[:, 1].copy()
        dx, dy = x.take(j) - x.take(i), y.take(j) - y.take(i)
        dist = np.sqrt(dx * dx + dy * dy)
        f = np.tanh(dist - d0) / dist
        fx = np.bincount(i, weights=f * dx, minlength=n)
        fy = np.bincount(i, weights=f * dy, minlength=n)
        state[:, 3] += dt * np.sqrt(fx * fx + fy * fy)
        state[:, :2] += (dt * 1e-3) * np.stack([fx, fy], axis=1)
    return steps / (time.perf_counter() - t0)


def _maxrss_mb() -> float:
    """Peak resident set size of this process so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rss_mb() -> float:
    """Resident set size of this process now, MB."""
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def scale_run(robots: int, steps: int, repeats: int = 3, profile_steps: int = 0) -> dict:
    """In this (fresh) process: steps/s and peak RSS of ``formation sim`` with nothing recorded, and the bare pass.

    ``repeats`` runs of ``steps`` steps each, alternating with the bare pass of the same
    length, so that both see the same moments of a shared machine; the medians count.
    """
    from ..bus.can_frames import database
    from ..plant.world import World
    from .sim import run_sim

    import tracemalloc

    database()
    sc = lattice_scenario(robots, steps)
    run_sim(lattice_scenario(robots, 2), None, record="none")  # warm: first-call costs out of the timing
    base_rss = _rss_mb()
    tracemalloc.start()  # what numpy and Python allocate during a short run (slower: not timed)
    run_sim(lattice_scenario(robots, 5), None, record="none")
    traced_peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    world = World(sc)
    p = world.sense()
    pos = world.state[:, :2].copy()
    sim_rates, bare_rates, walls, rebuilds = [], [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        final = run_sim(sc, None, record="none")
        walls.append(time.perf_counter() - t0)
        sim_rates.append((sc.steps + 1) / walls[-1])
        rebuilds.append(final.search.rebuilds)
        bare_rates.append(bare_pass(pos, p.nb_owner, p.nb_robot, sc.steps + 1))
    peak_rss = _maxrss_mb()
    out = {"robots": robots, "steps": sc.steps + 1, "repeats": repeats, "wall_s": float(np.median(walls)),
           "steps_per_s": float(np.median(sim_rates)), "steps_per_s_all": sim_rates,
           "bare_steps_per_s": float(np.median(bare_rates)), "bare_steps_per_s_all": bare_rates,
           "edges": int(len(p.nb_owner)), "rss_base_mb": base_rss, "rss_peak_mb": peak_rss,
           "traced_peak_mb": traced_peak,
           "neighbour_rebuilds": rebuilds[-1], "profile": None}
    if profile_steps:
        import cProfile
        import io
        import pstats

        prof = cProfile.Profile()
        small = lattice_scenario(robots, profile_steps)
        prof.enable()
        run_sim(small, None, record="none")
        prof.disable()
        text = io.StringIO()
        pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(14)
        out["profile"] = _trim_profile(text.getvalue())
    return out


def _trim_profile(text: str) -> str:
    """A pstats listing without its preamble, paths shortened to the package."""
    lines = text.splitlines()
    start = next((k for k, ln in enumerate(lines) if "ncalls" in ln), 0)
    keep = [ln.replace(str(Path(__file__).resolve().parent.parent) + "/", "")
            .replace(str(Path(np.__file__).resolve().parent.parent) + "/", "") for ln in lines[start:] if ln.strip()]
    head = next((ln.strip() for ln in lines if "function calls" in ln), "")
    return "\n".join([head, *keep])


def fit_exponent(n: list[int], seconds_per_step: list[float]) -> float | None:
    """b of cost ~ N^b, least squares in log-log (None with fewer than two sizes)."""
    if len(n) < 2:
        return None
    return float(np.polyfit(np.log(n), np.log(seconds_per_step), 1)[0])


# -- the suite -----------------------------------------------------------------------------------

ProgressFn = Callable[[str, str], None]   # (item, what is being done)


class Bench:
    """Runs the selected items; each adds its figures; ``result()`` is bench.json."""

    def __init__(self, opts: BenchOptions, progress: ProgressFn | None = None) -> None:
        self.opts = opts
        self.progress = progress or (lambda item, what: None)
        self.figures: list[Figure] = []
        self.extra: dict[str, dict] = {}
        self.errors: dict[str, str] = {}
        self.work = Path(tempfile.mkdtemp(prefix="formation-bench-")) if opts.keep is None else opts.keep
        self.work.mkdir(parents=True, exist_ok=True)
        self._realtime_runs: dict[int, dict] = {}
        self.load_before = os.getloadavg()

    # sizes -----------------------------------------------------------------------------

    @property
    def agents(self) -> tuple[int, ...]:
        """Agent counts of the distributed items; --quick leaves out 10 (no goal names it)."""
        return self.opts.agents or ((5, 20) if self.opts.quick else (5, 10, 20))

    @property
    def sizes(self) -> tuple[int, ...]:
        return self.opts.sizes or (100, 1000, 10000)

    def _steps(self, full: int, quick: int) -> int:
        return quick if self.opts.quick else full

    # items -----------------------------------------------------------------------------

    def run(self) -> dict:
        """Run every selected item (an item that fails is reported, the others still run)."""
        try:
            for item in self.opts.only:
                try:
                    getattr(self, f"item_{item}")()
                except Exception as err:  # one broken item must not hide the others' figures
                    self.errors[item] = f"{type(err).__name__}: {err}"
                self.progress(item, "done")
        finally:
            if self.opts.keep is None:
                shutil.rmtree(self.work, ignore_errors=True)
        return self.result()

    def item_scale(self) -> None:
        sizes = sorted(self.sizes)
        repeats = self._steps(5, 3)
        steps = {n: self._steps(*((400, 100) if n <= 100 else (200, 50) if n <= 1000 else (40, 10))) for n in sizes}
        runs = []
        for n in sizes:
            self.progress("scale", f"formation sim, {n} robots, {repeats} x {steps[n]} steps")
            prof = 20 if n == sizes[-1] else 0
            proc = subprocess.run(_python("_scale", str(n), str(steps[n]), str(repeats), str(prof)),
                                  capture_output=True, text=True, timeout=3600)
            if proc.returncode != 0:
                raise RuntimeError(f"scale {n}: {proc.stderr[-800:]}")
            runs.append(_json_line(proc.stdout))
        goals = {1000: 1000.0, 10000: 200.0}
        small = runs[0]
        for r in runs:
            n = r["robots"]
            goal = goals.get(n)
            self.figures.append(Figure(
                "scale", f"sim steps/s, {n} robots", r["steps_per_s"], "steps/s",
                "bare numpy pass, same robots and edges", r["bare_steps_per_s"],
                goal=f">= {goal:.0f} steps/s ({goal * DT:.0f}x real time)" if goal else None,
                met=(r["steps_per_s"] >= goal) if goal else None,
                detail={k: r[k] for k in ("steps", "repeats", "wall_s", "edges", "steps_per_s_all",
                                          "bare_steps_per_s_all", "neighbour_rebuilds")} | {
                    "real_time_factor": r["steps_per_s"] * DT}))
            per_robot = (1.0 / r["steps_per_s"]) / n
            per_robot_small = (1.0 / small["steps_per_s"]) / small["robots"]
            self.figures.append(Figure(
                "scale", f"cost per robot-step, {n} robots", per_robot * 1e6, "us",
                f"cost per robot-step, {small['robots']} robots", per_robot_small * 1e6))
            self.figures.append(Figure(
                "scale", f"peak RSS, {n} robots", r["rss_peak_mb"], "MB",
                "RSS after imports and a 2-step warm-up, same process", r["rss_base_mb"],
                detail={"increment_mb": r["rss_peak_mb"] - r["rss_base_mb"],
                        "traced_peak_mb": r["traced_peak_mb"], "dense_matrix_mb": 8.0 * n * n / 2**20}))
        ns = [r["robots"] for r in runs]
        b = fit_exponent(ns, [1.0 / r["steps_per_s"] for r in runs])
        b_bare = fit_exponent(ns, [1.0 / r["bare_steps_per_s"] for r in runs])
        if b is not None:
            self.figures.append(Figure("scale", f"cost exponent b (time/step ~ N^b), N = {ns[0]}..{ns[-1]}", b, "",
                                       "same fit of the bare numpy pass", b_bare,
                                       goal="<= ~1 (O(N log N) at most)", met=b < 1.2))
        if len(runs) > 2:  # the asymptotic growth, past the fixed per-step overhead of small fleets
            last = runs[-2:]
            b2 = fit_exponent([r["robots"] for r in last], [1.0 / r["steps_per_s"] for r in last])
            b2_bare = fit_exponent([r["robots"] for r in last], [1.0 / r["bare_steps_per_s"] for r in last])
            self.figures.append(Figure("scale", f"cost exponent b, N = {last[0]['robots']}..{last[1]['robots']}",
                                       b2, "", "same fit of the bare numpy pass", b2_bare,
                                       goal="<= ~1 (O(N log N) at most)", met=b2 is not None and b2 < 1.2))
        self.extra["scale"] = {"runs": runs, "profile": runs[-1].get("profile")}

    def _launch(self, n: int, mode: str, duration: float, tag: str, profile: bool = False,
                live: bool = False) -> dict:
        """One ``formation run`` of the lattice scenario with n agents; PlantStats and CPU of its processes.

        ``live``: with ``--live`` on a free port and a client subscribed to every channel (its counts in "live").
        """
        from ..bus.recording import STATS_TOPIC, TRUTH_TOPIC, Recording
        from ..bus.scenario import read_scenario
        from .launcher import Launcher, ProcessSpawn

        overrides = [f"formation.lattice.count={n}", f"duration={duration!r}"]
        sc, _ = read_scenario(SCENARIO, overrides)
        run_dir = self.work / f"{tag}-{mode}-{n}"
        launcher = Launcher(SCENARIO, sc, overrides, run_dir, mode=mode, can=f"zenoh:{CHANNEL}",
                            bitrate=bitrate_for(n))
        if profile:
            launcher.spawner = _ProfileSpawn(run_dir / "profiles", tuple(PROFILE_TARGETS))
        else:
            launcher.spawner = ProcessSpawn()
        sampler = CpuSampler(lambda: {c.name: c.proc.pid for c in launcher.children})
        client_stop, counts, client = threading.Event(), {}, None
        if live:
            from .live import subscribe_all

            launcher.serve_live("127.0.0.1", 0)
            client = threading.Thread(target=subscribe_all, args=(launcher.live_url, client_stop, counts),
                                      name="live-client", daemon=True)
        t0, started = time.monotonic(), time.time()
        try:
            launcher.start()
            if client is not None:
                client.start()
            launcher.supervise(lambda st: sampler.on_state(st.state))
        finally:
            client_stop.set()
            launcher.stop_all()
            if client is not None and client.is_alive():
                client.join(5)
        wall = time.monotonic() - t0
        stats = None
        recording = Recording(run_dir / "run.mcap")
        for r in recording.messages([STATS_TOPIC]):
            stats = r.message
        if stats is None:
            raise RuntimeError(f"{run_dir}: no plant/stats in the recording")
        first = next(iter(recording.raw_messages([TRUTH_TOPIC])), None)
        out = {"stats": stats, "cpu_s": sampler.used(), "cpu_wall_s": sampler.t_end - sampler.t_start,
               "wall_s": wall, "run_dir": str(run_dir),
               "startup_s": None if first is None else first[2].log_time / 1e9 - started, "live": counts}
        if profile:
            out["profiles"] = {name: _read_profile(path) for name, path in
                               sorted((p.stem, p) for p in (run_dir / "profiles").glob("*.prof"))}
        return out

    def _bare(self, n: int, mode: str, steps: int, tag: str = "bare") -> dict:
        """The bare round trip of the transport with n echo processes."""
        from .launcher import free_port

        run = f"bench-{secrets.token_hex(4)}"
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        kids = Children(self.work / f"{tag}-{mode}-{n}")
        started = time.time()
        try:
            bitrate = str(bitrate_for(n))
            driver = kids.start("driver", _python("_bare", endpoint, run, str(n), str(steps), mode, bitrate),
                                stdout=subprocess.PIPE)
            for i in range(1, n + 1):
                kids.start(f"echo-{i}", _python("_echo", endpoint, run, str(i), bitrate))
            out, _ = driver.communicate(timeout=600)
            if driver.returncode != 0:
                raise RuntimeError(f"bare {mode} {n}: driver failed:\n{kids.tail('driver')}")
            result = _json_line(out.decode())
            for _, p in kids.procs:
                p.wait(timeout=10)  # the echoes end on the driver's stop and print their CPU
        finally:
            kids.stop()
        for i in range(1, n + 1):
            try:
                result["cpu_s"][f"echo-{i}"] = _json_line(kids.tail(f"echo-{i}", 3))["cpu_s"]
            except (RuntimeError, ValueError, KeyError):
                pass
        result["startup_s"] = result["first_round_trip"] - started
        return result

    def item_lockstep(self) -> None:
        duration = self._steps(10.0, 1.0)
        rounds = int(round(duration / DT))
        pairs = self._steps(LOCKSTEP_PAIRS, 1)
        for n in self.agents:
            bares, runs = [], []
            for k in range(pairs):  # alternating: the machine's drift falls on both sides
                of = f" ({k + 1} of {pairs})" if pairs > 1 else ""
                self.progress("lockstep", f"bare round trip, {n} echo processes{of}")
                bares.append(self._bare(n, "lockstep", rounds, f"bare{k}"))
                self.progress("lockstep", f"formation run --mode lockstep, {n} agents{of}")
                runs.append(self._launch(n, "lockstep", duration, f"lockstep{k}"))
            stats = [run["stats"] for run in runs]
            rates = [st.steps / st.wall_s for st in stats]
            bare_rates = [bare["steps_per_s"] for bare in bares]
            cpus = [cpu_per_step(run["cpu_s"], st.steps) for run, st in zip(runs, stats)]
            bare_cpus = [cpu_per_step(bare["cpu_s"], bare["steps"]) for bare in bares]
            rate, bare_rate = float(np.median(rates)), float(np.median(bare_rates))
            cpu, bare_cpu = _median_by_key(cpus), _median_by_key(bare_cpus)
            self.figures.append(Figure(
                "lockstep", f"lockstep steps/s, {n} agents", rate, "steps/s",
                f"bare Zenoh put -> {n} echo processes -> message + CAN frame", bare_rate,
                goal=">= 0.5x bare" if n == 5 else None,
                met=rate >= 0.5 * bare_rate if n == 5 else None,
                detail={"timeouts": sum(r.timeouts for st in stats for r in st.robots),
                        "bare_timeouts": sum(bare["timeouts"] for bare in bares), "bitrate": bitrate_for(n),
                        "pairs": pairs, "steps_per_s_all": rates, "bare_steps_per_s_all": bare_rates,
                        "ratio_all": [a / b for a, b in zip(rates, bare_rates)],
                        "cpu_ms_per_step": cpu, "bare_cpu_ms_per_step": bare_cpu,
                        "wall_s": [st.wall_s for st in stats]}))
            limit = LOCKSTEP_CPU_GOAL if n <= 5 else LOCKSTEP_CPU_GOAL_LARGE
            self.figures.append(Figure(
                "lockstep", f"lockstep CPU per step, all processes, {n} agents", cpu["total"], "ms",
                "CPU per step of the bare round trip, all its processes", bare_cpu["total"],
                goal=f"<= {limit:g}x bare", met=cpu["total"] <= limit * bare_cpu["total"],
                detail={"by_process": cpu, "bare_by_process": bare_cpu, "pairs": pairs,
                        "total_all": [c["total"] for c in cpus], "bare_total_all": [c["total"] for c in bare_cpus],
                        "ratio_all": [a["total"] / b["total"] for a, b in zip(cpus, bare_cpus)],
                        "budget_x_bare": {"recorder": 0.4, "plant": 0.5, "one agent": 0.2}}))
            starts = [run["startup_s"] for run in runs if run["startup_s"] is not None]
            if starts:
                self.figures.append(Figure(
                    "lockstep", f"start-up, launcher to first step, {n} agents", float(np.median(starts)), "s",
                    f"bare: {n} echo processes and the driver started to their first round trip",
                    float(np.median([bare["startup_s"] for bare in bares])), ratio_is="value / baseline",
                    detail={"startup_s_all": starts, "bare_startup_s_all": [bare["startup_s"] for bare in bares]}))
        if self.opts.profile:  # a run of its own: profiling slows what it watches
            n = self.agents[0]
            self.progress("lockstep", f"formation run --mode lockstep, {n} agents, plant and agent 1 under cProfile")
            run = self._launch(n, "lockstep", duration, "profile", profile=True)
            st = run["stats"]
            self.extra["lockstep"] = {"profiled_steps_per_s": st.steps / st.wall_s, "profiles": run["profiles"]}

    def _realtime(self, n: int) -> dict:
        if n not in self._realtime_runs:
            duration = self._steps(60.0, 5.0)
            self.progress("realtime", f"formation run --mode realtime, {n} agents, {duration:g} s")
            self._realtime_runs[n] = self._launch(n, "realtime", duration, "realtime")
        return self._realtime_runs[n]

    def item_realtime(self) -> None:
        duration = self._steps(60.0, 5.0)
        for n in self.agents:
            self.progress("realtime", f"bare round trip at 200 Hz, {n} echo processes")
            bare = self._bare(n, "realtime", int(round(duration / DT)))
            run = self._realtime(n)
            st = run["stats"]
            robots = [r for r in st.robots if r.commands]
            p50 = float(np.median([r.latency_p50_ms for r in robots])) if robots else None
            p99 = max((r.latency_p99_ms for r in robots), default=None)
            top = max((r.latency_max_ms for r in robots), default=None)
            missed = sum(r.missed for r in st.robots)
            share = missed / max(1, n * st.steps)
            b_lat = [x for x in bare["latency_ms"] if x["p50"] is not None]
            b50 = float(np.median([x["p50"] for x in b_lat])) if b_lat else None
            b99 = max((x["p99"] for x in b_lat), default=None)
            bmax = max((x["max"] for x in b_lat), default=None)
            bshare = bare["missed"] / max(1, n * bare["steps"])
            lat_goal = f"<= {REALTIME_P99_GOAL:g}x bare p99" if n == 5 else None
            self.figures.append(Figure(
                "realtime", f"latency p50, {n} agents", p50, "ms", "bare round trip p50 at 200 Hz", b50))
            self.figures.append(Figure(
                "realtime", f"latency p99, {n} agents", p99, "ms", "bare round trip p99 at 200 Hz", b99,
                goal=lat_goal, met=(p99 <= REALTIME_P99_GOAL * b99) if lat_goal and p99 is not None and b99 else None,
                detail={"max_ms": top, "bare_max_ms": bmax, "late": sum(r.late for r in st.robots),
                        "overruns": st.overruns}))
            over = "over 60 s" if duration >= 60 else f"over 60 s (measured over {duration:g} s)"
            miss_goal = f"< 0.1 % missed {over}" if n == 5 else "< 1 % missed" if n == 10 else None
            self.figures.append(Figure(
                "realtime", f"missed 5 ms deadlines, {n} agents", share * 100, "%",
                "bare round trip missed at 200 Hz", bshare * 100,
                ratio=(share / bshare) if bshare else None,
                goal=miss_goal,
                met=(share < 0.001) if n == 5 else (share < 0.01) if n == 10 else None,
                detail={"missed": missed, "steps": st.steps, "bare_missed": bare["missed"], "bitrate": bitrate_for(n),
                        "duration_s": duration, "cpu_ms_per_step": cpu_per_step(run["cpu_s"], st.steps),
                        "bare_cpu_ms_per_step": cpu_per_step(bare["cpu_s"], bare["steps"]),
                        "can_frames_per_s": st.can[0].frames_per_s if st.can else None}))

    def item_live(self) -> None:
        """Realtime 5 agents with and without ``--live`` (a client subscribed to every channel), alternating."""
        n, duration = 5, self._steps(60.0, 5.0)
        pairs = self._steps(2, 1)
        plain, live = [], []
        for k in range(pairs):
            of = f" ({k + 1} of {pairs})" if pairs > 1 else ""
            self.progress("live", f"formation run --mode realtime, {n} agents, {duration:g} s{of}")
            plain.append(self._launch(n, "realtime", duration, f"live-without{k}"))
            self.progress("live", f"formation run --mode realtime --live + a client, {n} agents, {duration:g} s{of}")
            live.append(self._launch(n, "realtime", duration, f"live-with{k}", live=True))

        def share(run: dict) -> float:
            st = run["stats"]
            return sum(r.missed for r in st.robots) / max(1, n * st.steps)

        with_live = float(np.mean([share(r) for r in live]))
        without = float(np.mean([share(r) for r in plain]))
        over = "over 60 s" if duration >= 60 else f"over 60 s (measured over {duration:g} s)"
        self.figures.append(Figure(
            "live", f"missed 5 ms deadlines with --live, {n} agents", with_live * 100, "%",
            "the same runs without --live", without * 100, ratio=with_live / without if without else None,
            goal=f"no more than without (or < 0.1 % {over})", met=with_live <= max(without, 0.001),
            detail={"pairs": pairs, "with_all": [share(r) * 100 for r in live],
                    "without_all": [share(r) * 100 for r in plain],
                    "messages_received": [sum(r["live"].values()) for r in live],
                    "topics_received": [len(r["live"]) for r in live]}))
        live_cpu = [cpu_per_step(r["cpu_s"], r["stats"].steps) for r in live]
        plain_cpu = [cpu_per_step(r["cpu_s"], r["stats"].steps) for r in plain]
        viewer = float(np.median([c.get("live", float("nan")) for c in live_cpu]))
        total = float(np.median([c["total"] for c in plain_cpu]))
        self.figures.append(Figure(
            "live", f"live view CPU per step, {n} agents", viewer, "ms",
            "the whole run's CPU per step without --live", total,
            detail={"with_live_by_process": _median_by_key(live_cpu),
                    "without_by_process": _median_by_key(plain_cpu)}))

    def item_recording(self) -> None:
        from ..bus.recording import Recording
        from .launcher import free_port

        messages = self._steps(100_000, 20_000)
        robots = 20
        results = {}
        for listener in ("counter", "recorder"):
            self.progress("recording", f"{messages} messages to the {listener}")
            run = f"bench-{secrets.token_hex(4)}"
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            kids = Children(self.work / f"flood-{listener}")
            mcap = self.work / f"flood-{run}.mcap"
            try:
                driver = kids.start("driver", _python("_flood", endpoint, run, str(messages), str(robots), listener),
                                    stdout=subprocess.PIPE)
                if listener == "recorder":
                    rec = kids.start("recorder", [sys.executable, "-m", "formation.tools.cli", "record", "--run", run,
                                                  "--connect", endpoint, "--can", f"zenoh:{CHANNEL}", "-o", str(mcap)])
                else:
                    rec = kids.start("counter", _python("_count", endpoint, run, str(messages)),
                                     stdout=subprocess.PIPE)
                while rec.poll() is None:
                    time.sleep(0.01)
                done = time.time()
                out, _ = driver.communicate(timeout=600)
                if driver.returncode != 0 or rec.returncode != 0:
                    raise RuntimeError(f"flood to {listener} failed:\n{kids.tail('driver')}\n{kids.tail(listener)}")
                fl = _json_line(out.decode())
                if listener == "recorder":
                    meta = Recording(mcap).metadata.get("recorder", {})
                    received = sum(v for k, v in json.loads(meta.get("received", "{}")).items()
                                   if k.endswith("/perception"))
                    gaps = sum(json.loads(meta.get("gaps", "{}")).values())
                    # The recorder leaves 0.5 s (its drain) after the last message it wrote.
                    span = done - 0.5 - fl["start"]
                    results[listener] = {"received": received, "gaps": gaps, "span_s": span,
                                         "rate": messages / span, "publish_rate": fl["publish_rate"],
                                         "file_mb": mcap.stat().st_size / 1e6}
                else:
                    c = _json_line(rec.stdout.read().decode()) if rec.stdout else {}
                    span = (c.get("last") or done) - fl["start"]
                    results[listener] = {"received": c.get("received"), "gaps": c.get("gaps"), "span_s": span,
                                         "rate": messages / span, "publish_rate": fl["publish_rate"]}
            finally:
                kids.stop()
        r, c = results["recorder"], results["counter"]
        lost = messages - int(r["received"] or 0) + int(r["gaps"] or 0)
        self.figures.append(Figure(
            "recording", "recorder messages/s, nothing lost", r["rate"] if lost == 0 else 0.0, "msg/s",
            "bare subscriber that only counts", c["rate"], goal="nothing lost", met=lost == 0,
            detail={"messages": messages, "received": r["received"], "gaps": r["gaps"],
                    "publisher_rate": r["publish_rate"], "bare_received": c["received"], "file_mb": r["file_mb"]}))
        n = max(self.agents)
        run = self._realtime(n)
        cpu = run["cpu_s"]
        wall = run["cpu_wall_s"] or run["stats"].wall_s
        total = sum(cpu.values())
        self.figures.append(Figure(
            "recording", f"recorder CPU in a realtime run, {n} agents", 100 * cpu.get("recorder", 0.0) / wall,
            "% of a core", "all processes of that run", 100 * total / wall, ratio_is="share of the run's CPU",
            detail={"plant_pct": 100 * cpu.get("plant", 0.0) / wall, "processes": len(cpu), "wall_s": wall}))

    def item_can(self) -> None:
        from ..bus.can_frames import bus_load

        frames = self._steps(50_000, 10_000)
        rates = {}
        for kind in ("virtual", "zenoh"):
            self.progress("can", f"{frames} frames through {kind}")
            proc = subprocess.run(_python("_can", kind, str(frames)), capture_output=True, text=True, timeout=600)
            if proc.returncode != 0:
                raise RuntimeError(f"can {kind}: {proc.stderr[-800:]}")
            rates[kind] = _json_line(proc.stdout)
        virtual = rates["virtual"]["frames_per_s"]
        self.figures.append(Figure(
            "can", "Zenoh CAN transport frames/s (one process, through a router)", rates["zenoh"]["frames_per_s"],
            "frames/s", "python-can virtual bus, same process", virtual,
            detail={"received": rates["zenoh"]["received"], "dropped": rates["zenoh"]["dropped"],
                    **{f"bus_load_{b // 1000}k": bus_load(rates["zenoh"]["frames_per_s"], b)
                       for b in (500_000, 1_000_000)}}))
        self.progress("can", f"{frames} frames encoded and decoded through the DBC codec and through cantools")
        proc = subprocess.run(_python("_codec", str(frames)), capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"codec: {proc.stderr[-800:]}")
        codecs = _json_line(proc.stdout)
        self.figures.append(Figure(
            "can", "CAN codec, encode + decode frames/s (WheelCommand and DriverStatus)", codecs["codec"], "frames/s",
            "cantools encode + decode of the same signals, same process", codecs["cantools"]))
        want_vcan = self.opts.vcan if self.opts.vcan is not None else not self.opts.quick
        if want_vcan:
            from . import uml

            reason = uml.available()
            if reason is not None:
                self.extra.setdefault("can", {})["vcan"] = f"skipped: {reason}"
            else:
                self.progress("can", f"{frames} frames through vcan0 in user-mode Linux (boots a kernel)")
                argv = [sys.executable, "-m", "formation.tools.bench", "_can-pair", "socketcan:vcan0", str(frames)]
                res = uml.run_in_uml(argv, cwd=Path.cwd(), timeout=900)
                if res.returncode != 0:
                    raise RuntimeError(f"vcan in UML: {res.output[-800:]}")
                pair = _json_line(res.output)
                self.figures.append(Figure(
                    "can", "vcan frames/s (SocketCAN inside user-mode Linux)", pair["socketcan:vcan0"]["frames_per_s"],
                    "frames/s", "python-can virtual bus, same UML guest", pair["virtual"]["frames_per_s"],
                    detail={"received": pair["socketcan:vcan0"]["received"],
                            **{f"bus_load_{b // 1000}k": bus_load(pair["socketcan:vcan0"]["frames_per_s"], b)
                               for b in (500_000, 1_000_000)}}))
        else:
            self.extra.setdefault("can", {})["vcan"] = "skipped (--quick or --no-vcan)"
        for n in self.agents:
            rate = n * 2 / DT  # a WheelCommand and a DriverStatus per robot and step
            for bitrate in (500_000, 1_000_000):
                lo, hi = bus_load(rate, bitrate)
                self.figures.append(Figure(
                    "can", f"bus load, {n} robots at 200 Hz, {bitrate // 1000} kbit/s", 100 * hi, "%",
                    "bus capacity", 100.0, ratio_is="share of the bus (worst-case stuffing)",
                    goal="fits one bus (< 100 %)", met=hi < 1.0,
                    detail={"frames_per_s": rate, "load_unstuffed_pct": 100 * lo}))

    # output ------------------------------------------------------------------------------

    def result(self) -> dict:
        """bench.json: machine, load, every figure with its baseline and ratio, extras, errors."""
        from ..bus.recording import project_version

        return {
            "version": project_version(), "quick": self.opts.quick, "items": list(self.opts.only),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                        "numpy": np.__version__, "loadavg_before": list(self.load_before),
                        "loadavg_after": list(os.getloadavg())},
            "figures": [asdict(f) for f in self.figures],
            "extra": self.extra, "errors": self.errors,
        }


# What is profiled of each process: its per-step work, in every thread it runs on, not its boot.
PROFILE_TARGETS = {
    "plant": "formation.plant.runtime:Plant._lockstep,formation.plant.runtime:Plant._realtime,"
             "formation.plant.runtime:Plant._can_reader",
    "agent-1": "formation.agent.runtime:Agent._newest_valid,formation.agent.program:RobotProgram.step,"
               "formation.agent.runtime:Agent._send,formation.bus.publisher:NumberedPublisher.put",
    "recorder": "formation.bus.recorder:RecorderNode._drain",
}


class _ProfileSpawn:
    """Children as processes, the named ones with their per-step work under cProfile."""

    def __init__(self, outdir: Path, names: tuple[str, ...]) -> None:
        self.outdir, self.names = outdir, names

    def prepare(self) -> None:
        self.outdir.mkdir(parents=True, exist_ok=True)

    def argv(self, name: str, args: list[str]) -> list[str]:
        if name in self.names:
            return _python("_profiled", str(self.outdir / f"{name}.prof"), PROFILE_TARGETS[name], *args)
        return [sys.executable, "-m", "formation.tools.cli", *args]

    def stop(self, names: list[str], grace: float) -> None:
        """Nothing beyond the launcher's signals."""

    def cleanup(self) -> None:
        """Nothing outlives an exited child."""


def _read_profile(path: Path, lines: int = 16) -> str:
    """Top functions by own time, leaving out third-party and standard-library code (mostly the boot)."""
    import io
    import pstats

    text = io.StringIO()
    pstats.Stats(str(path), stream=text).sort_stats("tottime").print_stats(r"^(?!.*(site-packages|/lib/python3))",
                                                                          lines)
    return _trim_profile(text.getvalue())


def write_bench(result: dict, path: Path) -> None:
    """Write bench.json."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=_plain) + "\n")


def _plain(obj: object) -> object:
    import msgspec

    return msgspec.to_builtins(obj)


def _fmt(x: float | None, unit: str = "") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    a = abs(x)
    text = f"{x:,.0f}" if a >= 100 else f"{x:.3g}"
    return f"{text} {unit}".strip()


def bench_table(result: dict):
    """The figures as a rich table: value, baseline, ratio, goal and whether it is met."""
    from .tables import Table

    load = result["machine"]
    table = Table(title=f"formation bench ({'quick' if result['quick'] else 'full'}), {load['cpus']} CPUs, "
                        f"load {load['loadavg_before'][0]:.1f} -> {load['loadavg_after'][0]:.1f}")
    for col, just in (("figure [dim](vs baseline, same run)[/]", "left"), ("value", "right"),
                      ("baseline", "right"), ("ratio", "right"), ("goal", "left"), ("met", "center")):
        table.add_column(col, justify=just)
    item = None
    for f in result["figures"]:
        if f["item"] != item:
            if item is not None:
                table.add_section()
            item = f["item"]
        met = "-" if f["met"] is None else ("[green]yes[/]" if f["met"] else "[red]no[/]")
        table.add_row(f"[bold]{f['item']}[/]: {f['name']}\n[dim]vs {f['baseline_name']}[/]",
                      _fmt(f["value"], f["unit"]), _fmt(f["baseline"], f["unit"]),
                      "-" if f["ratio"] is None else f"{f['ratio']:.3g}", f["goal"] or "", met)
    return table


def profiled(out: str, targets: str, args: list[str]) -> int:
    """Run ``formation ARGS`` with the methods ``targets`` ("module:Class.method,...") under cProfile.

    Each thread gets its own profiler, on only while one of the targets runs, so the listing
    is the steady-state work of the process and not its imports and DBC parsing.
    """
    import cProfile
    import importlib
    import pstats

    local = threading.local()
    profiles: list[cProfile.Profile] = []
    lock = threading.Lock()

    def wrap(fn: Callable) -> Callable:
        def inner(*a, **kw):
            if getattr(local, "on", False):
                return fn(*a, **kw)
            prof = getattr(local, "prof", None)
            if prof is None:
                prof = local.prof = cProfile.Profile()
                with lock:
                    profiles.append(prof)
            local.on = True
            prof.enable()
            try:
                return fn(*a, **kw)
            finally:
                prof.disable()
                local.on = False
        return inner

    for target in targets.split(","):
        module, _, qual = target.partition(":")
        cls_name, _, meth = qual.partition(".")
        cls = getattr(importlib.import_module(module), cls_name)
        setattr(cls, meth, wrap(getattr(cls, meth)))
    from .cli import main

    try:
        return main(args)
    finally:
        with lock:
            if profiles:
                pstats.Stats(*profiles).dump_stats(out)


def markdown_table(result: dict) -> str:
    """The figures of a bench.json as a Markdown table (docs/bench.md)."""
    rows = ["| item | figure | value | baseline (same run) | ratio | goal | met |", "|---|---|---:|---|---:|---|:---:|"]
    for f in result["figures"]:
        met = "" if f["met"] is None else ("yes" if f["met"] else "**no**")
        ratio = "" if f["ratio"] is None else f"{f['ratio']:.3g}"
        rows.append(f"| {f['item']} | {f['name']} | {_fmt(f['value'], f['unit'])} | {f['baseline_name']}: "
                    f"{_fmt(f['baseline'], f['unit'])} | {ratio} | {f['goal'] or ''} | {met} |")
    return "\n".join(rows) + "\n"


# -- helpers' entry point -------------------------------------------------------------------------

def _helper(argv: list[str]) -> int:
    """``python -m formation.tools.bench <helper> ...``: one measurement in this process, one JSON line out."""
    name, args = argv[0], argv[1:]
    if name == "_profiled":
        return profiled(args[0], args[1], args[2:])
    if name == "_markdown":  # the table of a bench.json, for docs/bench.md
        sys.stdout.write(markdown_table(json.loads(Path(args[0]).read_text())))
        return 0
    if name == "_scale":
        out = scale_run(*(int(a) for a in args))
    elif name == "_can":
        out = can_rate(args[0], int(args[1]))
    elif name == "_codec":
        out = codec_rate(int(args[0]))
    elif name == "_can-pair":  # inside UML: the kind asked for and the virtual baseline
        out = {args[0]: can_rate(args[0], int(args[1])), "virtual": can_rate("virtual", int(args[1]))}
    elif name == "_echo":
        return echo(args[0], args[1], int(args[2]), int(args[3]))
    elif name == "_bare":
        out = bare_driver(args[0], args[1], int(args[2]), int(args[3]), args[4], bitrate=int(args[5]))
    elif name == "_flood":
        out = flood(args[0], args[1], int(args[2]), int(args[3]), args[4])
    elif name == "_count":
        out = count(args[0], args[1], int(args[2]))
    else:
        print(f"unknown helper {name!r}", file=sys.stderr)
        return 2
    print(json.dumps(out, default=_plain), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_helper(sys.argv[1:]))
