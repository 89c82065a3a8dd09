"""The commands on recordings: report, plot, info, export-can, replay, layout, verify, compare,
recover, and schema."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from rich.console import Console
from rich.markup import escape

from ...bus.schemas import SCHEMAS, json_schema
from ..launch.signals import stop_on_signals
from .common import (StdoutConsole, UsageError, err_console, _endpoint, _finish, _progress, _set_arg,
                     _ws_address)


def cmd_report(args: argparse.Namespace) -> int:
    """Recompute the report of a recording."""
    from ..logs.metrics import report_keys
    from ..logs.report import analyse, report_dict, write_report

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
    from ..logs.plots import make_plots
    from ..logs.report import analyse

    analysis = analyse(args.run)
    run = Path(args.run)
    out = args.out or ((run if run.is_dir() else run.parent) / "plots")
    for path in make_plots(analysis.series, out, formation_error=analysis.errors, lyapunov=analysis.lyapunov):
        print(path)
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    """Show what a recording holds: run summary and per-channel counts, rates and gaps."""
    from ..logs.info import info_table, recording_info

    info = recording_info(args.run)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        StdoutConsole().print(info_table(info))
    return 0


def cmd_export_can(args: argparse.Namespace) -> int:
    """Write a recording's CAN frames to a candump/ASC/BLF/CSV/TRC log."""
    from ..logs.export import export_can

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
    from ...bus.session import client_options, router_options
    from ..logs.replay import ReplayOptions, Replayer, Selection, parse_robots, summary_lines, summary_table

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

    from ...bus.foxglove_ws import app_url
    from ..foxglove.playback import Player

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
    from ...bus.zenoh_can import check_channel
    from ..foxglove.layout import foxglove_layout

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
    from ..sweeps.sweep import parse_seeds
    from ..logs.verify import verify_recording, verify_table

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
    from ..logs.compare import CompareError, compare_figure, compare_runs, metrics_table, robot_table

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

    from ...bus.recover import recover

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

    from ..logs.metrics import Report

    schemas = {name: json_schema(cls) for name, cls in SCHEMAS.items()}
    schemas["formation.Report"] = msgspec.json.schema(Report)
    if args.name:
        if args.name not in schemas:
            raise UsageError(f"unknown schema {args.name!r}; known: {', '.join(schemas)}")
        schemas = {args.name: schemas[args.name]}
    print(json.dumps(schemas if len(schemas) > 1 else next(iter(schemas.values())), indent=2))
    return 0


def add_report(sub: argparse._SubParsersAction) -> None:
    """``formation report``."""
    p = sub.add_parser("report", help="recompute the metrics of a run from its recording alone")
    p.add_argument("run", type=Path, nargs="?", help="run directory or .mcap file")
    p.add_argument("--json", action="store_true", help="print report.json instead of a table")
    p.add_argument("-o", "--output", type=Path, help="also write the report to this JSON file")
    p.add_argument("--keys", action="store_true", help="list the report keys and their meaning")
    p.set_defaults(func=cmd_report)


def add_plot(sub: argparse._SubParsersAction) -> None:
    """``formation plot``."""
    p = sub.add_parser("plot", help="draw the paper's figures from a recording")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    p.add_argument("-o", "--out", type=Path, help="directory for the PNGs (default: plots/ beside the recording)")
    p.set_defaults(func=cmd_plot)


def add_info(sub: argparse._SubParsersAction) -> None:
    """``formation info``."""
    p = sub.add_parser("info", help="what a recording holds: run summary, per-channel counts, rates, gaps")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON instead of tables")
    p.set_defaults(func=cmd_info)


def add_export_can(sub: argparse._SubParsersAction) -> None:
    """``formation export-can``."""
    p = sub.add_parser("export-can", help="write a recording's CAN frames as candump .log, .asc, .blf, .csv or .trc")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    p.add_argument("-o", "--output", type=Path, required=True, help="output file; its suffix picks the format")
    p.add_argument("--channel", help="only this CAN channel (e.g. can0); default all, merged in time order")
    p.add_argument("--force", action="store_true", help="overwrite --output")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_export_can)


def add_replay(sub: argparse._SubParsersAction) -> None:
    """``formation replay``."""
    p = sub.add_parser("replay", help="play a recording back onto Zenoh (under another run id) and a CAN bus, "
                                      "like ros2 bag play")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--run", dest="target_run", metavar="NAME",
                        help="publish under formation/NAME/ (default 'replay'; the recorded run's id only if given)")
    target.add_argument("--prefix", metavar="KEYEXPR", help="publish under this key prefix instead, e.g. bench/replay1")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--connect", type=_endpoint, metavar="ENDPOINT",
                       help="client of this Zenoh router (default: the --zenoh-config file's, else tcp/127.0.0.1:7447)")
    where.add_argument("--listen", type=_endpoint, metavar="ENDPOINT",
                       help="be the Zenoh router others connect to, on this endpoint")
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


def add_layout(sub: argparse._SubParsersAction) -> None:
    """``formation layout``."""
    p = sub.add_parser("layout", help="write a Foxglove layout: 3D scene, formation error and W_trans plots, "
                                      "speeds, agent states, CAN frames (docs/foxglove-layout.json is 5 robots)")
    p.add_argument("--robots", type=int, default=5, help="robots of the run (default 5): one plot line each")
    p.add_argument("--can-channel", default="can0", help="the CAN channel of the frame table (default can0)")
    p.add_argument("-o", "--output", type=Path, help="file to write (default: standard output)")
    p.set_defaults(func=cmd_layout)


def add_verify(sub: argparse._SubParsersAction) -> None:
    """``formation verify``."""
    p = sub.add_parser("verify", help="re-drive today's agent code with a recording's perceptions and compare "
                                      "the wheel commands (exit 1 if any differs)")
    p.add_argument("run", type=Path, help="run directory or .mcap file (formation run or formation sim)")
    _set_arg(p, "override the recorded scenario, as for sim (e.g. --set gains.k_p=3): do the commands change?")
    p.add_argument("--robots", help="only these robots, e.g. 1,3 or 2-4 (default all)")
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of a table")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_verify)


def add_compare(sub: argparse._SubParsersAction) -> None:
    """``formation compare``."""
    p = sub.add_parser("compare", help="two recordings: per-robot trajectory difference and the reports side by side")
    p.add_argument("a", type=Path, help="run directory or .mcap file A")
    p.add_argument("b", type=Path, help="run directory or .mcap file B")
    p.add_argument("-o", "--output", type=Path, help="also draw the trajectories and differences to this PNG")
    p.add_argument("--tolerance", type=float, metavar="M",
                   help="exit 1 if any robot's position difference exceeds M metres")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON instead of tables")
    p.set_defaults(func=cmd_compare)


def add_recover(sub: argparse._SubParsersAction) -> None:
    """``formation recover``."""
    p = sub.add_parser("recover", help="salvage an unfinished (recorder killed) or damaged recording into a finished "
                                       "MCAP file: every intact chunk, damaged ones skipped and named")
    p.add_argument("run", type=Path, help="run directory or .mcap file")
    p.add_argument("-o", "--output", type=Path, help="output file (default <name>.recovered.mcap beside it)")
    p.add_argument("--force", action="store_true", help="overwrite --output")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_recover)


def add_schema(sub: argparse._SubParsersAction) -> None:
    """``formation schema``."""
    p = sub.add_parser("schema", help="print the JSON Schema of the messages and of report.json")
    p.add_argument("name", nargs="?", help=f"one of {', '.join([*SCHEMAS, 'formation.Report'])}")
    p.set_defaults(func=cmd_schema)
