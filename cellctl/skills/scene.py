"""The scene skill: what the camera's depth frame says about the cell's table.

One implementation for every path that turns a frame into a state or a verdict — the
supervisor's predict and verify, ``cellctl teach`` (the state at a demonstration's start and its
verify) and the direct demonstrations (``cellctl.teach.direct``) — so the policy is taught on
the state it is run on (docs/architecture.md, "one scene skill").

- **Table coordinates:** where each pixel's ray meets the table plane z = 0, base frame, mm.
- **Pick area:** the pixels whose table point lies in ``[layout] pick_area``.
- **Whole objects:** :meth:`Scene.pick_depth` keeps every object that touches the pick area in
  full and replaces everything else by the reference (empty table). A head whose footprint
  reaches past the area's edge, or whose top is seen there (a 150 mm tall head near
  y = -250 mm projects ~55 mm outward), stays whole: cutting it at the edge shortened the
  state's length by up to 140 mm and moved its centroid by up to 50 mm (measured on the sim's
  unseen batch). A lettuce already placed, or anything else on the table, is not the next one.
- **Presence:** verify's two questions — is an object still near where the lettuce was (within
  ``pick_radius`` of the state's centroid, inside the pick area), is one at the place point
  (within ``place_radius``) — answered with the features' own blob rule.
"""

from __future__ import annotations

from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from cellctl.settings import LayoutSettings
from policies import features as _features
from policies.camera import CameraModel
from policies.features import FeatureConfig, FeatureError, Features

Array = NDArray[np.float64]

# The dilation that grows a kept object by a few pixels: the edge's flying pixels and the low
# rim of a head belong to it too (9 px ≈ 27 mm on the table at 1.1 m)
_GROW = np.ones((9, 9), np.uint8)
# a frame with fewer valid pixels than this share is a camera fault (the features' own rule)
MIN_VALID = FeatureConfig().min_valid_fraction


class FeaturesLike(Protocol):
    """What the scene needs of ``policies.features`` (tests pass a fake with the same API)."""

    def extract_state(self, depth: Any, reference: Any, camera: Any) -> Features: ...

    def height_image(self, depth: Any, reference: Any, camera: Any) -> Any: ...

    def find_blobs(self, height: Any) -> list[Any]: ...


class Scene:
    """The cell's table seen through one camera model, with one layout.

    Table coordinates and the pick-area mask are fixed by the camera and the layout, so they
    are computed once. Every method is pure (no device I/O) and may run in a worker thread.
    """

    def __init__(self, layout: LayoutSettings, camera: CameraModel,
                 features: FeaturesLike | None = None) -> None:
        self.layout = layout
        self.camera = camera
        self.features: FeaturesLike = features if features is not None else _features
        self._table_xy: tuple[Array, Array] | None = None
        self._pick: NDArray[np.bool_] | None = None

    # ------------------------------------------------------------------ fixed geometry
    @property
    def table_xy(self) -> tuple[Array, Array]:
        """Base-frame (x, y) where each pixel's ray meets the table plane z = 0, mm."""
        if self._table_xy is None:
            cam = self.camera
            v, u = np.mgrid[0:cam.height, 0:cam.width].astype(float)
            rays = cam.pixel_to_camera(u, v, np.ones_like(u))  # (H, W, 3) at z_cam = 1
            t = np.asarray(cam.base_from_camera, dtype=float)
            d = rays @ t[:3, :3].T
            o = t[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                k = -o[2] / d[..., 2]
            self._table_xy = (o[0] + k * d[..., 0], o[1] + k * d[..., 1])
        return self._table_xy

    @property
    def pick_mask(self) -> NDArray[np.bool_]:
        """Pixels whose table point lies in ``[layout] pick_area``."""
        if self._pick is None:
            x, y = self.table_xy
            a = self.layout.pick_area
            self._pick = (x >= a[0]) & (x <= a[1]) & (y >= a[2]) & (y <= a[3])
        return self._pick

    # ------------------------------------------------------------------ frames
    def height(self, depth: Any, reference: Any) -> Array:
        """Height above the table, mm (NaN where either image is invalid)."""
        return np.asarray(self.features.height_image(depth, reference, self.camera),
                          dtype=float)

    def pick_depth(self, depth: Any, reference: Any, height: Any = None) -> Any:
        """The frame with everything but the pick area's objects replaced by the reference;
        an object touching the pick area is kept whole (see the module docstring)."""
        mask = self.pick_mask
        raw = self.height(depth, reference) if height is None else height
        h = np.nan_to_num(raw, nan=0.0)
        obj = (h >= self.layout.min_object_height).astype(np.uint8)
        n, labels = cv2.connectedComponents(obj, connectivity=8)
        keep = mask.copy()
        if n > 1:
            touching = np.unique(labels[mask & (obj > 0)])
            touching = touching[touching > 0]
            if touching.size:
                grown = cv2.dilate(np.isin(labels, touching).astype(np.uint8), _GROW)
                keep |= grown > 0
        return np.where(keep, depth, reference)

    def state(self, depth: Any, reference: Any) -> Features:
        """The features of the one lettuce in the pick area (``policies.features``; raises its
        ``FeatureError``: no object, cut by the image edge, several lettuces, bad image)."""
        # judged on the frame as the camera sent it: masked to the pick area, a dead camera's
        # frame would read as an empty table (the reference fills everything else)
        height = self.height(depth, reference)
        valid = float(np.isfinite(height).mean())
        if valid < MIN_VALID:
            raise FeatureError(f"only {valid:.0%} of the pixels are valid in the depth frame "
                               "and the reference image; check the camera (covered, out of "
                               "range, projector off) and the reference image",
                               reason="invalid_image")
        return self.features.extract_state(self.pick_depth(depth, reference, height),
                                           reference, self.camera)

    def presence(self, depth: Any, reference: Any, where: tuple[float, float]
                 ) -> tuple[bool, bool]:
        """(an object is still within ``pick_radius`` of ``where`` in the pick area, an object
        lies within ``place_radius`` of the place point)."""
        lay = self.layout
        h = self.height(depth, reference)
        x, y = self.table_xy
        cx, cy = where
        near = ((x - cx) ** 2 + (y - cy) ** 2 <= lay.pick_radius ** 2) & self.pick_mask
        pp = lay.place_point
        place = (x - pp[0]) ** 2 + (y - pp[1]) ** 2 <= lay.place_radius ** 2
        return self._object_in(h, near), self._object_in(h, place)

    def _object_in(self, h: Array, roi: NDArray[np.bool_]) -> bool:
        return len(self.features.find_blobs(np.where(roi, h, 0.0))) > 0


__all__ = ["FeaturesLike", "Scene"]
