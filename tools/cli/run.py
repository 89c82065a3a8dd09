"""The distributed-run commands: run, soak, certs, compose and the processes alone (plant, agent,
record, live)."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.markup import escape

from ...bus.scenario import check_digest, read_scenario
from ..launch.signals import stop_on_signals
from .common import (StdoutConsole, UsageError, err_console, _analysed, _endpoint, _finish, _progress, _run_dir,
                     _set_arg, _ws_address)


def _setup_logging(verbose: bool = False) -> None:
    import logging

    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s.%(msecs)03d %(name)s %(levelname)s %(message)s", datefmt="%H:%M:%S")


def _zenoh_options(args: argparse.Namespace, role: str):
    from ...bus.session import client_options, router_options

    if role == "plant":
        return router_options(args.listen, args.zenoh_config)
    return client_options(args.connect, args.zenoh_config, timeout=args.boot_timeout)


def _check_lockstep_timeout(timeout: float | None) -> None:
    """UsageError unless --lockstep-timeout is absent (wait for every live agent) or a time above 0."""
    if timeout is not None and not timeout > 0:
        raise UsageError(f"--lockstep-timeout {timeout}: give a time in s above 0")


def cmd_plant(args: argparse.Namespace) -> int:
    """Run the plant process of a distributed run."""
    from ...plant.runtime import Plant, PlantOptions

    _check_lockstep_timeout(args.lockstep_timeout)
    _setup_logging()
    sc, _ = read_scenario(args.scenario, args.set)
    if args.live_rate > 1.0 / sc.dt:
        raise UsageError(f"--live-rate {args.live_rate:g}: at most the step rate, {1.0 / sc.dt:g} Hz")
    opts = PlantOptions(scenario=sc, run=args.run, zenoh=_zenoh_options(args, "plant"), mode=args.mode,
                        can=args.can, bitrate=args.bitrate, watchdog=args.watchdog,
                        lockstep_timeout=args.lockstep_timeout, boot_timeout=args.boot_timeout,
                        wait_for_recorder=args.wait_for_recorder, live_rate=args.live_rate,
                        rt_priority=_realtime(args.rt_priority, "plant"))
    stop_on_signals(opts.stop)
    from ...bus.security import AclAudit, acl_enabled

    # Under access control the router's denials go to this log (zenoh says them only at TRACE).
    audit = AclAudit().start() if acl_enabled(args.zenoh_config) else None
    try:
        return Plant(opts).run()
    finally:
        if audit is not None:
            audit.close()


def _whole(low: int, high: int, what: str):
    """An argparse type: a whole number in low..high, else one error naming the range (``what`` says of what)."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if not low <= n <= high:
            raise argparse.ArgumentTypeError(f"{n} is not in {low}..{high} ({what})")
        return n
    return parse


def _rate(text: str) -> float:
    """An argparse type: a rate in Hz, a finite number of 0 or more."""
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(rate) and rate >= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a rate in Hz, 0 or more")
    return rate


def _bitrate_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bitrate", type=_whole(1, 1_000_000, "bit/s of classic CAN"), default=500_000,
                   metavar="BIT/S",
                   help="the CAN bus's bitrate (default 500000, the DBC's): the Zenoh transport's emulated wire "
                        "and the bus-load figures; a SocketCAN interface has its own (ip link ... bitrate)")


def _digest(args: argparse.Namespace) -> str | None:
    """The --scenario-digest of an agent or recorder (None: take the plant's reply), UsageError if malformed."""
    try:
        return check_digest(args.scenario_digest)
    except ValueError as err:
        raise UsageError(str(err)) from None


def cmd_agent(args: argparse.Namespace) -> int:
    """Run one robot's agent process."""
    from ...agent.runtime import Agent, AgentOptions

    _setup_logging()
    sc = read_scenario(args.scenario, args.set)[0] if args.scenario else None
    opts = AgentOptions(robot_id=args.id, run=args.run, zenoh=_zenoh_options(args, "agent"), can=args.can,
                        bitrate=args.bitrate,
                        perception_timeout=args.perception_timeout, scenario=sc, boot_timeout=args.boot_timeout,
                        on_plant_loss=args.on_plant_loss, plant_loss_timeout=args.plant_loss_timeout,
                        scenario_digest=_digest(args), rt_priority=_realtime(args.rt_priority, f"agent {args.id}"))
    stop_on_signals(opts.stop)
    return Agent(opts).run()


