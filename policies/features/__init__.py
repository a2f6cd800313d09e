"""Depth image → 12-dim visual state of one lettuce (paper §V-C).

Pipeline: depth − reference (empty table) → height image along the table normal → threshold →
blobs → the one object → its outline on the table plane → centroid a, major axis θ, length and
width → points b, c halfway to the axis ends → heights and widths there.

State (``policies.columns.STATE_COLUMNS`` order)::

    [x_a y_a z_a h_a l_a w_a cosθ sinθ h_b w_b h_c w_c]

- (x_a, y_a): the footprint's **area centroid** on the table plane (its centre of area, by
  Green's theorem on the outline), robot base frame, mm. Not the mean of the mask's pixels
  (perspective shows more of the side facing the camera, and a pixel covers more table far
  from the nadir), and not the middle of the extents: a lettuce's leaf end is the wider one,
  so its centroid lies a few mm from the middle toward the leaf end (measured 4–5 mm median on
  the tests' independent renders). z_a: base-frame z of the object's surface seen above a
  (window median of depth), mm.
- h_a, h_b, h_c: height above the table of the surface above a, b, c (window median), mm.
- l_a, w_a: the footprint's **extents along its own axes**: l_a from end to end along the
  major axis (the principal axis of the footprint's second moments, through a), w_a from side
  to side across it, mm. (Before state geometry version 2 they were the axes of the ellipse
  with the same second moments, which come out short for any footprint that is not an ellipse;
  ``policies.columns.STATE_GEOMETRY``: models trained on version 1 are refused.)
- θ: angle of the major axis in the table plane, measured from base x (atan2).
- w_b, w_c: width of the footprint across the major axis through b and c (median of chords
  over a small band along the axis), mm.
- b, c: the points halfway from a to the two ends of the major axis (the footprint's extremes
  along it): b toward the root end, c toward the leaf end.

**Direction rule.** (cosθ, sinθ) points toward the end whose half of the footprint is taller on
average — the root end of a lettuce is taller and narrower. "Taller on average" is the mean
surface height over a band along the major axis (0.05–0.45 of the length from a on each side,
±0.1 of the width across), each point read at the pixel that sees it through the camera model,
so perspective does not favour the half facing the camera. So b, on the +(cosθ, sinθ) side of
a, is always the root-side point and c the leaf-side one. If the two halves' mean heights differ by
less than ``FeatureConfig.direction_margin_mm`` the direction is resolved deterministically
(the one with cosθ > 0, or sinθ > 0 when cosθ = 0) and the result is flagged
``ambiguous_direction``.

Footprint from a perspective view (``policies.features.outline``). The mask's outline in the
image is where rays graze the body or where its surface crosses the object threshold, not the
body's outline on the table. Each outline point is put on the table plane by one of two rules,
blended by the rim height there. Where the rim is seen going down to the threshold (the side
facing the camera's nadir, and every side of a gently sloped body) the slope of the last few
pixels carries it on to the table: a gentle rim straight, a steep one rounded like a dome's
side — so a rim meeting the table at 30–40° is not cut short by the threshold. Where the rim
stands high (the side facing away from the nadir, the table next to it hidden) the outline pixel
is placed on its own ray at ``rim_height_fraction`` of the rim height: for a dome standing on
the table its foot lies halfway between the grazing point's vertical projection and its shadow,
hence 0.5. A fringe of flying pixels a pixel wide here and there is voted out along the outline,
since the extents take the outermost points. Bodies that bulge out over their own base (widest
well above the table) are pushed slightly away from the nadir: measured at the pick area's
corners with the widest section at 0.5 of the semi-height, centroid ≤ 6 mm off and width up to
6 % wide (``test_bodies_bulging_over_their_base_stay_bounded``).

Measured on renders made apart from the sim (``tests/policies/raycast.py``: its own body model
with a steep or a 30–40° rim, its own Kinect v2 camera and sensor model;
``bench/bench_features.py --independent 20``, 40 heads): length and width within 2.6 % but for
one head whose tip a dark spot covers (4.2 % short: what the camera cannot see is not there),
centroid ≤ 3.1 mm, θ ≤ 2.6° (medians ≤ 1.3 mm and 0.9°); the README's measured table has the
features before version 2 beside them.

Noise. The table's noise σ is measured on every frame (robust, on the table around the object); a
frame noisier than ``smooth_above_mm`` is median-filtered (5×5) for segmentation only, and its
object threshold and below-the-table test never sit inside the noise (≥ ``noise_k`` σ); the below-
the-table test counts only connected regions. Measured on ray-cast heads with three times the sim
Kinect's noise, holes and flying pixels (``tests/policies/test_features.py``): every frame gives a
state, centroid within 4 mm, θ within 2.5°, length and width within 6 % (five times: 10 mm, 4°, 12
%). Flying pixels along the rim widen the footprint most.

Flags (``Features.flags``): ``ambiguous_direction``; ``multiple_objects`` (rule "largest" took
the largest of several comparable blobs); ``small_extra_blobs`` (debris ignored);
``occluded_a``/``_b``/``_c`` (the surface above that point is hidden behind a taller part, so
its height is that of the occluder).

Failures are typed (``FeatureError.reason``): ``invalid_image``, ``no_object``, ``cut_by_edge``,
``multiple_objects`` (also when two objects touch and form one blob: its outline then has a deep
notch). A state is never returned silently wrong.
"""

from policies.features.blobs import Blob, find_blobs
from policies.features.config import REASONS, FeatureConfig, FeatureError, Reason
from policies.features.height import height_image
from policies.features.state import Features, extract_state

__all__ = ["REASONS", "Blob", "FeatureConfig", "FeatureError", "Features", "Reason",
           "extract_state", "find_blobs", "height_image"]
