"""``formation soak``: its verdict on synthetic samples, and a short real soak (the 10-minute one is not CI's)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from formation.tools.cli import main
from formation.tools.launch.soak import Sample, judge_latency, judge_processes

from conftest import SCENARIOS


def _samples(rss_mb: list[float], fds: list[int]) -> list[Sample]:
    return [Sample(wall=5.0 * i, t=5.0 * i, rss={"p": int(r * 2**20)}, fds={"p": f})
            for i, (r, f) in enumerate(zip(rss_mb, fds))]


def test_the_verdict_tells_a_leak_from_noise() -> None:
    flat = judge_processes(_samples([100 + (i % 3) for i in range(30)], [16] * 30))["p"]
    assert flat["flat"] and abs(flat["rss_growth_mb"]) < 2
    leak = judge_processes(_samples([100 + i for i in range(30)], [16] * 30))["p"]
    assert not leak["rss_flat"] and leak["rss_slope_mb_per_min"] == pytest.approx(12.0)
    fds = judge_processes(_samples([100] * 30, [16 + i // 3 for i in range(30)]))["p"]
    assert fds["rss_flat"] and not fds["fds_flat"] and not fds["flat"]
    booting = _samples([50] * 3 + [100] * 30, [16] * 33)
    for s in booting[:3]:
        s.t = None  # samples before the plant runs do not count
    assert judge_processes(booting)["p"]["flat"]


def test_the_latency_verdict_compares_the_first_and_last_third() -> None:
    rng = np.random.default_rng(0)
    steady = rng.normal(3.0, 0.5, (5, 3000))
    assert judge_latency(steady, 0.005)["flat"]
    growing = steady + np.linspace(0, 6, 3000)
    result = judge_latency(growing, 0.005)
    assert not result["flat"] and len(result["bins"]) == 20
    assert result["bins"][-1]["p50_ms"] > result["bins"][0]["p50_ms"] + 4


@pytest.mark.distributed
def test_a_short_soak_writes_its_samples_verdict_and_figure(tmp_path: Path) -> None:
    code = main(["soak", str(SCENARIOS / "flocking.toml"), "--minutes", "0.2", "--interval", "1",
                 "-o", str(tmp_path), "-q"])
    result = json.loads((tmp_path / "soak.json").read_text())
    assert code == (0 if result["ok"] else 1)
    assert set(result["processes"]) == {"plant", "recorder", *(f"agent-{i}" for i in range(1, 6))}
    for name, p in result["processes"].items():
        assert p["samples"] >= 3 and p["fds_first"] > 0 and p["rss_first_mb"] > 10, name
    assert len(result["samples"]) >= 8
    lat = result["latency"]
    assert len(lat["bins"]) == 20 and lat["first_third"]["n"] > 1000 and lat["last_third"]["p50_ms"] > 0
    assert result["plant_stats"]["mode"] == "realtime" and result["minutes"] == 0.2
    assert (tmp_path / "soak.png").stat().st_size > 10_000