def _realtime(priority: int, who: str) -> int:
    """SCHED_FIFO ``priority`` for this process (0: none); the priority it got, 0 with a warning if not permitted."""
    from ..launch.priority import set_realtime

    if not priority:
        return 0
    why = set_realtime(priority)  # before the session opens: Zenoh's threads inherit it
    if why is None:
        return priority
    print(f"{who}: {why}; at normal priority", file=sys.stderr)
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    """Run the recorder process of a distributed run."""
    from ...bus.recorder import RecorderNode, RecorderOptions

    _setup_logging()
    if args.output.exists() and not args.force:
        raise FileExistsError(f"{args.output} exists: choose another -o or pass --force")
    opts = RecorderOptions(run=args.run, out=args.output, zenoh=_zenoh_options(args, "recorder"), can=args.can,
                           bitrate=args.bitrate,
                           boot_timeout=args.boot_timeout, scenario_digest=_digest(args),
                           **({} if args.views_on_stop is None else {"views_on_stop": args.views_on_stop}))
    stop_on_signals(opts.stop)
    if args.nice:
        os.nice(args.nice)
    return RecorderNode(opts).run()


def cmd_live(args: argparse.Namespace) -> int:
    """Serve a running fleet on the Foxglove WebSocket protocol (the 3D scene, the Plot channels, the statuses)."""
    from ...bus.foxglove_ws import app_url
    from ..foxglove.live import LiveOptions, LiveView

    _setup_logging()
    host, port = args.address

    def listening(url: str) -> None:
        print(f"live: {url} (Foxglove: open connection, Foxglove WebSocket; or {app_url(url)})", flush=True)

    try:
        opts = LiveOptions(run=args.run, zenoh=_zenoh_options(args, "live"), host=host, port=port,
                           boot_timeout=args.boot_timeout, scenario_digest=_digest(args), on_listening=listening)
        view = LiveView(opts)
    except ValueError as err:
        raise UsageError(str(err)) from None
    stop_on_signals(opts.stop)
    if args.nice:
        os.nice(args.nice)
    if args.idle:  # before any thread starts: Zenoh's and the server's threads inherit it
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except (AttributeError, OSError) as err:
            print(f"live: --idle not available here ({err}); at normal priority", file=sys.stderr)
    try:
        return view.run()
    except OSError as err:  # the address is taken or not ours
        raise UsageError(f"--address {host}:{port}: {err}") from None


def _check_fleet(n: int, what: str) -> None:
    """UsageError unless ``n`` agents fit a distributed run (one process and CAN node id per robot)."""
    from ..launch.launcher import check_fleet

    try:
        check_fleet(n, what)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _check_can(spec: str) -> None:
    """Refuse a --can that no process of a distributed run could open, before any child starts."""
    from ...bus.can_bus import parse_can_spec, socketcan_available

    try:
        kind, name = parse_can_spec(spec)
    except ValueError as err:
        raise UsageError(f"--can: {err}") from None
    if kind == "virtual":
        raise UsageError(f"--can {spec}: python-can's virtual bus stays inside one process, a run has one per "
                         "robot; use auto or zenoh:<channel>")
    reason = socketcan_available(name) if kind == "socketcan" else None
    if reason is not None:
        raise UsageError(f"--can {spec}: {reason}; use auto or zenoh:<channel> (CAN frames over Zenoh)")


def _run_ended(err: BaseException, run_dir: Path) -> int:
    """Say why a distributed run ended early (a child failed: 1; Ctrl-C or SIGTERM: 130), its exit status."""
    if isinstance(err, KeyboardInterrupt):
        err_console.print(f"[red]interrupted[/]: processes stopped; partial run in {run_dir}")
        return 130
    err_console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
    return 1


