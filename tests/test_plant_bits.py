"""The plant's per-step functions give the same bits as a frozen reference of their output.

``tests/data/plant_bits.npz`` holds, for each case below, a 4-byte digest of every output of
every step of a plant loop (sensing, perception messages, motor drivers, contacts, truth,
status frames, RK4), and of a set of edge-case calls (NaN, inf, -0.0, coincident robots, no
robots). The loop is the plant's lockstep one, driven by a simple law in this file (not the
controller), with the CAN frames of misbehaving agents: silences past the watchdog, Enable=0,
forces beyond the limit, repeated, jumping and skipping alive counters, stale Steps, bad
checksums, short frames, frames of other IDs and second frames of a held step. Robots are
driven into each other and into the obstacle, and squeezed together, so contacts occur.

Any change to the bits of any array (dtype, shape, NaN payload and -0.0 included) or message
(its msgpack bytes) fails here, naming the case, step and output. The reference was made with
the plant code before its per-step overhead was cut, and written again when RK4's sine and
cosine became agent.trig's instead of libm's (with libm's swapped back in, the old reference
held); rewrite it only for an intended change of results: ``python tests/test_plant_bits.py --write``.
"""

from __future__ import annotations

import hashlib
import math
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from formation.bus import schemas
from formation.bus.can_frames import NODES, DriverStatus, Fault, WheelCommand, encode_command, encode_status
from formation.bus.scenario import read_scenario
from formation.bus.wire import perception_messages, truth_message
from formation.plant import contacts, dynamics, motor, sensing
from formation.plant.motor import DriverBank
from formation.plant.world import World

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data" / "plant_bits.npz"

# name: scenario, overrides, steps, step at which the robots are squeezed, how far the goals pull together
CASES: dict[str, tuple[str, list[str], int, int, float]] = {
    "formation": ("formation", [], 300, 120, 0.0),
    "obstacle": ("obstacle", [], 300, 150, 0.0),
    "flocking": ("flocking", [], 300, 200, 0.0),
    "lattice5": ("lattice", ["formation.lattice.count=5"], 300, 100, 0.0),
    "lattice20": ("lattice", ["formation.lattice.count=20"], 200, 80, 0.0),
    "lattice200": ("lattice", ["formation.lattice.count=200"], 300, 150, 0.75),
}
REJECTIONS = ("alive_repeat", "alive_jump", "alive_skip", "stale", "checksum", "dlc", "node", "not_command",
              "frame_type", "unknown_id")
FIELDS = ("sense_state", "sense_nb", "sense_nb_pos", "sense_ob", "sense_subset", "perceptions", "accept",
          "snapshot_forces", "snapshot_step_faults", "contacts_robot", "contacts_obstacle", "truth", "status",
          "bank", "apply_commands", "advance", "unsearched")


_CANON_NAN = False  # while True, every NaN of an array counts as one (edge cases with NaNs of both signs)
DEFAULT_NAN = -np.nan  # 0xFFF8000000000000: the NaN that x86 arithmetic makes (inf - inf, sin(inf))


def _bytes(x: object) -> bytes:
    """Every bit of an output: arrays with dtype and shape, messages as their msgpack, frames as on the wire."""
    if x is None:
        return b"None"
    if isinstance(x, np.ndarray):
        if _CANON_NAN and x.dtype.kind == "f":
            x = np.where(np.isnan(x), np.nan, x)
        return f"{x.dtype.str}{x.shape}".encode() + np.ascontiguousarray(x).tobytes()
    if isinstance(x, schemas.Message):
        return schemas.encode(x)
    if isinstance(x, list) and x and isinstance(x[0], schemas.Message):
        return b"".join(map(schemas.encode, x))
    if isinstance(x, can.Message):
        return repr((x.arbitration_id, x.is_extended_id, x.dlc, bytes(x.data))).encode()
    if isinstance(x, (list, tuple)):
        return b"[" + b",".join(_bytes(v) for v in x) + b"]"
    if isinstance(x, dict):
        return _bytes(sorted(x.items()))
    if isinstance(x, (bool, int, float, str)) or hasattr(x, "__dataclass_fields__"):
        return repr(x).encode() if not isinstance(x, float) else np.float64(x).tobytes()
    raise TypeError(type(x))


