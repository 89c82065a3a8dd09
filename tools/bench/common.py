"""What the bench items share: options, figures, child processes and CPU sampling, the suite's
base class, and the table, Markdown and JSON of a result."""

from __future__ import annotations

import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from ..launch.launcher import context_switches, cpu_seconds


ITEMS = ("lockstep", "realtime", "live", "recording", "scale", "can")


SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "lattice.toml"


DT = 0.005


LOCKSTEP_PAIRS = 3             # lockstep: bare and runtime runs, alternating, per fleet size (--quick: 1)


LOCKSTEP_CPU_GOAL = 2.0        # whole-run CPU per lockstep step, x the bare round trip's, 5 agents (issue 15)


LOCKSTEP_CPU_GOAL_LARGE = 2.5  # the same for 10 and 20 agents


REALTIME_P99_GOAL = 2.5        # realtime 5 agents: p99 latency, x the bare round trip's p99


PING_BYTES = 160      # about a perception of one robot with a few neighbours, msgpack


CHANNEL = "can0"


@dataclass
class Figure:
    """One measured figure with the baseline it is judged against (same run, same machine)."""

    item: str
    name: str
    value: float | None
    unit: str
    baseline_name: str
    baseline: float | None
    ratio: float | None = None          # value / baseline (or as ``ratio_is`` says)
    ratio_is: str = "value / baseline"
    goal: str | None = None
    met: bool | None = None
    detail: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.ratio is None and self.value is not None and self.baseline:
            self.ratio = self.value / self.baseline


@dataclass
class BenchOptions:
    """What one ``formation bench`` run measures and where it writes."""

    only: tuple[str, ...] = ITEMS
    quick: bool = False
    output: Path = Path("bench.json")
    sizes: tuple[int, ...] | None = None     # scale: fleet sizes
    agents: tuple[int, ...] | None = None    # lockstep/realtime: agent counts
    vcan: bool | None = None                 # can: also vcan in UML (default: not with --quick)
    profile: bool = False                    # also cProfile a lockstep plant and agent
    keep: Path | None = None                 # keep the distributed runs' directories here


def parse_list(text: str | None, name: str) -> tuple[int, ...] | None:
    """``"5,10,20"`` as (5, 10, 20); ValueError naming ``name`` otherwise."""
    if text is None:
        return None
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--{name}: expected numbers separated by commas, got {text!r}") from None
    if not values or min(values) < 1:
        raise ValueError(f"--{name}: expected positive numbers, got {text!r}")
    return values


def parse_only(text: str | None) -> tuple[str, ...]:
    """The items named in ``--only`` (default all), in suite order."""
    if not text:
        return ITEMS
    names = {t.strip() for t in text.split(",") if t.strip()}
    bad = sorted(names - set(ITEMS))
    if bad:
        raise ValueError(f"--only: unknown item(s) {', '.join(bad)}; choose from {', '.join(ITEMS)}")
    return tuple(i for i in ITEMS if i in names)


def _percentiles(values_ms: list[float]) -> tuple[float | None, float | None, float | None]:
    if not values_ms:
        return None, None, None
    p50, p99, top = np.percentile(np.asarray(values_ms), [50, 99, 100])
    return float(p50), float(p99), float(top)


def cpu_per_step(cpu_s: dict[str, float | int | None], steps: int, scale: float = 1e3) -> dict[str, float]:
    """CPU ms (``scale`` 1e3; 1: a count such as context switches) per step by role (agent-N and echo-N summed as
    agents/echoes), and in all."""
    out: dict[str, float] = {}
    for name, sec in cpu_s.items():
        if sec is None:
            continue
        role = "agents" if name.startswith("agent-") else "echoes" if name.startswith("echo-") else name
        out[role] = out.get(role, 0.0) + scale * sec / max(1, steps)
    out["total"] = sum(out.values())
    return out


def _python(*args: str) -> list[str]:
    return [sys.executable, "-m", "formation.tools.bench", *args]


def _json_line(text: str) -> dict:
    """The last JSON object line a helper printed."""
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"helper printed no result: {text[-500:]}")


