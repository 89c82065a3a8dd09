"""Run a command inside a user-mode Linux (UML) kernel that has virtual CAN (vcan).

The host kernel may have no SocketCAN at all (``CONFIG_CAN`` unset, as on many CI
kernels). Debian's ``user-mode-linux`` package is a Linux 6.1 kernel built as a host
program, with CAN, CAN_RAW, CAN_BCM and VCAN as modules under ``/usr/lib/uml/modules``.
``run_in_uml`` boots it with the host's ``/`` as its root file system (hostfs), so the
host's venv and source tree run unchanged inside it, and runs one command there against
real ``vcan`` interfaces.

The guest has no network device but ``lo`` and the requested ``vcan`` channels: UML is
never given an ``eth=`` (or any other network) argument, so nothing leaves the machine.

What the guest sees and changes:

- ``/`` is the host's ``/`` (read-write, with the rights of the user running UML): the
  command's writes to ``cwd`` land on the host.
- ``/proc``, ``/sys``, ``/dev`` (devtmpfs), ``/dev/shm``, ``/dev/pts`` and ``/run`` are the
  guest's own. ``TMPDIR`` and ``HOME`` point into a guest tmpfs that vanishes with the
  guest, so ``pytest``'s ``tmp_path`` works and nothing is left under the host's /tmp.
- The command gets a fixed, minimal environment (``PATH``, ``HOME``, ``TMPDIR``, ``LANG``,
  ``TERM``) updated with ``env``; nothing else of the host's environment.
- UML is single-CPU and its system calls are about 60 times slower than the host's.

UML 6.1 saves a guest process's FPU registers with a 832-byte XSAVE buffer, and a host
with AVX-512 or AMX rejects that size (``userspace - ptrace set fp regs failed, errno =
14`` and a panic at the first guest process). ``run_in_uml`` therefore preloads a small
shim (compiled here with ``cc``) into UML that keeps each buffer's full host-sized XSAVE
state beside it; on a host whose state fits in 832 bytes the shim passes every call
through unchanged.
"""

from __future__ import annotations

import os
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

MODULES_DIR = Path("/usr/lib/uml/modules")
"""Where Debian's user-mode-linux package puts the guest kernel's modules."""

GUEST_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
CAN_MODULES = ("can", "can_raw", "can_bcm", "vcan")
_SBIN_PATH = "/usr/local/sbin:/usr/sbin:/sbin:/usr/local/bin:/usr/bin:/bin"
_CHANNEL = re.compile(r"[A-Za-z0-9_.-]{1,15}")
_MEM = re.compile(r"[0-9]+[KMG]?")
_ENV_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclass(frozen=True)
class UmlResult:
    """What the command run inside UML gave: its exit code and its stdout and stderr, merged."""

    returncode: int
    output: str


class UmlError(RuntimeError):
    """UML did not run the command to its end (it failed to boot or set up, or timed out).

    ``output`` is what the command had written so far (empty if it never started);
    ``console`` is the guest's setup log followed by the kernel's console, for diagnosis.
    """

    def __init__(self, message: str, *, output: str = "", console: str = "") -> None:
        super().__init__(message)
        self.output = output
        self.console = console


class UmlTimeout(UmlError, TimeoutError):
    """UML was still running at the timeout and was killed."""


def _linux_binary() -> str | None:
    """Path of the UML kernel: Debian installs /usr/bin/linux.uml with ``linux`` as an alternative."""
    return shutil.which("linux.uml") or shutil.which("linux")


def _tool(name: str) -> str | None:
    """Absolute path of a system tool, also looking in the sbin directories."""
    return shutil.which(name, path=_SBIN_PATH)


def available() -> str | None:
    """None if ``run_in_uml`` can run here, else a one-line reason why not."""
    if sys.platform != "linux" or platform.machine() != "x86_64":
        return f"UML with vcan needs an x86_64 Linux host, not {sys.platform}/{platform.machine()}"
    if _linux_binary() is None:
        return "no UML kernel: `linux.uml` is not installed (apt-get install user-mode-linux)"
    if not any(MODULES_DIR.glob("*/kernel/drivers/net/can/vcan.ko")):
        return f"no vcan module for UML under {MODULES_DIR} (apt-get install user-mode-linux)"
    if _tool("modprobe") is None:
        return "no `modprobe` to load the UML's CAN modules (apt-get install kmod)"
    if _tool("ip") is None:
        return "no `ip` to create vcan interfaces (apt-get install iproute2)"
    if shutil.which("cc") is None:
        return "no C compiler `cc` for the UML xstate shim (apt-get install gcc)"
    return None


