"""Coverage-guided fuzzing (atheris/libFuzzer) of every decoder of outside input.

Run: ``python tests/fuzz/fuzz_decoders.py -max_total_time=30`` (any libFuzzer flag works).
The first input byte picks the decoder, the rest is its input; each decoder must return a
value or raise its own typed error. Anything else escaping is a crash libFuzzer reports
with the input that caused it (written as ``crash-*`` in the working directory).
"""

from __future__ import annotations

import sys

import atheris

# Coverage feedback from the decoders' own code and the Python libraries on their path; not from everything they
# import (numpy, zenoh, msgspec, ...): instrumenting all of it took 15 s of each run's start, now 5 s.
with atheris.instrument_imports(include=["formation", "can", "cantools"]):
    import can

    from formation.bus import schemas
    from formation.bus.can_frames import FrameError, decode_frame
    from formation.bus.zenoh_can import decode_frame as decode_wire
    from formation.plant.motor import DriverBank

CLASSES = list(schemas.SCHEMAS.values())
BANK = DriverBank(8, 20.0)


def _frame(data: bytes) -> can.Message:
    ident = int.from_bytes(data[:4].ljust(4, b"\0"), "little")
    ext = bool(ident & 0x80000000)
    payload = data[5:13]
    dlc = data[4] % 16 if len(data) > 4 else len(payload)
    return can.Message(arbitration_id=ident & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
                       data=payload, dlc=dlc, check=False)


def one_input(data: bytes) -> None:
    """Feed one input to the decoder its first byte picks."""
    if not data:
        return
    pick, rest = data[0], data[1:]
    if pick < 128:
        try:
            schemas.decode(rest, CLASSES[pick % len(CLASSES)])
        except schemas.MessageError:
            pass
    elif pick < 176:
        try:
            decode_frame(_frame(rest))
        except FrameError:
            pass
    elif pick < 216:
        try:
            decode_wire(rest)
        except ValueError:
            pass
    else:
        BANK.accept(_frame(rest), float(pick))


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
