"""The ``formation`` command line."""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import os
import re
import select
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.text import Text
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from ..bus.recording import RecordingError, project_version
from ..bus.scenario import ScenarioError, check_digest, read_scenario
from ..bus.schemas import SCHEMAS, json_schema
from .signals import stop_on_signals

err_console = Console(stderr=True, soft_wrap=True, emoji=False)  # no :name: in a message becomes an emoji


PIPED_WIDTH = 160  # columns of a console whose output goes to a pipe or file (rich's default there is 80)


class StdoutConsole(Console):
    """A rich console on standard output whose closed pipe raises BrokenPipeError (rich's own exits 1).

    main() then ends every command the same way: quietly, with 141 (128 + SIGPIPE). Piped
    (and COLUMNS unset) it is PIPED_WIDTH wide: a line to grep, not a table folded to 80 columns.
    """

    def __init__(self, **kwargs: object) -> None:
        if "width" not in kwargs and not os.environ.get("COLUMNS") and not sys.stdout.isatty():
            kwargs["width"] = PIPED_WIDTH
        super().__init__(**kwargs)

    def on_broken_pipe(self) -> None:
        self.quiet = True
        raise BrokenPipeError(errno.EPIPE, "standard output closed")


MAX_SWEEP_ROWS = 40  # seeds listed in formation sweep's table


class UsageError(ValueError):
    """A command line that cannot be carried out as given."""


def _progress(console: Console, quiet: bool, unit: str = "steps") -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn(unit), TimeElapsedColumn(), TimeRemainingColumn(),
                    console=console, disable=quiet, transient=False)


def _run_dir(out: Path | None, name: str, force: bool) -> Path:
    run_dir = out or Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    if (run_dir / "run.mcap").exists():
        if not force:
            raise FileExistsError(f"{run_dir} already holds a run (run.mcap): choose another --out or pass --force")
        (run_dir / "run.mcap").unlink()  # the recorder of a distributed run refuses a file that exists
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def _status(console: Console, quiet: bool, text: str):
    """A spinner with ``text`` while work without steps runs (nothing when quiet or not on a terminal)."""
    return contextlib.nullcontext() if quiet else console.status(Text(text))  # Text: a path is not markup


def _analysed(console: Console, quiet: bool, path: Path):
    """tools.report.analyse of a recording, under a spinner: the series, metrics and report of a run."""
    from .report import analyse

    with _status(console, quiet, f"report: reading {path} and computing the metrics"):
        return analyse(path)


def _finish(console: Console, analysis, run_dir: Path | None, plots: bool, quiet: bool) -> None:
    """Write report.json and plots for a recorded run and show the table."""
    from .report import notes, report_table, runtime_table, write_report

    if run_dir is not None:
        write_report(analysis.report, run_dir / "report.json")
    if plots and run_dir is not None:
        with _status(console, quiet, "plots") as status:
            from .plots import make_plots

            def drawing(name: str) -> None:
                if status is not None:
                    status.update(Text(f"plots: {run_dir / 'plots' / name}"))

            make_plots(analysis.series, run_dir / "plots", formation_error=analysis.errors,
                       lyapunov=analysis.lyapunov, progress=drawing)
    if not quiet:
        console.print(report_table(analysis.report))
        if analysis.report.runtime is not None:
            console.print(runtime_table(analysis.report.runtime, analysis.report.cpu_ms_per_step))
    for note in notes(analysis.report):
        err_console.print(f"[yellow]note:[/] {escape(note)}")


