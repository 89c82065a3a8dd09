"""``formation soak``: one long distributed run with every agent, watched for leaks and slowdown.

While the run goes, every child process's resident memory (RSS) and open file descriptors
are sampled with psutil every ``interval`` s, with the plant's run time. Afterwards the
perception-to-command latency is read per interval from the recording (each robot's
control message's publish time minus that of the perception it answers, both stamped by
their sender's Zenoh clock) and the plant's own statistics (``plant/stats``); the machine's
load average is sampled too, since other jobs on the cores show up as latency. The verdict
compares the first and the last third of the run (samples taken while the plant was
running):

- memory flat: per process, the last third's median RSS at most ``RSS_SLACK_MB`` or
  ``RSS_SLACK_REL`` (whichever is larger) above the first third's;
- descriptors flat: the last third's most at most ``FD_SLACK`` above the first third's;
- latency not growing: the last third's p50 at most ``P50_REL`` x + ``P50_ABS_MS`` and its
  p99 at most ``P99_REL`` x + ``P99_ABS_MS`` the first third's.

``soak.json`` (samples, per-process figures, latency per interval, verdict) and
``soak.png`` (RSS, descriptors and latency over run time) go into the run directory.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import psutil
from mcap.reader import make_reader

from ...bus import schemas
from ...bus.recording import Recording
from ...bus.scenario import Scenario
from .launcher import Launcher

RSS_SLACK_MB = 8.0
RSS_SLACK_REL = 0.05
FD_SLACK = 2
P50_REL, P50_ABS_MS = 1.25, 0.5
P99_REL, P99_ABS_MS = 1.5, 1.0
BINS = 20  # latency intervals over the run


@dataclass
class Sample:
    """One look at every child: wall s since start, the plant's run time, RSS (bytes) and FDs by process.

    ``load`` is the machine's 1-minute load average: what else competes for the cores.
    """

    wall: float
    t: float | None
    load: float = 0.0
    rss: dict[str, int] = field(default_factory=dict)
    fds: dict[str, int] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)


class Sampler(threading.Thread):
    """Samples the launcher's children every ``interval`` s until closed (reads /proc only)."""

    def __init__(self, launcher: Launcher, interval: float) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.launcher, self.interval = launcher, interval
        self.samples: list[Sample] = []
        self._procs: dict[int, psutil.Process] = {}
        self._done = threading.Event()
        self._start = time.monotonic()

    def sample(self) -> Sample:
        """RSS, FDs and CPU share of every running child now."""
        st = self.launcher.status
        s = Sample(wall=time.monotonic() - self._start, t=st.t if st and st.state == "running" else None,
                   load=os.getloadavg()[0])
        for child in list(self.launcher.children):
            try:
                p = self._procs.setdefault(child.proc.pid, psutil.Process(child.proc.pid))
                with p.oneshot():
                    s.rss[child.name], s.fds[child.name] = p.memory_info().rss, p.num_fds()
                    s.cpu[child.name] = p.cpu_percent(None)
            except psutil.Error:  # it ended between the listing and the look
                continue
        return s

    def run(self) -> None:
        while not self._done.wait(self.interval):
            self.samples.append(self.sample())

    def close(self) -> None:
        self._done.set()
        self.join(timeout=5.0)


class _Stamped(msgspec.Struct):
    """The two fields of a perception or control message the latency needs."""

    step: int
    id: int


def latency_by_step(path: Path, n: int, steps: int) -> np.ndarray:
    """Per robot and step, the control's publish time minus its perception's, in ms (NaN where either is missing)."""
    decoder = msgspec.msgpack.Decoder(_Stamped)
    pub = {"perception": np.full((n, steps + 1), np.nan), "control": np.full((n, steps + 1), np.nan)}
    topics = [f"robot/{i}/{kind}" for i in range(1, n + 1) for kind in pub]
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(topics=topics, log_time_order=False):
            m = decoder.decode(msg.data)
            arr = pub[channel.topic.rsplit("/", 1)[1]]
            if 1 <= m.id <= n and 0 <= m.step <= steps and np.isnan(arr[m.id - 1, m.step]):
                arr[m.id - 1, m.step] = msg.publish_time
    return (pub["control"] - pub["perception"]) / 1e6


def _pcts(ms: np.ndarray) -> dict[str, float | int | None]:
    ms = ms[np.isfinite(ms)]
    if not len(ms):
        return {"n": 0, "p50_ms": None, "p99_ms": None}
    p50, p99 = np.percentile(ms, [50, 99])
    return {"n": int(len(ms)), "p50_ms": float(p50), "p99_ms": float(p99)}


