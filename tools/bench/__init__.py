"""``formation bench``: the performance suite, every figure next to a baseline measured in the same run.

The machines this runs on are small and shared, so an absolute figure says little on its
own; each one is measured together with a baseline of the same kind, in the same run, on
the same machine, and the ratio is the result. The items (``--only``):

- ``lockstep``: simulated steps/s of ``formation run --mode lockstep`` for N agents (the
  plant's PlantStats) against the bare round trip of the same transport: one Zenoh put
  fanned out to N subscriber processes, each answering with one message and one CAN frame
  (ZenohCanBus), no controller (:func:`bare_driver`, :func:`echo`). Three pairs of bare and
  runtime runs alternate per N (one with ``--quick``) and the figures are their medians: the
  bare round trip's own CPU per step moves by a quarter between runs here.
- ``realtime``: per-robot latency perception publish -> command receipt (p50/p99/max) and
  the share of missed 5 ms deadlines of ``--mode realtime`` runs, against the same bare
  round trip paced at 200 Hz.
- ``live``: missed deadlines of realtime runs of 5 agents with ``--live`` and a client
  subscribed to every channel, against the same runs without, alternating; the live view's
  CPU per step against the whole run's.
- ``recording``: messages/s the recorder sustains with nothing lost (a flood of numbered
  perceptions) against a bare subscriber that only counts them, and the recorder's CPU
  share during a realtime run with the largest N.
- ``scale``: ``formation sim`` of lattice formations of 100, 1,000 and 10,000 robots with
  a finite sensing radius, nothing recorded (``--sizes`` for others): steps/s and peak RSS,
  one subprocess per N, runs of 200 steps or more (they hold the Verlet rebuilds), against
  the compiled minimum pass over the same robots and edges (and the numpy pass before it);
  the exponent of cost in N; a cProfile excerpt of the largest N.
- ``can``: frames/s through the Zenoh CAN transport against python-can's ``virtual`` bus
  in the same process, through ``vcan`` inside user-mode Linux (optional), and the bus
  load of each configuration at 500 kbit/s and 1 Mbit/s.

One module per item (``lockstep`` with ``realtime``, ``live``, ``recording``, ``scale``,
``can``), what they share in ``common``. The helpers that run in subprocesses are
``python -m formation.tools.bench _scale|_can|_echo|_bare|_flood|_count ...`` (``__main__``);
each prints one JSON line. Zenoh sessions all go through
bus.session (loopback endpoints, no scouting, no gossip).
"""

from __future__ import annotations

from .can import CanBench, can_rate, codec_rate
from .common import (ITEMS, BenchBase, BenchOptions, Figure, ProgressFn, _median_by_key, bench_table, cpu_per_step,
                     markdown_table, parse_list, parse_only, write_bench)
from .live import LiveBench
from .lockstep import LockstepBench, bare_driver, echo
from .recording import RecordingBench, count, flood
from .scale import ScaleBench, scale_run


class Bench(LiveBench, RecordingBench, ScaleBench, CanBench):
    """Runs the selected items; each adds its figures; ``result()`` is bench.json."""


__all__ = ["ITEMS", "Bench", "BenchBase", "BenchOptions", "CanBench", "Figure", "LiveBench", "LockstepBench",
           "ProgressFn", "RecordingBench", "ScaleBench", "_median_by_key", "bare_driver", "bench_table", "can_rate",
           "codec_rate", "count", "cpu_per_step", "echo", "flood", "markdown_table", "parse_list", "parse_only",
           "scale_run", "write_bench"]
