"""The state of the one object in view: extraction from depth, the direction rule, a/b/c.

See ``policies.features`` (the package docstring) for every term of the state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from policies.camera import CameraModel
from policies.columns import STATE_COLUMNS
from policies.features.blobs import OPEN3, Blob, object_mask, segment
from policies.features.config import FeatureConfig, FeatureError
from policies.features.height import (
    default_camera,
    geometry,
    height_and_invalid,
    median,
    median_filtered,
    table_sigma,
)
from policies.features.outline import chords, extents, footprint, polygon_moments


@dataclass
class Features:
    state: NDArray[np.float64]  # (12,), STATE_COLUMNS order
    mask: NDArray[np.bool_]  # (H, W) the object's pixels (holes in notches filled)
    height: NDArray[np.float32]  # (H, W) height image, mm, NaN = invalid
    centroid_px: tuple[float, float]  # (u, v) of the surface seen above a
    axis_px: NDArray[np.float64]  # (2, 2) image (u, v) of the major-axis ends [root, leaf]
    axis_base: NDArray[np.float64]  # (2, 3) the same ends on the table, base frame, mm
    points_base: dict[str, NDArray[np.float64]]  # "a", "b", "c" → (3,) surface points, mm
    points_px: dict[str, tuple[float, float]]  # "a", "b", "c" → (u, v) pixel that sees them
    outline_base: NDArray[np.float64]  # (N, 2) footprint outline on the table plane, mm
    blob: Blob
    flags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def ambiguous_direction(self) -> bool:
        return "ambiguous_direction" in self.flags

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(STATE_COLUMNS, self.state, strict=True)}


_DEFAULT_CFG = FeatureConfig()


def _window(img: NDArray, u: float, v: float, half: int) -> NDArray:
    iu, iv = round(u), round(v)
    hh, ww = img.shape
    return img[max(iv - half, 0):min(iv + half + 1, hh), max(iu - half, 0):min(iu + half + 1, ww)]


def _robust(img: NDArray, u: float, v: float, half: int) -> float:
    """Median ignoring NaN over a window, widened up to 3x when it is all invalid."""
    for grow in (1, 2, 3):
        m = median(_window(img, u, v, half * grow))
        if m == m:
            return m
    return math.nan


# Grid over each half of the footprint for the direction rule: fractions of length along the
# axis (the middle tenth left out) and of width across it (the steep flanks left out).
_GRID_S = np.linspace(0.05, 0.45, 9)
_GRID_T = np.linspace(-0.1, 0.1, 3)


def _half_heights(cam: CameraModel, height: NDArray, a: NDArray, ax: NDArray, length: float,
                  width: float, h0: float) -> tuple[float, float]:
    """Mean surface height over a table-plane grid on the +ax and −ax halves of the footprint.

    Each grid point (x, y) is looked up at the pixel that sees the surface above it (project
    at a guessed height, read the height there, re-project), so perspective does not favour
    the half facing the camera the way a plain mean over mask pixels would."""
    perp = np.array([-ax[1], ax[0]])
    sg, tg = np.meshgrid(_GRID_S * length, _GRID_T * width)
    ss, tt = sg.ravel(), tg.ravel()
    cfb = geometry(cam).camera_from_base
    hh, ww = height.shape
    sgn = np.concatenate([ss, -ss])
    xy = a + np.outer(sgn, ax) + np.outer(np.concatenate([tt, tt]), perp)
    hz = np.full(len(xy), max(h0, 0.0))
    hn = hz
    for _ in range(3):
        p = np.column_stack([xy, hz]) @ cfb[:3, :3].T + cfb[:3, 3]
        u, v = cam.project(p)
        iu = np.clip(np.rint(u).astype(int), 0, ww - 1)
        iv = np.clip(np.rint(v).astype(int), 0, hh - 1)
        hn = height[iv, iu].astype(np.float64)
        hz = np.where(np.isfinite(hn), np.maximum(hn, 0.0), hz)
    ok = np.isfinite(hn)
    pos, neg = ok & (sgn > 0), ok & (sgn < 0)
    return (float(hn[pos].mean()) if np.any(pos) else math.nan,
            float(hn[neg].mean()) if np.any(neg) else math.nan)


def extract_state(depth: NDArray, reference: NDArray, camera: CameraModel | None = None,
                  cfg: FeatureConfig | None = None) -> Features:
    """The 12-dim state of the one lettuce in view (see the module docstring for every term,
    the direction rule and the failure reasons)."""
    cam = camera or default_camera()
    c = cfg or _DEFAULT_CFG
    geo = geometry(cam)
    height, n_bad = height_and_invalid(depth, reference, cam)
    n_valid = height.size - n_bad
    if n_valid < c.min_valid_fraction * height.size:
        raise FeatureError(f"only {n_valid / height.size:.0%} of the pixels are valid in both "
                           "the depth and the reference image; check the camera (covered, "
                           "out of range) and the reference image", reason="invalid_image")
    # The table dominates any frame; its median height must be near 0 if the reference fits.
    med = median(height[::8, ::8])
    if abs(med) > c.max_reference_offset_mm:
        raise FeatureError(f"the table lies {med:.0f} mm above the reference; the reference "
                           "image does not match this view — re-take the reference of the "
                           "empty table with the camera where it is now", reason="invalid_image",
                           offset_mm=med)

    # Noise: measured on the table (which dominates the frame); a noisy frame is median-
    # filtered, and the thresholds never sit inside the noise.
    # The filtered image decides only what is object and what is table (segmentation); every
    # height read afterwards comes from the unfiltered one through robust window statistics, so
    # the filter cannot pull the rim heights that place the outline.
    # Below ``smooth_above_mm`` nothing depends on the measured σ: a frame whose table was
    # partly replaced by the reference (the supervisor's pick-area frame) then gives exactly the
    # state of the whole frame.
    sigma = table_sigma(height, med, c.min_height_mm)
    seg = height
    if sigma > c.smooth_above_mm:
        seg = median_filtered(height)
        sigma = table_sigma(seg, med, c.min_height_mm)
    else:
        sigma = 0.0
    thr = max(c.min_height_mm, c.noise_k * sigma)
    if thr > c.min_height_mm:
        c = replace(c, min_height_mm=thr)
    # Something in the reference that is not in the frame reads as a hole below the table: a
    # connected region (the opening drops what noise alone puts there).
    below = cv2.morphologyEx(np.less(seg, -c.min_height_mm).view(np.uint8), cv2.MORPH_OPEN,
                             OPEN3)
    n_below = int(np.count_nonzero(below))
    if n_below >= c.min_blob_area_px:
        raise FeatureError(f"{n_below} px lie more than {c.min_height_mm:g} mm below the "
                           "table: the reference image is not of the empty table (or depth and "
                           "reference are swapped); re-take the reference with nothing on the "
                           "table", reason="invalid_image", n_below=n_below)

    labels, blobs = segment(seg, c)
    if not blobs:
        raise FeatureError(f"no object higher than {c.min_height_mm:g} mm and larger than "
                           f"{c.min_blob_area_px} px in view; place a lettuce in the pick area",
                           reason="no_object")
    flags: list[str] = []
    blob = blobs[0]
    if len(blobs) > 1:
        ratio = blobs[1].area_px / blob.area_px
        if ratio >= c.comparable_ratio:
            if c.multiple == "refuse":
                raise FeatureError(f"{len(blobs)} objects in view (the second is {ratio:.0%} "
                                   "of the largest); leave one lettuce in the pick area",
                                   reason="multiple_objects", n_objects=len(blobs))
            flags.append("multiple_objects")
        else:
            flags.append("small_extra_blobs")
    if blob.touches_edge:
        raise FeatureError("the object is cut by the image edge; move it fully into the "
                           "camera's view (into the pick area)", reason="cut_by_edge",
                           bbox=blob.bbox)

    # ---- the object's mask and its footprint on the table plane
    om = object_mask(height, seg, labels, blob, c, sigma)
    outline, rim = footprint(cam, height, om, blob.centroid_px, c)
    area, a_xy, cov = polygon_moments(outline)
    if area <= 0:
        raise FeatureError("object outline is degenerate", reason="no_object")
    evecs = np.linalg.eigh(cov)[1]
    ax = evecs[:, 1] / np.linalg.norm(evecs[:, 1])
    # the footprint's extents along its own axes, from a: ends of the major axis at s0, s1
    s0, s1, t0, t1 = extents(outline - a_xy, ax)
    length, width = s1 - s0, t1 - t0

    # ---- direction: toward the taller half (the root end)
    mean_pos, mean_neg = _half_heights(cam, height, a_xy, ax, length, width,
                                       median(rim))
    # Typical top height: where the look-ups of a, b, c start (fewer re-projections).
    known = [m for m in (mean_pos, mean_neg) if math.isfinite(m)]
    h_guess = sum(known) / len(known) if known else 0.0
    if mean_neg > mean_pos:
        ax, s0, s1 = -ax, -s1, -s0
    if not abs(mean_pos - mean_neg) >= c.direction_margin_mm:  # also when NaN
        flags.append("ambiguous_direction")
        if ax[0] < 0 or (ax[0] == 0 and ax[1] < 0):
            ax, s0, s1 = -ax, -s1, -s0
    theta = math.atan2(ax[1], ax[0])

    # ---- heights and widths at a, b, c
    hh, ww = height.shape
    half = c.window_px // 2
    cam_from_base = geo.camera_from_base

    def surface(xy: NDArray, name: str) -> tuple[float, float, float]:
        """Height above (x, y) and the pixel that sees it: project, read, re-project. If the
        reading keeps moving, the point is hidden behind a taller part: flagged."""
        hgt, uu, vv, moved = h_guess, 0.0, 0.0, math.inf
        for _ in range(4):
            pc = cam_from_base[:3, :3] @ np.array([xy[0], xy[1], hgt]) + cam_from_base[:3, 3]
            pu_, pv_ = cam.project(pc)
            uu, vv = float(pu_), float(pv_)
            if not (0 <= uu < ww and 0 <= vv < hh):
                return math.nan, uu, vv
            hn = _robust(height, uu, vv, half)
            if not math.isfinite(hn):
                return math.nan, uu, vv
            hn = max(hn, 0.0)
            moved, hgt = abs(hn - hgt), hn
            if moved < 0.5:
                break
        if moved > 0.5 * c.min_height_mm:
            flags.append(f"occluded_{name}")
        return hgt, uu, vv

    a_pt = a_xy
    b_pt = a_xy + 0.5 * s1 * ax  # halfway from a to the root end of the major axis
    c_pt = a_xy + 0.5 * s0 * ax  # … to the leaf end
    h_a, ua, va = surface(a_pt, "a")
    h_b, ub, vb = surface(b_pt, "b")
    h_c, uc, vc = surface(c_pt, "c")
    if not all(math.isfinite(v) for v in (h_a, h_b, h_c)):
        raise FeatureError("too many invalid pixels on the object to read its heights at "
                           "a, b, c; check the camera image (holes, reflections)",
                           reason="invalid_image")
    dwin = _window(np.asarray(depth), ua, va, half).astype(np.float64)
    dwin = dwin[dwin > 0]  # 0 and NaN are invalid depth
    d_a = median(dwin)
    z_a = float(cam.pixel_to_base(ua, va, d_a)[2]) if math.isfinite(d_a) else math.nan
    if not math.isfinite(z_a):
        raise FeatureError("no valid depth at the object's centroid", reason="invalid_image")
    band = 0.5 * c.window_px * geo.mm_per_px * np.linspace(-1.0, 1.0, 5)
    cw = chords(outline, a_xy, ax, np.concatenate([0.5 * s1 + band, 0.5 * s0 + band]))
    w_b, w_c = median(cw[:5]), median(cw[5:])
    if not (math.isfinite(w_b) and math.isfinite(w_c)):
        raise FeatureError("object outline does not cross its own axis at b or c",
                           reason="no_object")

    state = np.array([a_xy[0], a_xy[1], z_a, h_a, length, width, math.cos(theta),
                      math.sin(theta), h_b, w_b, h_c, w_c], dtype=np.float64)
    ends = np.array([[*(a_xy + s1 * ax), 0.0], [*(a_xy + s0 * ax), 0.0]])
    ends_cam = ends @ cam_from_base[:3, :3].T + cam_from_base[:3, 3]
    eu, ev = cam.project(ends_cam)
    return Features(
        state=state, mask=om.full(height.shape), height=height, centroid_px=(ua, va),
        axis_px=np.stack([eu, ev], axis=-1), axis_base=ends,
        points_base={"a": np.array([a_pt[0], a_pt[1], h_a]),
                     "b": np.array([b_pt[0], b_pt[1], h_b]),
                     "c": np.array([c_pt[0], c_pt[1], h_c])},
        points_px={"a": (ua, va), "b": (ub, vb), "c": (uc, vc)},
        outline_base=outline, blob=blob, flags=tuple(flags))
