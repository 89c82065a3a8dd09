"""The control law reproduces a frozen reference bit for bit: a batch of N and N agents of one.

``tests/data/control_reference.npz`` holds, for each case below, a digest per step of every
field of ControlOutput and ControllerState of the whole batch (values, dtypes and shapes),
and the full fields at a few steps. It was written by the control law of commit 804e6bc
(``python tests/test_control_reference.py --write``) and again when the kernels' sine, cosine
and arctangent became agent.trig's instead of libm's (issue 19; before that, the law with
libm's functions swapped back in still gave the old reference); rewriting it is for a
deliberate change of the law's arithmetic only, never to make a speed-up pass.

The world advances with the batch's wheel forces, so every step's perception is the same as
when the reference was written. Each agent runs its own RobotProgram on its wire Perception
(bus.wire.perception_batch), as a distributed agent does; stacked in robot order their fields
are the batch's bytes, so they hash to the same digests. Both ways of running the compiled
law (agent.compiled: the ahead-of-time module, numba's JIT) are checked.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np
import pytest

from formation.agent import compiled, controller
from formation.agent.controller import ControllerConfig, ControllerState, ControlOutput, control_step
from formation.agent.program import RobotProgram
from formation.bus.scenario import Scenario
from formation.bus.wire import perception_messages
from formation.plant.world import World

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import make_scenario  # noqa: E402

DATA = Path(__file__).resolve().parent / "data" / "control_reference.npz"
OUTPUT_FIELDS = ("force", "phi", "phi_held", "dphi", "ddphi", "e", "u", "tau", "f1", "f2", "saturated")
STATE_FIELDS = ("phi", "dphi", "ddphi", "tracking")

_STAR = [[3.772, 2.045, 2.527], [3.905, 0.323, -0.144], [2.429, 1.506, -0.437], [3.208, 0.698, 1.816],
         [3.487, 2.176, 3.042]]
_FILTERED = {"ddphi": "filtered", "dphi_filter": 0.02, "ddphi_filter": 0.03}

# name: (shipped scenario, tables to change, steps). Between them: dense d/K and lattice
# links (square and hex, the dense sensing path and the Verlet list of > 64 robots), a
# leader with a target (once at the leader's own position: a coincident edge), obstacle
# edges that repel, neighbours and obstacles coming into and going out of range,
# coincident robots, phi held and restarted, ddphi filtered or zero, both saturation
# modes with wheels clipped.
CASES: dict[str, tuple[str, dict, int]] = {
    "formation": ("formation", {}, 400),
    "formation_variant": ("formation", {
        "controller": {**_FILTERED, "saturation": "clip", "phi_hold_force": 0.3},
        "robot": {"force_limit": 3.0},
        "robots": [{"pose": [0.343, 0.947, -0.683]}, {"pose": [0.343, 0.947, 1.0]}, {"pose": [0.377, 1.733, -0.436]},
                   {"pose": [1.916, 0.639, 0.545]}, {"pose": [2.938, 0.455, 1.494]}],
    }, 300),
    "flocking": ("flocking", {}, 300),
    "flocking_variant": ("flocking", {
        "controller": {**_FILTERED, "phi_hold_force": 0.5},
        "robot": {"force_limit": 2.0},
        "target": {"position": _STAR[0][:2], "tolerance": 0.1},
    }, 300),
    "obstacle": ("obstacle", {}, 300),
    "obstacle_near": ("obstacle", {
        "robots": [{"pose": [x + 2.0, y + 3.2, th]} for x, y, th in _STAR],
        "obstacles": [{"center": [6.2, 6.2], "radius": 0.8}, {"center": [4.4, 6.6], "radius": 0.5}],
    }, 400),
    "obstacle_in_and_out_of_range": ("obstacle", {
        "robots": [{"pose": [x + 1.6, y + 2.8, th]} for x, y, th in _STAR],
        "sensing": {"radius": 0.9},
        "gains": {"K": 2.0, "K_target": 6.0, "K_obstacle": 2.0, "d_safe": 0.7, "k_v": 0.5, "k_p": 4.0, "k_d": 4.0},
    }, 600),
    "lattice5": ("lattice", {"formation": {"lattice": {"spacing": 1.0, "kind": "square", "count": 5}}}, 300),
    "lattice_hex9": ("lattice", {
        "formation": {"lattice": {"spacing": 1.0, "kind": "hex", "count": 9}, "leader": 1},
        "target": {"position": [4.0, 3.0]},
        "obstacles": [{"center": [1.5, 2.3], "radius": 0.4}],
        "controller": _FILTERED,
    }, 300),
    "lattice150": ("lattice", {"formation": {"lattice": {"spacing": 1.0, "kind": "square", "count": 150}}}, 150),
}
CHECKPOINTS = (0, 1, 100)  # steps whose full fields are stored too (and the last)


def scenario(name: str) -> Scenario:
    """The scenario of a case."""
    base, changes, _ = CASES[name]
    return make_scenario(base, **changes)


def fields(out: ControlOutput, mem: ControllerState) -> list[np.ndarray]:
    """Every field of one step's output and new state, in a fixed order."""
    return [getattr(out, f) for f in OUTPUT_FIELDS] + [getattr(mem, f) for f in STATE_FIELDS]


