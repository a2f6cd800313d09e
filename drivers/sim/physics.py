"""What a grip does to a head over time: bruising from pressure and its duration, and the
leaves relaxing under a held squeeze until a marginal grip slips in the carry.

Pure functions of the world's numbers, so ``world.py`` keeps the bookkeeping and these stay
testable alone. Units: raw tactile counts, s, N.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def dose_rate(pressure: Array, limit: float, share: float) -> float:
    """count/s a head's bruise dose grows at: the largest excess of any sensor over
    ``share`` of the head's damage limit (bruising is local: the worst contact decides)."""
    if pressure.size == 0:
        return 0.0
    return max(0.0, float(pressure.max()) - share * limit)


def relaxed_capacity(capacity: float, held_for: float, share: float, tau: float) -> float:
    """Friction capacity (N) of a grip ``held_for`` s after lift-off: the leaves under the
    pads relax, losing up to ``share`` of the squeeze with time constant ``tau`` (first-order
    stress relaxation)."""
    if held_for <= 0.0:
        return capacity
    return capacity * (1.0 - share * (1.0 - math.exp(-held_for / tau)))


__all__ = ["dose_rate", "relaxed_capacity"]