def cmd_sim(args: argparse.Namespace) -> int:
    """Run a scenario in one process and write a run directory."""
    from .sim import run_sim

    console = StdoutConsole()
    sc, text = read_scenario(args.scenario, args.set)
    if args.record_every < 1 or (args.record_every > 1 and args.record != "truth"):
        raise UsageError("--record-every K (K >= 1) decimates --record truth only")
    run_dir = None if args.record == "none" else _run_dir(args.out, sc.name, args.force)
    mcap_path = None if run_dir is None else run_dir / "run.mcap"
    started = time.perf_counter()
    with _progress(console, args.quiet) as bar:
        task = bar.add_task(f"sim {sc.name}", total=sc.steps + 1)
        every = max(1, (sc.steps + 1) // 200)

        def tick(k: int) -> None:
            if k % every == 0 or k == sc.steps:
                bar.update(task, completed=k + 1)

        run_sim(sc, mcap_path, source_text=text, progress=tick, record=args.record, record_every=args.record_every)
    if mcap_path is None:
        wall = time.perf_counter() - started
        if not args.quiet:
            console.print(f"{sc.n} robots, {sc.steps + 1} steps in {wall:.2f} s = {(sc.steps + 1) / wall:.0f} "
                          f"steps/s ({(sc.steps + 1) * sc.dt / wall:.2f}x real time); nothing recorded (--record none)")
        return 0
    _finish(console, _analysed(console, args.quiet, mcap_path), run_dir, plots=not args.no_plots, quiet=args.quiet)
    if not args.quiet:
        console.print(f"run directory: [bold]{escape(str(run_dir))}[/]")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Recompute the report of a recording."""
    from .metrics import report_keys
    from .report import analyse, report_dict, write_report

    if args.keys:
        for key, meaning in report_keys().items():
            print(f"{key}\t{meaning}")
        return 0
    if args.run is None:
        raise UsageError("report needs a RUN (run directory or .mcap file), or --keys")
    analysis = analyse(args.run)
    if args.output:
        write_report(analysis.report, args.output)
    if args.json:
        print(json.dumps(report_dict(analysis.report), indent=2))
    else:
        _finish(StdoutConsole(), analysis, None, plots=False, quiet=False)
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    """Draw the figures of a recording."""
    from .plots import make_plots
    from .report import analyse

    analysis = analyse(args.run)
    run = Path(args.run)
    out = args.out or ((run if run.is_dir() else run.parent) / "plots")
    for path in make_plots(analysis.series, out, formation_error=analysis.errors, lyapunov=analysis.lyapunov):
        print(path)
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run a scenario over many seeds (and a --grid of parameters) and summarise the results."""
    from .tables import Table

    from .report import fmt
    from .sweep import grid_points, parse_grid, parse_seeds, sweep, toml_value, write_sweep
    from .sweep_plots import grid_heatmap, starts_map, time_to_form

    console = StdoutConsole()
    try:
        seeds = parse_seeds(args.seeds)
        axes = parse_grid(args.grid)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if args.chunk < 1:
        raise UsageError(f"--chunk {args.chunk}: give at least 1 seed per batch")
    if args.keep_runs and args.scheduler:
        raise UsageError("--keep-runs records on this machine; it does not go with --scheduler (the runs would be "
                         "written on the workers' hosts)")
    sc, _ = read_scenario(args.scenario, args.set)
    if sc.initial is None:
        err_console.print("[yellow]note:[/] the scenario lists fixed poses, so every seed starts the same; "
                          "for random starts add --set robots=[] --set 'initial.box=[xmin,ymin,xmax,ymax]'")
    points = grid_points(axes)
    sets_of = [[*args.set, *(f"{k}={toml_value(v)}" for k, v in point.items())] for point in points]
    names = [re.sub(r"[^A-Za-z0-9._=+-]", "_", "-".join(f"{k}={v}" for k, v in point.items()))[:200]
             for point in points]  # file and directory names: no '/', spaces or quotes from the values
    for sets in sets_of:  # every combination is a valid scenario, checked before any run
        read_scenario(args.scenario, sets)
    out = args.out or Path("runs") / f"{sc.name}-sweep-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    results = []
    with _progress(console, args.quiet, "runs") as bar:
        task = bar.add_task(f"sweep {sc.name}", total=len(seeds) * len(points))
        for point, sets, name in zip(points, sets_of, names):
            keep = (out / name if point else out) if args.keep_runs else None
            rows = sweep(str(args.scenario), sets, seeds, jobs=args.jobs, keep_dir=keep, scheduler=args.scheduler,
                         chunk=args.chunk, on_done=lambda k: bar.advance(task, k))
            results.append((point, sets, rows))
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    if not axes:
        _, sets, rows = results[0]
        s = write_sweep(rows, out / "sweep.json", scheduler=args.scheduler)
        run_sc, _ = read_scenario(args.scenario, sets)
        figures = [starts_map(run_sc, rows, plots / "starts.png"),
                   time_to_form(rows, plots / "time_to_form.png", f"{sc.name}: {len(rows)} seeds")]
    else:
        grid = []
        for (point, sets, rows), name in zip(results, names):
            grid.append({"set": point, "summary": write_sweep(rows, out / f"sweep-{name}.json", set=point)})
        s = None
        (out / "sweep.json").write_text(json.dumps({"grid": grid, "axes": [{"key": k, "values": v} for k, v in axes],
                                                    "seeds": len(seeds)}, indent=2) + "\n")
        figures = [p for p in [grid_heatmap(axes, grid, plots / "grid.png", f"{sc.name}: success rate over "
                                            f"{len(seeds)} seeds")] if p is not None]
    if not args.quiet:
        if s is not None:
            _sweep_table(console, Table, fmt, sc.name, results[0][2], s)
        else:
            table = Table(title=f"sweep grid: {sc.name}, {len(seeds)} seeds each")
            for k, _ in axes:
                table.add_column(k, justify="right", min_width=len(k))
            for c in ("success", "95 % interval", "contacts", "local minima"):
                table.add_column(c, justify="right")
            for g in grid:
                gs = g["summary"]
                lo, hi = gs["success_interval_95"]
                table.add_row(*(str(g["set"][k]) for k, _ in axes), f"{gs['success_rate']:.1%}",
                              f"{lo:.1%}-{hi:.1%}", str(gs["contacts"]), str(gs["results"].get("local_minimum", 0)))
            console.print(table)
        for f in figures:
            console.print(f"plot: {f}")
        console.print(f"results: [bold]{out / 'sweep.json'}[/]")
    return 0


def _sweep_table(console: Console, Table, fmt, name: str, rows: list[dict], s: dict) -> None:
    """A sweep's rows (the first MAX_SWEEP_ROWS) and its summary line."""
    table = Table(title=f"sweep: {name}")
    cols = ["seed", "result", "minimum", "time_to_form", "formation_error_final", "leader_target_distance_final",
            "min_robot_distance", "contacts"]
    for c in cols:
        table.add_column(c, justify="right")
    for r in rows[:MAX_SWEEP_ROWS]:
        table.add_row(*(fmt(r[c]) for c in cols))
    if len(rows) > MAX_SWEEP_ROWS:
        table.caption = f"the first {MAX_SWEEP_ROWS} of {len(rows)} seeds; all are in sweep.json"
    console.print(table)
    lo, hi = s["success_interval_95"]
    console.print(f"{s['runs']} runs: " + ", ".join(f"{k} {v}" for k, v in s["results"].items())
                  + f"; success rate {s['success_rate']:.1%} (95 % interval {lo:.1%}-{hi:.1%})")
    for kind, failed in s["failed_seeds"].items():
        shown = ", ".join(map(str, failed[:12])) + (", ..." if len(failed) > 12 else "")
        console.print(f"  {kind}: seeds {shown}")
    if s["failed_seeds"]:
        console.print("  (look at one with: formation sim SCENARIO --set seed=N, with the sweep's --set options)")


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the performance suite: every figure next to a baseline measured in the same run; bench.json."""
    from .bench import Bench, BenchOptions, bench_table, parse_list, parse_only, write_bench

    try:
        opts = BenchOptions(only=parse_only(args.only), quick=args.quick, output=args.output,
                            sizes=parse_list(args.sizes, "sizes"), agents=parse_list(args.agents, "agents"),
                            vcan=args.vcan, profile=args.profile, keep=args.keep)
    except ValueError as err:
        raise UsageError(str(err)) from None
    console = StdoutConsole()
    with Progress(TextColumn("[bold]bench"), BarColumn(), MofNCompleteColumn(), TextColumn("items"),
                  TimeElapsedColumn(), TextColumn("{task.description}"), console=console,
                  disable=args.quiet) as bar:
        task = bar.add_task("", total=len(opts.only))
        result = Bench(opts, lambda item, what: bar.update(task, description=f"{item}: {what}", advance=int(
            what == "done"))).run()
    write_bench(result, opts.output)
    if not args.quiet:
        console.print(bench_table(result))
    for item, err in result["errors"].items():
        err_console.print(f"[red]error:[/] {item}: {escape(err)}", highlight=False)
    if not args.quiet:
        console.print(f"results: [bold]{opts.output}[/]")
    return 1 if result["errors"] else 0


def _setup_logging(verbose: bool = False) -> None:
    import logging

    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s.%(msecs)03d %(name)s %(levelname)s %(message)s", datefmt="%H:%M:%S")


def _zenoh_options(args: argparse.Namespace, role: str):
    from ..bus.session import client_options, router_options

    if role == "plant":
        return router_options(args.listen, args.zenoh_config)
    return client_options(args.connect, args.zenoh_config, timeout=args.boot_timeout)


def _check_lockstep_timeout(timeout: float | None) -> None:
    """UsageError unless --lockstep-timeout is absent (wait for every live agent) or a time above 0."""
    if timeout is not None and not timeout > 0:
        raise UsageError(f"--lockstep-timeout {timeout}: give a time in s above 0")


def cmd_plant(args: argparse.Namespace) -> int:
    """Run the plant process of a distributed run."""
    from ..plant.runtime import Plant, PlantOptions

    _check_lockstep_timeout(args.lockstep_timeout)
    _setup_logging()
    sc, _ = read_scenario(args.scenario, args.set)
    if args.live_rate > 1.0 / sc.dt:
        raise UsageError(f"--live-rate {args.live_rate:g}: at most the step rate, {1.0 / sc.dt:g} Hz")
    opts = PlantOptions(scenario=sc, run=args.run, zenoh=_zenoh_options(args, "plant"), mode=args.mode,
                        can=args.can, bitrate=args.bitrate, watchdog=args.watchdog,
                        lockstep_timeout=args.lockstep_timeout, boot_timeout=args.boot_timeout,
                        wait_for_recorder=args.wait_for_recorder, live_rate=args.live_rate)
    stop_on_signals(opts.stop)
    from ..bus.security import AclAudit, acl_enabled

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
    from ..agent.runtime import Agent, AgentOptions

    _setup_logging()
    sc = read_scenario(args.scenario, args.set)[0] if args.scenario else None
    opts = AgentOptions(robot_id=args.id, run=args.run, zenoh=_zenoh_options(args, "agent"), can=args.can,
                        bitrate=args.bitrate,
                        perception_timeout=args.perception_timeout, scenario=sc, boot_timeout=args.boot_timeout,
                        on_plant_loss=args.on_plant_loss, plant_loss_timeout=args.plant_loss_timeout,
                        scenario_digest=_digest(args))
    stop_on_signals(opts.stop)
    return Agent(opts).run()


def cmd_record(args: argparse.Namespace) -> int:
    """Run the recorder process of a distributed run."""
    from ..bus.recorder import RecorderNode, RecorderOptions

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


def _ws_address(text: str) -> tuple[str, int]:
    """An argparse type: a Foxglove WebSocket HOST:PORT (bus.foxglove_ws.parse_address)."""
    from ..bus.foxglove_ws import parse_address

    try:
        return parse_address(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def cmd_live(args: argparse.Namespace) -> int:
    """Serve a running fleet on the Foxglove WebSocket protocol (the 3D scene, the Plot channels, the statuses)."""
    from ..bus.foxglove_ws import app_url
    from .live import LiveOptions, LiveView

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
    from .launcher import check_fleet

    try:
        check_fleet(n, what)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _check_can(spec: str) -> None:
    """Refuse a --can that no process of a distributed run could open, before any child starts."""
    from ..bus.can_bus import parse_can_spec, socketcan_available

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
    from ..bus.faults import stalls_lockstep
    from .launcher import ChildFailed, Launcher, terminate_as_interrupt
    from .process_faults import with_cli_faults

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
    run_dir = _run_dir(args.out, sc.name, args.force)
    launcher = Launcher(args.scenario, sc, overrides, run_dir, mode=args.mode, can=args.can, secure=args.secure,
                        lockstep_timeout=args.lockstep_timeout, bitrate=args.bitrate)
    if args.live is not None:
        try:
            launcher.serve_live(*args.live)
        except OSError as err:
            raise UsageError(f"--live {args.live[0]}:{args.live[1]}: {err}") from None
    if args.spawn == "container":
        launcher.use_containers(args.image)
        if not args.quiet:
            console.print(f"every process in a container of [bold]{escape(args.image)}[/] (host network)")
    if not args.quiet:
        console.print(f"run [bold]{launcher.run_id}[/]: {sc.n} agents, {args.mode}, plant at {launcher.endpoint}")
        if launcher.security:
            console.print(f"secure: mutual TLS, a password per process, access control; keys in "
                          f"{launcher.security.outdir}")
    if launcher.live_url is not None:
        from ..bus.foxglove_ws import app_url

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
    from .tables import Table

    from .launcher import ChildFailed, terminate_as_interrupt
    from .soak import soak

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
    from ..bus.keys import check_run_id
    from ..bus.security import write_run_security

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
    from .containers import compose_for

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


def cmd_info(args: argparse.Namespace) -> int:
    """Show what a recording holds: run summary and per-channel counts, rates and gaps."""
    from .info import info_table, recording_info

    info = recording_info(args.run)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        StdoutConsole().print(info_table(info))
    return 0


def cmd_export_can(args: argparse.Namespace) -> int:
    """Write a recording's CAN frames to a candump/ASC/BLF/CSV/TRC log."""
    from .export import export_can

    console = Console(stderr=True)
    with _progress(console, args.quiet, "frames") as bar:
        task = bar.add_task("export", total=None)
        try:
            n = export_can(args.run, args.output, channel=args.channel, force=args.force,
                           progress=lambda done, total: bar.update(task, completed=done, total=total))
        except ValueError as err:  # unknown suffix, no CAN frames (FileExistsError is handled by main)
            raise UsageError(str(err)) from None
    if not args.quiet:
        console.print(f"{n} frames -> {args.output}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Play a recording back onto Zenoh (under another run's keys) and its CAN frames onto a CAN bus."""
    from ..bus.session import client_options, router_options
    from .replay import ReplayOptions, Replayer, Selection, parse_robots, summary_lines, summary_table

    console = Console(stderr=True, soft_wrap=True)
    if args.foxglove is not None:
        return _replay_foxglove(args, console)
    try:
        selection = Selection(topics=tuple(args.topics or ()), exclude=tuple(args.exclude or ()),
                              robots=parse_robots(args.robots) if args.robots else None,
                              can_channels=tuple(args.can_channel or ()), start=args.start, end=args.end)
    except ValueError as err:
        raise UsageError(str(err)) from None
    zopts = (router_options(args.listen, args.zenoh_config) if args.listen else
             client_options(args.connect, args.zenoh_config, timeout=args.connect_timeout))
    opts = ReplayOptions(args.run, run=args.target_run, prefix=args.prefix, zenoh=zopts,
                         publish_zenoh=not args.no_zenoh, can=None if args.no_can else args.can,
                         selection=selection, rate=args.rate, loops=None if args.loop else args.loops,
                         delay=args.delay)
    previous: dict = {}
    try:
        with Replayer(opts, say=lambda line: console.print(escape(line), highlight=False)) as replayer:
            previous = stop_on_signals(opts.stop)  # from here on Ctrl-C/SIGTERM end the play, not the process
            with _progress(console, args.quiet, "messages") as bar:
                task = bar.add_task("replay", total=None)
                stats = replayer.play(progress=lambda done, total: bar.update(task, completed=done, total=total))
    except ValueError as err:  # bad options, nothing selected, unusable recording or transport
        raise UsageError(str(err)) from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if not args.quiet:
        StdoutConsole().print(summary_table(stats))
    for line in summary_lines(stats, args.rate):
        print(line)
    return 0


def _replay_foxglove(args: argparse.Namespace, console: Console) -> int:
    """Serve a recording to the Foxglove app with its timeline until Ctrl-C or SIGTERM."""
    import threading

    from ..bus.foxglove_ws import app_url
    from .playback import Player

    host, port = args.foxglove
    stop = threading.Event()
    try:
        player = Player(args.run, host, port, stop=stop, say=lambda line: console.print(escape(line), highlight=False))
    except OSError as err:
        raise UsageError(f"--foxglove {host}:{port}: {err}") from None
    with player:
        previous = stop_on_signals(stop)
        try:
            print(f"replay: {player.url} (Foxglove: open connection, Foxglove WebSocket; or {app_url(player.url)}); "
                  f"{(player.end_ns - player.start_ns) / 1e9:.1f} s of {len(player.channels)} channels, paused at "
                  f"the start: play, pause, seek and speed from the app's timeline; Ctrl-C ends", flush=True)
            player.serve()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    print(f"replay: {player.sent} messages sent, {player.seeks} seeks", flush=True)
    return 0


def cmd_layout(args: argparse.Namespace) -> int:
    """Write a Foxglove layout for a run of N robots (import it in the app: Layouts, Import from file)."""
    from ..bus.zenoh_can import check_channel
    from .layout import foxglove_layout

    try:
        check_channel(args.can_channel)
    except ValueError as err:
        raise UsageError(f"--can-channel: {err}") from None
    try:
        text = json.dumps(foxglove_layout(args.robots, args.can_channel), indent=2) + "\n"
    except ValueError as err:
        raise UsageError(f"--robots {args.robots}: {err}") from None
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
        print(f"layout for {args.robots} robots: {args.output} (Foxglove: Layouts, Import from file)")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    """Re-drive today's agent code with a recording's perceptions; exit 1 if any command differs."""
    from .sweep import parse_seeds
    from .verify import verify_recording, verify_table

    robots = None
    if args.robots:
        try:
            robots = parse_seeds(args.robots)
        except ValueError:
            raise UsageError(f"--robots {args.robots!r}: expected robot numbers like 1,3 or 2-4") from None
    with _progress(err_console, args.quiet or args.json, "perceptions") as bar:
        task = bar.add_task("verify", total=None)
        result = verify_recording(args.run, args.set, robots,
                                  progress=lambda done, total: bar.update(task, completed=done, total=total))
    if args.json:
        print(json.dumps(result.as_dict(), indent=2))
    else:
        StdoutConsole().print(verify_table(result))
    problems = [p for p in (r.problem() for r in result.robots) if p]
    for problem in problems:
        err_console.print(f"[red]mismatch:[/] {escape(problem)}", highlight=False)
    if not problems and not args.json:
        print(f"verified: {sum(r.compared for r in result.robots)} commands reproduced")
    return 0 if result.ok else 1


def cmd_compare(args: argparse.Namespace) -> int:
    """Difference two recordings step by step and show their reports side by side."""
    from .compare import CompareError, compare_figure, compare_runs, metrics_table, robot_table

    if args.tolerance is not None and not args.tolerance >= 0:
        raise UsageError(f"--tolerance {args.tolerance}: must be a distance >= 0 in m")
    try:
        c = compare_runs(args.a, args.b)
    except CompareError as err:
        raise UsageError(str(err)) from None
    if args.output:
        compare_figure(c, args.output)
    if args.json:
        print(json.dumps(c.as_dict(args.tolerance), indent=2))
    else:
        console = StdoutConsole()
        console.print(robot_table(c))
        console.print(metrics_table(c))
        if args.output:
            console.print(f"figure: [bold]{args.output}[/]")
    for note in c.notes:
        err_console.print(f"[yellow]note:[/] {escape(note)}")
    if args.tolerance is not None and c.max_position > args.tolerance:
        err_console.print(f"[red]exceeded:[/] position difference {c.max_position:.6g} m > --tolerance "
                          f"{args.tolerance:g} m", highlight=False)
        return 1
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    """Salvage an unfinished (recorder killed) or damaged recording into a finished MCAP file."""
    from datetime import datetime, timezone

    from ..bus.recover import recover

    src = args.run / "run.mcap" if args.run.is_dir() else args.run
    if not src.is_file():
        raise UsageError(f"{src}: no such file")
    out = args.output or src.with_name(src.stem + ".recovered.mcap")
    if out.resolve() == src.resolve():
        raise UsageError("-o must differ from the input: recover never overwrites the original")
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists: choose another -o or pass --force")
    console = Console(stderr=True)
    with _progress(console, args.quiet, "bytes") as bar:
        task = bar.add_task("recover", total=src.stat().st_size)
        r = recover(src, out, progress=lambda done, total: bar.update(task, completed=done))

    def when(ns: int | None) -> str:
        return "-" if ns is None else f"{datetime.fromtimestamp(ns / 1e9, timezone.utc):%H:%M:%S.%f} UTC"

    span = (r.last_log_time_ns - r.first_log_time_ns) / 1e9 if r.first_log_time_ns is not None else 0.0
    console.print(f"{r.messages} messages on {r.channels} channels, {r.attachments} attachments, "
                  f"{r.metadata} metadata records: {span:.3f} s, {when(r.first_log_time_ns)} .. "
                  f"{when(r.last_log_time_ns)}")
    console.print(f"read {r.bytes_read} of {r.file_size} bytes; stopped: {escape(r.stopped)}")
    for what in r.skipped:
        console.print(f"skipped: {escape(what)}", highlight=False)
    if r.can_frames:
        console.print(f"decoded CAN frames (can/) derived from its captures: {r.can_frames} frames, "
                      "the recording had none")
    if r.views:
        console.print(f"Foxglove views (viz/) derived from {r.views} truths: the recording had none")
    print(out)
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    """Print the JSON Schema of the wire messages (and of report.json)."""
    import msgspec

    from .metrics import Report

    schemas = {name: json_schema(cls) for name, cls in SCHEMAS.items()}
    schemas["formation.Report"] = msgspec.json.schema(Report)
    if args.name:
        if args.name not in schemas:
            raise UsageError(f"unknown schema {args.name!r}; known: {', '.join(schemas)}")
        schemas = {args.name: schemas[args.name]}
    print(json.dumps(schemas if len(schemas) > 1 else next(iter(schemas.values())), indent=2))
    return 0


def _set_arg(p: argparse.ArgumentParser, help: str = "override, as for sim") -> None:
    """The repeatable ``--set KEY=VALUE`` scenario override every scenario-taking command has."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=help)


def _digest_arg(p: argparse.ArgumentParser) -> None:
    """``--scenario-digest``: which scenario an agent or recorder takes from the replies to its query."""
    p.add_argument("--scenario-digest", metavar="SHA256",
                   help="take only the scenario with this sha256 (formation run passes it; formation certs "
                        "--scenario and formation compose print it); default: only the plant's reply (the Zenoh "
                        "router's), whatever other queryables answer")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    from ..plant import RESEND

    parser = argparse.ArgumentParser(prog="formation", description=__doc__.strip() + " "
                                     "Decentralized formation control of unicycle robots (Liang & Lee).")
    parser.add_argument("--version", action="version", version=f"formation {project_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("sim", help="run a scenario in one process; write run.mcap, report.json and plots")
    p.add_argument("scenario", type=Path, help="scenario TOML file (see scenarios/)")
    p.add_argument("-o", "--out", type=Path, help="run directory (default runs/<scenario>-<time>/)")
    _set_arg(p, "override a scenario value, TOML syntax, e.g. --set gains.k_v=0.5 "
                "--set 'initial.box=[0,0,4,4]' --set robots=[] --set seed=3 (repeatable)")
    p.add_argument("--force", action="store_true", help="overwrite a run already in --out")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no table")
    p.add_argument("--record", choices=["all", "truth", "none"], default="all",
                   help="all: truth, every perception and control, Foxglove views (default); truth: the plant "
                        "truth only; none: no run directory, just the speed (big fleets: measure the math)")
    p.add_argument("--record-every", type=int, default=1, metavar="K",
                   help="with --record truth: every K-th step's truth (and the last)")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("report", help="recompute the metrics of a run from its recording alone")
    p.add_argument("run", type=Path, nargs="?", help="run directory or .mcap file")
    p.add_argument("--json", action="store_true", help="print report.json instead of a table")
    p.add_argument("-o", "--output", type=Path, help="also write the report to this JSON file")
    p.add_argument("--keys", action="store_true", help="list the report keys and their meaning")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("plot", help="draw the paper's figures from a recording")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    p.add_argument("-o", "--out", type=Path, help="directory for the PNGs (default: plots/ beside the recording)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("sweep", help="run a scenario over many seeds (random starts) and count the outcomes")
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument("--seeds", default="0-9", help="seeds, e.g. 0-19 or 1,4,7 (default 0-9)")
    _set_arg(p)
    p.add_argument("-j", "--jobs", type=int, default=2, help="local processes (default 2)")
    p.add_argument("-o", "--out", type=Path, help="directory for sweep.json (default runs/<scenario>-sweep-<time>/)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=[V,...]",
                   help="sweep at every combination of these values, e.g. --grid 'gains.k_p=[2,4,8]' (repeatable): "
                        "a table, one sweep-<point>.json each and a heat map of the success rate")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the batches as tasks on this Dask cluster, e.g. tcp://127.0.0.1:8786 (default: here)")
    p.add_argument("--chunk", type=int, default=100, help="most seeds in one batch of worlds (default 100)")
    p.add_argument("--keep-runs", action="store_true",
                   help="record every seed as a formation sim run under --out (one at a time: much slower)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no table")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("bench", help="performance suite: lockstep, realtime, recording, scale, CAN; each figure "
                                     "next to a baseline measured in the same run -> bench.json and a table")
    p.add_argument("--only", metavar="ITEMS", help="comma list of lockstep, realtime, recording, scale, can "
                                                   "(default all)")
    p.add_argument("--quick", action="store_true", help="short runs: the whole suite in a few minutes")
    p.add_argument("-o", "--output", type=Path, default=Path("bench.json"), help="results file (bench.json)")
    p.add_argument("--sizes", metavar="N,N", help="scale: fleet sizes (default 100,1000,10000)")
    p.add_argument("--agents", metavar="N,N", help="lockstep/realtime: agent counts (default 5,10,20; --quick 5,20)")
    p.add_argument("--vcan", action=argparse.BooleanOptionalAction, default=None,
                   help="can: also vcan0 inside user-mode Linux (default: yes, but not with --quick)")
    p.add_argument("--profile", action="store_true",
                   help="lockstep: one more run with the plant, agent 1 and the recorder under cProfile")
    p.add_argument("--keep", type=Path, metavar="DIR", help="keep the runs' directories and logs in DIR")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no table")
    p.set_defaults(func=cmd_bench)

    def runtime_args(p: argparse.ArgumentParser, role: str) -> None:
        from ..bus.session import DEFAULT_ENDPOINT

        p.add_argument("--run", default="run", help="run id: the key space formation/<run>/ (default 'run')")
        p.add_argument("--can", default="auto", help="CAN bus: auto (vcan0 if SocketCAN works, else the Zenoh "
                                                     "transport), socketcan:IFACE, zenoh:CHANNEL, virtual:CHANNEL")
        if role == "plant":
            p.add_argument("--listen", help=f"Zenoh endpoint to listen on (default: the --zenoh-config file's, "
                                            f"else {DEFAULT_ENDPOINT})")
        else:
            p.add_argument("--connect", help=f"the plant's Zenoh endpoint (default: the --zenoh-config file's, "
                                             f"else {DEFAULT_ENDPOINT})")
        p.add_argument("--zenoh-config", type=Path, help="JSON5 Zenoh config to start from (TLS, access control); "
                                                         "multicast scouting and gossip stay off")
        _bitrate_arg(p)
        p.add_argument("--boot-timeout", type=float, default=60.0, help="seconds to wait for the other processes")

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
    p.add_argument("--spawn", choices=["process", "container"], default="process",
                   help="process: each child a local process; container: each a 'docker run' of --image "
                        "(host network, the run directory bind-mounted)")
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
    runtime_args(p, "plant")
    p.set_defaults(func=cmd_plant)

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
    runtime_args(p, "agent")
    p.set_defaults(func=cmd_agent)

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

    from ..bus.session import DEFAULT_ENDPOINT

    p = sub.add_parser("live", help="serve a running fleet to Foxglove over its WebSocket protocol (3D scene, "
                                    "plots, agent states), as foxglove_bridge does for ROS")
    p.add_argument("--run", required=True, help="run id (formation run prints it)")
    p.add_argument("--connect", help=f"the plant's Zenoh endpoint (default: the --zenoh-config file's, "
                                     f"else {DEFAULT_ENDPOINT})")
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

    p = sub.add_parser("compose", help="write a docker-compose file for a scenario: plant, recorder and one "
                                       "agent container per robot (see docker/compose.yml)")
    p.add_argument("scenario", type=Path, help="scenario TOML file; its directory is mounted into the containers")
    _set_arg(p, "override, as for sim (passed on to the plant)")
    p.add_argument("-o", "--output", type=Path, help="compose file to write (default: standard output)")
    p.set_defaults(func=cmd_compose)

    p = sub.add_parser("info", help="what a recording holds: run summary, per-channel counts, rates, gaps")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON instead of tables")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("export-can", help="write a recording's CAN frames as candump .log, .asc, .blf, .csv or .trc")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    p.add_argument("-o", "--output", type=Path, required=True, help="output file; its suffix picks the format")
    p.add_argument("--channel", help="only this CAN channel (e.g. can0); default all, merged in time order")
    p.add_argument("--force", action="store_true", help="overwrite --output")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_export_can)

    p = sub.add_parser("replay", help="play a recording back onto Zenoh (under another run id) and a CAN bus, "
                                      "like ros2 bag play")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--run", dest="target_run", metavar="NAME",
                        help="publish under formation/NAME/ (default 'replay'; the recorded run's id only if given)")
    target.add_argument("--prefix", metavar="KEYEXPR", help="publish under this key prefix instead, e.g. bench/replay1")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--connect", metavar="ENDPOINT", help="client of this Zenoh router (default: the "
                                                             "--zenoh-config file's, else tcp/127.0.0.1:7447)")
    where.add_argument("--listen", metavar="ENDPOINT", help="be the Zenoh router others connect to, on this endpoint")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE",
                   help="JSON5 Zenoh config to start from; scouting and gossip stay off")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S", help="s to wait for the router (10)")
    cans = p.add_mutually_exclusive_group()
    cans.add_argument("--can", metavar="SPEC", help="also send the CAN frames on this bus: socketcan:IFACE, "
                                                    "zenoh:CHANNEL (under the target run), virtual:CHANNEL, auto")
    cans.add_argument("--no-can", action="store_true", help="no CAN replay (the default without --can)")
    p.add_argument("--no-zenoh", action="store_true", help="only the CAN frames, no Zenoh messages")
    p.add_argument("--can-channel", action="append", metavar="NAME",
                   help="only the frames recorded on this channel (topic can/NAME); repeatable; default all, merged")
    p.add_argument("-r", "--rate", type=float, default=1.0,
                   help="speed: 1 real time (default), 2 twice as fast, 0.5 half, 0 as fast as possible")
    p.add_argument("--start", type=float, metavar="S", help="only from S s after the recording's first message")
    p.add_argument("--end", type=float, metavar="S", help="only up to S s after the recording's first message")
    loops = p.add_mutually_exclusive_group()
    loops.add_argument("-l", "--loop", action="store_true", help="repeat until Ctrl-C")
    loops.add_argument("--loops", type=int, default=1, metavar="N", help="play N times (default 1)")
    p.add_argument("--delay", type=float, default=0.0, metavar="S",
                   help="s to wait after connecting, before the first message (time for subscribers to join)")
    p.add_argument("--topics", nargs="+", action="extend", metavar="GLOB",
                   help="only topics matching these globs (fnmatch, e.g. 'robot/3/*' plant/truth 'can/*')")
    p.add_argument("--exclude", nargs="+", action="extend", metavar="GLOB", help="leave out topics matching these globs")
    p.add_argument("--robots", metavar="IDS", help="only these robots' topics and CAN frames, e.g. 1,3-4 "
                                                   "(plant topics stay)")
    p.add_argument("--foxglove", type=_ws_address, nargs="?", const=("127.0.0.1", 8765), default=None,
                   metavar="HOST:PORT",
                   help="instead of Zenoh and CAN: serve the recording to the Foxglove app over its WebSocket "
                        "protocol with the app's timeline (play, pause, seek, speed), every channel as JSON "
                        "(default 127.0.0.1:8765)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no table")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("layout", help="write a Foxglove layout: 3D scene, formation error and W_trans plots, "
                                      "speeds, agent states, CAN frames (docs/foxglove-layout.json is 5 robots)")
    p.add_argument("--robots", type=int, default=5, help="robots of the run (default 5): one plot line each")
    p.add_argument("--can-channel", default="can0", help="the CAN channel of the frame table (default can0)")
    p.add_argument("-o", "--output", type=Path, help="file to write (default: standard output)")
    p.set_defaults(func=cmd_layout)

    p = sub.add_parser("verify", help="re-drive today's agent code with a recording's perceptions and compare "
                                      "the wheel commands (exit 1 if any differs)")
    p.add_argument("run", type=Path, help="run directory or .mcap file (formation run or formation sim)")
    _set_arg(p, "override the recorded scenario, as for sim (e.g. --set gains.k_p=3): do the commands change?")
    p.add_argument("--robots", help="only these robots, e.g. 1,3 or 2-4 (default all)")
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of a table")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("compare", help="two recordings: per-robot trajectory difference and the reports side by side")
    p.add_argument("a", type=Path, help="run directory or .mcap file A")
    p.add_argument("b", type=Path, help="run directory or .mcap file B")
    p.add_argument("-o", "--output", type=Path, help="also draw the trajectories and differences to this PNG")
    p.add_argument("--tolerance", type=float, metavar="M",
                   help="exit 1 if any robot's position difference exceeds M metres")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON instead of tables")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("recover", help="salvage an unfinished (recorder killed) or damaged recording into a finished "
                                       "MCAP file: every intact chunk, damaged ones skipped and named")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    p.add_argument("-o", "--output", type=Path, help="output file (default <name>.recovered.mcap beside it)")
    p.add_argument("--force", action="store_true", help="overwrite --output")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("schema", help="print the JSON Schema of the messages and of report.json")
    p.add_argument("name", nargs="?", help=f"one of {', '.join([*SCHEMAS, 'formation.Report'])}")
    p.set_defaults(func=cmd_schema)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``formation`` console script."""
    args = build_parser().parse_args(argv)
    try:
        code = args.func(args)
        sys.stdout.flush()  # a reader gone away shows here, inside the try, not at the interpreter's exit
        return code
    except BrokenPipeError as err:
        if not _stdout_gone():
            err_console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
            return 1
        # `formation report --json | head`: stop quietly, as Unix tools do (the recipe of Python's signal docs)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except (ScenarioError, RecordingError, FileExistsError, UsageError) as err:
        err_console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
        return 2
    except KeyboardInterrupt:
        err_console.print("[red]interrupted[/]")
        return 130


def _stdout_gone() -> bool:
    """Whether standard output is a pipe whose reader has closed it (poll reports an error on it)."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (OSError, ValueError, AttributeError):  # no fileno (captured), or no poll on this platform
        return False


def _exit_now(code: int) -> None:
    """End the process with ``code`` once its output is flushed, skipping the interpreter's teardown.

    Every command has closed its sessions and files when ``main`` returns; tearing down numpy,
    scipy and Zenoh's runtime then took 0.2 s, and over 1 s on a loaded machine, of a
    run's 2 s shutdown budget.
    """
    import logging
    import os

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":  # how the launcher starts every process of a run (python -m formation.tools.cli)
    _exit_now(main())
