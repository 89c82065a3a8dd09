"""``formation recover``: the intact prefix of an unfinished or damaged recording, as a finished file."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader

from formation.bus.recording import DBC_ATTACHMENT, SCENARIO_ATTACHMENT, Recording, RecordingError
from formation.bus.recover import recover
from formation.tools.cli import main
from formation.tools.sim import run_sim

from conftest import make_scenario


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    run_sim(make_scenario("formation", duration=4.0), path)
    return path


def _messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in make_reader(f).iter_messages()]


def test_a_finished_file_is_copied_whole(finished: Path, tmp_path: Path) -> None:
    r = recover(finished, tmp_path / "copy.mcap")
    assert r.complete and r.messages == len(_messages(finished))
    assert _messages(tmp_path / "copy.mcap") == _messages(finished)


@pytest.mark.parametrize("keep", [0.5, 0.8])
def test_a_cut_off_file_gives_its_complete_chunks(finished: Path, tmp_path: Path, keep: float) -> None:
    data = finished.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(RecordingError, match="formation recover"):
        Recording(cut)
    out = tmp_path / "out.mcap"
    r = recover(cut, out)
    assert not r.complete and "cut off" in r.stopped
    got, want = _messages(out), _messages(finished)
    assert 0 < len(got) < len(want)
    assert set(got) <= set(want), "only records of the original"
    rec = Recording(out)  # finished: scenario and DBC survive, truth is a gapless prefix
    assert SCENARIO_ATTACHMENT in rec.attachment_names and DBC_ATTACHMENT in rec.attachment_names
    steps = [m.message.step for m in rec.messages(["plant/truth"])]
    assert steps == list(range(len(steps)))


def test_a_file_cut_in_its_summary_loses_no_message(finished: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(finished.read_bytes()[:-200])
    r = recover(cut, tmp_path / "out.mcap")
    assert r.complete, "the data section ended before the cut"
    assert _messages(tmp_path / "out.mcap") == _messages(finished)


def test_a_damaged_chunk_is_skipped_and_the_copy_goes_on(finished: Path, tmp_path: Path) -> None:
    data = bytearray(finished.read_bytes())
    with open(finished, "rb") as f:  # the middle of the second chunk, wherever the flushes put the chunks
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    mid = chunks[1]
    pos = mid.chunk_start_offset + mid.chunk_length // 2
    data[pos: pos + 16] = bytes(16)  # inside a chunk: its CRC or its framing no longer holds
    bad = tmp_path / "bad.mcap"
    last = chunks[-1]
    bad.write_bytes(bytes(data[: last.chunk_start_offset + last.chunk_length // 2]))  # and cut in the last chunk
    r = recover(bad, tmp_path / "out.mcap")
    assert not r.complete and "cut off" in r.stopped and r.bytes_read > pos, "on past the damage, up to the cut"
    assert len(r.skipped) == 1 and f"chunk at byte {mid.chunk_start_offset}" in r.skipped[0]
    got, want = _messages(tmp_path / "out.mcap"), _messages(finished)
    assert set(got) <= set(want)
    assert not [m for m in got if mid.message_start_time < m[1] < mid.message_end_time]
    # The complete chunks between the damage and the cut are kept (4 s: 4 chunks here, or more where the
    # flush clock, 0.5 s of wall time, found the machine slow): every message of their times but those
    # at the times of the damaged and the cut chunk (a time at a chunk's edge can be in both).
    def during(t: int, c) -> bool:
        return c.message_start_time <= t <= c.message_end_time

    between = [m for m in want if any(during(m[1], c) for c in chunks[2:-1])
               and not during(m[1], mid) and not during(m[1], last)]
    assert (between or len(chunks) == 3) and set(between) <= set(got)


def test_cli(finished: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(finished.read_bytes()[:200_000])
    assert main(["recover", str(cut), "-q"]) == 0
    assert (tmp_path / "cut.recovered.mcap").is_file()
    assert main(["recover", str(cut), "-q"]) == 2, "never overwrites without --force"
    assert main(["recover", str(cut), "-q", "--force"]) == 0
    assert main(["recover", str(tmp_path / "none.mcap")]) == 2
    (tmp_path / "junk.mcap").write_bytes(b"junk" * 10)
    assert main(["recover", str(tmp_path / "junk.mcap")]) == 2


def test_a_recording_without_views_gets_them_from_its_truths(finished: Path, tmp_path: Path) -> None:
    """The recorder writes the Foxglove views after the run; one killed before has none, and recover derives them."""
    from formation.bus.foxglove import LYAPUNOV_TOPIC
    from formation.bus.recording import Recorder

    src = Recording(finished)
    bare = tmp_path / "no-views.mcap"
    with Recorder(bare, src.scenario) as rec:
        for r in src.messages():
            rec.write(r.topic, r.message, r.log_time_ns, r.publish_time_ns)
    assert not any(t.startswith("viz/") for t in Recording(bare).topics)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bare.read_bytes()[:-300])  # unfinished, as a killed recorder leaves it
    r = recover(cut, tmp_path / "out.mcap")
    truths = sum(1 for _ in src.messages(["plant/truth"]))
    assert r.views == truths > 0
    got = [(t, log, d) for t, log, _, d in _messages(tmp_path / "out.mcap") if t.startswith("viz/")]
    want = [(t, log, d) for t, log, _, d in _messages(finished) if t.startswith("viz/")]
    assert sorted(got) == sorted(want), "the same views formation sim wrote, at the same log times"
    assert sum(1 for t, _, _ in got if t == LYAPUNOV_TOPIC) == truths
    r2 = recover(finished, tmp_path / "copy.mcap")
    assert r2.views == 0, "a recording with views keeps its own"
