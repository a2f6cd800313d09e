"""What feature extraction can be told (``FeatureConfig``) and how it refuses (``FeatureError``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from cellctl.core.errors import ConfigError, PolicyError

Reason = Literal["invalid_image", "no_object", "cut_by_edge", "multiple_objects"]
REASONS: tuple[str, ...] = ("invalid_image", "no_object", "cut_by_edge", "multiple_objects")


class FeatureError(PolicyError):
    """No trustworthy state could be extracted; ``reason`` says why (one of ``REASONS``)."""

    def __init__(self, message: str, reason: Reason, **context: object) -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown FeatureError reason {reason!r}")
        super().__init__(message, reason=reason, **context)
        self.reason: str = reason


@dataclass
class FeatureConfig:
    # Height above the table a pixel needs to count as object, mm. Kinect v2 noise is ~2 mm σ
    # at 1.1 m and the table is not perfectly flat; lettuces are ≥ 70 mm tall.
    min_height_mm: float = 12.0
    # Smallest blob that counts as an object, pixels. A 170 mm lettuce covers ~1100 px at
    # 1.1 m (≈ 3 mm per pixel); crumbs, flying pixels and hole rims are far smaller.
    min_blob_area_px: int = 300
    # Side of the square window for robust heights (median ignoring NaN), pixels, odd. 7 px ≈
    # 21 mm at the table: wide enough to ride over dropouts and noise, small next to a lettuce.
    window_px: int = 7
    # A blob whose bounding box comes this close to the image border is cut by the edge, px.
    edge_margin_px: int = 2
    # With several blobs: "refuse" raises multiple_objects when a second blob is comparable in
    # size (the cell must not guess which lettuce to pick); "largest" takes the largest and
    # flags multiple_objects.
    multiple: Literal["largest", "refuse"] = "refuse"
    # A second blob at least this fraction of the largest's area is "comparable".
    comparable_ratio: float = 0.3
    # Mean heights of the two halves closer than this cannot tell the root end, mm.
    direction_margin_mm: float = 2.0
    # Where on its ray an outline pixel is placed, as a fraction of its rim height (see the
    # module docstring): 0.5 for bodies standing on the table with near-vertical sides.
    rim_height_fraction: float = 0.5
    # Invalid pixels (0/NaN) in notches of the mask are filled by a closing of this size, px.
    # Kinect holes are up to ~9 px across.
    hole_fill_px: int = 9
    # Less than this share of valid pixels in depth and reference together: not a usable frame.
    min_valid_fraction: float = 0.5
    # |median height| of the valid frame beyond this means the reference does not belong to
    # this view (other camera pose, swapped arguments, wrong units), mm.
    max_reference_offset_mm: float = 25.0
    # Table noise (σ, robust, measured on each frame) above which the height image is median-
    # filtered (5×5) before segmentation, mm. Today's sim world reads ~3 mm on its table; a
    # sensor three times noisier (5+ mm) would otherwise speckle the mask and the table.
    smooth_above_mm: float = 4.0
    # The object threshold is at least this many σ of the (possibly filtered) table noise, so
    # noise alone never stands out as object or as a hole below the table.
    noise_k: float = 4.0
    # Deepest notch (convexity defect) the outline of ONE object may have, px. A head's outline
    # is convex up to lumps and noise (≤ 4.5 px measured on synthetic and sim heads); two
    # touching heads leave a notch of ≥ 9 px where they meet, and are refused.
    max_notch_px: float = 7.0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"features.{name} {why}", field=name)

        if not (math.isfinite(self.min_height_mm) and self.min_height_mm > 0):
            raise bad("min_height_mm", "must be a positive height in mm")
        if int(self.min_blob_area_px) != self.min_blob_area_px or self.min_blob_area_px < 1:
            raise bad("min_blob_area_px", "must be a positive whole number of pixels")
        if (int(self.window_px) != self.window_px or self.window_px < 1
                or self.window_px % 2 == 0):
            raise bad("window_px", "must be an odd whole number of pixels ≥ 1")
        if int(self.edge_margin_px) != self.edge_margin_px or self.edge_margin_px < 0:
            raise bad("edge_margin_px", "must be a whole number of pixels ≥ 0")
        if self.multiple not in ("largest", "refuse"):
            raise bad("multiple", "must be 'largest' or 'refuse'")
        if not 0 < self.comparable_ratio <= 1:
            raise bad("comparable_ratio", "must be in (0, 1]")
        if not (math.isfinite(self.direction_margin_mm) and self.direction_margin_mm >= 0):
            raise bad("direction_margin_mm", "must be ≥ 0 mm")
        if not 0 <= self.rim_height_fraction <= 1:
            raise bad("rim_height_fraction", "must be in [0, 1]")
        if int(self.hole_fill_px) != self.hole_fill_px or self.hole_fill_px < 1:
            raise bad("hole_fill_px", "must be a whole number of pixels ≥ 1")
        if not 0 < self.min_valid_fraction <= 1:
            raise bad("min_valid_fraction", "must be in (0, 1]")
        if not self.max_reference_offset_mm > 0:
            raise bad("max_reference_offset_mm", "must be > 0 mm")
        if not self.max_notch_px > 0:
            raise bad("max_notch_px", "must be > 0 px")
        if not (math.isfinite(self.smooth_above_mm) and self.smooth_above_mm > 0):
            raise bad("smooth_above_mm", "must be > 0 mm")
        if not (math.isfinite(self.noise_k) and self.noise_k > 0):
            raise bad("noise_k", "must be > 0")

    @classmethod
    def from_dict(cls, d: dict) -> FeatureConfig:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown features field(s) {sorted(unknown)}; known: "
                              f"{sorted(known)}", field=sorted(unknown)[0])
        return cls(**d)
