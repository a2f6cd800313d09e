"""Synthetic depth scenes with known ground truth for the feature tests and the bench.

A lettuce-like body is an ellipsoid in its own frame (s along the major axis, pointing to the
root end; t across; z up) whose semi-height grows toward the root and whose semi-width shrinks
toward it (paper §V: the root end is taller and narrower), cut by the table plane:

    (s/a)^2 + (t/b(s))^2 + ((z - z0)/c(s))^2 <= 1,  z >= 0,
    b(s) = b (1 - taper_w s/a),  c(s) = c (1 + taper_h s/a)

``z0`` is the height of the ellipsoid's centre: 0 gives a dome standing on the table (widest at
the table), larger values a body that bulges out over its own base. Rendering is exact ray
casting through the pinhole model of ``policies.camera.CameraModel`` (march along each ray, then
bisection), so perspective, self-occlusion and the hidden far side are what a real camera sees.
The shared Kinect artefact model (``drivers.sim.depth_noise.DepthNoise``) is applied afterwards.

Ground truth is the body's footprint (its orthographic outline on the table), in closed form:
its area centroid, the direction of its major axis (toward the root), its extents along its own
axes (length along the major axis, width across) — the same definitions ``policies.features``
uses — and heights and chords halfway from the centroid to the axis ends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.sim.depth_noise import DepthNoise
from policies.camera import CameraModel

# Pick area of the cell (shared conventions), mm in the base frame.
PICK_X = (400.0, 700.0)
PICK_Y = (-250.0, 150.0)


@dataclass
class Body:
    x: float  # ellipsoid centre, base frame, mm
    y: float
    theta: float  # angle of the +s (root) axis from base x, rad
    a: float  # semi-length, mm
    b: float  # semi-width, mm
    c: float  # semi-height, mm
    z0: float = 0.0  # centre height above the table, mm (0 = dome)
    taper_h: float = 0.25  # root end taller: c(s) = c (1 + taper_h s/a)
    taper_w: float = 0.15  # root end narrower: b(s) = b (1 - taper_w s/a)

    def inside(self, px: NDArray, py: NDArray, pz: NDArray) -> NDArray[np.bool_]:
        dx, dy = px - self.x, py - self.y
        ct, st = math.cos(self.theta), math.sin(self.theta)
        s = dx * ct + dy * st
        t = -dx * st + dy * ct
        ss = s / self.a
        bs = self.b * (1.0 - self.taper_w * ss)
        cs = self.c * (1.0 + self.taper_h * ss)
        q = ss * ss + (t / bs) ** 2 + ((pz - self.z0) / cs) ** 2
        return np.asarray((q <= 1.0) & (pz >= 0.0))

    def top_height(self, px: float, py: float) -> float:
        """Height of the body's top surface above the table point (px, py), mm (0 outside)."""
        dx, dy = px - self.x, py - self.y
        ct, st = math.cos(self.theta), math.sin(self.theta)
        ss = (dx * ct + dy * st) / self.a
        t = -dx * st + dy * ct
        bs = self.b * (1.0 - self.taper_w * ss)
        q = 1.0 - ss * ss - (t / bs) ** 2
        if q <= 0:
            return 0.0
        return self.z0 + self.c * (1.0 + self.taper_h * ss) * math.sqrt(q)

    def chord(self, s_mm: float) -> float:
        """Footprint width across the major axis at s_mm along it from the ellipsoid centre."""
        ss = s_mm / self.a
        if abs(ss) >= 1:
            return 0.0
        return 2.0 * self.b * (1.0 - self.taper_w * ss) * math.sqrt(1.0 - ss * ss)

    @property
    def top(self) -> float:
        """Upper bound of the body's height, mm (for the ray march)."""
        return self.z0 + self.c * (1.0 + abs(self.taper_h))

    def max_height(self) -> float:
        s = np.linspace(-1.0, 1.0, 2001)
        return float(np.max(self.z0 + self.c * (1 + self.taper_h * s) * np.sqrt(1 - s * s)))

    def truth(self, step: float = 0.5) -> Truth:
        """Footprint ground truth. Seen from straight above the body's outline is its widest
        section (z = z0 ≥ 0): a column of half-width b(s) √(1 − (s/a)²) per s, s ∈ [−a, a]
        — so its extents are 2a along the axis and the widest chord across, and its area
        centroid lies on the axis at the chord-weighted mean of s; b and c halfway from
        there to the two ends."""
        s = np.arange(-self.a, self.a + step, step)
        half = self.b * (1.0 - self.taper_w * s / self.a) * np.sqrt(
            np.clip(1.0 - (s / self.a) ** 2, 0.0, None))
        area = float(np.sum(2.0 * half) * step)
        s_bar = float(np.sum(2.0 * half * s) * step / area)
        fine = np.linspace(-1.0, 1.0, 20001)
        widest = float(np.max(2.0 * self.b * (1.0 - self.taper_w * fine)
                              * np.sqrt(1.0 - fine**2)))
        ct, st = math.cos(self.theta), math.sin(self.theta)
        x, y = self.x + s_bar * ct, self.y + s_bar * st
        sb, sc = 0.5 * (s_bar + self.a), 0.5 * (s_bar - self.a)
        return Truth(x=x, y=y, theta=self.theta, length=2.0 * self.a, width=widest,
                     height=self.max_height(), area=area,
                     h_a=self.top_height(x, y),
                     h_b=self.top_height(self.x + sb * ct, self.y + sb * st),
                     h_c=self.top_height(self.x + sc * ct, self.y + sc * st),
                     w_b=self.chord(sb), w_c=self.chord(sc))


