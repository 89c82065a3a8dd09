"""The agent as an embedded program: one robot's controller between Zenoh perception and CAN.

States: booting (session, scenario) -> waiting (for the plant's first perception) ->
running <-> safe_stop (no perception for ``perception_timeout`` before the last step, or
the plant's liveliness token gone: zero force, Enable=0, said on the status key) ->
stopped (SIGTERM/Ctrl-C, the plant finished, or with ``on_plant_loss="exit"`` the plant
gone for ``plant_loss_timeout``).
A plant whose token comes back either resumes (its steps go on) or is a new one started
over (its steps begin again below the last one acted on): then the controller starts afresh.
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import zenoh

from ..bus import checks, schemas
from ..bus.can_bus import open_can_bus
from ..bus.can_frames import BAUDRATE, database
from ..bus.faults import CanFaults, FaultyPublisher, Injector
from ..bus.keys import Keys
from ..bus.meta import InfoServer, describe
from ..bus.publisher import NumberedPublisher
from ..bus.rejections import Rejections
from ..bus.scenario import Scenario
from ..bus.session import ZenohOptions, fetch_scenario, open_session
from .program import RobotProgram, wheel_frame

log = logging.getLogger("formation.agent")
PLANT_LOST_EXIT = 3  # the exit code after giving up on a lost plant (on_plant_loss="exit")
INBOX = 1024  # perceptions waiting at most; beyond, new ones are dropped and counted (a flood, not the plant)
BATCH = 256  # most perceptions looked at in one pass, so the safe-stop check runs however much arrives
TELEMETRY_BATCH = 10  # steps of control telemetry in one message (50 ms at 5 ms steps)
TELEMETRY_AGE = 0.1  # s the oldest of them waits at most (a slow lockstep run, a pause)


class Inbox:
    """Payloads from Zenoh's callback threads to the main thread, which waits for them with a timeout.

    A ``queue.SimpleQueue`` holds them (C-level: a ``queue.Queue``'s locks cost 10 us a step), and
    a raw lock rings for the wait: on CPython 3.11 ``SimpleQueue.get(timeout=...)`` waits forever
    when a signal interrupts it and its deadline has passed by the time the handler returns (the
    time left comes out negative, which there means no timeout). An agent stopped by SIGTERM
    after its last perception then hung, its safe-stop check with it (once in six clean-clone CI
    runs). ``Lock.acquire(timeout=...)`` keeps its deadline through signals.
    """

    def __init__(self) -> None:
        self._items: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._bell = threading.Lock()
        self._bell.acquire()  # locked: not rung

    def put(self, item: bytes) -> None:
        self._items.put(item)
        try:
            self._bell.release()
        except RuntimeError:  # rung already, for an item not yet taken
            pass

    def get(self, timeout: float) -> bytes:
        """The oldest item, waiting at most ``timeout`` s for one; queue.Empty if none came."""
        self._bell.acquire(blocking=False)  # unring: what it rang for may have been taken since
        try:
            return self._items.get_nowait()
        except queue.Empty:
            pass
        self._bell.acquire(timeout=max(timeout, 0.0))  # a put after the check above rings it
        return self._items.get_nowait()

    def get_nowait(self) -> bytes:
        return self._items.get_nowait()

    def empty(self) -> bool:
        return self._items.empty()

    def qsize(self) -> int:
        return self._items.qsize()


class Telemetry:
    """The control telemetry of consecutive steps, published as one ControlBatch every TELEMETRY_BATCH steps.

    One message a step per robot was a quarter of a run's messages, each routed by the plant and
    taken in by the recorder; the recorder writes every entry as its own robot/<id>/control.
    A batch is sent when full, when its oldest entry is TELEMETRY_AGE s old, when a step does
    not follow the last (a controller started afresh) and when the agent stops; a SIGKILL loses
    what waits, at most TELEMETRY_BATCH steps (a full batch when it lands between the last
    step's command frame and the batch's put, or before Zenoh sent it).
    """

    def __init__(self, pub: NumberedPublisher | FaultyPublisher, robot_id: int, size: int = TELEMETRY_BATCH) -> None:
        self._pub, self._id, self._size = pub, robot_id, size
        self._controls: list[schemas.Control] = []
        self._stamps: list[int] = []
        self._since = 0.0  # monotonic time of the oldest entry

    def add(self, control: schemas.Control) -> None:
        if self._controls and control.step <= self._controls[-1].step:
            self.flush()
        if not self._controls:
            self._since = time.monotonic()
        self._controls.append(control)
        self._stamps.append(time.time_ns())
        if len(self._controls) >= self._size:
            self.flush()

    def due(self, now: float) -> bool:
        """Whether the oldest entry waited long enough (``now``: time.monotonic())."""
        return bool(self._controls) and now - self._since >= TELEMETRY_AGE

    def flush(self) -> None:
        if not self._controls:
            return
        n = len(self._controls)
        payload = schemas.encode(schemas.ControlBatch(id=self._id, controls=self._controls, stamps=self._stamps))
        self._controls, self._stamps = [], []
        self._pub.put(payload, n)


@dataclass
class AgentOptions:
    """What an agent process needs to know to join a run."""

    robot_id: int
    run: str
    zenoh: ZenohOptions
    can: str = "auto"
    bitrate: int = BAUDRATE  # of the CAN bus: the Zenoh transport's sender keeps to it
    perception_timeout: float = 0.25
    safe_stop_period: float = 0.02
    status_period: float = 0.5
    scenario: Scenario | None = None
    scenario_digest: str | None = None  # take only the plant's scenario with this sha256 (Scenario.digest)
    boot_timeout: float = 30.0
    exit_with_plant: bool = True
    on_plant_loss: Literal["exit", "wait"] = "wait"  # plant gone: leave after plant_loss_timeout, or stay safe
    plant_loss_timeout: float = 2.0
    rt_priority: int = 0  # the SCHED_FIFO priority the process runs at (tools.launch.priority); 0: normal
    stop: threading.Event = field(default_factory=threading.Event)


class Agent:
    """One robot's program. ``run()`` blocks until stopped; it always cleans up."""

    def __init__(self, opts: AgentOptions) -> None:
        self.opts = opts
        self.keys = Keys(opts.run)
        self.id = opts.robot_id
        self.state: schemas.AgentState = "booting"
        self.reason = "starting"
        self.step = -1
        self.t = 0.0  # run time of the perception acted on last
        self.perceptions = 0
        self.commands = 0
        self.rejections = Rejections(log, f"robot {opts.robot_id} perception")
        self.alive = 0
        self._inbox = Inbox()
        self._limits: checks.Limits | None = None
        self._topic = self.keys.topic(self.keys.perception(opts.robot_id))  # its perceptions' topic, for the checks
        self._last_cmd: tuple[float, float] | None = None  # the forces sent for self.step, to answer it again
        self._session: zenoh.Session | None = None
        self._status_pub: NumberedPublisher | FaultyPublisher | None = None
        self._can_faults: CanFaults | None = None
        self.plant_done: str | None = None
        self._plant_lost: float | None = None  # monotonic time the plant's liveliness token went
        self._plant_back = threading.Event()  # its token came back after that: resumed, or a new plant
        self.safe_frames = 0  # zero-force frames (Enable=0) sent in safe stop and at the end
        self._cpu0: float | None = None  # process CPU time at the first perception acted on
        self._telemetry: Telemetry | None = None

    # -- helpers -------------------------------------------------------------------------

    def _reject(self, kind: str, detail: str) -> None:
        self.rejections.reject(kind, detail)

    def _set_state(self, state: schemas.AgentState, reason: str) -> None:
        if state != self.state:
            log.info("robot %d: %s -> %s (%s)", self.id, self.state, state, reason)
            self.state, self.reason = state, reason
            self._publish_status()

    def _publish_status(self) -> None:
        if self._status_pub is None:
            return
        cpu = None if self._cpu0 is None else time.process_time() - self._cpu0
        msg = schemas.AgentStatus(id=self.id, state=self.state, reason=self.reason, step=max(self.step, 0),
                                  perceptions=self.perceptions, commands=self.commands, rejected=self.rejections.as_dict(),
                                  cpu_s=cpu)
        self._status_pub.put(schemas.encode(msg))

    def _send(self, bus, f1: float, f2: float, step: int, enable: bool) -> None:
        self.alive = (self.alive + 1) % 16
        frame = wheel_frame(self.id, f1, f2, step, self.alive, enable)
        if self._can_faults is not None:
            frame, self.alive = self._can_faults.apply(frame, self.alive, self.t, step)
        if frame is not None:
            bus.send(frame)
        self.commands += 1

    def _on_perception(self, sample: zenoh.Sample) -> None:
        lim = self._limits
        assert lim is not None  # subscribed once the scenario is known
        try:  # before copying or decoding anything: a payload's cost is bounded by its size limit
            checks.check_size(len(sample.payload), schemas.Perception, lim)
        except schemas.MessageError as err:
            self._reject(err.kind, err.detail)
            return
        if self._inbox.qsize() >= INBOX:
            self._reject("inbox_full", f"{INBOX} perceptions wait already")
            return
        self._inbox.put(sample.payload.to_bytes())

    def _on_plant_status(self, sample: zenoh.Sample) -> None:
        lim = self._limits
        assert lim is not None
        try:
            checks.check_size(len(sample.payload), schemas.PlantStatus, lim)  # before copying it
            status = checks.receive(sample.payload.to_bytes(), schemas.PlantStatus, lim)
        except schemas.MessageError as err:
            self._reject(f"plant_status_{err.kind}", err.detail)
            return
        if status.state in ("finished", "stopped") and self.opts.exit_with_plant:
            self.plant_done = status.state
            self.opts.stop.set()

    def _on_plant_alive(self, sample: zenoh.Sample) -> None:
        """The plant's liveliness token: it goes when the plant dies (at once) or hangs (after its lease)."""
        if sample.kind == zenoh.SampleKind.DELETE:
            log.warning("robot %d: the plant's liveliness token is gone", self.id)
            self._plant_lost = time.monotonic()
        else:
            if self._plant_lost is not None:
                self._plant_back.set()
            self._plant_lost = None

    # -- main loop -----------------------------------------------------------------------

    def run(self) -> int:
        """Boot, serve perceptions until stopped, clean up. Returns a process exit code."""
        o = self.opts
        bus = injector = None
        try:
            log.info("robot %d: starting in run %s, connecting to %s", self.id, o.run, ", ".join(o.zenoh.connect))
            try:
                self._session = session = open_session(o.zenoh, o.stop)
            except InterruptedError:  # SIGTERM or Ctrl-C while connecting: nothing to clean up
                log.info("robot %d: stopped while connecting", self.id)
                return 0
            self._status_pub = NumberedPublisher(session, self.keys.agent_status(self.id))
            info = InfoServer(session, self.keys, "agent", self.id,
                              describe("agent", self.id, options=o, zenoh_options=o.zenoh))
            self._publish_status()
            try:
                sc = o.scenario or fetch_scenario(session, self.keys, o.boot_timeout, o.stop, o.scenario_digest)
            except TimeoutError as err:
                log.error("robot %d: %s", self.id, err)
                return 2
            except InterruptedError:  # SIGTERM or Ctrl-C before the plant answered: nothing to clean up but the session
                log.info("robot %d: stopped while waiting for the plant's scenario", self.id)
                return 0
            if not 1 <= self.id <= sc.n:
                log.error("robot %d: --id %d is not in the scenario, which has robots 1..%d", self.id, self.id, sc.n)
                return 2
            program = RobotProgram(sc, self.id)
            self._limits = checks.Limits.of(sc)
            injector = Injector.for_agent(sc, self.id, session, self.keys)
            if injector is not None:
                self._status_pub = injector.wrap(self._status_pub, "status", self.id)
                self._can_faults = injector.can
            database()  # load the DBC now, not inside the first step's deadline
            # Send-only: nothing here reads the driver's status, so none of it is delivered.
            bus, transport = open_can_bus(o.can, run=o.run, zenoh_options=o.zenoh, session=session, receive=False,
                                          bitrate=o.bitrate)
            log.info("robot %d: CAN transport %s", self.id, transport)
            info.update(can=transport)
            sub = session.declare_subscriber(self.keys.perception(self.id), self._on_perception)
            plant_sub = session.declare_subscriber(self.keys.plant_status, self._on_plant_status)
            plant_alive = session.liveliness().declare_subscriber(self.keys.alive("plant", "plant"),
                                                                  self._on_plant_alive, history=True)
            pub = NumberedPublisher(session, self.keys.controls(self.id))
            telemetry = Telemetry(pub if injector is None else injector.wrap(pub, "control", self.id), self.id)
            self._telemetry = telemetry
            # Announced only once it can hear its perception: the plant starts on these tokens.
            token = session.liveliness().declare_token(self.keys.alive("agent", self.id))
            self._set_state("waiting", "waiting for the plant's first perception")
            gc.collect()
            gc.freeze()  # what boot made is never scanned again: a full collection of it took 24 ms, 5 steps
            last_seen = time.monotonic()  # when the last acceptable perception came (or the start)
            next_status = last_seen + o.status_period
            next_watch = last_seen
            back_from: int | None = None
            while not o.stop.is_set():
                now = time.monotonic()
                if now >= next_status:
                    self._publish_status()
                    next_status = now + o.status_period
                if telemetry.due(now):
                    telemetry.flush()
                if now >= next_watch:  # every safe_stop_period, however much arrives
                    next_watch = now + o.safe_stop_period
                    if self._watch(bus, now, last_seen, sc):
                        break
                try:
                    payload = self._inbox.get(timeout=o.safe_stop_period)
                except queue.Empty:
                    continue
                payloads = [payload]
                while len(payloads) < BATCH and not self._inbox.empty():
                    payloads.append(self._inbox.get_nowait())
                if self._plant_back.is_set():  # a plant that comes back may go on from any step
                    self._plant_back.clear()
                    back_from, self.step = self.step, -1
                msg = self._newest_valid(payloads, sc, time.monotonic() - last_seen)
                if msg is None:
                    continue
                if msg.step == self.step:  # the plant asks again (lockstep: the answer was lost): same answer
                    if self._last_cmd is not None:
                        self._send(bus, *self._last_cmd, msg.step, enable=True)
                    last_seen = time.monotonic()
                    continue
                if back_from is not None:
                    if msg.step < back_from:  # not the plant that went: a new one, started over
                        log.warning("robot %d: the plant is back at step %d (was at %d): a new run of it, "
                                    "the controller starts afresh", self.id, msg.step, back_from)
                        program = RobotProgram(sc, self.id)
                    back_from = None
                if self._cpu0 is None:
                    self._cpu0 = time.process_time()
                cmd = program.step(msg)
                self.step, self.t = msg.step, msg.t
                self.perceptions += 1
                last_seen = time.monotonic()
                self._last_cmd = (cmd.f1, cmd.f2)
                self._send(bus, cmd.f1, cmd.f2, msg.step, enable=True)
                telemetry.add(cmd.telemetry())
                if self.state != "running":
                    self._set_state("running", "perception flowing")
            telemetry.flush()
            self._set_state("stopped", f"plant {self.plant_done}" if self.plant_done else "stop requested")
            if self.step >= 0:
                self._send(bus, 0.0, 0.0, self.step, enable=False)
                self.safe_frames += 1
            log.info("robot %d: %d commands sent, %d of them zero force with Enable=0", self.id, self.commands,
                     self.safe_frames)
            plant_alive.undeclare()
            plant_sub.undeclare()
            sub.undeclare()
            info.undeclare()
            token.undeclare()
            return PLANT_LOST_EXIT if self.plant_done == "lost" else 0
        finally:
            self.rejections.flush()
            if self._telemetry is not None:
                try:  # what waits, if the loop ended by an exception
                    self._telemetry.flush()
                except Exception:  # noqa: BLE001 - the session may be gone; the cleanup goes on
                    log.exception("robot %d: the last telemetry could not be sent", self.id)
            if injector is not None:
                injector.close()
            if bus is not None:
                bus.shutdown()
            if self._session is not None:
                self._session.close()

    def _watch(self, bus, now: float, last_seen: float, sc: Scenario) -> bool:
        """Safe-stop while no acceptable perception came for perception_timeout or the plant is gone; True to leave.

        Runs on a clock, not only when nothing arrives: garbage on the key cannot keep it from running.
        """
        o = self.opts
        lost = self._plant_lost
        # After the last step no perception is due: only the plant's loss means trouble.
        starved = now - last_seen > o.perception_timeout and self.step < sc.steps
        if self.state in ("running", "safe_stop") and (lost is not None or starved):
            why = "plant lost" if lost is not None else f"no acceptable perception for {now - last_seen:.2f} s"
            self._set_state("safe_stop", f"{why}: zero force")
            self._send(bus, 0.0, 0.0, max(self.step, 0), enable=False)
            self.safe_frames += 1
        if lost is not None and o.on_plant_loss == "exit" and now - lost > o.plant_loss_timeout:
            self.plant_done = "lost"
            return True
        return False

    def _newest_valid(self, payloads: list[bytes], sc: Scenario, elapsed: float) -> schemas.Perception | None:
        """The newest valid perception among those waiting; every other one is counted as rejected.

        Acting on the newest only keeps a slow agent current; choosing among the valid ones
        means no garbage on the key can displace a real perception. One that repeats the
        step acted on last is returned (the plant asks again) unless a newer one waits.
        A step further ahead than the run can have gone in ``elapsed`` s since the last
        acceptable one (bus.checks.plausible_ahead) is not the plant's: it would make every
        later perception look old.
        """
        best: schemas.Perception | None = None
        lim = self._limits
        assert lim is not None
        ahead = checks.plausible_ahead(elapsed, sc.dt) if self.step >= 0 else None
        for payload in payloads:
            try:
                msg = checks.receive(payload, schemas.Perception, lim, topic=self._topic)
                if ahead is not None and msg.step > self.step + ahead:
                    raise schemas.MessageError("implausible_step", f"step {msg.step} after step {self.step}, "
                                                                   f"{elapsed:.2f} s later (at most {ahead} ahead)")
            except schemas.MessageError as err:
                self._reject(err.kind, err.detail)
                continue
            if msg.step < self.step:
                self._reject("old_step", f"step {msg.step} after step {self.step}")
            elif best is not None and msg.step == best.step:
                self._reject("duplicate", f"step {msg.step} twice")
            elif best is None or msg.step > best.step:
                if best is not None and best.step != self.step:
                    self._reject("superseded", f"step {best.step}: step {msg.step} arrived before it was used")
                best = msg
            else:
                self._reject("superseded", f"step {msg.step}: step {best.step} arrived before it was used")
        if best is not None and best.step == self.step:
            self._reject("repeat", f"step {best.step} again: the same command sent again")
        return best
