"""A warm fork server: a run's processes forked from one interpreter that has imported them already.

Each of a run's processes is ``formation <command> ...`` in a Python of its own. Started
fresh, every one of them first imports numpy, python-can, cantools, Zenoh and the project
(0.5-0.7 s of CPU here, 0.35 s of it before its first line of its own), and a fleet's
agents do that together on two cores. The launcher instead starts one server
(``python -m formation.tools.launch.forkserver FD``) that imports all of it once, with
no thread of its own and no session open, and forks each child from it: the child sets
up its log, its environment, its working directory and its process title as a fresh
``python -m formation.tools.cli`` would have them, and runs the same ``main``.

The server is the children's parent: it reaps them and reports each exit to the launcher
over the socket pair it was started with (lines of JSON). :class:`ForkedProcess` is the
launcher's handle, a :class:`subprocess.Popen` as far as the launcher uses one (``pid``,
``poll``, ``wait``, ``send_signal``, ``kill``, ``returncode``), signalling through a
pidfd, so a pid the server has reaped and the kernel reused is never signalled.
Children get SIGTERM when the server dies, and the server when the launcher dies
(PR_SET_PDEATHSIG), so nothing outlives a killed launcher; a launcher that merely closes
the socket has the server stop what is left (SIGTERM, SIGKILL after a grace) and exit.
"""

from __future__ import annotations

import importlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from .signals import die_with_parent, prctl

PR_SET_NAME = 15
# Imported (and warmed) once in the server, for every child; what `formation plant|agent|record|live` import.
CLI = "formation.tools.cli"
PRELOAD = (CLI, "formation.tools.cli.run", "formation.plant.runtime", "formation.agent.runtime",
           "formation.agent.program", "formation.bus.recorder", "formation.tools.foxglove.live")
START_TIMEOUT = 60.0  # s the server may take to import everything and answer
REPLY_TIMEOUT = 10.0  # s for a fork's answer
STOP_GRACE = 2.0  # s the server's leftover children get between SIGTERM and SIGKILL when the launcher goes


def cli_argv(args: list[str]) -> list[str]:
    """``formation <args>`` as a fresh interpreter runs it: what a forked child shows as its command line."""
    return [sys.executable, "-m", CLI, *args]


class ForkServerError(RuntimeError):
    """The fork server did not start, died, or could not fork a child."""


# --- the server -----------------------------------------------------------------------------------------------

def _preload() -> None:
    """Import what every child needs, and do the per-process work that does not depend on the child."""
    import gc

    for name in PRELOAD:
        importlib.import_module(name)
    from ...agent import compiled
    from ...bus import can_frames

    can_frames.database()  # the parsed DBC (a 60 ms unpickle in each child otherwise)
    compiled.load()  # the kernels' extension module (the launcher built it before the server started)
    try:
        import setproctitle
    except ImportError:
        pass
    else:  # it finds the memory of the command line on its first call, before a child changes the environment
        setproctitle.setproctitle(setproctitle.getproctitle())
    prctl(PR_SET_NAME, b"forkserver")
    gc.collect()
    gc.freeze()  # what is here now is never collected: the children's collections do not touch (copy) its pages


def _die_with(parent: int) -> None:
    """SIGTERM when ``parent`` dies; exit now if it died before this process asked (then no signal comes)."""
    die_with_parent()
    if os.getppid() != parent:
        os._exit(128 + signal.SIGTERM)