@dataclass
class Truth:
    x: float  # area centroid of the footprint, mm
    y: float
    theta: float  # direction of the major axis toward the root (taller end), rad
    length: float  # extent of the footprint along its major axis, mm
    width: float  # extent across it, mm
    height: float  # maximum height above the table, mm
    area: float  # footprint area, mm^2
    h_a: float = 0.0  # top surface height above a, b, c (b, c halfway from a to the ends), mm
    h_b: float = 0.0
    h_c: float = 0.0
    w_b: float = 0.0  # footprint width across the major axis through b and c, mm
    w_c: float = 0.0


@dataclass
class Scene:
    depth: NDArray[np.uint16]
    reference: NDArray[np.uint16]
    ideal: NDArray[np.float64]
    bodies: list[Body] = field(default_factory=list)
    truths: list[Truth] = field(default_factory=list)


def render(bodies: list[Body], camera: CameraModel | None = None,
           step: float = 2.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Ideal depth (mm along the optical axis) of the bodies on the table, and of the table."""
    cam = camera or CameraModel()
    t = cam.base_from_camera
    rot, origin = t[:3, :3], t[:3, 3]
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    ray = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)
    dirs = ray @ rot.T  # base-frame point per unit of camera depth
    with np.errstate(divide="ignore"):
        z_table = np.where(dirs[..., 2] < 0, -origin[2] / dirs[..., 2], np.inf)
    reference = np.where(np.isfinite(z_table), z_table, 0.0)
    depth = reference.copy()
    top = max((b.top for b in bodies), default=0.0)
    if not bodies:
        return depth, reference
    # Pixels whose ray passes through the bodies' bounding cylinder between top and table.
    z_top = np.where(dirs[..., 2] < 0, (top - origin[2]) / dirs[..., 2], np.inf)
    near = np.zeros(u.shape, bool)
    for b in bodies:
        r = b.a * (1 + abs(b.taper_w)) + 1.0
        for zc in (z_top, reference):
            px = origin[0] + zc * dirs[..., 0]
            py = origin[1] + zc * dirs[..., 1]
            near |= (px - b.x) ** 2 + (py - b.y) ** 2 <= (r + 2 * b.top) ** 2
    idx = np.nonzero(near & np.isfinite(z_top))
    d = dirs[idx]
    z0, z1 = z_top[idx], reference[idx]
    hit = np.full(z0.shape, np.inf)
    prev = z0.copy()
    n = math.ceil(float(np.max(z1 - z0)) / step) + 1
    for k in range(n + 1):
        zc = np.minimum(z0 + k * step, z1)
        p = origin + zc[:, None] * d
        inside = np.zeros(zc.shape, bool)
        for b in bodies:
            inside |= b.inside(p[:, 0], p[:, 1], p[:, 2])
        new = inside & ~np.isfinite(hit)
        if np.any(new):
            # Bisection between the last outside sample and this inside one: sub-µm depth.
            lo, hi = prev[new], zc[new]
            dn = d[new]
            for _ in range(24):
                mid = 0.5 * (lo + hi)
                pm = origin + mid[:, None] * dn
                ins = np.zeros(mid.shape, bool)
                for b in bodies:
                    ins |= b.inside(pm[:, 0], pm[:, 1], pm[:, 2])
                hi = np.where(ins, mid, hi)
                lo = np.where(ins, lo, mid)
            hit[new] = hi
        prev = zc
    sub = depth[idx]
    depth[idx] = np.where(np.isfinite(hit), hit, sub)
    return depth, reference


def random_body(rng: np.random.Generator, *, x: float | None = None, y: float | None = None,
                z0_frac: tuple[float, float] = (0.0, 0.15)) -> Body:
    """A lettuce-like body: length 170–320 mm, width 0.45–0.75 of it, height 70–150 mm but at
    most the width, any angle, centred in the pick area unless x/y are given."""
    length = rng.uniform(170.0, 320.0)
    width = rng.uniform(0.45, 0.75) * length
    # A lettuce lies on its side: never taller than it is wide (an upright egg is no lettuce,
    # and its tall end would hide the other end's spine from the camera).
    height = rng.uniform(70.0, min(150.0, width))
    taper_h = rng.uniform(0.2, 0.35)
    taper_w = rng.uniform(0.0, 0.2)
    zf = rng.uniform(*z0_frac)
    body = Body(x=rng.uniform(*PICK_X) if x is None else x,
                y=rng.uniform(*PICK_Y) if y is None else y,
                theta=rng.uniform(-math.pi, math.pi), a=length / 2, b=width / 2, c=1.0,
                z0=0.0, taper_h=taper_h, taper_w=taper_w)
    # Scale the height profile so the body's top reaches the drawn height.
    unit = Body(**{**body.__dict__, "c": 1.0, "z0": zf})
    body.c = height / unit.max_height()
    body.z0 = zf * body.c
    return body


def make_scene(bodies: list[Body], rng: np.random.Generator, *,
               noise: DepthNoise | None = None, camera: CameraModel | None = None,
               reference_noise: bool = False) -> Scene:
    """Render, then apply the shared Kinect artefact model (``noise=None`` → its defaults)."""
    ideal, ref = render(bodies, camera)
    nz = noise if noise is not None else DepthNoise()
    depth = nz.apply(ideal, rng)
    if reference_noise:
        # A reference is usually an average of frames: less noise, but it can have holes.
        reference = DepthNoise(sigma_at_1m=0.5, holes=3, flying=0.0).apply(ref, rng)
    else:
        reference = np.rint(ref).astype(np.uint16)
    return Scene(depth=depth, reference=reference, ideal=ideal, bodies=list(bodies),
                 truths=[b.truth() for b in bodies])
