"""One lettuce head: shape, compliance, mass (see the model notes in drivers/sim/world.py).

Local frame of a head: ``u`` along the major axis (root end at +u), ``v`` across, ``z`` up
from the table. With ``s = u/A``, ``t = v/(B·(1 − n·s))`` and ``ζ = z/(C·(1 + r·s))`` the body
is ``sqrt(s² + t² + ζ²) ≤ 1 + β(φ)`` (φ the outline angle, β small lumps): ellipse-like
footprint, elliptic cross-sections, the root end (s = +1) narrower by ``n`` and taller by
``r`` than the spread leaf end. Stiffness (raw counts per mm of penetration) rises from the
leaf end to the root end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.sim.config import LettuceRanges

Array = NDArray[np.float64]
_LUMP_ORDERS = (2, 3, 5)
# The base of a head curls up off the table (the outer leaves lift at the rim): a point z mm
# above the table lies at most BASE_LIP·z mm inside the body. Without it the body met the table
# as a vertical wall, and a distal sensor curling back up through the table (the sim lets the
# rigid fingers sweep through it) inside the footprint went from 0 to 26–36 mm deep in one
# 25 ms sample (raw 1 → 101, measured in the embedded run): a leap no finger makes and no stop
# predicted from the rate of rise can catch. 4 keeps the grasp outcomes as they were (on the
# test batch: the teacher's plans 68/69 successes, the default policy's 63/70, vs 68/69 and
# 64/70 before; 1 and 2 cost 3–8 successes) and bounds the rise at 0.3 rad/s to < 15 counts
# per sample.
BASE_LIP = 4.0


@dataclass(frozen=True)
class Lettuce:
    index: int
    length: float  # mm, along the major axis
    width: float  # mm, widest footprint extent across it
    height: float  # mm, highest point above the table
    a: float  # mm, half-length (A)
    b: float  # mm, width scale (B)
    c: float  # mm, height scale (C)
    narrowing: float  # n: root end narrower
    rise: float  # r: root end taller
    lump_amp: tuple[float, ...]  # β amplitudes per order in _LUMP_ORDERS
    lump_phase: tuple[float, ...]
    root_stiffness: float  # counts/mm at s = +1
    leaf_stiffness: float  # counts/mm at s = -1
    damage_limit: float  # raw counts on any one sensor
    density: float  # kg/m³
    volume: float  # m³
    mass: float  # kg
    com_u: float  # mm, centre of mass along u (toward the root: > 0)
    friction_scale: float = 1.0  # factor on the pad↔leaf friction of this head (unseen)

    # ------------------------------------------------------------------ construction

    @classmethod
    def sample(cls, index: int, ranges: LettuceRanges, rng: np.random.Generator) -> Lettuce:
        def u(r: tuple[float, float]) -> float:
            return float(rng.uniform(r[0], r[1]))

        length = u(ranges.length)
        width = length * u(ranges.width_ratio)
        # Bigger heads are taller: the height is half set by the footprint's size, half random
        # (still spanning the whole configured range), which avoids implausibly flat giants.
        lo_w = ranges.length[0] * ranges.width_ratio[0]
        hi_w = ranges.length[1] * ranges.width_ratio[1]
        size = (width - lo_w) / max(hi_w - lo_w, 1e-9)
        tall = float(rng.uniform())  # taller than its footprint makes it: visible
        h_share = 0.55 * float(np.clip(size, 0, 1)) + 0.45 * tall
        height = ranges.height[0] + (ranges.height[1] - ranges.height[0]) * h_share
        n = u(ranges.root_narrowing)
        r = u(ranges.root_rise)
        amp = tuple(float(x) for x in rng.uniform(0.2, 1.0, len(_LUMP_ORDERS))
                    * ranges.lumpiness / len(_LUMP_ORDERS) * 1.5)
        phase = tuple(float(x) for x in rng.uniform(0, 2 * np.pi, len(_LUMP_ORDERS)))
        # Unseen density share (air pockets, water): sets the part of the mass the size does not
        # and, with stiffness_from_density, part of how firm the head is.
        dens = float(rng.uniform())
        sfd = ranges.stiffness_from_density

        def firm(r: tuple[float, float]) -> float:
            return r[0] + (r[1] - r[0]) * (sfd * dens + (1 - sfd) * float(rng.uniform()))

        k_root = firm(ranges.root_stiffness)
        k_leaf = min(firm(ranges.leaf_stiffness), 0.8 * k_root)
        # their unseen shares (one draw each, in the order the bed always drew them)
        damage_unseen = float(rng.uniform())
        fric_unseen = float(rng.uniform())
        fv = ranges.friction_visible
        f_lo, f_hi = ranges.friction_scale
        fric = f_lo + (f_hi - f_lo) * (fv * (1.0 - tall) + (1 - fv) * fric_unseen)
        damage = ranges.damage_limit[0]  # set below, from the size (the volume rank)
        # Normalise B and C so the widest footprint is `width` and the top is `height`.
        s = np.linspace(-1, 1, 401)
        bw = np.max((1 - n * s) * np.sqrt(1 - s**2))
        ch = np.max((1 + r * s) * np.sqrt(1 - s**2))
        a = length / 2
        b = width / 2 / bw
        c = height / ch
        proto = cls(index, length, width, height, a, b, c, n, r, amp, phase, k_root, k_leaf,
                    damage, 0.0, 0.0, 0.0, 0.0, fric)
        vol, com = proto._integrate()
        # Mass: its place in the configured range follows the visible size (volume on a log
        # scale between the smallest and the largest head the ranges allow) by mass_visible, and
        # the unseen density by the rest.
        v_lo = _half_ellipsoid(ranges.length[0], ranges.length[0] * ranges.width_ratio[0],
                               ranges.height[0])
        v_hi = _half_ellipsoid(ranges.length[1], ranges.length[1] * ranges.width_ratio[1],
                               ranges.height[1])
        size = float(np.clip(np.log(vol / v_lo) / np.log(v_hi / v_lo), 0.0, 1.0))
        mv = ranges.mass_visible
        mass = ranges.mass[0] + (ranges.mass[1] - ranges.mass[0]) * (mv * size + (1 - mv) * dens)
        dv = ranges.damage_visible
        d_lo, d_hi = ranges.damage_limit
        damage = d_lo + (d_hi - d_lo) * (dv * size + (1 - dv) * damage_unseen)
        return cls(index, length, width, height, a, b, c, n, r, amp, phase, k_root, k_leaf,
                   damage, mass / max(vol, 1e-12), vol, mass, com, fric)

    def _integrate(self) -> tuple[float, float]:
        u = np.linspace(-self.a * 1.2, self.a * 1.2, 161)
        v = np.linspace(-self.b * 1.2, self.b * 1.2, 121)
        uu, vv = np.meshgrid(u, v)
        h = self.height_local(uu, vv)
        da = (u[1] - u[0]) * (v[1] - v[0])
        vol_mm3 = float(h.sum() * da)  # mm³ (mass below uses the mean density)
        # The core and stem make the root end denser than the leaves: centre of mass toward it.
        wgt = h * (1.0 + 1.5 * self.root_share(uu) ** 2)
        com = float((wgt * uu).sum() / max(wgt.sum(), 1e-9))
        return vol_mm3 * 1e-9, com

    # ------------------------------------------------------------------ shape

    def _lump(self, s: Array, t: Array) -> Array:
        phi = np.arctan2(t, s)
        beta = np.zeros_like(phi)
        for m, amp, ph in zip(_LUMP_ORDERS, self.lump_amp, self.lump_phase, strict=True):
            beta += amp * np.cos(m * phi + ph)
        return beta

    def _st(self, u: Array, v: Array) -> tuple[Array, Array, Array, Array]:
        s = np.asarray(u, float) / self.a
        sc = np.clip(s, -1.2, 1.2)
        gw = 1 - self.narrowing * sc
        gh = 1 + self.rise * sc
        t = np.asarray(v, float) / (self.b * gw)
        return s, t, gw, gh

    def height_local(self, u: Array, v: Array) -> Array:
        """Top surface above the table at local (u, v), mm; 0 outside the footprint."""
        s, t, _, gh = self._st(u, v)
        rr = (1 + self._lump(s, t)) ** 2 - s**2 - t**2
        return np.where(rr > 0, self.c * gh * np.sqrt(np.maximum(rr, 0.0)), 0.0)

    def signed_depth_local(self, q: Array) -> tuple[Array, Array]:
        """Like :meth:`penetration_local` but negative outside (distance to the surface along
        the same ray), so a small rigid shift of the body can be applied linearly."""
        q = np.asarray(q, float)
        s, t, gw, gh = self._st(q[..., 0], q[..., 1])
        zeta = np.maximum(q[..., 2], 0.0) / (self.c * gh)
        rho = np.sqrt(s**2 + t**2 + zeta**2)
        big_r = 1 + self._lump(s, t)
        dist = np.linalg.norm(q, axis=-1)
        depth = dist * (big_r / np.maximum(rho, 1e-6) - 1)
        depth = np.minimum(depth, BASE_LIP * q[..., 2])  # < 0 below the table
        n = np.stack([s / self.a, t / (self.b * gw), zeta / (self.c * gh)], axis=-1)
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        return depth, n

    def penetration_local(self, q: Array) -> tuple[Array, Array]:
        """Points (..., 3) in the local frame → (penetration depth mm ≥ 0, outward normal).

        Depth is measured along the ray from the base centre (exact for an ellipsoid scaled
        uniformly, close enough here), and near the table at most ``BASE_LIP`` times the
        point's height (the rim lifts off the table); the normal is the gradient of the shape
        function."""
        q = np.asarray(q, float)
        s, t, gw, gh = self._st(q[..., 0], q[..., 1])
        zeta = q[..., 2] / (self.c * gh)
        rho = np.sqrt(s**2 + t**2 + zeta**2)
        big_r = 1 + self._lump(s, t)
        above = q[..., 2] >= 0
        inside = above & (rho < big_r)
        dist = np.linalg.norm(q, axis=-1)
        depth = np.where(inside, np.minimum(dist * (big_r / np.maximum(rho, 1e-6) - 1),
                                            BASE_LIP * q[..., 2]), 0.0)
        n = np.stack([s / self.a, t / (self.b * gw), zeta / (self.c * gh)], axis=-1)
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        return depth, n

    def stiffness_at(self, u: Array) -> Array:
        """Counts per mm of penetration along the major axis: soft leaves → stiff root."""
        w = ((np.clip(np.asarray(u, float) / self.a, -1, 1) + 1) / 2) ** 1.5
        return self.leaf_stiffness + (self.root_stiffness - self.leaf_stiffness) * w

    def root_share(self, u: Array) -> Array:
        """0 at the leaf tip, 1 at the root tip (for friction and the like)."""
        return (np.clip(np.asarray(u, float) / self.a, -1, 1) + 1) / 2

    def half_width_at(self, u: float) -> float:
        """Half the footprint width at ``u`` (smooth shape, lumps ignored), mm."""
        s = float(np.clip(u / self.a, -1, 1))
        return float(self.b * (1 - self.narrowing * s) * np.sqrt(max(0.0, 1 - s**2)))

    def top_at(self, u: float) -> float:
        """Height of the spine (v = 0) at ``u``, mm."""
        return float(self.height_local(np.array([u]), np.array([0.0]))[0])


@dataclass
class LettucePose:
    x: float  # mm, base frame, centre of the footprint (u = v = 0)
    y: float
    yaw: float  # rad, direction of +u (toward the root) in the table plane
    z: float = 0.0  # mm, height of the body's base (0 = lying on the table)

    def to_local(self, p: Array) -> Array:
        p = np.asarray(p, float)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx = p[..., 0] - self.x
        dy = p[..., 1] - self.y
        return np.stack([c * dx + s * dy, -s * dx + c * dy, p[..., 2] - self.z], axis=-1)

    def dir_to_base(self, n: Array) -> Array:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack([c * n[..., 0] - s * n[..., 1], s * n[..., 0] + c * n[..., 1],
                         n[..., 2]], axis=-1)

    def point_to_base(self, u: float, v: float = 0.0) -> Array:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([self.x + c * u - s * v, self.y + s * u + c * v, self.z])


def _half_ellipsoid(length: float, width: float, height: float) -> float:
    """Volume (m³) of a half ellipsoid with these extents (mm): the scale of a head's volume."""
    return float(2.0 / 3.0 * np.pi * (length / 2) * (width / 2) * height * 1e-9)


def make_batch(n: int, seed: int, ranges: LettuceRanges) -> list[Lettuce]:
    """``n`` distinct heads from one seed (the same batch every run)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x1E77]))
    return [Lettuce.sample(i, ranges, rng) for i in range(n)]
