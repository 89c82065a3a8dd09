"""The plant process: the world, the range-limited sensors and the motor drivers of a run.

It is the run's Zenoh router. Every step it publishes each robot's perception (only what
that robot senses), reads wheel-force frames from the CAN bus through the motor-driver
stand-in (checks, clip, watchdog), integrates Eq. 1 and publishes the truth.

lockstep: step k advances only once every live agent's command for step k arrived, so the
run is deterministic and equals ``formation sim`` however slow the machine. An agent is
live while its liveliness token is: Zenoh withdraws it at once when the process dies and
after the session's lease (10 s by default) when it hangs; only then does the plant go on
without it. While it waits, every ``RESEND`` s it sends the step's perception again to the
agents it waits for (an agent answers a step again with the same command), so a lost
message costs time, not the run. ``lockstep_timeout`` (opt-in) gives up on a step after
that many seconds instead, counted per robot: for runs that prefer progress to determinism.
On the Zenoh CAN transport a lockstep step also lasts at least the wire time of its frames
(each robot's command and status) at LOCKSTEP_BUS_LOAD of the bitrate: a step of a fleet
that computes faster than its bus carries would otherwise overfill every receiver's
emulated wire (frames dropped as overload, the recorder's first), which a real bus, whose
nodes wait for it, never does.
realtime: steps run on the wall clock every dt, deadline-scheduled; each step
applies the newest valid command of each robot (computed from an earlier perception).
The clock starts once every live agent has answered the first perception (at most
``first_answer`` s): a fleet's first step runs code paths, caches and routes for the first
time, and is not a fair deadline (on this machine kind most of a short run's missed steps
were its first three).
"""

from __future__ import annotations

import gc
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import can
import numpy as np
import zenoh

from ..bus import checks, schemas
from ..bus.can_bus import open_can_bus
from ..bus.can_frames import DLC, FORCE_MAX, WheelCommand, bus_load, command_filter, database
from ..bus.faults import Injector, stalls_lockstep
from ..bus.keys import Keys
from ..bus.meta import InfoServer, describe
from ..bus.publisher import NumberedPublisher
from ..bus.rejections import Rejections
from ..bus.scenario import Scenario, ScenarioError
from ..bus.session import ZenohOptions, open_session
from ..bus.wire import perception_messages, truth_message
from ..bus.zenoh_can import ZenohCanBus, frame_times
from . import RESEND
from .motor import Applied, DriverBank
from .world import World

log = logging.getLogger("formation.plant")
WATCH_PERIOD = 0.05  # s: how soon a waiting plant notices a stop or an agent gone
LOCKSTEP_BUS_LOAD = 0.9  # most of the emulated CAN bus a lockstep step's frames may take (module docstring)
LIVE_RATE = 20.0  # Hz of run time of live/truth: what formation live draws, 200 Hz of truths cut to what a view needs

Mode = Literal["lockstep", "realtime"]


@dataclass
class PlantOptions:
    """What the plant process needs for a run."""

    scenario: Scenario
    run: str
    zenoh: ZenohOptions
    mode: Mode = "lockstep"
    can: str = "auto"
    bitrate: int = 500_000
    watchdog: float = 0.05
    lockstep_timeout: float | None = None  # s; None: wait for every live agent (deterministic)
    boot_timeout: float = 60.0
    wait_for_recorder: bool = False
    status_period: float = 0.25
    settle: float = 2.0   # s, at most, for the agents' Enable=0 frames after the run (see Plant._settle)
    first_answer: float = 2.0  # s, at most, realtime waits for every agent's answer to step 0 before its clock
    live_rate: float = LIVE_RATE  # Hz of run time the truth also goes to live/truth (formation live); 0: never
    rt_priority: int = 0  # the SCHED_FIFO priority the process runs at (tools.launch.priority); 0: normal
    stop: threading.Event = field(default_factory=threading.Event)


