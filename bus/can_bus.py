"""Open the run's CAN bus from a one-word spec, falling back to Zenoh where the kernel has no SocketCAN.

Specs:

- ``auto``: SocketCAN ``vcan0`` if this kernel has AF_CAN and the interface is up, else
  the Zenoh transport (:class:`formation.bus.zenoh_can.ZenohCanBus`) on channel ``can0``.
- ``socketcan:<iface>``: kernel SocketCAN (e.g. ``socketcan:vcan0``); fails with one
  clear error if the kernel has no AF_CAN (errno 97) or there is no such interface.
- ``zenoh:<channel>``: CAN frames over Zenoh on ``formation/<run>/can/<channel>``.
- ``virtual:<channel>``: python-can's in-process virtual bus (tests only: it does not
  cross processes). Its channel is scoped by run, so runs in one process never mix.

:func:`open_can_bus` also returns a one-line description of the transport it chose, for
the run to print.
"""

from __future__ import annotations

import errno
import re
import socket
from pathlib import Path
from typing import Literal

import can
import zenoh
from can.interfaces.socketcan import SocketcanBus
from can.interfaces.virtual import VirtualBus
from can.typechecking import CanFilters

from .can_frames import BAUDRATE
from .keys import Keys
from .session import ZenohOptions
from .zenoh_can import ZenohCanBus, check_channel

AUTO_IFACE = "vcan0"
AUTO_CHANNEL = "can0"
SPEC_FORMS = "auto, socketcan:<iface> (e.g. socketcan:vcan0), zenoh:<channel> (e.g. zenoh:can0), virtual:<channel>"
_IFACE = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")  # Linux interface names: at most 15 characters
_IFF_UP = 0x1


def socketcan_available(iface: str = AUTO_IFACE) -> str | None:
    """None if SocketCAN interface ``iface`` can be used here, else why not (one line)."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN (SocketCAN is Linux only)"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            return "this kernel has no SocketCAN (AF_CAN socket: errno 97, address family not supported)"
        return f"cannot open a CAN_RAW socket: {exc}"
    with sock:
        try:
            sock.bind((iface,))
        except OSError as exc:
            if exc.errno == errno.ENODEV:
                return (
                    f"no CAN interface {iface!r} (create it: "
                    f"ip link add dev {iface} type vcan && ip link set up {iface})"
                )
            return f"cannot bind a CAN_RAW socket to {iface!r}: {exc}"
    try:
        flags = int(Path(f"/sys/class/net/{iface}/flags").read_text(), 16)
    except (OSError, ValueError):
        return None  # no sysfs to ask: the bind worked, take it as usable
    if not flags & _IFF_UP:
        return f"CAN interface {iface!r} is down (ip link set up {iface})"
    return None


def parse_can_spec(spec: str) -> tuple[str, str]:
    """``(kind, name)`` of a spec: ``("auto", "")``, ``("socketcan", iface)``, ``("zenoh"|"virtual", channel)``."""
    if spec == "auto":
        return "auto", ""
    kind, sep, name = spec.partition(":")
    if sep and kind == "socketcan" and _IFACE.match(name):
        return kind, name
    if sep and kind in ("zenoh", "virtual"):
        try:
            return kind, check_channel(name)
        except ValueError:
            pass
    raise ValueError(
        f"CAN bus spec {spec!r}: use one of {SPEC_FORMS}; names are letters, digits, '_', '.', '-' "
        "(interfaces at most 15 characters)"
    )


def _zenoh_where(session: zenoh.Session | None, opts: ZenohOptions | None) -> str:
    """How the Zenoh bus reaches the network, for the description line."""
    if session is not None and opts is None:
        return "a shared session"
    opts = opts or ZenohOptions()
    parts = ["a shared session," if session is not None else "its own session,", opts.mode]
    if opts.connect:
        parts.append("connect " + ",".join(opts.connect))
    if opts.listen:
        parts.append("listen " + ",".join(opts.listen))
    return " ".join(parts)


def open_can_bus(
    spec: str,
    *,
    run: str,
    zenoh_options: ZenohOptions | None = None,
    session: zenoh.Session | None = None,
    receive_own_messages: bool = False,
    can_filters: CanFilters | None = None,
    receive: bool = True,
    bitrate: int = BAUDRATE,
    polled: bool | Literal["record"] = False,
) -> tuple[can.BusABC, str]:
    """Open the bus ``spec`` names for run ``run``; returns it and a line saying what was used.

    ``zenoh_options``/``session`` only matter for the Zenoh transport: with a ``session``
    the bus uses it (and leaves it open; ``zenoh_options`` then only describes it), else
    it opens its own session from ``zenoh_options`` (see :class:`ZenohCanBus`). The caller
    shuts the bus down (``with bus:`` or ``finally``), before closing a shared session.
    ``can_filters`` (python-can's form) select what the bus receives: in the kernel for
    SocketCAN, in the subscription for the Zenoh transport. ``receive=False`` opens a
    send-only bus (SocketCAN: an empty kernel filter; Zenoh: no subscription), for a node
    that never reads, so nothing is delivered to it only to pile up (the virtual bus, for
    tests in one process, still receives). ``bitrate`` is the Zenoh transport's emulated wire
    (:class:`ZenohCanBus`: what it carries, in arbitration order; the rest is dropped and
    counted); a SocketCAN interface has its own, set with ``ip link``, and the virtual bus
    none. ``polled``: the reader only polls (``recv(timeout=0)``), so the Zenoh transport wakes
    no thread per frame (:class:`ZenohCanBus`; ``"record"`` for a reader that only records);
    the other buses poll cheaply as they are. Raises ValueError for a bad spec,
    can.CanInitializationError if SocketCAN was asked for and cannot be used here.
    """
    kind, name = parse_can_spec(spec)
    keys = Keys(run)
    note = ""
    if kind == "auto":
        reason = socketcan_available(AUTO_IFACE)
        if reason is None:
            kind, name = "socketcan", AUTO_IFACE
        else:
            kind, name = "zenoh", AUTO_CHANNEL
            note = f" (auto: SocketCAN {AUTO_IFACE} unavailable: {reason})"
    if kind == "socketcan":
        reason = socketcan_available(name)
        if reason is not None:
            raise can.CanInitializationError(f"CAN bus socketcan:{name}: {reason}")
        bus: can.BusABC = SocketcanBus(channel=name, receive_own_messages=receive_own_messages,
                                       can_filters=can_filters)
        if not receive:  # no filter at all: the kernel passes this socket nothing
            bus.socket.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, b"")
        return bus, f"SocketCAN {name} (kernel CAN, shared by every process on this host)"
    if kind == "zenoh":
        bus = ZenohCanBus(
            name, run=run, session=session, zenoh_options=None if session is not None else zenoh_options,
            receive_own_messages=receive_own_messages, can_filters=can_filters, receive=receive, bitrate=bitrate,
            polled=polled,
        )
        return bus, f"Zenoh transport on {keys.can(name)} via {_zenoh_where(session, zenoh_options)}{note}"
    channel_id = keys.can(name)
    bus = VirtualBus(channel=channel_id, receive_own_messages=receive_own_messages, can_filters=can_filters)
    return bus, f"python-can virtual bus {channel_id} (this process only)"
