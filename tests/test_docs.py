"""Every command shown in README.md and docs/*.md works, so none goes stale.

The commands are the fenced ``sh`` blocks of those files, split at ``&&``, ``;`` and ``&``.
Each one is either run here for real, in document order in one working directory (with
shorter runs: ``--set duration=...``, free ports for the documented ones), or named in
:data:`ELSEWHERE` with the test that runs it (it needs containers, user-mode Linux,
network namespaces, a Dask cluster, a Foxglove client or minutes); that test must exist.
Every ``formation`` command is also parsed by the real command line, in the quick loop.
"""

from __future__ import annotations

import ast
import fnmatch
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from formation.tools.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_BLOCK = re.compile(r"^```sh\n(.*?)^```", re.S | re.M)
_SPLIT = re.compile(r"\s(?:&&|;|&)(?:\s|$)|;\s")

VXCAN_TEST = "tests/test_vcan.py::test_the_vxcan_recipe_joins_a_namespace_of_its_own_to_vcan0"
# Commands run by another test (fnmatch patterns on the command as written, first match wins).
ELSEWHERE: list[tuple[str, str]] = [
    ("python3 -m venv .venv", ".ci/run"),
    (".venv/bin/pip install *", ".ci/run"),
    (".venv/bin/python -m pytest", ".ci/run"),
    (".venv/bin/python -m pytest -m *", "tests/test_docs.py::test_the_quick_loop_is_a_marker_of_its_own"),
    ("formation run * --fault *", "tests/test_process_faults.py::test_a_killed_agent_is_restarted_and_rejoins_lockstep"),
    ("formation run * --can socketcan:*", "tests/test_vcan.py::test_lockstep_run_on_vcan0_equals_sim"),
    ("formation replay * --foxglove*", "tests/test_foxglove_ws.py::test_replay_into_the_app_timeline"),
    ("formation run * --live*", "tests/test_foxglove_ws.py::test_live_view_of_a_running_fleet"),
    ("formation live *", "tests/test_foxglove_ws.py::test_formation_live_attaches_to_a_running_fleet"),
    ("formation replay * --loop*", "tests/test_replay.py::test_bounded_loop_repeats_and_forever_stops"),
    ("formation replay * --connect * --topics *", "tests/test_replay.py::test_filters_select_exactly_the_expected_messages"),
    ("formation replay * --can socketcan:*", "tests/test_replay.py::test_can_frames_arrive_with_the_recorded_ids_and_decode_through_the_dbc"),
    ("formation * --zenoh-config *", "tests/test_security.py::test_agent_reaches_only_its_own_keys"),
    ("formation plant * --run bench1 *", "tests/test_hosts.py::test_lockstep_across_hosts_equals_sim"),
    ("formation agent * --run bench1 *", "tests/test_hosts.py::test_lockstep_across_hosts_equals_sim"),
    ("formation record --run bench1 *", "tests/test_hosts.py::test_lockstep_across_hosts_equals_sim"),
    ("python -m formation.tools.launch.netns *", "tests/test_hosts.py::test_hosts_clean_up_after_an_exception_and_on_sigterm"),
    ("ip netns exec *", "tests/test_hosts.py::test_lockstep_across_hosts_equals_sim"),
    ("ip -n * link set dev eth0 *", "tests/test_hosts.py::test_link_cut_realtime_safe_stop_watchdog_and_resume"),
    ("sleep 1", "tests/test_hosts.py::test_link_cut_realtime_safe_stop_watchdog_and_resume"),
    ("docker build *", "tests/test_containers.py::test_compose_lockstep_equals_sim"),
    ("pip wheel *", "tests/test_containers.py::test_compose_lockstep_equals_sim"),
    ("docker-compose *", "tests/test_containers.py::test_compose_lockstep_equals_sim"),
    ("FORMATION_SCENARIO=* docker-compose *", "tests/test_containers.py::test_compose_lockstep_equals_sim"),
    ("formation report runs/compose", "tests/test_containers.py::test_compose_lockstep_equals_sim"),
    ("formation compose *", "tests/test_containers.py::test_compose_file_is_what_formation_compose_makes"),
    ("formation run * --spawn container*", "tests/test_containers.py::test_spawn_container_equals_sim_and_leaves_nothing"),
    ("formation bench*", "tests/test_bench.py::test_bench_scale_quick_writes_figures_with_baselines"),
    ("python -m formation.tools.bench _markdown *", "tests/test_bench.py::test_bench_scale_quick_writes_figures_with_baselines"),
    ("formation soak*", "tests/test_soak.py::test_a_short_soak_writes_its_samples_verdict_and_figure"),
    ("formation sweep * --scheduler *", "tests/test_sweep.py::test_dask_sweep_equals_in_process"),
    ("dask scheduler *", "tests/test_sweep.py::test_dask_sweep_equals_in_process"),
    ("dask worker *", "tests/test_sweep.py::test_dask_sweep_equals_in_process"),
    # docs/hosts-and-containers.md, a container's own vxcan end of the host's vcan0: inside user-mode Linux, a process
    # in a network namespace of its own standing in for the container (this machine kind's kernel has no CAN).
    ("modprobe vxcan*", VXCAN_TEST),
    ("modprobe can-gw *", VXCAN_TEST),
    ("pid=$(docker inspect *", VXCAN_TEST),
    ("ip link add vxcan-* type vxcan *", VXCAN_TEST),
    ("ip link set vxcan-* up", VXCAN_TEST),
    ("nsenter -t $pid -n ip link set vcan0 up", VXCAN_TEST),
    ("cangw *", VXCAN_TEST),
]
NOT_RUN = "not run: "
# A documented exit status other than 0.
EXIT: list[tuple[str, int]] = [("formation verify * --set gains.k_p=3", 1)]
# Placeholders of the documents and what stands for them here.
PLACEHOLDERS = {"runs/<run directory>": "runs/c", "PLANT_HOST": "127.0.0.1"}
DURATION = {"sim": "0.5", "run": "0.5", "sweep": "1"}  # s of run time instead of the scenario's


