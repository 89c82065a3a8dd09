"""Bench items ``lockstep`` and ``realtime``: distributed runs against the bare round trip of the same
transport (:func:`echo` processes and :func:`bare_driver`)."""

from __future__ import annotations

import json
import queue
import secrets
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ..launch.forkserver import cli_argv
from ..launch.launcher import context_switches
from ..launch.priority import DEFAULT_RT_PRIORITY, realtime_permitted, set_realtime
from ..launch.signals import stop_on_signals

from .common import (BenchBase, CHANNEL, Children, CpuSampler, DT, Figure, LOCKSTEP_CPU_GOAL, LOCKSTEP_CPU_GOAL_LARGE,
                     LOCKSTEP_PAIRS, PING_BYTES, REALTIME_P99_GOAL, SCENARIO, cpu_per_step, _json_line,
                     _median_by_key, _percentiles, _python, _trim_profile)


def _ping_key(run: str) -> str:
    return f"formation/{run}/bench/ping"


def bitrate_for(n: int) -> int:
    """The CAN bitrate of the runs with n agents, the bare ones too: 500 kbit/s up to 5, else classic CAN's 1 Mbit/s.

    10 robots' commands and drivers' status frames at 200 Hz are 4,000 frames/s, 89-108 % of a
    500 kbit/s bus: no software could keep such a run's deadlines (formation run warns of it).
    """
    return 500_000 if n <= 5 else 1_000_000


def echo(connect: str, run: str, rid: int, bitrate: int = 500_000, rt_priority: int = 0) -> int:
    """An agent without a controller: every ping is answered with one message and one CAN frame.

    ``rt_priority``: under SCHED_FIFO as the runtime's agents are in realtime (0: normal priority).
    """
    import can

    from ...bus.keys import Keys
    from ...bus.publisher import NumberedPublisher
    from ...bus.session import client_options, open_session
    from ...bus.zenoh_can import ZenohCanBus

    stop = threading.Event()
    stop_on_signals(stop, [signal.SIGTERM])
    if rt_priority:
        set_realtime(rt_priority)  # before the session: its threads inherit it (permitted: the bench checked)
    keys = Keys(run)
    session = open_session(client_options(connect, timeout=60.0))
    bus = ZenohCanBus(CHANNEL, run=run, session=session, receive=False, bitrate=bitrate)  # as the agent's
    inbox: queue.Queue[bytes] = queue.Queue()
    sub = session.declare_subscriber(_ping_key(run), lambda s: inbox.put(s.payload.to_bytes()))
    pong = NumberedPublisher(session, f"{keys.root}/bench/pong/{rid}")
    token = session.liveliness().declare_token(keys.alive("agent", rid))
    cpu0 = sw0 = None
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
                cpu0, sw0 = time.process_time(), context_switches()
            bus.send(can.Message(arbitration_id=0x200 + rid, is_extended_id=False,
                                 data=struct.pack("<IHH", step, rid, 0)))
            pong.put(payload[:16])
    finally:
        cpu = time.process_time() - cpu0 if cpu0 is not None else None
        sw = context_switches()
        switches = sw - sw0 if sw is not None and sw0 is not None else None
        token.undeclare()
        sub.undeclare()
        bus.shutdown()
        session.close()
    print(json.dumps({"echo": rid, "cpu_s": cpu, "switches": switches}), flush=True)
    return 0


def bare_driver(listen: str, run: str, robots: int, steps: int, mode: str, dt: float = DT,
                timeout: float = 1.0, boot_timeout: float = 120.0, bitrate: int = 500_000,
                rt_priority: int = 0) -> dict:
    """The plant without a world: put one ping per step, collect N CAN frames; timing as the plant's."""
    from ...bus.keys import Keys
    from ...bus.session import open_session, router_options
    from ...bus.zenoh_can import ZenohCanBus
    from ...bus.can_frames import command_filter

    import zenoh

    if rt_priority:
        set_realtime(rt_priority)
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
        cpu0, sw0 = time.process_time(), context_switches()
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
        sw = context_switches()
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
            "switches": {"driver": sw - sw0 if sw is not None and sw0 is not None else None},
            "latency_ms": [{"p50": a, "p99": b, "max": c} for a, b, c in per_robot]}


STARTUP_RUN = 1.0  # s of lockstep run time in the start-up pairs: start-up and shutdown dominate them


