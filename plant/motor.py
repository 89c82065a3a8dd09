"""Motor-driver stand-in: what a driver does to a received wheel force before applying it."""

from __future__ import annotations

import numpy as np

from ..agent.potential import FloatArray


def apply(f1: FloatArray, f2: FloatArray, limit: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Applied wheel forces: the received ones, clipped to the driver's limit."""
    return np.clip(f1, -limit, limit), np.clip(f2, -limit, limit)
