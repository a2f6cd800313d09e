"""Height image → blobs → the one object's mask and outline in the image.

Blobs are what stands higher than the threshold after a 3×3 opening, labelled 8-connected on the
bounding box of what is left. The object's mask is its blob grown down the low rim, with invalid
pixels in its notches filled; its outline is refused when a deep notch says two objects touch.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from policies.features.config import FeatureConfig, FeatureError

OPEN3 = np.ones((3, 3), np.uint8)
# Closes channels a few px wide (holes next to the rim, pixels lost to the opening) but not the
# wide V between two touching heads.
_NOTCH_CLOSE = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))


@dataclass(frozen=True)
class Blob:
    label: int  # label in the connected-components image
    area_px: int
    centroid_px: tuple[float, float]  # (u, v) image coordinates of the blob's pixel centroid
    bbox: tuple[int, int, int, int]  # (u0, v0, width, height), pixels
    touches_edge: bool  # bbox within edge_margin_px of the border of the image passed in


def segment(height: NDArray[np.float32], cfg: FeatureConfig
            ) -> tuple[NDArray[np.int32], list[Blob]]:
    """Label image and the blobs of at least ``min_blob_area_px``, largest first."""
    # NaN compares False, so invalid pixels are never object here.
    raw = np.greater(height, cfg.min_height_mm).view(np.uint8)
    # A 3x3 opening drops flying pixels and speckle hanging off the outline.
    mask = np.asarray(cv2.morphologyEx(raw, cv2.MORPH_OPEN, OPEN3), dtype=np.uint8)
    hh, ww = height.shape
    labels = np.zeros((hh, ww), np.int32)
    # Label only the bounding box of what is left: the table is empty, and labelling a full
    # frame costs ten times more than the few objects in it.
    x0, y0, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        return labels, []
    n, lab, stats, cents = cv2.connectedComponentsWithStats(
        np.ascontiguousarray(mask[y0:y0 + bh, x0:x0 + bw]), connectivity=8)
    labels[y0:y0 + bh, x0:x0 + bw] = lab
    m = cfg.edge_margin_px
    blobs = []
    for i in range(1, n):
        bx, by, bbw, bbh, area = (int(q) for q in stats[i])
        if area < cfg.min_blob_area_px:
            continue
        bx, by = bx + x0, by + y0
        edge = bx <= m or by <= m or bx + bbw >= ww - m or by + bbh >= hh - m
        blobs.append(Blob(i, area, (float(cents[i, 0]) + x0, float(cents[i, 1]) + y0),
                          (bx, by, bbw, bbh), bool(edge)))
    blobs.sort(key=lambda b: -b.area_px)
    return labels, blobs


def find_blobs(height: NDArray, cfg: FeatureConfig | None = None) -> list[Blob]:
    """Blobs higher than ``cfg.min_height_mm`` and at least ``cfg.min_blob_area_px`` large in a
    height image (or a region of it), largest first. ``touches_edge`` refers to the border of
    the array passed in."""
    c = cfg or FeatureConfig()
    h = np.asarray(height, dtype=np.float32)
    if h.ndim != 2 or h.size == 0:
        raise FeatureError(f"height image has shape {h.shape}; expected a non-empty 2-D array",
                           reason="invalid_image")
    return segment(h, c)[1]


@dataclass(frozen=True)
class ObjectMask:
    """The object's pixels in a region of interest around its blob."""

    u0: int  # the region's offset in the image, px
    v0: int
    mask: NDArray[np.uint8]  # (h, w) of the region: 1 = object (notch holes filled)
    contour: NDArray[np.float64]  # (N, 2) outer outline, region (u, v), pixel centres

    def full(self, shape: tuple[int, ...]) -> NDArray[np.bool_]:
        out = np.zeros(shape, bool)
        hh, ww = self.mask.shape
        out[self.v0:self.v0 + hh, self.u0:self.u0 + ww] = self.mask.astype(bool)
        return out


