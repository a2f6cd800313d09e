"""A second, simpler depth renderer to judge the features by: it shares no code (and no body or
sensor model) with the sim's renderer (``drivers/sim/render.py``) nor with the feature tests'
own ray-caster (``tests/policies/scenes.py``), and does its own camera geometry.

Camera: a Kinect v2 depth camera as Microsoft publishes it — 512 × 424 pixels over a 70.6° × 60°
field of view, so fx = 256 / tan 35.3° ≈ 361.6 px and fy = 212 / tan 30° ≈ 367.2 px, the
principal point at the image centre — mounted about a metre above the table and tilted a few
degrees off straight down (a mount is never exactly level).

Body (``Mound``): a height field over an egg-shaped footprint. In the body frame (s toward the
root end, t across, both mm) with ρ² = (s/L)² + (t/W(s))², W(s) = W (1 − n s/L) — the root end
narrower —, the footprint is ρ ≤ 1 and the surface is

    h = min(H(s) √(1 − ρ²),  tan α(s) · d),   H(s) = H (1 + r s/L),  tan α(s) = tan α (1 + r s/L)

with d = (1 − ρ) |(s, t)| / ρ the distance to the footprint's edge along the line from the centre.
The first term is an ellipsoidal dome (its side meets the table vertically: a steep rim); the
second a cone-like rim meeting the table at α (a gently sloped rim, α ≈ 30–40°), taller toward
the root end. ``rim_deg=None`` leaves the dome alone.

Ground truth is closed form: the footprint spans s ∈ [−L, L]; its extent across is the widest
chord 2 W max (1 − n u) √(1 − u²); its area centroid lies on the axis, a little toward the
wider leaf end of the body's (x, y), which is the middle of those extents.

Sensor (``Kinect``): axial noise after the empirical model Fankhauser et al. (ICAR 2015) fitted
for the Kinect v2, σ_z = 1.5 − 0.5 z + 0.3 z² + 0.1 z^1.5 θ² / (π/2 − θ)² mm (z in m, θ the
angle of incidence), so it grows with range and toward grazing incidence; returns lost at grazing
incidence; pixels that straddle a depth edge report the mean of what their sub-rays see (a
time-of-flight pixel mixes the returns it receives: flying pixels), some of them dropped as a
driver's edge filter does; random holes (dark or specular spots) and isolated dropouts; whole
millimetres. The reference is the mean of several frames of the empty table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Arr = NDArray[np.float64]

WIDTH, HEIGHT = 512, 424
FOV_DEG = (70.6, 60.0)  # Kinect v2 depth camera, horizontal × vertical (Microsoft's figures)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: intrinsics from the published field of view, pose by look-at."""

    position: tuple[float, float, float] = (520.0, -40.0, 1030.0)  # base frame, mm
    target: tuple[float, float, float] = (560.0, -20.0, 0.0)  # a point on the table it faces
    roll_deg: float = 25.0  # the image's turn about the optical axis
    fx: float = (WIDTH / 2) / math.tan(math.radians(FOV_DEG[0] / 2))
    fy: float = (HEIGHT / 2) / math.tan(math.radians(FOV_DEG[1] / 2))
    cx: float = (WIDTH - 1) / 2  # pixel centres at integer (u, v)
    cy: float = (HEIGHT - 1) / 2

    def rotation(self) -> Arr:
        """Columns: the camera's x (image right), y (image down), z (optical axis) in base."""
        c = np.asarray(self.position, float)
        z = np.asarray(self.target, float) - c
        z /= np.linalg.norm(z)
        ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(ref, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        a = math.radians(self.roll_deg)
        x, y = math.cos(a) * x + math.sin(a) * y, -math.sin(a) * x + math.cos(a) * y
        return np.column_stack([x, y, z])

    def base_from_camera(self) -> Arr:
        t = np.eye(4)
        t[:3, :3] = self.rotation()
        t[:3, 3] = self.position
        return t

    def rays(self, u: Arr, v: Arr) -> Arr:
        """Base-frame direction per unit of camera depth for pixel positions (u, v)."""
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)
        return np.asarray(d @ self.rotation().T)

    def pixel_of(self, p: Arr) -> tuple[Arr, Arr]:
        """Base-frame points → (u, v)."""
        q = (np.asarray(p, float) - np.asarray(self.position)) @ self.rotation()
        return self.fx * q[..., 0] / q[..., 2] + self.cx, self.fy * q[..., 1] / q[..., 2] + self.cy


