"""Kinect v2 depth artefacts applied to an ideal depth image (shared by the sim camera and the
feature tests, so both see the same sensor).

Public figures this follows: depth error of a few millimetres near 1 m growing with range, zeros
where depth is invalid (out of range, dropouts, dark/specular spots), and flying pixels along
depth discontinuities (a pixel straddling an edge reports a depth between the two surfaces).
Sources (Kinect v2, time of flight): Corti, Giancola, Mainetti & Sala, "A metrological
characterization of the Kinect V2 time-of-flight camera", Robotics and Autonomous Systems 75
(2016): the random uncertainty grows with depth and with the radial coordinate, 1.5 mm to tens
of mm by scene; Sarbolandi, Lefloch & Kolb, "Kinect range sensing: structured-light versus
time-of-flight Kinect", CVIU 139 (2015), arXiv 1505.05459: flying pixels, multipath, error vs
incidence angle. The axial noise is the model of Fankhauser, Bloesch, Rodriguez, Kaestner,
Hutter & Siegwart, "Kinect v2 for Mobile Robot Navigation: Evaluation and Modeling", ICAR 2015
(doi 10.1109/ICAR.2015.7251485), in distance z (m) and the incidence angle θ between the line
of sight and the surface normal:
σ_z(z, θ) = 1.5 − 0.5 z + 0.3 z² + 0.1 z^1.5 · θ² / (π/2 − θ)²  mm  (indoors; 1.3 mm at 1 m).
Read, as code, in two implementations that cite that paper (its own text is not in reach of
the search tool, which holds the abstract only): intelligent-control-lab/Kinect_Smoothing,
kinect_smoothing/depth_image_smoothing.py (``_axial_noise_pf``), and a human-scan renderer's
``add_depth_noise`` headed with the paper's title (the search index does not name its
repository): the same four coefficients in both; not checked against the PDF itself.
Until 2026-12-15 the range term here was 1.5 mm · z² (from Corti et al.); the paper's is
flatter (1.31 vs 1.82 mm at the cell's 1.1 m). ``sigma_at_1m``
scales the paper's range term (1.3 = as published), so a test can ask for k× the noise.
θ is found per pixel from the ideal depth image's own normals (the back-projected
neighbours' cross product), so any caller — the sim camera, the feature tests' scenes — gets it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from policies.camera import KINECT_V2_DEPTH

#: Fankhauser et al. 2015's axial range term, mm: c0 + c1 z + c2 z² with z in m (module doc)
RANGE_TERM_MM = (1.5, -0.5, 0.3)


@dataclass
class DepthNoise:
    # σ of a surface square to the camera at 1 m, mm: the range term is Fankhauser et al.'s
    # 1.5 − 0.5 z + 0.3 z² (z in m; 1.3 mm at 1 m, module doc) scaled to this (1.3 = as
    # published; the bed before 2026-12-15 17:00 had 1.5 mm · z²)
    sigma_at_1m: float = 1.3
    # σ added by a surface seen at incidence θ, mm at 1 m, × z^1.5 θ²/(π/2 − θ)²: Fankhauser
    # et al. 2015's 0.1 mm (module doc, read in Kinect_Smoothing's _axial_noise_pf): +0.4 mm
    # at 60°, +1.2 at 70°, +6.4 at 80° (1 m). 0 = range only (the bed before 2026-12-15 13:30)
    sigma_incidence: float = 0.1
    # incidence angle (deg) the term is evaluated at most: grazing pixels (the model diverges at
    # 90°) get the 80° σ; past it the Kinect mostly returns flying or no pixels anyway
    incidence_max_deg: float = 80.0
    # depth intrinsics (fx, fy, cx, cy, pixels) used to find the normals: Kinect v2's
    # (policies.camera.KINECT_V2_DEPTH); the sim camera passes its own
    intrinsics: tuple[float, float, float, float] = (
        float(KINECT_V2_DEPTH["fx"]), float(KINECT_V2_DEPTH["fy"]),
        float(KINECT_V2_DEPTH["cx"]), float(KINECT_V2_DEPTH["cy"]))
    # share of pixels that drop out to 0 at random (isolated invalid pixels)
    dropout: float = 0.01
    # number of small invalid blobs (holes) per frame, each a few pixels across
    holes: int = 6
    # hole radius range, pixels
    hole_radius: tuple[int, int] = (1, 4)
    # depth jump that counts as an edge for flying pixels, mm
    edge_jump: float = 30.0
    # probability that an edge pixel becomes a flying pixel (a mix of both sides)
    flying: float = 0.5
    # valid range of the sensor, mm (Kinect v2: 500–4500)
    min_range: float = 500.0
    max_range: float = 4500.0

    def __post_init__(self) -> None:
        for name in ("sigma_at_1m", "dropout", "flying", "edge_jump"):
            if getattr(self, name) < 0:
                raise ValueError(f"depth noise {name} must be >= 0")
        if not 0 <= self.dropout < 0.5:
            raise ValueError("depth noise dropout must be in [0, 0.5)")
        if self.sigma_incidence < 0:
            raise ValueError("depth noise sigma_incidence must be >= 0 (mm at 1 m)")
        if not 0 < self.incidence_max_deg < 90:
            raise ValueError("depth noise incidence_max_deg must be in (0, 90) degrees")
        if len(self.intrinsics) != 4 or not all(float(v) > 0 for v in self.intrinsics[:2]):
            raise ValueError("depth noise intrinsics must be (fx, fy, cx, cy) with fx, fy > 0")

    def incidence(self, depth_mm: NDArray,
                  intrinsics: tuple[float, float, float, float] | None = None) -> NDArray:
        """Incidence angle (rad) per pixel of an ideal depth image: the angle between the line
        of sight and the surface normal from the back-projected neighbours; 0 where a
        neighbour is missing or across a depth edge (those pixels are flying pixels' business)."""
        fx, fy, cx, cy = intrinsics if intrinsics is not None else self.intrinsics
        z = np.nan_to_num(np.asarray(depth_mm, dtype=np.float64), nan=0.0)
        h, w = z.shape
        # back-projected points (x, y, z) and their central differences along u and along v
        xu = ((np.arange(w, dtype=float) - cx) / fx)[None, :]
        yv = ((np.arange(h, dtype=float) - cy) / fy)[:, None]
        x, y = xu * z, yv * z
        a = [np.zeros_like(z) for _ in range(3)]
        b = [np.zeros_like(z) for _ in range(3)]
        for c, q in enumerate((x, y, z)):
            a[c][:, 1:-1] = q[:, 2:] - q[:, :-2]
            b[c][1:-1] = q[2:] - q[:-2]
        n = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
        nn = np.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
        pn = np.sqrt(x ** 2 + y ** 2 + z ** 2)
        cos = np.abs(n[0] * x + n[1] * y + n[2] * z) / np.maximum(nn * pn, 1e-12)
        theta = np.arccos(np.clip(cos, 0.0, 1.0))
        valid = z > 0
        ok = np.zeros_like(valid)
        ok[1:-1, 1:-1] = (valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2]
                          & valid[2:, 1:-1] & valid[:-2, 1:-1])
        jump = np.zeros_like(valid)
        # an edge is where the one-sided slopes disagree (a step), not a steep slope: a plane
        # seen at 80° has 17 mm per pixel at 1.1 m on both sides and keeps its angle
        mid = z[1:-1, 1:-1]
        jump[1:-1, 1:-1] = ((np.abs(z[1:-1, 2:] + z[1:-1, :-2] - 2 * mid) > self.edge_jump)
                            | (np.abs(z[2:, 1:-1] + z[:-2, 1:-1] - 2 * mid) > self.edge_jump))
        return np.where(ok & ~jump & (nn > 0), theta, 0.0)

    def sigma(self, z_mm: NDArray, theta: NDArray | float = 0.0) -> NDArray:
        """Axial σ (mm) at depth ``z_mm`` and incidence ``theta`` (rad): range term + angle
        term (module doc)."""
        zm = np.asarray(z_mm, dtype=np.float64) / 1000.0
        th = np.minimum(np.asarray(theta, dtype=np.float64), np.radians(self.incidence_max_deg))
        angle = th ** 2 / (np.pi / 2 - th) ** 2
        c0, c1, c2 = RANGE_TERM_MM
        shape = (c0 + c1 * zm + c2 * zm ** 2) / (c0 + c1 + c2)  # 1 at 1 m
        return np.asarray(self.sigma_at_1m * shape
                          + self.sigma_incidence * np.abs(zm) ** 1.5 * angle)

    def apply(self, depth_mm: NDArray, rng: np.random.Generator,
              intrinsics: tuple[float, float, float, float] | None = None
              ) -> NDArray[np.uint16]:
        """Ideal depth (float mm, 0/NaN = no return) → a noisy uint16 Kinect frame
        (``intrinsics``: the camera's (fx, fy, cx, cy) for the incidence; default Kinect v2's)."""
        z = np.nan_to_num(np.asarray(depth_mm, dtype=np.float64), nan=0.0)
        valid = z > 0
        theta = (self.incidence(z, intrinsics) if self.sigma_incidence > 0
                 else np.zeros(z.shape))
        out = z.copy()
        if self.flying > 0:
            # Flying pixels: where the 3x3 neighbourhood spans a big jump, report a blend.
            zmax = cv2.dilate(z.astype(np.float32), np.ones((3, 3), np.uint8))
            zmin = cv2.erode(np.where(valid, z, 1e9).astype(np.float32),
                             np.ones((3, 3), np.uint8))
            edge = valid & (zmax - zmin > self.edge_jump) & (zmin < 1e8)
            pick = edge & (rng.random(z.shape) < self.flying)
            t = rng.random(z.shape)
            out = np.where(pick, zmin + t * (zmax - zmin), out)
        out = out + rng.standard_normal(z.shape) * self.sigma(out, theta)
        invalid = ~valid | (out < self.min_range) | (out > self.max_range)
        if self.dropout > 0:
            invalid |= rng.random(z.shape) < self.dropout
        if self.holes > 0:
            mask = np.zeros(z.shape, np.uint8)
            h, w = z.shape
            for _ in range(self.holes):
                r = int(rng.integers(self.hole_radius[0], self.hole_radius[1] + 1))
                cv2.circle(mask, (int(rng.integers(0, w)), int(rng.integers(0, h))), r, 1, -1)
            invalid |= mask.astype(bool)
        return np.where(invalid, 0, np.rint(out)).astype(np.uint16)
