"""The object's outline in the image → its footprint on the table plane, and its geometry.

The footprint is the object's outline seen from straight above. Each point of the mask's outline
in the image is put on the table plane by one of two rules, blended by the rim height there:

- **Seen rim** (low rim: the surface is seen going down to the threshold — the side facing the
  camera's nadir, and every side of a gently sloped body). The heights on a few pixels inward,
  placed on the table plane through their rays, give the rim's slope; below the threshold a
  gentle rim (≤ 45°) is taken to go on straight to the table, a steep one (≥ 60°) to be rounded
  like a dome's side (h² ∝ distance from its foot), blended in between.
- **Hidden rim** (high rim: the table next to it is hidden behind the body, on the side facing
  away from the nadir). The outline pixel (shifted half a pixel outward, so the outline runs
  along pixel edges) is placed on its own ray at ``rim_height_fraction`` of the rim height: for
  a dome standing on the table its foot lies halfway between the grazing point's vertical
  projection and its shadow on the table (exact for an ellipsoid seen at a small angle), 0.5.

Length and width are then the footprint's extents along its own axes (``extents``).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from policies.camera import CameraModel
from policies.features.blobs import ObjectMask
from policies.features.config import FeatureConfig
from policies.features.height import camera_key, median

# Inward samples of the slope fit at a seen rim: pixels 0 … _SLOPE_PX − 1 from the outline.
_SLOPE_PX = 7
# The slope fit's samples stop where the surface stands this much above the threshold, mm
# (the first sample above still counts).
_FIT_RISE_MM = 10.0
# Half-width of the stretch of outline whose fits give a point its slope, points (≈ ±35 mm).
_REGION = 12
# Rim slopes (height per mm outward) up to which a rim is taken to go on straight below the
# threshold, and from which rounded (tan 45°, tan 60°: a gently sloped rim meets the table at
# 30–40°, a dome's side steepens toward it), blended in between.
_STRAIGHT_BELOW = float(np.tan(np.radians(45.0)))
_ROUNDED_ABOVE = float(np.tan(np.radians(60.0)))
# Longest run of outline points along invalid pixels bridged by a straight line, points (a
# dark spot up to ~5 px across dents the outline over about this many).
_HOLE_RUN = 16
# Outline points on each side of such a run that the curve across it is fitted to.
_FLANK = 6
# Half-width of the stretch of outline over which a flying-pixel fringe is voted out, points.
_FRINGE = 3
# The slope of a vertical rim, height per mm (finite, so that medians count it).
_VERTICAL = 1e6
# Gentlest rim the slope fit believes (tan 20°): a flatter fit is noise.
_MIN_SLOPE = float(np.tan(np.radians(20.0)))


def footprint(cam: CameraModel, height: NDArray[np.float32], om: ObjectMask,
              centre_px: tuple[float, float], c: FeatureConfig
              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(N, 2) outline of the object on the table plane (base frame, mm) and the rim height
    measured at each of its points (mm)."""
    hh, ww = height.shape
    ring = _Ring.of(len(om.contour))
    px = om.contour.astype(np.float64) + np.array([om.u0, om.v0], np.float64)  # (N, 2): u, v
    # Outward normal from the outline's tangent.
    nrm = ring.normals(px)
    flip = ((px - centre_px) * nrm).sum(-1) < 0
    nrm[flip] = -nrm[flip]
    cu, cv_ = px[:, 0], px[:, 1]
    nu, nv = nrm[:, 0], nrm[:, 1]
    # Heights on the outline and the pixels inward from it (NaN = invalid); then 1 and 2
    # pixels outward from it.
    kk = np.arange(-2, _SLOPE_PX, dtype=np.float64)
    uu = _between(np.rint(cu[:, None] - kk * nu[:, None]), 0, ww - 1).astype(np.intp)
    vv = _between(np.rint(cv_[:, None] - kk * nv[:, None]), 0, hh - 1).astype(np.intp)
    hk = height[vv, uu].astype(np.float64)
    su, sv, hs = uu[:, 2:], vv[:, 2:], hk[:, 2:]
    # An invalid outline pixel (a return lost at grazing incidence) stands as high as the first
    # valid pixel inside it.
    own = hs[:, 0].copy()
    for j in range(1, 4):
        own = np.where(np.isfinite(own), own, hs[:, j])
    rim = rim_heights(own, c.window_px // 2, ring)
    if not np.all(np.isfinite(rim)):
        fill = median(rim) if np.any(np.isfinite(rim)) else c.min_height_mm
        rim = np.where(np.isfinite(rim), rim, fill)
    own = np.where(np.isfinite(own), own, rim)
    # the outline pixel shifted half a pixel outward: the outline then runs along pixel edges
    hidden = rays_to_plane(cam, cu + 0.5 * nu, cv_ + 0.5 * nv,
                           c.rim_height_fraction * np.maximum(rim, 0.0))[:, :2]
    # the outline borders invalid pixels, not the table: nothing seen to extrapolate
    hole = np.asarray(~np.isfinite(hk[:, :2]).all(axis=1))
    hs[:, 0] = own
    seen = _seen_rim(cam, su, sv, hs, hidden, hole, c, ring)
    lo, hi = 1.25 * c.min_height_mm, 2.0 * c.min_height_mm
    w = _between((rim - lo) / (hi - lo), 0.0, 1.0)[:, None]
    out = _bridge((1.0 - w) * seen + w * hidden, hole, _HOLE_RUN, ring)
    # Flying pixels that pass the threshold in runs fringe a steep rim by a pixel here and
    # there, and the extents take the outermost point: each point's offset from the smoothed
    # outline is replaced by the median of its neighbours' (a fringe covering less than half of
    # any ±_FRINGE stretch goes).
    base = ring.mean(out, 3)
    nb = ring.normals(base)
    off = ring.nanmedian(((out - base) * nb).sum(-1), _FRINGE)
    return base + off[:, None] * nb, rim


def _seen_rim(cam: CameraModel, su: NDArray, sv: NDArray, hs: NDArray, ref: NDArray,
              hole: NDArray[np.bool_], c: FeatureConfig, ring: _Ring) -> NDArray:
    """Where a rim seen down to the threshold meets the table (see the module docstring).
    ``su, sv, hs``: (N, K) pixels inward from each outline point and their heights (column 0
    the outline pixel's, never NaN); ``ref``: the outline placed by the hidden-rim rule."""
    px, py = _plane_xy(cam, su, sv, np.where(np.isnan(hs), 0.0, hs))
    # outward normal on the table plane, from the outline placed by the hidden-rim rule
    n = ring.normals(ref)
    o = np.stack([px[:, 0], py[:, 0]], axis=-1)
    n[((o - ref.mean(axis=0)) * n).sum(-1) < 0] *= -1.0
    # (N, K) outward distance from o
    d = (px - px[:, :1]) * n[:, :1] + (py - py[:, :1]) * n[:, 1:]
    # Only the rim's own stretch: inward up to the first sample well above the threshold (a
    # steep rim's next pixel is already there, and a dome curves away above). The outline
    # pixel itself is left out: it straddles the rim, so its return mixes body and table (a
    # time-of-flight pixel reports a blend), which flattens the profile.
    ok = np.isfinite(hs) & (hs > 0.0)
    band = hs <= c.min_height_mm + _FIT_RISE_MM
    upto = np.logical_and.accumulate(~ok | band, axis=1)
    wt = np.zeros(hs.shape)
    wt[:, 1:] = upto[:, :-1] & ok[:, 1:]
    h = np.where(wt > 0, hs, 0.0)
    cnt = wt.sum(1)
    inv = 1.0 / np.maximum(cnt, 1)
    dm = (wt * d).sum(1) * inv
    hm = (wt * h).sum(1) * inv
    dd = wt * (d - dm[:, None])
    sdd = (dd * (d - dm[:, None])).sum(1)
    sdh = (dd * (h - hm[:, None])).sum(1)
    slope = np.where((cnt >= 2) & (sdd > 1e-9), -sdh / np.maximum(sdd, 1e-9), np.nan)
    # A rim seen going down has two samples or more in the band; one (a pixel mixing body and
    # table, then the body well above) is a steep rim: vertical.
    slope = np.where(((wt > 0) & band).sum(1) >= 2, slope, _VERTICAL)
    # The rim's slope changes slowly along it and one pixel's fit is noisy: the median of the
    # neighbours' (±_REGION points); a fit that does not fall outward (a hole, a flying pixel)
    # is not counted, and where no neighbour has one the rim is vertical.
    slope = ring.nanmedian(np.where(slope > 0, slope, np.nan), _REGION)
    slope = np.where(np.isfinite(slope), np.maximum(slope, _MIN_SLOPE), _VERTICAL)
    # Below the threshold a gentle rim goes on straight (a cone's flank: the edge lies h/m
    # beyond a point at height h where the slope is m), a steep one is rounded (a dome's side,
    # h² ∝ distance from its foot: h/(2m)).
    rounded = _between((slope - _STRAIGHT_BELOW) / (_ROUNDED_ABOVE - _STRAIGHT_BELOW), 0.0, 1.0)
    edge = dm + hm / slope * (1.0 - 0.5 * rounded)
    # never inside the outline pixel, never beyond what the gentlest believable rim reaches;
    # nothing where the outline borders invalid pixels or stands high (a hidden rim)
    edge = _between(edge, 0.0, hs[:, 0] / _MIN_SLOPE)
    edge[hole | (hs[:, 0] > 3.0 * c.min_height_mm)] = np.nan
    # Each point's edge as a distance from a smoothed outline (the mask's own outline is ragged
    # by a pixel or two where noise crosses the threshold), then the median of the neighbours'.
    base = ring.mean(ref, 3)
    here = ((o - base) * n).sum(-1)  # the outline pixel, not extrapolated
    fit = ring.nanmedian(here + edge, 6)  # NaN edges stay NaN
    off = np.where(np.isfinite(fit) & ~hole, np.maximum(fit, here), here)
    return np.asarray(base + off[:, None] * n)


def _bridge(p: NDArray, gap: NDArray[np.bool_], max_run: int, ring: _Ring) -> NDArray:
    """Each run of at most ``max_run`` outline points flagged in ``gap`` replaced by the
    parabola that continues the outline on either side of it across the run.

    A dark or specular spot on a low rim takes a dent out of the mask (a high rim's are filled
    in ``object_mask``). A straight line across would still cut the rim's curve by its sagitta
    w²/8R, so the parabola through the ``_FLANK`` points on each side carries the outline over
    the spot. Measured on the tests' independent gently sloped renders (12 heads): centroid
    max 4.2 → 2.7 mm, length max 2.5 → 1.8 %. A spot wider than the head's end still shortens
    it (a 254 mm head: 4.4 → 4.1 %; the flanks are short too). Longer runs (a stretch of rim
    lost at grazing incidence) are left alone."""
    n = len(gap)
    if n < 4 * _FLANK or gap.all() or not (gap & gap[ring.nxt] & gap[ring.prv]).any():
        return p  # no run of three points or more (its middle point has both neighbours in it)
    start = int(np.argmin(gap))  # a point outside every run
    g = np.roll(gap, -start)
    q = np.roll(p, -start, axis=0)
    step = np.diff(g.astype(np.int8))
    b = np.nonzero(step == 1)[0] + 1
    e = np.nonzero(step == -1)[0] + 1
    if len(e) < len(b):
        e = np.append(e, n)  # the last run reaches the end; index 0 is outside
    # a gap of one or two points (an isolated dropout) dents the outline by less than a pixel
    keep = (e - b >= 3) & (e - b <= max_run)
    b, e = b[keep], e[keep]
    if not len(b):
        return p
    # All runs at once: each run's frame (x along its chord, y across), a least-squares
    # parabola y(x) through its flanks (3×3 normal equations per run), its points spread
    # evenly along the chord and lifted onto it.
    a0, a1 = q[b - 1], q[e % n]
    chord = a1 - a0
    span = np.maximum(np.hypot(chord[:, 0], chord[:, 1]), 1e-9)
    ex = chord / span[:, None]
    ey = np.stack([-ex[:, 1], ex[:, 0]], axis=-1)
    k = np.arange(_FLANK)
    flank = np.concatenate([b[:, None] - _FLANK + k, e[:, None] + k], axis=1) % n
    rel = q[flank] - a0[:, None, :]
    fx = (rel * ex[:, None, :]).sum(-1)
    fy = (rel * ey[:, None, :]).sum(-1)
    vdm = np.stack([np.ones_like(fx), fx, fx * fx], axis=-1)  # (R, 2F, 3)
    lhs = vdm.transpose(0, 2, 1) @ vdm + 1e-9 * np.eye(3)
    coef = np.linalg.solve(lhs, (vdm.transpose(0, 2, 1) @ fy[..., None]))[..., 0]
    length = e - b
    run = np.repeat(np.arange(len(b)), length)
    pos = np.arange(int(length.sum())) - np.repeat(np.cumsum(length) - length, length)
    gx = (pos + 1) / (length[run] + 1) * span[run]
    gy = coef[run, 0] + coef[run, 1] * gx + coef[run, 2] * gx * gx
    q[b[run] + pos] = a0[run] + gx[:, None] * ex[run] + gy[:, None] * ey[run]
    return np.roll(q, start, axis=0)


class _Ring:
    """Circular neighbourhoods along an outline of ``n`` points: index arrays built once per
    length (an outline has a few hundred points, so per-call overhead, not arithmetic, is what
    costs; ``np.roll`` and sliding windows cost several times these look-ups)."""

    _cache: ClassVar[dict[int, _Ring]] = {}

    def __init__(self, n: int) -> None:
        self.n = n
        self._win: dict[int, NDArray[np.intp]] = {}
        i = np.arange(n)
        self.ahead, self.behind = (i + 2) % n, (i - 2) % n
        self.nxt, self.prv = (i + 1) % n, (i - 1) % n

    @classmethod
    def of(cls, n: int) -> _Ring:
        ring = cls._cache.get(n)
        if ring is None:
            if len(cls._cache) > 256:
                cls._cache.clear()
            ring = cls._cache[n] = cls(n)
        return ring

    def window(self, k: int) -> NDArray[np.intp]:
        """(n, 2k+1) indices of each point's ±k neighbours."""
        w = self._win.get(k)
        if w is None:
            w = self._win[k] = (np.arange(self.n)[:, None] + np.arange(-k, k + 1)) % self.n
        return w

    def normals(self, p: NDArray) -> NDArray:
        """Unit normals (N, 2) of a closed polyline (N, 2): the tangent over ±2 points turned
        −90° (one consistent side; a zero tangent gives a zero normal)."""
        t = p[self.ahead] - p[self.behind]
        nrm = np.empty_like(t)
        nrm[:, 0], nrm[:, 1] = t[:, 1], -t[:, 0]
        return nrm / np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]

    def mean(self, p: NDArray, k: int) -> NDArray:
        """Running mean of points (N, 2) over 2k+1 neighbours."""
        pad = np.concatenate([p[-k:], p, p[:k]])
        cs = np.cumsum(np.concatenate([np.zeros((1, p.shape[1])), pad]), axis=0)
        return np.asarray((cs[2 * k + 1:] - cs[:-2 * k - 1]) / (2 * k + 1))

    def nanmedian(self, x: NDArray, k: int) -> NDArray:
        """Running median over 2k+1 neighbours, NaN ignored (NaN where all are)."""
        srt = np.sort(x[self.window(k)], axis=1)  # NaN sort last
        cnt = np.isfinite(srt).sum(axis=1)
        rows = np.arange(self.n)
        lo = srt[rows, np.maximum((cnt - 1) // 2, 0)]
        hi = srt[rows, np.maximum(cnt // 2, 0)]
        return np.where(cnt > 0, 0.5 * (lo + hi), np.nan)

    def sorted_window(self, x: NDArray, k: int) -> NDArray:
        return np.sort(x[self.window(k)], axis=1)


def rim_heights(x: NDArray, k: int, ring: _Ring | None = None) -> NDArray:
    """Circular running upper quantile (2nd largest finite value of 2k+1) of outline heights.

    Flying pixels along a depth edge report a blend of object and table, always lower than the
    rim they replace, and dropouts are NaN; the 2nd largest of a few neighbours along the
    outline skips both while one noisy high pixel cannot win alone."""
    ring = ring or _Ring.of(len(x))
    srt = ring.sorted_window(np.where(np.isfinite(x), x, -np.inf), k)
    cnt = np.isfinite(srt).sum(axis=1)
    pick = np.where(cnt >= 2, srt[:, -2], srt[:, -1])
    return np.where(cnt > 0, pick, np.nan)


def _between(x: NDArray, lo: float | NDArray, hi: float | NDArray) -> NDArray:
    """``np.clip`` without its per-call overhead (several times the arithmetic at this size)."""
    return np.minimum(np.maximum(x, lo), hi)


_RAYS: dict[tuple, NDArray[np.float64]] = {}


def _plane_xy(camera: CameraModel, u: NDArray[np.intp], v: NDArray[np.intp], z: NDArray
              ) -> tuple[NDArray, NDArray]:
    """``rays_to_plane`` for whole pixels (u, v) in arrays of any shape, base-frame (x, y)
    only: each pixel's ray looked up in a per-camera table (the (N, K) samples of the slope
    fit)."""
    key = camera_key(camera)
    rays = _RAYS.get(key)
    if rays is None:
        vv, uu = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
        ray = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy,
                        np.ones_like(uu)], axis=-1)
        rays = ray @ camera.base_from_camera[:3, :3].T
        if len(_RAYS) > 8:
            _RAYS.clear()
        _RAYS[key] = rays
    t = camera.base_from_camera
    d = rays[v, u]
    lam = (z - t[2, 3]) / d[..., 2]
    return t[0, 3] + lam * d[..., 0], t[1, 3] + lam * d[..., 1]


def rays_to_plane(camera: CameraModel, u: NDArray, v: NDArray, z: NDArray) -> NDArray:
    """Base-frame points where the rays of pixels (u, v) reach height z (base frame)."""
    t = camera.base_from_camera
    ray = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy,
                    np.ones_like(u)], axis=-1)
    d = ray @ t[:3, :3].T
    lam = (z - t[2, 3]) / d[:, 2]
    return np.asarray(t[:3, 3] + lam[:, None] * d)


