"""The ``formation`` command line: :func:`main` and :func:`build_parser` here, one module per command
group (``run``, ``sim``, ``logs``, ``bench``), what they share in ``common``."""

from __future__ import annotations

import argparse
import os
import select
import signal
import sys
from collections.abc import Sequence

from rich.markup import escape

from ...bus.recording import RecordingError, project_version
from ...bus.scenario import ScenarioError
from . import bench, logs, run, sim
from .common import UsageError, err_console

DESCRIPTION = "The ``formation`` command line. Decentralized formation control of unicycle robots (Liang & Lee)."
COMMANDS = (  # every subcommand, in the order of formation --help
            sim.add_sim, logs.add_report, logs.add_plot, sim.add_sweep, bench.add_bench, run.add_run, run.add_soak,
            run.add_certs, run.add_plant, run.add_agent, run.add_record, run.add_live, run.add_compose,
            logs.add_info, logs.add_export_can, logs.add_replay, logs.add_layout, logs.add_verify, logs.add_compare,
            logs.add_recover, logs.add_schema)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(prog="formation", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"formation {project_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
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
