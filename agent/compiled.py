"""The compiled kernels (agent.kernel: the control law; plant.kernel: dynamics and sensing; agent.trig: their
sine, cosine and arctangent) ahead of time in one extension module, built once and cached.

A process loads the module like any extension, in milliseconds and without importing
numba (which alone takes 0.3 s, and its JIT another 0.5 s to load cached code: too much
for each of a fleet's agents at start-up). The first process that finds no module for
the kernel's source builds it with ``numba.pycc`` (about 15 s, said on stderr), under a
file lock, so that agents started together build it once; the launcher and ``formation
sim`` build it before anything starts. A module is loaded only if its bytes match the digest
written beside it when it was built (a cut file would crash the loader): else it is built
again. Where it cannot be built (no C compiler, a numba without pycc, a cache that cannot
be written) the same functions run under numba's JIT instead, cached by numba, with a
warning, once: a marker file beside where the module would be sends later processes to
the JIT at once. The same source and the same arithmetic
(tests/test_control_reference.py runs both).

Every entry point releases the GIL while it runs (pycc has no option for it: the build sets
numba's ``release_gil`` flag, which ``nogil=True`` sets for the JIT), so that threads can run
kernels on parts of a fleet at once (tools.shards), and divides as numpy does (inf or NaN for a
zero divisor; ``error_model``), without a check per quotient.

``FORMATION_KERNEL=jit`` chooses the JIT; ``FORMATION_CACHE_DIR`` the cache (default
``$XDG_CACHE_HOME/formation`` or ``~/.cache/formation``).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib.util
import logging
import os
import platform
import shutil
import sys
import sysconfig
import tempfile
import time
import warnings
from collections.abc import Iterator
from importlib.metadata import version
from pathlib import Path
from types import ModuleType, SimpleNamespace

from . import controller

log = logging.getLogger("formation.kernel")
# The kernel modules (package-relative) and their entry points, all in one extension module.
KERNELS = {"..agent.trig": ("sin_cos", "arctan2"),
           "..agent.kernel": ("edge_errors", "pick_linked", "put_linked", "control", "law",
                               "wheels", "translation_first", "take_two"),
           "..plant.kernel": ("rk4", "quantize", "clip_forces", "drivers_apply", "drive", "moved_sq", "verlet_update",
                              "select", "band_count", "band_fill", "gather_rows", "grid_cells", "grid_count",
                              "grid_fill")}
ENTRY_POINTS = tuple(e for entries in KERNELS.values() for e in entries)
_SOURCES = (Path(__file__).with_name("kernel.py"), Path(__file__).with_name("trig.py"),
            Path(__file__).parent.parent / "plant" / "kernel.py")
# The module is built for this host's CPU (LLVM's "host": its vector width and tuning), so that agent.trig's
# passes run in its SIMD lanes: on this machine kind RK4 took 13 us for 1,000 robots so built, against 18 for
# any portable x86-64 target (x86-64-v3 or v4). The bits are the same for any target (no fused multiply-add;
# tests/test_trig.py), and the module's name has the CPU in it (cpu_key), so that a cache shared by machines of
# other CPUs holds a module for each.


class KernelBuildError(RuntimeError):
    """The ahead-of-time module could not be built or loaded; the message says why."""


def cache_dir() -> Path:
    """Where built modules are kept."""
    env = os.environ.get("FORMATION_CACHE_DIR")
    if env:
        return Path(env) / "kernel"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "formation" / "kernel"


@functools.cache  # the source and the installed versions do not change while a process runs
def module_name() -> str:
    """The module's name: a digest of the kernels' sources, their array layout and the toolchain that builds it."""
    h = hashlib.sha256()
    for source in _SOURCES:
        h.update(source.read_bytes())
    layout = [getattr(controller, k) for k in sorted(dir(controller)) if k.isupper() and not k.startswith("_")]
    h.update(repr(layout).encode())
    h.update(f"{sys.version}|{platform.machine()}|numba {version('numba')}|numpy {version('numpy')}".encode())
    h.update(b"release_gil error_model=numpy")  # modules built with other flags must not be loaded
    h.update(f"cpu={target_cpu()} {cpu_key()}".encode())
    return f"formation_kernel_{h.hexdigest()[:16]}"


@functools.cache
def cpu_key() -> str:
    """What identifies this host's CPU to LLVM's "host" (vendor, family, model and flags of /proc/cpuinfo); '' where
    that cannot be read, and the module is then built for the architecture's baseline."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read().split("\n\n", 1)[0]  # the first processor's block
    except OSError:
        return ""
    fields_ = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in text.splitlines() if ":" in line)}
    wanted = [fields_.get(k, "") for k in ("vendor_id", "cpu family", "model", "flags",  # x86
                                           "CPU implementer", "CPU part", "Features")]  # ARM
    return hashlib.sha256("|".join(wanted).encode()).hexdigest()[:12] if any(wanted) else ""


def target_cpu() -> str:
    """The CPU the module is built for: "host" where the CPU is known (cpu_key), else '' (LLVM's generic)."""
    return "host" if cpu_key() else ""


def module_path() -> Path:
    """The built module's file (whether or not it exists yet)."""
    return cache_dir() / (module_name() + sysconfig.get_config_var("EXT_SUFFIX"))