@dataclass(frozen=True)
class Mound:
    x: float  # centre of the footprint's extents, base frame, mm
    y: float
    heading: float  # direction of the root end from base x, rad
    half_length: float  # L, mm
    half_width: float  # W, mm (the widest chord is a little less when n > 0)
    height: float  # H, mm (dome height at the centre)
    narrowing: float = 0.15  # n: W(s) = W (1 − n s/L), root end narrower
    rise: float = 0.25  # r: H(s) = H (1 + r s/L), root end taller
    rim_deg: float | None = None  # None: steep (dome) rim; else the rim's angle to the table

    def local(self, px: Arr, py: Arr) -> tuple[Arr, Arr]:
        dx, dy = px - self.x, py - self.y
        c, s = math.cos(self.heading), math.sin(self.heading)
        return dx * c + dy * s, -dx * s + dy * c

    def surface(self, px: Arr, py: Arr) -> Arr:
        """Height of the body's surface above table point(s) (px, py), mm; 0 off the body."""
        s, t = self.local(np.asarray(px, float), np.asarray(py, float))
        big_l = self.half_length
        u = np.clip(s / big_l, -1.0, 1.0)
        w = self.half_width * (1.0 - self.narrowing * u)
        rho = np.sqrt((s / big_l) ** 2 + (t / w) ** 2)
        gain = 1.0 + self.rise * u
        h = self.height * gain * np.sqrt(np.clip(1.0 - rho**2, 0.0, None))
        if self.rim_deg is not None:
            r = np.hypot(s, t)
            with np.errstate(divide="ignore", invalid="ignore"):
                d = np.where(rho > 1e-9, (1.0 - rho) * r / rho, np.inf)
            h = np.minimum(h, math.tan(math.radians(self.rim_deg)) * gain * d)
        return np.where(rho < 1.0, h, 0.0)

    def top(self) -> float:
        return self.height * (1.0 + abs(self.rise)) + 1.0

    def reach(self) -> float:
        """Radius around (x, y) that holds the footprint, mm."""
        return max(self.half_length, self.half_width * (1.0 + abs(self.narrowing))) + 1.0

    def truth(self) -> Truth:
        """Closed-form footprint: it spans s ∈ [−L, L]; across, the chord at u = s/L is
        2 W (1 − n u) √(1 − u²), so the width is its largest value and the area centroid lies
        on the axis at the chord-weighted mean of s (toward the wider leaf end)."""
        u = np.linspace(-1.0, 1.0, 200001)
        chord = 2.0 * self.half_width * (1.0 - self.narrowing * u) * np.sqrt(1.0 - u**2)
        s_bar = float((chord * u).sum() / chord.sum()) * self.half_length
        c, s = math.cos(self.heading), math.sin(self.heading)

        def at(sv: float) -> float:
            return float(self.surface(np.array(self.x + sv * c), np.array(self.y + sv * s)))

        big_l = self.half_length
        sb, sc = 0.5 * (s_bar + big_l), 0.5 * (s_bar - big_l)
        return Truth(x=self.x + s_bar * c, y=self.y + s_bar * s, theta=self.heading,
                     length=2.0 * big_l, width=float(chord.max()), h_a=at(s_bar), h_b=at(sb),
                     h_c=at(sc), centre_x=self.x, centre_y=self.y)


@dataclass(frozen=True)
class Truth:
    x: float  # area centroid of the footprint, mm
    y: float
    theta: float  # toward the root end, rad
    length: float  # footprint extent along the body's axis, mm
    width: float  # footprint extent across it, mm
    h_a: float  # surface height above the centroid, mm
    h_b: float  # … halfway from the centroid to the root end
    h_c: float  # … halfway to the leaf end
    centre_x: float  # middle of the footprint's extents (the body's own centre), mm
    centre_y: float


