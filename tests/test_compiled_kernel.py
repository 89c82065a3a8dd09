"""The compiled control law (agent.compiled): built once per cache, loaded without numba, JIT where it cannot be built."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

# One control step of robot 1 of the formation scenario; prints how the kernel was had and a force.
STEP = """
import sys
from formation.agent import controller
from formation.agent.program import RobotProgram
from formation.bus.scenario import load_scenario
from formation.bus.wire import perception_messages
from formation.plant.world import World
sc = load_scenario("{root}/scenarios/formation.toml")
world = World(sc)
cmd = RobotProgram(sc, 1).step(perception_messages(0, 0.0, world.sense())[0])
kind = "jit" if type(controller._kernel).__name__ == "SimpleNamespace" else "aot"
print(kind, "numba" in sys.modules, repr(cmd.f1))
"""
ROOT = Path(__file__).resolve().parent.parent


def _step(cache: Path, **env: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", STEP.format(root=ROOT)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "FORMATION_CACHE_DIR": str(cache), **env})


def _done(p: subprocess.Popen) -> tuple[list[str], str]:
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    return out.split(), err


def test_processes_started_together_build_the_module_once_and_later_ones_load_it_without_numba(
        tmp_path: Path) -> None:
    first = [_step(tmp_path) for _ in range(2)]
    results = [_done(p) for p in first]
    assert sum("compiling the control kernel once" in err for _, err in results) == 1  # the other waited
    assert [r[0][0] for r in results] == ["aot", "aot"]
    assert len(list((tmp_path / "kernel").glob("formation_kernel_*.so"))) == 1
    (kind, numba_loaded, f1), err = _done(_step(tmp_path))
    assert (kind, numba_loaded, err) == ("aot", "False", "")
    (jit, _, jit_f1), _ = _done(_step(tmp_path, FORMATION_KERNEL="jit"))
    assert jit == "jit" and jit_f1 == f1  # the same law, the same bits


def test_a_cache_that_cannot_be_written_gives_the_jit_and_says_why(tmp_path: Path) -> None:
    blocked = tmp_path / "a-file"
    blocked.write_text("not a directory\n")
    (kind, numba_loaded, _), err = _done(_step(blocked / "cache"))
    assert (kind, numba_loaded) == ("jit", "True")
    assert "the control kernel could not be built into" in err and "JIT" in err


def test_without_a_compiler_the_jit_runs_and_only_the_first_process_says_why(tmp_path: Path) -> None:
    (kind, _, f1), err = _done(_step(tmp_path, CC="/nonexistent/cc"))
    assert kind == "jit" and "no C compiler (/nonexistent/cc)" in err and "delete" in err
    (kind, _, again), err = _done(_step(tmp_path, CC="/nonexistent/cc"))
    assert (kind, again, err) == ("jit", f1, "")


def _copy_of_the_built_module(cache: Path) -> None:
    """The module this machine's default cache holds (the suite's first runs built it) copied into ``cache``, if any:
    one build less; else the first step builds it there."""
    from formation.agent import compiled

    built = compiled.module_path()
    if built.is_file() and compiled._intact(built):
        (cache / "kernel").mkdir(parents=True)
        for src in (built, compiled._digest_path(built)):
            shutil.copyfile(src, cache / "kernel" / src.name)


def test_a_damaged_module_in_the_cache_is_built_again_not_loaded(tmp_path: Path) -> None:
    _copy_of_the_built_module(tmp_path)
    (_, _, f1), _ = _done(_step(tmp_path))  # loads the copy, or builds it
    module = next((tmp_path / "kernel").glob("formation_kernel_*.so"))
    module.write_bytes(module.read_bytes()[:1000])  # cut short, as a full disk leaves a file: loading it crashes
    (kind, _, again), err = _done(_step(tmp_path))
    assert (kind, again) == ("aot", f1) and "compiling the control kernel once" in err
