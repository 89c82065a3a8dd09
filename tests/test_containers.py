"""Containers for real: one image for plant, recorder and agents, run by docker-compose and by ``formation run --spawn container``.

No engine runs here and no registry is reachable, so the ``engine`` fixture apt-installs
Debian's docker.io, docker-compose, mmdebstrap and runc when they are missing, starts a
private dockerd (tools/launch/containers.py: its own socket and directories under /var/tmp, no
bridge, no iptables), imports an mmdebstrapped bookworm base image and builds
docker/Dockerfile on it, offline, from a wheelhouse filled by the host's pip. Tests that
need it skip when that cannot be done and fail instead under
FORMATION_REQUIRE_CONTAINERS=1 (CI sets it). The daemon is stopped, and its directory
removed, when the module's tests are done; the time of each part is reported.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import psutil
import pytest

from formation.bus.recording import Recording
from formation.tools.launch import containers
from formation.tools.cli import main
from formation.tools.launch.containers import ContainerError, Dockerd
from formation.tools.launch.launcher import CONTAINER_LABEL
from formation.tools.logs.timeseries import load_series

from conftest import ROOT, SCENARIOS

REQUIRE = os.environ.get("FORMATION_REQUIRE_CONTAINERS") == "1"
IMAGE = "formation:test"
VA = SCENARIOS / "formation.toml"
SHORT = "duration=2"  # s of V-A for the --spawn container runs
COMPOSE_SHORT = "duration=8"  # s of V-A (of 20) for the compose run: the sim comparison needs no more


def _unavailable(reason: str) -> None:
    """Skip, or fail under FORMATION_REQUIRE_CONTAINERS=1, when containers cannot run here."""
    if REQUIRE:
        pytest.fail(f"FORMATION_REQUIRE_CONTAINERS=1 but containers cannot run here: {reason}")
    pytest.skip(f"containers cannot run here: {reason}")


def _report(request: pytest.FixtureRequest, line: str) -> None:
    """A line in pytest's terminal output, whatever the capture mode."""
    reporter = request.config.pluginmanager.get_plugin("terminalreporter")
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    if reporter is None or capture is None:
        print(line, file=sys.stderr)
        return
    with capture.global_and_fixture_disabled():
        reporter.write_line(line)


@pytest.fixture(scope="module")
def engine(request: pytest.FixtureRequest) -> Iterator[Dockerd]:
    """A private dockerd holding the base image and the project image ``IMAGE``; wiped at the end."""
    times: dict[str, float] = {}

    def timed(part: str, fn, *args, **kwargs):
        start = time.monotonic()
        try:
            return fn(*args, **kwargs)
        finally:
            times[part] = round(time.monotonic() - start, 1)

    reason = timed("packages", containers.install_packages)
    if reason:
        _unavailable(reason)
    d = Dockerd()
    root = d.root
    try:
        try:
            timed("dockerd start", d.start)
        except ContainerError as err:
            _unavailable(str(err))
        cache = os.environ.get("FORMATION_BASE_CACHE")  # a tarball kept between local sessions; CI has none
        try:
            timed("base image", containers.build_base_image, d, cache=Path(cache) if cache else None)
        except ContainerError as err:
            _unavailable(f"no base image: {err}")
        timed("project image", containers.build_project_image, d, IMAGE)
        yield d
    finally:
        timed("dockerd stop", d.stop)
        _report(request, f"container timings (s): {json.dumps(times)}")
    assert not root.exists(), "the daemon's directory is removed"
    assert not containers._mounts_under(root), "no mount of the daemon is left"
    assert not [p for p in psutil.process_iter(["cmdline"]) if str(root) in " ".join(p.info["cmdline"] or [])], \
        "no process of the daemon is left"



@pytest.fixture
def docker_env(engine: Dockerd, monkeypatch: pytest.MonkeyPatch) -> Dockerd:
    """This process's docker CLI calls go to the private daemon."""
    for key in ["DOCKER_HOST", "DOCKER_CONFIG", "DOCKER_BUILDKIT"]:
        monkeypatch.setenv(key, engine.env[key])
    return engine


