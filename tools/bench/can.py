"""Bench item ``can``: frames/s through the CAN transports, the codec, and the bus load."""

from __future__ import annotations

import secrets
import subprocess
import sys
import threading
import time
from pathlib import Path

from .common import BenchBase, CHANNEL, DT, Figure, _json_line, _python


def can_rate(kind: str, frames: int) -> dict:
    """Frames/s from one bus to another of the same kind in this process (zenoh, virtual, socketcan:IFACE)."""
    import can

    from ...bus.session import client_options, open_session, router_options
    from ...bus.zenoh_can import ZenohCanBus
    from ..launch.launcher import free_port

    sessions = []
    if kind == "zenoh":
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        run = f"bench-{secrets.token_hex(3)}"
        router = open_session(router_options(endpoint))
        a_s, b_s = (open_session(client_options(endpoint, timeout=10.0)) for _ in range(2))
        sessions = [a_s, b_s, router]
        tx = ZenohCanBus(CHANNEL, run=run, session=a_s, can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF,
                                                                       "extended": False}])
        rx = ZenohCanBus(CHANNEL, run=run, session=b_s, rx_queue_size=frames + 10)
    elif kind == "virtual":
        channel = f"bench-{secrets.token_hex(3)}"
        tx = can.Bus(interface="virtual", channel=channel)
        rx = can.Bus(interface="virtual", channel=channel)
    elif kind.startswith("socketcan:"):
        iface = kind.partition(":")[2]
        tx = can.Bus(interface="socketcan", channel=iface)
        rx = can.Bus(interface="socketcan", channel=iface)
    else:
        raise ValueError(f"unknown CAN kind {kind!r}")
    received = 0
    last = [0.0]
    done = threading.Event()

    def reader() -> None:
        nonlocal received
        while received < frames and not done.is_set():
            msg = rx.recv(timeout=0.5)
            if msg is None:
                continue
            if msg.arbitration_id == 0x201:
                received += 1
                last[0] = time.perf_counter()

    try:
        # A first frame proves the path (a Zenoh subscription must have reached the sender).
        probe = can.Message(arbitration_id=0x202, is_extended_id=False, data=b"\0" * 8)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            tx.send(probe)
            if rx.recv(timeout=0.2) is not None:
                break
        while rx.recv(timeout=0.05) is not None:
            pass
        thread = threading.Thread(target=reader, daemon=True)
        thread.start()
        msg = can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(range(8)))
        t0 = time.perf_counter()
        for _ in range(frames):
            tx.send(msg)
        sent = time.perf_counter()
        thread.join(timeout=60)
        done.set()
        wall = (last[0] or time.perf_counter()) - t0
    finally:
        tx.shutdown()
        rx.shutdown()
        for s in sessions:
            s.close()
    return {"kind": kind, "frames": frames, "received": received, "wall_s": wall,
            "send_s": sent - t0, "frames_per_s": received / wall if wall > 0 else None,
            "dropped": getattr(rx, "dropped", 0)}


