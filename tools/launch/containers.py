"""Containers: the compose file of a run, and a private Docker engine that builds and runs the image offline.

:func:`compose_file` writes the docker-compose file (format 2.4, which Debian's
docker-compose 1.29 reads) of one run: a plant, a recorder and one agent service per
robot, all from the one ``formation`` image (docker/Dockerfile), all in the host's
network namespace with the plant listening on a loopback endpoint, the run directory a
bind mount. ``formation compose SCENARIO -o FILE`` writes it; docker/compose.yml is its
output for the shipped five-robot scenarios.

The rest serves CI and tests on a machine with no running engine and no reachable
registry (tests/test_containers.py, ``python -m formation.tools.launch.containers``):

- :func:`install_packages` apt-installs Debian's docker.io, docker-compose, mmdebstrap
  and runc when they are missing;
- :class:`Dockerd` starts a daemon of its own (own socket, data root, exec root, pid
  file, daemon.json and client config under one directory in /var/tmp; no bridge, no
  iptables) and on stop leaves no process, mount or file of it behind; an engine
  already on the machine is never used or touched;
- :func:`build_base_image` makes a Debian bookworm image with mmdebstrap instead of
  pulling one;
- :func:`build_project_image` builds docker/Dockerfile from a wheelhouse that the host's
  pip fills through its configured index (the versions pinned to the running
  environment's), installed offline in a build that has no network at all.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from .launcher import CONTAINER_LABEL, DEFAULT_IMAGE, free_port

ROOT = Path(__file__).resolve().parents[2]  # the repository (tools/launch/containers.py)
DOCKERFILE = ROOT / "docker" / "Dockerfile"
COMPOSE_FILE = ROOT / "docker" / "compose.yml"
BASE_IMAGE = "formation-base:bookworm"
DEBIAN_MIRROR = "http://deb.debian.org/debian"
BASE_PACKAGES = "python3,python3-venv,python3-pip"
# Debian package of each program the CI path needs.
PACKAGES = {"dockerd": "docker.io", "docker": "docker.io", "docker-compose": "docker-compose",
            "mmdebstrap": "mmdebstrap", "runc": "runc"}
_SBIN = "/usr/local/sbin:/usr/sbin:/sbin"


class ContainerError(RuntimeError):
    """A step of the container path (install, engine, image build, compose run) failed."""


# --- the compose file -------------------------------------------------------------------

def _host_path(path: Path, base: Path) -> str:
    """``path`` relative to ``base`` as compose wants a bind-mount source (``./`` or ``../`` first)."""
    rel = os.path.relpath(path.resolve(), base.resolve())
    return rel if rel.startswith(("../", "./")) or rel == ".." else f"./{rel}"


def compose_file(n: int, *, scenario: str = "formation.toml", scenarios_dir: str = "../scenarios",
                 run_dir: str = "../runs/compose", plant_args: Sequence[str] = (), made_by: str = "",
                 path: str = "docker/compose.yml") -> str:
    """The compose file (to be saved as ``path``) of a run with ``n`` agents; its variables default to the arguments."""
    if n < 1:
        raise ValueError("a run needs at least one agent")
    extra = " ".join(plant_args)

    def var(name: str, default: str) -> str:
        return "${FORMATION_%s:-%s}" % (name, default)

    run, ep, can = var("RUN_ID", "compose"), var("ENDPOINT", "tcp/127.0.0.1:7447"), var("CAN", "auto")
    common = f"--run {run} --can {can}"
    digest = f"--scenario-digest={var('SCENARIO_DIGEST', '')}"
    lines = [
        f"# Plant, recorder and {n} agent{'s' if n > 1 else ''} of one formation run, each a container of the",
        "# formation image (docker/Dockerfile), all in the host's network namespace: the plant",
        "# listens on a loopback endpoint, every other process connects to it.",
        *([f"# Made by `{made_by}`; do not edit, make it again."] if made_by else []),
        "#",
        f"#   docker-compose -f {path} up      # returns when every process has exited",
        f"#   docker-compose -f {path} down    # removes the stopped containers",
        "#",
        "# Variables, from the environment or a .env file beside this one (default after ':-'):",
        "#   FORMATION_IMAGE       the image",
        "#   FORMATION_SCENARIOS   directory holding the scenario file, mounted read-only at /scenarios",
        "#   FORMATION_SCENARIO    the scenario file in it",
        "#   FORMATION_RUN_DIR     run directory, bind-mounted; the recorder writes run.mcap there",
        "#                         (and refuses to overwrite one); relative paths start at this file",
        "#   FORMATION_RUN_ID      run id: the key space formation/<run>/",
        "#   FORMATION_ENDPOINT    the plant's Zenoh endpoint, on loopback",
        "#   FORMATION_MODE        lockstep (deterministic, equals formation sim) or realtime",
        "#   FORMATION_CAN         auto (the host's vcan0 if it has one, else the Zenoh transport),",
        "#                         socketcan:IFACE, zenoh:CHANNEL",
        "#   FORMATION_USER        uid:gid the processes run as, e.g. \"$(id -u):$(id -g)\"",
        "#   FORMATION_PERCEPTION_TIMEOUT  s an agent waits for perception before its safe stop",
        "#   FORMATION_PLANT_ARGS  more plant arguments, e.g. \"--set duration=5\"",
        "#   FORMATION_SCENARIO_DIGEST  sha256 of the scenario (formation compose prints it): the recorder",
        "#                         and agents take only it; empty, they take the plant's (the router's) reply",
        'version: "2.4"',
        "",
        "x-formation: &formation",
        f"  image: {var('IMAGE', DEFAULT_IMAGE)}",
        "  network_mode: host",
        "  init: true",
        '  restart: "no"',
        f'  user: "{var("USER", "0:0")}"',
        "  volumes:",
        f"    - {var('SCENARIOS', scenarios_dir)}:/scenarios:ro",
        f"    - {var('RUN_DIR', run_dir)}:/run-dir",
        "  labels:",
        f"    {CONTAINER_LABEL}: {run}",
        "",
        "services:",
        "  plant:",
        "    <<: *formation",
        f"    command: >-\n      plant /scenarios/{var('SCENARIO', scenario)} {common}\n"
        f"      --listen {ep} --mode {var('MODE', 'lockstep')} --wait-for-recorder"
        + (f" {extra}" if extra else "") + f"\n      {var('PLANT_ARGS', '')}",
        "  recorder:",
        "    <<: *formation",
        "    stop_grace_period: 15s",
        f"    command: record {common} {digest} --connect {ep} -o /run-dir/run.mcap",
    ]
    for i in range(1, n + 1):
        lines += [f"  agent-{i}:", "    <<: *formation",
                  f"    command: >-\n      agent --id {i} {common} {digest} --connect {ep}\n"
                  f"      --perception-timeout {var('PERCEPTION_TIMEOUT', '2.0')}"]
    return "\n".join(lines) + "\n"


def compose_for(scenario: Path, n: int, out: Path | None, overrides: Sequence[str] = ()) -> str:
    """The compose file for a scenario file, its defaults relative to where the file will be."""
    base = out.parent if out is not None else Path.cwd()
    made_by = " ".join(["formation compose", str(scenario), *[f"--set '{s}'" for s in overrides],
                        *(["-o", str(out)] if out is not None else [])])
    return compose_file(n, scenario=scenario.name, scenarios_dir=_host_path(scenario.parent, base),
                        run_dir=_host_path(Path("runs/compose"), base),
                        plant_args=[f"--set '{s}'" for s in overrides], made_by=made_by,
                        path=str(out) if out is not None else "FILE")


# --- packages and the engine ------------------------------------------------------------

def _which(program: str) -> str | None:
    return shutil.which(program, path=f"{os.environ.get('PATH', '')}:{_SBIN}")


def missing_packages() -> list[str]:
    """The Debian packages whose programs are not installed."""
    return sorted({pkg for prog, pkg in PACKAGES.items() if _which(prog) is None})


def install_packages(timeout: float = 600.0) -> str | None:
    """apt-get install what is missing; None when all is there, else why it cannot be."""
    need = missing_packages()
    if not need:
        return None
    if os.geteuid() != 0 or _which("apt-get") is None:
        return f"{', '.join(need)} not installed, and apt-get cannot install them here (needs root and apt-get)"
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for argv in (["apt-get", "update", "-qq"],
                 ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *need]):
        try:
            r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return f"{' '.join(argv)} did not finish within {timeout:.0f} s"
        if r.returncode != 0:
            return f"{' '.join(argv)} failed ({r.returncode}): {(r.stdout + r.stderr).strip()[-800:]}"
    still = missing_packages()
    return f"still missing after apt-get install: {', '.join(still)}" if still else None


def _mounts_under(root: Path) -> list[str]:
    """Mount points at or below ``root``, deepest first."""
    points = []
    with open("/proc/self/mountinfo") as f:
        for line in f:
            point = re.sub(r"\\(\d{3})", lambda m: chr(int(m.group(1), 8)), line.split()[4])
            if point == str(root) or point.startswith(f"{root}/"):
                points.append(point)
    return sorted(points, key=len, reverse=True)


def _pids_using(root: Path) -> list[int]:
    """Processes whose command line names ``root`` (the daemon, its containerd and shims)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if str(root).encode() in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


