"""Who may talk in a run: a CA, TLS certificates, passwords and the plant router's access control.

:func:`write_run_security` writes, for one run, everything the processes need to join the
run's Zenoh network over mutual TLS with a user/password each, and the access-control
list (ACL) the plant's router enforces on every message that crosses it:

- ``ca.pem`` (and ``ca-key.pem``, kept to sign more certificates): the run's own CA;
- ``<name>.pem`` / ``<name>-key.pem`` for ``plant`` (server certificate with the given
  hosts as subject alternative names), ``recorder``, ``launcher``, ``live`` and ``agent-<n>``
  (client certificates, common name = the name);
- ``users.txt``: the router's ``user:password`` dictionary, one generated password each;
- ``<name>.json5``: each process's Zenoh config (for ``--zenoh-config``).

A subject of the ACL is a certificate common name *and* a username, so a process needs
both its key and its password. Agent n may publish only its own robot's keys and read
only its own perception, the plant's status and its driver's status frame; the recorder
reads everything and publishes only its liveliness token and description; the launcher
reads the plant's status and publishes the process faults it does; the live view (formation
live) reads the truth and the statuses and publishes nothing. Anything else is dropped by
the router (default deny). Private
keys, passwords and the configs holding them are written with mode 0600.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import logging
import os
import re
import secrets
import threading
from dataclasses import dataclass
from pathlib import Path

from .can_frames import COMMAND_BASE, STATUS_BASE
from .keys import Keys

log = logging.getLogger("formation.security")

DEFAULT_HOSTS = ("127.0.0.1", "localhost")
ACL_LOG_TARGET = "zenoh::net::routing::interceptor::access_control"
# The router logs every ACL decision, denials included, only at TRACE level on this target.
PLANT_LOG_FILTER = f"warn,{ACL_LOG_TARGET}=trace"


@dataclass(frozen=True)
class Identity:
    """One process's credentials: its name (certificate common name and user), files and password."""

    name: str
    cert: Path
    key: Path
    password: str
    config: Path


@dataclass(frozen=True)
class RunSecurity:
    """What :func:`write_run_security` wrote for a run."""

    run: str
    outdir: Path
    ca: Path
    users: Path
    plant: Identity
    recorder: Identity
    launcher: Identity
    agents: dict[int, Identity]
    live: Identity

    def config(self, name: str) -> Path:
        """The Zenoh config file of ``plant``, ``recorder``, ``launcher``, ``live`` or ``agent-<n>``."""
        return self.outdir / f"{name}.json5"