def _truth(run_dir: Path) -> np.ndarray:
    s = load_series(Recording(run_dir))
    return np.stack([s.x, s.y, s.theta, s.v, s.omega, s.f1, s.f2], axis=-1)


def _sim(out: Path, *sets: str) -> Path:
    assert main(["sim", str(VA), "-o", str(out), "-q", "--no-plots", *[a for s in sets for a in ("--set", s)]]) == 0
    return out


def _equal_to_sim(run_dir: Path, sim_dir: Path) -> None:
    a, b = _truth(run_dir), _truth(sim_dir)
    assert a.shape == b.shape, "every step recorded"
    assert np.abs(a[..., :2] - b[..., :2]).max() <= 1e-9, f"positions differ by {np.abs(a - b).max():g}"


def _our_containers(d: Dockerd) -> list[str]:
    return d.run(["docker", "ps", "-aq", "--filter", f"label={CONTAINER_LABEL}"]).stdout.split()


def test_compose_file_is_what_formation_compose_makes(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """docker/compose.yml is the generator's output for V-A; other fleet sizes get one agent service each."""
    monkeypatch.chdir(ROOT)
    shipped = (ROOT / "docker" / "compose.yml").read_text()
    assert containers.compose_for(Path("scenarios/formation.toml"), 5, Path("docker/compose.yml")) == shipped
    out = tmp_path / "c.yml"
    pair = ["--set", "robots=[{pose=[0,0,0]},{pose=[1,1,0]}]", "--set", "formation.d=[[0,1],[1,0]]"]
    assert main(["compose", str(VA), *pair, "-o", str(out)]) == 0
    text = out.read_text()
    assert "agent-2:" in text and "agent-3:" not in text and "--set 'formation.d=[[0,1],[1,0]]'" in text


@pytest.mark.container
def test_compose_lockstep_equals_sim(docker_env: Dockerd, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    """docker-compose up of docker/compose.yml (V-A, lockstep, its first 8 s): every service exits 0, the recording
    equals sim."""
    start = time.monotonic()
    codes = containers.compose_run(docker_env, tmp_path / "run", scenario=VA, project="formation-test",
                                   run_id="compose-test", image=IMAGE,
                                   env={"FORMATION_PLANT_ARGS": f"--set {COMPOSE_SHORT}"})
    took = time.monotonic() - start
    _report(request, f"compose run of V-A: {took:.1f} s")
    assert codes == {"plant": 0, "recorder": 0, **{f"agent-{i}": 0 for i in range(1, 6)}}, codes
    _equal_to_sim(tmp_path / "run", _sim(tmp_path / "sim", COMPOSE_SHORT))
    assert Recording(tmp_path / "run").scenario.duration == 8.0, "the plant's --set reached every service"
    assert any(t.startswith("can/") for t in Recording(tmp_path / "run").topics), "CAN frames are recorded"
    assert _our_containers(docker_env) == [], "docker-compose down removed every container"


@pytest.mark.container
def test_spawn_container_equals_sim_and_leaves_nothing(docker_env: Dockerd, tmp_path: Path,
                                                       request: pytest.FixtureRequest) -> None:
    """formation run --spawn container (V-A, 2 s, lockstep, with the live view) equals sim; no container is left."""
    start = time.monotonic()
    assert main(["run", str(VA), "--spawn", "container", "--image", IMAGE, "--set", SHORT, "--live", "127.0.0.1:0",
                 "-o", str(tmp_path / "run"), "-q", "--no-plots"]) == 0
    _report(request, f"formation run --spawn container, V-A {SHORT}: {time.monotonic() - start:.1f} s")
    _equal_to_sim(tmp_path / "run", _sim(tmp_path / "sim", SHORT))
    assert (tmp_path / "run" / "logs" / "agent-5.log").read_text().strip(), "each container's output is its log"
    live = (tmp_path / "run" / "logs" / "live.log").read_text()  # foxglove-sdk is in the image, the view ran
    assert "truths drawn" in live and " 0 truths drawn" not in live, live[-2000:]
    assert _our_containers(docker_env) == []


@pytest.mark.container
def test_a_base_image_that_cannot_be_made_is_a_clear_error_and_leaves_no_image(docker_env: Dockerd) -> None:
    """mmdebstrap from a mirror nobody serves (a free loopback port): ContainerError naming mmdebstrap, no image of
    whatever docker import took in before the stream ended."""
    tag = "formation-base:broken"
    with pytest.raises(ContainerError, match="mmdebstrap failed"):
        containers.build_base_image(docker_env, tag, mirror=f"http://127.0.0.1:{containers.free_port()}/debian")
    assert not docker_env.has_image(tag)


@pytest.mark.container
def test_spawn_container_missing_image_is_a_clear_error(docker_env: Dockerd, tmp_path: Path, capsys) -> None:
    """No such image (and no registry to pull from): exit 1 naming the image and how to build it."""
    assert main(["run", str(VA), "--spawn", "container", "--image", "formation:nope", "--set", SHORT,
                 "-o", str(tmp_path), "-q", "--no-plots"]) == 1
    assert "formation:nope" in capsys.readouterr().err


@pytest.mark.container
def test_ctrl_c_stops_every_container(docker_env: Dockerd, tmp_path: Path) -> None:
    """SIGINT to the launcher's process group mid-run: exit 130, finalized recording, no container left."""
    from mcap.reader import make_reader

    proc = subprocess.Popen([sys.executable, "-m", "formation.tools.cli", "run", str(VA), "--spawn", "container",
                             "--image", IMAGE, "-o", str(tmp_path), "-q", "--no-plots"], start_new_session=True,
                            env=docker_env.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 90
        while not (tmp_path / "run.mcap").exists() or (tmp_path / "run.mcap").stat().st_size < 200_000:
            assert time.monotonic() < deadline and proc.poll() is None, "run did not start"
            time.sleep(0.2)
        # The agents start once the plant says the recorder is subscribed: wait for all seven.
        while len(_our_containers(docker_env)) < 7:  # plant, recorder, 5 agents
            assert time.monotonic() < deadline and proc.poll() is None, "not every container started"
            time.sleep(0.2)
        assert len(_our_containers(docker_env)) == 7
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130 and "interrupted" in out, out
    assert _our_containers(docker_env) == []
    with open(tmp_path / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0


@pytest.mark.container
def test_dask_compose_cluster_runs_a_sweep(docker_env: Dockerd, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    """docker/dask.yml: a scheduler and two workers in containers run formation sweep --scheduler, the same rows
    as in-process; down removes them."""
    from formation.tools.launch.launcher import free_port

    port = free_port()
    env = {"FORMATION_IMAGE": IMAGE, "DASK_PORT": str(port), "DASK_DASHBOARD": f"127.0.0.1:{free_port()}"}
    base = ["docker-compose", "--no-ansi", "-p", "formation-dask-test", "-f", str(ROOT / "docker" / "dask.yml")]
    common = ["sweep", str(VA), "--seeds", "0-11", "-q", "--set", "duration=4", "--set", "robots=[]",
              "--set", "initial.box=[0,0,4,4]"]
    start = time.monotonic()
    try:
        docker_env.run([*base, "up", "-d"], env=env, timeout=120)
        from distributed import Client

        with Client(f"tcp://127.0.0.1:{port}", timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        assert main([*common, "-o", str(tmp_path / "dask"), "--scheduler", f"tcp://127.0.0.1:{port}",
                     "--chunk", "3"]) == 0
    finally:
        logs = docker_env.run([*base, "logs", "--no-color"], env=env, check=False)
        (tmp_path / "dask.log").write_text(logs.stdout + logs.stderr)
        docker_env.run([*base, "down"], env=env, timeout=120, check=False)
    _report(request, f"dask compose cluster and sweep: {time.monotonic() - start:.1f} s")
    assert main([*common, "-o", str(tmp_path / "here")]) == 0
    remote = json.loads((tmp_path / "dask" / "sweep.json").read_text())
    local = json.loads((tmp_path / "here" / "sweep.json").read_text())
    assert remote["runs"] == local["runs"]
    assert (tmp_path / "dask.log").read_text().count("Starting Worker") >= 2
    ps = docker_env.run([*base, "ps", "-q"], env=env, check=False).stdout.split()
    assert ps == [], "down removed the cluster's containers"
