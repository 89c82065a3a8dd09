"""``formation sim`` of many seeds at once: one batch of independent worlds, a report per seed without a file.

The loop is :func:`formation.tools.sim.run_sim`'s (sense, control law, CAN quantization,
motor drivers, integration) over :class:`formation.plant.worlds.Worlds`; each world's
series is what ``formation sim`` of its seed records (truth, saturation flags, contacts), so
its report is the one ``formation sim`` + ``formation report`` give, bit for bit, without
writing or reading a recording.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import msgspec
import numpy as np

from ...agent.controller import ControllerConfig, ControllerState, control_step, load_kernel
from ...bus import schemas
from ...bus.can_frames import quantize_force
from ...bus.scenario import Scenario
from ...bus.wire import contact_list
from ...plant.worlds import Worlds
from ..logs.metrics import Report, compute_report
from ..logs.timeseries import RunSeries

ProgressFn = Callable[[int], None]
PROGRESS_EVERY = 100  # steps between progress calls


def run_worlds(sc: Scenario, seeds: Sequence[int], progress: ProgressFn | None = None) -> list[RunSeries]:
    """Run ``sc`` from each seed's start to its end, all at once; the run series of each seed, in order.

    ``progress(steps)`` is called every PROGRESS_EVERY steps with the steps done since the last call.
    """
    worlds = Worlds(sc, seeds)
    w, n, steps = worlds.count, worlds.n, sc.steps
    cfg = ControllerConfig.from_scenario(sc).tiled(w)
    mem = ControllerState.initial(w * n)
    load_kernel()
    shape = (steps + 1, w, n)
    cols = {name: np.empty(shape) for name in ("x", "y", "theta", "v", "omega", "f1", "f2")}
    saturated = np.empty(shape, dtype=bool)
    hits: list[dict[int, list[schemas.Contact]]] = [{} for _ in range(w)]
    done = 0
    for k in range(steps + 1):
        p = worlds.sense()
        out, mem = control_step(cfg, mem, p)
        f1, f2 = worlds.apply_commands(quantize_force(out.f1), quantize_force(out.f2))
        state = worlds.state.reshape(w, n, 5)
        for c, name in enumerate(("x", "y", "theta", "v", "omega")):
            cols[name][k] = state[:, :, c]
        cols["f1"][k], cols["f2"][k] = f1.reshape(w, n), f2.reshape(w, n)
        saturated[k] = out.saturated.reshape(w, n)
        for world in np.flatnonzero(worlds.touching()).tolist():
            found = worlds.contacts(world)
            if found.count:
                hits[world][k] = contact_list(found)
        if k < steps:
            worlds.advance(f1, f2)
        if progress is not None and (k + 1) % PROGRESS_EVERY == 0:
            progress(k + 1 - done)
            done = k + 1
    if progress is not None and steps + 1 > done:
        progress(steps + 1 - done)
    step = np.arange(steps + 1)
    t = step * sc.dt
    none: list[schemas.Contact] = []
    return [RunSeries(scenario=msgspec.structs.replace(sc, seed=seed), step=step, t=t,
                      **{name: a[:, i] for name, a in cols.items()},  # views: no second copy of the chunk
                      contacts=[hits[i].get(k, none) for k in range(steps + 1)],
                      saturated=saturated[:, i])
            for i, seed in enumerate(worlds.seeds)]


def batch_reports(sc: Scenario, seeds: Sequence[int], progress: ProgressFn | None = None) -> list[Report]:
    """The report of each seed's run (what ``formation sim`` then ``formation report`` give), in seed order."""
    return [compute_report(s) for s in run_worlds(sc, seeds, progress)]
