"""The sim Kinect's depth noise grows with the incidence angle as well as with range
(Fankhauser et al., ICAR 2015; drivers/sim/depth_noise.py): measured on rendered frames of a
flat and a tilted plane, against the axial model written out here from the paper, with the
incidence computed from the plane's own normal (not from the image, as the model does)."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.core.errors import ConfigError
from drivers.sim.config import WorldConfig
from drivers.sim.depth_noise import DepthNoise
from policies.camera import CameraModel

CAM = CameraModel()
INTR = (CAM.fx, CAM.fy, CAM.cx, CAM.cy)


def _expected_sigma(z_mm: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Fankhauser et al. 2015: σ_z = 1.5 − 0.5 z + 0.3 z² + 0.1 z^1.5 · θ²/(π/2 − θ)² mm, z in
    m, θ capped at 80° (as read in Kinect_Smoothing's _axial_noise_pf; see
    drivers/sim/depth_noise.py)."""
    z = z_mm / 1000.0
    th = np.minimum(theta, np.radians(80.0))
    return 1.5 - 0.5 * z + 0.3 * z ** 2 + 0.1 * z ** 1.5 * th ** 2 / (np.pi / 2 - th) ** 2


def _plane(tilt_deg: float, through_mm: float = 1100.0) -> tuple[np.ndarray, np.ndarray]:
    """Ideal depth of a plane through (0, 0, through) on the optical axis, its normal tilted
    by ``tilt_deg`` about the camera's x axis; and each pixel's true incidence angle."""
    a = np.radians(tilt_deg)
    n = np.array([0.0, np.sin(a), -np.cos(a)])
    u, v = np.meshgrid(np.arange(CAM.width, dtype=float), np.arange(CAM.height, dtype=float))
    r = CAM.pixel_to_camera(u, v, np.ones_like(u))  # the ray per unit of camera z
    denom = r @ n
    z = (n @ np.array([0.0, 0.0, through_mm])) / denom
    z = np.where((denom < 0) & (z > 0), z, 0.0)
    theta = np.arccos(np.abs(denom) / np.linalg.norm(r, axis=-1))
    return z, theta


def _measured(noise: DepthNoise, ideal: np.ndarray, frames: int = 3) -> np.ndarray:
    """Squared error of the noisy frames against the ideal depth, per pixel, mean over frames
    (frames rounded to whole mm as the Kinect's are: + 1/12 mm² of rounding)."""
    acc = np.zeros(ideal.shape)
    for k in range(frames):
        out = noise.apply(ideal, np.random.default_rng(100 + k), INTR).astype(float)
        acc += (out - ideal) ** 2
    return acc / frames


BARE = dict(dropout=0.0, holes=0, flying=0.0)


@pytest.mark.parametrize(("tilt", "lo_deg", "hi_deg", "through"), [
    (0.0, 0.0, 25.0, 1100.0),   # facing the camera: the range term alone
    (0.0, 0.0, 25.0, 700.0),    # near: 1.30 mm (range² alone would give 0.74)
    (0.0, 0.0, 25.0, 2500.0),   # far: 2.13 mm (range² alone: 9.4)
    (55.0, 45.0, 60.0, 1100.0),   # a head's flank
    (55.0, 60.0, 75.0, 1100.0),   # steeper: the angle term now larger than the range term
])
def test_axial_noise_follows_range_and_incidence(tilt: float, lo_deg: float, hi_deg: float,
                                                 through: float) -> None:
    ideal, theta = _plane(tilt, through)
    meas = _measured(DepthNoise(**BARE), ideal)  # type: ignore[arg-type]
    sel = np.zeros(ideal.shape, bool)
    sel[2:-2, 2:-2] = True
    deg = np.degrees(theta)
    sel &= (ideal > 600) & (ideal < 3000) & (deg >= lo_deg) & (deg < hi_deg)
    assert sel.sum() > 5000
    want = _expected_sigma(ideal[sel], theta[sel])
    got_var, want_var = float(meas[sel].mean()), float(np.mean(want ** 2 + 1 / 12))
    assert got_var == pytest.approx(want_var, rel=0.04), (got_var, want_var)


def test_a_tilted_plane_is_noisier_than_a_flat_one_at_the_same_range() -> None:
    """At the same depth (1.1 m, the cell's), a plane seen at ~70° gives ~2.1× the σ of one
    facing the camera (2.7 vs 1.3 mm); without the angle term both get the range term's."""
    flat, _ = _plane(0.0)
    tilted, th_t = _plane(70.0)
    centre = np.zeros(flat.shape, bool)
    centre[190:220, 240:270] = True  # near the optical axis: z ≈ 1100 mm on both planes
    m_f = np.sqrt(_measured(DepthNoise(**BARE), flat)[centre].mean())  # type: ignore[arg-type]
    m_t = np.sqrt(_measured(DepthNoise(**BARE), tilted)[centre].mean())  # type: ignore[arg-type]
    assert abs(np.median(tilted[centre]) - 1100.0) < 30.0
    assert 60.0 < np.degrees(np.median(th_t[centre])) < 80.0
    assert m_t > 1.6 * m_f
    # the range-only model (the bed before) gives both the same σ: this is what is new
    r_f = np.sqrt(_measured(DepthNoise(sigma_incidence=0.0, **BARE), flat)[centre].mean())  # type: ignore[arg-type]
    r_t = np.sqrt(_measured(DepthNoise(sigma_incidence=0.0, **BARE), tilted)[centre].mean())  # type: ignore[arg-type]
    assert r_t == pytest.approx(r_f, rel=0.1)


def test_incidence_from_the_image_matches_the_planes_normal() -> None:
    ideal, theta = _plane(40.0)
    est = DepthNoise().incidence(ideal, INTR)
    inner = np.zeros(ideal.shape, bool)
    inner[2:-2, 2:-2] = True
    inner &= ideal > 0
    assert np.abs(est[inner] - theta[inner]).max() < np.radians(0.5)
    # across a depth edge (a head's rim on the table) the normal is undefined: no angle term
    step = np.full((40, 40), 1100.0)
    step[:, 20:] = 1000.0
    assert np.all(DepthNoise().incidence(step, INTR)[:, 19:21] == 0.0)


@pytest.mark.parametrize(("field", "value"), [
    ("sigma_incidence", -0.1), ("incidence_max_deg", 90.0), ("incidence_max_deg", 0.0),
    ("intrinsics", [365.0, 0.0, 256.0, 212.0]), ("intrinsics", [365.0, 365.0]),
])
def test_bad_incidence_settings_are_refused_by_name(field: str, value: object) -> None:
    with pytest.raises(ConfigError) as ei:
        WorldConfig.from_dict({"noise": {field: value}})
    assert field in str(ei.value) and ei.value.field == "sim.noise"