def _child(request: dict, sock: socket.socket, wake: tuple[int, int], server: int) -> None:
    """In the forked child: become ``formation <args>`` as a fresh interpreter would be, run it, never return."""
    code = 1
    try:
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        _die_with(server)
        sock.close()
        for fd in wake:
            os.close(fd)
        log = os.open(request["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.closerange(3, min(os.sysconf("SC_OPEN_MAX"), 65536))
        # As `python -u`: every write reaches the log at once.
        sys.stdout = sys.__stdout__ = open(1, "w", buffering=1, encoding="utf-8", errors="backslashreplace",
                                           closefd=False)
        sys.stderr = sys.__stderr__ = open(2, "w", buffering=1, encoding="utf-8", errors="backslashreplace",
                                           closefd=False)
        sys.stdout.reconfigure(write_through=True)
        sys.stderr.reconfigure(write_through=True)
        os.environ.clear()
        os.environ.update(request["env"])
        os.chdir(request["cwd"])
        sys.argv = ["formation", *request["args"]]
        _set_title(request["name"], cli_argv(request["args"]))
        cli = importlib.import_module(CLI)  # by name: the command line starts the launcher, which starts this

        try:
            code = cli.main(request["args"])
        except SystemExit as exit_:  # argparse's usage errors, sys.exit in a command
            code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
        cli._exit_now(code)
    except BaseException:
        import traceback

        try:
            traceback.print_exc()
            sys.stderr.flush()
        finally:
            os._exit(code or 1)
    os._exit(code)


def _set_title(name: str, argv: list[str]) -> None:
    """What ps and top show: the command line a fresh start would have had, and the child's name as its comm."""
    prctl(PR_SET_NAME, name.encode()[:15])
    try:
        import setproctitle
    except ImportError:
        return
    setproctitle.setproctitle(" ".join(argv))
    prctl(PR_SET_NAME, name.encode()[:15])  # setproctitle sets the comm as well


def _send(sock: socket.socket, msg: dict) -> None:
    sock.sendall((json.dumps(msg) + "\n").encode())


def serve(fd: int, launcher: int) -> int:
    """The server's loop: fork a child per request, report every exit, until the launcher closes the socket."""
    _die_with(launcher)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the launcher and the children, not the server
    sock = socket.socket(fileno=fd)
    wake = os.pipe()
    for end in wake:
        os.set_blocking(end, False)
    signal.set_wakeup_fd(wake[1])
    signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler, so that SIGCHLD writes to the wake-up pipe
    try:
        _preload()
    except BaseException as err:
        _send(sock, {"ready": False, "error": f"{type(err).__name__}: {err}"})
        raise
    me = os.getpid()
    _send(sock, {"ready": True, "pid": me})
    children: set[int] = set()
    buf = b""
    open_ = True

    def reap() -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                children.clear()
                return
            if pid == 0:
                return
            children.discard(pid)
            if open_:
                try:
                    _send(sock, {"exit": pid, "code": os.waitstatus_to_exitcode(status)})
                except OSError:
                    pass

    while open_:
        ready, _, _ = select.select([sock, wake[0]], [], [])
        if wake[0] in ready:
            try:
                while os.read(wake[0], 512):
                    pass
            except BlockingIOError:
                pass
        reap()
        if sock not in ready:
            continue
        data = sock.recv(65536)
        if not data:
            open_ = False
            break
        buf += data
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            request = json.loads(line)
            try:
                pid = os.fork()
            except OSError as err:
                _send(sock, {"id": request["id"], "error": f"fork: {err}"})
                continue
            if pid == 0:
                _child(request, sock, wake, me)
            children.add(pid)
            _send(sock, {"id": request["id"], "pid": pid})
    # The launcher is gone (or done): nothing it started may outlive it.
    for pid in list(children):
        _signal(pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE
    while children and time.monotonic() < deadline:
        reap()
        time.sleep(0.02)
    for pid in list(children):
        _signal(pid, signal.SIGKILL)
    while children:
        try:
            pid, _ = os.waitpid(-1, 0)
        except ChildProcessError:
            break
        children.discard(pid)
    return 0


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


# --- the launcher's side --------------------------------------------------------------------------------------

class ForkedProcess:
    """A child of the fork server, as the launcher uses a :class:`subprocess.Popen`."""

    def __init__(self, server: "ForkServer", pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None
        self._server = server
        try:
            self._pidfd: int | None = os.pidfd_open(pid)
        except (OSError, AttributeError):  # already gone (its exit is on its way), or no pidfd here
            self._pidfd = None

    def _ended(self, code: int) -> None:
        self.returncode = code
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None

    def poll(self) -> int | None:
        """Its exit code once the server has reported it (-N: killed by signal N), else None."""
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Its exit code; subprocess.TimeoutExpired after ``timeout`` s."""
        if not self._server.wait_for(self, timeout):
            raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        """Signal it, unless it has ended (never another process that got its pid since)."""
        with self._server.cond:
            if self.returncode is not None:
                return
            try:
                if self._pidfd is not None:
                    signal.pidfd_send_signal(self._pidfd, sig)
                else:
                    os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The launcher's end of a fork server: start it, fork children from it, close it."""

    def __init__(self, log: Path | None = None) -> None:
        self.log = log
        self.cond = threading.Condition()
        self._procs: dict[int, ForkedProcess] = {}
        self._exits: dict[int, int] = {}  # exits reported before their fork's answer was read
        self._replies: dict[int, dict] = {}
        self._next = 0
        self._gone = False
        ours, theirs = socket.socketpair()
        self._sock = ours
        out = open(log, "ab") if log is not None else subprocess.DEVNULL
        try:
            self.server = subprocess.Popen(
                [sys.executable, "-m", "formation.tools.launch.forkserver", str(theirs.fileno()), str(os.getpid())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        finally:
            theirs.close()
            if log is not None:
                out.close()  # type: ignore[union-attr]
        self._ready = threading.Event()
        self._ready_msg: dict = {}
        self._reader = threading.Thread(target=self._read, name="forkserver-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        buf = b""
        try:
            while True:
                data = self._sock.recv(65536)
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    self._dispatch(json.loads(line))
        except OSError:
            pass
        with self.cond:
            self._gone = True
            for proc in self._procs.values():  # the server died with them: SIGTERM from their parent's death
                if proc.returncode is None:
                    proc._ended(-signal.SIGTERM)
            self.cond.notify_all()
        self._ready.set()

    def _dispatch(self, msg: dict) -> None:
        if "ready" in msg:
            self._ready_msg = msg
            self._ready.set()
            return
        with self.cond:
            if "exit" in msg:
                proc = self._procs.get(msg["exit"])
                if proc is None:
                    self._exits[msg["exit"]] = msg["code"]
                else:
                    proc._ended(msg["code"])
            else:
                self._replies[msg["id"]] = msg
            self.cond.notify_all()

    def _started(self) -> None:
        if not self._ready.wait(START_TIMEOUT) or not self._ready_msg.get("ready"):
            why = self._ready_msg.get("error") or ("it exited" if self.server.poll() is not None else
                                                   f"no answer within {START_TIMEOUT:.0f} s")
            raise ForkServerError(f"the fork server did not start: {why}" + (f"; see {self.log}" if self.log else ""))

    def spawn(self, name: str, args: list[str], log: Path, env: dict[str, str]) -> ForkedProcess:
        """Fork ``formation <args>`` as child ``name``, its output appended to ``log``."""
        self._started()
        with self.cond:
            if self._gone:
                raise ForkServerError("the fork server has exited" + (f"; see {self.log}" if self.log else ""))
            self._next += 1
            rid = self._next
            self._sock.sendall((json.dumps({"id": rid, "name": name, "args": args, "log": str(log), "env": env,
                                            "cwd": os.getcwd()}) + "\n").encode())
            if not self.cond.wait_for(lambda: rid in self._replies or self._gone, REPLY_TIMEOUT):
                raise ForkServerError(f"the fork server did not answer within {REPLY_TIMEOUT:.0f} s")
            if self._gone and rid not in self._replies:
                raise ForkServerError("the fork server has exited" + (f"; see {self.log}" if self.log else ""))
            reply = self._replies.pop(rid)
            if "error" in reply:
                raise ForkServerError(f"{name}: {reply['error']}")
            proc = ForkedProcess(self, reply["pid"], cli_argv(args))
            self._procs[proc.pid] = proc
            if proc.pid in self._exits:
                proc._ended(self._exits.pop(proc.pid))
            return proc

    def wait_for(self, proc: ForkedProcess, timeout: float | None) -> bool:
        """Whether ``proc`` has ended within ``timeout`` s."""
        with self.cond:
            return self.cond.wait_for(lambda: proc.returncode is not None, timeout)

    def close(self, timeout: float = STOP_GRACE + 3.0) -> None:
        """End the server: it stops any child still running, then exits."""
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()
        try:
            self.server.wait(timeout)
        except subprocess.TimeoutExpired:
            self.server.kill()
            self.server.wait()
        self._reader.join(timeout=1.0)


if __name__ == "__main__":
    sys.exit(serve(int(sys.argv[1]), int(sys.argv[2])))
