"""``formation sweep``: one scenario over many seeds (random starts), for success rates that mean something.

NOTES.md: distance-only potentials have local minima, so a claim of convergence must come
from many random starts. The seeds run in chunks, each chunk one batch of worlds
(tools.sweeps.batch: the report of each seed equals ``formation sim`` + report of that seed, bit
for bit), on ``jobs`` local processes or as tasks on a Dask cluster (``scheduler``); the
results are the same either way. A scenario the batch cannot take (a lattice, a fleet of
more than plant.sensing.DENSE_LIMIT robots), or a sweep that keeps its runs, runs every seed
as a recorded ``formation sim``. ``--grid`` repeats the sweep over parameter combinations.
"""

from __future__ import annotations

import itertools
import json
import math
import tempfile
import tomllib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

from ...bus.scenario import Scenario, read_scenario
from ...plant.sensing import DENSE_LIMIT
from .batch import run_worlds
from ..logs.metrics import compute_report
from .outcomes import classify, summary
from ..logs.report import analyse, report_dict
from ..sim import run_sim

CHUNK = 100  # most seeds in one batch: 100 five-robot worlds of 20 s hold about 120 MB of series
CHUNK_BYTES = 512 << 20  # and at most this much of series in one batch, however long the runs
SERIES_BYTES = 7 * 8 + 1  # per robot-step: x, y, theta, v, omega, f1, f2 and the saturation flag
MAX_SEEDS = 1_000_000  # seeds in one sweep
MIN_CHUNK = 8
CHUNKS_PER_JOB = 4  # at least this many chunks per process, so that the progress bar moves
MAX_GRID = 256  # parameter combinations in one --grid sweep
DoneFn = Callable[[int], None]


def batchable(sc: Scenario) -> bool:
    """Whether the seeds of ``sc`` can run as one batch of worlds (plant.worlds)."""
    return sc.n <= DENSE_LIMIT and sc.lattice_links() is None


def _row(seed: int, report, sc: Scenario, final_positions) -> dict:
    return {"seed": seed, **report_dict(report), **classify(report, sc, final_positions)}


def run_chunk(sc: Scenario, seeds: list[int]) -> list[dict]:
    """The rows of one batch of seeds, in order: what a local process or a Dask worker runs."""
    return [_row(seed, compute_report(s), s.scenario, s.positions[-1])
            for seed, s in zip(seeds, run_worlds(sc, seeds))]


def run_seed(scenario_path: str, overrides: Sequence[str], seed: int, keep_dir: str | None) -> dict:
    """Run one seed as a recorded ``formation sim`` and return its row (analysed from the recording)."""
    sc, text = read_scenario(scenario_path, [*overrides, f"seed={seed}"])
    with tempfile.TemporaryDirectory(prefix="formation-sweep-") as tmp:
        run_dir = Path(keep_dir) / f"seed-{seed}" if keep_dir else Path(tmp)
        run_dir.mkdir(parents=True, exist_ok=True)
        run_sim(sc, run_dir / "run.mcap", source_text=text)
        a = analyse(run_dir)
        return _row(seed, a.report, sc, a.series.positions[-1])


def chunks(seeds: Sequence[int], jobs: int, size: int = CHUNK) -> list[list[int]]:
    """The seeds in consecutive chunks of at most ``size``, at least CHUNKS_PER_JOB per job where there are enough."""
    per = min(size, max(MIN_CHUNK, math.ceil(len(seeds) / (max(1, jobs) * CHUNKS_PER_JOB))))
    return [list(seeds[k:k + per]) for k in range(0, len(seeds), per)]


def _local(tasks: list[tuple], jobs: int) -> Iterator[tuple[int, list[dict]]]:
    """(task index, rows) as each task ends, on ``jobs`` processes (in this one for a single job or task)."""
    if jobs <= 1 or len(tasks) == 1:
        for k, (fn, *args) in enumerate(tasks):
            yield k, fn(*args)
        return
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(fn, *args): k for k, (fn, *args) in enumerate(tasks)}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()


