"""The features judged on depth frames from a second, independent renderer
(``tests/policies/raycast.py``: its own body model with a steep or a gently sloped rim, its own
Kinect v2 camera and sensor model) — first the renderer itself against closed-form geometry,
then the state against the renderer's closed-form ground truth.

The figures in the README come from ``bench/bench_features.py --independent 20`` (other bodies
than these tests').
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from policies.camera import CameraModel
from policies.columns import STATE_COLUMNS
from policies.features import extract_state
from tests.policies.raycast import (
    HEIGHT,
    WIDTH,
    Camera,
    Frame,
    Kinect,
    Mound,
    cast,
    random_mound,
    render,
)

IDX = {name: i for i, name in enumerate(STATE_COLUMNS)}
CAM = Camera()
# The features are told the camera the renderer used (as a calibrated cell is).
MODEL = CameraModel(fx=CAM.fx, fy=CAM.fy, cx=CAM.cx, cy=CAM.cy,
                    base_from_camera=CAM.base_from_camera())
QUIET = Kinect(noise_scale=0.0, holes=0, dropout=0.0, edge_drop=0.0, grazing_deg=90.0)


def _pixels() -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    return u, v


# ----------------------------------------------------------------------------- the renderer

def test_camera_is_a_kinect_v2_from_its_published_field_of_view() -> None:
    # 512 × 424 px over 70.6° × 60°: the corner pixels' rays make those angles.
    u = np.array([-0.5, WIDTH - 0.5])
    v = np.array([CAM.cy, CAM.cy])
    d = (u - CAM.cx) / CAM.fx
    assert math.degrees(math.atan(d[1]) - math.atan(d[0])) == pytest.approx(70.6, abs=1e-6)
    dv = (np.array([-0.5, HEIGHT - 0.5]) - CAM.cy) / CAM.fy
    assert math.degrees(math.atan(dv[1]) - math.atan(dv[0])) == pytest.approx(60.0, abs=1e-6)
    del v
    r = CAM.rotation()
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    # the optical axis meets the table at the target, at the distance between the two
    depth, _ = cast([], CAM, np.array([CAM.cx]), np.array([CAM.cy]))
    gap = np.subtract(CAM.target, CAM.position)
    assert depth[0] == pytest.approx(float(np.linalg.norm(gap)), rel=1e-12)
    # the camera looks a few degrees off straight down (no mount is level)
    assert 2.0 < math.degrees(math.acos(-r[2, 2])) < 10.0


def _first_hit_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, rad: float
                      ) -> np.ndarray:
    """Camera depth of the first point of the upper hemisphere (z ≥ 0) on each ray, NaN if
    none: the smaller root of |o + λd − c|² = rad²."""
    oc = o - c
    a = (d * d).sum(-1)
    b = 2.0 * (d * oc).sum(-1)
    cc = (oc * oc).sum() - rad * rad
    disc = b * b - 4 * a * cc
    lam = (-b - np.sqrt(np.where(disc >= 0, disc, np.nan))) / (2 * a)
    z = o[2] + lam * d[..., 2]
    return np.where(z >= 0, lam, np.nan)


def _first_hit_cone(o: np.ndarray, d: np.ndarray, c: np.ndarray, rad: float, k: float
                    ) -> np.ndarray:
    """First point of the cone z = k (rad − r), 0 ≤ z, r ≤ rad on each ray, NaN if none:
    |q(λ)|² = (rad − z(λ)/k)², q the horizontal offset from the axis."""
    qx, qy = o[0] - c[0] + 0 * d[..., 0], o[1] - c[1] + 0 * d[..., 1]
    a = d[..., 0] ** 2 + d[..., 1] ** 2 - (d[..., 2] / k) ** 2
    b = 2 * (qx * d[..., 0] + qy * d[..., 1]) + 2 * (rad - o[2] / k) * d[..., 2] / k
    cc = qx * qx + qy * qy - (rad - o[2] / k) ** 2
    disc = b * b - 4 * a * cc
    sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
    roots = np.stack([(-b - sq) / (2 * a), (-b + sq) / (2 * a)])
    z = o[2] + roots * d[..., 2]
    ok = (z >= 0) & (z <= k * rad)
    roots = np.where(ok, roots, np.inf)
    lam = roots.min(axis=0)
    return np.where(np.isfinite(lam), lam, np.nan)


@pytest.mark.parametrize("rim", ["steep", "gentle"])
def test_ray_caster_matches_closed_form_bodies(rim: str) -> None:
    """A hemisphere (the steep rim: a dome meets the table vertically) and a right circular
    cone (the gently sloped rim, 30°) off the camera's axis: every pixel's depth against the
    closed-form first intersection."""
    u, v = _pixels()
    o = np.asarray(CAM.position, float)
    d = CAM.rays(u, v)
    c = np.array([600.0, 40.0, 0.0])
    rad = 90.0
    if rim == "steep":
        body = Mound(x=c[0], y=c[1], heading=0.7, half_length=rad, half_width=rad, height=rad,
                     narrowing=0.0, rise=0.0)
        want = _first_hit_sphere(o, d, c, rad)
    else:
        k = math.tan(math.radians(30.0))
        # a dome at least as tall as the cone everywhere: the surface is the cone alone
        body = Mound(x=c[0], y=c[1], heading=0.7, half_length=rad, half_width=rad,
                     height=k * rad + 1.0, narrowing=0.0, rise=0.0, rim_deg=30.0)
        want = _first_hit_cone(o, d, c, rad, k)
    got, cos_inc = cast([body], CAM, u, v)
    table, _ = cast([], CAM, u, v)
    hit_true = np.isfinite(want)
    hit = got < table - 1e-6
    both = hit & hit_true
    assert both.sum() > 2000
    assert np.max(np.abs(got[both] - want[both])) < 0.01  # mm
    # pixels on which the two disagree lie on the silhouette, where the ray only grazes
    # the body within the march's step
    graze = hit != hit_true
    assert graze.sum() <= 0.01 * hit_true.sum()
    if rim == "gentle":
        # the cone is seen at its own slope: incidence = 30° off the ray's angle from vertical
        assert np.all(cos_inc[both] > math.cos(math.radians(60.0)))


def test_ground_truth_is_the_footprints_closed_form() -> None:
    body = Mound(x=500.0, y=-30.0, heading=-2.2, half_length=130.0, half_width=80.0,
                 height=90.0, narrowing=0.18, rise=0.3, rim_deg=35.0)
    t = body.truth()
    # against a rasterised footprint (0.25 mm grid in the body frame)
    g = np.arange(-200.0, 200.0, 0.25)
    ss, tt = np.meshgrid(g, g)
    c, s = math.cos(body.heading), math.sin(body.heading)
    px, py = body.x + ss * c - tt * s, body.y + ss * s + tt * c
    inside = body.surface(px, py) > 0
    assert ss[inside].max() - ss[inside].min() == pytest.approx(t.length, abs=0.6)
    assert tt[inside].max() - tt[inside].min() == pytest.approx(t.width, abs=0.6)
    assert math.hypot(px[inside].mean() - t.x, py[inside].mean() - t.y) < 0.2
    # the root end is taller and narrower, the centroid lies toward the leaf end
    assert t.h_b > t.h_c
    s_bar = (t.x - body.x) * c + (t.y - body.y) * s
    assert s_bar < -2.0


def test_sensor_noise_follows_the_published_axial_model() -> None:
    rng = np.random.default_rng(4)
    k = Kinect(holes=0, dropout=0.0)
    fr = render([], rng, CAM, k)
    u, v = _pixels()
    _, cos_inc = cast([], CAM, u, v)
    sigma = k.sigma(fr.ideal, cos_inc)
    err = fr.depth.astype(float) - fr.ideal
    ok = fr.depth > 0
    # whole millimetres add 1/12 mm² of variance
    z = err[ok] / np.sqrt(sigma[ok] ** 2 + 1.0 / 12.0)
    assert np.std(z) == pytest.approx(1.0, abs=0.03)
    # σ grows with range: the far corner of the tilted view is noisier than the near one
    assert sigma.max() > 1.04 * sigma.min()


def test_flying_pixels_lie_on_depth_edges_between_the_two_surfaces() -> None:
    rng = np.random.default_rng(5)
    body = random_mound(rng, "steep", CAM)
    k = Kinect(noise_scale=0.0, holes=0, dropout=0.0, edge_drop=0.0, grazing_deg=90.0)
    fr = render([body], rng, CAM, k)
    off = np.abs(fr.depth.astype(float) - np.rint(fr.ideal)) > 3.0
    assert off.sum() > 20  # a steep body has a ring of them
    pad = np.pad(fr.ideal, 1, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, (3, 3))
    lo, hi = win.min(axis=(-1, -2)), win.max(axis=(-1, -2))
    assert np.all((hi - lo)[off] > k.edge_mm)
    assert np.all((fr.depth[off] >= lo[off] - 1) & (fr.depth[off] <= hi[off] + 1))


# ----------------------------------------------------------------------------- the state

N_PER_RIM = 12


@pytest.fixture(scope="module")
def frames() -> dict[str, list[tuple[Mound, Frame]]]:
    out: dict[str, list[tuple[Mound, Frame]]] = {}
    for i, rim in enumerate(("steep", "gentle")):
        rng = np.random.default_rng(900 + i)
        out[rim] = []
        for _ in range(N_PER_RIM):
            body = random_mound(rng, rim, CAM)
            out[rim].append((body, render([body], rng, CAM, Kinect())))
    return out


def errors(body: Mound, fr: Frame) -> dict[str, float]:
    """The state's errors against the frame's closed-form truth."""
    f = extract_state(fr.depth, fr.reference, MODEL)
    s, t = f.state, fr.truths[0]
    th = math.atan2(s[IDX["sin_theta"]], s[IDX["cos_theta"]])
    return {"length": s[IDX["l_a"]] / t.length - 1.0, "width": s[IDX["w_a"]] / t.width - 1.0,
            "centroid_mm": math.hypot(s[IDX["x_a"]] - t.x, s[IDX["y_a"]] - t.y),
            "theta_deg": abs(math.degrees((th - t.theta + math.pi) % (2 * math.pi) - math.pi)),
            "h_b_mm": s[IDX["h_b"]] - t.h_b, "h_c_mm": s[IDX["h_c"]] - t.h_c,
            "ambiguous": float(f.ambiguous_direction)}


@pytest.mark.parametrize("rim", ["steep", "gentle"])
def test_length_and_width_are_the_footprints_extents_within_3_percent(
        frames: dict[str, list[tuple[Mound, Frame]]], rim: str) -> None:
    errs = [errors(b, fr) for b, fr in frames[rim]]
    worst_l = max(abs(e["length"]) for e in errs)
    worst_w = max(abs(e["width"]) for e in errs)
    cen = [e["centroid_mm"] for e in errs]
    th = [e["theta_deg"] for e in errs if not e["ambiguous"]]
    print(f"{rim}: length {worst_l:.1%}, width {worst_w:.1%}, centroid median "
          f"{np.median(cen):.1f} max {max(cen):.1f} mm, θ median {np.median(th):.1f}° max "
          f"{max(th):.1f}°")
    assert worst_l <= 0.03 and worst_w <= 0.03
    # the centroid of the footprint (documented in policies.features) and the axis
    assert np.median(cen) <= 2.5 and max(cen) <= 5.0
    assert np.median(th) <= 1.5 and max(th) <= 6.0


@pytest.mark.parametrize("rim", ["steep", "gentle"])
def test_direction_points_to_the_root_end(frames: dict[str, list[tuple[Mound, Frame]]],
                                          rim: str) -> None:
    """b is the root end whenever the features commit to a direction; a tie is flagged."""
    errs = [errors(b, fr) for b, fr in frames[rim]]
    decided = [e for e in errs if not e["ambiguous"]]
    assert len(decided) >= 0.8 * len(errs)
    assert all(e["theta_deg"] < 90.0 for e in decided)
    # heights at b and c: window medians on a curved top, so within a few mm
    assert all(abs(e["h_b_mm"]) <= 8.0 and abs(e["h_c_mm"]) <= 8.0 for e in decided)


def test_a_gentle_rim_is_not_cut_at_the_threshold() -> None:
    """The same gently sloped body read with the object threshold at 12 and at 20 mm: the
    rim's slope carries the outline to the table either way (a threshold outline alone would
    lose (20 − 12) / tan 35° ≈ 11 mm at each end)."""
    from policies.features import FeatureConfig

    rng = np.random.default_rng(11)
    body = replace(random_mound(rng, "gentle", CAM), rim_deg=35.0)
    fr = render([body], rng, CAM, QUIET)
    t = fr.truths[0]
    for thr in (12.0, 20.0):
        s = extract_state(fr.depth, fr.reference, MODEL, FeatureConfig(min_height_mm=thr)).state
        assert s[IDX["l_a"]] == pytest.approx(t.length, rel=0.03), thr
        assert s[IDX["w_a"]] == pytest.approx(t.width, rel=0.03), thr


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("radius_px", [3.0, 5.0])
def test_a_dark_spot_on_the_tip_of_a_gentle_rim_is_bridged(seed: int, radius_px: float) -> None:
    """A spot of invalid pixels (dark or specular) right on the end of the major axis of a
    gently sloped body dents the mask where the length is measured; the outline is carried
    across it (``outline._bridge``). Measured without the bridge: up to 5.4 % short."""
    rng = np.random.default_rng(20 + seed)
    body = replace(random_mound(rng, "gentle", CAM), rim_deg=35.0)
    fr = render([body], rng, CAM, QUIET)
    tip = np.array([body.x + body.half_length * math.cos(body.heading),
                    body.y + body.half_length * math.sin(body.heading), 0.0])
    tu, tv = CAM.pixel_of(tip)
    u, v = _pixels()
    depth = fr.depth.copy()
    depth[(u - float(tu)) ** 2 + (v - float(tv)) ** 2 <= radius_px**2] = 0
    s = extract_state(depth, fr.reference, MODEL).state
    assert s[IDX["l_a"]] == pytest.approx(fr.truths[0].length, rel=0.025)
