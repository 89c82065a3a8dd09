"""The command line: clear one-line errors, no data loss, and the console script installed."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from formation.tools.cli import main
from formation.tools.logs.metrics import report_keys

from conftest import ROOT, SCENARIOS


def test_bad_scenario_exits_2_with_one_clear_line(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIOS / "formation.toml").read_text().replace("k_v = 2.0", "k_v = -2.0"))
    assert main(["sim", str(bad), "-o", str(tmp_path / "run"), "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {bad}: gains.k_v: Expected `float` > 0.0, got -2.0"
    assert not (tmp_path / "run").exists()


def test_a_lockstep_timeout_that_is_not_a_time_exits_2(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["run", str(SCENARIOS / "formation.toml"), "-o", str(out), "-q", "--lockstep-timeout", "0"]) == 2
    assert capsys.readouterr().err.strip() == "error: --lockstep-timeout 0.0: give a time in s above 0"
    assert not out.exists()


def test_bitrate_niceness_and_views_on_stop_out_of_range_are_one_clear_error(tmp_path: Path, capsys) -> None:
    import pytest

    out = tmp_path / "x.mcap"
    for argv, message in [
        (["run", str(SCENARIOS / "formation.toml"), "--bitrate", "2000000"],
         "argument --bitrate: 2000000 is not in 1..1000000 (bit/s of classic CAN)"),
        (["agent", "--id", "1", "--bitrate", "nan"], "argument --bitrate: 'nan' is not a whole number"),
        (["record", "-o", str(out), "--nice", "-3"], "argument --nice: -3 is not in 0..19 (a niceness; 0 keeps"),
        (["record", "-o", str(out), "--views-on-stop", "-1"], "argument --views-on-stop: -1 is not in 0..1000000000"),
    ]:
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 2 and message in capsys.readouterr().err, argv
    assert not out.exists()


def test_a_malformed_zenoh_endpoint_is_one_clear_error_not_a_minute_of_retries(tmp_path: Path, capsys) -> None:
    """Zenoh refuses a malformed endpoint only when the session opens, and a client retries until its timeout."""
    import pytest

    for argv, message in [
        (["live", "--run", "r", "--connect", "10"], "argument --connect: Zenoh endpoint '10': not PROTOCOL/ADDRESS"),
        (["agent", "--id", "1", "--connect", "tcp/127.0.0.1"], "Zenoh endpoint 'tcp/127.0.0.1': tcp needs HOST:PORT"),
        (["plant", str(SCENARIOS / "formation.toml"), "--listen", "tpc/127.0.0.1:7447"],
         "argument --listen: Zenoh endpoint 'tpc/127.0.0.1:7447': not PROTOCOL/ADDRESS with PROTOCOL one of tcp"),
        (["replay", str(tmp_path), "--connect", "tcp/[::1]"], "Zenoh endpoint 'tcp/[::1]': tcp needs HOST:PORT"),
        (["agent", "--id", "1", "--connect", "tcp/127.0.0.1:99999"], "port 99999 is not in 0..65535"),
        (["live", "--run", "r", "--connect", "tls/[::1]:65536"], "port 65536 is not in 0..65535"),
    ]:
        with pytest.raises(SystemExit) as exit_:  # argparse's: before any session is opened
            main(argv)
        assert exit_.value.code == 2 and message in capsys.readouterr().err, argv
    from formation.bus.session import check_endpoint

    for good in ["tcp/127.0.0.1:7447", "tls/[::1]:7447", "tcp/[::]:0", "tcp/0.0.0.0:7447#iface=lo",
                 "unixsock-stream//tmp/z.sock"]:
        assert check_endpoint(good) == good


def test_existing_run_is_not_overwritten(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.mcap").write_bytes(b"precious")
    assert main(["sim", str(SCENARIOS / "formation.toml"), "-o", str(run), "-q", "--no-plots"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert (run / "run.mcap").read_bytes() == b"precious"


def test_report_of_a_non_recording_is_a_clear_error(tmp_path: Path, capsys) -> None:
    assert main(["report", str(tmp_path)]) == 2
    assert "no such recording" in capsys.readouterr().err


def test_report_keys_and_schema(capsys) -> None:
    assert main(["report", "--keys"]) == 0
    keys = [line.split("\t")[0] for line in capsys.readouterr().out.splitlines()]
    required = ["formation_error_final", "formation_error_max_after_formed", "time_to_form", "min_robot_distance",
                "min_obstacle_clearance", "contacts", "leader_target_distance_final", "time_to_reach",
                "lyapunov_rises", "lyapunov_max_rise"]
    assert set(required) <= set(keys) and keys == list(report_keys())
    assert main(["schema", "formation.Perception"]) == 0
    assert json.loads(capsys.readouterr().out)["title"] == "formation.Perception"


def test_docs_document_every_report_key() -> None:
    readme = (ROOT / "docs" / "recording.md").read_text()
    for key, meaning in report_keys().items():
        cell = meaning.replace("|", "\\|")
        assert f"| `{key}` | {cell} |" in readme, key


def test_console_script_runs(tmp_path: Path) -> None:
    exe = shutil.which("formation") or str(Path(__import__("sys").executable).parent / "formation")
    out = subprocess.run([exe, "sim", str(SCENARIOS / "formation.toml"), "-o", str(tmp_path), "--no-plots",
                          "--set", "duration=0.2"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "report: formation" in out.stdout and (tmp_path / "report.json").exists()


def test_the_processes_of_a_run_do_not_import_scipy() -> None:
    """Every agent, plant and recorder imports its modules at start, all at once; scipy's k-d tree
    (0.3 s to import, 40 % of an agent's) is needed only for fleets beyond plant.sensing.DENSE_LIMIT."""
    code = ("import sys, formation.tools.cli, formation.agent.runtime, formation.plant.runtime, "
            "formation.bus.recorder, formation.tools.launch.launcher; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_tables_fold_what_does_not_fit_instead_of_cutting_it() -> None:
    """A narrow console (80 columns, a pipe's default) keeps every character of every cell."""
    from rich.console import Console

    from formation.tools.tables import Table

    table = Table(title="sweep")
    for name in ["seed", "result", "kind of minimum", "time to form", "largest link error", "contacts"]:
        table.add_column(name)
    table.add_row("1234567", "local_minimum", "swap 2-3 / 4-5", "not formed", "0.123456789", "0")
    console = Console(width=40, record=True, color_system=None)
    console.print(table)
    text = console.export_text()
    assert "…" not in text
    columns = [""] * 6  # each column's cell, its folded pieces joined again
    for row in (line for line in text.splitlines() if line.startswith("│")):
        for k, piece in enumerate(row.strip("│").split("│")):
            columns[k] += piece.strip()
    assert columns[0] == "1234567" and columns[1] == "local_minimum" and columns[4] == "0.123456789", text


def test_piped_tables_are_lines_to_grep(tmp_path: Path) -> None:
    """formation info into a pipe: each channel on one line, nothing folded to 80 columns."""
    assert main(["sim", str(SCENARIOS / "formation.toml"), "-o", str(tmp_path), "-q", "--no-plots",
                 "--set", "duration=0.2"]) == 0
    env = {k: v for k, v in __import__("os").environ.items() if k != "COLUMNS"}
    out = subprocess.run([sys.executable, "-m", "formation.tools.cli", "info", str(tmp_path)], capture_output=True,
                         text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    line = next(x for x in out.stdout.splitlines() if "robot/1/perception" in x)
    assert "formation.Perception" in line and "…" not in out.stdout


def test_one_line_per_can_channel_and_only_what_was_lost() -> None:
    from formation.bus.schemas import ChannelLoad, PlantStats
    from formation.tools.logs.report import can_lines

    def load(receiver: str, frames: int, **drops: int) -> ChannelLoad:
        return ChannelLoad(channel="can0", transport="Zenoh transport on formation/x/can/can0 via a session",
                           bitrate=500_000, frames=frames, frames_per_s=2000.0, load_min=0.45, load_max=0.5,
                           receiver=receiver, **drops)

    quiet = PlantStats(mode="lockstep", steps=10, wall_s=1.0, overruns=0, robots=[], rejected={},
                       can=[load("plant", 100), load("recorder", 100)])
    assert can_lines(quiet) == ["CAN can0 (Zenoh transport): 100 frames, 2000/s, 45%-50% of 500 kbit/s; "
                                "nothing dropped"]
    lossy = PlantStats(mode="realtime", steps=10, wall_s=1.0, overruns=0, robots=[], rejected={"checksum": 2},
                       can=[load("plant", 100, dropped_overload=3), load("recorder", 98, dropped_queue_full=1)])
    assert can_lines(lossy) == ["CAN can0 (Zenoh transport): 100 frames, 2000/s, 45%-50% of 500 kbit/s; dropped: "
                                "plant bus overload 3, recorder queue full 1", "motor drivers refused: checksum 2"]


def test_recording_everything_of_a_big_fleet_says_how_to_record_less(tmp_path: Path, capsys) -> None:
    """1,000 robots recorded in full are about 80 MB and 24 s of work a simulated second (docs/scenarios.md)."""
    lattice = str(SCENARIOS / "lattice.toml")
    assert main(["sim", lattice, "--set", "formation.lattice.count=100", "--set", "duration=0.01", "-o",
                 str(tmp_path / "all"), "-q", "--no-plots"]) == 0
    err = capsys.readouterr().err
    assert "--record truth --record-every 20 keeps" in err and "point cloud" in err
    from formation.tools.cli.sim import big_fleet_note

    assert big_fleet_note(99) is None and "--record-every 20 keeps" in big_fleet_note(9_999)
    assert "--record-every 200 keeps" in big_fleet_note(10_000)  # 100,000 robots: 4 MB a truth
    for extra in (["--record", "truth"], ["--set", "formation.lattice.count=99"]):
        assert main(["sim", lattice, "--set", "duration=0.01", "-o", str(tmp_path / extra[-1]), "-q",
                     "--no-plots", *extra]) == 0
        assert "note: recording every" not in capsys.readouterr().err, extra
