"""Motor-driver stand-in: what a driver does to a commanded wheel force before applying it."""

from __future__ import annotations

import numpy as np

from ..agent.potential import FloatArray


def quantize(force: FloatArray, resolution: FloatArray) -> FloatArray:
    """Round to the driver's force resolution (the scaled integer a command frame carries).

    A resolution of 0 means an ideal driver: the force passes unchanged.
    """
    res = np.asarray(resolution, dtype=float)
    safe = np.where(res > 0, res, 1.0)
    return np.where(res > 0, np.round(force / safe) * safe, force)


def apply(f1: FloatArray, f2: FloatArray, limit: FloatArray,
          resolution: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Applied wheel forces: clipped to the driver's limit, then quantized."""
    return (quantize(np.clip(f1, -limit, limit), resolution),
            quantize(np.clip(f2, -limit, limit), resolution))
