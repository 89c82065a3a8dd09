"""Bench item ``scale``: in-process ``formation sim`` of large lattices against a bare numpy pass."""

from __future__ import annotations

import functools
import os
import resource
import subprocess
import time
from pathlib import Path

import numpy as np


from ..shards import default_threads
from .common import BenchBase, DT, Figure, SCENARIO, _json_line, _python, _trim_profile


def lattice_scenario(robots: int, steps: int, kind: str = "square"):
    """The shipped lattice scenario with ``robots`` robots, ``steps`` steps long."""
    from ...bus.scenario import read_scenario

    sc, _ = read_scenario(SCENARIO, [f"formation.lattice.count={robots}", f"formation.lattice.kind=\"{kind}\"",
                                     f"duration={steps * DT!r}"])
    return sc


def bare_pass(pos: np.ndarray, i: np.ndarray, j: np.ndarray, steps: int, dt: float = DT) -> float:
    """Steps/s of the least any numpy step must do for these robots and edges: gather, distance, force, sum, update."""
    n = len(pos)
    state = np.zeros((n, 5))
    state[:, :2] = pos
    d0 = np.ones(len(i))
    t0 = time.perf_counter()
    for _ in range(steps):
        x, y = state[:, 0].copy(), state[:, 1].copy()
        dx, dy = x.take(j) - x.take(i), y.take(j) - y.take(i)
        dist = np.sqrt(dx * dx + dy * dy)
        f = np.tanh(dist - d0) / dist
        fx = np.bincount(i, weights=f * dx, minlength=n)
        fy = np.bincount(i, weights=f * dy, minlength=n)
        state[:, 3] += dt * np.sqrt(fx * fx + fy * fy)
        state[:, :2] += (dt * 1e-3) * np.stack([fx, fy], axis=1)
    return steps / (time.perf_counter() - t0)


@functools.cache  # compiled once per process
def _compiled_pass():
    """The two compiled loops of :func:`compiled_pass` (numba's JIT, here in the bench's own process)."""
    from numba import njit

    @njit(cache=False, error_model="numpy")
    def errors(state, i, j, d0, dx, dy, q):  # gather and distance per edge; q = |diff| - d0
        for k in range(len(i)):
            a, b = i[k], j[k]
            x = state[b, 0] - state[a, 0]
            y = state[b, 1] - state[a, 1]
            dx[k], dy[k] = x, y
            q[k] = np.sqrt(x * x + y * y) - d0[k]

    @njit(cache=False, error_model="numpy")
    def update(state, i, dx, dy, q, dt, force):  # force sum per robot, then the update
        force[:] = 0.0
        for k in range(len(i)):
            s = q[k] / (dx[k] * dx[k] + dy[k] * dy[k]) ** 0.5
            force[i[k], 0] += s * dx[k]
            force[i[k], 1] += s * dy[k]
        for r in range(len(state)):
            fx, fy = force[r, 0], force[r, 1]
            state[r, 3] += dt * np.sqrt(fx * fx + fy * fy)
            state[r, 0] += (dt * 1e-3) * fx
            state[r, 1] += (dt * 1e-3) * fy

    return errors, update


def compiled_pass(pos: np.ndarray, i: np.ndarray, j: np.ndarray, steps: int, dt: float = DT) -> float:
    """Steps/s of :func:`bare_pass`'s minimum compiled: one loop over the edges (gather, distance), numpy's tanh
    (the law's), one loop summing the forces and updating the robots; no temporaries. The sim's floor."""
    errors, update = _compiled_pass()
    n, e = len(pos), len(i)
    state = np.zeros((n, 5))
    state[:, :2] = pos
    d0, dx, dy, q, force = np.ones(e), np.empty(e), np.empty(e), np.empty(e), np.empty((n, 2))
    errors(state, i, j, d0, dx, dy, q)  # compiled before the clock starts
    update(state.copy(), i, dx, dy, q, dt, force)
    t0 = time.perf_counter()
    for _ in range(steps):
        errors(state, i, j, d0, dx, dy, q)
        np.tanh(q, out=q)
        update(state, i, dx, dy, q, dt, force)
    return steps / (time.perf_counter() - t0)