def cmd_run(args: argparse.Namespace) -> int:
    """Run a scenario distributed: plant, recorder and one agent process per robot."""
    from ...bus.faults import stalls_lockstep
    from ..launch.launcher import ChildFailed, Launcher, ProcessSpawn, terminate_as_interrupt
    from ..launch.process_faults import with_cli_faults

    console = StdoutConsole()
    _check_lockstep_timeout(args.lockstep_timeout)
    _check_can(args.can)
    sc, _ = read_scenario(args.scenario, args.set)
    overrides = [*args.set, *with_cli_faults(sc.faults.process, args.fault)]
    if args.fault:
        sc, _ = read_scenario(args.scenario, overrides)
    _check_fleet(sc.n, "formation run")
    if args.mode == "lockstep" and args.lockstep_timeout is None and (why := stalls_lockstep(sc)):
        raise UsageError(why)
    if args.rt_priority and args.mode != "realtime":
        raise UsageError("--rt-priority is for --mode realtime: lockstep has no deadlines, and a plant and agents "
                         "under SCHED_FIFO would take the cycles the recorder needs to keep pace")
    run_dir = _run_dir(args.out, sc.name, args.force)
    launcher = Launcher(args.scenario, sc, overrides, run_dir, mode=args.mode, can=args.can, secure=args.secure,
                        lockstep_timeout=args.lockstep_timeout, bitrate=args.bitrate, rt_priority=args.rt_priority)
    if args.live is not None:
        try:
            launcher.serve_live(*args.live)
        except OSError as err:
            raise UsageError(f"--live {args.live[0]}:{args.live[1]}: {err}") from None
    if args.spawn == "fresh":
        launcher.spawner = ProcessSpawn(fresh=True)
    if args.spawn == "container":
        launcher.use_containers(args.image)
        if not args.quiet:
            console.print(f"every process in a container of [bold]{escape(args.image)}[/] (host network)")
    if not args.quiet:
        console.print(f"run [bold]{launcher.run_id}[/]: {sc.n} agents, {args.mode}, plant at {launcher.endpoint}")
        if launcher.rt_priority:
            console.print(f"plant and agents under SCHED_FIFO {launcher.rt_priority} (--rt-priority)")
        if launcher.security:
            console.print(f"secure: mutual TLS, a password per process, access control; keys in "
                          f"{launcher.security.outdir}")
    if launcher.rt_note:
        print(f"warning: {launcher.rt_note}", file=sys.stderr)
    if launcher.live_url is not None:
        from ...bus.foxglove_ws import app_url

        console.print(f"live: [bold]{launcher.live_url}[/] (Foxglove: open connection, Foxglove WebSocket; or "
                      f"{app_url(launcher.live_url)})", highlight=False)
    if launcher.faults is not None and not args.quiet:
        console.print(f"process faults: {len(sc.faults.process)} ({', '.join(f.action for f in sc.faults.process)})")
    try:
        with terminate_as_interrupt():  # SIGTERM stops the run as Ctrl-C does
            try:
                launcher.start()
                with _progress(console, args.quiet) as bar:
                    task = bar.add_task(f"{args.mode} {sc.name}", total=sc.steps + 1)
                    launcher.supervise(lambda st: bar.update(task, completed=st.step + (st.state == "finished")))
            finally:
                launcher.stop_all()
    except (ChildFailed, KeyboardInterrupt) as err:
        return _run_ended(err, run_dir)
    if launcher.faults is not None:
        for line in [] if args.quiet else launcher.faults.summary():
            console.print(f"fault: {escape(line)}", highlight=False)
        if launcher.faults.recorder_killed:
            console.print(f"the recorder was killed (scenario fault): {run_dir / 'run.mcap'} is unfinished; "
                          f"salvage it with 'formation recover {run_dir}'", highlight=False)
            return 0
    _finish(console, _analysed(console, args.quiet, run_dir / "run.mcap"), run_dir, plots=not args.no_plots,
            quiet=args.quiet)
    if not args.quiet:
        console.print(f"run directory: [bold]{escape(str(run_dir))}[/]")
    return 0