def _children_cpu() -> float:
    """CPU seconds of every child process this one has waited for, and of theirs (a fork server's children)."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


# What is profiled of each process: its per-step work, in every thread it runs on, not its boot.
PROFILE_TARGETS = {
    "plant": "formation.plant.runtime:Plant._lockstep,formation.plant.runtime:Plant._realtime,"
             "formation.bus.zenoh_can:ZenohCanBus._on_sample",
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
            return [sys.executable, "-m", "formation.tools.bench.profiled", str(self.outdir / f"{name}.prof"),
                    PROFILE_TARGETS[name], *args]
        return cli_argv(args)

    def start(self, name: str, args: list[str], log: Path, env: dict[str, str]):
        """Child ``name`` started fresh (so that its profile sees only itself)."""
        from ..launch.launcher import popen

        return popen(self.argv(name, args), log, env)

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


class LockstepBench(BenchBase):
    """The suite with items lockstep, realtime."""

    def _launch(self, n: int, mode: str, duration: float, tag: str, profile: bool = False,
                live: bool = False, fresh: bool = False) -> dict:
        """One ``formation run`` of the lattice scenario with n agents; PlantStats and CPU of its processes.

        ``live``: with ``--live`` on a free port and a client subscribed to every channel (its counts in "live").
        ``fresh``: every child a fresh interpreter instead of forked from the fork server (``--spawn fresh``).
        "cpu_all_s" is the CPU of every process of the run from start to exit, start-up and shutdown included.
        """
        from ...bus.recording import STATS_TOPIC, TRUTH_TOPIC, Recording
        from ...bus.scenario import read_scenario
        from ..launch.launcher import Launcher, ProcessSpawn

        overrides = [f"formation.lattice.count={n}", f"duration={duration!r}"]
        sc, _ = read_scenario(SCENARIO, overrides)
        run_dir = self.work / f"{tag}-{mode}-{n}"
        launcher = Launcher(SCENARIO, sc, overrides, run_dir, mode=mode, can=f"zenoh:{CHANNEL}",
                            bitrate=bitrate_for(n))
        if profile:
            launcher.spawner = _ProfileSpawn(run_dir / "profiles", tuple(PROFILE_TARGETS))
        elif fresh:
            launcher.spawner = ProcessSpawn(fresh=True)
        sampler = CpuSampler(lambda: {c.name: c.proc.pid for c in launcher.children})
        client_stop, counts, client = threading.Event(), {}, None
        if live:
            from ..foxglove.live import subscribe_all

            launcher.serve_live("127.0.0.1", 0)
            client = threading.Thread(target=subscribe_all, args=(launcher.live_url, client_stop, counts),
                                      name="live-client", daemon=True)
        t0, started, cpu0 = time.monotonic(), time.time(), _children_cpu()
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
        wall, cpu_all = time.monotonic() - t0, _children_cpu() - cpu0
        stats = None
        recording = Recording(run_dir / "run.mcap")
        for r in recording.messages([STATS_TOPIC]):
            stats = r.message
        if stats is None:
            raise RuntimeError(f"{run_dir}: no plant/stats in the recording")
        first = next(iter(recording.raw_messages([TRUTH_TOPIC])), None)
        out = {"stats": stats, "cpu_s": sampler.used(), "switches": sampler.switches(),
               "cpu_wall_s": sampler.t_end - sampler.t_start,
               "wall_s": wall, "cpu_all_s": cpu_all, "run_dir": str(run_dir), "rt_priority": launcher.rt_priority,
               "startup_s": None if first is None else first[2].log_time / 1e9 - started, "live": counts}
        if profile:
            out["profiles"] = {name: _read_profile(path) for name, path in
                               sorted((p.stem, p) for p in (run_dir / "profiles").glob("*.prof"))}
        return out

    def _bare(self, n: int, mode: str, steps: int, tag: str = "bare") -> dict:
        """The bare round trip of the transport with n echo processes."""
        from ..launch.launcher import free_port

        run = f"bench-{secrets.token_hex(4)}"
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        kids = Children(self.work / f"{tag}-{mode}-{n}")
        # In realtime, the priority the runtime's plant and agents get (Launcher): a like-for-like baseline.
        rt = str(DEFAULT_RT_PRIORITY if mode == "realtime" and realtime_permitted(DEFAULT_RT_PRIORITY) is None else 0)
        started = time.time()
        try:
            bitrate = str(bitrate_for(n))
            driver = kids.start("driver", _python("_bare", endpoint, run, str(n), str(steps), mode, bitrate, rt),
                                stdout=subprocess.PIPE)
            for i in range(1, n + 1):
                kids.start(f"echo-{i}", _python("_echo", endpoint, run, str(i), bitrate, rt))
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
                line = _json_line(kids.tail(f"echo-{i}", 3))
                result["cpu_s"][f"echo-{i}"] = line["cpu_s"]
                result["switches"][f"echo-{i}"] = line.get("switches")
            except (RuntimeError, ValueError, KeyError):
                pass
        result["startup_s"] = result["first_round_trip"] - started
        result["rt_priority"] = int(rt)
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
            switches = _median_by_key([cpu_per_step(run["switches"], st.steps, 1.0) for run, st in zip(runs, stats)])
            bare_switches = _median_by_key([cpu_per_step(bare["switches"], bare["steps"], 1.0) for bare in bares])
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
                        "budget_x_bare": {"recorder": 0.4, "plant": 0.5, "one agent": 0.2},
                        "switches_per_step": switches, "bare_switches_per_step": bare_switches}))
            starts = [run["startup_s"] for run in runs if run["startup_s"] is not None]
            if starts:
                self.figures.append(Figure(
                    "lockstep", f"start-up, launcher to first step, {n} agents", float(np.median(starts)), "s",
                    f"bare: {n} echo processes and the driver started to their first round trip",
                    float(np.median([bare["startup_s"] for bare in bares])), ratio_is="value / baseline",
                    detail={"startup_s_all": starts, "bare_startup_s_all": [bare["startup_s"] for bare in bares]}))
            self._startup(n, pairs)
        if self.opts.profile:  # a run of its own: profiling slows what it watches
            n = self.agents[0]
            self.progress("lockstep", f"formation run --mode lockstep, {n} agents, plant and agent 1 under cProfile")
            run = self._launch(n, "lockstep", duration, "profile", profile=True)
            st = run["stats"]
            self.extra["lockstep"] = {"profiled_steps_per_s": st.steps / st.wall_s, "profiles": run["profiles"]}

    def _startup(self, n: int, pairs: int) -> None:
        """Short runs alternating: children forked from the fork server, and each a fresh interpreter."""
        forked, fresh = [], []
        for k in range(pairs):
            of = f" ({k + 1} of {pairs})" if pairs > 1 else ""
            self.progress("lockstep", f"start-up, {n} agents: forked, then fresh interpreters{of}")
            forked.append(self._launch(n, "lockstep", STARTUP_RUN, f"startup-forked{k}"))
            fresh.append(self._launch(n, "lockstep", STARTUP_RUN, f"startup-fresh{k}", fresh=True))
        starts = [r["startup_s"] for r in forked if r["startup_s"] is not None]
        fresh_starts = [r["startup_s"] for r in fresh if r["startup_s"] is not None]
        if not starts or not fresh_starts:
            return
        self.figures.append(Figure(
            "lockstep", f"start-up, launcher to first step, {n} agents forked", float(np.median(starts)), "s",
            "the same, every process a fresh interpreter (--spawn fresh)", float(np.median(fresh_starts)),
            detail={"startup_s_all": starts, "fresh_startup_s_all": fresh_starts, "pairs": pairs,
                    "run_s": STARTUP_RUN}))
        self.figures.append(Figure(
            "lockstep", f"CPU of a {STARTUP_RUN:g} s run, start to exit, all processes, {n} agents forked",
            float(np.median([r["cpu_all_s"] for r in forked])), "s",
            "the same, every process a fresh interpreter (--spawn fresh)",
            float(np.median([r["cpu_all_s"] for r in fresh])),
            detail={"cpu_all_s": [r["cpu_all_s"] for r in forked], "fresh_cpu_all_s": [r["cpu_all_s"] for r in fresh],
                    "wall_s": [r["wall_s"] for r in forked], "fresh_wall_s": [r["wall_s"] for r in fresh]}))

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
                        "duration_s": duration, "rt_priority": run["rt_priority"],
                        "bare_rt_priority": bare["rt_priority"],
                        "cpu_ms_per_step": cpu_per_step(run["cpu_s"], st.steps),
                        "bare_cpu_ms_per_step": cpu_per_step(bare["cpu_s"], bare["steps"]),
                        "can_frames_per_s": st.can[0].frames_per_s if st.can else None}))