@dataclass(frozen=True)
class Command:
    """One command of a document's ``sh`` block."""

    file: str
    line: int
    text: str

    def where(self) -> str:
        return f"{self.file}:{self.line}: {self.text}"


def doc_commands() -> list[Command]:
    """Every command of every ``sh`` block, in document order (README first)."""
    out = []
    for path in DOC_FILES:
        text = path.read_text()
        for block in _BLOCK.finditer(text):
            first = text.count("\n", 0, block.start(1)) + 1
            logical: list[tuple[int, str]] = []
            for k, raw in enumerate(block.group(1).splitlines()):
                if logical and logical[-1][1].endswith("\\"):
                    logical[-1] = (logical[-1][0], logical[-1][1][:-1] + " " + raw.strip())
                else:
                    logical.append((first + k, raw))
            for line, cmd in logical:
                cmd = _strip_comment(cmd)
                for part in _SPLIT.split(cmd):
                    if part.strip():
                        out.append(Command(str(path.relative_to(ROOT)), line, " ".join(part.split())))
    return out


def _strip_comment(line: str) -> str:
    """The line without a trailing ``# ...`` (one outside quotes, after a space)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def _normal(text: str) -> str:
    """The command as this test reads it: no venv prefix, placeholders filled in."""
    text = re.sub(r"(^|\s)\.venv/bin/formation\b", r"\1formation", text)
    for old, new in PLACEHOLDERS.items():
        text = text.replace(old, new)
    return text


def elsewhere(cmd: Command) -> str | None:
    """The test that runs ``cmd`` (or why nothing does), None if this file runs it."""
    for pattern, where in ELSEWHERE:
        if fnmatch.fnmatchcase(cmd.text, pattern) or fnmatch.fnmatchcase(_normal(cmd.text), pattern):
            return where
    return None


def _defines(where: str) -> bool:
    """Whether ``tests/x.py::name`` names a test function that exists (or ``.ci/run`` the test command)."""
    if where == ".ci/run":
        return True
    path, name = where.split("::")
    tree = ast.parse((ROOT / path).read_text())
    return any(isinstance(n, ast.FunctionDef) and n.name == name for n in tree.body)


COMMANDS = doc_commands()


def test_the_documents_show_commands_and_this_test_finds_them() -> None:
    files = {c.file for c in COMMANDS}
    assert {"README.md", "docs/recording.md", "docs/sweeps.md", "docs/bench.md"} <= files
    texts = [c.text for c in COMMANDS]
    assert "formation sim scenarios/obstacle.toml -o runs/c" in texts
    assert "formation compare runs/c runs/d --tolerance 0" in texts  # split from the line before, comments gone
    tour = [c for c in COMMANDS if c.file == "README.md" and elsewhere(c) is None]
    assert len(tour) >= 12


def test_every_command_is_run_here_or_by_a_named_test() -> None:
    missing = [f"{c.where()} -> {w}" for c in COMMANDS if (w := elsewhere(c)) and not w.startswith(NOT_RUN)
               and not _defines(w)]
    assert not missing, "named tests that do not exist:\n" + "\n".join(missing)
    strangers = [c.where() for c in COMMANDS if elsewhere(c) is None and not _normal(c.text).startswith("formation ")]
    assert not strangers, "commands neither run here nor by a named test (add them to ELSEWHERE):\n" + \
        "\n".join(strangers)
    ci = (ROOT / ".ci" / "run").read_text()
    test_command = next(c for c in COMMANDS if ".venv/bin/python -m pytest" == c.text)
    assert "&& " + test_command.text in ci  # the README's test command, verbatim


def test_every_formation_command_parses() -> None:
    """Options renamed or removed show up here, in the quick loop, before any run."""
    parser = build_parser()
    bad = []
    for c in COMMANDS:
        argv = shlex.split(_normal(c.text))
        while argv and re.match(r"^[A-Z_]+=", argv[0]):
            argv = argv[1:]
        if argv[:3] == ["ip", "netns", "exec"]:
            argv = [os.path.basename(a) if a.endswith("/formation") else a for a in argv[4:]]
        if not argv or argv[0] != "formation":
            continue
        try:
            parser.parse_args(argv[1:])
        except SystemExit:
            bad.append(c.where())
    assert not bad, "documented commands the command line refuses:\n" + "\n".join(bad)


def test_the_quick_loop_is_a_marker_of_its_own(pytestconfig: pytest.Config) -> None:
    """``pytest -m "not slow"``: the marker is registered, and the process tests carry it."""
    assert any(m.startswith("slow:") for m in pytestconfig.getini("markers"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _runnable(text: str, ports: dict[str, str]) -> list[str]:
    """The argv that runs a documented command here: shorter runs, free ports."""
    text = _normal(text)
    for port in re.findall(r"tcp/127\.0\.0\.1:(\d+)", text):
        ports.setdefault(port, str(_free_port()))
        text = text.replace(f"127.0.0.1:{port}", f"127.0.0.1:{ports[port]}")
    argv = shlex.split(text)
    if argv[1] in DURATION:
        argv += ["--set", f"duration={DURATION[argv[1]]}"]
    if argv[1] == "sweep":  # 20 seeds say as much of the command as 1,000
        argv = [re.sub(r"^(\d+)-\d+$", lambda m: f"{m[1]}-{int(m[1]) + 19}", a) for a in argv]
    if argv[1] in ("sim", "sweep"):
        argv += ["-q"]
    exe = shutil.which("formation") or str(Path(sys.executable).parent / "formation")
    return [exe, *argv[1:]]


# The README's tour and the recording guide build on each other's runs (runs/c, runs/d): one chain, one directory.
TOUR = ("README.md", "docs/recording.md")


def _run_in_order(tmp_path: Path, commands: list[Command]) -> int:
    """Run ``commands`` in order in ``tmp_path`` (scenarios/ and docs/ linked in); how many ran. Fails naming each
    command that exited otherwise than documented."""
    for name in ("scenarios", "docs"):
        (tmp_path / name).symlink_to(ROOT / name)
    ports: dict[str, str] = {}
    env = {**os.environ, "COLUMNS": "160"}
    failed = []
    ran = 0
    for c in commands:
        if elsewhere(c) is not None:
            continue
        want = next((code for pattern, code in EXIT if fnmatch.fnmatchcase(_normal(c.text), pattern)), 0)
        argv = _runnable(c.text, ports)
        r = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        ran += 1
        if r.returncode != want:
            failed.append(f"{c.where()}\n  ran {shlex.join(argv[1:])}: exit {r.returncode}, "
                          f"want {want}\n  {(r.stderr or r.stdout).strip()[-800:]}")
    assert not failed, "\n".join(failed)
    return ran


@pytest.mark.distributed
def test_every_command_of_the_tour_runs(tmp_path: Path) -> None:
    """The README's tour and the recording guide's commands, in order, in one directory."""
    ran = _run_in_order(tmp_path, [c for c in COMMANDS if c.file in TOUR])
    assert ran >= 20
    # What the tour says it makes, it made.
    for made in ("runs/c/run.mcap", "runs/c/report.json", "runs/c/plots/trajectories.png", "runs/d/run.mcap",
                 "runs/d/frames.log", "runs/d/figs/trajectories.png", "runs/diff.png"):
        assert (tmp_path / made).exists(), made


@pytest.mark.distributed
class TestTheOtherDocuments:
    """A class of its own, so that pytest-xdist's loadscope gives it to the other worker than the tour."""

    def test_every_command_runs(self, tmp_path: Path) -> None:
        """Every other document's commands, in document order, in one directory (none builds on the tour's runs)."""
        ran = _run_in_order(tmp_path, [c for c in COMMANDS if c.file not in TOUR])
        assert ran >= 8
        assert (tmp_path / "creds/plant.json5").exists()


def test_every_link_and_named_document_exists() -> None:
    """Markdown links resolve from the file they are in; every ``docs/<name>.md`` named anywhere is there."""
    missing = []
    for path in DOC_FILES:
        text = path.read_text()
        for target in re.findall(r"\]\(([^)#\s]+)\)", text):
            if not re.match(r"^[a-z]+:", target) and not (path.parent / target).exists():
                missing.append(f"{path.relative_to(ROOT)}: link {target}")
        for name in re.findall(r"\bdocs/[\w.-]+\.(?:md|png|json)\b", text):
            if not (ROOT / name).exists():
                missing.append(f"{path.relative_to(ROOT)}: {name}")
    assert not missing, "\n".join(missing)