class Timing:
    """Per-robot latency from perception publish to command receipt, late and missed commands."""

    def __init__(self, n: int, steps: int) -> None:
        self.published = np.full(steps + 1, np.nan)
        # One slot per robot and step, allocated now: a growing list took 2 MiB a minute (formation soak).
        self.latency = np.full((n, steps + 1), np.nan)
        self.late = np.zeros(n, dtype=int)
        self.missed = np.zeros(n, dtype=int)
        self.timeouts = np.zeros(n, dtype=int)
        self.resent = np.zeros(n, dtype=int)  # lockstep perceptions sent again (RESEND)
        self.counted = [-1] * n  # per robot, the latest step answered (Python ints: read for every frame)

    def received(self, robot: int, step: int, now: float, dt: float) -> None:
        if step <= self.counted[robot]:
            return  # only the first command answering a perception counts
        self.counted[robot] = step
        if 0 <= step < len(self.published):
            lat = now - self.published.item(step)  # NaN if that perception was never published
            if lat == lat:
                self.latency[robot, step] = lat
                if lat > dt:
                    self.late[robot] += 1

    def summary(self, ids: list[int]) -> list[schemas.RobotTiming]:
        out = []
        for i, rid in enumerate(ids):
            lat = self.latency[i][np.isfinite(self.latency[i])] * 1e3
            p50, p99, top = (float(x) for x in np.percentile(lat, [50, 99, 100])) if len(lat) else (None,) * 3
            out.append(schemas.RobotTiming(id=rid, commands=len(lat), latency_p50_ms=p50, latency_p99_ms=p99,
                                           latency_max_ms=top, late=int(self.late[i]), missed=int(self.missed[i]),
                                           timeouts=int(self.timeouts[i]), resent=int(self.resent[i])))
        return out