def run_in_uml(
    argv: Sequence[str],
    *,
    cwd: Path,
    env: Mapping[str, str] | None = None,
    timeout: float = 600,
    mem: str = "1G",
    vcan: Sequence[str] = ("vcan0",),
) -> UmlResult:
    """Boot UML, run ``argv`` in ``cwd`` there with vcan up, and return its exit code and output.

    The guest mounts its own /proc, /sys, /dev, /dev/shm, /dev/pts, /run and a tmpfs for
    ``TMPDIR`` and ``HOME``, brings up ``lo``, loads can, can_raw, can_bcm and vcan (other
    modules load on demand), creates and brings up each interface named in ``vcan``, runs
    the command with stdin from /dev/null and its environment = a minimal base updated
    with ``env``, and powers off. ``argv[0]`` is looked up in that ``PATH``: pass absolute
    paths (e.g. the venv's python) to be sure what runs. ``timeout`` (seconds) covers the
    boot as well; ``mem`` is the guest's memory (``mem=`` of UML).

    Returns when UML has exited; nothing is printed. Raises ``ValueError`` for bad
    arguments, ``UmlError`` if UML is not available, fails to boot or to set up, and
    ``UmlTimeout`` if it is still running after ``timeout`` (it is then killed). No UML
    process and no temporary file is left behind in any case.
    """
    argv = [str(a) for a in argv]
    if not argv:
        raise ValueError("run_in_uml: empty argv")
    if not _MEM.fullmatch(mem):
        raise ValueError(f"run_in_uml: mem must look like 512M or 1G, not {mem!r}")
    for ch in vcan:
        if not _CHANNEL.fullmatch(ch) or ch == "lo":
            raise ValueError(f"run_in_uml: bad vcan interface name {ch!r}")
    if len(set(vcan)) != len(vcan):
        raise ValueError(f"run_in_uml: vcan names repeat: {list(vcan)}")
    for key in env or {}:
        if not _ENV_KEY.fullmatch(key):
            raise ValueError(f"run_in_uml: bad environment variable name {key!r}")
    reason = available()
    if reason is not None:
        raise UmlError(f"UML is not available: {reason}")
    cwd = Path(cwd).resolve()
    if not cwd.is_dir():
        raise ValueError(f"run_in_uml: cwd {cwd} is not a directory")

    work = Path(tempfile.mkdtemp(prefix="formation-uml-"))
    memdir: Path | None = None
    try:
        if re.search(r"\s", str(work)):
            raise UmlError(f"temporary directory {work} has blanks: UML cannot boot from it")
        memdir = _memory_dir(work, mem)
        shim = _build_shim(work)
        init = _write_guest(work, argv, cwd, env or {}, vcan)
        cmdline = [
            str(_linux_binary()), f"mem={mem}", "rootfstype=hostfs", "rootflags=/", "rw",
            f"init={init}", "con0=fd:0,fd:1", "con=null", "quiet", f"uml_dir={work / 'uml'}",
        ]
        host_env = dict(os.environ, TMPDIR=str(memdir), LD_PRELOAD=str(shim))
        with open(work / "console.log", "wb") as console:
            proc = subprocess.Popen(
                cmdline, cwd=work, env=host_env, stdin=subprocess.DEVNULL, stdout=console,
                stderr=subprocess.STDOUT, start_new_session=True)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                raise UmlTimeout(
                    f"UML still running after {timeout:g} s: killed",
                    output=_read(work / "cmd.out"), console=_diagnostics(work)) from None
            finally:
                _kill_all(proc, work)
        rc_text = _read(work / "cmd.rc").strip()
        if not rc_text:
            log = _diagnostics(work)
            lines = (_read(work / "setup.log") or _read(work / "console.log")).splitlines()
            last = next((ln for ln in reversed(lines) if ln.strip()), "no output")
            raise UmlError(
                f"UML exited ({proc.returncode}) before the command finished: {last}",
                output=_read(work / "cmd.out"), console=log)
        return UmlResult(returncode=int(rc_text), output=_read(work / "cmd.out"))
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if memdir is not None and memdir.parent != work:
            shutil.rmtree(memdir, ignore_errors=True)


def _memory_dir(work: Path, mem: str) -> Path:
    """A fresh TMPDIR for UML's memory file: on /dev/shm (tmpfs, as UML wants) if it has room."""
    size = int(mem.rstrip("KMG")) * 1024 ** ("KMG".find(mem[-1]) + 1 if mem[-1] in "KMG" else 0)
    shm = Path("/dev/shm")
    try:
        st = os.statvfs(shm)
        roomy = os.access(shm, os.W_OK | os.X_OK) and st.f_bavail * st.f_frsize >= size
    except OSError:
        roomy = False
    if roomy:
        return Path(tempfile.mkdtemp(prefix="formation-uml-mem-", dir=shm))
    path = work / "mem"
    path.mkdir()
    return path


