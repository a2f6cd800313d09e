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


def balance_slide(k: Array, d: Array, proj: Array, smax: float) -> float:
    """Slide δ (mm, along the closing axis e) of a head on the table at which the fingers'
    push balances: net(δ) = Σ k·max(d + δ·proj, 0)·proj = 0 within ±``smax``, for contacts
    of stiffness ``k`` (counts/mm, the linear part), signed depth ``d`` (mm) and ``proj`` =
    outward normal · e. net is piecewise linear and non-decreasing in δ (each active contact
    adds k·proj²), so the root is found exactly between its breakpoints (−d/proj) — this is
    evaluated in every step of the fingers' stall search. Where net is 0 over a stretch (no
    contact pushes), the root is the stretch's upper end, the first δ where net turns positive
    (as the bisection this replaces converged to)."""
    k, d, proj = (np.asarray(a, float).ravel() for a in (k, d, proj))

    def net(delta: Array) -> Array:
        return np.asarray((k * np.clip(d + delta[:, None] * proj, 0.0, None) * proj).sum(axis=1))

    lo, hi = -float(smax), float(smax)
    ends = net(np.array([0.0, lo, hi]))
    if ends[0] == 0.0:
        return 0.0
    if ends[1] >= 0.0:
        return lo
    if ends[2] <= 0.0:
        return hi
    with np.errstate(divide="ignore", invalid="ignore"):
        brk = -d[proj != 0.0] / proj[proj != 0.0]
    c = np.unique(np.concatenate([[lo, hi], brk[(brk > lo) & (brk < hi)]]))
    v = net(c)
    # first candidate where net is positive (≥ 1: net(lo) < 0), above the rounding a contact
    # leaves at its own breakpoint (d + δ·proj ≈ 1e-15 there, not 0)
    eps = 1e-9 * (float(np.abs(k * proj).sum()) + 1.0)
    i = max(1, int(np.argmax(v > eps)))
    x = c[i - 1] - v[i - 1] * (c[i] - c[i - 1]) / (v[i] - v[i - 1])
    return float(np.clip(x, c[i - 1], c[i]))


__all__ = ["balance_slide", "dose_rate", "relaxed_capacity"]