def cmd_soak(args: argparse.Namespace) -> int:
    """A long run with every agent: RSS, descriptors and latency over time; exit 1 unless they stay flat."""
    from ..tables import Table

    from ..launch.launcher import ChildFailed, terminate_as_interrupt
    from ..launch.soak import soak

    if not args.minutes > 0 or not args.interval > 0:
        raise UsageError("--minutes and --interval must be > 0")
    console = StdoutConsole()
    _check_can(args.can)
    overrides = [*args.set, f"duration={args.minutes * 60:g}"]
    sc, _ = read_scenario(args.scenario, overrides)
    run_dir = args.out or Path("runs") / f"{sc.name}-soak-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = _run_dir(run_dir, sc.name, args.force)
    try:
        with terminate_as_interrupt(), _progress(console, args.quiet) as bar:
            task = bar.add_task(f"soak {sc.name}", total=sc.steps + 1)
            result = soak(args.scenario, sc, overrides, run_dir, mode=args.mode, can=args.can, interval=args.interval,
                          on_status=lambda st: bar.update(task, completed=st.step + (st.state == "finished")))
    except (ChildFailed, KeyboardInterrupt) as err:
        return _run_ended(err, run_dir)
    table = Table(title=f"soak: {sc.name}, {args.mode}, {args.minutes:g} min (RSS in MiB, first and last third)")
    for col in ["process", "RSS first", "RSS last", "growth", "MiB/min", "FDs first", "FDs last", "flat"]:
        table.add_column(col, justify="right")
    for name, p in result["processes"].items():
        if p["flat"] is None:
            table.add_row(name, *["-"] * 6, "too few samples")
            continue
        table.add_row(name, f"{p['rss_first_mb']:.1f}", f"{p['rss_last_mb']:.1f}", f"{p['rss_growth_mb']:+.1f}",
                      f"{p['rss_slope_mb_per_min']:+.2f}", str(p["fds_first"]), str(p["fds_last"]),
                      "yes" if p["flat"] else "[red]no[/]")
    console.print(table)
    lat = result["latency"]
    first, last = lat["first_third"], lat["last_third"]
    if first["n"] and last["n"]:
        console.print(f"perception to command: first third p50 {first['p50_ms']:.2f} ms p99 {first['p99_ms']:.2f} ms, "
                      f"last third p50 {last['p50_ms']:.2f} ms p99 {last['p99_ms']:.2f} ms: "
                      + ("not growing" if lat["flat"] else "[red]growing[/]")
                      + (f" (machine load {result['load']['first_third']:.1f} then {result['load']['last_third']:.1f})"
                         if result["load"]["first_third"] is not None else ""))
    console.print(("[green]flat[/]" if result["ok"] else "[red]not flat[/]")
                  + f": {run_dir / 'soak.json'}, {run_dir / 'soak.png'}")
    return 0 if result["ok"] else 1


def cmd_certs(args: argparse.Namespace) -> int:
    """Write a run's CA, certificates, passwords and per-process Zenoh configs."""
    from ...bus.keys import check_run_id
    from ...bus.security import write_run_security

    try:
        check_run_id(args.run)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if (args.outdir / "ca.pem").exists() and not args.force:
        raise FileExistsError(f"{args.outdir} already holds credentials (ca.pem): choose another OUTDIR or "
                              "pass --force")
    sc = read_scenario(args.scenario, args.set)[0] if args.scenario else None
    if args.set and sc is None:
        raise UsageError("--set overrides the --scenario: give one")
    robots = args.robots if args.robots is not None else sc.n if sc is not None else 5
    if not 1 <= args.port <= 65535:
        raise UsageError("--port must be 1-65535")
    _check_fleet(robots, "formation certs --robots")
    sec = write_run_security(args.outdir, args.run, robots, hosts=tuple(args.hosts), port=args.port,
                             days=args.days)
    console = Console(soft_wrap=True)  # one line per process, to copy
    console.print(f"run {escape(args.run)}: CA, certificates and Zenoh configs in [bold]{escape(str(sec.outdir))}[/] "
                  f"(keys and configs mode 0600)")
    digest = f" --scenario-digest {sc.digest()}" if sc is not None else ""
    for name in ["plant", "recorder", "launcher", *(f"agent-{i}" for i in sec.agents)]:
        takes = digest if name == "recorder" or name.startswith("agent-") else ""
        console.print(f"  {name:10} --zenoh-config {sec.config(name)}{takes}", highlight=False, markup=False)
    if sc is not None:
        console.print(f"scenario {sc.name} ({args.scenario}{''.join(f' --set {s}' for s in args.set)}): sha256 "
                      f"{sc.digest()}; with --scenario-digest the recorder and agents take only it", highlight=False,
                      markup=False)
    return 0


def cmd_compose(args: argparse.Namespace) -> int:
    """Write the docker-compose file of a scenario: plant, recorder and one agent service per robot."""
    from ..launch.containers import compose_for

    sc, _ = read_scenario(args.scenario, args.set)
    _check_fleet(sc.n, "formation compose")
    text = compose_for(args.scenario, sc.n, args.output, args.set)
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
        err_console.print(f"{args.output}: plant, recorder and {sc.n} agents; start with "
                          f"'docker-compose -f {args.output} up'", highlight=False, markup=False)
    err_console.print(f"scenario {sc.name}: sha256 {sc.digest()}; FORMATION_SCENARIO_DIGEST={sc.digest()} has the "
                      "recorder and agents take only it (without, they take the plant's reply)", highlight=False,
                      markup=False)
    return 0


