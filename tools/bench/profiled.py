"""``python -m formation.tools.bench.profiled OUT TARGETS ARGS...``: ``formation ARGS`` in this process with the
methods TARGETS under cProfile, the statistics written to OUT (the bench's profiled run).

Its own entry point, not one of the helpers of ``python -m formation.tools.bench``: it runs the
command line, and the command line runs the bench, so no other bench module imports it (no
import circle).
"""

import sys
import threading
from collections.abc import Callable

from ..cli import main


def resolve(target: str) -> tuple[type, str]:
    """The class and method name of a target ``module:Class.method`` (AttributeError if it has no such class)."""
    import importlib

    module, _, qual = target.partition(":")
    cls_name, _, meth = qual.partition(".")
    return getattr(importlib.import_module(module), cls_name), meth


def profiled(out: str, targets: str, args: list[str]) -> int:
    """Run ``formation ARGS`` with the methods ``targets`` ("module:Class.method,...") under cProfile.

    Each thread gets its own profiler, on only while one of the targets runs, so the listing
    is the steady-state work of the process and not its imports and DBC parsing.
    """
    import cProfile
    import pstats

    local = threading.local()
    profiles: list[cProfile.Profile] = []
    lock = threading.Lock()

    def wrap(fn: Callable) -> Callable:
        def inner(*a, **kw):
            if getattr(local, "on", False):
                return fn(*a, **kw)
            prof = getattr(local, "prof", None)
            if prof is None:
                prof = local.prof = cProfile.Profile()
                with lock:
                    profiles.append(prof)
            local.on = True
            prof.enable()
            try:
                return fn(*a, **kw)
            finally:
                prof.disable()
                local.on = False
        return inner

    for target in targets.split(","):
        cls, meth = resolve(target)
        setattr(cls, meth, wrap(getattr(cls, meth)))

    try:
        return main(args)
    finally:
        with lock:
            if profiles:
                pstats.Stats(*profiles).dump_stats(out)


if __name__ == "__main__":
    sys.exit(profiled(sys.argv[1], sys.argv[2], sys.argv[3:]))
