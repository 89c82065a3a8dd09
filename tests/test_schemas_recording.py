"""Messages round-trip and are validated; recordings carry schemas, scenario and every message."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import msgpack
import msgspec
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader

from formation.bus import schemas
from formation.bus.recording import Recording, RecordingError
from formation.tools.sim import run_sim

from conftest import make_scenario

PERCEPTION = schemas.Perception(step=3, t=0.015, id=2, state=schemas.RobotState(1.0, 2.0, 0.5, 0.1, -0.2),
                                neighbours=[schemas.Point(1, 0.0, 0.0)], obstacles=[schemas.Point(1, 3.0, 3.0)])


def test_round_trip_and_json_schema_agree() -> None:
    data = schemas.encode(PERCEPTION)
    assert schemas.decode(data, schemas.Perception) == PERCEPTION
    jsonschema.validate(msgpack.unpackb(data), schemas.json_schema(schemas.Perception))
    for cls in schemas.SCHEMAS.values():
        jsonschema.Draft202012Validator.check_schema(schemas.json_schema(cls))


@pytest.mark.parametrize("payload,kind", [
    (b"\xc1", "undecodable"),
    (msgpack.packb([1, 2, 3]), "invalid"),
    (msgpack.packb({**msgspec.to_builtins(PERCEPTION), "ver": 2}), "version"),
    (msgpack.packb({**msgspec.to_builtins(PERCEPTION), "t": float("nan")}), "invalid"),
    (msgpack.packb({**msgspec.to_builtins(PERCEPTION), "id": 0}), "invalid"),
    (msgpack.packb({**msgspec.to_builtins(PERCEPTION), "extra": 1}), "invalid"),
])
def test_bad_payloads_are_rejected_by_kind(payload: bytes, kind: str) -> None:
    with pytest.raises(schemas.MessageError) as err:
        schemas.decode(payload, schemas.Perception)
    assert err.value.kind == kind


@given(st.binary(max_size=200))
def test_any_bytes_give_a_message_or_a_message_error(data: bytes) -> None:
    try:
        schemas.decode(data, schemas.Control)
    except schemas.MessageError:
        pass


def test_recording_is_complete_and_self_describing(tmp_path: Path) -> None:
    sc = make_scenario("obstacle", duration=0.5)
    path = tmp_path / "run.mcap"
    run_sim(sc, path, source_text="# source\n")
    rec = Recording(tmp_path)
    assert rec.scenario == sc and rec.source_text == "# source\n"
    steps = sc.steps + 1
    data_topics = {t for t in rec.topics if not t.startswith("viz/")}  # viz/ (JSON): tests/test_foxglove.py
    assert len(data_topics) == 1 + 2 * sc.n
    assert rec.metadata["formation"]["mode"] == "sim"
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert {c.message_encoding for c in summary.channels.values() if c.topic in data_topics} == {"msgpack"}
        assert {c.message_encoding for c in summary.channels.values() if c.topic not in data_topics} == {"json"}
        counts = summary.statistics.channel_message_counts
        assert sum(counts[c.id] for c in summary.channels.values() if c.topic in data_topics) == \
            steps * (1 + 2 * sc.n)
        checked = set()
        for schema, channel, message in reader.iter_messages(topics=sorted(data_topics)):
            assert schema.encoding == "jsonschema"
            if channel.topic not in checked:  # every channel's first message matches its JSON Schema
                jsonschema.validate(msgpack.unpackb(message.data), json.loads(schema.data))
                checked.add(channel.topic)
        assert len(checked) == 1 + 2 * sc.n
    counts: dict[str, list[int]] = {}
    for r in rec.messages():
        counts.setdefault(r.topic, []).append(r.message.step)
    assert all(v == list(range(steps)) for v in counts.values())


def test_not_a_recording(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    with pytest.raises(RecordingError, match="not a readable MCAP file"):
        Recording(junk)
    with pytest.raises(RecordingError, match="no such recording"):
        Recording(tmp_path / "missing.mcap")
