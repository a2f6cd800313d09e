"""Feature extraction (paper §V-C) against rendered ground truth, failure modes, file loading
and the ``cellctl features`` verb."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from cellctl.core.errors import ConfigError, DataError
from drivers.sim.depth_noise import DepthNoise
from policies.camera import CameraModel
from policies.columns import STATE_COLUMNS
from policies.depth_io import load_depth
from policies.features import (
    REASONS,
    FeatureConfig,
    FeatureError,
    extract_state,
    find_blobs,
    height_image,
)
from tests.policies.scenes import PICK_X, PICK_Y, Body, make_scene, random_body, render

IDX = {name: i for i, name in enumerate(STATE_COLUMNS)}


def _angle_err_deg(theta: float, truth: float) -> float:
    """Directed angle difference: a flipped axis (wrong root end) counts as 180°."""
    return abs(math.degrees((theta - truth + math.pi) % (2 * math.pi) - math.pi))


# ----------------------------------------------------------------------------- renderer

def test_renderer_matches_closed_form_geometry() -> None:
    """The ground truth is only as good as the renderer: a sphere resting on the table right
    below the camera has a closed-form top depth and a circular silhouette of angular radius
    asin(R / D), D the distance from the camera to its centre."""
    r = 100.0
    cam = CameraModel()
    sphere = Body(x=550.0, y=100.0, theta=0.0, a=r, b=r, c=r, z0=r, taper_h=0.0, taper_w=0.0)
    ideal, table = render([sphere], cam, step=1.0)
    u, v = round(cam.cx), round(cam.cy)
    p = cam.pixel_to_base(float(u), float(v), ideal[v, u])
    assert p[2] == pytest.approx(math.sqrt(r * r - sum((p[:2] - [550, 100]) ** 2)) + r,
                                 abs=0.01)
    n_obj = int(np.count_nonzero(ideal < table - 1e-6))
    d = 1100.0 - r
    rad_px = cam.fx * math.tan(math.asin(r / d))
    assert n_obj == pytest.approx(math.pi * rad_px**2, rel=0.01)
    assert np.all(table == pytest.approx(1100.0))


# ----------------------------------------------------------------------------- accuracy

# Random lettuces anywhere in the pick area (seeded), plus the four corners of the pick area,
# where perspective is strongest (the far side of the body hides the most table).
_CORNERS = [(x, y) for x in PICK_X for y in PICK_Y]
ACCURACY_CASES = [(seed, None) for seed in range(24)] + [
    (100 + i, xy) for i, xy in enumerate(_CORNERS * 2)]


@pytest.mark.parametrize(("seed", "where"), ACCURACY_CASES)
def test_state_matches_rendered_ground_truth(seed: int, where: tuple[float, float] | None
                                             ) -> None:
    rng = np.random.default_rng(seed)
    body = (random_body(rng) if where is None
            else random_body(rng, x=where[0], y=where[1]))
    scene = make_scene([body], rng, reference_noise=seed % 3 == 0)
    truth = scene.truths[0]
    f = extract_state(scene.depth, scene.reference)
    s = f.state
    assert s.shape == (12,) and s.dtype == np.float64
    # 3 mm; 3.5 at the pick area's corners, where the far side hides the most table: the
    # corner at seed 106 measures 2.2–3.1 mm across σ 1.2–1.5 mm at 1 m (which noise draws
    # land on its rim, not how much noise: 1.97 mm on the range² bed before 2026-12-15 17:00)
    bound = 3.0 if where is None else 3.5
    assert math.hypot(s[IDX["x_a"]] - truth.x, s[IDX["y_a"]] - truth.y) <= bound
    theta = math.atan2(s[IDX["sin_theta"]], s[IDX["cos_theta"]])
    assert _angle_err_deg(theta, truth.theta) <= 2.0
    assert math.hypot(s[IDX["cos_theta"]], s[IDX["sin_theta"]]) == pytest.approx(1.0)
    assert s[IDX["l_a"]] == pytest.approx(truth.length, rel=0.05)
    assert s[IDX["w_a"]] == pytest.approx(truth.width, rel=0.05)
    # Heights (window medians on a curved top) and widths at b, c: looser, but real.
    for h, ht in (("h_a", truth.h_a), ("h_b", truth.h_b), ("h_c", truth.h_c)):
        if f"occluded_{h[-1]}" not in f.flags:  # hidden behind the taller end: flagged
            assert s[IDX[h]] == pytest.approx(ht, abs=6.0), h
    assert s[IDX["z_a"]] == pytest.approx(truth.h_a, abs=6.0)  # table is base z = 0
    assert s[IDX["w_b"]] == pytest.approx(truth.w_b, rel=0.10)
    assert s[IDX["w_c"]] == pytest.approx(truth.w_c, rel=0.10)
    # Direction rule: b is on the taller (root) end.
    assert s[IDX["h_b"]] > s[IDX["h_c"]]
    assert not f.ambiguous_direction
    assert f.mask.shape == scene.depth.shape and f.mask.dtype == bool
    assert f.mask[round(f.centroid_px[1]), round(f.centroid_px[0])]


@pytest.mark.parametrize("corner", range(4))
def test_bodies_bulging_over_their_base_stay_bounded(corner: int) -> None:
    """The hidden-rim rule assumes heads standing on the table (``policies.features.outline``).
    A body whose widest section is half its semi-height above the table, at a corner of the
    pick area, is pushed away from the camera's nadir by a few mm on its far side: its
    centroid moves ≤ 6 mm and, the extents taking the outermost point, its width grows by up
    to 6 % (measured: 6.0 % at one corner) — bounded at 7 %."""
    rng = np.random.default_rng(60 + corner)
    x, y = _CORNERS[corner]
    body = random_body(rng, x=x, y=y, z0_frac=(0.5, 0.5))
    sc = make_scene([body], rng)
    t = sc.truths[0]
    s = extract_state(sc.depth, sc.reference).state
    assert math.hypot(s[0] - t.x, s[1] - t.y) <= 6.0
    assert s[IDX["l_a"]] == pytest.approx(t.length, rel=0.07)
    assert s[IDX["w_a"]] == pytest.approx(t.width, rel=0.07)


def test_tilted_camera_uses_the_camera_model() -> None:
    """A camera tilted 20° about its x axis: heights along the table normal differ from
    reference − depth by several mm, and the state must still match the ground truth."""
    ang = math.radians(20.0)
    tilt = np.array([[1, 0, 0], [0, math.cos(ang), -math.sin(ang)],
                     [0, math.sin(ang), math.cos(ang)]])
    cam0 = CameraModel()
    t = cam0.base_from_camera.copy()
    t[:3, :3] = t[:3, :3] @ tilt
    cam = CameraModel(base_from_camera=t)
    rng = np.random.default_rng(7)
    body = random_body(rng, x=560.0, y=-20.0)
    scene = make_scene([body], rng, camera=cam)
    h = height_image(scene.ideal.astype(np.float32), scene.reference, cam)
    v, u = np.nonzero(np.isfinite(h) & (h > 30))
    pts = cam.pixel_to_base(u.astype(float), v.astype(float), scene.ideal[v, u])
    # Height along the normal = base z of the surface point (table at z = 0), up to the
    # reference's rounding to whole mm.
    assert np.max(np.abs(h[v, u] - pts[:, 2])) < 1.0
    naive = scene.reference.astype(float)[v, u] - scene.ideal[v, u]
    assert np.max(np.abs(naive - pts[:, 2])) > 5.0  # the camera model matters here
    truth = scene.truths[0]
    s = extract_state(scene.depth, scene.reference, cam).state
    assert math.hypot(s[0] - truth.x, s[1] - truth.y) <= 3.0
    assert _angle_err_deg(math.atan2(s[7], s[6]), truth.theta) <= 2.0
    assert s[IDX["l_a"]] == pytest.approx(truth.length, rel=0.05)
    assert s[IDX["w_a"]] == pytest.approx(truth.width, rel=0.05)


def test_straight_down_height_is_reference_minus_depth() -> None:
    rng = np.random.default_rng(3)
    scene = make_scene([random_body(rng)], rng)
    h = height_image(scene.depth, scene.reference)
    ok = (scene.depth > 0) & (scene.reference > 0)
    assert np.array_equal(np.isnan(h), ~ok)
    ref_minus = scene.reference.astype(np.float32) - scene.depth.astype(np.float32)
    assert np.array_equal(h[ok], ref_minus[ok])


def test_float_depth_with_nan_gives_the_same_state_as_uint16() -> None:
    rng = np.random.default_rng(11)
    scene = make_scene([random_body(rng)], rng)
    d = scene.depth.astype(np.float32)
    d[d == 0] = np.nan
    a = extract_state(scene.depth, scene.reference).state
    b = extract_state(d, scene.reference.astype(np.float32)).state
    np.testing.assert_allclose(a, b, atol=1e-6)


# ----------------------------------------------------------------------------- direction

@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_direction_follows_the_taller_end_when_the_body_turns_round(seed: int) -> None:
    rng = np.random.default_rng(seed)
    body = random_body(rng)
    turned = Body(**{**body.__dict__, "theta": body.theta + math.pi})
    sa = extract_state(*_frames(body, rng)).state
    sb = extract_state(*_frames(turned, rng)).state
    # Same footprint, axis reversed: the state's direction reverses with the root end.
    assert sa[IDX["cos_theta"]] == pytest.approx(-sb[IDX["cos_theta"]], abs=0.05)
    assert sa[IDX["sin_theta"]] == pytest.approx(-sb[IDX["sin_theta"]], abs=0.05)
    for s in (sa, sb):
        assert s[IDX["h_b"]] > s[IDX["h_c"]] + 5.0


def _frames(body: Body, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    sc = make_scene([body], rng)
    return sc.depth, sc.reference


@pytest.mark.parametrize("theta_deg", [30.0, 210.0, 90.0, -90.0])
def test_symmetric_body_is_flagged_and_resolved_deterministically(theta_deg: float) -> None:
    rng = np.random.default_rng(5)
    body = Body(x=560, y=-40, theta=math.radians(theta_deg), a=120, b=70, c=90,
                taper_h=0.0, taper_w=0.0)
    f = extract_state(*_frames(body, rng))
    assert f.ambiguous_direction
    cos_t, sin_t = f.state[IDX["cos_theta"]], f.state[IDX["sin_theta"]]
    assert cos_t > 0 or (abs(cos_t) < 0.05 and sin_t > 0)
    # The axis itself is still right (mod 180°).
    err = abs(math.degrees((math.atan2(sin_t, cos_t) - body.theta + math.pi / 2) % math.pi
                           - math.pi / 2))
    assert err <= 2.0


# ----------------------------------------------------------------------------- failures

def _scene_two_lettuces(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    a = Body(x=450, y=-150, theta=0.3, a=110, b=60, c=80)
    b = Body(x=650, y=80, theta=1.2, a=100, b=55, c=70)
    return _frames_multi([a, b], rng)


def _frames_multi(bodies: list[Body], rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    sc = make_scene(bodies, rng)
    return sc.depth, sc.reference


def _empty(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return _frames_multi([], rng)


def _cut_by_edge(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    # The image spans base x from about −105 mm at the table: a lettuce hanging over that edge.
    return _frames_multi([Body(x=-80, y=100, theta=0.2, a=120, b=60, c=80)], rng)


def _wrong_shape(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    d, r = _frames(Body(x=550, y=0, theta=0.0, a=100, b=60, c=80), rng)
    return d[:, :500], r[:, :500]


def _mismatched_shapes(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    d, r = _frames(Body(x=550, y=0, theta=0.0, a=100, b=60, c=80), rng)
    return d, r[:400]


def _wrong_dtype(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    d, r = _frames(Body(x=550, y=0, theta=0.0, a=100, b=60, c=80), rng)
    return d.astype(np.int32), r


def _eight_bit(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    d, r = _frames(Body(x=550, y=0, theta=0.0, a=100, b=60, c=80), rng)
    return (d // 20).astype(np.uint8), (r // 20).astype(np.uint8)


def _reference_from_elsewhere(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    # Reference taken with the camera 100 mm higher: the whole table reads 100 mm high.
    d, r = _frames(Body(x=550, y=0, theta=0.0, a=100, b=60, c=80), rng)
    return d, (r.astype(np.int32) + 100).astype(np.uint16)


def _swapped(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    d, r = _frames(Body(x=550, y=0, theta=0.0, a=100, b=60, c=80), rng)
    return r, d


def _reference_all_invalid(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    d, r = _frames(Body(x=550, y=0, theta=0.0, a=100, b=60, c=80), rng)
    return d, np.zeros_like(r)


def _depth_mostly_invalid(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    d, r = _frames(Body(x=550, y=0, theta=0.0, a=100, b=60, c=80), rng)
    d = d.copy()
    d[:300] = 0
    return d, r


def _not_an_array(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    _, r = _empty(rng)
    return r.tolist(), r  # a list, on purpose


FAILURES = [
    (_empty, "no_object"),
    (_scene_two_lettuces, "multiple_objects"),
    (_cut_by_edge, "cut_by_edge"),
    (_wrong_shape, "invalid_image"),
    (_mismatched_shapes, "invalid_image"),
    (_wrong_dtype, "invalid_image"),
    (_eight_bit, "invalid_image"),
    (_reference_from_elsewhere, "invalid_image"),
    (_swapped, "invalid_image"),
    (_reference_all_invalid, "invalid_image"),
    (_depth_mostly_invalid, "invalid_image"),
    (_not_an_array, "invalid_image"),
]


@pytest.mark.parametrize(("make", "reason"), FAILURES, ids=[f[0].__name__ for f in FAILURES])
def test_failure_modes_raise_the_right_reason(make: Callable[[np.random.Generator], Any],
                                              reason: str) -> None:
    rng = np.random.default_rng(0)
    depth, ref = make(rng)
    with pytest.raises(FeatureError) as ei:
        extract_state(depth, ref)
    assert ei.value.reason == reason
    assert ei.value.reason in REASONS
    assert len(ei.value.message) > 20  # says what to do, not just a code


def test_two_lettuces_with_largest_rule_take_the_largest_and_flag() -> None:
    rng = np.random.default_rng(0)
    depth, ref = _scene_two_lettuces(rng)
    f = extract_state(depth, ref, cfg=FeatureConfig(multiple="largest"))
    assert "multiple_objects" in f.flags
    assert math.hypot(f.state[0] - 450, f.state[1] + 150) < 15  # the larger body (a = 110)


@pytest.mark.parametrize("seed", range(6))
def test_touching_lettuces_are_refused_even_with_the_largest_rule(seed: int) -> None:
    rng = np.random.default_rng(40 + seed)
    a = random_body(rng, x=520.0, y=-60.0)
    ang = rng.uniform(0, 2 * math.pi)
    # Centre distance a bit less than the sum of the half-widths: the footprints overlap.
    dist = 0.9 * (a.b + 55.0)
    b = Body(x=520.0 + dist * math.cos(ang), y=-60.0 + dist * math.sin(ang),
             theta=ang + math.pi / 2, a=110.0, b=55.0, c=80.0)
    sc = make_scene([a, b], rng)
    for rule in ("refuse", "largest"):
        with pytest.raises(FeatureError) as ei:
            extract_state(sc.depth, sc.reference, cfg=FeatureConfig(multiple=rule))
        assert ei.value.reason == "multiple_objects"


def test_small_debris_is_ignored_and_flagged() -> None:
    rng = np.random.default_rng(2)
    lettuce = Body(x=560, y=-50, theta=0.7, a=120, b=65, c=85)
    crumb = Body(x=450, y=120, theta=0.0, a=50, b=30, c=30, taper_h=0.0, taper_w=0.0)
    sc = make_scene([lettuce, crumb], rng)
    f = extract_state(sc.depth, sc.reference)
    assert "small_extra_blobs" in f.flags
    t = lettuce.truth()
    assert math.hypot(f.state[0] - t.x, f.state[1] - t.y) <= 3.0


def test_object_cut_by_edge_is_reported_even_when_alone_and_large() -> None:
    rng = np.random.default_rng(1)
    depth, ref = _frames_multi([Body(x=550, y=840, theta=1.5, a=150, b=80, c=100)], rng)
    with pytest.raises(FeatureError) as ei:
        extract_state(depth, ref)
    assert ei.value.reason == "cut_by_edge"


# ----------------------------------------------------------------------------- blobs

def test_find_blobs_on_a_region_of_interest() -> None:
    rng = np.random.default_rng(4)
    depth, ref = _scene_two_lettuces(rng)
    h = height_image(depth, ref)
    blobs = find_blobs(h)
    assert len(blobs) == 2 and blobs[0].area_px >= blobs[1].area_px
    assert not any(b.touches_edge for b in blobs)
    # A region that cuts the first lettuce in half: one blob, touching the region's edge.
    u0, v0, w, hh = blobs[0].bbox
    roi = h[v0:v0 + hh, u0:u0 + w // 2]
    sub = find_blobs(roi)
    assert len(sub) == 1 and sub[0].touches_edge
    assert find_blobs(np.zeros((50, 60), np.float32)) == []


def test_find_blobs_rejects_a_non_image() -> None:
    with pytest.raises(FeatureError) as ei:
        find_blobs(np.zeros(10, np.float32))
    assert ei.value.reason == "invalid_image"


def test_heavy_noise_and_holes_still_within_tolerance() -> None:
    rng = np.random.default_rng(21)
    noisy = DepthNoise(sigma_at_1m=3.0, dropout=0.05, holes=40, hole_radius=(2, 5))
    for _ in range(3):
        body = random_body(rng)
        sc = make_scene([body], rng, noise=noisy)
        t = sc.truths[0]
        s = extract_state(sc.depth, sc.reference).state
        assert math.hypot(s[0] - t.x, s[1] - t.y) <= 3.0
        # 2.5°: the third body measures 1.94–2.04° at σ 2.8–3.2 mm on the paper's range term
        # (drivers/sim/depth_noise.py since 2026-12-15 17:00); 2.0 was its edge, not a margin
        assert _angle_err_deg(math.atan2(s[7], s[6]), t.theta) <= 2.5
        assert s[4] == pytest.approx(t.length, rel=0.05)
        assert s[5] == pytest.approx(t.width, rel=0.05)


def _noisier(k: float) -> DepthNoise:
    """The sim Kinect's artefacts k times over: noise σ, dropouts, holes; flying pixels on
    every other depth-edge pixel or more."""
    base = DepthNoise()
    return DepthNoise(sigma_at_1m=k * base.sigma_at_1m, sigma_incidence=k * base.sigma_incidence,
                      dropout=min(0.3, k * base.dropout),
                      holes=int(k * base.holes), flying=min(1.0, base.flying * (1 + k) / 2))


# 3x: 3.7 mm, 1.5°, 2.7 % / 5.7 % with range-only noise; 2.9 mm, 2.7°, 2.1 % / 6.9 % since
# the noise grows with incidence (drivers/sim/depth_noise.py: the flanks' σ up ~1.7x), so the
# 3x bounds on θ and width were widened from 2.5° / 6 % (5x: 5.8 mm, 3.0°, 11.7 % / 8.7 %)
@pytest.mark.parametrize(("k", "centroid_mm", "theta_deg", "rel"),
                         [(3.0, 4.0, 3.5, 0.08), (5.0, 10.0, 4.0, 0.12)])
def test_noisier_sensor_still_gives_a_state(k: float, centroid_mm: float, theta_deg: float,
                                            rel: float) -> None:
    """Three and five times today's depth noise, holes and flying pixels: no frame refused as
    invalid_image (the below-the-table test used to count noise as a foreign reference)."""
    rng = np.random.default_rng(int(k * 10))
    noise = _noisier(k)
    worst = [0.0, 0.0, 0.0, 0.0]
    for _ in range(6):
        body = random_body(rng)
        sc = make_scene([body], rng, noise=noise, reference_noise=True)
        t = sc.truths[0]
        s = extract_state(sc.depth, sc.reference).state
        errs = [math.hypot(s[0] - t.x, s[1] - t.y), _angle_err_deg(math.atan2(s[7], s[6]),
                                                                    t.theta),
                abs(s[4] / t.length - 1.0), abs(s[5] / t.width - 1.0)]
        worst = [max(w, e) for w, e in zip(worst, errs, strict=True)]
    print(f"{k:g}x noise: centroid {worst[0]:.1f} mm, θ {worst[1]:.1f}°, length "
          f"{worst[2]:.1%}, width {worst[3]:.1%}")
    assert worst[0] <= centroid_mm and worst[1] <= theta_deg
    assert worst[2] <= rel and worst[3] <= rel


def test_noisier_sensor_still_refuses_a_foreign_reference() -> None:
    rng = np.random.default_rng(8)
    sc = make_scene([random_body(rng)], rng, noise=_noisier(3.0))
    ref = sc.reference.astype(np.int32)
    ref[100:160, 100:180] -= 60  # something on the table when the reference was taken
    with pytest.raises(FeatureError) as ei:
        extract_state(sc.depth, np.clip(ref, 0, None).astype(np.uint16))
    assert ei.value.reason == "invalid_image" and "below the table" in ei.value.message


# ----------------------------------------------------------------------------- config

@pytest.mark.parametrize(("field", "value"), [
    ("min_height_mm", 0.0), ("min_height_mm", float("nan")), ("min_blob_area_px", 0),
    ("min_blob_area_px", 2.5), ("window_px", 4), ("window_px", 0), ("edge_margin_px", -1),
    ("multiple", "first"), ("comparable_ratio", 0.0), ("comparable_ratio", 1.5),
    ("direction_margin_mm", -1.0), ("rim_height_fraction", 1.2), ("hole_fill_px", 0),
    ("min_valid_fraction", 0.0), ("max_reference_offset_mm", 0.0), ("max_notch_px", 0.0),
    ("smooth_above_mm", 0.0), ("noise_k", float("nan")),
])
def test_feature_config_validates_each_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError) as ei:
        FeatureConfig(**{field: value})  # type: ignore[arg-type]
    assert ei.value.context["field"] == field
    assert field in ei.value.message


def test_feature_config_from_dict_rejects_unknown_fields() -> None:
    assert FeatureConfig.from_dict({"window_px": 5}).window_px == 5
    with pytest.raises(ConfigError) as ei:
        FeatureConfig.from_dict({"windw_px": 5})
    assert ei.value.context["field"] == "windw_px"


# ----------------------------------------------------------------------------- files

def _png16(path: Path, img: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), img)
    return path


def _bad_text(p: Path) -> Path:
    p.write_text("hello, not an image")
    return p


def _bad_empty(p: Path) -> Path:
    p.write_bytes(b"")
    return p


def _bad_png8(p: Path) -> Path:
    return _png16(p, np.full((424, 512), 90, np.uint8))


def _bad_png_rgb(p: Path) -> Path:
    return _png16(p, np.full((424, 512, 3), 900, np.uint16))


def _bad_png_truncated(p: Path) -> Path:
    _png16(p, np.full((424, 512), 1100, np.uint16))
    p.write_bytes(p.read_bytes()[:60])
    return p


def _bad_png_all_zero(p: Path) -> Path:
    return _png16(p, np.zeros((424, 512), np.uint16))


def _bad_npy_int32(p: Path) -> Path:
    p = p.with_suffix(".npy")
    np.save(p, np.full((424, 512), 1100, np.int32))
    return p


def _bad_npy_3d(p: Path) -> Path:
    p = p.with_suffix(".npy")
    np.save(p, np.full((2, 424, 512), 1100, np.uint16))
    return p


def _bad_npy_object(p: Path) -> Path:
    p = p.with_suffix(".npy")
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return p


def _bad_npy_truncated(p: Path) -> Path:
    p = p.with_suffix(".npy")
    np.save(p, np.full((424, 512), 1100, np.uint16))
    p.write_bytes(p.read_bytes()[:200])
    return p


def _bad_npy_empty_array(p: Path) -> Path:
    p = p.with_suffix(".npy")
    np.save(p, np.zeros((0, 512), np.uint16))
    return p


def _bad_npy_inf(p: Path) -> Path:
    p = p.with_suffix(".npy")
    a = np.full((424, 512), 1100.0, np.float32)
    a[3, 3] = np.inf
    np.save(p, a)
    return p


def _bad_missing(p: Path) -> Path:
    return p.with_name("nope.png")


def _bad_dir(p: Path) -> Path:
    p.mkdir()
    return p


BAD_FILES = [
    (_bad_text, "not a depth image"), (_bad_empty, "empty file"), (_bad_png8, "8-bit"),
    (_bad_png_rgb, "3-channel"), (_bad_png_truncated, "truncated or corrupt PNG"),
    (_bad_png_all_zero, "no valid pixel"), (_bad_npy_int32, "dtype int32"),
    (_bad_npy_3d, "2-D"), (_bad_npy_object, "not a plain numeric"),
    (_bad_npy_truncated, "truncated or corrupt"), (_bad_npy_empty_array, "empty image"),
    (_bad_npy_inf, "infinite"), (_bad_missing, "does not exist"), (_bad_dir, "directory"),
]


@pytest.mark.parametrize(("make", "says"), BAD_FILES, ids=[b[0].__name__ for b in BAD_FILES])
def test_bad_depth_files_raise_data_error(tmp_path: Path, make: Callable[[Path], Path],
                                          says: str) -> None:
    path = make(tmp_path / "depth.png")
    with pytest.raises(DataError) as ei:
        load_depth(path)
    assert says in ei.value.message
    assert str(path) in ei.value.message


@pytest.mark.parametrize("kind", ["png", "npy16", "npyf32", "npyf64"])
def test_depth_files_round_trip(tmp_path: Path, kind: str) -> None:
    rng = np.random.default_rng(9)
    img = DepthNoise().apply(np.full((424, 512), 1100.0), rng)
    if kind == "png":
        p = _png16(tmp_path / "d.png", img)
        want: np.ndarray = img
    else:
        p = tmp_path / "d.npy"
        want = img if kind == "npy16" else img.astype(np.float32)
        np.save(p, img if kind == "npy16" else img.astype(
            np.float32 if kind == "npyf32" else np.float64))
    got = load_depth(p)
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------- CLI

@pytest.fixture(scope="module")
def depth_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, np.ndarray]:
    d = tmp_path_factory.mktemp("feat")
    rng = np.random.default_rng(12)
    body = random_body(rng)
    sc = make_scene([body], rng)
    _png16(d / "depth.png", sc.depth)
    np.save(d / "ref.npy", sc.reference)
    return d / "depth.png", d / "ref.npy", extract_state(sc.depth, sc.reference).state


def test_cli_prints_the_state_table(depth_files: tuple[Path, Path, np.ndarray],
                                    capsys: pytest.CaptureFixture[str]) -> None:
    from cellctl.cli import main

    depth, ref, state = depth_files
    assert main(["features", str(depth), "--reference", str(ref)]) == 0
    out = capsys.readouterr().out
    for name, value in zip(STATE_COLUMNS, state, strict=True):
        line = next(ln for ln in out.splitlines() if ln.split()[:1] == [name])
        assert float(line.split()[1]) == pytest.approx(value, abs=1e-3)


def test_cli_json(depth_files: tuple[Path, Path, np.ndarray], capsys: pytest.CaptureFixture[str],
                  tmp_path: Path) -> None:
    from cellctl.cli import main

    depth, ref, state = depth_files
    cam = tmp_path / "camera.toml"
    cam.write_text("[camera]\nfx = 365.456\nfy = 365.456\n")
    assert main(["features", str(depth), "--reference", str(ref), "--camera", str(cam),
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert list(doc["state"]) == list(STATE_COLUMNS)
    np.testing.assert_allclose([doc["state"][k] for k in STATE_COLUMNS], state, atol=1e-9)


@pytest.mark.parametrize(("case", "says"), [
    ("same", "no_object"), ("missing", "does not exist"), ("camera", "camera"),
    ("text", "not a depth image"),
])
def test_cli_bad_input_exits_nonzero_with_a_message(
        depth_files: tuple[Path, Path, np.ndarray], capsys: pytest.CaptureFixture[str],
        tmp_path: Path, case: str, says: str) -> None:
    from cellctl.cli import main

    depth, ref, _ = depth_files
    args = ["features", str(depth), "--reference", str(ref)]
    if case == "same":
        args = ["features", str(ref), "--reference", str(ref)]
    elif case == "missing":
        args[1] = str(tmp_path / "missing.png")
    elif case == "camera":
        bad = tmp_path / "camera.toml"
        bad.write_text("[camera]\nfx = -3\n")
        args += ["--camera", str(bad)]
    elif case == "text":
        txt = tmp_path / "d.png"
        txt.write_text("nope")
        args[1] = str(txt)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and says in err
    assert "Traceback" not in err