def _dask(tasks: list[tuple], scheduler: str) -> Iterator[tuple[int, list[dict]]]:
    """(task index, rows) as each task ends on the Dask cluster at ``scheduler``."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise RuntimeError("--scheduler needs Dask: pip install 'formation[dask]' (dask and distributed)") from None
    with Client(scheduler, timeout=30) as client:
        futures = {client.submit(fn, *args, pure=False): k for k, (fn, *args) in enumerate(tasks)}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()


def sweep(scenario_path: str, overrides: Sequence[str], seeds: Sequence[int], *, jobs: int = 2,
          keep_dir: Path | None = None, scheduler: str | None = None, chunk: int = CHUNK,
          on_done: DoneFn | None = None) -> list[dict]:
    """Rows (report, result, minimum kind) of every seed, in seed order; ``on_done(k)`` as k more seeds finish.

    ``jobs``: local processes, or with ``scheduler`` how many tasks the seeds are at least cut into per worker.
    """
    sc, _ = read_scenario(scenario_path, overrides)  # fail once, here, on a bad scenario
    if keep_dir is not None or not batchable(sc):
        keep = str(keep_dir) if keep_dir else None
        tasks = [(_one, scenario_path, list(overrides), s, keep) for s in seeds]
        sizes = [1] * len(tasks)
    else:
        per_world = (sc.steps + 1) * sc.n * SERIES_BYTES
        parts = chunks(seeds, jobs, max(1, min(chunk, CHUNK_BYTES // per_world)))
        tasks = [(run_chunk, sc, part) for part in parts]
        sizes = [len(part) for part in parts]
    results: dict[int, list[dict]] = {}
    for k, rows in (_dask(tasks, scheduler) if scheduler else _local(tasks, jobs)):
        results[k] = rows
        if on_done is not None:
            on_done(sizes[k])
    return [row for k in range(len(tasks)) for row in results[k]]


def _one(scenario_path: str, overrides: list[str], seed: int, keep: str | None) -> list[dict]:
    return [run_seed(scenario_path, overrides, seed, keep)]


def parse_grid(specs: Sequence[str]) -> list[tuple[str, list]]:
    """``KEY=[v1,v2,...]`` (TOML values) of each --grid to (key, values); ValueError naming what is wrong."""
    axes = []
    for spec in specs:
        key, sep, text = spec.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--grid {spec!r}: expected KEY=[v1,v2,...], e.g. 'gains.k_p=[2,4,8]'")
        try:
            values = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"--grid {spec!r}: {text.strip()!r} is not a TOML list ({err})") from None
        if not isinstance(values, list) or not values:
            raise ValueError(f"--grid {spec!r}: give a non-empty list of values, e.g. [2,4,8]")
        if any(key == k for k, _ in axes):
            raise ValueError(f"--grid {spec!r}: {key} is given twice")
        axes.append((key, values))
    count = math.prod(len(v) for _, v in axes)
    if count > MAX_GRID:
        raise ValueError(f"--grid: {count} combinations; at most {MAX_GRID} in one sweep")
    return axes


def grid_points(axes: list[tuple[str, list]]) -> list[dict[str, object]]:
    """Every combination of the axes' values, the last axis fastest."""
    keys = [k for k, _ in axes]
    return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in axes))]


def toml_value(value: object) -> str:
    """A value as a --set override takes it (TOML)."""
    return json.dumps(value) if not isinstance(value, bool) else str(value).lower()


def write_sweep(rows: list[dict], path: Path, **extra: object) -> dict:
    """Write every seed's row and the summary (and ``extra``) as JSON; return the summary."""
    s = summary(rows)
    path.write_text(json.dumps({"summary": s, **extra, "runs": rows}, indent=2) + "\n")
    return s


def parse_seeds(text: str) -> list[int]:
    """``0-19`` or ``1,4,7`` or ``0-4,10`` to a list of seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"--seeds {text!r}: expected ranges like 0-19 or lists like 1,4,7")
        if sep and int(hi) < int(lo):
            raise ValueError(f"--seeds {text!r}: range {part.strip()} runs backwards (give low-high, e.g. 2-5)")
        part_seeds = range(int(lo), int(hi) + 1) if sep else range(int(lo), int(lo) + 1)
        if len(seeds) + len(part_seeds) > MAX_SEEDS:  # before the list is made
            raise ValueError(f"--seeds {text!r}: more than {MAX_SEEDS:,} seeds in one sweep")
        seeds.extend(part_seeds)
    return seeds
