"""Shared fixtures: the shipped scenarios and small scenario builders."""

from __future__ import annotations

import contextlib
import copy
import fcntl
import signal
import subprocess
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from formation.bus.scenario import Scenario, parse_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


@contextlib.contextmanager
def cache_lock(directory: Path) -> Iterator[Path]:
    """``directory`` (made if missing) held by this process alone, for filling a cache the workers share.

    Without it two xdist workers that found a cold cache filled it at once, and one removed the
    download the other was unpacking (a fresh machine's CI run: four errors in test_foxglove_app).
    """
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield directory
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def scenario_data(name: str) -> dict:
    """Plain data of a shipped scenario, to modify in a test."""
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def make_scenario(name: str, **changes: dict) -> Scenario:
    """A shipped scenario with some tables updated, e.g. robot={"force_limit": 1e3}."""
    data = copy.deepcopy(scenario_data(name))
    for table, values in changes.items():
        if isinstance(values, dict):
            data.setdefault(table, {}).update(values)
        else:
            data[table] = values
    return parse_scenario(data, f"{name}(modified)")


@pytest.fixture
def star() -> Scenario:
    """The Sec. V-A scenario as shipped."""
    return make_scenario("formation")


PAPER_SCENARIOS = ("formation", "flocking", "obstacle")


