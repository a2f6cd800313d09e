"""Depth and reference images → the height image along the table normal, and its noise.

The table is the plane z = 0 of the robot base frame; heights are along its normal, through the
camera model (``policies.camera.CameraModel``), so a tilted camera gives true heights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from policies.camera import CameraModel
from policies.features.config import FeatureError


@dataclass(frozen=True)
class Geometry:
    factor: NDArray[np.float32] | None  # per-pixel depth difference → height; None if ≡ 1
    camera_from_base: NDArray[np.float64]
    mm_per_px: float  # size of a pixel on the table at the image centre, mm


_GEOM_CACHE: dict[tuple, Geometry] = {}
_DEFAULT_CAMERA: list[CameraModel] = []


def default_camera() -> CameraModel:
    if not _DEFAULT_CAMERA:
        _DEFAULT_CAMERA.append(CameraModel())
    return _DEFAULT_CAMERA[0]


def camera_key(camera: CameraModel) -> tuple:
    return (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy,
            np.asarray(camera.base_from_camera, dtype=float).tobytes())


def geometry(camera: CameraModel) -> Geometry:
    """Per-camera constants, cached. The height factor:

    A pixel's ray is (x', y', 1)·z in the camera frame. Points at depths d (object) and r
    (table, from the reference) on the same ray differ by (d − r)·ray, so the object's height
    above the table plane is (r − d)·(−n·ray), n the table normal (base z) in camera axes.
    For a camera looking straight down, −n·ray ≡ 1 and the height is exactly r − d; the factor
    is then skipped.
    """
    key = camera_key(camera)
    hit = _GEOM_CACHE.get(key)
    if hit is not None:
        return hit
    rot = camera.base_from_camera[:3, :3]
    n_cam = rot.T @ np.array([0.0, 0.0, 1.0])
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    k = -(n_cam[0] * (u - camera.cx) / camera.fx + n_cam[1] * (v - camera.cy) / camera.fy
          + n_cam[2])
    if np.any(k <= 0):
        raise FeatureError("the camera does not see the table plane from above with every "
                           "pixel; check camera.base_from_camera", reason="invalid_image")
    factor: NDArray[np.float32] | None = k.astype(np.float32)
    if np.allclose(k, 1.0, atol=1e-6):
        factor = None
    # Distance from the camera to the table along the optical axis, over the focal length.
    dist = camera.base_from_camera[2, 3] / max(float(k[int(camera.cy), int(camera.cx)]), 1e-6)
    geo = Geometry(factor, np.asarray(camera.camera_from_base), float(dist) / camera.fx)
    if len(_GEOM_CACHE) > 8:
        _GEOM_CACHE.clear()
    _GEOM_CACHE[key] = geo
    return geo


def _as_depth(img: object, name: str, camera: CameraModel) -> NDArray:
    if not isinstance(img, np.ndarray):
        raise FeatureError(f"{name} image is a {type(img).__name__}, not a numpy array",
                           reason="invalid_image", image=name)
    if img.dtype not in (np.uint16, np.float32, np.float64):
        raise FeatureError(f"{name} image has dtype {img.dtype}; expected uint16 or float32 "
                           "millimetres", reason="invalid_image", image=name)
    if img.shape != (camera.height, camera.width):
        raise FeatureError(f"{name} image has shape {img.shape}; the camera model expects "
                           f"({camera.height}, {camera.width}) — check the camera config or "
                           "the image", reason="invalid_image", image=name)
    return img


def height_image(depth: NDArray, reference: NDArray,
                 camera: CameraModel | None = None) -> NDArray[np.float32]:
    """Height above the table along its normal, mm, float32 (H, W); NaN where either image is
    invalid (0 or NaN). Uses the camera model (see ``geometry``)."""
    return height_and_invalid(depth, reference, camera or default_camera())[0]


def height_and_invalid(depth: NDArray, reference: NDArray, cam: CameraModel
                       ) -> tuple[NDArray[np.float32], int]:
    """Height image and its number of invalid pixels."""
    d = _as_depth(depth, "depth", cam)
    r = _as_depth(reference, "reference", cam)
    geo = geometry(cam)
    if d.dtype == np.uint16 and r.dtype == np.uint16:
        # converted inside the subtraction: a third of the time of converting both first
        h = cv2.subtract(r, d, dtype=cv2.CV_32F)
        bad = cv2.min(d, r) == 0
    else:
        df = d.astype(np.float32, copy=False)
        rf = r.astype(np.float32, copy=False)
        h = cv2.subtract(rf, df)
        # ~(x > 0) is True for 0, negatives and NaN alike.
        bad = ~(df > 0)
        bad |= ~(rf > 0)
    if geo.factor is not None:
        h = cv2.multiply(h, geo.factor)
    h[bad] = np.nan
    return np.asarray(h, dtype=np.float32), int(np.count_nonzero(bad))


# --------------------------------------------------------------------------- noise

def median(x: NDArray) -> float:
    """Median of the non-NaN values (NaN if none); np.nanmedian costs 10x more on small sets."""
    w = np.sort(x[x == x], axis=None)
    n = w.size
    return 0.5 * float(w[(n - 1) // 2] + w[n // 2]) if n else math.nan


def table_sigma(height: NDArray, med: float, limit: float) -> float:
    """Robust σ (1.4826·MAD) of the heights within ``limit`` of the table level, on a 1/16
    subsample of the frame (the object and holes left out), mm."""
    hs = height[::4, ::4]
    hs = hs[np.abs(hs - med) < limit]  # NaN compares False
    if hs.size < 100:
        return 0.0
    return 1.4826 * median(np.abs(hs - median(hs)))


def median_filtered(height: NDArray[np.float32]) -> NDArray[np.float32]:
    """5×5 median of the height image; invalid pixels stay invalid (they count as table in the
    median, so a hole on the object widens a little rather than spreading)."""
    valid = np.isfinite(height)
    out = cv2.medianBlur(np.where(valid, height, np.float32(0.0)).astype(np.float32), 5)
    out[~valid] = np.nan
    return np.asarray(out, dtype=np.float32)