def _build(path: Path) -> None:
    """Compile every entry point of agent.kernel into the extension module ``path`` (atomically)."""
    compiler = (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()[0]  # as distutils picks
    if shutil.which(compiler) is None:  # known before numba spends seconds on the machine code
        raise KernelBuildError(f"no C compiler ({compiler}) to link the module")
    with warnings.catch_warnings():  # pycc's pending deprecation: agent.compiled falls back to the JIT without it
        warnings.simplefilter("ignore")
        import numba.pycc.compiler as pycc_compiler
        from numba.pycc import CC

    name = path.name.split(".")[0]
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".build-") as tmp:
        cc = CC(name)
        cc.output_dir = tmp
        cc.verbose = False
        cc.target_cpu = target_cpu()
        for kernel, entry in _entries():
            cc.export(entry, kernel.SIGNATURES[entry])(getattr(kernel, entry))
        with warnings.catch_warnings(), _flags(pycc_compiler):
            warnings.simplefilter("ignore")  # setuptools' own, about sys.path: nothing a user can act on
            cc.compile()
        built = Path(tmp) / path.name
        digest = Path(tmp) / "digest"
        digest.write_text(hashlib.sha256(built.read_bytes()).hexdigest())
        os.replace(built, path)
        os.replace(digest, _digest_path(path))  # last: a module without its digest is not loaded


@contextlib.contextmanager
def _flags(pycc_compiler: ModuleType) -> Iterator[None]:
    """pycc's compiler with the JIT's options (_load_jit): each exported function's wrapper lets the GIL go, and
    a quotient by zero is inf or NaN, as numpy's, not a check per division (which keeps loops from vectorizing)."""
    base = pycc_compiler.Flags

    class Flags(base):  # type: ignore[misc,valid-type]
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.release_gil = True
            self.error_model = "numpy"

    pycc_compiler.Flags = Flags
    try:
        yield
    finally:
        pycc_compiler.Flags = base


def _digest_path(path: Path) -> Path:
    return path.with_suffix(".sha256")


def _intact(path: Path) -> bool:
    """Whether ``path`` is the module as built: a damaged one (a full disk, a cut copy) would crash the loader."""
    try:
        return _digest_path(path).read_text() == hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return False


def build(path: Path | None = None) -> Path:
    """The built module's path, building it first (once, under a lock) if it is not there."""
    path = path or module_path()
    if _intact(path):
        return path
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.parent / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be building it: wait, then take its module
            if not _intact(path):  # missing, or damaged: built (again)
                t0 = time.monotonic()
                print(f"formation: compiling the control kernel once (numba, about 15 s) into {path.parent}",
                      file=sys.stderr, flush=True)
                _build(path)
                log.info("kernel: built %s in %.1f s", path.name, time.monotonic() - t0)
    except Exception as err:  # noqa: BLE001 - no compiler, no pycc, a read-only cache: the JIT runs the same code
        raise KernelBuildError(f"the control kernel could not be built into {path.parent}: "
                               f"{type(err).__name__}: {err}") from err
    return path


def _load_aot() -> ModuleType:
    path = build()
    spec = importlib.util.spec_from_file_location(path.name.split(".")[0], path)
    if spec is None or spec.loader is None:
        raise KernelBuildError(f"{path} is not a loadable module")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except (ImportError, OSError) as err:
        raise KernelBuildError(f"{path} does not load ({err}); delete it to build it again") from err
    return module


def _entries() -> list[tuple[ModuleType, str]]:
    """(kernel module, entry point name) of every entry point (importing the kernels imports numba)."""
    return [(importlib.import_module(module, __package__), entry)
            for module, entries in KERNELS.items() for entry in entries]


def _load_jit() -> SimpleNamespace:
    """The entry points under numba's JIT, cached where numba would (beside the sources, or NUMBA_CACHE_DIR), in a
    directory named as the module would be: numba keys its cache by the entry point's own file, and would load
    stale code after a change to a helper in another (agent.trig)."""
    from numba import config, njit

    saved = config.CACHE_DIR
    config.CACHE_DIR = str(Path(saved or Path(__file__).with_name("__pycache__")) / module_name())  # read per function
    try:
        return SimpleNamespace(**{entry: njit(kernel.SIGNATURES[entry], cache=True, nogil=True, error_model="numpy")(
            getattr(kernel, entry)) for kernel, entry in _entries()})
    finally:
        config.CACHE_DIR = saved


def _jit_marker() -> Path:
    """Left where the module could not be built: later processes go to the JIT at once (delete it to retry)."""
    return module_path().with_suffix(".jit")


def _no_build(err: KernelBuildError) -> None:
    """Say why the JIT runs instead, once per machine: the marker keeps later processes from trying again."""
    marker = _jit_marker()
    log.warning("%s; the JIT runs the same code instead (0.8 s more to start each process; delete %s to try "
                "building again)", err, marker)
    try:
        marker.write_text(f"{err}\n")
    except OSError:
        pass


def prepare() -> None:
    """Have the kernel ready before a run's processes start: built ahead of time, or else in the JIT's cache."""
    try:
        build()
    except KernelBuildError as err:
        _no_build(err)
        _load_jit()


def load() -> ModuleType | SimpleNamespace:
    """The kernel's entry points: the ahead-of-time module, or the JIT's where that cannot be had."""
    if os.environ.get("FORMATION_KERNEL", "aot") != "jit" and not _jit_marker().exists():
        try:
            return _load_aot()
        except KernelBuildError as err:
            _no_build(err)
    return _load_jit()