@pytest.fixture(scope="session")
def paper_sims(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``formation sim`` of the paper's three scenarios as shipped (report and plots), once per run.

    Read only: the experiments check them, the distributed tests compare their runs to them.
    The first worker to need them makes them, under a lock, in the run's directory that both
    workers share; the other waits and takes them (40 s of CPU, not twice).
    """
    from formation.tools.cli import main

    root = _shared_dir(request.config) or tmp_path_factory.getbasetemp()
    out = {name: root / f"paper-sim-{name}" for name in PAPER_SCENARIOS}
    with open(root / "paper-sims.lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for name, where in out.items():
            if not (where / "report.json").exists():
                assert main(["sim", str(SCENARIOS / f"{name}.toml"), "-o", str(where), "-q"]) == 0
    return out


@pytest.fixture(scope="module", params=["aot", "jit"])
def kernel(request: pytest.FixtureRequest):
    """The compiled kernels both ways agent.compiled can give them, put where every caller takes them."""
    from formation.agent import compiled, controller

    module = compiled._load_aot() if request.param == "aot" else compiled._load_jit()
    saved = controller._kernel
    controller._kernel = module
    yield module
    controller._kernel = saved


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """A Zenoh router (the plant's role in a run) on a free loopback port, for a test module's clients."""
    from formation.bus.session import open_session, router_options
    from formation.tools.launch.launcher import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(router_options(ep))
    try:
        yield ep
    finally:
        router.close()


def fleet_processes(launcher: subprocess.Popen, agents: int, deadline: float, run_dir: Path | None = None) -> list:
    """The processes of a ``formation run`` started as ``launcher``, once every one has started: the fork
    server, the plant, the recorder and each agent, by the names they take (what ps and top show).
    With ``run_dir``, once every agent's log also says it is running (mid-run, not at start-up)."""
    import psutil

    while run_dir is not None and not all(
            "-> running" in _text(run_dir / "logs" / f"agent-{i}.log") for i in range(1, agents + 1)):
        assert time.monotonic() < deadline and launcher.poll() is None, "not every agent is running"
        time.sleep(0.1)

    want = sorted(["forkserver", "plant", "recorder", *(f"agent-{i}" for i in range(1, agents + 1))])
    while True:
        names, procs = [], psutil.Process(launcher.pid).children(recursive=True)
        for p in procs:
            try:
                names.append(p.name())  # a child just forked has the fork server's name until it takes its own
            except psutil.NoSuchProcess:
                pass
        if sorted(names) == want:
            return procs
        assert time.monotonic() < deadline and launcher.poll() is None, f"not every process started: {names}"
        time.sleep(0.1)


def stop_and_read(proc: subprocess.Popen, timeout: float = 10.0) -> str:
    """SIGTERM a ``formation`` process started with text output piped, and its output once it has exited.

    Still there after ``timeout`` s, it fails the test with every Python thread's stack, which
    the process prints on SIGUSR1 (tools.launch.signals), instead of a bare timeout.
    """
    proc.terminate()
    try:
        return proc.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        proc.kill()
        out = proc.communicate()[0]
        pytest.fail(f"still running {timeout:.0f} s after SIGTERM; its output, then its threads' stacks:\n"
                    f"{out[-12000:]}", pytrace=False)


def _text(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


def leftover_children() -> list:
    """This test process's live children, except multiprocessing's resource tracker.

    ``formation sweep`` runs its pool with the spawn context, which starts the
    interpreter-wide resource tracker; it lives until the test process exits and is not a
    process of ours.
    """
    import psutil

    out = []
    for child in psutil.Process().children(recursive=True):
        try:
            if child.status() == psutil.STATUS_ZOMBIE or "multiprocessing.resource_tracker" in " ".join(child.cmdline()):
                continue
        except psutil.NoSuchProcess:
            continue
        out.append(child)
    return out


def pytest_configure(config: pytest.Config) -> None:
    """Register the markers used by the tests."""
    config.addinivalue_line(
        "markers", "vcan: needs a real SocketCAN vcan0; runs inside user-mode Linux "
        "(FORMATION_INSIDE_UML=1), started by tests/test_vcan.py on the host")
    config.addinivalue_line(
        "markers", "distributed: starts plant, recorder and agent processes (formation run); slow")
    config.addinivalue_line(
        "markers", "container: builds the project image and runs containers on a private dockerd "
        "(tests/test_containers.py); FORMATION_REQUIRE_CONTAINERS=1 makes it fail instead of skip")
    config.addinivalue_line(
        "markers", "quiet: timing-sensitive (realtime, deadlines, benches): runs after its module's other "
        "tests, with no other test beside it")
    config.addinivalue_line(
        "markers", "slow: more than ~5 s: starts processes, containers, a user-mode Linux kernel, or long "
        "simulations; `-m 'not slow'` is the quick loop (set in pytest_collection_modifyitems below)")


# --- the slow marker ---------------------------------------------------------------------------
# `pytest -m "not slow"` is the developers' quick loop; plain `pytest` (CI, the README) runs all.
# A test is slow when it carries one of these markers ...
SLOW_MARKERS = ("distributed", "vcan", "container")

# ... or is named here: "module::test" (every parameter of it), a full node id (that parameter
# only) or "module" (all of it). Each was measured at more than ~3 s with
# `pytest -m "not distributed and not vcan and not container" --durations=0` on a loaded
# 2-core machine (load average ~2.3); the times are call + setup there.
SLOW_TESTS = {
    # boots user-mode Linux and runs the vcan tests inside it
    "tests/test_vcan.py::test_socketcan_tests_pass_inside_uml",  # 245 s
    "tests/test_vcan.py::test_uml_timeout_kills_uml_and_cleans_up",  # 5.2 s
    # long fuzz and property runs
    "tests/test_fuzz.py",  # 42 s
    # a fork server (its imports) and the commands forked from it
    "tests/test_forkserver.py",  # 8 s
    "tests/test_can_frames.py::test_quantize_force_equals_the_cantools_round_trip_bit_for_bit",  # 6.1 s
    "tests/test_plant_bits.py::test_the_frozen_references_hold_on_a_cpu_without_avx512_too",  # 12 s
    # the paper's scenarios beyond the shared paper_sims (see SLOW_FIXTURES)
    "tests/test_experiments.py::test_local_minimum_is_reported",  # 4.7 s
    "tests/test_plant_bits.py::test_plant_loop_gives_the_reference_bits[lattice200]",  # 6.0 s
    "tests/test_lyapunov.py::test_without_the_force_quantization_v_b_never_climbs",  # 2.7-3.3 s
    # numba/AOT kernel builds in fresh processes
    "tests/test_compiled_kernel.py::test_a_damaged_module_in_the_cache_is_built_again_not_loaded",  # 27 s
    "tests/test_compiled_kernel.py::test_processes_started_together_build_the_module_once_and_later_ones_load_it_without_numba",  # 18 s
    "tests/test_compiled_kernel.py::test_without_a_compiler_the_jit_runs_and_only_the_first_process_says_why",  # 3.3 s
    # start plant, agent or recorder processes (not marked distributed)
    "tests/test_hostile.py::test_bad_tokens_in_realtime_do_not_crash_the_plant",  # 7.4 s
    "tests/test_hostile.py::test_sigterm_while_waiting_for_the_plant_is_a_clean_exit",  # 2 x 3.5 s
    "tests/test_hostile.py::test_an_agent_starved_by_garbage_safe_stops",  # 3.3 s
    "tests/test_hostile_scenarios.py::test_without_a_digest_only_the_plants_reply_is_taken",  # 6.5 s
    "tests/test_agent_process.py::test_agent_follows_safe_stops_and_resumes",  # 5.8 s
    "tests/test_agent_process.py::test_a_waiting_agent_starts_afresh_with_a_restarted_plant",  # 4.6 s
    "tests/test_plant_process.py::test_the_plant_stays_up_for_the_agents_enable_0_frames",  # 2 x 2.8 s
    "tests/test_security.py::test_clients_without_valid_credentials_cannot_join",  # 8.8 s
    # recordings: damaged files read by every reader, a 60 s recording replayed
    "tests/test_hostile_files.py::test_a_damaged_chunk_is_named_by_every_reader_and_recover_salvages_the_rest",  # 8 params, 35 s
    "tests/test_hostile_files.py::test_bit_flips_outside_the_chunks_are_named_and_recover_copies_the_rest",  # 6.5 s
    "tests/test_replay.py::test_rate_0_replays_a_60_s_recording_in_seconds",  # 13.5 s
    # bus throughput and timing
    "tests/test_zenoh_can.py::test_measure_throughput_and_round_trip",  # 7.8 s
    "tests/test_hostile_can.py::test_a_lying_send_time_is_clamped_and_the_frame_still_counts[0.0]",  # 5.0 s
    "tests/test_hostile_can.py::test_a_lying_send_time_is_clamped_and_the_frame_still_counts[-inf]",  # 5.0 s
    # sweeps: many simulations, a dask cluster
    "tests/test_sweep.py::test_dask_sweep_equals_in_process",  # 8.6 s
    "tests/test_sweep.py::test_sweep_cli_writes_summary_and_plots",  # 3.8 s
    "tests/test_sweep.py::test_batch_equals_formation_sim_of_each_seed",  # 3 params, 8.6 s
    "tests/test_sweep.py::test_sweep_batched_equals_per_seed_recorded",  # 2.9 s
}

# Fixtures whose setup alone takes more than ~5 s: every test using one (directly or through
# another fixture) is slow. "tests/conftest.py::name" is the shared fixture, for every module;
# "module::name" is that module's own fixture.
SLOW_FIXTURES = {
    "tests/conftest.py::paper_sims",  # 39 s (formation sim of V-A, V-B, V-C) + 12 s of analyses: 8 tests of test_experiments
    "tests/test_hostile.py::run",  # 13 s: a whole lockstep run under attack, for 6 tests
}


def _is_slow(item: pytest.Item) -> bool:
    if any(item.get_closest_marker(name) for name in SLOW_MARKERS):
        return True
    if _named(item, SLOW_TESTS):
        return True
    module = item.nodeid.partition("::")[0]
    for key in SLOW_FIXTURES:
        where, _, fixture = key.rpartition("::")
        if fixture in getattr(item, "fixturenames", ()) and (
                module == where or (where.endswith("/conftest.py") and module.startswith(where[:-len("conftest.py")]))):
            return True
    return False


# --- two workers, and the tests that want the machine to themselves ---------------------------
# The suite runs on two pytest-xdist workers (pyproject: -n 2 --dist loadscope), one per core
# of this machine kind, each taking whole modules: a module's fixtures are made once, its UML
# guests or its container engine are one at a time. A quiet test measures or asserts timing that load changes
# (realtime runs at 5 ms, deadlines of 2 s, benches): it holds the machine alone, through a
# reader-writer lock on files the workers share, which every other test holds shared.
# Names as in SLOW_TESTS.
QUIET_TESTS = {
    # Not only timing: beside the other worker's container build, a flocking run under SCHED_FIFO that kept its
    # deadlines (0.06 % missed) still took another way and did not reach the target (docs/testing.md).
    "tests/test_distributed.py::test_realtime_reaches_the_sim_outcome",
    "tests/test_distributed.py::test_realtime_runs_side_by_side_reach_the_sim_outcomes",
    "tests/test_bench.py::test_bench_lockstep_quick_measures_rate_cpu_and_start_up_against_the_bare_round_trip",
    "tests/test_bench.py::test_bench_live_quick_compares_realtime_with_and_without_a_live_view",
    "tests/test_process_faults.py::test_a_stopped_agent_is_noticed_through_its_lease_and_resumes",
    "tests/test_process_faults.py::test_sigterm_or_ctrl_c_ends_every_process_within_2_s_with_the_recording_finalized",
    "tests/test_process_faults.py::test_sigkill_of_the_launcher_leaves_no_orphan",
    # realtime runs whose assertions follow the clock: a safe stop within its watchdog, message counts
    "tests/test_faults_injection.py::test_zenoh_drop_for_half_a_second_in_realtime_means_a_safe_stop_and_back",
    "tests/test_hosts.py::test_link_cut_realtime_safe_stop_watchdog_and_resume",
    "tests/test_soak.py::test_a_short_soak_writes_its_samples_verdict_and_figure",
    "tests/test_foxglove_ws.py::test_live_view_of_a_running_fleet",
    "tests/test_foxglove_ws.py::test_formation_live_attaches_to_a_running_fleet",
    "tests/test_hostile.py::test_bad_tokens_in_realtime_do_not_crash_the_plant",
    "tests/test_hostile_can.py::test_every_driver_status_equals_the_truth_of_its_step_in_realtime",
}


def _named(item: pytest.Item, names: set[str]) -> bool:
    module, _, rest = item.nodeid.partition("::")
    return bool({item.nodeid, f"{module}::{rest.split('[')[0]}", module} & names)


# The modules that take longest, started first (--dist loadscope hands out whole modules in order).
LONG_MODULES = ("tests/test_containers.py", "tests/test_vcan.py", "tests/test_distributed.py", "tests/test_docs.py",
                "tests/test_hosts.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark slow and quiet tests (above); runs before -m selects. Then the order: the long modules
    first, so that one worker takes each at once, and the quiet tests of a module after its others
    (they wait for the machine)."""
    for item in items:
        if _is_slow(item):
            item.add_marker(pytest.mark.slow)
        if _named(item, QUIET_TESTS):
            item.add_marker(pytest.mark.quiet)

    def rank(item: pytest.Item) -> tuple[int, int]:
        module = item.nodeid.partition("::")[0]
        return (LONG_MODULES.index(module) if module in LONG_MODULES else len(LONG_MODULES),
                1 if item.get_closest_marker("quiet") else 0)

    items.sort(key=rank)


def _shared_dir(config: pytest.Config) -> Path | None:
    """The directory the workers of this run share (above each one's popen-gwN); None without xdist."""
    if not hasattr(config, "workerinput"):
        return None
    return config._tmp_path_factory.getbasetemp().parent


def _lock_files(config: pytest.Config) -> tuple[Path, Path] | None:
    """The reader-writer lock's two files, shared by the workers of this run; None without xdist."""
    where = _shared_dir(config)
    return None if where is None else (where / "quiet.turnstile", where / "quiet.machine")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """Around a test's setup, call and teardown: the machine shared, or alone for a quiet test.

    Writers first: a quiet test closes the turnstile, so no new test starts, then waits for the
    running ones; another test passes the turnstile (shared) before it takes the machine (shared).
    """
    files = _lock_files(item.config)
    if files is None:
        yield
        return
    turnstile, machine = (open(f, "a+") for f in files)
    try:
        if item.get_closest_marker("quiet"):
            fcntl.flock(turnstile, fcntl.LOCK_EX)
            fcntl.flock(machine, fcntl.LOCK_EX)
        else:
            fcntl.flock(turnstile, fcntl.LOCK_SH)
            fcntl.flock(machine, fcntl.LOCK_SH)
            fcntl.flock(turnstile, fcntl.LOCK_UN)
        yield
    finally:
        machine.close()
        turnstile.close()