def judge_latency(lat: np.ndarray, dt: float) -> dict:
    """Latency per interval and first third against last third."""
    steps = lat.shape[1]
    edges = np.linspace(0, steps, BINS + 1).astype(int)
    bins = [{"t0": float(a * dt), "t1": float(b * dt), **_pcts(lat[:, a:b].ravel())} for a, b in zip(edges, edges[1:])]
    first, last = _pcts(lat[:, : steps // 3].ravel()), _pcts(lat[:, steps - steps // 3:].ravel())
    ok = None
    if first["n"] and last["n"]:
        ok = bool(last["p50_ms"] <= P50_REL * first["p50_ms"] + P50_ABS_MS
                  and last["p99_ms"] <= P99_REL * first["p99_ms"] + P99_ABS_MS)
    return {"bins": bins, "first_third": first, "last_third": last, "flat": ok}


def _load_thirds(samples: list[Sample]) -> dict[str, float | None]:
    """The machine's mean load average over the first and the last third of the run (context for the latency)."""
    loads = [s.load for s in samples if s.t is not None]
    k = len(loads) // 3
    if k < 1:
        return {"first_third": None, "last_third": None, "max": None}
    return {"first_third": float(np.mean(loads[:k])), "last_third": float(np.mean(loads[-k:])), "max": max(loads)}


def judge_processes(samples: list[Sample]) -> dict[str, dict]:
    """Per process: RSS and FDs of the first and last third of the samples taken while the plant ran."""
    running = [s for s in samples if s.t is not None]
    out: dict[str, dict] = {}
    names = sorted({name for s in running for name in s.rss})
    for name in names:
        mine = [s for s in running if name in s.rss]
        k = len(mine) // 3
        if k < 1:
            out[name] = {"samples": len(mine), "flat": None}
            continue
        rss = np.array([s.rss[name] for s in mine]) / 2**20
        fds = np.array([s.fds[name] for s in mine])
        wall = np.array([s.wall for s in mine]) / 60
        first_mb, last_mb = float(np.median(rss[:k])), float(np.median(rss[-k:]))
        growth = last_mb - first_mb
        slope = float(np.polyfit(wall, rss, 1)[0]) if len(mine) > 2 and np.ptp(wall) > 0 else 0.0
        rss_ok = growth <= max(RSS_SLACK_MB, RSS_SLACK_REL * first_mb)
        fd_ok = int(fds[-k:].max()) <= int(fds[:k].max()) + FD_SLACK
        out[name] = {"samples": len(mine), "rss_first_mb": first_mb, "rss_last_mb": last_mb, "rss_growth_mb": growth,
                     "rss_slope_mb_per_min": slope, "rss_max_mb": float(rss.max()), "fds_first": int(fds[:k].max()),
                     "fds_last": int(fds[-k:].max()), "rss_flat": bool(rss_ok), "fds_flat": bool(fd_ok),
                     "flat": bool(rss_ok and fd_ok)}
    return out


def plot_soak(result: dict, samples: list[Sample], path: Path) -> Path:
    """RSS and FDs of every process and the latency per interval, over run time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    running = [s for s in samples if s.t is not None]
    for name in sorted({n for s in running for n in s.rss}):
        pts = [(s.t / 60, s.rss[name] / 2**20, s.fds[name]) for s in running if name in s.rss]
        t, rss, fds = zip(*pts)
        a.plot(t, rss, label=name)
        b.plot(t, fds, label=name)
    a.set_ylabel("RSS, MiB")
    a.legend(fontsize=7, ncol=4)
    b.set_ylabel("open file descriptors")
    bins = [x for x in result["latency"]["bins"] if x["n"]]
    mid = [(x["t0"] + x["t1"]) / 120 for x in bins]
    c.plot(mid, [x["p50_ms"] for x in bins], "o-", label="p50")
    c.plot(mid, [x["p99_ms"] for x in bins], "s-", label="p99")
    c.set_ylabel("perception to command, ms")
    c.set_xlabel("run time, min")
    c.legend(fontsize=8, loc="upper left")
    load = c.twinx()
    load.plot([s.t / 60 for s in running], [s.load for s in running], color="0.6", lw=1)
    load.set_ylabel("machine load, 1 min average", color="0.4")
    verdict = "flat" if result["ok"] else "NOT flat"
    fig.suptitle(f"soak {result['scenario']} ({result['mode']}, {result['minutes']:g} min): {verdict}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def soak(scenario_path: Path, sc: Scenario, overrides: list[str], run_dir: Path, *, mode: str = "realtime",
         can: str = "auto", interval: float = 5.0,
         on_status: Callable[[schemas.PlantStatus], None] | None = None) -> dict:
    """Run ``sc`` distributed, sample its processes and judge them; write soak.json and soak.png into ``run_dir``."""
    launcher = Launcher(scenario_path, sc, overrides, run_dir, mode=mode, can=can)
    sampler = Sampler(launcher, interval)
    try:
        launcher.start()
        sampler.start()
        launcher.supervise(on_status)
    finally:
        sampler.close()
        launcher.stop_all()
    rec = Recording(run_dir)
    stats = [r.message for r in rec.messages(["plant/stats"])]
    result = {
        "scenario": sc.name, "mode": mode, "minutes": sc.duration / 60, "interval_s": interval,
        "run_dir": str(run_dir), "run": launcher.run_id,
        "criteria": {"rss_slack_mb": RSS_SLACK_MB, "rss_slack_rel": RSS_SLACK_REL, "fd_slack": FD_SLACK,
                     "p50": [P50_REL, P50_ABS_MS], "p99": [P99_REL, P99_ABS_MS]},
        "processes": judge_processes(sampler.samples),
        "latency": judge_latency(latency_by_step(rec.path, sc.n, sc.steps), sc.dt),
        "load": _load_thirds(sampler.samples),
        "plant_stats": msgspec.to_builtins(stats[-1]) if stats else None,
        "samples": [asdict(s) for s in sampler.samples],
    }
    verdicts = [p["flat"] for p in result["processes"].values()] + [result["latency"]["flat"]]
    result["ok"] = bool(verdicts) and all(v is True for v in verdicts)
    (run_dir / "soak.json").write_text(json.dumps(result, indent=1) + "\n")
    plot_soak(result, sampler.samples, run_dir / "soak.png")
    return result
