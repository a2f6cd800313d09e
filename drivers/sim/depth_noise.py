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
incidence angle. Not modelled: the growth with incidence angle (the noise here depends on range
only); the feature extractor is tested at 3–5× this noise (issue 9), which covers the heads'
steep flanks.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray


@dataclass
class DepthNoise:
    # σ of depth noise at 1 m, mm (Kinect v2: ~1–3 mm near 1 m, Corti et al. 2016 above);
    # grows with the square of range
    sigma_at_1m: float = 1.5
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

    def apply(self, depth_mm: NDArray, rng: np.random.Generator) -> NDArray[np.uint16]:
        """Ideal depth (float mm, 0/NaN = no return) → a noisy uint16 Kinect frame."""
        z = np.nan_to_num(np.asarray(depth_mm, dtype=np.float64), nan=0.0)
        valid = z > 0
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
        sigma = self.sigma_at_1m * (out / 1000.0) ** 2
        out = out + rng.standard_normal(z.shape) * sigma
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
