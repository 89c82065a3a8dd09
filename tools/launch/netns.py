"""Several "hosts" on one machine: Linux network namespaces on a private subnet, for tests and rehearsals.

:class:`Hosts` creates one network namespace per host name and one more as the switch
(a bridge ``br0``); each host gets a veth pair, ``eth0`` inside the host and a port on the
bridge, an address of the subnet (the first name gets ``.1``, the next ``.2``, ...) and
``lo`` up. Nothing is created in or changed on the default namespace: the veth pairs are
made inside the switch namespace with their host end placed directly into its namespace,
and there is no route out, so traffic stays inside. A host reaches the others only through
their subnet addresses, as separate machines on one switch would.

Names are unique per use (``fmh-<pid>-<random>-<host>``), so parallel runs, and runs
killed before they could clean up, never collide. On leaving the ``with`` block, also on an
exception or SIGTERM (turned into SystemExit while the block runs in the main thread, if
nothing else handles SIGTERM), every process started through :meth:`Hosts.popen` is
stopped (SIGTERM, then SIGKILL) and every namespace is deleted, which destroys its veth
end and with it the pair. Those processes also get SIGTERM from the kernel if their owner
dies (PR_SET_PDEATHSIG); a SIGKILLed owner still leaves its namespaces, and
:func:`remove_stale` deletes those whose owner is gone and that hold no process.
:meth:`Hosts.link_down` and :meth:`Hosts.link_up` cut and restore one host's cable.
``python -m formation.tools.launch.netns NAME...`` keeps a set of hosts for use by hand.

Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and ``ip`` from iproute2.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import re
import secrets
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from .signals import die_with_parent, stop_on_signals

PREFIX = "fmh"
NETNS_DIR = Path("/run/netns")
HOST_IFACE = "eth0"
BRIDGE = "br0"
_NAME = re.compile(r"^[A-Za-z0-9_]{1,20}$")
_OWNED = re.compile(rf"^{PREFIX}-(\d+)-([0-9a-f]+)-")


class NetnsError(RuntimeError):
    """A namespace operation failed; the message has the command and ip's error."""


def _ip(*args: str) -> str:
    """Run ``ip ARGS``; its stdout, or NetnsError with its stderr."""
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {r.stderr.strip() or f'exit {r.returncode}'}")
    return r.stdout