def _digest_arg(p: argparse.ArgumentParser) -> None:
    """``--scenario-digest``: which scenario an agent or recorder takes from the replies to its query."""
    p.add_argument("--scenario-digest", metavar="SHA256",
                   help="take only the scenario with this sha256 (formation run passes it; formation certs "
                        "--scenario and formation compose print it); default: only the plant's reply (the Zenoh "
                        "router's), whatever other queryables answer")


def runtime_args(p: argparse.ArgumentParser, role: str) -> None:
    """What a process started alone takes (plant, agent, record): run id, CAN bus, Zenoh endpoint and
    config, bitrate and boot timeout."""
    from ...bus.session import DEFAULT_ENDPOINT

    p.add_argument("--run", default="run", help="run id: the key space formation/<run>/ (default 'run')")
    p.add_argument("--can", default="auto", help="CAN bus: auto (vcan0 if SocketCAN works, else the Zenoh "
                                                 "transport), socketcan:IFACE, zenoh:CHANNEL, virtual:CHANNEL")
    if role == "plant":
        p.add_argument("--listen", type=_endpoint,
                       help=f"Zenoh endpoint to listen on (default: the --zenoh-config file's, "
                            f"else {DEFAULT_ENDPOINT})")
    else:
        p.add_argument("--connect", type=_endpoint,
                       help=f"the plant's Zenoh endpoint (default: the --zenoh-config file's, else {DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", type=Path, help="JSON5 Zenoh config to start from (TLS, access control); "
                                                     "multicast scouting and gossip stay off")
    _bitrate_arg(p)
    p.add_argument("--boot-timeout", type=float, default=60.0, help="seconds to wait for the other processes")


def add_run(sub: argparse._SubParsersAction) -> None:
    """``formation run``."""
    from ...plant import RESEND

    p = sub.add_parser("run", help="run a scenario distributed: plant, recorder and one agent process per robot")
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep: deterministic, equals formation sim; realtime: 5 ms wall-clock steps")
    p.add_argument("--lockstep-timeout", type=float, default=None, metavar="S",
                   help="lockstep: give up on a step's missing commands after S s and go on (counted per robot); "
                        "by default the plant waits for every live agent however long, sending the perception "
                        f"again every {RESEND:g} s, so the run equals formation sim however slow the machine")
    p.add_argument("--can", default="auto", help="CAN bus for the wheel-force frames (see formation agent --help)")
    _bitrate_arg(p)
    _rt_priority_arg(p, None, "realtime: the plant's and the agents' Linux SCHED_FIFO priority (default 10; 0: "
                              "normal priority), so that the rest of the machine cannot delay their 5 ms deadlines; "
                              "needs root, CAP_SYS_NICE or ulimit -r N, else a warning and normal priority. Not for "
                              "containers (--spawn container runs them at normal priority)")
    p.add_argument("--spawn", choices=["process", "fresh", "container"], default="process",
                   help="process: each child a local process, forked from a fork server that imported the "
                        "project once; fresh: each a new Python interpreter (python -m formation.tools.cli); "
                        "container: each a 'docker run' of --image (host network, the run directory bind-mounted)")
    p.add_argument("--image", default="formation:latest",
                   help="image for --spawn container, built from docker/Dockerfile (default formation:latest)")
    p.add_argument("-o", "--out", type=Path, help="run directory (default runs/<scenario>-<time>/)")
    _set_arg(p)
    p.add_argument("--force", action="store_true", help="overwrite a run already in --out")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no table")
    p.add_argument("--secure", action="store_true",
                   help="mutual TLS, a password per process and the plant's access control (formation certs, "
                        "into <run dir>/security/)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="a process fault besides the scenario's [[faults.process]]: ACTION[:ROBOT]@AT[+AFTER], "
                        "AT in s of run time: kill:3@5+2 (SIGKILL agent 3, restart it 2 s later), stop:2@4+3 "
                        "(SIGSTOP agent 2, SIGCONT 3 s later), kill_recorder@6, kill_plant@8 (repeatable)")
    p.add_argument("--live", type=_ws_address, nargs="?", const=("127.0.0.1", 8765), default=None,
                   metavar="HOST:PORT",
                   help="watch the run in Foxglove while it runs: a formation live process serves it on the "
                        "Foxglove WebSocket protocol (default 127.0.0.1:8765)")
    p.set_defaults(func=cmd_run)


