"""Damaged and hostile recordings, and a hostile command line: one clear line, quickly, never a traceback.

Every file here is a real recording (``formation sim`` of the V-A scenario for 3 s, several
chunks) damaged the way a disk, a transfer or an attacker would: a zip bomb chunk, flipped
bytes, a huge length field, a scenario.json that claims ten million robots. Each reader is run
as the user runs it, ``python -m formation.tools.cli`` in a subprocess with a timeout.
"""

from __future__ import annotations

import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path

import pytest
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, ChunkIndex, Message
from mcap.stream_reader import breakup_chunk

from formation.bus.recording import MAX_CHUNK_BYTES, Recorder, Recording
from formation.bus.scenario import parse_scenario
from formation.bus.schemas import SCHEMAS

from conftest import SCENARIOS

FORMATION = [sys.executable, "-m", "formation.tools.cli"]
QUICK = 30.0          # s: a reader refuses a damaged file well within this (the old code hung > 60 s)
BOMB = 2 * MAX_CHUNK_BYTES  # zeros a bomb inflates to: 512 MiB in 17 KB of zstd (2 GiB would take 65 KB)


def formation(*args: object, timeout: float = 2 * QUICK) -> tuple[subprocess.CompletedProcess[str], float]:
    """Run ``formation ARGS`` as a user does; the result and its wall time in s."""
    started = time.perf_counter()
    r = subprocess.run([*FORMATION, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    return r, time.perf_counter() - started


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished recording of several chunks, made by the real command line."""
    out = tmp_path_factory.mktemp("sim")
    r, _ = formation("sim", SCENARIOS / "formation.toml", "--set", "duration=3", "-o", out, "-q", "--no-plots")
    assert r.returncode == 0, r.stderr
    assert len(_chunks(out / "run.mcap")) >= 3, "the damage goes into a middle chunk"
    assert _middle(out / "run.mcap").chunk_length > 20_000, "room for the bombs"
    return out / "run.mcap"


def _chunks(path: Path) -> list[ChunkIndex]:
    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _middle(path: Path) -> ChunkIndex:
    """The largest chunk that is neither the first nor the last (their sizes follow the flushes' timing)."""
    return max(_chunks(path)[1:-1], key=lambda c: c.chunk_length)


def _messages_in(path: Path, ci: ChunkIndex) -> int:
    with open(path, "rb") as f:
        f.seek(ci.chunk_start_offset + 9)
        return sum(isinstance(r, Message) for r in breakup_chunk(Chunk.read(ReadDataStream(f))))


def _fields(data: bytearray, ci: ChunkIndex) -> tuple[int, int, int]:
    """Offsets of a chunk record's uncompressed size and records length fields, and its records length."""
    body = ci.chunk_start_offset + 9
    (name_len,) = struct.unpack_from("<I", data, body + 28)
    records_at = body + 32 + name_len
    return body + 16, records_at, struct.unpack_from("<Q", data, records_at)[0]


def _bomb_frame(size: int, *, pledged: bool = True, crc: bool = False) -> tuple[bytes, int]:
    """A zstd frame of ``size`` zero bytes (~65 KB for 2 GiB) and their CRC (if asked: it costs a pass)."""
    obj = zstandard.ZstdCompressor(level=1).compressobj(size=size if pledged else -1)
    zeros, parts, left, check = bytes(16 << 20), [], size, 0
    while left:
        part = zeros[:min(left, len(zeros))]
        parts.append(obj.compress(part))
        check = zlib.crc32(part, check) if crc else 0
        left -= len(part)
    return b"".join(parts) + obj.flush(), check


def _replace_records(data: bytearray, ci: ChunkIndex, frame: bytes, declare: int | None = None,
                     crc: int | None = None) -> None:
    """Put ``frame`` in place of a chunk's records, padded with a zstd skippable frame to the same length."""
    size_at, records_at, length = _fields(data, ci)
    pad = length - len(frame) - 8
    assert pad >= 0, "the bomb must fit the chunk it replaces"
    data[records_at + 8: records_at + 8 + length] = frame + struct.pack("<II", 0x184D2A50, pad) + bytes(pad)
    if declare is not None:
        struct.pack_into("<Q", data, size_at, declare)
    if crc is not None:
        struct.pack_into("<I", data, size_at + 8, crc)


def bomb_declared(data: bytearray, ci: ChunkIndex) -> str:
    _replace_records(data, ci, _bomb_frame(BOMB)[0], declare=BOMB)
    return f"declares {BOMB} bytes uncompressed, over the readers' limit of 256 MiB per chunk"


def bomb_beyond_declared(data: bytearray, ci: ChunkIndex) -> str:
    _replace_records(data, ci, _bomb_frame(BOMB)[0])  # the chunk still declares its old size
    return f"its zstd frame inflates to {BOMB} bytes, more than the"


def bomb_unsized(data: bytearray, ci: ChunkIndex) -> str:
    _replace_records(data, ci, _bomb_frame(BOMB, pledged=False)[0])  # no size in the frame header either
    return "zstd data does not decompress"


def bomb_of_padding(data: bytearray, ci: ChunkIndex) -> str:
    """Within every limit, CRC right: 256 MiB of zeros that mcap would parse as 30 million empty records."""
    size = MAX_CHUNK_BYTES // 9 * 9
    frame, crc = _bomb_frame(size, crc=True)
    _replace_records(data, ci, frame, declare=size, crc=crc)
    return "it inflates to padding, a zip bomb"


def flipped_64_bytes(data: bytearray, ci: ChunkIndex) -> str:
    at = ci.chunk_start_offset + ci.chunk_length // 2
    data[at:at + 64] = bytes(b ^ 0xFF for b in data[at:at + 64])
    return "zstd data does not decompress|CRC mismatch"  # which, depends on what the bytes were


def huge_records_length(data: bytearray, ci: ChunkIndex) -> str:
    _, records_at, length = _fields(data, ci)
    struct.pack_into("<Q", data, records_at, 1 << 63)
    return f"claims {1 << 63} bytes of records, the record holds {length}"


def unknown_compression(data: bytearray, ci: ChunkIndex) -> str:
    at = data.index(b"zstd", ci.chunk_start_offset, ci.chunk_start_offset + 64)
    data[at:at + 4] = b"lzma"  # mcap would raise UnsupportedCompressionError; lz4 it would inflate unbounded
    return "compression 'lzma': formation reads zstd or uncompressed chunks"


CHUNK_DAMAGE: dict[str, Callable[[bytearray, ChunkIndex], str]] = {  # damage -> what the error says
    f.__name__: f for f in (bomb_declared, bomb_beyond_declared, bomb_unsized, bomb_of_padding, flipped_64_bytes,
                            huge_records_length, unknown_compression)}


def _damaged_copy(recording: Path, tmp_path: Path, damage: Callable[[bytearray, ChunkIndex], str]
                  ) -> tuple[Path, ChunkIndex, str]:
    mid = _middle(recording)
    data = bytearray(recording.read_bytes())
    expected = damage(data, mid)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    return bad, mid, expected


READERS = [("info",), ("info", "--json"), ("report",), ("report", "--json"), ("plot", "-o", "{tmp}/plots"),
           ("verify", "-q"), ("export-can", "-o", "{tmp}/frames.log", "-q"), ("replay", "--rate", "0", "-q")]
SOME_READERS = [("info",), ("report", "--json"), ("verify", "-q")]  # they all open files through Recording
ALL_READERS_FOR = {"bomb_beyond_declared", "flipped_64_bytes"}  # found when opened / when the chunk is read


def _one_clear_line(r: subprocess.CompletedProcess[str], *phrases: str) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    assert lines[0].startswith("error: "), lines[0]
    for phrase in phrases:  # "a|b": either
        assert any(alternative in lines[0] for alternative in phrase.split("|")), (phrase, lines[0])
    return lines[0]


@pytest.mark.parametrize("damage", list(CHUNK_DAMAGE))
def test_a_damaged_chunk_is_named_by_every_reader_and_recover_salvages_the_rest(
        recording: Path, tmp_path: Path, damage: str) -> None:
    bad, mid, expected = _damaged_copy(recording, tmp_path, CHUNK_DAMAGE[damage])
    k = _chunks(recording).index(mid) + 1
    for args in READERS if damage in ALL_READERS_FOR else SOME_READERS:
        r, took = formation(args[0], bad, *(a.format(tmp=tmp_path) for a in args[1:]))
        assert r.returncode == 2 and took < QUICK, (args, r.returncode, took)
        if args[0] == "export-can" and "has no CAN frames" in r.stderr:  # a sim has none: no chunk is read
            _one_clear_line(r)
            continue
        _one_clear_line(r, str(bad), "damaged recording", f"chunk {k} of {len(_chunks(recording))} at byte "
                        f"{mid.chunk_start_offset}", expected, f"'formation recover {bad}'")
    out = tmp_path / "recovered.mcap"
    r, took = formation("recover", bad, "-o", out, "-q")
    assert r.returncode == 0 and took < QUICK, r.stderr
    assert f"skipped: damaged chunk at byte {mid.chunk_start_offset}" in r.stderr
    lost = _messages_in(recording, mid)
    got = Recording(out)
    assert got.message_count == Recording(recording).message_count - lost, "every other chunk is salvaged"
    last_step = max(m.message.step for m in got.messages(["plant/truth"]))
    assert last_step == got.scenario.steps, "including the chunks after the damaged one"
    r, _ = formation("info", out)
    assert r.returncode == 0, r.stderr


def _flip_in(data: bytearray, start: int, end: int, needle: bytes) -> None:
    at = data.index(needle, start, end)
    data[at] ^= 0x80  # an ASCII byte becomes a lone UTF-8 continuation byte


def test_bit_flips_outside_the_chunks_are_named_and_recover_copies_the_rest(recording: Path,
                                                                              tmp_path: Path) -> None:
    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
    data = recording.read_bytes()
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 20)  # the footer's first field
    dbc = next(a for a in summary.attachment_indexes if a.name == "formation.dbc")
    meta = summary.metadata_indexes[0]
    cases = {
        "summary": ((summary_start, len(data), b"plant/truth"),
                    "the summary section: a name or string that is not UTF-8 text"),
        "attachment": ((dbc.offset + 40, dbc.offset + dbc.length, b"BO_"),
                       f"attachment 'formation.dbc' at byte {dbc.offset}: CRC mismatch"),
        "metadata": ((meta.offset, meta.offset + meta.length, b"version"),
                     "a metadata record: a name or string that is not UTF-8 text"),
    }
    for name, ((lo, hi, needle), expected) in cases.items():
        data = bytearray(recording.read_bytes())
        _flip_in(data, lo, hi, needle)
        bad = tmp_path / f"{name}.mcap"
        bad.write_bytes(bytes(data))
        for args in (("info",), ("report", "--json"), ("verify", "-q")):
            r, took = formation(*args, bad)
            assert r.returncode == 2 and took < QUICK, (name, args, r.stderr)
            _one_clear_line(r, "damaged recording", expected, "formation recover")
        out = tmp_path / f"{name}.recovered.mcap"
        r, _ = formation("recover", bad, "-o", out, "-q")
        assert r.returncode == 0, r.stderr
        got = Recording(out)
        assert got.message_count == Recording(recording).message_count, (name, "no message is lost")


def test_a_scenario_json_of_ten_million_robots_is_refused_at_once(recording: Path, tmp_path: Path) -> None:
    """The recorded scenario must agree with the recorded data before verify builds anything per robot."""
    rec = Recording(recording)
    data = rec.scenario.to_dict()
    data["formation"] = {"d": None, "leader": None,
                         "lattice": {"spacing": 1.0, "kind": "square", "count": 10_000_000, "jitter": 0.25}}
    data["robots"] = []
    bogus = tmp_path / "bogus.mcap"
    with Recorder(bogus, parse_scenario(data, "bogus")) as out:  # a real file, only its scenario.json lies
        for schema, channel, msg in rec.raw_messages():
            cls = SCHEMAS.get(schema.name) if schema else None
            if cls is not None and channel.message_encoding == "msgpack":
                out.write_encoded(channel.topic, cls, msg.data, msg.log_time, msg.publish_time, msg.sequence)
    r, took = formation("verify", bogus, "-q")
    assert r.returncode == 2 and took < QUICK, (took, r.stderr)
    _one_clear_line(r, "the scenario.json attachment says 10000000 robots, the recorded data holds 5")
    r, took = formation("report", bogus)
    assert r.returncode == 2 and took < QUICK
    _one_clear_line(r, "entries, the run has 10000000 robots")  # every message is checked against the scenario


@pytest.mark.parametrize("args", [("report", "--json", "{run}"), ("report", "--keys"), ("schema",), ("info", "{run}"),
                                  ("verify", "{run}", "-q")])
def test_a_reader_that_goes_away_ends_the_output_quietly(recording: Path, args: tuple[str, ...]) -> None:
    """``formation report --json | head``: the pipe's reader is gone before anything is written."""
    cmd = [*FORMATION, *(a.format(run=recording.parent) for a in args)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # the read end closed while the command still starts: its first write fails (EPIPE)
    try:
        _, err = proc.communicate(timeout=2 * QUICK)
    finally:
        proc.kill()
    assert proc.returncode == 141, (proc.returncode, err)  # 128 + SIGPIPE, as a shell reports a Unix tool
    assert err == "", err


def test_report_through_head_gives_its_first_bytes_and_no_traceback(recording: Path) -> None:
    r = subprocess.run(["bash", "-o", "pipefail", "-c", f"{' '.join(FORMATION)} report --json {recording} | head -c 10"],
                       capture_output=True, text=True, timeout=2 * QUICK)
    assert r.returncode in (0, 141) and r.stdout == "{\n  \"scena" and r.stderr == "", (r.returncode, r.stderr)


def test_a_backward_seed_range_is_one_usage_error(tmp_path: Path) -> None:
    r, took = formation("sweep", SCENARIOS / "formation.toml", "--seeds", "5-2", "-o", tmp_path / "sweep", "-q")
    assert r.returncode == 2 and took < QUICK
    _one_clear_line(r, "--seeds '5-2': range 5-2 runs backwards")
    assert not (tmp_path / "sweep").exists()


@pytest.mark.parametrize("spec, expected", [
    ("bogus", "--can: CAN bus spec 'bogus': use one of auto"),
    ("socketcan:nosuchcan0", "--can socketcan:nosuchcan0: "),
    ("socketcan:vcan0", "--can socketcan:vcan0: "),
    ("virtual:can0", "python-can's virtual bus stays inside one process"),
])
def test_a_can_bus_no_process_could_open_is_refused_before_any_starts(tmp_path: Path, spec: str,
                                                                      expected: str) -> None:
    from formation.bus.can_bus import socketcan_available

    if spec == "socketcan:vcan0" and socketcan_available("vcan0") is None:
        pytest.skip("this machine has a vcan0 to run on")
    out = tmp_path / "run"
    r, took = formation("run", SCENARIOS / "formation.toml", "--set", "duration=1", "--can", spec, "-o", out, "-q")
    assert r.returncode == 2 and took < QUICK, (r.returncode, r.stderr)
    _one_clear_line(r, expected)
    assert not out.exists(), "no run directory, no child started"