def field_names() -> list[str]:
    """Names of :func:`fields`."""
    return [f"out.{f}" for f in OUTPUT_FIELDS] + [f"mem.{f}" for f in STATE_FIELDS]


def digest(arrays: list[np.ndarray]) -> np.ndarray:
    """16 bytes of BLAKE2b over the dtype, shape and bytes of each array."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return np.frombuffer(h.digest(), dtype=np.uint8)


def run_batch(name: str, agents: bool):
    """Per step of a case: the batch's fields and, with ``agents``, each robot's program's fields stacked."""
    sc = scenario(name)
    steps = CASES[name][2]
    world = World(sc)
    cfg = ControllerConfig.from_scenario(sc)
    mem = ControllerState.initial(sc.n)
    programs = [RobotProgram(sc, i + 1) for i in range(sc.n)] if agents else []
    for k in range(steps):
        p = world.sense()
        out, mem = control_step(cfg, mem, p)
        batch = fields(out, mem)
        singles = None
        if agents:
            msgs = perception_messages(k, world.time, p)
            rows = [fields(prog.step(msg).output, prog.mem) for prog, msg in zip(programs, msgs)]
            singles = [np.concatenate(col) for col in zip(*rows)]
        yield k, batch, singles
        world.advance(*world.apply_commands(out.f1, out.f2))


def write(path: Path = DATA) -> None:
    """Write the reference of every case (with the code as it is: see the module docstring)."""
    data = {}
    for name, (_, _, steps) in CASES.items():
        digests = []
        for k, batch, singles in run_batch(name, agents=True):
            for f, a, b in zip(field_names(), batch, singles):
                assert a.tobytes() == b.tobytes() and a.dtype == b.dtype, (name, k, f)
            digests.append(digest(batch))
            if k in CHECKPOINTS or k == steps - 1:
                for f, a in zip(field_names(), batch):
                    data[f"{name}/{k}/{f}"] = a
        data[f"{name}/digests"] = np.stack(digests)
    path.parent.mkdir(exist_ok=True)
    np.savez_compressed(path, **data)


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(DATA) as z:
        return dict(z)


def _check(name: str, k: int, got: list[np.ndarray], ref: dict[str, np.ndarray], path: str) -> None:
    for f, a in zip(field_names(), got):
        stored = ref.get(f"{name}/{k}/{f}")
        if stored is not None:
            assert a.dtype == stored.dtype and a.shape == stored.shape, (name, path, k, f)
            assert a.tobytes() == stored.tobytes(), f"{name} ({path}) step {k}: {f} differs"
    assert np.array_equal(digest(got), ref[f"{name}/digests"][k]), f"{name} ({path}) step {k}: some field differs"


@pytest.fixture(scope="module", params=["aot", "jit"])
def kernel(request: pytest.FixtureRequest):
    """The compiled law both ways agent.compiled can give it: the ahead-of-time module and numba's JIT."""
    module = compiled._load_aot() if request.param == "aot" else compiled._load_jit()
    saved = controller._kernel
    controller._kernel = module
    yield request.param
    controller._kernel = saved


@pytest.mark.parametrize("name", list(CASES))
def test_control_law_reproduces_the_reference_bit_for_bit(name: str, reference: dict[str, np.ndarray],
                                                          kernel: str) -> None:
    steps = CASES[name][2]
    assert len(reference[f"{name}/digests"]) == steps
    for k, batch, singles in run_batch(name, agents=True):
        _check(name, k, batch, reference, f"batch of {len(batch[1])}")
        _check(name, k, singles, reference, "agents, batches of one")


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_control_reference.py --write  (rewrites the reference)")
    write()