def add_soak(sub: argparse._SubParsersAction) -> None:
    """``formation soak``."""
    p = sub.add_parser("soak", help="a long distributed run (default V-B, realtime, 10 min): every process's RSS "
                                    "and open descriptors and the latency over time, judged flat or not")
    p.add_argument("scenario", type=Path, nargs="?", default=Path("scenarios/flocking.toml"),
                   help="scenario TOML file (default scenarios/flocking.toml); its duration becomes --minutes")
    p.add_argument("--minutes", type=float, default=10.0, help="run time in minutes (default 10)")
    p.add_argument("--interval", type=float, default=5.0, help="s between samples of the processes (default 5)")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="realtime")
    p.add_argument("--can", default="auto", help="CAN bus for the wheel-force frames (see formation agent --help)")
    p.add_argument("-o", "--out", type=Path, help="run directory (default runs/<scenario>-soak-<time>/)")
    _set_arg(p)
    p.add_argument("--force", action="store_true", help="overwrite a run already in --out")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_soak)


def add_certs(sub: argparse._SubParsersAction) -> None:
    """``formation certs``."""
    p = sub.add_parser("certs", help="a run's CA, certificates, passwords and per-process Zenoh configs "
                                     "(mutual TLS and access control: who may talk)")
    p.add_argument("outdir", type=Path, help="directory to write them to")
    p.add_argument("--run", default="run", help="run id the access control is written for (default 'run')")
    p.add_argument("--robots", type=int, help="number of agents, agent-1..agent-N (default: the --scenario's, "
                                              "else 5)")
    p.add_argument("--scenario", type=Path, help="scenario TOML of the run: its sha256 is printed for the "
                                                 "agents' and recorder's --scenario-digest")
    _set_arg(p, "override, with --scenario, as for sim (pass the same to the plant)")
    p.add_argument("--hosts", nargs="+", default=["127.0.0.1", "localhost"], metavar="HOST",
                   help="addresses the plant is reached at: its certificate's names; the configs connect to "
                        "the first (default 127.0.0.1 localhost)")
    p.add_argument("--port", type=int, default=7447, help="the plant's TLS port in the configs (7447)")
    p.add_argument("--days", type=int, default=30, help="validity of the certificates in days (30)")
    p.add_argument("--force", action="store_true", help="replace credentials already in OUTDIR")
    p.set_defaults(func=cmd_certs)


def add_plant(sub: argparse._SubParsersAction) -> None:
    """``formation plant``."""
    p = sub.add_parser("plant", help="the plant process alone (world, sensors, motor drivers; Zenoh router)")
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    _set_arg(p)
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--watchdog", type=float, default=0.05, help="motor-driver watchdog, s without a valid command")
    p.add_argument("--lockstep-timeout", type=float, default=None, metavar="S",
                   help="lockstep: give up on a step's missing commands after S s (default: wait for every live agent)")
    p.add_argument("--wait-for-recorder", action="store_true",
                   help="start stepping only once a recorder is alive too (so the recording is complete)")
    p.add_argument("--live-rate", type=_rate, default=20.0, metavar="HZ",
                   help="truths per second of run time also put on live/truth for formation live (default 20; "
                        "0: none)")
    _process_rt_priority_arg(p, "the plant's")
    runtime_args(p, "plant")
    p.set_defaults(func=cmd_plant)


def add_agent(sub: argparse._SubParsersAction) -> None:
    """``formation agent``."""
    p = sub.add_parser("agent", help="one robot's agent process alone")
    p.add_argument("--id", type=int, required=True, help="robot number, 1-based")
    p.add_argument("--scenario", type=Path, help="scenario TOML (default: ask the plant)")
    _set_arg(p, "override, with --scenario")
    p.add_argument("--perception-timeout", type=float, default=0.25,
                   help="s without perception before safe stop (zero force)")
    p.add_argument("--on-plant-loss", choices=["exit", "wait"], default="wait",
                   help="the plant's liveliness token gone: safe stop at once, then exit (code 3) after "
                        "--plant-loss-timeout, or wait in safe stop (default) until it returns or SIGTERM")
    p.add_argument("--plant-loss-timeout", type=float, default=2.0, metavar="S",
                   help="with --on-plant-loss exit: s in safe stop without the plant before exiting (2)")
    _digest_arg(p)
    _process_rt_priority_arg(p, "the agent's")
    runtime_args(p, "agent")
    p.set_defaults(func=cmd_agent)