class Dockerd:
    """A Docker daemon of our own under a fresh directory, stopped and wiped by :meth:`stop`.

    Nothing outside that directory is used: its socket, data root, exec root (containerd's
    state too), pid file, an empty daemon.json and the trust key live in it, and the clients
    get ``DOCKER_HOST`` and ``DOCKER_CONFIG`` pointing there, so an engine or client config
    already on the machine is never read or changed. No bridge, no iptables, no NAT: a
    container has only loopback or, with ``--network host``, the host's namespace.
    """

    def __init__(self, parent: Path = Path("/var/tmp")) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="formation-docker-", dir=parent))
        self.socket = self.root / "docker.sock"
        self.log = self.root / "dockerd.log"
        self.proc: subprocess.Popen | None = None
        (self.root / "client").mkdir()
        env = {k: v for k, v in os.environ.items() if not k.startswith(("DOCKER_", "COMPOSE_"))}
        self.env = {**env, "DOCKER_HOST": f"unix://{self.socket}", "DOCKER_CONFIG": str(self.root / "client"),
                    "DOCKER_BUILDKIT": "0"}

    def _argv(self, key_path: bool) -> list[str]:
        config = self.root / "daemon.json"
        # Else the engine writes its trust key to /etc/docker/key.json; newer engines have no such key.
        config.write_text(json.dumps({"deprecated-key-path": str(self.root / "key.json")} if key_path else {}))
        return [_which("dockerd") or "dockerd", "--bridge=none", "--iptables=false", "--ip6tables=false",
                "--ip-masq=false", f"--data-root={self.root / 'data'}", f"--exec-root={self.root / 'exec'}",
                f"--host=unix://{self.socket}", f"--pidfile={self.root / 'docker.pid'}", f"--config-file={config}"]

    def _ping(self) -> bool:
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(2.0)
                s.connect(str(self.socket))
                s.sendall(b"GET /_ping HTTP/1.0\r\n\r\n")
                return s.recv(4096).split(b"\r\n", 1)[0].endswith(b"200 OK")
        except OSError:
            return False

    def start(self, timeout: float = 60.0) -> None:
        """Start the daemon and wait until it answers; ContainerError with its log if it does not."""
        from .signals import die_with_parent

        for key_path in (True, False):
            with open(self.log, "ab") as log:
                self.proc = subprocess.Popen(self._argv(key_path), stdout=log, stderr=subprocess.STDOUT,
                                             stdin=subprocess.DEVNULL, start_new_session=True,
                                             preexec_fn=die_with_parent)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and self.proc.poll() is None and not self._ping():
                time.sleep(0.1)
            if self._ping():
                return
            if self.proc.poll() is None:
                break
            if not (key_path and "deprecated-key-path" in self.log.read_text(errors="replace")):
                break
        tail = self.log.read_text(errors="replace")[-1500:]
        self.stop()
        raise ContainerError(f"dockerd did not come up within {timeout:.0f} s:\n{tail}")

    def stop(self, grace: float = 30.0) -> None:
        """Stop the daemon (SIGTERM, SIGKILL after ``grace``), then remove every process, mount and file of it."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for pid in _pids_using(self.root):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for point in _mounts_under(self.root):
            subprocess.run(["umount", "-l", point], capture_output=True)
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> Dockerd:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self, argv: Sequence[str], *, timeout: float = 600.0, env: Mapping[str, str] | None = None,
            check: bool = True, stdin: int | None = None) -> subprocess.CompletedProcess:
        """Run a docker/docker-compose command against this daemon; ContainerError if it fails and ``check``."""
        try:
            r = subprocess.run(list(argv), env={**self.env, **(env or {})}, capture_output=True, text=True,
                               timeout=timeout, stdin=stdin)
        except subprocess.TimeoutExpired as err:
            raise ContainerError(f"{' '.join(argv)} did not finish within {timeout:.0f} s") from err
        if check and r.returncode != 0:
            raise ContainerError(f"{' '.join(argv)} failed ({r.returncode}):\n{(r.stdout + r.stderr)[-2000:]}")
        return r

    def has_image(self, name: str) -> bool:
        """Whether the daemon holds an image of that name."""
        return self.run(["docker", "image", "inspect", name], check=False).returncode == 0


# --- images -----------------------------------------------------------------------------

def build_base_image(d: Dockerd, tag: str = BASE_IMAGE, *, mirror: str = DEBIAN_MIRROR,
                     cache: Path | None = None) -> bool:
    """Import a Debian bookworm image with Python (mmdebstrap minbase); False if ``tag`` or ``cache`` had it.

    mmdebstrap writes the root file system as a tarball straight into ``docker import``: 31 s
    here, where debootstrap into a directory took 47 s and 1.8x the CPU. ``cache`` is an
    optional tarball of it kept between runs.
    """
    if d.has_image(tag):
        return False
    argv = ["mmdebstrap", "--quiet", "--variant=minbase", f"--include={BASE_PACKAGES}", "bookworm"]
    if cache is not None:
        built = not cache.is_file()
        if built:
            cache.parent.mkdir(parents=True, exist_ok=True)
            r = subprocess.run([*argv, str(cache), mirror], capture_output=True, text=True, timeout=600)
            if r.returncode != 0:
                cache.unlink(missing_ok=True)
                raise ContainerError(f"mmdebstrap failed ({r.returncode}):\n{(r.stdout + r.stderr)[-2000:]}")
        with open(cache, "rb") as f:
            d.run(["docker", "import", "-", tag], stdin=f.fileno())
        return built
    with tempfile.TemporaryFile() as log:
        strap = subprocess.Popen([*argv, "-", mirror], stdout=subprocess.PIPE, stderr=log)
        try:
            imported = d.run(["docker", "import", "-", tag], stdin=strap.stdout.fileno(), check=False)
        finally:
            strap.stdout.close()
            try:
                strap.wait(timeout=600)
            except subprocess.TimeoutExpired:
                strap.kill()
                strap.wait()
        if strap.returncode != 0:  # whatever docker imported of it is no base
            log.seek(0)
            d.run(["docker", "image", "rm", "-f", tag], check=False)
            told = (imported.stdout + imported.stderr)[-500:]
            also = "" if imported.returncode == 0 else f"\n(and docker import failed ({imported.returncode}): {told})"
            raise ContainerError(f"mmdebstrap failed ({strap.returncode}):\n"
                                 f"{log.read().decode(errors='replace')[-2000:]}{also}")
    if imported.returncode != 0:
        told = (imported.stdout + imported.stderr)[-2000:]
        raise ContainerError(f"docker import failed ({imported.returncode}):\n{told}")
    return True


def _pinned_versions() -> str:
    """``name==version`` of every distribution in this environment but the project: the image gets the same."""
    r = subprocess.run([sys.executable, "-m", "pip", "freeze", "--exclude-editable"], capture_output=True,
                       text=True, check=True)
    return "".join(f"{line}\n" for line in r.stdout.splitlines()
                   if re.fullmatch(r"[A-Za-z0-9._-]+==[^\s;@]+", line) and not line.lower().startswith("formation=="))


def make_wheelhouse(dest: Path) -> Path:
    """A formation wheel and wheels of all its dependencies (Dask's too: docker/dask.yml) in ``dest``, through the
    host's pip and its index."""
    dest.mkdir(parents=True, exist_ok=True)
    constraints = dest.parent / "constraints.txt"
    constraints.write_text(_pinned_versions())
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-cache-dir", "-w", str(dest),
                        "-c", str(constraints), f"{ROOT}[dask]"], capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise ContainerError(f"pip wheel failed ({r.returncode}):\n{(r.stdout + r.stderr)[-2000:]}")
    return dest