def polygon_moments(p: NDArray) -> tuple[float, NDArray, NDArray]:
    """Area, centroid (2,) and covariance (2, 2) of a simple polygon (Green's theorem)."""
    o = p.mean(axis=0)
    x, y = p[:, 0] - o[0], p[:, 1] - o[1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cr = x * y1 - x1 * y
    a = cr.sum() / 2.0
    if abs(a) < 1e-9:
        return 0.0, o, np.zeros((2, 2))
    cx = ((x + x1) * cr).sum() / (6 * a)
    cy = ((y + y1) * cr).sum() / (6 * a)
    ixx = ((x * x + x * x1 + x1 * x1) * cr).sum() / (12 * a)
    iyy = ((y * y + y * y1 + y1 * y1) * cr).sum() / (12 * a)
    ixy = ((x * y1 + 2 * x * y + 2 * x1 * y1 + x1 * y) * cr).sum() / (24 * a)
    cov = np.array([[ixx - cx * cx, ixy - cx * cy], [ixy - cx * cy, iyy - cy * cy]])
    return abs(a), o + np.array([cx, cy]), cov


def extents(poly: NDArray, ax: NDArray) -> tuple[float, float, float, float]:
    """How far the polygon reaches along ``ax`` and across it (``ax`` turned +90°), from its
    own origin: (s_min, s_max, t_min, t_max), mm."""
    s, t = poly @ ax, poly @ np.array([-ax[1], ax[0]])
    return float(s.min()), float(s.max()), float(t.min()), float(t.max())


def chords(poly: NDArray, a: NDArray, ax: NDArray, s0: NDArray) -> NDArray:
    """Widths of the polygon across the axis ``ax`` at positions s0 (mm along ax from a)."""
    q = poly - a
    s = q @ ax
    t = q @ np.array([-ax[1], ax[0]])
    s1, t1 = np.roll(s, -1), np.roll(t, -1)
    ds = s1 - s
    ds[ds == 0] = np.nan  # edges along t never cross a line of constant s properly
    f = (s0[:, None] - s[None, :]) / ds[None, :]  # (positions, edges)
    cross = (f >= 0) & (f < 1)
    tc = np.where(cross, t[None, :] + f * (t1 - t)[None, :], np.nan)
    has = cross.any(axis=1)
    out = np.full(s0.shape, np.nan)
    out[has] = np.nanmax(tc[has], axis=1) - np.nanmin(tc[has], axis=1)
    return out