def _rt_priority_arg(p: argparse.ArgumentParser, default: int | None, help: str) -> None:
    """``--rt-priority N``: a SCHED_FIFO priority 1..99 (tools.launch.priority), 0 for normal priority."""
    from ..launch.priority import MAX_RT_PRIORITY

    p.add_argument("--rt-priority", type=_whole(0, MAX_RT_PRIORITY, "a SCHED_FIFO priority; 0 for none"),
                   default=default, metavar="N", help=help)


def _process_rt_priority_arg(p: argparse.ArgumentParser, whose: str) -> None:
    _rt_priority_arg(p, 0, f"run {whose} threads under Linux SCHED_FIFO priority N (1..99; default 0: normal "
                           "priority), so that the rest of the machine cannot delay its 5 ms deadlines; needs root, "
                           "CAP_SYS_NICE or ulimit -r N, else a warning")


def add_record(sub: argparse._SubParsersAction) -> None:
    """``formation record``."""
    p = sub.add_parser("record", help="the recorder process alone: the run's messages and CAN frames to MCAP")
    p.add_argument("-o", "--output", type=Path, required=True, help="MCAP file to write")
    p.add_argument("--force", action="store_true", help="overwrite --output")
    p.add_argument("--views-on-stop", type=_whole(0, 10**9, "truths"), default=None, metavar="N",
                   help="stopped by SIGTERM or Ctrl-C, still write the derived channels (decoded CAN frames, "
                        "Foxglove views) of up to N truths (default 3000, 15 s of a run: about 1 s for 5 robots); "
                        "beyond, the file is finished without them and formation recover adds them")
    # 0..19: raising a process's priority needs privileges no run should have
    p.add_argument("--nice", type=_whole(0, 19, "a niceness; 0 keeps the priority"), default=0, metavar="N",
                   help="lower the recorder's CPU priority by N (0..19, default 0): on a busy machine the plant and "
                        "the agents, which have deadlines, then go first and the recorder's queues hold what waits "
                        "(formation run --mode realtime gives 10); in lockstep it must keep pace")
    _digest_arg(p)
    runtime_args(p, "recorder")
    p.set_defaults(func=cmd_record)


def add_live(sub: argparse._SubParsersAction) -> None:
    """``formation live``."""
    from ...bus.session import DEFAULT_ENDPOINT

    p = sub.add_parser("live", help="serve a running fleet to Foxglove over its WebSocket protocol (3D scene, "
                                    "plots, agent states), as foxglove_bridge does for ROS")
    p.add_argument("--run", required=True, help="run id (formation run prints it)")
    p.add_argument("--connect", type=_endpoint,
                   help=f"the plant's Zenoh endpoint (default: the --zenoh-config file's, else {DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", type=Path, help="JSON5 Zenoh config to start from (TLS, access control); "
                                                     "multicast scouting and gossip stay off")
    p.add_argument("--address", type=_ws_address, default=("127.0.0.1", 8765), metavar="HOST:PORT",
                   help="where the WebSocket server listens (default 127.0.0.1:8765, this machine only; "
                        "0.0.0.0:8765 to let other hosts connect)")
    p.add_argument("--boot-timeout", type=float, default=60.0, help="seconds to wait for the plant")
    p.add_argument("--nice", type=_whole(0, 19, "a niceness; 0 keeps the priority"), default=0, metavar="N",
                   help="lower the live view's CPU priority by N (0..19, default 0): the plant and the agents, "
                        "which have deadlines, go first")
    p.add_argument("--idle", action="store_true",
                   help="run only on CPU time nothing else wants (Linux SCHED_IDLE; formation run --mode realtime "
                        "gives it): a busy machine slows the view, never the run")
    _digest_arg(p)
    p.set_defaults(func=cmd_live)


def add_compose(sub: argparse._SubParsersAction) -> None:
    """``formation compose``."""
    p = sub.add_parser("compose", help="write a docker-compose file for a scenario: plant, recorder and one "
                                       "agent container per robot (see docker/compose.yml)")
    p.add_argument("scenario", type=Path, help="scenario TOML file; its directory is mounted into the containers")
    _set_arg(p, "override, as for sim (passed on to the plant)")
    p.add_argument("-o", "--output", type=Path, help="compose file to write (default: standard output)")
    p.set_defaults(func=cmd_compose)