def object_mask(height: NDArray[np.float32], seg: NDArray[np.float32],
                labels: NDArray[np.int32], blob: Blob, c: FeatureConfig,
                sigma: float) -> ObjectMask:
    """The blob's mask, grown down its low rim, invalid pixels in its notches filled, and its
    outline; raises ``multiple_objects`` when the outline has a notch two touching objects
    leave. ``seg`` is the (possibly filtered) segmentation image, ``sigma`` its table noise."""
    hh, ww = height.shape
    u0, v0, bw, bh = blob.bbox
    pad = c.hole_fill_px + c.window_px
    ru0, rv0 = max(u0 - pad, 0), max(v0 - pad, 0)
    ru1, rv1 = min(u0 + bw + pad, ww), min(v0 + bh + pad, hh)
    hroi = height[rv0:rv1, ru0:ru1]
    sroi = seg[rv0:rv1, ru0:ru1]
    froi = np.isfinite(hroi)
    sub = (labels[rv0:rv1, ru0:ru1] == blob.label).view(np.uint8)
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (c.hole_fill_px, c.hole_fill_px))
    closed = cv2.morphologyEx(sub, cv2.MORPH_CLOSE, ker)
    # Grow the mask down to half the threshold where its rim is low (the near side of a body
    # standing on the table ends at the table): the threshold alone would shorten the
    # footprint there. Not where the rim is high — those neighbours are flying pixels.
    # (On the segmentation image, and never into the table's noise.)
    low = np.greater(sroi, max(0.5 * c.min_height_mm, 3.0 * sigma))
    for _ in range(2):
        low_rim = (sub.astype(bool) & ~np.greater(sroi, 3.0 * c.min_height_mm)).view(np.uint8)
        sub = (sub.astype(bool) | (cv2.dilate(low_rim, OPEN3).astype(bool) & low)).view(
            np.uint8)
    # The closing may fill only invalid pixels: a valid table pixel between two objects stays
    # table.
    filled = (sub.astype(bool) | (closed.astype(bool) & ~froi)).astype(np.uint8)
    # A time-of-flight camera loses its returns where it sees a surface at grazing incidence:
    # the last pixel of a steep rim before the table are invalid, not table. Invalid
    # pixels next to the mask where it stands high are taken as object.
    seed = (filled.astype(bool) & np.greater(hroi, 2.0 * c.min_height_mm)).view(np.uint8)
    filled = (filled.astype(bool) | (cv2.dilate(seed, OPEN3).astype(bool) & ~froi)).astype(
        np.uint8)
    contours, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cont_i = max(contours, key=len)
    if len(cont_i) < 8:
        raise FeatureError("object outline too small to measure", reason="no_object")
    # Notch test on the mask closed over channels a few px wide (holes next to the rim,
    # pixels lost to the opening); the V where two heads touch is far wider.
    # Invalid pixels inside the outline's convex hull count as object here: a hole in the rim
    # is no gap between two objects.
    hull_mask = np.zeros_like(filled)
    cv2.fillConvexPoly(hull_mask, cv2.convexHull(cont_i), 1)
    cand = (filled.astype(bool) | (hull_mask.astype(bool) & ~froi)).view(np.uint8)
    shut = cv2.morphologyEx(cand, cv2.MORPH_CLOSE, _NOTCH_CLOSE)
    cs, _ = cv2.findContours(shut, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    notch = deepest_notch(max(cs, key=len))
    if notch > c.max_notch_px:
        # Refused whatever ``multiple`` says: a merged blob is no object's state.
        raise FeatureError(f"the object's outline has a {notch:.0f} px notch: two objects "
                           "touch (or overlap); separate them so each lies on its own",
                           reason="multiple_objects", notch_px=notch)
    return ObjectMask(ru0, rv0, filled, cont_i[:, 0, :].astype(np.float64))


def deepest_notch(contour: NDArray) -> float:
    """Depth of the deepest convexity defect of an image contour, px."""
    try:
        hull = cv2.convexHull(contour, returnPoints=False)
        defects = cv2.convexityDefects(contour, hull)
    except cv2.error:  # a self-touching outline; no defect measurable
        return 0.0
    if defects is None or len(defects) == 0:
        return 0.0
    return float(defects.reshape(-1, 4)[:, 3].max()) / 256.0  # fixed point, 8 fraction bits
