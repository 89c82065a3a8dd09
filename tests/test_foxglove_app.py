"""Every channel of a recording as the Foxglove app itself parses it (issue 17, part 1).

The app's parser (packages/mcap-support: parseJsonSchema, parseChannel) is taken from the
npm package @foxglove/studio-base, the open-source Foxglove Studio's build, fetched from the
registry into the cache; tests/foxglove_app/parse_channels.js runs it with node. A JSON
channel must parse and its first message decode; a msgpack channel (the project's own
messages) must be refused only as "Unsupported encoding msgpack", as the app refuses it.
Needs node and npm (CI: .ci/run installs them; FORMATION_REQUIRE_FOXGLOVE_APP=1 fails
instead of skipping).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest
from mcap.reader import make_reader

from formation.tools.cli import main

from conftest import ROOT, SCENARIOS, cache_lock

STUDIO = "@foxglove/studio-base@1.48.0"
BASE64 = "@protobufjs/base64@1.1.2"
CHUNK_MARK = "CONCATENATED MODULE: ../mcap-support/src/parseJsonSchema.ts"
HARNESS = ROOT / "tests" / "foxglove_app" / "parse_channels.js"
REQUIRE = os.environ.get("FORMATION_REQUIRE_FOXGLOVE_APP") == "1"


def _unavailable(reason: str) -> None:
    if REQUIRE:
        pytest.fail(f"FORMATION_REQUIRE_FOXGLOVE_APP=1 but the app's parser cannot run here: {reason}")
    pytest.skip(f"the app's parser cannot run here: {reason}")


def _npm(args: list[str], cwd: Path) -> None:
    r = subprocess.run(["npm", *args], cwd=cwd, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        _unavailable(f"npm {' '.join(args)} failed: {(r.stdout + r.stderr)[-500:]}")


def _studio_chunk(cache: Path) -> Path:
    """The app's chunk with the parser, unpacked from STUDIO's package into ``cache`` if it is not there yet."""
    def found() -> list[Path]:
        chunks = [p for p in sorted((cache / "studio").glob("package/assets/*.js")) if p.stat().st_size < 1_000_000]
        return [p for p in chunks if CHUNK_MARK in p.read_text(errors="replace")]

    if not found():
        for old in cache.glob("foxglove-studio-base-*.tgz"):  # an interrupted earlier fill's
            old.unlink()
        _npm(["pack", STUDIO, "--pack-destination", str(cache)], cache)
        tgz = next(cache.glob("foxglove-studio-base-*.tgz"))
        with tarfile.open(tgz) as t:
            members = [m for m in t.getmembers() if m.name.startswith("package/assets/") and m.isfile()
                       and m.size < 1_000_000]
            t.extractall(cache / "studio", members=members, filter="data")
        tgz.unlink()
    chunks = found()
    if not chunks:
        _unavailable(f"{STUDIO} has no chunk with the parser ({CHUNK_MARK!r})")
    return chunks[0]


@pytest.fixture(scope="module")
def parser() -> tuple[Path, Path]:
    """(the chunk holding the app's parser, a directory whose node_modules has @protobufjs/base64), cached."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        _unavailable("no node or npm")
    cache = Path(os.environ.get("FORMATION_CACHE_DIR") or Path.home() / ".cache" / "formation") / "foxglove-app"
    with cache_lock(cache):
        chunk = _studio_chunk(cache)
        mods = cache / "node"
        if not (mods / "node_modules" / "@protobufjs" / "base64").exists():
            mods.mkdir(exist_ok=True)
            (mods / "package.json").write_text('{"name": "formation-foxglove-app-test", "private": true}\n')
            _npm(["install", "--no-audit", "--no-fund", BASE64], mods)
    return chunk, mods


def _channels(mcap: Path) -> list[dict]:
    """Every channel with its schema and first message, as the harness takes them."""
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        first: dict[int, bytes] = {}
        for _, channel, message in reader.iter_messages():
            first.setdefault(channel.id, message.data)
            if len(first) == len(summary.channels):
                break
    out = []
    for cid, ch in sorted(summary.channels.items()):
        sc = summary.schemas.get(ch.schema_id)
        out.append({"topic": ch.topic, "messageEncoding": ch.message_encoding,
                    "schema": None if sc is None else {"name": sc.name, "encoding": sc.encoding,
                                                       "data": base64.b64encode(sc.data).decode()},
                    "message": base64.b64encode(first[cid]).decode() if cid in first else None})
    return out


def _harness(parser: tuple[Path, Path], channels: list[dict], path: Path) -> list[dict]:
    """What the app's parser says of each channel (tests/foxglove_app/parse_channels.js)."""
    chunk, mods = parser
    path.write_text(json.dumps(channels))
    r = subprocess.run(["node", str(HARNESS), str(chunk), str(path)], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "NODE_PATH": str(mods / "node_modules")})
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