def cast(bodies: list[Mound], cam: Camera, u: Arr, v: Arr, step_mm: float = 1.0
         ) -> tuple[Arr, Arr]:
    """Camera depth (mm along the optical axis) of the first surface each ray (u, v) meets —
    table or body — and the cosine of its angle of incidence. March down each ray in steps of
    ``step_mm`` of height, then bisect the step where it first enters a body."""
    d = cam.rays(u, v)
    o = np.asarray(cam.position, float)
    if np.any(d[..., 2] >= 0):
        raise ValueError("every ray must go down to the table")
    lam = -o[2] / d[..., 2]  # the table
    nrm = np.zeros(d.shape)
    nrm[..., 2] = 1.0
    for body in bodies:
        top = body.top()
        l0 = (top - o[2]) / d[..., 2]
        # rays whose stretch between the body's top and the table passes over its footprint
        a = np.stack([o[0] + l0 * d[..., 0] - body.x, o[1] + l0 * d[..., 1] - body.y], -1)
        b = np.stack([o[0] + lam * d[..., 0] - body.x, o[1] + lam * d[..., 1] - body.y], -1)
        ab = b - a
        f = np.clip(-(a * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
        idx = np.nonzero(np.linalg.norm(a + f[..., None] * ab, axis=-1) <= body.reach())
        if not idx[0].size:
            continue
        di, l_top, l_end = d[idx], l0[idx], lam[idx]
        n_steps = math.ceil(top / step_mm) + 1
        hit = np.full(l_top.shape, np.nan)
        prev = l_top.copy()

        def inside(ll: Arr, dd: Arr, body: Mound = body) -> NDArray[np.bool_]:
            p = o + ll[:, None] * dd
            h = body.surface(p[:, 0], p[:, 1])
            return np.asarray((h > 0) & (p[:, 2] <= h))

        for k in range(1, n_steps + 1):
            ll = l_top + (l_end - l_top) * (k / n_steps)
            new = np.isnan(hit) & inside(ll, di)
            if np.any(new):
                lo, hi = prev[new], ll[new]
                dn = di[new]
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    ins = inside(mid, dn)
                    hi, lo = np.where(ins, mid, hi), np.where(ins, lo, mid)
                hit[new] = hi
            prev = ll
        got = np.isfinite(hit) & (hit < lam[idx])
        rows = tuple(ix[got] for ix in idx)
        lam[rows] = hit[got]
        q = o + hit[got][:, None] * di[got]
        e = 0.05
        gx = (body.surface(q[:, 0] + e, q[:, 1]) - body.surface(q[:, 0] - e, q[:, 1])) / (2 * e)
        gy = (body.surface(q[:, 0], q[:, 1] + e) - body.surface(q[:, 0], q[:, 1] - e)) / (2 * e)
        n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
        nrm[rows] = n / np.linalg.norm(n, axis=-1, keepdims=True)
    ray_unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
    cos_inc = np.clip(-(ray_unit * nrm).sum(-1), 0.0, 1.0)
    return lam, cos_inc


@dataclass
class Kinect:
    noise_scale: float = 1.0  # × the published axial noise
    grazing_deg: float = 78.0  # returns begin to fail beyond this angle of incidence
    edge_mm: float = 15.0  # a pixel whose sub-rays differ by more straddles a depth edge
    edge_drop: float = 0.3  # share of straddling pixels a driver's edge filter drops
    holes: int = 8  # dark/specular spots per frame (half of them on the object)
    hole_px: tuple[float, float] = (1.5, 4.0)  # their radius range, px
    dropout: float = 0.005  # isolated invalid pixels
    reference_frames: int = 10  # frames averaged into the reference

    def sigma(self, z_mm: Arr, cos_inc: Arr) -> Arr:
        z = z_mm / 1000.0
        th = np.arccos(np.clip(cos_inc, 0.0, 1.0))
        th = np.minimum(th, math.radians(89.0))
        s = 1.5 - 0.5 * z + 0.3 * z**2 + 0.1 * z**1.5 * th**2 / (math.pi / 2 - th) ** 2
        return self.noise_scale * s


@dataclass
class Frame:
    depth: NDArray[np.uint16]
    reference: NDArray[np.uint16]
    ideal: Arr  # noise-free depth at pixel centres, mm
    truths: list[Truth] = field(default_factory=list)


_SUB = (np.arange(4) + 0.5) / 4 - 0.5  # 4 × 4 sub-ray offsets inside a pixel


def render(bodies: list[Mound], rng: np.random.Generator, cam: Camera | None = None,
           sensor: Kinect | None = None) -> Frame:
    cam = cam or Camera()
    k = sensor or Kinect()
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    ideal, cos_inc = cast(bodies, cam, u, v)
    table, cos_t = cast([], cam, u, v)
    # Pixels straddling a depth edge: the mean of 16 sub-rays, as the pixel mixes returns.
    pad = np.pad(ideal, 1, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, (3, 3))
    edge = (win.max(axis=(-1, -2)) - win.min(axis=(-1, -2))) > k.edge_mm
    ev, eu = np.nonzero(edge)
    mixed = ideal.copy()
    if ev.size:
        su = (eu[:, None] + np.repeat(_SUB, 4)[None, :]).ravel()
        sv = (ev[:, None] + np.tile(_SUB, 4)[None, :]).ravel()
        sub, _ = cast(bodies, cam, su, sv)
        sub = sub.reshape(len(ev), 16)
        mixed[ev, eu] = sub.mean(axis=1)
        straddle = (sub.max(axis=1) - sub.min(axis=1)) > k.edge_mm
    depth = mixed + rng.standard_normal(mixed.shape) * k.sigma(mixed, cos_inc)
    invalid = np.zeros(depth.shape, bool)
    if ev.size:
        invalid[ev[straddle], eu[straddle]] = rng.random(int(straddle.sum())) < k.edge_drop
    inc = np.degrees(np.arccos(cos_inc))
    invalid |= rng.random(inc.shape) < np.clip((inc - k.grazing_deg) / 8.0, 0.0, 1.0)
    invalid |= rng.random(depth.shape) < k.dropout
    obj_v, obj_u = np.nonzero(ideal < table - 5.0)
    for i in range(k.holes):
        if i % 2 == 0 and obj_v.size:
            j = int(rng.integers(obj_v.size))
            hc, hr = float(obj_u[j]), float(obj_v[j])
        else:
            hc, hr = float(rng.uniform(0, WIDTH)), float(rng.uniform(0, HEIGHT))
        ra, rb = rng.uniform(*k.hole_px, size=2)
        ang = rng.uniform(0, math.pi)
        du, dv = u - hc, v - hr
        a1 = du * math.cos(ang) + dv * math.sin(ang)
        a2 = -du * math.sin(ang) + dv * math.cos(ang)
        invalid |= (a1 / ra) ** 2 + (a2 / rb) ** 2 <= 1.0
    out = np.where(invalid, 0.0, np.rint(depth))
    ref_sigma = k.sigma(table, cos_t) / math.sqrt(max(k.reference_frames, 1))
    ref = np.rint(table + rng.standard_normal(table.shape) * ref_sigma)
    return Frame(depth=out.astype(np.uint16), reference=ref.astype(np.uint16), ideal=ideal,
                 truths=[b.truth() for b in bodies])


def random_mound(rng: np.random.Generator, rim: str, cam: Camera | None = None,
                 spread_mm: float = 260.0) -> Mound:
    """A lettuce-sized body anywhere within ``spread_mm`` of the camera's target.

    ``rim="steep"``: 180–300 mm long, 0.5–0.75 of that wide, 70–130 mm tall (no taller than
    wide). ``rim="gentle"``: the rim meets the table at 30–40°, 45–75 mm tall (a rim that
    gentle caps the height at tan α · half-width), so 110–250 mm wide, 170–330 mm long (the
    cell's heads are 170–320 mm long).
    """
    c = cam or Camera()
    narrowing, rise = rng.uniform(0.08, 0.2), rng.uniform(0.2, 0.35)
    if rim == "steep":
        length = rng.uniform(180.0, 300.0)
        width = rng.uniform(0.5, 0.75) * length
        height, rim_deg = rng.uniform(70.0, min(130.0, width)), None
    elif rim == "gentle":
        rim_deg = float(rng.uniform(30.0, 40.0))
        height = rng.uniform(45.0, 75.0)
        width = 2.0 * height / (math.tan(math.radians(rim_deg)) * rng.uniform(0.8, 1.0))
        length = float(np.clip(width / rng.uniform(0.55, 0.8), 170.0, 330.0))
    else:
        raise ValueError(f"rim must be 'steep' or 'gentle', not {rim!r}")
    r, a = rng.uniform(0.0, spread_mm), rng.uniform(-math.pi, math.pi)
    return Mound(x=c.target[0] + r * math.cos(a), y=c.target[1] + r * math.sin(a),
                 heading=float(rng.uniform(-math.pi, math.pi)), half_length=length / 2,
                 half_width=width / 2, height=float(height), narrowing=float(narrowing),
                 rise=float(rise), rim_deg=rim_deg)
