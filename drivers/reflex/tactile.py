"""Significant pressure (paper §V-C): per finger, the mean of its tactile values above 70 % of
that finger's maximum. Shared by the bridge's edge stop, the supervisor's second watch, the
teaching recorder and the simulated teacher so all four agree on the number."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

SIGNIFICANT_FRACTION = 0.7  # the paper's 70 % of the finger's maximum


def significant_pressure(pressure: NDArray, fraction: float = SIGNIFICANT_FRACTION
                         ) -> NDArray[np.float64]:
    """(3, 9) raw counts → (3,) significant pressure. A finger whose max is <= 0 (no contact,
    offsets around zero) has significant pressure 0."""
    p = np.asarray(pressure, dtype=np.float64)
    mx = p.max(axis=1, keepdims=True)
    sel = p >= fraction * mx
    total = np.where(sel, p, 0.0).sum(axis=1)
    count = sel.sum(axis=1)
    spt = total / np.maximum(count, 1)
    return np.asarray(np.where(mx[:, 0] > 0, spt, 0.0), dtype=np.float64)