def _parse(parser: tuple[Path, Path], mcap: Path, tmp_path: Path) -> dict[str, dict]:
    channels = _channels(mcap)
    results = {x["topic"]: x for x in _harness(parser, channels, tmp_path / f"{mcap.parent.name}-channels.json")}
    assert set(results) == {c["topic"] for c in channels}
    return {t: {**x, "encoding": next(c["messageEncoding"] for c in channels if c["topic"] == t)}
            for t, x in results.items()}


def _check(results: dict[str, dict]) -> None:
    """JSON channels parse and decode; msgpack ones are refused only for their encoding."""
    bad = {t: x["error"] for t, x in results.items() if x["encoding"] == "json" and not x["ok"]}
    assert not bad, f"the app drops these channels: {bad}"
    assert all(x["decoded"] for x in results.values() if x["encoding"] == "json")
    other = {t: x.get("error") for t, x in results.items() if x["encoding"] != "json"}
    assert all(err == "Unsupported encoding msgpack" for err in other.values()), other


def _made_and_checked(parser: tuple[Path, Path], tmp_path: Path, *argv: str) -> dict[str, dict]:
    """Make a recording with the formation command ``argv`` into tmp_path/rec and check every channel of it."""
    run = tmp_path / "rec"
    assert main([*argv, "-o", str(run), "-q", "--no-plots"]) == 0
    results = _parse(parser, run / "run.mcap", tmp_path)
    _check(results)
    return results


def test_every_channel_of_a_sim_recording_loads_in_the_app(parser, tmp_path: Path) -> None:
    results = _made_and_checked(parser, tmp_path, "sim", str(SCENARIOS / "obstacle.toml"), "--set", "duration=3")
    json_topics = {t for t, x in results.items() if x["encoding"] == "json"}
    assert {"viz/robot/1/state", "viz/lyapunov", "viz/robots", "viz/world", "viz/sensing"} <= json_topics


@pytest.mark.distributed
def test_every_channel_of_a_distributed_recording_loads_in_the_app(parser, tmp_path: Path) -> None:
    results = _made_and_checked(parser, tmp_path, "run", str(SCENARIOS / "formation.toml"), "--set", "duration=2")
    assert "can/can0" in results and "viz/robot/5/state" in results


def test_the_harness_reports_what_the_app_refuses(parser, tmp_path: Path) -> None:
    """The old schema of viz/robot/<id>/state (an optional field as anyOf with null) is what the app dropped."""
    bad = {"type": "object", "properties": {"q_max": {"anyOf": [{"type": "number"}, {"type": "null"}]},
                                            "ver": {"enum": [1]}}}
    channels = [{"topic": "old", "messageEncoding": "json", "message": None,
                 "schema": {"name": "x", "encoding": "jsonschema", "data": base64.b64encode(json.dumps(bad).encode())
                            .decode()}}]
    assert _harness(parser, channels, tmp_path / "old.json") == [
        {"topic": "old", "ok": False, "error": "Unsupported type undefined for q_max"}]


def test_a_truth_only_recording_shows_the_fleet_as_a_point_cloud_in_the_app(parser, tmp_path: Path) -> None:
    """``--record truth`` (a large fleet's): the truth, the fleet as viz/fleet and the world's objects, which load."""
    results = _made_and_checked(parser, tmp_path, "sim", str(SCENARIOS / "obstacle.toml"), "--set", "duration=3",
                                "--record", "truth", "--record-every", "20")
    assert {t for t, x in results.items() if x["encoding"] == "json"} == {"viz/fleet", "viz/world"}
    assert results["plant/truth"]["encoding"] == "msgpack"
