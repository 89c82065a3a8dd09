"""Who may talk: mutual TLS, a password per process and the plant router's access control.

Real Zenoh sessions on free loopback ports: clients without valid credentials cannot join,
an authenticated agent gets nothing through on another robot's keys (and the plant's log
says so), and a secured lockstep run still equals ``formation sim``.
"""

from __future__ import annotations

import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from formation.bus.keys import Keys
from formation.bus.recording import Recording
from formation.bus.security import RunSecurity, load_config, write_config, write_run_security
from formation.bus.session import client_options, open_session, router_options
from formation.tools.cli import main
from formation.tools.launch.launcher import free_port
from formation.tools.logs.timeseries import load_series

from conftest import SCENARIOS

RUN = "sec"
KEYS = Keys(RUN)


class Inbox:
    """Keys and payloads of the samples a subscriber received, thread-safe."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    @property
    def keys(self) -> list[str]:
        with self._lock:
            return [k for k, _ in self.samples]

    def got(self, key: str, payload: bytes | None = None) -> int:
        with self._lock:
            return sum(k == key and payload in (None, p) for k, p in self.samples)


def _wait(cond: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def _variant(sec: RunSecurity, tmp: Path, name: str, edit: Callable[[dict], None]) -> Path:
    """The launcher's client config with one thing changed."""
    conf = load_config(sec.config("launcher"))
    edit(conf)
    path = tmp / f"{name}.json5"
    write_config(path, conf, name)
    return path