def _maxrss_mb() -> float:
    """Peak resident set size of this process so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rss_mb() -> float:
    """Resident set size of this process now, MB."""
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def scale_run(robots: int, steps: int, repeats: int = 3, profile_steps: int = 0) -> dict:
    """In this (fresh) process: steps/s and peak RSS of ``formation sim`` with nothing recorded, and the bare passes.

    The rate counts the steps after a run's first (its set-up, with the neighbour list and the
    edge constants, is ``setup_s``); the baseline is the compiled minimum pass, and the numpy
    pass the sim was measured against before (issue 19) is in the detail.

    ``repeats`` runs of ``steps`` steps each, alternating with the bare pass of the same
    length, so that both see the same moments of a shared machine; the medians count.
    """
    from ...bus.can_frames import database
    from ...plant.world import World
    from ..sim import run_sim

    import tracemalloc

    database()
    sc = lattice_scenario(robots, steps)
    run_sim(lattice_scenario(robots, 2), None, record="none")  # warm: first-call costs out of the timing
    one = np.zeros(1, dtype=np.intp)
    compiled_pass(np.array([[0.0, 0.0], [1.0, 0.0]]), one, one + 1, 1)  # the baseline's JIT, before base_rss
    base_rss = _rss_mb()
    tracemalloc.start()  # what numpy and Python allocate during a short run (slower: not timed)
    run_sim(lattice_scenario(robots, 5), None, record="none")
    traced_peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    world = World(sc)
    p = world.sense()
    pos = world.state[:, :2].copy()
    sim_rates, one_rates, bare_rates, numpy_rates, walls, setups, rebuilds = [], [], [], [], [], [], []
    threads = default_threads(robots)
    for _ in range(repeats):
        for rates, n_threads in ((sim_rates, threads), (one_rates, 1)) if threads > 1 else ((sim_rates, 1),):
            stamps: list[float] = []
            t0 = time.perf_counter()
            final = run_sim(sc, None, record="none", progress=lambda k: stamps.append(time.perf_counter()),
                            threads=n_threads)
            # the steps after the first: the run's set-up (world, neighbour list, edge constants) and first step apart
            rates.append(sc.steps / (stamps[-1] - stamps[0]))
            if rates is sim_rates:
                walls.append(time.perf_counter() - t0)
                setups.append(stamps[0] - t0)
                rebuilds.append(final.search.rebuilds)
        bare_rates.append(compiled_pass(pos, p.nb_owner, p.nb_robot, sc.steps + 1))
        numpy_rates.append(bare_pass(pos, p.nb_owner, p.nb_robot, sc.steps + 1))
    peak_rss = _maxrss_mb()
    out = {"robots": robots, "steps": sc.steps + 1, "repeats": repeats, "wall_s": float(np.median(walls)),
           "setup_s": float(np.median(setups)),
           "steps_per_s": float(np.median(sim_rates)), "steps_per_s_all": sim_rates, "threads": threads,
           "one_thread_steps_per_s": float(np.median(one_rates or sim_rates)),
           "one_thread_steps_per_s_all": one_rates or sim_rates,
           "bare_steps_per_s": float(np.median(bare_rates)), "bare_steps_per_s_all": bare_rates,
           "numpy_pass_steps_per_s": float(np.median(numpy_rates)), "numpy_pass_steps_per_s_all": numpy_rates,
           "edges": int(len(p.nb_owner)), "rss_base_mb": base_rss, "rss_peak_mb": peak_rss,
           "traced_peak_mb": traced_peak,
           "neighbour_rebuilds": rebuilds[-1], "profile": None}
    if profile_steps:
        import cProfile
        import io
        import pstats

        prof = cProfile.Profile()
        small = lattice_scenario(robots, profile_steps)
        prof.enable()
        run_sim(small, None, record="none")
        prof.disable()
        text = io.StringIO()
        pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(14)
        out["profile"] = _trim_profile(text.getvalue())
    return out


GOALS = {1000: 6000.0, 10000: 1000.0, 100000: 100.0}  # steps/s (issue 19)


def scale_figure(series: dict[str, list[dict]], path: Path, title: str = "formation sim of the lattice") -> Path:
    """Steps/s and cost per robot-step against N of each labelled set of scale runs (and the first's minimum pass).

    ``series``: label -> the ``scale_run`` results of one code (bench.json's extra.scale.runs).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (rate, cost) = plt.subplots(1, 2, figsize=(11, 4.2), layout="constrained")
    for k, (label, runs) in enumerate(series.items()):
        n = np.array([r["robots"] for r in runs], dtype=float)
        sps = np.array([r["steps_per_s"] for r in runs])
        style = {"marker": "o", "color": f"C{k}", "label": label}
        rate.loglog(n, sps, **style)
        cost.semilogx(n, 1e6 / (sps * n), **style)
        if k == 0:
            bare = np.array([r["bare_steps_per_s"] for r in runs])
            floor = {"color": "grey", "linestyle": "--", "marker": ".", "label": "compiled minimum pass"}
            rate.loglog(n, bare, **floor)
            cost.semilogx(n, 1e6 / (bare * n), **floor)
    goals = sorted(GOALS.items())
    gn, gs = [g[0] for g in goals], [g[1] for g in goals]
    rate.loglog(gn, gs, "r*", markersize=11, linestyle="none", label="goal (issue 19)")
    cost.semilogx(gn, [1e6 / (s_ * n_) for n_, s_ in goals], "r*", markersize=11, linestyle="none",
                  label="goal (issue 19)")
    rate.axhline(1.0 / DT, color="k", linewidth=0.8, linestyle=":", label=f"real time ({1 / DT:.0f} steps/s)")
    rate.set(xlabel="robots N", ylabel="steps/s", title="steps per second")
    cost.set(xlabel="robots N", ylabel="us per robot-step", title="cost per robot-step", ylim=(0, None))
    for ax in (rate, cost):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fit_exponent(n: list[int], seconds_per_step: list[float]) -> float | None:
    """b of cost ~ N^b, least squares in log-log (None with fewer than two sizes)."""
    if len(n) < 2:
        return None
    return float(np.polyfit(np.log(n), np.log(seconds_per_step), 1)[0])


class ScaleBench(BenchBase):
    """The suite with item scale."""

    def item_scale(self) -> None:
        sizes = sorted(self.sizes)
        repeats = self._steps(5, 3)
        # 200 steps above 100 robots: a lattice's Verlet list is rebuilt about every 50 steps, and a rate without
        # rebuilds (40 steps held none at 10,000 and 100,000 robots) leaves out a few per cent of a step's cost.
        steps = {n: self._steps(*((400, 100) if n <= 100 else (200, 50) if n <= 1000 else (200, 10))) for n in sizes}
        runs = []
        for n in sizes:
            self.progress("scale", f"formation sim, {n} robots, {repeats} x {steps[n]} steps")
            prof = 20 if n == sizes[-1] else 0
            proc = subprocess.run(_python("_scale", str(n), str(steps[n]), str(repeats), str(prof)),
                                  capture_output=True, text=True, timeout=3600)
            if proc.returncode != 0:
                raise RuntimeError(f"scale {n}: {proc.stderr[-800:]}")
            runs.append(_json_line(proc.stdout))
        small = runs[0]
        for r in runs:
            n = r["robots"]
            goal = GOALS.get(n)
            self.figures.append(Figure(
                "scale", f"sim steps/s, {n} robots", r["steps_per_s"], "steps/s",
                "compiled minimum pass, same robots and edges", r["bare_steps_per_s"],
                goal=f">= {goal:.0f} steps/s ({goal * DT:.0f}x real time)" if goal else None,
                met=(r["steps_per_s"] >= goal) if goal else None,
                detail={k: r.get(k) for k in ("steps", "repeats", "wall_s", "setup_s", "edges", "threads",
                                              "steps_per_s_all", "one_thread_steps_per_s_all",
                                          "bare_steps_per_s_all", "numpy_pass_steps_per_s",
                                          "numpy_pass_steps_per_s_all", "neighbour_rebuilds")} | {
                    "real_time_factor": r["steps_per_s"] * DT}))
            if r.get("threads", 1) > 1:
                self.figures.append(Figure(
                    "scale", f"sim steps/s on {r['threads']} threads, {n} robots", r["steps_per_s"], "steps/s",
                    "the same sim on one thread, alternating", r["one_thread_steps_per_s"]))
            per_robot = (1.0 / r["steps_per_s"]) / n
            per_robot_small = (1.0 / small["steps_per_s"]) / small["robots"]
            self.figures.append(Figure(
                "scale", f"cost per robot-step, {n} robots", per_robot * 1e6, "us",
                f"cost per robot-step, {small['robots']} robots", per_robot_small * 1e6))
            self.figures.append(Figure(
                "scale", f"sim against the bare numpy pass, {n} robots", r["steps_per_s"], "steps/s",
                "bare numpy pass, same robots and edges", r["numpy_pass_steps_per_s"],
                goal="faster (ratio > 1)", met=r["steps_per_s"] > r["numpy_pass_steps_per_s"]))
            self.figures.append(Figure(
                "scale", f"peak RSS, {n} robots", r["rss_peak_mb"], "MB",
                "RSS after imports and a 2-step warm-up, same process", r["rss_base_mb"],
                goal="< 2048 MB" if n >= 100000 else None, met=(r["rss_peak_mb"] < 2048) if n >= 100000 else None,
                detail={"increment_mb": r["rss_peak_mb"] - r["rss_base_mb"],
                        "traced_peak_mb": r["traced_peak_mb"], "dense_matrix_mb": 8.0 * n * n / 2**20}))
        ns = [r["robots"] for r in runs]
        b = fit_exponent(ns, [1.0 / r["steps_per_s"] for r in runs])
        b_bare = fit_exponent(ns, [1.0 / r["bare_steps_per_s"] for r in runs])
        if b is not None:
            self.figures.append(Figure("scale", f"cost exponent b (time/step ~ N^b), N = {ns[0]}..{ns[-1]}", b, "",
                                       "same fit of the compiled minimum pass", b_bare,
                                       goal="<= ~1 (O(N log N) at most)", met=b < 1.2))
        if len(runs) > 2:  # the asymptotic growth, past the fixed per-step overhead of small fleets
            last = runs[-2:]
            b2 = fit_exponent([r["robots"] for r in last], [1.0 / r["steps_per_s"] for r in last])
            b2_bare = fit_exponent([r["robots"] for r in last], [1.0 / r["bare_steps_per_s"] for r in last])
            self.figures.append(Figure("scale", f"cost exponent b, N = {last[0]['robots']}..{last[1]['robots']}",
                                       b2, "", "same fit of the compiled minimum pass", b2_bare,
                                       goal="<= ~1 (O(N log N) at most)", met=b2 is not None and b2 < 1.2))
        figure = scale_figure({"formation sim": runs}, self.opts.output.with_name(self.opts.output.stem + "-scale.png"))
        self.extra["scale"] = {"runs": runs, "profile": runs[-1].get("profile"), "figure": str(figure)}