def _write_private(path: Path, data: bytes) -> None:
    """Write a secret: created with mode 0600, never readable by others, even for a moment."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


class _CA:
    """A run's certificate authority (ECDSA P-256)."""

    def __init__(self, run: str, days: int) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self.days = days
        self.key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "formation"),
                          x509.NameAttribute(NameOID.COMMON_NAME, f"formation run {run} CA")])
        now = dt.datetime.now(dt.timezone.utc)
        self.cert = (
            x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(self.key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(self.key.public_key()), critical=False)
            .sign(self.key, hashes.SHA256())
        )

    def issue(self, common_name: str, *, server_hosts: tuple[str, ...] = ()) -> tuple[bytes, bytes]:
        """PEM certificate and PKCS#8 key for ``common_name``: a server one if ``server_hosts``, else a client one."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        now = dt.datetime.now(dt.timezone.utc)
        usage = ExtendedKeyUsageOID.SERVER_AUTH if server_hosts else ExtendedKeyUsageOID.CLIENT_AUTH
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "formation"),
                                     x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(self.cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(now + dt.timedelta(days=self.days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False)
        )
        if server_hosts:
            builder = builder.add_extension(x509.SubjectAlternativeName([_san(h) for h in server_hosts]),
                                            critical=False)
        cert = builder.sign(self.key, hashes.SHA256())
        key_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
        return cert.public_bytes(serialization.Encoding.PEM), key_pem

    def pem(self) -> tuple[bytes, bytes]:
        """The CA's PEM certificate and key."""
        from cryptography.hazmat.primitives import serialization

        return (self.cert.public_bytes(serialization.Encoding.PEM),
                self.key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def acl_rules(keys: Keys, name: str, robot: int | None = None) -> list[dict]:
    """The allow rules of one client identity (``agent-<n>``, ``recorder``, ``launcher``, ``live``) over a run's keys.

    Ingress is what the router accepts from that client, egress what it forwards to it.
    A client's publisher only sends while it knows of a matching subscriber, so the router
    must forward subscriber declarations to the agents (they learn key expressions, no data).
    """
    r = f"{name}-"
    if robot is not None:
        own = [keys.controls(robot), keys.agent_status(robot), keys.faults(f"agent/{robot}"),
               f"{keys.can('*')}/{COMMAND_BASE + robot:03x}"]
        hears = [keys.perception(robot), keys.plant_status, f"{keys.can('*')}/{STATUS_BASE + robot:03x}"]
        info = keys.info("agent", robot)
        return [
            _rule(r + "put", "ingress", ["put"], own),
            _rule(r + "sub", "ingress", ["declare_subscriber"], hears),
            _rule(r + "alive", "ingress", ["liveliness_token"], [keys.alive("agent", robot)]),
            # The plant's token: its going means safe stop at once (plant killed or hung).
            _rule(r + "watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [keys.alive("plant", "plant")]),
            _rule(r + "plant-alive", "egress", ["liveliness_token"], [keys.alive("plant", "plant")]),
            _rule(r + "info", "ingress", ["declare_queryable", "reply"], [info]),
            _rule(r + "ask", "ingress", ["query"], [keys.scenario]),
            _rule(r + "hear", "egress", ["put"], hears),
            # The recorder's subscriptions (robot/**, plant/**, faults/**) reach the agent too.
            _rule(r + "matching", "egress", ["declare_subscriber"], [keys.everything]),
            _rule(r + "asked", "egress", ["query"], [info]),
            _rule(r + "answers", "egress", ["reply", "declare_queryable"], [keys.scenario]),
        ]
    if name == "recorder":
        info = keys.info("recorder", "recorder")
        return [
            _rule(r + "sub", "ingress", ["declare_subscriber"], [keys.everything]),
            _rule(r + "watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [keys.alive_all]),
            _rule(r + "alive", "ingress", ["liveliness_token"], [keys.alive("recorder", "recorder")]),
            _rule(r + "info", "ingress", ["declare_queryable", "reply"], [info]),
            _rule(r + "ask", "ingress", ["query"], [keys.scenario, keys.info("*", "*")]),
            _rule(r + "hear", "egress", ["put"], [keys.everything]),
            _rule(r + "alive-all", "egress", ["liveliness_token"], [keys.alive_all]),
            _rule(r + "asked", "egress", ["query"], [info]),
            _rule(r + "answers", "egress", ["reply", "declare_queryable"], [keys.scenario, keys.info("*", "*")]),
        ]
    if name == "live":  # formation live: reads the truth and the statuses, asks for the scenario, says nothing
        seen = [keys.live_truth, keys.plant_status, keys.agent_status("*")]
        return [
            _rule(r + "sub", "ingress", ["declare_subscriber"], seen),
            _rule(r + "hear", "egress", ["put"], seen),
            _rule(r + "ask", "ingress", ["query"], [keys.scenario]),
            _rule(r + "answers", "egress", ["reply", "declare_queryable"], [keys.scenario]),
        ]
    if name == "launcher":
        return [
            _rule(r + "sub", "ingress", ["declare_subscriber"], [keys.plant_status]),
            _rule(r + "hear", "egress", ["put"], [keys.plant_status]),
            _rule(r + "faults", "ingress", ["put"], [keys.faults("launcher")]),  # the process faults it does
            # Its publisher sends only while it knows of a matching subscriber: the recorder's.
            _rule(r + "matching", "egress", ["declare_subscriber"], [keys.everything]),
        ]
    raise ValueError(f"no ACL rules for identity {name!r}")


def access_control(keys: Keys, clients: list[tuple[str, int | None]]) -> dict:
    """The router's ``access_control`` section: default deny, one subject (common name + user) per client."""
    rules, subjects, policies = [], [], []
    for name, robot in clients:
        own = acl_rules(keys, name, robot)
        rules += own
        subjects.append({"id": name, "cert_common_names": [name], "usernames": [name]})
        policies.append({"id": name, "rules": [r["id"] for r in own], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def load_config(path: Path) -> dict:
    """A config file written here, as data (its ``//`` header lines dropped; the rest is plain JSON)."""
    return json.loads("".join(line for line in path.read_text().splitlines(keepends=True)
                              if not line.lstrip().startswith("//")))


def write_config(path: Path, conf: dict, what: str) -> None:
    """Write a Zenoh config (JSON, which is JSON5) with a header line, mode 0600: it names keys and passwords."""
    _write_private(path, (f"// Zenoh config of {what}, written by `formation certs`; a secret: keep it 0600.\n"
                          + json.dumps(conf, indent=2) + "\n").encode())


def _tls(ca: Path, cert: Path, key: Path, *, listen: bool) -> dict:
    side = "listen" if listen else "connect"
    return {"root_ca_certificate": str(ca), f"{side}_certificate": str(cert), f"{side}_private_key": str(key),
            "enable_mtls": True, "verify_name_on_connect": True}


def write_run_security(outdir: Path, run: str, robots: int, *, hosts: tuple[str, ...] = DEFAULT_HOSTS,
                       port: int = 7447, days: int = 30) -> RunSecurity:
    """Write the CA, certificates, password dictionary and per-process Zenoh configs of a run into ``outdir``.

    ``hosts`` are the addresses the plant is reached at (its certificate's alternative
    names); the configs' endpoints use the first of them and ``port`` (the command line's
    ``--listen``/``--connect`` override them).
    """
    keys = Keys(run)
    if robots < 1:
        raise ValueError("robots: at least one")
    if not hosts:
        raise ValueError("hosts: at least one address of the plant")
    outdir = outdir.resolve()
    outdir.mkdir(mode=0o700, parents=True, exist_ok=True)
    ca = _CA(run, days)
    ca_pem, ca_key = ca.pem()
    (outdir / "ca.pem").write_bytes(ca_pem)
    _write_private(outdir / "ca-key.pem", ca_key)

    def identity(name: str, server: bool = False) -> Identity:
        cert_pem, key_pem = ca.issue(name, server_hosts=hosts if server else ())
        cert, key = outdir / f"{name}.pem", outdir / f"{name}-key.pem"
        cert.write_bytes(cert_pem)
        _write_private(key, key_pem)
        return Identity(name, cert, key, secrets.token_urlsafe(24), outdir / f"{name}.json5")

    plant = identity("plant", server=True)
    recorder, launcher, live = identity("recorder"), identity("launcher"), identity("live")
    agents = {i: identity(f"agent-{i}") for i in range(1, robots + 1)}
    clients = [recorder, launcher, live, *agents.values()]
    users = outdir / "users.txt"
    _write_private(users, "".join(f"{c.name}:{c.password}\n" for c in clients).encode())
    host = hosts[0]
    endpoint = f"tls/{'[' + host + ']' if ':' in host else host}:{port}"

    plant_conf = {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "transport": {"link": {"protocols": ["tls"],
                               "tls": _tls(outdir / "ca.pem", plant.cert, plant.key, listen=True)},
                      "auth": {"usrpwd": {"dictionary_file": str(users)}}},
        "access_control": access_control(keys, [("recorder", None), ("launcher", None), ("live", None),
                                                 *((a.name, i) for i, a in agents.items())]),
    }
    write_config(plant.config, plant_conf, f"the plant of run {run}")
    for c in clients:
        conf = {
            "mode": "client",
            "connect": {"endpoints": [endpoint]},
            "transport": {"link": {"protocols": ["tls"],
                                   "tls": _tls(outdir / "ca.pem", c.cert, c.key, listen=False)},
                          "auth": {"usrpwd": {"user": c.name, "password": c.password}}},
        }
        write_config(c.config, conf, f"{c.name} of run {run}")
    return RunSecurity(run, outdir, outdir / "ca.pem", users, plant, recorder, launcher, agents, live)


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_ACL_LINE = re.compile(r"(?P<thread>ThreadId\(\d+\)) " + re.escape(ACL_LOG_TARGET) + r": (?P<msg>.*)$")
_CACHING = re.compile(r"ACL \((?:ingress|egress)\): caching permissions for `(?P<key>[^`]*)`")
_DECISION = re.compile(r"(?P<zid>[0-9a-f]+) on (?P<subject>\S+) is (?P<un>un)?authorized to (?P<what>.+?) "
                       r"on (?P<key>\S+)$")
_CACHED = re.compile(r"Using cached result: (?P<zid>[0-9a-f]+) is (?P<un>un)?authorized to (?P<what>.+?) "
                     r"on (?P<key>\S+)$")
_NO_SUBJECT = re.compile(r"(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
_CN = re.compile(r"CertCommonName\(([^)]*)\)")
# What zenoh's router evaluates, in this order, when it caches a key expression's permissions.
_CACHE_ORDER = ("Query", "Reply", "Put", "Delete", "Declare/Undeclare Subscriber", "Declare/Undeclare Queryable",
                "Declare/Undeclare Liveliness Token", "Liveliness Query", "Declare Liveliness Subscriber")


def acl_enabled(config_file: Path | None) -> bool:
    """Whether a Zenoh config file switches access control on."""
    if config_file is None:
        return False
    import zenoh

    return bool(zenoh.Config.from_file(str(config_file)).get_json("access_control/enabled"))


class AclAudit:
    """Puts the router's access-control denials into this process's log, one warning per kind, counted.

    zenoh logs each ACL decision only at TRACE level, to stdout, and also every permission it
    computes in advance for a key expression (most of them "unauthorized" for a legitimate
    key). :meth:`start` enables that target and routes the process's stdout through a pipe:
    decisions on real messages that were denied become ``access denied`` warnings (the
    first of each client, message type and key; the rest are counted and summed up in
    :meth:`close`), every other ACL line is dropped and all other output passes unchanged.
    """

    def __init__(self, logger: logging.Logger = log) -> None:
        self.log = logger
        self.denied: dict[tuple[str, str, str], int] = {}
        self.names: dict[str, str] = {}
        self.lines = 0
        self._burst: dict[str, tuple[str, int]] = {}
        self._saved: int | None = None
        self._reader: threading.Thread | None = None

    def start(self) -> AclAudit:
        """Enable zenoh's ACL log (RUST_LOG overrides it) and read it; call before the session opens."""
        import sys

        import zenoh

        sys.stdout.flush()
        read, write = os.pipe()
        self._saved = os.dup(1)
        os.dup2(write, 1)
        os.close(write)
        zenoh.init_log_from_env_or(PLANT_LOG_FILTER)
        self._reader = threading.Thread(target=self._read, args=(read,), name="acl-audit", daemon=True)
        self._reader.start()
        return self

    def close(self) -> None:
        """Give stdout back, read what is left and log the count of every denial."""
        import sys

        if self._saved is None:
            return
        sys.stdout.flush()
        saved = self._saved
        os.dup2(saved, 1)  # closes the pipe's last write end: the reader sees its end
        self._saved = None
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        os.close(saved)
        for (who, what, key), n in sorted(self.denied.items()):
            self.log.warning("access denied %d times: %s to %s on %s", n, who, what, key)
        self.log.info("access control: %d lines of zenoh's ACL log read, %d messages denied", self.lines,
                      sum(self.denied.values()))

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "rb") as pipe:
            for raw in pipe:
                line = raw.decode(errors="replace")
                if not self.feed(line):
                    os.write(self._saved if self._saved is not None else 1, raw)

    def feed(self, line: str) -> bool:
        """Take one line of output; True if it was an ACL line (consumed), False to pass it on."""
        if ACL_LOG_TARGET not in line:
            return False
        self.lines += 1
        if "unauthorized" not in line and "caching permissions" not in line and "did not match" not in line:
            return True  # an allowed message, the bulk of the log: nothing to say, skipped fast
        m = _ACL_LINE.search(_ANSI.sub("", line.rstrip("\n")))
        if m is None:
            return False
        thread, msg = m["thread"], m["msg"]
        if c := _CACHING.match(msg):
            self._burst[thread] = (c["key"], 0)
            return True
        if d := _DECISION.match(msg):
            if cn := _CN.search(d["subject"]):
                self.names[d["zid"]] = cn.group(1)
            key, done = self._burst.get(thread, ("", len(_CACHE_ORDER)))
            label = d["what"].rsplit(" (", 1)[0]
            if d["key"] == key and label in _CACHE_ORDER[done:]:
                self._burst[thread] = (key, _CACHE_ORDER.index(label) + 1)
                return True  # computed ahead for the cache, not a message
            self._burst.pop(thread, None)
            if d["un"]:
                self._denied(d["zid"], d["what"], d["key"])
            return True
        self._burst.pop(thread, None)
        if c := _CACHED.match(msg):
            if c["un"]:
                self._denied(c["zid"], c["what"], c["key"])
        elif n := _NO_SUBJECT.search(msg):
            self.log.warning("access control: client %s authenticated but matches no ACL subject: "
                             "everything it sends is dropped", n["zid"])
        return True

    def _denied(self, zid: str, what: str, key: str) -> None:
        who = f"{self.names.get(zid, 'unknown')} ({zid})"
        n = self.denied.get((who, what, key), 0)
        self.denied[(who, what, key)] = n + 1
        if n == 0:
            self.log.warning("access denied: %s to %s on %s (dropped by the router; repeats are counted)",
                             who, what, key)