@pytest.fixture(scope="module")
def plant(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[RunSecurity, str, Path]]:
    """A real ``formation plant`` process with its generated config, waiting for its agents."""
    tmp = tmp_path_factory.mktemp("secure-plant")
    port = free_port()
    sec = write_run_security(tmp / "security", RUN, 5, port=port)
    endpoint = f"tls/127.0.0.1:{port}"
    log = tmp / "plant.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "formation.tools.cli", "plant",
                                 str(SCENARIOS / "formation.toml"), "--run", RUN, "--listen", endpoint,
                                 "--zenoh-config", str(sec.config("plant")), "--can", "zenoh:can0",
                                 "--boot-timeout", "120"],
                                stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        assert _wait(lambda: "listening on" in log.read_text(), 20), log.read_text()
        yield sec, endpoint, log
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_certs_command_writes_private_files_and_the_acl(tmp_path: Path) -> None:
    out = tmp_path / "creds"
    assert main(["certs", str(out), "--run", "bench1", "--robots", "2", "--hosts", "127.0.0.1", "plant.lan"]) == 0
    assert main(["certs", str(out), "--run", "bench1"]) == 2, "never overwrites credentials without --force"
    for secret in ["ca-key.pem", "plant-key.pem", "agent-1-key.pem", "users.txt", "plant.json5", "agent-2.json5"]:
        assert stat.S_IMODE((out / secret).stat().st_mode) == 0o600, secret
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((out / "plant.pem").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(n.value) for n in names] == ["127.0.0.1", "plant.lan"]
    agent = load_config(out / "agent-2.json5")
    assert agent["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert agent["transport"]["auth"]["usrpwd"]["user"] == "agent-2"
    # Without --connect/--listen a process goes where its config says (README's commands).
    from formation.bus.session import client_options, router_options

    assert client_options(None, out / "agent-2.json5").connect == ("tls/127.0.0.1:7447",)
    assert router_options(None, out / "plant.json5").listen == ("tls/127.0.0.1:7447",)
    acl = load_config(out / "plant.json5")["access_control"]
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["agent-2-put"]["key_exprs"] == ["formation/bench1/robot/2/controls", "formation/bench1/robot/2/status",
                                                 "formation/bench1/faults/agent/2", "formation/bench1/can/*/202"]
    assert {"id": "agent-2", "cert_common_names": ["agent-2"], "usernames": ["agent-2"]} in acl["subjects"]


def test_clients_without_valid_credentials_cannot_join(plant, tmp_path: Path) -> None:
    sec, endpoint, _ = plant
    other = write_run_security(tmp_path / "other", RUN, 1)
    tls = lambda c: c["transport"]["link"]["tls"]  # noqa: E731
    refused = {
        "no client certificate": _variant(sec, tmp_path, "nocert", lambda c: [
            tls(c).pop(k) for k in ("connect_certificate", "connect_private_key")]),
        "certificate of another CA": _variant(sec, tmp_path, "otherca", lambda c: tls(c).update(
            connect_certificate=str(other.launcher.cert), connect_private_key=str(other.launcher.key))),
        "trusting another CA": _variant(sec, tmp_path, "othertrust", lambda c: tls(c).update(
            root_ca_certificate=str(other.ca))),
        "wrong password": _variant(sec, tmp_path, "password", lambda c: c["transport"]["auth"]["usrpwd"].update(
            password="guess")),
        "no password": _variant(sec, tmp_path, "nouser", lambda c: c["transport"].pop("auth")),
    }
    for why, config in refused.items():
        t = time.monotonic()
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            open_session(client_options(endpoint, config, timeout=1.0)).close()
        assert time.monotonic() - t < 5, why
    with pytest.raises(zenoh.ZError):
        open_session(client_options(endpoint.replace("tls/", "tcp/"), timeout=1.0)).close()

    def status_seen(config: Path) -> int:
        inbox = Inbox()
        with open_session(client_options(endpoint, config, timeout=5.0)) as s:
            s.declare_subscriber(KEYS.plant_status, inbox)
            _wait(lambda: inbox.got(KEYS.plant_status) > 0, 2.0)  # the plant says its status every 0.25 s
        return inbox.got(KEYS.plant_status)

    assert status_seen(sec.config("launcher")) > 0, "the launcher's own credentials work"
    # Two valid halves of different identities: TLS and password pass, but no ACL subject matches.
    mixed = _variant(sec, tmp_path, "mixed", lambda c: tls(c).update(
        connect_certificate=str(sec.agents[1].cert), connect_private_key=str(sec.agents[1].key)))
    assert status_seen(mixed) == 0


def test_agent_reaches_only_its_own_keys(tmp_path: Path) -> None:
    port = free_port()
    sec = write_run_security(tmp_path / "security", RUN, 2, port=port)
    endpoint = f"tls/127.0.0.1:{port}"
    own, other = Inbox(), Inbox()
    recorder, drivers = Inbox(), Inbox()
    with open_session(router_options(endpoint, sec.config("plant"))) as router, \
            open_session(client_options(endpoint, sec.config("recorder"), timeout=5.0)) as rec, \
            open_session(client_options(endpoint, sec.config("agent-1"), timeout=5.0)) as agent:
        rec.declare_subscriber(KEYS.everything, recorder)
        router.declare_subscriber(KEYS.can("can0") + "/*", drivers)  # the plant's motor drivers
        agent.declare_subscriber(KEYS.perception(1), own)
        agent.declare_subscriber(KEYS.perception(2), other)
        perceptions = [router.declare_publisher(KEYS.perception(i)) for i in (1, 2)]
        attempts = {key: agent.declare_publisher(key) for key in [
            KEYS.controls(1), KEYS.can("can0") + "/201",  # its own
            KEYS.controls(2), KEYS.control(1), KEYS.can("can0") + "/202", KEYS.perception(2), KEYS.truth,
            KEYS.plant_status]}  # not its own: a forged "finished" would stop every agent
        time.sleep(0.5)  # declarations reach the router

        def burst() -> None:
            for _ in range(10):
                for p in perceptions:
                    p.put(b"seen")
                for p in attempts.values():
                    p.put(b"attempt")
                time.sleep(0.01)

        burst()
        assert _wait(lambda: recorder.got(KEYS.controls(1)) == 10 and drivers.got(KEYS.can("can0") + "/201") == 10
                     and own.got(KEYS.perception(1)) == 10, 3.0), (recorder.keys[-5:], drivers.keys, own.keys[-3:])
        time.sleep(0.3)
    assert recorder.got(KEYS.can("can0") + "/201") == 10
    for key in [KEYS.controls(2), KEYS.control(1), KEYS.can("can0") + "/202", KEYS.truth, KEYS.plant_status]:
        assert recorder.got(key) == 0, f"{key} got through to the recorder"
    assert recorder.got(KEYS.perception(2)) == 10, "only the plant's own perceptions"
    assert drivers.got(KEYS.can("can0") + "/202") == 0, "robot 2's driver never saw robot 1's frame"
    # A session hears its own puts locally (its own attempts), never the plant's for robot 2.
    assert other.got(KEYS.perception(2), b"seen") == 0, "no other robot's perception"


def test_denials_are_in_the_plant_log(plant) -> None:
    sec, endpoint, log = plant
    recorder = Inbox()
    # With the recorder listening, as in a run, the agent's publishers have a subscriber to send to.
    with open_session(client_options(endpoint, sec.config("recorder"), timeout=5.0)) as rec, \
            open_session(client_options(endpoint, sec.config("agent-1"), timeout=5.0)) as agent:
        rec.declare_subscriber(KEYS.everything, recorder)
        agent.declare_subscriber(KEYS.perception(2), lambda s: None)
        pubs = [agent.declare_publisher(k) for k in (KEYS.control(2), KEYS.can("can0") + "/202")]
        time.sleep(0.5)
        for _ in range(5):
            for p in pubs:
                p.put(b"attempt")
        want = [f"to Put (ingress) on {KEYS.control(2)}", f"to Put (ingress) on {KEYS.can('can0')}/202",
                f"to Declare Subscriber (ingress) on {KEYS.perception(2)}"]
        ok = _wait(lambda: all(w in log.read_text() for w in want), 5.0)
    text = log.read_text()
    assert ok, text
    assert not any(k in (KEYS.control(2), KEYS.can("can0") + "/202") for k in recorder.keys)
    lines = [line for line in text.splitlines() if "access denied: agent-1 (" in line]
    assert len(lines) == 3, lines  # one warning per kind; repeats are counted, not repeated
    assert all(" WARNING " in line for line in lines)


def _truth(run_dir: Path) -> np.ndarray:
    s = load_series(Recording(run_dir))
    return np.stack([s.x, s.y, s.theta, s.v, s.omega, s.f1, s.f2], axis=-1)


@pytest.mark.distributed
def test_secure_lockstep_run_equals_sim(tmp_path: Path) -> None:
    scenario = str(SCENARIOS / "formation.toml")
    short = ["--set", "duration=1", "-q", "--no-plots"]
    # with the live view too: its own identity may read the truth and the statuses, and nothing is denied
    assert main(["run", scenario, "--secure", "--live", "127.0.0.1:0", "-o", str(tmp_path / "run"), *short]) == 0
    assert main(["sim", scenario, "-o", str(tmp_path / "sim"), *short]) == 0
    a, b = _truth(tmp_path / "run"), _truth(tmp_path / "sim")
    assert a.shape == b.shape and np.array_equal(a, b)
    plant_log = (tmp_path / "run" / "logs" / "plant.log").read_text()
    assert "listening on tls/127.0.0.1:" in plant_log
    assert "access denied" not in plant_log, "a legitimate run needs nothing the ACL denies"
    assert ", 0 messages denied" in plant_log
    live_log = (tmp_path / "run" / "logs" / "live.log").read_text()
    assert "none invalid" in live_log and " 0 truths drawn" not in live_log, live_log[-2000:]
    described = {k.removeprefix("process/") for k in Recording(tmp_path / "run").metadata if k.startswith("process/")}
    assert described == {"plant/plant", "recorder/recorder", *(f"agent/{i}" for i in range(1, 6))}, \
        "the recorder could still ask every process who it is"
    assert stat.S_IMODE((tmp_path / "run" / "security" / "agent-3-key.pem").stat().st_mode) == 0o600