def unavailable() -> str | None:
    """None if this process may create network namespaces and veth pairs, else why not (one line)."""
    if os.geteuid() != 0:
        return "needs root: ip netns add and veth pairs need CAP_SYS_ADMIN and CAP_NET_ADMIN"
    try:
        subprocess.run(["ip", "-V"], capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "no ip command (apt-get install iproute2)"
    probe = f"{PREFIX}-{os.getpid()}-{secrets.token_hex(3)}-probe"
    try:
        _ip("netns", "add", probe)
    except NetnsError as err:
        return f"ip netns add is not permitted here: {err}"
    try:
        _ip("-n", probe, "link", "add", "va", "type", "veth", "peer", "name", "vb")
    except NetnsError as err:
        return f"cannot create a veth pair in a namespace: {err}"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def namespaces() -> list[str]:
    """Names of the network namespaces ``ip netns`` knows."""
    return sorted(p.name for p in NETNS_DIR.iterdir()) if NETNS_DIR.is_dir() else []


def netns_pids(netns: str) -> list[int]:
    """Processes running in namespace ``netns`` (empty if it is gone)."""
    r = subprocess.run(["ip", "netns", "pids", netns], capture_output=True, text=True)
    return [int(p) for p in r.stdout.split()] if r.returncode == 0 else []


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Delete namespaces of :class:`Hosts` whose owner process is gone and that hold no process; their names."""
    removed = []
    for name in namespaces():
        m = _OWNED.match(name)
        if m and not _alive(int(m.group(1))) and not netns_pids(name):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
            removed.append(name)
    return removed


@dataclass(frozen=True)
class Host:
    """One host: its namespace, its address on the subnet and its bridge port (in the switch namespace)."""

    name: str
    netns: str
    address: str
    prefixlen: int
    port: str
    iface: str = HOST_IFACE

    def endpoint(self, port: int, proto: str = "tcp") -> str:
        """A Zenoh endpoint on this host's address, e.g. ``tcp/10.231.0.1:7447``."""
        return f"{proto}/{self.address}:{port}"


class Hosts:
    """Hosts ``names`` as network namespaces on ``subnet`` behind one bridge; a context manager that cleans up."""

    def __init__(self, names: Sequence[str], subnet: str = "10.231.0.0/24") -> None:
        net = ipaddress.ip_network(subnet)
        if net.version != 4:
            raise ValueError(f"subnet {subnet}: IPv4 only")
        if len(set(names)) != len(names) or not names:
            raise ValueError(f"host names must be distinct and at least one: {list(names)}")
        for n in names:
            if not _NAME.match(n):
                raise ValueError(f"host name {n!r}: letters, digits and _ only, up to 20 characters")
        if len(names) > net.num_addresses - 2:
            raise ValueError(f"subnet {subnet} has room for {net.num_addresses - 2} hosts, not {len(names)}")
        self.tag = f"{PREFIX}-{os.getpid()}-{secrets.token_hex(3)}"
        self.subnet = net
        self.switch = f"{self.tag}-switch"
        addrs = net.hosts()
        self.hosts: dict[str, Host] = {
            n: Host(n, f"{self.tag}-{n}", str(next(addrs)), net.prefixlen, f"p{i}") for i, n in enumerate(names)
        }
        self.created: list[str] = []
        self.procs: list[subprocess.Popen] = []
        self._previous_sigterm: Any = None
        self._closing = False

    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    # -- set-up and tear-down -----------------------------------------------------------

    def _add_netns(self, netns: str) -> None:
        _ip("netns", "add", netns)
        self.created.append(netns)
        _ip("-n", netns, "link", "set", "lo", "up")
        # No IPv6: no router solicitations or MLD reports, only the traffic a test makes.
        subprocess.run(["ip", "netns", "exec", netns, "sysctl", "-qw", "net.ipv6.conf.all.disable_ipv6=1",
                        "net.ipv6.conf.default.disable_ipv6=1"], capture_output=True)

    def create(self) -> None:
        """Create the switch, then each host with its veth, address and links up (undone by :meth:`close`)."""
        self._add_netns(self.switch)
        _ip("-n", self.switch, "link", "add", BRIDGE, "type", "bridge", "stp_state", "0")
        _ip("-n", self.switch, "link", "set", BRIDGE, "up")
        for h in self.hosts.values():
            self._add_netns(h.netns)
            _ip("-n", self.switch, "link", "add", h.port, "type", "veth", "peer", "name", h.iface, "netns", h.netns)
            _ip("-n", self.switch, "link", "set", h.port, "master", BRIDGE, "up")
            _ip("-n", h.netns, "addr", "add", f"{h.address}/{h.prefixlen}", "dev", h.iface)
            _ip("-n", h.netns, "link", "set", h.iface, "up")

    def stop_processes(self, grace: float = 3.0) -> None:
        """SIGTERM every process started here that still runs, SIGKILL what is left after ``grace`` s."""
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in self.procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def close(self) -> None:
        """Stop this set's processes and delete every namespace it created (idempotent)."""
        self.stop_processes()
        for netns in reversed(self.created):
            for pid in netns_pids(netns):  # started there by other means: nothing may keep it alive
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "del", netns], capture_output=True)
        self.created.clear()

    def _on_sigterm(self, signum: int, frame: FrameType | None) -> None:
        if not self._closing:  # a second SIGTERM must not cut the clean-up short
            raise SystemExit(128 + signum)

    def __enter__(self) -> "Hosts":
        if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            self._previous_sigterm = signal.signal(signal.SIGTERM, self._on_sigterm)
        try:
            self.create()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._closing = True
        try:
            self.close()
        finally:
            self._closing = False
            if self._previous_sigterm is not None:
                signal.signal(signal.SIGTERM, self._previous_sigterm)
                self._previous_sigterm = None

    # -- use ----------------------------------------------------------------------------

    def exec_argv(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` prefixed to run on ``host`` (``ip netns exec NS ...``, which execs: the pid is the command's)."""
        return ["ip", "netns", "exec", self.hosts[host].netns, *argv]

    def popen(self, host: str, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen:
        """Start ``argv`` on ``host``; it gets SIGTERM if this process dies and is stopped on :meth:`close`."""
        kwargs.setdefault("preexec_fn", die_with_parent)  # so no namespace is kept alive
        proc = subprocess.Popen(self.exec_argv(host, argv), **kwargs)
        self.procs.append(proc)
        return proc

    def run(self, host: str, argv: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess:
        """Run ``argv`` on ``host`` to completion (subprocess.run)."""
        return subprocess.run(self.exec_argv(host, argv), **kwargs)

    def link_down(self, host: str) -> None:
        """Cut ``host``'s cable: its ``eth0`` down (the kernel also drops its subnet route until link_up)."""
        h = self.hosts[host]
        _ip("-n", h.netns, "link", "set", "dev", h.iface, "down")

    def link_up(self, host: str) -> None:
        """Plug ``host``'s cable back in: ``eth0`` up (the kernel restores its subnet route)."""
        h = self.hosts[host]
        _ip("-n", h.netns, "link", "set", "dev", h.iface, "up")

    def tcp_connections(self, host: str) -> list[tuple[str, str]]:
        """Established TCP connections on ``host`` as (local, peer) address:port pairs (``ss -tn``)."""
        out = self.run(host, ["ss", "-Htn", "state", "established"], capture_output=True, text=True).stdout
        rows = []
        for line in out.splitlines():
            parts = line.split()
            if len(parts) >= 4:
                rows.append((parts[-2], parts[-1]))
        return rows


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m formation.tools.launch.netns NAME...``: create the hosts, print them, keep them until Ctrl-C
    or SIGTERM."""
    parser = argparse.ArgumentParser(prog="python -m formation.tools.launch.netns", description=main.__doc__)
    parser.add_argument("names", nargs="+", help="host names, e.g. plant recorder agent1 agent2")
    parser.add_argument("--subnet", default="10.231.0.0/24", help="private IPv4 subnet (default 10.231.0.0/24)")
    args = parser.parse_args(argv)
    why = unavailable()
    if why:
        print(f"error: {why}")
        return 2
    stop = threading.Event()
    stop_on_signals(stop)
    with Hosts(args.names, args.subnet) as hosts:
        for h in hosts.hosts.values():
            print(f"{h.name}\t{h.address}\t{h.netns}", flush=True)
        print(f"run with: ip netns exec NETNS COMMAND; cut a link: ip -n NETNS link set dev {HOST_IFACE} down; "
              "Ctrl-C deletes them all", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
