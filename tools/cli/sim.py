"""The in-process commands: ``formation sim`` and ``formation sweep``."""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

from rich.console import Console
from rich.markup import escape

from ...bus.scenario import read_scenario
from .common import StdoutConsole, UsageError, err_console, _analysed, _finish, _progress, _run_dir, _set_arg


MAX_SWEEP_ROWS = 40  # seeds listed in formation sweep's table
BIG_FLEET = 100  # robots from which recording everything gets a note (1,000: about 80 MB a simulated second)
HUGE_FLEET = 10_000  # from here the note names 1 truth a simulated second (100,000: 4 MB each, docs/foxglove.md)


def big_fleet_note(n: int) -> str | None:
    """What to say before recording everything of n robots: how to record less (None below BIG_FLEET)."""
    if n < BIG_FLEET:
        return None
    every = 20 if n < HUGE_FLEET else 200
    return (f"recording every perception, control and 3D view of {n:,} robots: a large file, slowly; --record truth "
            f"--record-every {every} keeps the truth of every {every}th step and the fleet as a Foxglove point cloud "
            "a second, --record none nothing")


def cmd_sim(args: argparse.Namespace) -> int:
    """Run a scenario in one process and write a run directory."""
    from ..shards import MAX_THREADS
    from ..sim import run_sim

    console = StdoutConsole()
    sc, text = read_scenario(args.scenario, args.set)
    if args.record_every < 1 or (args.record_every > 1 and args.record != "truth"):
        raise UsageError("--record-every K (K >= 1) decimates --record truth only")
    if not args.cloud_rate >= 0:
        raise UsageError(f"--cloud-rate {args.cloud_rate}: give a rate >= 0 Hz (0: no point cloud)")
    if args.threads is not None and not 1 <= args.threads <= MAX_THREADS:
        raise UsageError(f"--threads {args.threads}: give 1 to {MAX_THREADS}")
    run_dir = None if args.record == "none" else _run_dir(args.out, sc.name, args.force)
    mcap_path = None if run_dir is None else run_dir / "run.mcap"
    note = big_fleet_note(sc.n) if args.record == "all" else None
    if note:
        err_console.print(f"[yellow]note:[/] {note}", highlight=False)
    started = time.perf_counter()
    with _progress(console, args.quiet) as bar:
        task = bar.add_task(f"sim {sc.name}", total=sc.steps + 1)
        every = max(1, (sc.steps + 1) // 200)

        def tick(k: int) -> None:
            if k % every == 0 or k == sc.steps:
                bar.update(task, completed=k + 1)

        run_sim(sc, mcap_path, source_text=text, progress=tick, record=args.record, record_every=args.record_every,
                threads=args.threads, cloud_rate=args.cloud_rate)
    if mcap_path is None:
        wall = time.perf_counter() - started
        if not args.quiet:
            console.print(f"{sc.n} robots, {sc.steps + 1} steps in {wall:.2f} s = {(sc.steps + 1) / wall:.0f} "
                          f"steps/s ({(sc.steps + 1) * sc.dt / wall:.2f}x real time); nothing recorded (--record none)",
                          soft_wrap=True)  # one line to grep, however narrow the terminal
        return 0
    _finish(console, _analysed(console, args.quiet, mcap_path), run_dir, plots=not args.no_plots, quiet=args.quiet)
    if not args.quiet:
        console.print(f"run directory: [bold]{escape(str(run_dir))}[/]")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run a scenario over many seeds (and a --grid of parameters) and summarise the results."""
    from ..tables import Table

    from ..logs.report import fmt
    from ..sweeps.sweep import grid_points, parse_grid, parse_seeds, sweep, toml_value, write_sweep
    from ..sweeps.sweep_plots import grid_heatmap, starts_map, time_to_form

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


def add_sim(sub: argparse._SubParsersAction) -> None:
    """``formation sim``."""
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
                        "truth and the fleet as one point cloud (big fleets); none: no run directory, just the "
                        "speed (measure the math)")
    p.add_argument("--record-every", type=int, default=1, metavar="K",
                   help="with --record truth: every K-th step's truth (and the last)")
    p.add_argument("--cloud-rate", type=float, default=1.0, metavar="HZ",
                   help="with --record truth: the fleet as one Foxglove point cloud (viz/fleet, 16 bytes a robot) "
                        "every 1/HZ simulated seconds (default 1; 0: none)")
    p.add_argument("--threads", type=int, metavar="N",
                   help="the robots' control and integration in N shards on as many threads, the same bits "
                        "(default: one per core, at least 1,000 robots each)")
    p.set_defaults(func=cmd_sim)


def add_sweep(sub: argparse._SubParsersAction) -> None:
    """``formation sweep``."""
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
