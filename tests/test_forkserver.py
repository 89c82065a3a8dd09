"""The fork server: children forked from one warm interpreter behave as fresh ``python -m formation.tools.cli``."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import psutil
import pytest

from formation.tools.launch.forkserver import ForkServer
from formation.tools.launch.launcher import free_port

from conftest import SCENARIOS, leftover_children


@pytest.fixture
def server(tmp_path: Path):
    fs = ForkServer(tmp_path / "forkserver.log")
    try:
        yield fs
    finally:
        fs.close()


def _connecting_agent(server: ForkServer, log: Path):
    """An agent waiting for a plant that is not there (it retries for 30 s): a child that lives until signalled."""
    return server.spawn("agent-1", ["agent", "--id", "1", "--run", "nobody", "--connect",
                                    f"tcp/127.0.0.1:{free_port()}", "--boot-timeout", "30"], log, dict(os.environ))


def test_a_forked_command_runs_where_and_as_a_fresh_one_would(server: ForkServer, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # the launcher's working directory at the spawn: a relative -o lands there
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    runs = {}
    for name, columns in (("narrow", {"COLUMNS": "40"}), ("piped", {})):  # the environment of each spawn
        log = tmp_path / f"{name}.log"
        proc = server.spawn(name, ["sim", str(SCENARIOS / "formation.toml"), "--set", "duration=0.05", "-o", name,
                                   "--no-plots"], log, {**env, **columns})
        assert proc.wait(60) == 0, log.read_text()
        assert (tmp_path / name / "report.json").exists() and (tmp_path / name / "run.mcap").exists()
        runs[name] = [line for line in log.read_text().splitlines() if line.startswith("│")]  # its report table
    assert max(map(len, runs["narrow"])) <= 40 < max(map(len, runs["piped"]))  # COLUMNS=40 was its own


def test_exit_codes_are_those_of_the_command(server: ForkServer, tmp_path: Path) -> None:
    usage = server.spawn("bad", ["sim", "--no-such-option"], tmp_path / "bad.log", dict(os.environ))
    missing = server.spawn("missing", ["sim", str(tmp_path / "nothing.toml")], tmp_path / "missing.log",
                           dict(os.environ))
    version = server.spawn("version", ["--version"], tmp_path / "version.log", dict(os.environ))
    assert usage.wait(30) == 2 and "the following arguments are required" in (tmp_path / "bad.log").read_text()
    assert missing.wait(30) == 2 and "error" in (tmp_path / "missing.log").read_text()
    assert version.wait(30) == 0 and "formation" in (tmp_path / "version.log").read_text()


def test_a_child_has_its_own_name_and_title_and_takes_signals(server: ForkServer, tmp_path: Path) -> None:
    log = tmp_path / "agent.log"
    proc = _connecting_agent(server, log)
    deadline = time.monotonic() + 30
    while "connecting to" not in (log.read_text() if log.exists() else ""):
        assert time.monotonic() < deadline and proc.poll() is None, log.read_text()
        time.sleep(0.05)
    child = psutil.Process(proc.pid)
    assert child.name() == "agent-1"
    assert "-m formation.tools.cli agent --id 1 --run nobody --connect" in " ".join(child.cmdline())
    assert psutil.Process(server.server.pid).name() == "forkserver"
    with pytest.raises(subprocess.TimeoutExpired):
        proc.wait(0.2)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)  # stops it while it connects: within a connect slice, not the 30 s
    assert proc.wait(10) == 0
    assert time.monotonic() - t0 < 2.0
    assert "stopped while connecting" in log.read_text()
    proc.send_signal(signal.SIGKILL)  # ended: a no-op, never a signal to whoever has its pid now
    assert proc.poll() == 0


def test_a_killed_child_reports_its_signal(server: ForkServer, tmp_path: Path) -> None:
    proc = _connecting_agent(server, tmp_path / "agent.log")
    proc.kill()
    assert proc.wait(10) == -signal.SIGKILL


def test_closing_the_server_ends_what_it_forked_and_itself(tmp_path: Path) -> None:
    fs = ForkServer(tmp_path / "forkserver.log")
    proc = _connecting_agent(fs, tmp_path / "agent.log")
    pid = proc.pid
    fs.close()  # the launcher done or gone: nothing it started outlives it
    assert fs.server.returncode == 0
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    assert leftover_children() == []


def test_sigkill_of_the_server_takes_its_children_down(tmp_path: Path) -> None:
    fs = ForkServer(tmp_path / "forkserver.log")
    try:
        proc = _connecting_agent(fs, tmp_path / "agent.log")
        child = psutil.Process(proc.pid)
        fs.server.kill()
        assert proc.wait(10) is not None  # the launcher's side learns it from the lost server
        child.wait(10)  # PR_SET_PDEATHSIG: SIGTERM from the kernel
    finally:
        fs.close()
    assert leftover_children() == []