def _write_guest(work: Path, argv: list[str], cwd: Path, env: Mapping[str, str],
                 vcan: Sequence[str]) -> Path:
    """Write the guest's init script and its helpers into ``work``; return the init path."""
    modroot = work / "modroot"
    (modroot / "lib").mkdir(parents=True)
    (modroot / "lib" / "modules").symlink_to(MODULES_DIR)
    (work / "tmp").mkdir()
    (work / "uml").mkdir()
    modprobe = f"{_tool('modprobe')} -d {shlex.quote(str(modroot))}"
    # The kernel's on-demand module loading calls this instead of a plain modprobe.
    helper = work / "modprobe"
    helper.write_text(f'#!/bin/sh\nexec {modprobe} "$@"\n')
    helper.chmod(0o755)

    guest_tmp = work / "tmp"
    base = {"PATH": GUEST_PATH, "HOME": str(guest_tmp / "home"), "TMPDIR": str(guest_tmp),
            "LANG": "C.UTF-8", "TERM": "dumb"}
    assignments = " ".join(shlex.quote(f"{k}={v}") for k, v in {**base, **env}.items())
    command = " ".join(shlex.quote(a) for a in argv)
    q = shlex.quote
    ip = q(str(_tool("ip")))
    links = "\n".join(
        f"{ip} link add dev {ch} type vcan && {ip} link set up {ch} || fail 'vcan {ch}'"
        for ch in vcan)
    script = f"""#!/bin/sh
# PID 1 of a UML guest written by formation.tools.launch.uml; the root file system is the host's /.
W={q(str(work))}
export PATH={GUEST_PATH}
exec >"$W/setup.log" 2>&1 </dev/null
off() {{
    sync
    {q(sys.executable)} -I -S -c 'import ctypes; ctypes.CDLL(None).reboot(0x4321fedc)'
    echo o >/proc/sysrq-trigger
    sleep 60
}}
fail() {{ echo "guest setup failed: $*"; off; }}
mount -t proc proc /proc || fail 'mount /proc'
mount -t sysfs sysfs /sys || fail 'mount /sys'
grep -q ' /dev ' /proc/mounts || mount -t devtmpfs devtmpfs /dev || fail 'mount /dev'
mkdir -p /dev/shm /dev/pts
mount -t tmpfs -o mode=1777 shm /dev/shm || fail 'mount /dev/shm'
mount -t devpts devpts /dev/pts || fail 'mount /dev/pts'
mount -t tmpfs -o mode=755 run /run || fail 'mount /run'
mount -t tmpfs -o mode=1777 tmp "$W/tmp" || fail 'mount TMPDIR'
mkdir -p "$W/tmp/home"
echo "$W/modprobe" >/proc/sys/kernel/modprobe
{ip} link set lo up || fail 'lo up'
{modprobe} -a {' '.join(CAN_MODULES)} || fail 'modprobe CAN modules'
{links}
cd {q(str(cwd))} || fail {q(f'cd {cwd}')}
env -i {assignments} {command} >"$W/cmd.out" 2>&1 </dev/null
echo $? >"$W/cmd.rc.part" && mv "$W/cmd.rc.part" "$W/cmd.rc"
off
"""
    init = work / "init"
    init.write_text(script)
    init.chmod(0o755)
    return init