def codec_rate(frames: int) -> dict:
    """Encode + decode of WheelCommand and DriverStatus signal values per second: the DBC-derived codec and cantools."""
    from ...bus.can_frames import COMMAND_BASE, STATUS_BASE, codec, database

    db = database()
    cases = []
    for kind, fid in (("command", COMMAND_BASE + 1), ("status", STATUS_BASE + 1)):
        message = db.get_message_by_frame_id(fid)
        values = {s.name: (0.0 if s.scale != 1 else 0) for s in message.signals}
        values.update({"F1": 1.234, "F2": -0.5} if kind == "command" else {"F1Applied": 1.234, "F2Applied": -0.5})
        cases.append((codec(kind), message, values))
    out = {}
    for name in ("codec", "cantools"):
        t0 = time.perf_counter()
        for _ in range(frames // 2):
            for c, message, values in cases:
                if name == "codec":
                    c.decode(c.encode(values))
                else:
                    message.decode(message.encode(values, padding=False, strict=False), decode_choices=False)
        wall = time.perf_counter() - t0
        out[name] = (frames // 2) * 2 / wall
    return out


class CanBench(BenchBase):
    """The suite with item can."""

    def item_can(self) -> None:
        from ...bus.can_frames import bus_load

        frames = self._steps(50_000, 10_000)
        rates = {}
        for kind in ("virtual", "zenoh"):
            self.progress("can", f"{frames} frames through {kind}")
            proc = subprocess.run(_python("_can", kind, str(frames)), capture_output=True, text=True, timeout=600)
            if proc.returncode != 0:
                raise RuntimeError(f"can {kind}: {proc.stderr[-800:]}")
            rates[kind] = _json_line(proc.stdout)
        virtual = rates["virtual"]["frames_per_s"]
        self.figures.append(Figure(
            "can", "Zenoh CAN transport frames/s (one process, through a router)", rates["zenoh"]["frames_per_s"],
            "frames/s", "python-can virtual bus, same process", virtual,
            detail={"received": rates["zenoh"]["received"], "dropped": rates["zenoh"]["dropped"],
                    **{f"bus_load_{b // 1000}k": bus_load(rates["zenoh"]["frames_per_s"], b)
                       for b in (500_000, 1_000_000)}}))
        self.progress("can", f"{frames} frames encoded and decoded through the DBC codec and through cantools")
        proc = subprocess.run(_python("_codec", str(frames)), capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"codec: {proc.stderr[-800:]}")
        codecs = _json_line(proc.stdout)
        self.figures.append(Figure(
            "can", "CAN codec, encode + decode frames/s (WheelCommand and DriverStatus)", codecs["codec"], "frames/s",
            "cantools encode + decode of the same signals, same process", codecs["cantools"]))
        want_vcan = self.opts.vcan if self.opts.vcan is not None else not self.opts.quick
        if want_vcan:
            from ..launch import uml

            reason = uml.available()
            if reason is not None:
                self.extra.setdefault("can", {})["vcan"] = f"skipped: {reason}"
            else:
                self.progress("can", f"{frames} frames through vcan0 in user-mode Linux (boots a kernel)")
                argv = [sys.executable, "-m", "formation.tools.bench", "_can-pair", "socketcan:vcan0", str(frames)]
                res = uml.run_in_uml(argv, cwd=Path.cwd(), timeout=900)
                if res.returncode != 0:
                    raise RuntimeError(f"vcan in UML: {res.output[-800:]}")
                pair = _json_line(res.output)
                self.figures.append(Figure(
                    "can", "vcan frames/s (SocketCAN inside user-mode Linux)", pair["socketcan:vcan0"]["frames_per_s"],
                    "frames/s", "python-can virtual bus, same UML guest", pair["virtual"]["frames_per_s"],
                    detail={"received": pair["socketcan:vcan0"]["received"],
                            **{f"bus_load_{b // 1000}k": bus_load(pair["socketcan:vcan0"]["frames_per_s"], b)
                               for b in (500_000, 1_000_000)}}))
        else:
            self.extra.setdefault("can", {})["vcan"] = "skipped (--quick or --no-vcan)"
        for n in self.agents:
            rate = n * 2 / DT  # a WheelCommand and a DriverStatus per robot and step
            for bitrate in (500_000, 1_000_000):
                lo, hi = bus_load(rate, bitrate)
                self.figures.append(Figure(
                    "can", f"bus load, {n} robots at 200 Hz, {bitrate // 1000} kbit/s", 100 * hi, "%",
                    "bus capacity", 100.0, ratio_is="share of the bus (worst-case stuffing)",
                    goal="fits one bus (< 100 %)", met=hi < 1.0,
                    detail={"frames_per_s": rate, "load_unstuffed_pct": 100 * lo}))