class Children:
    """Subprocesses of one measurement, each with a log; all stopped on exit, by their pid."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, argv: list[str], stdout: int | None = None) -> subprocess.Popen:
        """Start ``argv`` with stderr (and stdout unless piped) in ``<logs>/<name>.log``."""
        self.logs.mkdir(parents=True, exist_ok=True)
        log = open(self.logs / f"{name}.log", "wb")
        proc = subprocess.Popen(argv, stdout=stdout if stdout is not None else log, stderr=log,
                                stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        log.close()
        self.procs.append((name, proc))
        return proc

    def stop(self, grace: float = 3.0) -> None:
        """SIGTERM the ones still running, SIGKILL what is left after ``grace`` seconds."""
        for _, p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for _, p in self.procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def tail(self, name: str, lines: int = 12) -> str:
        """The end of a child's log."""
        try:
            return "\n".join((self.logs / f"{name}.log").read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class CpuSampler:
    """CPU time and context switches of a run's processes between two marks (the plant's running and finished
    states)."""

    def __init__(self, pids: Callable[[], dict[str, int]]) -> None:
        self.pids = pids
        self.start: dict[str, tuple[float, int | None]] | None = None
        self.end: dict[str, tuple[float, int | None]] | None = None
        self.t_start = self.t_end = 0.0

    def _now(self) -> dict[str, tuple[float, int | None]]:
        return {name: (cpu, context_switches(pid)) for name, pid in self.pids().items()
                if (cpu := cpu_seconds(pid)) is not None}

    def on_state(self, state: str) -> None:
        """Mark on the plant's first ``running`` status and on its end."""
        if state == "running" and self.start is None:
            self.start, self.t_start = self._now(), time.monotonic()
        elif state in ("finished", "stopped") and self.start is not None and self.end is None:
            self.end, self.t_end = self._now(), time.monotonic()

    def used(self) -> dict[str, float]:
        """CPU seconds per process between the marks."""
        if self.start is None or self.end is None:
            return {}
        return {k: self.end[k][0] - self.start.get(k, (0.0, 0))[0] for k in self.end}

    def switches(self) -> dict[str, int | None]:
        """Context switches per process between the marks (None where /proc could not tell)."""
        if self.start is None or self.end is None:
            return {}
        out: dict[str, int | None] = {}
        for k, (_, end) in self.end.items():
            start = self.start.get(k, (0.0, 0))[1]
            out[k] = None if end is None or start is None else end - start
        return out


def _median_by_key(rows: list[dict[str, float]]) -> dict[str, float]:
    """Per key, the median over the rows that have it (CPU per step by process over repeated runs)."""
    keys = dict.fromkeys(k for row in rows for k in row)
    return {k: float(np.median([row[k] for row in rows if k in row])) for k in keys}


def _trim_profile(text: str) -> str:
    """A pstats listing without its preamble, paths shortened to the package."""
    lines = text.splitlines()
    start = next((k for k, ln in enumerate(lines) if "ncalls" in ln), 0)
    keep = [ln.replace(str(Path(__file__).resolve().parents[2]) + "/", "")
            .replace(str(Path(np.__file__).resolve().parent.parent) + "/", "") for ln in lines[start:] if ln.strip()]
    head = next((ln.strip() for ln in lines if "function calls" in ln), "")
    return "\n".join([head, *keep])


ProgressFn = Callable[[str, str], None]   # (item, what is being done)


def write_bench(result: dict, path: Path) -> None:
    """Write bench.json."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=_plain) + "\n")


def _plain(obj: object) -> object:
    import msgspec

    return msgspec.to_builtins(obj)


def _fmt(x: float | None, unit: str = "") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    a = abs(x)
    text = f"{x:,.0f}" if a >= 100 else f"{x:.3g}"
    return f"{text} {unit}".strip()


def bench_table(result: dict):
    """The figures as a rich table: value, baseline, ratio, goal and whether it is met."""
    from ..tables import Table

    load = result["machine"]
    table = Table(title=f"formation bench ({'quick' if result['quick'] else 'full'}), {load['cpus']} CPUs, "
                        f"load {load['loadavg_before'][0]:.1f} -> {load['loadavg_after'][0]:.1f}")
    for col, just in (("figure [dim](vs baseline, same run)[/]", "left"), ("value", "right"),
                      ("baseline", "right"), ("ratio", "right"), ("goal", "left"), ("met", "center")):
        table.add_column(col, justify=just)
    item = None
    for f in result["figures"]:
        if f["item"] != item:
            if item is not None:
                table.add_section()
            item = f["item"]
        met = "-" if f["met"] is None else ("[green]yes[/]" if f["met"] else "[red]no[/]")
        table.add_row(f"[bold]{f['item']}[/]: {f['name']}\n[dim]vs {f['baseline_name']}[/]",
                      _fmt(f["value"], f["unit"]), _fmt(f["baseline"], f["unit"]),
                      "-" if f["ratio"] is None else f"{f['ratio']:.3g}", f["goal"] or "", met)
    return table


def markdown_table(result: dict) -> str:
    """The figures of a bench.json as a Markdown table (docs/bench.md)."""
    rows = ["| item | figure | value | baseline (same run) | ratio | goal | met |", "|---|---|---:|---|---:|---|:---:|"]
    for f in result["figures"]:
        met = "" if f["met"] is None else ("yes" if f["met"] else "**no**")
        ratio = "" if f["ratio"] is None else f"{f['ratio']:.3g}"
        rows.append(f"| {f['item']} | {f['name']} | {_fmt(f['value'], f['unit'])} | {f['baseline_name']}: "
                    f"{_fmt(f['baseline'], f['unit'])} | {ratio} | {f['goal'] or ''} | {met} |")
    return "\n".join(rows) + "\n"


class BenchBase:
    """The suite without its items: options, sizes, figures, and ``result()`` (bench.json); each item
    module adds its ``item_<name>`` methods in a subclass, :class:`formation.tools.bench.Bench` has them all."""

    def __init__(self, opts: BenchOptions, progress: ProgressFn | None = None) -> None:
        self.opts = opts
        self.progress = progress or (lambda item, what: None)
        self.figures: list[Figure] = []
        self.extra: dict[str, dict] = {}
        self.errors: dict[str, str] = {}
        self.work = Path(tempfile.mkdtemp(prefix="formation-bench-")) if opts.keep is None else opts.keep
        self.work.mkdir(parents=True, exist_ok=True)
        self._realtime_runs: dict[int, dict] = {}
        self.load_before = os.getloadavg()

    @property
    def agents(self) -> tuple[int, ...]:
        """Agent counts of the distributed items; --quick leaves out 10 (no goal names it)."""
        return self.opts.agents or ((5, 20) if self.opts.quick else (5, 10, 20))

    @property
    def sizes(self) -> tuple[int, ...]:
        return self.opts.sizes or (100, 1000, 10000)

    def _steps(self, full: int, quick: int) -> int:
        return quick if self.opts.quick else full

    def run(self) -> dict:
        """Run every selected item (an item that fails is reported, the others still run)."""
        try:
            for item in self.opts.only:
                try:
                    getattr(self, f"item_{item}")()
                except Exception as err:  # one broken item must not hide the others' figures
                    self.errors[item] = f"{type(err).__name__}: {err}"
                self.progress(item, "done")
        finally:
            if self.opts.keep is None:
                shutil.rmtree(self.work, ignore_errors=True)
        return self.result()

    def result(self) -> dict:
        """bench.json: machine, load, every figure with its baseline and ratio, extras, errors."""
        from ...bus.recording import project_version

        return {
            "version": project_version(), "quick": self.opts.quick, "items": list(self.opts.only),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                        "numpy": np.__version__, "zenoh": metadata.version("eclipse-zenoh"),
                        # zenoh-runtime's thread settings, read from the environment by every process (docs/bench.md,
                        # issue 15 thirteenth session): None when unset, as shipped
                        "zenoh_runtime": os.environ.get("ZENOH_RUNTIME"),
                        "loadavg_before": list(self.load_before), "loadavg_after": list(os.getloadavg())},
            "figures": [asdict(f) for f in self.figures],
            "extra": self.extra, "errors": self.errors,
        }