def build_project_image(d: Dockerd, tag: str = DEFAULT_IMAGE, *, base: str = BASE_IMAGE) -> None:
    """Build docker/Dockerfile on ``base`` from a fresh wheelhouse, offline (``--network none``)."""
    here = f"{sys.version_info.major}.{sys.version_info.minor}"
    there = d.run(["docker", "run", "--rm", "--network", "none", base, "python3", "-c",
                   "import sys; print(f'{sys.version_info.major}.{sys.version_info.minor}')"]).stdout.strip()
    if there != here:  # the wheels are this interpreter's
        raise ContainerError(f"{base} has Python {there}, this environment {here}: the wheelhouse would not fit")
    wheels = make_wheelhouse(d.root / "build" / "wheelhouse")
    try:
        d.run(["docker", "build", "-q", "--network", "none", "-f", str(DOCKERFILE), "--build-arg", f"BASE={base}",
               "-t", tag, str(wheels)])
    finally:
        shutil.rmtree(wheels.parent, ignore_errors=True)


# --- a compose run ----------------------------------------------------------------------

def compose_run(d: Dockerd, run_dir: Path, *, scenario: Path, project: str = "formation", run_id: str = "compose",
                image: str = DEFAULT_IMAGE, endpoint: str | None = None, compose: Path = COMPOSE_FILE,
                env: Mapping[str, str] | None = None, timeout: float = 300.0) -> dict[str, int]:
    """``docker-compose up`` one run into ``run_dir`` and ``down`` it again; each service's exit code.

    The services' output goes to ``run_dir/logs/compose.log``.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    variables = {"FORMATION_IMAGE": image, "FORMATION_RUN_DIR": str(run_dir.resolve()),
                 "FORMATION_RUN_ID": run_id, "FORMATION_SCENARIOS": str(scenario.resolve().parent),
                 "FORMATION_SCENARIO": scenario.name,
                 "FORMATION_ENDPOINT": endpoint or f"tcp/127.0.0.1:{free_port()}", **(env or {})}
    base = ["docker-compose", "--no-ansi", "-p", project, "-f", str(compose)]
    try:
        up = d.run([*base, "up", "--no-color"], env=variables, timeout=timeout, check=False)
        (run_dir / "logs" / "compose.log").write_text(up.stdout + up.stderr)
        if up.returncode != 0:
            raise ContainerError(f"docker-compose up failed ({up.returncode}):\n{(up.stdout + up.stderr)[-2000:]}")
        ids = d.run([*base, "ps", "-q"], env=variables).stdout.split()
        codes = {}
        for line in d.run(["docker", "inspect", "-f", "{{index .Config.Labels \"com.docker.compose.service\"}} "
                           "{{.State.ExitCode}}", *ids]).stdout.splitlines():
            service, code = line.split()
            codes[service] = int(code)
        return codes
    finally:
        d.run([*base, "down", "--timeout", "5"], env=variables, check=False)


# --- the whole CI path as a script ------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    """Install, start a private engine, build both images, run V-A with compose; print each part's time."""
    p = argparse.ArgumentParser(prog="python -m formation.tools.launch.containers", description=main.__doc__)
    p.add_argument("-o", "--out", type=Path, default=Path("runs/compose-ci"), help="run directory of the compose run")
    p.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "formation.toml")
    p.add_argument("--base-cache", type=Path, help="tarball of the base root file system to reuse between runs")
    args = p.parse_args(argv)
    times: dict[str, float] = {}

    def timed(part: str, fn, *a, **kw):
        start = time.monotonic()
        try:
            return fn(*a, **kw)
        finally:
            times[part] = time.monotonic() - start
            print(f"{part}: {times[part]:.1f} s", flush=True)

    reason = timed("packages", install_packages)
    if reason:
        print(f"error: {reason}", file=sys.stderr)
        return 2
    d = Dockerd()
    try:
        timed("dockerd", d.start)
        timed("base image", build_base_image, d, cache=args.base_cache)
        timed("project image", build_project_image, d)
        codes = timed("compose run", compose_run, d, args.out, scenario=args.scenario)
    finally:
        timed("dockerd stop", d.stop)
    print(json.dumps({"exit_codes": codes, "seconds": {k: round(v, 1) for k, v in times.items()}}, indent=2))
    return 0 if all(c == 0 for c in codes.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
