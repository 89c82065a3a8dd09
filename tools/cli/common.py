"""What the commands of the ``formation`` command line share: consoles, errors, run directories and
the arguments several commands take."""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.text import Text
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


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
    """tools.logs.report.analyse of a recording, under a spinner: the series, metrics and report of a run."""
    from ..logs.report import analyse

    with _status(console, quiet, f"report: reading {path} and computing the metrics"):
        return analyse(path)


def _finish(console: Console, analysis, run_dir: Path | None, plots: bool, quiet: bool) -> None:
    """Write report.json and plots for a recorded run and show the table."""
    from ..logs.report import notes, report_table, runtime_table, write_report

    if run_dir is not None:
        write_report(analysis.report, run_dir / "report.json")
    if plots and run_dir is not None:
        with _status(console, quiet, "plots") as status:
            from ..logs.plots import make_plots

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


def _endpoint(text: str) -> str:
    """An argparse type: a Zenoh endpoint (bus.session.check_endpoint), else one error naming what is wrong."""
    from ...bus.session import check_endpoint

    try:
        return check_endpoint(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _ws_address(text: str) -> tuple[str, int]:
    """An argparse type: a Foxglove WebSocket HOST:PORT (bus.foxglove_ws.parse_address)."""
    from ...bus.foxglove_ws import parse_address

    try:
        return parse_address(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _set_arg(p: argparse.ArgumentParser, help: str = "override, as for sim") -> None:
    """The repeatable ``--set KEY=VALUE`` scenario override every scenario-taking command has."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=help)
