"""A lettuce-like synthetic demonstration set with planted inconsistent demonstrations.

For tests and benchmarks of the learning half only; the simulator's teacher (``drivers/sim``) is a
separate, physical one. The intended policy π* is parametric:

- top-down grasp (d1 = -z, a few degrees of hand jitter), closing axis d2 across the lettuce
  (perpendicular to its major axis), d3 = d1 × d2 (then along the major axis toward the root);
- the TCP a little toward the root end, i.e. along (cosθ, sinθ), by 15 % of the length, at about
  half the height;
- finger flex, preshape and significant-pressure thresholds depending smoothly on size.

The teacher sometimes closes with the thumb on the other side (d2, d3 → -d2, -d3): the same grasp
of a lettuce that is symmetric across its major axis, i.e. the paper's "two ambiguous grips"; it is
*consistent* and labelled so. Planted inconsistencies (labels other than ``"consistent"``):

- ``wrong_end``: offset toward the leaf end instead of the root end (deviation in intention);
- ``wrong_orientation``: closing axis along the major axis (intention);
- ``missed_position``: TCP 45–80 mm off in the table plane (execution);
- ``bad_grip``: thresholds far too low (slip) or too high (bruising) (execution).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from policies.columns import N_ACTION, N_STATE
from policies.dataset import Demonstrations

INCONSISTENT_KINDS = ("wrong_end", "wrong_orientation", "missed_position", "bad_grip")
CONSISTENT = "consistent"


def sample_states(n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """States of lettuces placed at random in the pick area (x∈[400,700], y∈[-250,150] mm)."""
    x = rng.uniform(420, 680, n)
    y = rng.uniform(-230, 130, n)
    th = rng.uniform(-np.pi, np.pi, n)
    length = rng.uniform(150, 260, n)
    width = length * rng.uniform(0.55, 0.8, n)
    h = rng.uniform(80, 160, n)
    z = h + rng.normal(0, 2.0, n)  # surface height at a (depth noise)
    hb = h * rng.uniform(0.85, 1.0, n)  # root end: taller ...
    wb = width * rng.uniform(0.55, 0.75, n)  # ... and narrower
    hc = h * rng.uniform(0.55, 0.75, n)  # leaf end: lower, wider
    wc = width * rng.uniform(0.8, 0.95, n)
    return np.column_stack([x, y, z, h, length, width, np.cos(th), np.sin(th), hb, wb, hc, wc])


def intended_actions(states: NDArray[np.float64], rng: np.random.Generator | None = None,
                     jitter: bool = True) -> NDArray[np.float64]:
    """π*(s), plus teacher jitter when ``jitter`` (never the thumb flip, see :func:`make_demos`)."""
    s = np.atleast_2d(np.asarray(states, dtype=float))
    n = len(s)
    rng = rng or np.random.default_rng(0)
    j = 1.0 if jitter else 0.0
    x, y, h, length, width = s[:, 0], s[:, 1], s[:, 3], s[:, 4], s[:, 5]
    c, si = s[:, 6], s[:, 7]
    hb = s[:, 8]
    off = 0.15 * length
    px = x + off * c + j * rng.normal(0, 3.0, n)
    py = y + off * si + j * rng.normal(0, 3.0, n)
    pz = 0.5 * h + j * rng.normal(0, 3.0, n)
    th = np.arctan2(si, c) + j * rng.normal(0, np.radians(3.0), n)
    tilt = j * rng.normal(0, np.radians(2.0), (n, 2))
    d1 = np.column_stack([tilt[:, 0], tilt[:, 1], -np.ones(n)])
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d2 = np.column_stack([-np.sin(th), np.cos(th), np.zeros(n)])
    d2 -= np.sum(d2 * d1, axis=1, keepdims=True) * d1
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    d3 = np.cross(d1, d2)
    f = 0.25 + 0.004 * (width - 80) + j * rng.normal(0, 0.02, n)
    pre = 0.2 + 0.6 * (length / width - 1.2) + j * rng.normal(0, 0.03, n)
    base = 14 + 0.15 * hb + 0.03 * width
    spt = np.column_stack([base, base * 1.05, base * 0.9]) + j * rng.normal(0, 1.0, (n, 3))
    a = np.column_stack([px, py, pz, d1, d2, d3, f, pre, spt])
    assert a.shape[1] == N_ACTION
    return a


def make_demos(n: int, inconsistent_share: float = 0.1, seed: int = 0,
               flip_share: float = 0.3) -> tuple[Demonstrations, NDArray[np.str_]]:
    """``n`` demonstrations, a share of them inconsistent; labels name each one's kind."""
    if n < 1:
        raise ValueError("n must be >= 1")
    if not 0.0 <= inconsistent_share <= 1.0:
        raise ValueError("inconsistent_share must be in [0, 1]")
    rng = np.random.default_rng(seed)
    s = sample_states(n, rng)
    a = intended_actions(s, rng)
    # consistent thumb-side choice: rotate the hand 180° about its approach axis d1
    flip = rng.random(n) < flip_share
    a[flip, 6:12] *= -1.0
    labels = np.full(n, CONSISTENT, dtype="<U20")
    n_bad = round(inconsistent_share * n)
    bad = rng.choice(n, size=n_bad, replace=False)
    for k, i in enumerate(bad):
        kind = INCONSISTENT_KINDS[k % len(INCONSISTENT_KINDS)]
        labels[i] = kind
        c, si, length = s[i, 6], s[i, 7], s[i, 4]
        if kind == "wrong_end":
            off = 0.15 * length
            a[i, 0] = s[i, 0] - off * c + rng.normal(0, 3.0)
            a[i, 1] = s[i, 1] - off * si + rng.normal(0, 3.0)
        elif kind == "wrong_orientation":
            sign = rng.choice([-1.0, 1.0])
            d1 = a[i, 3:6]
            d2 = sign * np.array([c, si, 0.0])
            d2 -= d2 @ d1 * d1
            d2 /= np.linalg.norm(d2)
            a[i, 6:9] = d2
            a[i, 9:12] = np.cross(d1, d2)
        elif kind == "missed_position":
            ang = rng.uniform(-np.pi, np.pi)
            r = rng.uniform(45, 80)
            a[i, 0] += r * np.cos(ang)
            a[i, 1] += r * np.sin(ang)
        else:  # bad_grip
            if rng.random() < 0.5:
                a[i, 14:17] = rng.uniform(2, 5, 3)
            else:
                a[i, 14:17] = rng.uniform(85, 115, 3)
    assert s.shape[1] == N_STATE
    return Demonstrations(s, a, np.arange(n, dtype=np.int64), "<synthetic>"), labels