def _build_shim(work: Path) -> Path:
    """Compile the xstate shim (see the module docstring) into ``work``; return the .so path."""
    src, lib = work / "xstate_shim.c", work / "xstate_shim.so"
    src.write_text(_SHIM_C)
    done = subprocess.run(["cc", "-shared", "-fPIC", "-O2", "-o", str(lib), str(src)],
                          capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        raise UmlError(f"could not compile the UML xstate shim: {done.stderr.strip()}")
    return lib


def _kill_all(proc: subprocess.Popen[bytes], work: Path) -> None:
    """Kill UML and every process it started; return when none of them is left.

    UML's helper and guest processes are forks of it, in its process group (it was started
    in a new session) and with its command line, which names ``work``.
    """
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()
    deadline = time.monotonic() + 10
    while (left := _leftovers(proc.pid, str(work).encode())) and time.monotonic() < deadline:
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        time.sleep(0.02)


def _leftovers(pgid: int, marker: bytes) -> list[int]:
    """Live (not zombie) processes in group ``pgid`` or whose command line contains ``marker``."""
    pids = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            if fields[0] == b"Z":
                continue
            if int(fields[2]) == pgid:
                pids.append(int(entry.name))
                continue
            with open(f"/proc/{entry.name}/cmdline", "rb") as f:
                if marker in f.read():
                    pids.append(int(entry.name))
        except (OSError, IndexError, ValueError):
            continue
    return pids


def _read(path: Path) -> str:
    """A file's text, or '' if it does not exist."""
    try:
        return path.read_text(errors="replace")
    except FileNotFoundError:
        return ""


def _diagnostics(work: Path) -> str:
    """The guest's setup log and the kernel console, for an error message."""
    return (f"--- guest setup log ---\n{_read(work / 'setup.log')}"
            f"--- UML console ---\n{_read(work / 'console.log')}")


# LD_PRELOAD shim for UML 6.1 on hosts whose XSAVE state is larger than UML's 832-byte
# buffer (AVX-512, AMX): the host only accepts PTRACE_SETREGSET(NT_X86_XSTATE) with its full
# size, and without xstate UML would lose the upper vector registers at every guest page
# fault (the host resets them for UML's SIGSEGV stub handler). The shim keeps the full state
# of each UML buffer (keyed by its address: one per guest thread) and lets UML see and
# change the first 832 bytes; other ptrace requests go to libc untouched.
_SHIM_C = r"""
#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <stdarg.h>
#include <stdint.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/ptrace.h>
#include <sys/syscall.h>
#include <sys/uio.h>
#include <unistd.h>

#define SLOTS 16384
#define BIG (64 * 1024)

static size_t full;                     /* the host's xstate size, 0 until known */
static void *keys[SLOTS];
static unsigned char *blobs[SLOTS];
static unsigned char *arena;
static size_t arena_left;
static unsigned char scratch[BIG] __attribute__((aligned(64)));

static long raw(long req, long pid, long addr, void *data)
{
	return syscall(SYS_ptrace, req, pid, addr, data);
}

static unsigned char *shadow(void *key, int *fresh)
{
	size_t h = (size_t)(((uintptr_t)key >> 4) * 0x9E3779B97F4A7C15ull >> 50);
	for (size_t i = 0; i < SLOTS; i++) {
		size_t s = (h + i) & (SLOTS - 1);
		if (keys[s] == key) {
			*fresh = 0;
			return blobs[s];
		}
		if (!keys[s]) {
			size_t need = (full + 63) & ~(size_t)63;
			if (arena_left < need) {
				size_t chunk = need * 64;
				void *p = mmap(NULL, chunk, PROT_READ | PROT_WRITE,
					       MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
				if (p == MAP_FAILED)
					return NULL;
				arena = p;
				arena_left = chunk;
			}
			keys[s] = key;
			blobs[s] = arena;
			arena += need;
			arena_left -= need;
			*fresh = 1;
			return blobs[s];
		}
	}
	return NULL;
}

static long xstate(int set, pid_t pid, struct iovec *iov)
{
	if (!full) {
		struct iovec big = { scratch, BIG };
		if (raw(PTRACE_GETREGSET, pid, NT_X86_XSTATE, &big))
			return -1;
		full = big.iov_len;
	}
	if (iov->iov_len >= full)
		return raw(set ? PTRACE_SETREGSET : PTRACE_GETREGSET, pid, NT_X86_XSTATE, iov);
	int fresh = 1;
	unsigned char *b = shadow(iov->iov_base, &fresh);
	if (!b)
		b = scratch;
	struct iovec f = { b, full };
	if ((!set || fresh) && raw(PTRACE_GETREGSET, pid, NT_X86_XSTATE, &f))
		return -1;
	if (!set) {
		memcpy(iov->iov_base, b, iov->iov_len);
		return 0;
	}
	memcpy(b, iov->iov_base, iov->iov_len);
	f.iov_len = full;
	return raw(PTRACE_SETREGSET, pid, NT_X86_XSTATE, &f);
}

long ptrace(enum __ptrace_request req, ...)
{
	static long (*real)(enum __ptrace_request, ...);
	va_list ap;
	va_start(ap, req);
	pid_t pid = va_arg(ap, pid_t);
	void *addr = va_arg(ap, void *);
	void *data = va_arg(ap, void *);
	va_end(ap);
	if ((req == PTRACE_GETREGSET || req == PTRACE_SETREGSET) &&
	    (uintptr_t)addr == NT_X86_XSTATE)
		return xstate(req == PTRACE_SETREGSET, pid, data);
	if (!real)
		real = (long (*)(enum __ptrace_request, ...))dlsym(RTLD_NEXT, "ptrace");
	return real(req, pid, addr, data);
}
"""
