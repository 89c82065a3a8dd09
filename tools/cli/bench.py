"""The ``formation bench`` command (the suite itself is :mod:`formation.tools.bench`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from .common import StdoutConsole, UsageError, err_console


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the performance suite: every figure next to a baseline measured in the same run; bench.json."""
    from ..bench import Bench, BenchOptions, bench_table, parse_list, parse_only, write_bench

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
        for item, extra in result["extra"].items():
            if isinstance(extra, dict) and extra.get("figure"):
                console.print(f"figure ({item}): [bold]{escape(extra['figure'])}[/]")
    return 1 if result["errors"] else 0


def add_bench(sub: argparse._SubParsersAction) -> None:
    """``formation bench``."""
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
