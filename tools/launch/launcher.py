"""``formation run``: plant, recorder and one agent per robot as separate OS processes.

The launcher picks a free loopback port for the plant's Zenoh router, starts every
process with its log in ``<run dir>/logs/``, follows the plant's status for the progress
bar, and on any exit (end of run, Ctrl-C, a child's crash) stops every child: SIGTERM,
then SIGKILL after a grace period. Children also get SIGTERM from the kernel if the
launcher itself dies (PR_SET_PDEATHSIG), so no agent outlives it. A scenario's process
faults (``[[faults.process]]``: kill, restart, stop, continue) are done from the
supervising loop (``process_faults``); the exits they cause are no failures.

With ``use_containers`` each child is instead a ``docker run`` of the project image
(``ContainerSpawn``), supervised the same way; stopping also stops and removes every
container the run started.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from subprocess import Popen

from ...agent import compiled
from ...bus import checks, schemas
from ...bus.can_frames import BAUDRATE, NODES
from ...bus.keys import Keys
from ...bus.scenario import Scenario
from ...bus.security import RunSecurity, load_config, write_run_security
from ...bus.session import client_options, open_session
from ...plant import LOCKSTEP_PERCEPTION_TIMEOUT
from .forkserver import ForkedProcess, ForkServer, ForkServerError, cli_argv
from .process_faults import PLANT_LOSS_TIMEOUT, ProcessFaults, lease_settings, write_zenoh_config
from .priority import DEFAULT_RT_PRIORITY, realtime_permitted
from .signals import die_with_parent

log = logging.getLogger(__name__)

RECORDER_GRACE = 15.0  # s the recorder may take to finalize after the plant ends without using any CPU
# ... and at most, while it is working (its CPU time still growing): a realtime run that overloaded the machine
# (its plant and agents under SCHED_FIFO take the cores first) leaves the recorder minutes of backlog to write.
RECORDER_MAX_GRACE = 600.0
# The recorder's niceness in realtime without SCHED_FIFO: the plant and the agents have deadlines, it has
# queues. Not in lockstep, where the others take every cycle they can and a recorder at nice 10 fell so far
# behind that it did not finish within 15 s of the plant (in user-mode Linux, one CPU).
RECORDER_NICE = 10
BOOT_TIMEOUT = 60.0  # s the plant and recorder may take to come up before the agents start
DEFAULT_IMAGE = "formation:latest"
CONTAINER_LABEL = "formation.run"  # its value is the run id, on every container of a run
MAX_AGENTS = NODES  # one agent process per robot, and a robot is a CAN node id 1..64
RUN_ID_SUFFIX = len("-20260101-120000-abcdef")  # what a run id adds to the scenario name


def check_fleet(n: int, what: str = "a distributed run") -> None:
    """ValueError unless ``n`` agents fit: one process per robot, each robot a CAN node id 1..MAX_AGENTS."""
    if not 1 <= n <= MAX_AGENTS:
        raise ValueError(f"{what}: {n} robots; a distributed run has one agent process per robot, each a CAN "
                         f"node id, so 1..{MAX_AGENTS} robots (formation sim runs any number in one process)")


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a live local process, from /proc (None once it is gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def context_switches(pid: int | str = "self") -> int | None:
    """Context switches, voluntary and not, of every thread of a live local process so far (None once it is gone).

    A lockstep step's cost on a VM is its wake-ups as much as its work (docs/bench.md): the bench
    reports these per step beside the CPU.
    """
    total = 0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                for line in (task / "status").read_text().splitlines():
                    if line.startswith(("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches")):
                        total += int(line.split()[1])
            except OSError:  # a thread that ended meanwhile: its switches are gone with it
                continue
    except OSError:
        return None
    return total


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Meanwhile the first SIGTERM raises KeyboardInterrupt (main thread), so it stops a run as Ctrl-C does."""
    def handler(_signum: int, _frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the children's stop short
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclass
class Child:
    """A started process with its log."""

    name: str
    proc: Popen | ForkedProcess
    log: Path

    def tail(self, lines: int = 15) -> str:
        """The last lines of its log."""
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return "(no log)"

    def failed(self, code: int, when: str = "") -> "ChildFailed":
        """The error of its exit with ``code`` (``when``: e.g. " while starting"), with the end of its log."""
        return ChildFailed(f"{self.name} exited with code {code}{when}; last lines of {self.log}:\n{self.tail()}")


class _StatusFollower(threading.Thread):
    """Connects to the plant in the background (it may finish before a connection is up) and
    subscribes to its status; the launcher watches its children meanwhile."""

    def __init__(self, endpoint: str, key: str, callback: Callable, alive: Callable[[], bool],
                 config_file: Path | None = None) -> None:
        super().__init__(name="status-follower", daemon=True)
        self.endpoint, self.key, self.callback, self.alive = endpoint, key, callback, alive
        self.config_file = config_file
        self.session = None
        self._closed = threading.Event()
        self._lock = threading.Lock()

    def run(self) -> None:
        while not self._closed.is_set() and self.alive():
            try:
                session = open_session(client_options(self.endpoint, self.config_file, timeout=1.0))
            except Exception:  # zenoh.ZError: not listening yet, try again while the plant lives
                continue
            with self._lock:
                if self._closed.is_set():
                    session.close()
                    return
                self.session = session
                session.declare_subscriber(self.key, self.callback)
            return

    def close(self) -> None:
        with self._lock:
            self._closed.set()
            if self.session is not None:
                self.session.close()
        self.join(timeout=2.0)


class ChildFailed(RuntimeError):
    """A process of the run exited with an error before the run finished."""


class ProcessSpawn:
    """Children as local processes: forked from a warm fork server (the default), or each a fresh
    ``python -m formation.tools.cli ...`` (``fresh=True``, ``formation run --spawn fresh``)."""

    def __init__(self, fresh: bool = False, log: Path | None = None) -> None:
        self.fresh = fresh
        self.log = log  # the fork server's own output
        self._server: ForkServer | None = None

    def prepare(self) -> None:
        """Start the fork server (it imports what the children need while the launcher goes on)."""
        if not self.fresh and self._server is None:
            if self.log is not None:
                self.log.parent.mkdir(parents=True, exist_ok=True)
            self._server = ForkServer(self.log)

    def argv(self, name: str, args: list[str]) -> list[str]:
        """The command line of child ``name`` (as a fresh process; a forked one shows it as its title)."""
        return cli_argv(args)

    def start(self, name: str, args: list[str], log: Path, env: dict[str, str]) -> Popen | ForkedProcess:
        """Child ``name`` running ``formation <args>``, its output appended to ``log``."""
        if self._server is None:
            return popen(self.argv(name, args), log, env)
        try:
            return self._server.spawn(name, args, log, env)
        except ForkServerError as err:
            raise ChildFailed(str(err)) from None

    def stop(self, names: list[str], grace: float) -> None:
        """Nothing beyond the launcher's signals: each child is its own process."""

    def cleanup(self) -> None:
        """End the fork server (every child has exited by now)."""
        if self._server is not None:
            self._server.close()
            self._server = None


def popen(argv: list[str], log: Path, env: dict[str, str]) -> Popen:
    """``argv`` started fresh, its output appended to ``log``, with SIGTERM when the launcher dies."""
    with open(log, "ab") as f:
        return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                preexec_fn=die_with_parent, env=env)