class Plant:
    """The plant of one run. ``run()`` blocks until the run ends or is stopped; it always cleans up."""

    def __init__(self, opts: PlantOptions) -> None:
        sc = opts.scenario
        limit = float(sc.robot_param("force_limit").max())
        if limit > FORCE_MAX:
            raise ScenarioError(f"robot.force_limit: {limit} N exceeds what a WheelCommand frame carries "
                                f"(+-{FORCE_MAX} N); lower it for a distributed run")
        if opts.mode == "lockstep" and opts.lockstep_timeout is None and (why := stalls_lockstep(sc)):
            raise ScenarioError(why)
        self.opts = opts
        self.sc = sc
        self.keys = Keys(opts.run)
        self.world = World(sc)
        if not 0 <= opts.live_rate <= 1.0 / sc.dt:
            raise ValueError(f"live rate {opts.live_rate} Hz: 0 (off) up to the step rate, {1.0 / sc.dt:g} Hz")
        self._live: zenoh.Publisher | None = None  # live/truth, every _live_every steps
        self._live_every = 1
        self.drivers = DriverBank(sc.n, self.world.force_limit, watchdog=opts.watchdog,
                                  rejections=Rejections(log, "plant: motor drivers"))
        self.timing = Timing(sc.n, sc.steps)
        self.live: set[int] = set()
        self._cond = threading.Condition()
        self._waiting_for: set[int] = set()
        self._expected_step = -1
        self._frames = 0
        self._frames_sent = 0
        self._send_failed = 0
        self._recv_failed = 0
        self._flood_frames = 0
        self.overruns = 0
        self.bus: can.BusABC | None = None
        self.recorder_alive = False
        self.limits = checks.Limits.of(sc)
        self.tokens = Rejections(log, "plant: liveliness tokens")
        self.state: Literal["waiting", "running", "finished", "stopped"] = "waiting"

    # -- callbacks (Zenoh and CAN threads) -------------------------------------------------

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        role, name = str(sample.key_expr).rsplit("/", 2)[-2:]
        with self._cond:
            if role == "recorder":
                self.recorder_alive = sample.kind == zenoh.SampleKind.PUT
                self._cond.notify_all()
                return
            try:
                rid = checks.agent_of_token(str(sample.key_expr), self.limits)
            except schemas.MessageError as err:  # not an agent of this run: ignored, counted
                self.tokens.reject(err.kind, err.detail)
                return
            if rid is None:
                return
            if self.state == "running":  # a process fault or a crash: when the plant noticed
                log.log(logging.INFO if sample.kind == zenoh.SampleKind.PUT else logging.WARNING,
                        "plant: agent %d %s at step %d", rid, "joined" if sample.kind == zenoh.SampleKind.PUT
                        else "left (liveliness token gone)", self.world.step_index)
            if sample.kind == zenoh.SampleKind.PUT:
                self.live.add(rid)
            else:
                self.live.discard(rid)
                self._waiting_for.discard(rid)
            self._cond.notify_all()

    def _read_frames(self, timeout: float) -> None:
        """Take the frames that reached the drivers, waiting up to ``timeout`` s for the first (main thread).

        The plant's one thread reads the bus: no reader thread hands frames on (a wake-up and a
        lock per frame), and in realtime the polled bus wakes nothing between steps. A frame's
        time is its bus timestamp (when it won the wire, or the kernel's receive time), so
        reading it late changes neither its latency nor its watchdog age.
        """
        bus = self.bus
        assert bus is not None
        try:
            frame = bus.recv(timeout=timeout)
            while frame is not None:
                self._on_frame(frame)
                frame = bus.recv(timeout=0.0)
        except can.CanError as err:  # a bus error must not end the drivers' reception
            self._recv_failed += 1
            if self._recv_failed == 1:
                log.error("plant: CAN receive failed: %s (further failures are counted)", err)
            time.sleep(min(timeout, 0.01))

    def _on_frame(self, frame: can.Message) -> None:
        """One frame to the motor drivers; a command for the expected step is what lockstep waits for."""
        self._frames += 1
        received = time.monotonic() - max(0.0, time.time() - frame.timestamp)  # on the monotonic clock
        now = self.world.time if self.opts.mode == "lockstep" else received
        cmd = self.drivers.accept(frame, now)
        if not isinstance(cmd, WheelCommand) or not cmd.enable:
            return
        robot = cmd.node - 1
        self.timing.received(robot, self._full_step(cmd.step), received, self.sc.dt)
        if cmd.step == self._expected_step % 65536:
            if self.opts.mode == "lockstep":
                self.drivers.held.add(robot)
            with self._cond:
                self._waiting_for.discard(cmd.node)

    def _full_step(self, step16: int) -> int:
        """The step a 16-bit step field refers to: the latest one at or before the expected step."""
        base = max(self._expected_step, 0)
        return base - ((base - step16) % 65536)

    # -- main loop -------------------------------------------------------------------------

    def run(self) -> int:
        """Serve the run; return a process exit code."""
        o, sc = self.opts, self.sc
        session = bus = None
        handles: list = []
        try:
            log.info("plant: starting run %s (%s), listening on %s", o.run, o.mode, ", ".join(o.zenoh.listen))
            session = open_session(o.zenoh)
            info = InfoServer(session, self.keys, "plant", "plant",
                              describe("plant", "plant", options=o, zenoh_options=o.zenoh, mode=o.mode))
            handles.append(info)
            scenario_json = json.dumps(sc.to_dict()).encode()
            handles.append(session.declare_queryable(self.keys.scenario,
                                                     lambda q: q.reply(self.keys.scenario, scenario_json)))
            handles.append(session.liveliness().declare_token(self.keys.alive("plant", "plant")))
            handles.append(session.liveliness().declare_subscriber(self.keys.alive_all,
                                                                   self._on_liveliness, history=True))
            perception = [NumberedPublisher(session, self.keys.perception(i + 1)) for i in range(sc.n)]
            truth = NumberedPublisher(session, self.keys.truth)
            if o.live_rate > 0:  # for a live view, if one comes: a put nobody subscribed to goes nowhere
                self._live = session.declare_publisher(self.keys.live_truth)
                handles.append(self._live)
                self._live_every = max(1, round(1.0 / (o.live_rate * sc.dt)))
            status = NumberedPublisher(session, self.keys.plant_status)
            stats_pub = NumberedPublisher(session, self.keys.plant_stats)
            injector = Injector.for_plant(sc, session, self.keys)
            if injector is not None:
                handles.append(injector)  # before the publishers: its close sends what it delayed
                perception = [injector.wrap(p, "perception", i + 1) for i, p in enumerate(perception)]
                truth = injector.wrap(truth, "truth")
            handles += [*perception, truth, status, stats_pub]
            bus, transport = open_can_bus(o.can, run=o.run, zenoh_options=o.zenoh, session=session,
                                          can_filters=[command_filter(i) for i in range(1, sc.n + 1)],
                                          bitrate=o.bitrate, polled=o.mode == "realtime")
            self.bus = bus
            info.update(can=transport)
            database()  # load the DBC before the first step, not inside its deadline
            self.channel = getattr(bus, "channel", None) or getattr(bus, "channel_info", "can")
            log.info("plant: run %s, %d robots, %s, CAN %s", o.run, sc.n, o.mode, transport)
            gc.collect()
            gc.freeze()  # what boot made is never scanned again: a full collection of it took 24 ms, 5 steps
            start = time.monotonic()
            self._wait_for_agents(status)
            if o.stop.is_set():
                self.state = "stopped"
            else:
                self.state = "running"
                t_run, cpu0 = time.monotonic(), time.process_time()
                if injector is not None:
                    injector.start_flood(bus, o.bitrate, lambda: (self.world.time, self.world.step_index))
                (self._lockstep if o.mode == "lockstep" else self._realtime)(perception, truth, status, bus)
                wall, cpu = time.monotonic() - t_run, time.process_time() - cpu0
                if injector is not None:
                    self._flood_frames = injector.stop_flood()
                self.state = "stopped" if o.stop.is_set() else "finished"
                stats = self._stats(wall, transport, cpu)
                stats_pub.put(schemas.encode(stats))
                self._log_stats(stats)
            self._publish_status(status)
            if self.state == "finished":
                self._settle()
            log.info("plant: %s after %.1f s", self.state, time.monotonic() - start)
            return 0 if self.state == "finished" else 1
        finally:
            if self.drivers.rejections is not None:
                self.drivers.rejections.flush()
            self.tokens.flush()
            for h in handles:
                try:
                    h.undeclare()
                except Exception:  # already gone with the session: nothing left to release
                    pass
            if bus is not None:
                bus.shutdown()
            if session is not None:
                session.close()

    def _publish_status(self, status) -> None:
        with self._cond:
            live = sorted(self.live)
        msg = schemas.PlantStatus(state=self.state, mode=self.opts.mode, step=self.world.step_index,
                                  steps=self.sc.steps, t=self.world.time, live_agents=live)
        status.put(schemas.encode(msg))

    def _settle(self) -> None:
        """Stay up until every live agent's driver is disabled, or ``settle`` seconds pass.

        The agents answer the plant's ``finished`` with Enable=0 frames. The recorder and
        the agents reach each other through this process's Zenoh router, so closing it at
        once lost those last frames (seen in CI: a recording without a robot's stop frame).
        """
        deadline = time.monotonic() + self.opts.settle
        self.drivers.held.clear()  # the last step is over: its Enable=0 frames apply
        while True:
            with self._cond:
                live = set(self.live)
            pending = sorted(rid for rid in live if self.drivers.enable[rid - 1])
            left = deadline - time.monotonic()
            if not pending or left <= 0 or self.opts.stop.is_set():
                break
            self._read_frames(min(left, WATCH_PERIOD))
        if pending:
            log.warning("plant: agents %s sent no Enable=0 frame within %.1f s of the end",
                        ", ".join(map(str, pending)), self.opts.settle)

    def _wait_for_agents(self, status) -> None:
        """Wait until every robot's agent (and the recorder, if asked) is alive, or the boot timeout passes.

        With ``wait_for_recorder`` nothing is published before the recorder is alive (its token
        comes after its subscriptions): the launcher starts the agents on the first status, so
        the recording holds every message of the run from each process's first.
        """
        deadline = time.monotonic() + self.opts.boot_timeout
        want = set(range(1, self.sc.n + 1))
        while not self.opts.stop.is_set():
            with self._cond:
                missing = want - self.live
                recorder_missing = self.opts.wait_for_recorder and not self.recorder_alive
                if not missing and not recorder_missing:
                    return
                self._cond.wait(timeout=self.opts.status_period)
                recorder_missing = self.opts.wait_for_recorder and not self.recorder_alive
            if not recorder_missing:
                self._publish_status(status)
            if time.monotonic() > deadline:
                log.warning("plant: %s did not come up within %.0f s; running without",
                            ", ".join([*(f"agent {i}" for i in sorted(missing)),
                                       *(["the recorder"] if recorder_missing else [])]), self.opts.boot_timeout)
                return

    def _publish_perceptions(self, k: int, perception) -> tuple[float, list[bytes]]:
        """Sense and publish every robot's perception of step k; return the step's time and the payloads."""
        t = self.world.time
        msgs = perception_messages(k, t, self.world.sense())
        self.timing.published[k] = time.monotonic()
        payloads = [schemas.encode(msg) for msg in msgs]
        for msg, data in zip(msgs, payloads):
            perception[msg.id - 1].put(data)
        return t, payloads

    def _wait_for_step(self, k: int, payloads: list[bytes], perception) -> None:
        """Wait until every live agent answered step k (see the module docstring), sending it again every RESEND s.

        The frames are read here, between the checks; an agent that leaves (its token gone)
        or a stop is noticed within WATCH_PERIOD.
        """
        timeout = self.opts.lockstep_timeout
        start = time.monotonic()
        resend = start + RESEND
        while not self.opts.stop.is_set():
            with self._cond:
                waiting = sorted(self._waiting_for)
            if not waiting:
                break
            now = time.monotonic()
            if timeout is not None and now - start >= timeout:
                for rid in waiting:
                    self.timing.timeouts[rid - 1] += 1
                log.warning("plant: step %d: no command from robots %s within %.1f s", k, waiting, timeout)
                break
            if now >= resend:
                log.info("plant: step %d: sending the perception again to robots %s (no command for %.1f s)",
                         k, waiting, now - start)
                for rid in waiting:
                    perception[rid - 1].put(payloads[rid - 1])
                    self.timing.resent[rid - 1] += 1
                resend = now + RESEND
            left = resend - now if timeout is None else min(resend - now, start + timeout - now)
            self._read_frames(max(min(left, WATCH_PERIOD), 0.0))
        with self._cond:
            gone = set(range(1, self.sc.n + 1)) - self.live
        for rid in gone:
            self.timing.missed[rid - 1] += 1

    def _apply_and_advance(self, k: int, t: float, now: float) -> tuple[schemas.WorldState, Applied]:
        """Apply the drivers' forces to step k's state and integrate; return its truth and those forces (to publish)."""
        applied = self.drivers.snapshot(now)
        f1, f2 = applied.f1, applied.f2
        msg = truth_message(k, t, self.world.state, f1, f2, self.world.contacts())
        if k < self.sc.steps:
            self.world.advance(f1, f2)
        return msg, applied

    def _publish_truth(self, truth, bus, msg: schemas.WorldState, applied: Applied) -> None:
        """Publish a step's truth and the drivers' status frames (after the next perceptions are out).

        The status frames report what the truth was integrated with (the snapshot
        _apply_and_advance took), not what the drivers apply by now: in realtime a command may
        have arrived in between, and a DriverStatus must agree with plant/truth for its step.
        """
        payload = schemas.encode(msg)
        truth.put(payload)
        if self._live is not None and msg.step % self._live_every == 0:
            self._live.put(payload)
        for frame in self.drivers.status_frames(applied, msg.step):
            try:
                bus.send(frame)
            except can.CanError as err:  # counted in plant/stats; the run goes on without that status
                self._send_failed += 1
                if self._send_failed == 1:
                    log.error("plant: CAN send failed: %s (further failures are counted)", err)
                continue
            self._frames_sent += 1

    def _step_period(self, bus) -> float:
        """Least wall time of a lockstep step: its frames' wire time at LOCKSTEP_BUS_LOAD (0 without an emulated wire)."""
        if not isinstance(bus, ZenohCanBus):
            return 0.0  # SocketCAN: the kernel (vcan: no bitrate) or the controller paces the frames
        return 2 * self.sc.n * frame_times(bus.bitrate)[0, DLC] / LOCKSTEP_BUS_LOAD

    def _lockstep(self, perception, truth, status, bus) -> None:
        next_status = time.monotonic()
        period = self._step_period(bus)
        start = 0.0
        for k in range(self.sc.steps + 1):
            if self.opts.stop.is_set():
                return
            if period:
                left = start + period - time.monotonic()
                if left > 0:
                    time.sleep(left)
                start = time.monotonic()
            with self._cond:
                self._expected_step = k
                self._waiting_for = set(self.live)
            self.drivers.held.clear()
            t, msgs = self._publish_perceptions(k, perception)
            self._wait_for_step(k, msgs, perception)
            self._publish_truth(truth, bus, *self._apply_and_advance(k, t, self.world.time))
            if time.monotonic() >= next_status:
                self._publish_status(status)
                next_status = time.monotonic() + self.opts.status_period

    def _realtime(self, perception, truth, status, bus) -> None:
        dt = self.sc.dt
        t0 = time.monotonic()
        next_status = t0
        last_t = None
        for k in range(self.sc.steps + 1):
            if self.opts.stop.is_set():
                return
            deadline = t0 + k * dt
            left = deadline - time.monotonic()
            if left > 0:
                time.sleep(left)
            self._read_frames(0.0)  # every command that won the wire by the deadline
            now = time.monotonic()
            if now - deadline > dt:
                self.overruns += 1
            done = None
            if k > 0:
                for robot in range(self.sc.n):
                    if self.drivers.last_step(robot) != (k - 1) % 65536:
                        self.timing.missed[robot] += 1
                done = self._apply_and_advance(k - 1, last_t, now)
            self._expected_step = k
            last_t = self._publish_perceptions(k, perception)[0]
            if k == 0:
                t0 = self._first_answers() - dt  # step 1's deadline is dt after the last answer
            if done is not None:
                self._publish_truth(truth, bus, *done)
            if now >= next_status:
                self._publish_status(status)
                next_status = now + self.opts.status_period
        # The last perception's commands get one more tick to arrive, then the final state is recorded.
        time.sleep(dt)
        self._read_frames(0.0)
        now = time.monotonic()
        self._publish_truth(truth, bus, *self._apply_and_advance(self.sc.steps, last_t, now))

    def _first_answers(self) -> float:
        """Wait until every live agent's command for step 0 is in, or ``first_answer`` s; return when."""
        end = time.monotonic() + self.opts.first_answer
        while not self.opts.stop.is_set():
            with self._cond:
                live = set(self.live)
            now = time.monotonic()
            if now >= end or all(self.drivers.last_step(rid - 1) == 0 for rid in live):
                return now
            self._read_frames(min(WATCH_PERIOD, end - now))
        return time.monotonic()

    def _stats(self, wall: float, transport: str, cpu: float | None = None) -> schemas.PlantStats:
        frames = self._frames + self._frames_sent + self._flood_frames
        rate = frames / wall if wall > 0 else 0.0
        lo, hi = bus_load(rate, self.opts.bitrate)
        channel = str(self.channel)
        counts = getattr(self.bus, "counts", dict)()  # the Zenoh transport's; other buses count nothing
        return schemas.PlantStats(
            mode=self.opts.mode, steps=self.world.step_index, wall_s=wall, overruns=self.overruns,
            robots=self.timing.summary(list(range(1, self.sc.n + 1))),
            rejected=self.drivers.rejected_counts(),
            can=[schemas.ChannelLoad(channel=channel, transport=transport, bitrate=self.opts.bitrate,
                                     frames=frames, frames_per_s=rate, load_min=lo, load_max=hi,
                                     receiver="plant", received=self._frames,
                                     dropped_overload=counts.get("dropped_overload", 0),
                                     dropped_queue_full=counts.get("dropped_queue_full", 0),
                                     malformed=counts.get("malformed", 0), send_failed=self._send_failed)],
            cpu_s=cpu,
        )

    def _log_stats(self, stats: schemas.PlantStats) -> None:
        for ch in stats.can:  # lockstep runs as fast as the bus carries: its rate says nothing of the fleet's
            if stats.mode == "realtime" and (note := ch.overload()) is not None:
                log.warning("plant: %s", note)
            if (note := ch.losses()) is not None:
                log.warning("plant: %s", note)
