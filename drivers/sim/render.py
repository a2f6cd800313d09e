"""Depth and colour rendering of the sim scene through the same CameraModel the features use.

Depth: per pixel ray cast onto the table plane (z = 0) and the heads' height fields (march from
the head's top plane to its base, then bisection; restricted to each head's pixel box), the
gripper as a flat-topped disc when it is over the table; then Kinect artefacts from
:class:`DepthNoise`. Colour: the same geometry seen by a co-located colour camera (Kinect v2
colour intrinsics at half size), a green head on a grey table, JPEG-encoded.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.sim.depth_noise import DepthNoise
from drivers.sim.lettuce import Lettuce, LettucePose
from policies.camera import CameraModel

Array = NDArray[np.float64]

GRIPPER_RADIUS = 60.0  # mm, footprint of palm + wrist seen from above
GRIPPER_TOP = 140.0  # mm above the TCP: the wrist flange the camera sees


@dataclass
class SceneView:
    lettuces: list[tuple[Lettuce, LettucePose]]
    gripper: tuple[Array, Array] | None  # (TCP position, rotation) when drawn


class _Rays:
    def __init__(self, cam: CameraModel) -> None:
        self.cam = cam
        u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
        d_cam = cam.pixel_to_camera(u, v, np.ones_like(u))
        r = cam.base_from_camera[:3, :3]
        self.d = np.asarray(d_cam @ r.T)  # base-frame direction per unit of camera z
        self.c = cam.base_from_camera[:3, 3].copy()
        dz = self.d[..., 2]
        if np.any(dz >= 0):
            raise ValueError("camera must look down at the table for the sim renderer")
        self.t_table = (0.0 - self.c[2]) / dz  # camera z of the table at each pixel

    def box(self, pts_base: Array) -> tuple[slice, slice] | None:
        p = self.cam.base_to_camera(pts_base)
        if np.any(p[:, 2] <= 1.0):
            return slice(0, self.cam.height), slice(0, self.cam.width)
        u, v = self.cam.project(p)
        u0, u1 = int(np.floor(u.min())) - 2, int(np.ceil(u.max())) + 3
        v0, v1 = int(np.floor(v.min())) - 2, int(np.ceil(v.max())) + 3
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, self.cam.width), min(v1, self.cam.height)
        if u0 >= u1 or v0 >= v1:
            return None
        return slice(v0, v1), slice(u0, u1)


def _cast_lettuce(rays: _Rays, lettuce: Lettuce, pose: LettucePose, depth: Array
                  ) -> tuple[tuple[slice, slice], NDArray[np.bool_], Array, Array] | None:
    """Write the head into ``depth``; return (pixel box, pixels it won, height share, u)."""
    a = lettuce.a * 1.25
    b = lettuce.b * (1 + lettuce.narrowing) * 1.25
    top = pose.z + lettuce.height * 1.15
    corners = np.array([[su * a, sv * b] for su in (-1, 1) for sv in (-1, 1)])
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    xy = corners @ np.array([[c, s], [-s, c]]) + [pose.x, pose.y]
    pts = np.array([[x, y, z] for x, y in xy for z in (pose.z, top)])
    box = rays.box(pts)
    if box is None:
        return None
    d = rays.d[box]
    t, h, q = _march(rays.c, d, lettuce, pose, top)
    hit = h > 0.5
    sub = depth[box]
    closer = hit & (t < sub)
    sub[closer] = t[closer]
    return box, closer, h / max(lettuce.height, 1.0), q[..., 0]


MARCH_STEPS = 16  # samples along each ray from the top plane to the base (≤ 11 mm apart)
BISECT_STEPS = 10  # then bisection of the first crossing: 11 mm / 2¹⁰ ≈ 0.01 mm


def _march(c: Array, d: Array, lettuce: Lettuce, pose: LettucePose, top: float
           ) -> tuple[Array, Array, Array]:
    """First hit of each ray (camera centre ``c``, directions ``d`` per unit of camera z) with
    the head's height field: march down from the top plane to the base plane, then bisect the
    first step where the ray is below the surface. A fixed-point iteration started on the
    base plane misses every ray that meets a steep wall above a base point outside the
    footprint (4–7 % of the head's pixels, measured against an exact ray-cast); marching
    from the top finds them. Returns (camera z of the hit or of the base plane, height at the
    hit (0 = missed), local point)."""
    shape = d.shape[:-1]
    dd = d.reshape(-1, 3)
    cz, dz = c[2], dd[:, 2]
    t0 = (top - cz) / dz  # top plane: above every point of the head
    t1 = (pose.z - cz) / dz  # base plane
    t_out = t1.copy()
    h_out = np.zeros(t1.shape)
    # only rays whose segment between the two planes passes over the footprint's bounding
    # ellipse can hit (the rest of the pixel box is table)
    qa = pose.to_local(c + t0[:, None] * dd)[:, :2]
    qb = pose.to_local(c + t1[:, None] * dd)[:, :2]
    scale = np.array([lettuce.a * 1.25, lettuce.b * (1 + lettuce.narrowing) * 1.25])
    pa, pb = qa / scale, qb / scale
    seg = pb - pa
    lam = np.clip(-(pa * seg).sum(1) / np.maximum((seg * seg).sum(1), 1e-12), 0.0, 1.0)
    near = np.hypot(*(pa + lam[:, None] * seg).T) <= 1.0
    idx = np.nonzero(near)[0]
    ta, tb, dv = t0[idx], t1[idx], dd[idx]

    def under(tk: Array, rows: NDArray[np.intp]) -> NDArray[np.bool_]:
        q = pose.to_local(c + tk[:, None] * dv[rows])
        return np.asarray(cz + tk * dv[rows, 2] <= pose.z + lettuce.height_local(q[:, 0],
                                                                                    q[:, 1]))

    lo, hi = ta.copy(), tb.copy()
    found = np.zeros(idx.shape, bool)
    active = np.arange(idx.size)
    prev = ta.copy()
    for k in range(1, MARCH_STEPS):  # the base plane itself is not a hit
        tk = ta[active] + (tb[active] - ta[active]) * (k / MARCH_STEPS)
        b = under(tk, active)
        hit_rows = active[b]
        lo[hit_rows], hi[hit_rows] = prev[hit_rows], tk[b]
        found[hit_rows] = True
        prev[active] = tk
        active = active[~b]
    # rays past the last sample: a sliver just over the base (a wall ending on the table)
    tk = tb[active] - (tb[active] - ta[active]) * 1e-6
    b = under(tk, active)
    hit_rows = active[b]
    lo[hit_rows], hi[hit_rows] = prev[hit_rows], tb[hit_rows]
    found[hit_rows] = True
    rows = np.nonzero(found)[0]
    lo, hi = lo[rows], hi[rows]
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        b = under(mid, rows)
        hi = np.where(b, mid, hi)
        lo = np.where(b, lo, mid)
    sel = idx[rows]
    t_out[sel] = hi
    # the hit's height from the ray itself (the surface there, within the bisection width)
    h_out[sel] = cz + hi * dz[sel] - pose.z
    q = pose.to_local(c + t_out[:, None] * dd)
    return t_out.reshape(shape), h_out.reshape(shape), q.reshape(*shape, 3)


def _cast_gripper(rays: _Rays, pos: Array, depth: Array
                  ) -> tuple[tuple[slice, slice], Array] | None:
    z_top = pos[2] + GRIPPER_TOP
    ang = np.linspace(0, 2 * np.pi, 9)[:-1]
    ring = np.stack([pos[0] + GRIPPER_RADIUS * np.cos(ang),
                     pos[1] + GRIPPER_RADIUS * np.sin(ang), np.full(8, z_top)], axis=1)
    box = rays.box(ring)
    if box is None or z_top >= rays.c[2] - 1.0:
        return None
    d = rays.d[box]
    t = (z_top - rays.c[2]) / d[..., 2]
    p = rays.c + t[..., None] * d
    inside = np.hypot(p[..., 0] - pos[0], p[..., 1] - pos[1]) <= GRIPPER_RADIUS
    sub = depth[box]
    closer = inside & (t < sub)
    sub[closer] = t[closer]
    return box, closer


class Renderer:
    def __init__(self, camera: CameraModel, noise: DepthNoise,
                 color_size: tuple[int, int] = (960, 540), jpeg_quality: int = 80,
                 texture_seed: int = 0) -> None:
        self.camera = camera
        self.noise = noise
        self.rays = _Rays(camera)
        w, h = color_size
        # Kinect v2 colour: fx ≈ 1081 px at 1920×1080 → scaled to the configured size.
        f = 1081.37 * w / 1920.0
        self.color_camera = CameraModel(width=w, height=h, fx=f, fy=f, cx=w / 2, cy=h / 2,
                                        base_from_camera=camera.base_from_camera.copy())
        self.color_rays = _Rays(self.color_camera)
        self.jpeg_quality = jpeg_quality
        rng = np.random.default_rng(texture_seed)
        # A fixed table texture (the same table every frame, as in a real cell).
        tex = rng.normal(0.0, 6.0, (h // 4 + 1, w // 4 + 1)).astype(np.float32)
        grey = np.clip(128.0 + cv2.resize(tex, (w, h), interpolation=cv2.INTER_LINEAR), 0, 255)
        self._table = np.repeat(grey.astype(np.uint8)[..., None], 3, axis=2)
        self._leaf_tex = rng.normal(0.0, 12.0, (h, w)).astype(np.float32)

    def ideal_depth(self, view: SceneView) -> Array:
        """Noise-free depth (float mm along the optical axis)."""
        depth = self.rays.t_table.copy()
        for lettuce, pose in view.lettuces:
            _cast_lettuce(self.rays, lettuce, pose, depth)
        if view.gripper is not None:
            _cast_gripper(self.rays, view.gripper[0], depth)
        return depth

    def depth(self, view: SceneView, rng: np.random.Generator) -> NDArray[np.uint16]:
        cam = self.camera
        return self.noise.apply(self.ideal_depth(view), rng, (cam.fx, cam.fy, cam.cx, cam.cy))

    def color_jpeg(self, view: SceneView) -> NDArray[np.uint8]:
        cam = self.color_rays
        depth = cam.t_table.copy()
        img = self._table.copy()
        for lettuce, pose in view.lettuces:
            hit = _cast_lettuce(cam, lettuce, pose, depth)
            if hit is None:
                continue
            box, won, shade, u = hit
            root = lettuce.root_share(u)[won]
            lum = (0.55 + 0.45 * shade[won]) + self._leaf_tex[box][won] / 255.0
            # BGR: dark green leaves → pale yellow-green root
            bgr = np.stack([(40 + 60 * root) * lum, (150 + 50 * root) * lum,
                            (60 + 90 * root) * lum], axis=1)
            img[box][won] = np.clip(bgr, 0, 255).astype(np.uint8)
        if view.gripper is not None:
            g = _cast_gripper(cam, view.gripper[0], depth)
            if g is not None:
                img[g[0]][g[1]] = 55
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:  # pragma: no cover - cv2 only fails on an empty image
            raise RuntimeError("JPEG encoding failed")
        return np.asarray(buf, np.uint8).reshape(-1)