class ContainerSpawn:
    """Children as containers of one image, each a foreground ``docker run`` supervised like a process.

    Every container is in the host's network namespace (the plant listens on loopback as a
    process would), runs as the launcher's user in the launcher's working directory, and
    sees the run directory and the scenario's directory at their own paths, so every
    argument means inside what it means outside. ``docker run`` forwards SIGTERM and SIGINT
    to its container; ``stop`` stops the containers themselves and ``cleanup`` force-removes
    any left with the run's label, so none outlives the run.
    """

    def __init__(self, image: str, run_id: str, mounts: list[tuple[Path, bool]], docker: str = "docker") -> None:
        self.image, self.run_id, self.docker = image, run_id, docker
        self.mounts = mounts  # (host path, read-only)

    def container(self, name: str) -> str:
        """The container name of child ``name``."""
        return re.sub(r"[^A-Za-z0-9_.-]", "-", f"formation-{self.run_id}-{name}")

    def _docker(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
        return subprocess.run([self.docker, *args], capture_output=True, text=True, timeout=timeout)

    def prepare(self) -> None:
        """ChildFailed unless the docker CLI runs and the image is there (no registry to pull from)."""
        if shutil.which(self.docker) is None:
            raise ChildFailed(f"--spawn container needs the docker CLI ({self.docker!r} not found)")
        r = self._docker("image", "inspect", self.image)
        if r.returncode != 0:
            raise ChildFailed(f"no image {self.image!r} ({r.stderr.strip()}); build it with "
                              f"'docker build -f docker/Dockerfile -t {self.image} .'")

    def argv(self, name: str, args: list[str]) -> list[str]:
        """``docker run`` of child ``name``: host network, the run's label, the mounts, the image's ``formation``."""
        volumes = [a for path, ro in self.mounts for a in ("-v", f"{path}:{path}{':ro' if ro else ''}")]
        return [self.docker, "run", "--rm", "--init", "--name", self.container(name),
                "--label", f"{CONTAINER_LABEL}={self.run_id}", "--network", "host",
                "--user", f"{os.getuid()}:{os.getgid()}", "-w", os.getcwd(), *volumes,
                "-e", "PYTHONUNBUFFERED=1", self.image, *args]

    def start(self, name: str, args: list[str], log: Path, env: dict[str, str]) -> Popen:
        """The foreground ``docker run`` of child ``name``, its output appended to ``log``."""
        return popen(self.argv(name, args), log, env)

    def stop(self, names: list[str], grace: float) -> None:
        """``docker stop`` (SIGTERM, SIGKILL after ``grace``) the containers of children still running."""
        if names:
            self._docker("stop", "--time", str(max(1, round(grace))), *map(self.container, names),
                         timeout=grace + 30)

    def cleanup(self) -> None:
        """Force-remove every container that still carries this run's label."""
        ids = self._docker("ps", "-aq", "--filter", f"label={CONTAINER_LABEL}={self.run_id}").stdout.split()
        if ids:
            self._docker("rm", "-f", *ids)


class Launcher:
    """Starts and supervises the processes of one distributed run."""

    def __init__(self, scenario_path: Path, sc: Scenario, overrides: list[str], run_dir: Path, *,
                 mode: str, can: str, secure: bool = False, lockstep_timeout: float | None = None,
                 bitrate: int = BAUDRATE, rt_priority: int | None = None) -> None:
        self.scenario_path = scenario_path
        self.sc = sc
        self.overrides = overrides
        self.run_dir = run_dir
        self.mode = mode
        self.can = can
        self.bitrate = bitrate  # every process's: the Zenoh transport's emulated wire, the bus-load figures
        self.lockstep_timeout = lockstep_timeout
        # Realtime: the plant and the agents under SCHED_FIFO (tools.launch.priority), if this machine lets us;
        # lockstep has no deadlines, and FIFO processes taking every cycle would starve the recorder.
        self.rt_priority = 0
        self.rt_note: str | None = None  # why the realtime priority was wanted and not given
        want = DEFAULT_RT_PRIORITY if rt_priority is None else rt_priority
        if mode == "realtime" and want:
            why = realtime_permitted(want)
            if why is None:
                self.rt_priority = want
            else:
                self.rt_note = f"{why}: the plant and the agents run at normal priority"
        self.digest = sc.digest()  # every child takes only this scenario from the plant
        self.run_id = f"{sc.name[:64 - RUN_ID_SUFFIX]}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.security: RunSecurity | None = None
        if secure:  # mutual TLS, a password per process and the plant's access control (bus.security)
            self.security = write_run_security(run_dir / "security", self.run_id, sc.n, port=port)
            self.endpoint = f"tls/127.0.0.1:{port}"
        self.children: list[Child] = []
        self.logs = run_dir / "logs"
        self.spawner: ProcessSpawn | ContainerSpawn = ProcessSpawn(log=self.logs / "forkserver.log")
        # Process faults of the scenario, done while supervising; a run with a hung agent gets a short lease.
        self.faults = ProcessFaults(self, sc.faults.process) if sc.faults.process else None
        self.zenoh_settings = lease_settings(sc.faults.process)
        self.status: schemas.PlantStatus | None = None  # the plant's latest, from the status follower
        self.agent_args: dict[int, list[str]] = {}
        self.recorder_args: list[str] = []  # more options of formation record
        self._limits = checks.Limits.of(sc)
        self._follower: _StatusFollower | None = None
        self._status_seen = threading.Event()
        self._on_status: Callable[[schemas.PlantStatus], None] | None = None
        self.live: tuple[str, int] | None = None  # where formation live serves the run (serve_live)
        self.live_url: str | None = None
        self._live_warned = False

    def serve_live(self, host: str, port: int) -> None:
        """Start a ``formation live`` child beside the recorder, serving the run to Foxglove on host:port.

        The address is tried here, before any child starts, so a port in use is one error up front
        (port 0: a free one is chosen now). OSError if it cannot be bound.
        """
        from ...bus.foxglove_ws import ws_url

        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
            port = s.getsockname()[1]
        self.live = (host, port)
        self.live_url = ws_url(host, port)

    def use_containers(self, image: str = DEFAULT_IMAGE, docker: str = "docker") -> None:
        """Start every child as a container of ``image`` instead of a process (before ``start``)."""
        run_dir, scenarios = self.run_dir.resolve(), self.scenario_path.resolve().parent
        mounts = [(run_dir, False)]
        if scenarios != run_dir:
            mounts.append((scenarios, True))
        self.spawner = ContainerSpawn(image, self.run_id, mounts, docker)
        # A container may not use SCHED_FIFO without CAP_SYS_NICE and a realtime budget of its cgroup: not given.
        self.rt_priority = 0

    @property
    def recorder_nice(self) -> int:
        """The recorder's niceness: below the plant and agents when nothing else puts them first. With SCHED_FIFO
        they go first anyway, and at nice 10 a busy machine's other work would leave the recorder behind."""
        return RECORDER_NICE if self.mode == "realtime" and not self.rt_priority else 0

    def _spawn(self, name: str, args: list[str], append: bool = False) -> Child:
        self.logs.mkdir(parents=True, exist_ok=True)
        log = self.logs / f"{name}.log"
        with open(log, "ab" if append else "wb") as f:
            if append:
                f.write(b"--- started again by the launcher (scenario process fault) ---\n")
        proc = self.spawner.start(name, args, log, {**os.environ, "PYTHONUNBUFFERED": "1"})
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def _config_file(self, name: str) -> Path | None:
        """The Zenoh config file of process ``name``: its secure one and/or the fault settings, else None."""
        base = self.security.config(name) if self.security else None
        if not self.zenoh_settings:
            return base
        return write_zenoh_config(self.run_dir / "zenoh" / f"{name}.json5", load_config(base) if base else {},
                                  self.zenoh_settings)

    def _config(self, name: str) -> list[str]:
        """``--zenoh-config`` of process ``name`` if it has a config file, else nothing."""
        path = self._config_file(name)
        return ["--zenoh-config", str(path)] if path else []

    def start(self) -> None:
        """Start the plant, the recorder and every agent."""
        if self.faults is not None and not isinstance(self.spawner, ProcessSpawn):
            raise ChildFailed("process faults ([[faults.process]]) signal processes: they need --spawn process")
        try:
            check_fleet(self.sc.n)  # before any child: 10^7 robots would otherwise be 10^7 processes
        except ValueError as err:
            raise ChildFailed(str(err)) from None
        if isinstance(self.spawner, ProcessSpawn):  # containers bring their own (docker/Dockerfile)
            compiled.prepare()  # the agents' control law, built here once for all of them if it is not yet
        self.spawner.prepare()
        sets = [a for s in self.overrides for a in ("--set", s)]
        common = ["--run", self.run_id, "--can", self.can, "--bitrate", str(self.bitrate)]
        digest = ["--scenario-digest", self.digest]
        rt = ["--rt-priority", str(self.rt_priority)] if self.rt_priority else []
        self.plant = self._spawn("plant", ["plant", str(self.scenario_path), *sets, *common, *rt, "--listen",
                                           self.endpoint, "--mode", self.mode, "--wait-for-recorder",
                                           *(["--lockstep-timeout", str(self.lockstep_timeout)]
                                             if self.lockstep_timeout is not None else []),
                                           *self._config("plant")])
        self.recorder = self._spawn("recorder", ["record", *common, *digest, "--connect", self.endpoint,
                                                 "-o", str(self.run_dir / "run.mcap"),
                                                 "--nice", str(self.recorder_nice),
                                                 *self.recorder_args,
                                                 *self._config("recorder")])
        if self.live is not None:
            host, port = self.live
            address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
            self._spawn("live", ["live", "--run", self.run_id, *digest, "--connect", self.endpoint,
                                 "--address", address, *(["--idle"] if self.mode == "realtime" else []),
                                 *self._config("live")])
        self._follow()
        self._wait_for_recorder()
        # In lockstep the plant waits for the slowest agent (or its lockstep timeout); that is not a lost plant.
        wait = LOCKSTEP_PERCEPTION_TIMEOUT if self.lockstep_timeout is None else self.lockstep_timeout + 1.0
        timeout = ["--perception-timeout", str(max(2.0, wait))] if self.mode == "lockstep" else []
        # An agent without its plant safe-stops, then leaves: nothing of the run can resume it.
        loss = ["--on-plant-loss", "exit", "--plant-loss-timeout", str(PLANT_LOSS_TIMEOUT)]
        for i in range(1, self.sc.n + 1):
            self.agent_args[i] = ["agent", "--id", str(i), *common, *rt, *digest, "--connect", self.endpoint, *timeout,
                                  *loss, *self._config(f"agent-{i}")]
            self._spawn(f"agent-{i}", self.agent_args[i])

    def _follow(self) -> None:
        """Start following the plant's status (the first one says the recorder is subscribed)."""
        def on_sample(sample) -> None:
            try:
                msg = checks.receive(sample.payload.to_bytes(), schemas.PlantStatus, self._limits)
            except schemas.MessageError:
                return
            self.status = msg
            self._status_seen.set()
            if self._on_status:
                self._on_status(msg)

        self._follower = _StatusFollower(self.endpoint, Keys(self.run_id).plant_status, on_sample,
                                         alive=lambda: self.plant.proc.poll() is None,
                                         config_file=self._config_file("launcher"))
        self._follower.start()

    def _wait_for_recorder(self) -> None:
        """Wait for the plant's first status before any agent starts: the plant says nothing until the recorder
        is subscribed, so every message of the agents, their first status too, is recorded."""
        deadline = time.monotonic() + BOOT_TIMEOUT
        while not self._status_seen.wait(0.05):
            for child in (self.plant, self.recorder):
                if child.proc.poll() is not None:
                    raise child.failed(child.proc.returncode, " while starting")
            if time.monotonic() > deadline:
                raise ChildFailed(f"the plant and recorder did not come up within {BOOT_TIMEOUT:.0f} s; "
                                  f"see {self.plant.log} and {self.recorder.log}")

    def restart_agent(self, robot: int) -> Child:
        """Start agent ``robot`` again with its first command line (its log appended to), in place of the old one."""
        name = f"agent-{robot}"
        self.children = [c for c in self.children if c.name != name]
        return self._spawn(name, self.agent_args[robot], append=True)

    def supervise(self, on_status: Callable[[schemas.PlantStatus], None] | None = None,
                  stop: threading.Event | None = None) -> None:
        """Follow the run until the plant and recorder exit; raise ChildFailed on a crash."""
        stop = stop or threading.Event()
        self._on_status = on_status
        if self._follower is None:
            self._follow()
        follower = self._follower
        assert follower is not None
        try:
            plant_ended = None
            while not stop.is_set():
                if self.faults is not None:
                    self.faults.tick(self.status, follower.session)
                for child in self.children:
                    code = child.proc.poll()
                    if code in (None, 0) or (self.faults is not None and self.faults.expected(child, code)):
                        continue
                    if child.name == "live":  # a viewer: its loss is said once and does not end the run
                        if not self._live_warned:
                            self._live_warned = True
                            log.warning("the live view exited with code %s (the run goes on); see %s",
                                        code, child.log)
                        continue
                    raise child.failed(code)
                if self.plant.proc.poll() is not None:
                    if self.recorder.proc.poll() is not None:
                        break
                    now, cpu = time.monotonic(), cpu_seconds(self.recorder.proc.pid)
                    if plant_ended is None:
                        plant_ended = idle_since = now
                        recorder_cpu = cpu
                    if cpu is not None and recorder_cpu is not None and cpu > recorder_cpu + 0.05:
                        idle_since, recorder_cpu = now, cpu  # still writing what it was behind on
                    if now - idle_since > RECORDER_GRACE or now - plant_ended > RECORDER_MAX_GRACE:
                        raise ChildFailed(f"recorder did not finish within {now - plant_ended:.0f} s of the plant "
                                          f"(the last {now - idle_since:.0f} s without using CPU); "
                                          f"see {self.recorder.log}")
                time.sleep(0.05)
        finally:
            follower.close()
            self._follower = None

    def stop_all(self, grace: float = 2.0) -> None:
        """SIGTERM every child still running, SIGKILL what is left after ``grace`` seconds."""
        if self._follower is not None:
            self._follower.close()
            self._follower = None
        self.spawner.stop([c.name for c in self.children if c.proc.poll() is None], grace)
        for child in self.children:
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGCONT)  # a stopped process would not act on its SIGTERM
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for child in self.children:
            try:
                child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait()
        self.spawner.cleanup()
