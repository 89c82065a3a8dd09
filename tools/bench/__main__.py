"""``python -m formation.tools.bench <helper> ...``: one measurement of a bench item in this process."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .can import can_rate, codec_rate
from .common import markdown_table, _plain
from .lockstep import bare_driver, echo
from .recording import count, flood
from .scale import scale_run


def _helper(argv: list[str]) -> int:
    """``python -m formation.tools.bench <helper> ...``: one measurement in this process, one JSON line out."""
    name, args = argv[0], argv[1:]
    if name == "_markdown":  # the table of a bench.json, for docs/bench.md
        sys.stdout.write(markdown_table(json.loads(Path(args[0]).read_text())))
        return 0
    if name == "_scale":
        out = scale_run(*(int(a) for a in args))
    elif name == "_can":
        out = can_rate(args[0], int(args[1]))
    elif name == "_codec":
        out = codec_rate(int(args[0]))
    elif name == "_can-pair":  # inside UML: the kind asked for and the virtual baseline
        out = {args[0]: can_rate(args[0], int(args[1])), "virtual": can_rate("virtual", int(args[1]))}
    elif name == "_echo":
        return echo(args[0], args[1], int(args[2]), int(args[3]), int(args[4]))
    elif name == "_bare":
        out = bare_driver(args[0], args[1], int(args[2]), int(args[3]), args[4], bitrate=int(args[5]),
                          rt_priority=int(args[6]))
    elif name == "_flood":
        out = flood(args[0], args[1], int(args[2]), int(args[3]), args[4])
    elif name == "_count":
        out = count(args[0], args[1], int(args[2]))
    else:
        print(f"unknown helper {name!r}", file=sys.stderr)
        return 2
    print(json.dumps(out, default=_plain), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_helper(sys.argv[1:]))