def _digest(*parts: object) -> int:
    return int.from_bytes(hashlib.blake2b(_bytes(list(parts)), digest_size=4).digest(), "little")


def _law(state: np.ndarray, goal: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Wheel forces that drive each robot towards its ``goal`` (every 7th step three times as hard)."""
    x, y, th, v, om = state.T
    dx, dy = goal[..., 0] - x, goal[..., 1] - y
    # libm's scalar functions, not numpy's: numpy's float64 SIMD arctan2, sin and cos (AVX-512 CPUs) give other
    # bits than on CPUs without it, and the reference is to be one for every machine. The plant's own calls are
    # what is compared, on whichever path numpy takes.
    err = np.array([math.atan2(b, a) for a, b in np.broadcast(dx, dy)]) - th
    dist = np.array([math.hypot(a, b) for a, b in np.broadcast(dx, dy)])
    u = 20.0 * dist * np.array([math.cos(e) for e in err]) - 4.0 * v
    tau = 8.0 * np.array([math.sin(e) for e in err]) - 2.0 * om
    f1, f2 = 0.5 * (u + tau / 0.5), 0.5 * (u - tau / 0.5)
    if k % 7 == 3:
        f1, f2 = 3.0 * f1, 3.0 * f2
    return f1, f2


def _frames(n: int, k: int, f1: np.ndarray, f2: np.ndarray, alive: list[int]) -> list[can.Message]:
    """The frames the agents send for step k: mostly good ones, some of every kind of bad."""
    out: list[can.Message] = []
    for r in range(n):
        c = (k + 7 * r) % 60
        if r % 3 == 0 and 40 <= c < 53:
            continue  # silent past the watchdog (10 steps)
        a, step, enable = (alive[r] + 1) % 16, k % 65536, not (r % 2 == 1 and 20 <= c < 25)
        if c == 30:
            a = alive[r]  # repeated
        elif c == 31:
            a = (alive[r] + 5) % 16  # jump
        elif c == 33:
            a = (alive[r] + 3) % 16  # skip of two
        elif c == 35:
            step = (k - 100) % 65536  # stale
        good = encode_command(WheelCommand(r + 1, float(f1[r]), float(f2[r]), step, a, enable))
        if c == 36:  # a corrupt copy first
            bad = can.Message(arbitration_id=good.arbitration_id, data=bytes([good.data[0] ^ 1]) + bytes(good.data[1:]),
                              is_extended_id=False, dlc=8)
            out.append(bad)
        if c == 37:  # a short one
            out.append(can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:7]),
                                   is_extended_id=False, dlc=7))
        if c == 39:  # other IDs: a node beyond the fleet, a status, an extended ID, an unknown ID
            if n < 64:
                out.append(encode_command(WheelCommand(n + 1, 1.0, 1.0, step, a, True)))
            out.append(encode_status(DriverStatus(r + 1, 1.0, -1.0, 3, 4)))
            out.append(can.Message(arbitration_id=good.arbitration_id, data=good.data, is_extended_id=True))
            out.append(can.Message(arbitration_id=0x7F0, data=good.data, is_extended_id=False))
        out.append(good)
        alive[r] = a
        if c == 38:  # a second frame of the held step, other forces
            alive[r] = (a + 1) % 16
            out.append(encode_command(WheelCommand(r + 1, -float(f2[r]), 2.0, step, alive[r], enable)))
    return out


def _squeeze(world: World, to: np.ndarray, factor: float) -> None:
    """Robots pulled close to ``to`` (overlaps), robot 1 onto robot 2, -0.0 in a state."""
    pos = world.state[:, :2]
    pos[:] = to + factor * (pos - to)
    if len(pos) > 2:
        pos[1] = pos[2]
    world.state[0, 3] = -0.0
    world.state[0, 4] = -0.0


def run_case(name: str) -> tuple[np.ndarray, set[str]]:
    """Digests (steps, fields) of the plant loop of a case, and what it went through (contacts, faults, ...)."""
    scenario, overrides, steps, squeeze_at, spread = CASES[name]
    sc, _ = read_scenario(ROOT / "scenarios" / f"{scenario}.toml", overrides)
    world = World(sc)
    nodes = min(sc.n, NODES)  # robots beyond a CAN bus's 64 nodes get the simulator's clipped forces
    bank = DriverBank(nodes, world.force_limit[:nodes], watchdog=0.05)
    alive = [0] * nodes
    out = np.zeros((steps, len(FIELDS)), dtype=np.uint32)
    seen: set[str] = set()
    last = None
    goal = world.obstacle_centers[0] if len(world.obstacle_centers) else None
    if spread:  # each robot pulled to a point of a smaller copy of the start (a few meet)
        middle = world.state[:, :2].mean(axis=0)
        goal = middle + spread * (world.state[:, :2] - middle)
    for k in range(steps):
        if k == squeeze_at:
            _squeeze(world, world.state[:, :2].mean(axis=0) if goal is None or spread else goal,
                     0.85 if spread else 0.2)
        now = t = world.time
        p = world.sense()
        msgs = perception_messages(k, t, p)
        same = None if last is None else (p.nb_owner is last.nb_owner, p.nb_robot is last.nb_robot)
        last = p
        sub = p.nb_subset
        target = world.state[:, :2].mean(axis=0) if goal is None else goal
        f1, f2 = _law(world.state, target, k)
        bank.held.clear()
        accepted = []
        for frame in _frames(nodes, k, f1, f2, alive):
            cmd = bank.accept(frame, now)
            accepted.append(cmd)
            if cmd is not None and cmd.enable and cmd.step == k % 65536:
                bank.held.add(cmd.node - 1)
        applied = bank.snapshot(now)
        later = bank.applied(now + 0.03)
        clipped = world.apply_commands(f1, f2)
        g1 = np.concatenate([applied.f1, clipped[0][nodes:]])
        g2 = np.concatenate([applied.f2, clipped[1][nodes:]])
        c = world.contacts()
        truth = truth_message(k, t, world.state, g1, g2, c)
        status = bank.status_frames(applied, k)
        pos = world.state[:, :2]
        plain = sensing.sense(world.state, world.sensing_radius, world.obstacle_centers, world.obstacle_radii)
        plain_c = contacts.detect(pos, world.radius, world.obstacle_centers, world.obstacle_radii)
        world.advance(g1, g2)
        seen |= {f"fault {f.name}" for f in Fault if (applied.faults & f).any()} | set(bank.counts)
        seen |= {"robot contact"} if len(c.robot_pairs) else set()
        seen |= {"obstacle contact"} if len(c.obstacle_pairs) else set()
        seen |= {"same pairs"} if same == (True, True) else set()
        row = [
            _digest(p.robots, p.state),
            _digest(p.nb_owner, p.nb_robot, same),
            _digest(p.nb_pos),
            _digest(p.ob_owner, p.ob_obstacle, p.ob_pos),
            _digest(None) if sub is None else _digest(sub.cand_owner, sub.cand_robot, sub.keep),
            _digest(msgs),
            _digest(accepted),
            _digest(applied.f1, applied.f2, g1, g2, *later),
            _digest(applied.step, applied.faults),
            _digest(c.robot_pairs, c.robot_depth, c.count),
            _digest(c.obstacle_pairs, c.obstacle_depth),
            _digest(truth),
            _digest(status),
            _digest(bank.events, bank.counts, bank.robot_counts, bank.alive, bank.step, bank.received,
                    bank.enable, bank.f1, bank.f2, bank.rejected_counts(), [bank.last_step(i) for i in range(nodes)]),
            _digest(*clipped),
            _digest(world.state, world.step_index),
            _digest(plain.robots, plain.state, plain.nb_owner, plain.nb_robot, plain.nb_pos, plain.ob_owner,
                    plain.ob_obstacle, plain.ob_pos, plain.nb_subset, plain_c.robot_pairs, plain_c.robot_depth,
                    plain_c.obstacle_pairs, plain_c.obstacle_depth),
        ]
        out[k] = row
    return out, seen


def _odd_states(n: int, nan: float, other: float) -> np.ndarray:
    """States with NaN, inf, -0.0, huge and tiny values among ordinary ones."""
    base = np.array([[0.3, -1.2, 2.9, 0.7, -0.4], [-0.0, 0.0, -0.0, -0.0, 0.0], [nan, 1.0, np.inf, 2.0, -np.inf],
                     [1e300, -1e-300, 1e6, -1e-6, 5e-324], [4.0, 4.0, -3.1, nan, 0.25],
                     [other, 0.5, other, nan, other], [2.0, other, 1.0, -np.inf, nan]])
    reps = -(-n // len(base))
    return (np.tile(base, (reps, 1))[:n] * (1.0 + 0.01 * np.arange(n))[:, None]).copy()


def edge_cases() -> np.ndarray:
    """Digests of the batch functions on odd inputs: NaN, inf, -0.0, coincident robots, 0 and 1 robots.

    First with the one NaN that arithmetic makes, bit for bit; then with NaNs of both signs,
    every NaN counted as one: where two different NaNs meet in one operation, which one numpy
    returns depends on its loop (array length, the element's place, in place or not), so
    their sign bit is no result of the plant's (its inputs are finite, so it never has two).
    """
    global _CANON_NAN
    out = []
    with np.errstate(all="ignore"):
        for nan, other, canon in ((DEFAULT_NAN, DEFAULT_NAN, False), (np.nan, -np.nan, True)):
            _CANON_NAN = canon
            try:
                for n in (0, 1, 2, 5, 9, 17, 20, 64, 65, 300):
                    out += _edge_case(n, nan, other)
            finally:
                _CANON_NAN = False
    return np.array(out, dtype=np.uint32)


def _edge_case(n: int, nan: float, other: float) -> list[int]:
    """Digests of the batch functions on odd inputs for n robots."""
    out = []
    s = _odd_states(n, nan, other)
    m, J, L = np.full(n, 1.5), np.full(n, 0.25), np.full(n, 0.5)
    f1 = np.resize(np.array([0.0, -0.0, nan, np.inf, 30.0, -25.0, 1.234, other, nan]), n)
    f2 = np.resize(np.array([-0.0, 1.0, -np.inf, 2.0, nan, 19.999, -20.0, nan, other]), n)
    lim = np.resize(np.array([20.0, 10.0, np.inf, 0.0, nan]), n)
    out.append(_digest(dynamics.step(s, f1, f2, 0.005, m, J, L), dynamics.step(s, f1, f2, 0.1, m, J, L),
                       *dynamics.body_forces(f1, f2, L), *motor.apply(f1, f2, lim)))
    # positions: a grid with coincident and touching robots, some at an obstacle's centre
    g = np.arange(n, dtype=float)
    pos = np.stack([np.floor(g / 9) * 0.15, (g % 9) * 0.2], axis=1)
    if n > 3:
        pos[3] = pos[2]
        pos[1] = [1.0, 1.0]
    state = np.concatenate([pos, s[:, 2:]], axis=1) if n else np.zeros((0, 5))
    state[np.isnan(state[:, :2]).any(axis=1), :2] = 0.0
    centers, radii = np.array([[1.0, 1.0], [-2.0, 0.5], [0.3, 0.3]]), np.array([0.5, 1.0, 0.0])
    rr = np.resize(np.array([0.1, 0.1, 0.12, 0.075]), n)
    for radius in (0.5, 2.0, np.inf):
        for cs, rs in ((centers, radii), (np.zeros((0, 2)), np.zeros(0))):
            p = sensing.sense(state, radius, cs, rs)
            search = sensing.NeighbourSearch(radius)
            q = sensing.sense(state, radius, cs, rs, search)
            out.append(_digest(p.robots, p.state, p.nb_owner, p.nb_robot, p.nb_pos, p.ob_owner, p.ob_obstacle,
                               p.ob_pos, q.nb_owner, q.nb_robot, q.nb_pos, q.ob_owner, q.ob_obstacle, q.ob_pos,
                               perception_messages(7, 0.035, q) if np.isfinite(q.state).all() else None))
        c = contacts.detect(pos, rr, centers, radii)
        out.append(_digest(c.robot_pairs, c.robot_depth, c.obstacle_pairs, c.obstacle_depth,
                           *sensing.close_pairs(pos, radius)))
    c0 = contacts.detect(pos, rr, np.zeros((0, 2)), np.zeros(0))
    proj = sensing.obstacle_projections(pos, centers, radii)
    out.append(_digest(c0.robot_pairs, c0.robot_depth, c0.obstacle_pairs, c0.obstacle_depth, *proj))
    finite = np.nan_to_num(state, nan=0.5, posinf=1.0, neginf=-1.0)
    out.append(_digest(truth_message(3, 0.015, finite, np.nan_to_num(f1), np.nan_to_num(f2), c)))
    if n:  # drivers at the watchdog's edge, disabled, clipped
        nodes = min(n, NODES)
        bank = DriverBank(nodes, np.nan_to_num(lim[:nodes], nan=5.0).clip(0, 30), watchdog=0.05)
        for i in range(nodes):
            bank.accept(encode_command(WheelCommand(i + 1, float(np.nan_to_num(f1[i], posinf=40.0)), -7.5, i,
                                                    i % 16, i % 4 != 1)), 0.001 * i)
        snaps = [bank.snapshot(now) for now in (0.0, 0.05, 0.05 + 0.001 * (nodes - 1), 0.0500001, 1.0)]
        frames = bank.status_frames(snaps[1], 4097)
        out.append(_digest(*[list(a) for a in snaps], frames, bank.events))
    return out


def _reference() -> dict[str, np.ndarray]:
    return {**{name: run_case(name)[0] for name in CASES}, "edge": edge_cases()}


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(DATA) as data:
        return {key: data[key] for key in data.files}


@pytest.mark.parametrize("name", list(CASES))
def test_plant_loop_gives_the_reference_bits(name: str, reference: dict[str, np.ndarray]) -> None:
    got, seen = run_case(name)
    want = reference[name]
    assert got.shape == want.shape
    bad = np.argwhere(got != want)
    assert not len(bad), f"{name}: first differences (step, output): " + ", ".join(
        f"({k}, {FIELDS[f]})" for k, f in bad[:8])
    # the loop went through what it is for
    wanted = {f"fault {f.name}" for f in Fault} | set(REJECTIONS) | {"robot contact"}
    wanted |= {"obstacle contact"} if name == "obstacle" else set()
    wanted |= {"same pairs"} if name == "lattice200" else set()
    wanted -= {"node"} if name == "lattice200" else set()  # 64 nodes: no ID beyond the fleet
    assert wanted <= seen, f"{name}: never {sorted(wanted - seen)}"


def test_edge_cases_give_the_reference_bits(reference: dict[str, np.ndarray]) -> None:
    got, want = edge_cases(), reference["edge"]
    assert got.shape == want.shape
    assert np.array_equal(got, want), f"edge cases differing: {np.flatnonzero(got != want).tolist()}"


NO_AVX512 = "X86_V4 AVX512_ICL AVX512_SPR"  # numpy's AVX-512 dispatch targets (numpy 2.x names)


def test_the_frozen_references_hold_on_a_cpu_without_avx512_too() -> None:
    """On an AVX-512 CPU numpy takes other SIMD paths for some float64 functions (arctan2, exp, log: other
    bits), so a reference written on one kind of CPU could fail on the other. The references are checked again
    here with numpy's AVX-512 dispatch turned off (on a CPU without it, the same run again)."""
    import os
    import subprocess

    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": NO_AVX512}
    probe = "from numpy._core._multiarray_umath import __cpu_features__ as f; print(f['X86_V4'], f['AVX512_ICL'])"
    assert subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True,
                          check=True).stdout.split() == ["False", "False"]
    out = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "-n", "0",
                          "tests/test_plant_bits.py", "tests/test_control_reference.py", "-k", "not avx512"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_plant_bits.py --write  (rewrites the reference)")
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **_reference())
    print(f"wrote {DATA} ({DATA.stat().st_size} bytes)")
