"""The shared world: config validation, rendering geometry, determinism, scene outcome."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cellctl.core.clock import FakeClock
from cellctl.core.errors import ConfigError
from drivers.reflex.tactile import significant_pressure
from drivers.sim.config import WorldConfig
from drivers.sim.lettuce import BASE_LIP, LettucePose
from drivers.sim.teacher import SimTeacher, execute_plan
from drivers.sim.world import World


def make(seed: int = 3, **kw: object) -> World:
    return World(WorldConfig(seed=seed, **kw), FakeClock())  # type: ignore[arg-type]


@pytest.mark.parametrize(("options", "field"), [
    ({"seed": -1}, "sim.seed"),
    ({"n_lettuces": 0}, "sim.n_lettuces"),
    ({"batch": "other"}, "sim.batch"),
    ({"pick_area": [700, 400, -250, 150]}, "sim.pick_area"),
    ({"place_radius": 0}, "sim.place_radius"),
    ({"lettuce": {"length": [300, 200]}}, "sim.lettuce.length"),
    ({"lettuce": {"bogus": 1}}, "sim.lettuce.bogus"),
    ({"tactile": {"saturation": "high"}}, "sim.tactile.saturation"),
    ({"tactile": {"period": 0}}, "sim.tactile.period"),
    ({"arm": {"max_speed": -5}}, "sim.arm.max_speed"),
    ({"noise": {"dropout": 0.9}}, "sim.noise"),
    ({"nope": 1}, "sim.nope"),
])
def test_bad_config_names_the_field(options: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        World.from_options(options, FakeClock())
    assert err.value.context["field"] == field


def test_from_options_builds_batches_with_separate_seeds() -> None:
    w = World.from_options({"seed": 1, "n_lettuces": 5, "test_n_lettuces": 4,
                            "lettuce": {"length": [200, 210]}}, FakeClock())
    assert len(w.batches["teach"]) == 5 and len(w.batches["test"]) == 4
    assert all(200 <= lt.length <= 210 for lt in w.batch)
    assert {lt.length for lt in w.batches["teach"]}.isdisjoint(
        {lt.length for lt in w.batches["test"]})
    w.use_batch("test")
    assert w.new_scene().batch == "test"
    with pytest.raises(ConfigError):
        w.use_batch("unseen")


def test_lettuce_shape_root_end_taller_narrower_stiffer() -> None:
    w = make()
    for lt in w.batch:
        u = 0.6 * lt.a
        if lt.rise > 0.15:  # below that the ends may look alike (lumps, loose leaves)
            assert lt.top_at(u) > lt.top_at(-u)
        assert lt.half_width_at(u) < lt.half_width_at(-u)
        assert lt.stiffness_at(np.array([u]))[0] > lt.stiffness_at(np.array([-u]))[0]
        assert lt.com_u > 0  # denser core: centre of mass toward the root
        assert 170 <= lt.length <= 320 and lt.height * 1.0001 >= 70
        assert 0.05 < lt.mass < 2.0
    # some heads' ends are ambiguous from above (root rise near zero), as on a real line
    rises = [lt.rise for lt in make(n_lettuces=40).batch]
    assert min(rises) < 0.05 and max(rises) > 0.4
    masses = [lt.mass for lt in make(n_lettuces=40).batch]
    assert min(masses) >= 0.3 and max(masses) <= 0.7  # the configured mass range, kg


def test_depth_footprint_centre_projects_where_truth_says() -> None:
    w = make(seed=5)
    for _ in range(4):
        tr = w.new_scene()
        depth = w.ideal_depth()
        table = w.renderer.rays.t_table
        height = table - depth
        v, u = np.nonzero(height > 5.0)
        assert u.size > 500
        # back-project the mask pixels to the table plane; their centroid ~ the footprint's
        pts = w.camera.pixel_to_base(u.astype(float), v.astype(float), table[v, u])
        c = pts[:, :2].mean(axis=0)
        assert np.hypot(*(c - tr.centre[:2])) < 0.12 * tr.length
        # the highest point has about the head's height
        assert abs(height.max() - tr.height) < 0.1 * tr.height
        # and the major axis of the mask follows θ (mod π)
        d = pts[:, :2] - c
        _evals, evecs = np.linalg.eigh(d.T @ d)
        ax = evecs[:, 1]
        ang = abs(np.arctan2(ax[1], ax[0]) - tr.theta) % np.pi
        assert min(ang, np.pi - ang) < 0.25


def test_noisy_frame_and_reference_agree_on_the_table() -> None:
    w = make()
    w.new_scene()
    frame, ref = w.capture(), w.reference()
    frame.validate()
    assert frame.depth.shape == (424, 512) and frame.depth.dtype == np.uint16
    assert ref.reference and ref.seq == 0
    valid = (frame.depth > 0) & (ref.depth > 0)
    assert 0.9 < valid.mean() < 1.0  # some invalid pixels, most valid
    diff = ref.depth.astype(float) - frame.depth.astype(float)
    assert abs(np.median(diff[valid])) <= 1.0  # the table is where the reference says
    assert not np.array_equal(frame.depth, ref.depth)  # each with its own noise
    img = cv2.imdecode(frame.color_jpeg, cv2.IMREAD_COLOR)
    assert img is not None
    assert img.shape == (540, 960, 3)
    b, g, r = (img[..., i].astype(int) for i in range(3))
    assert ((g > r + 30) & (g > b + 30)).mean() > 0.005  # a green head on a grey table
    nocolor = w.capture(color=False)
    assert nocolor.color_jpeg.size == 0 and nocolor.seq == frame.seq + 1


def test_gripper_occludes_only_over_the_table() -> None:
    w = make()
    w.new_scene(pose=LettucePose(650.0, 100.0, 0.0))
    at_home = w.ideal_depth(0.0)
    home_top = w.arm.home_position + np.array([0.0, 0.0, 140.0])
    u, v = w.camera.project(w.camera.base_to_camera(home_top))
    assert at_home[int(v), int(u)] == pytest.approx(w.renderer.rays.t_table[int(v), int(u)])
    pos = np.array([500.0, -150.0, 300.0])
    m = w.move(pos, w.arm.home_rotation, 1000.0, 0.0)
    over = w.ideal_depth(m.arrival)
    u, v = w.camera.project(w.camera.base_to_camera(pos + np.array([0.0, 0.0, 140.0])))
    assert over[int(v), int(u)] == pytest.approx(1100 - 440.0, abs=2.0)


def test_same_seed_same_frames_and_tactile_streams() -> None:
    def run(seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        w = make(seed=seed)
        teacher = SimTeacher(seed=1)
        frames, tactile = [], []
        for _ in range(2):
            tr = w.new_scene(t=0.0)
            frames.append(w.capture(0.0).depth)
            plan = teacher.plan(tr)
            w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
            w.move(plan.position, plan.rotation, 1000.0, 0.0)
            w.hand_velocity(np.full(3, 0.5), 2.0)
            for k in range(80, 160):
                tactile.append(w.hand_sample(k * 0.025, k).pressure)
            frames.append(w.capture(4.0).depth)
        return frames, tactile

    f1, t1 = run(4)
    f2, t2 = run(4)
    f3, _t3 = run(5)
    assert all(np.array_equal(a, b) for a, b in zip(f1, f2, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(t1, t2, strict=True))
    assert max(float(np.abs(a).max()) for a in t1) > 10  # the stream saw contact
    assert not all(np.array_equal(a, b) for a, b in zip(f1, f3, strict=True))


def test_good_cycle_moves_the_head_to_the_place_area() -> None:
    w = make(seed=2)
    teacher = SimTeacher(seed=2, inconsistent_share=0.0)
    for _ in range(6):
        tr = w.new_scene(t=0.0)
        ex = execute_plan(w, teacher.plan(tr), t0=0.0)
        if ex.success:
            break
    else:
        pytest.fail("no successful cycle in 6 consistent demonstrations")
    after = ex.truth
    assert after.state == "placed" and not after.bruised
    assert np.hypot(*(after.centre[:2] - w.cfg.place_point[:2])) < w.cfg.place_radius
    height = w.renderer.rays.t_table - w.ideal_depth(ex.t_end)
    pts_mask = height > 5.0
    v, u = np.nonzero(pts_mask)
    xy = w.camera.pixel_to_base(u.astype(float), v.astype(float),
                                w.renderer.rays.t_table[v, u])[:, :2]
    x0, x1, y0, y1 = w.cfg.pick_area
    in_pick = (xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1 - 60)
    assert in_pick.sum() < 50  # gone from the pick area
    assert np.hypot(*(xy.mean(axis=0) - w.cfg.place_point[:2])) < 120  # lying at the place


def test_truth_needs_a_scene() -> None:
    with pytest.raises(ConfigError, match="new_scene"):
        _ = make().truth


def up(z: float) -> np.ndarray:
    return np.array([0.0, 0.0, z])


def test_pressure_rises_from_zero_at_the_table_plane() -> None:
    """Near the table a point lies at most BASE_LIP × its height inside the head (the rim lifts
    off the table), below it nowhere: no point jumps from 0 to deep as it rises through z = 0."""
    w = make(seed=3)
    rng = np.random.default_rng(0)
    for lt in w.batch[:6]:
        q = np.stack([rng.uniform(-lt.a, lt.a, 400), rng.uniform(-lt.b, lt.b, 400),
                      np.zeros(400)], axis=-1)
        for z in (-5.0, 0.0, 0.01, 0.5, 3.0):
            d, _ = lt.penetration_local(q + up(z))
            assert d.max() <= max(0.0, BASE_LIP * z) + 1e-9
            sd, _ = lt.signed_depth_local(q + up(z))
            np.testing.assert_allclose(np.maximum(sd, 0.0), d)
        # high enough above the table the lip no longer matters
        deep, _ = lt.penetration_local(q + up(30.0))
        assert deep.max() > 10.0


@pytest.mark.parametrize(("head", "dz"), [(0, -15.0), (1, 0.0), (8, 0.0), (11, -15.0), (19, 0.0)])
def test_a_finger_at_the_final_speed_raises_no_sensor_by_leaps(head: int, dz: float) -> None:
    # grasps low on the head: the distal sensors sweep under the table and come back up
    # inside the footprint (before the rim lift: 117–124 counts in one sample in each of these)
    w = make(seed=3)
    plan = SimTeacher(seed=1, inconsistent_share=0.0).intended(w.new_scene(head))
    w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
    pos = plan.position + up(dz)
    assert not w.move(pos + up(120.0), plan.rotation, 1000.0, 1.0).fault
    t = w.move(pos, plan.rotation, 1000.0, 2.0).arrival
    w.hand_velocity(np.full(3, 0.3), t)
    tick = int(np.ceil(t / w.period))
    samples = [w.hand_sample((tick + i) * w.period, tick + i).pressure.astype(float)
               for i in range(160)]
    rises = np.diff(np.array(samples), axis=0).max(axis=(1, 2))
    # 0.3 rad/s × 25 ms at the distal sensors is < 0.7 mm of travel per sample
    assert rises.max() < 25.0, rises.max()
    assert max(s.max() for s in samples) > 40.0  # the fingers really pressed the head


def test_a_released_head_leaves_the_opening_fingers_without_a_spike() -> None:
    """Opening the hand over the place point: the head stays between the fingers until they
    let go, then lies on the table (it used to drop under the still-closed fingers: 114)."""
    w = make(seed=3)
    teacher = SimTeacher(seed=1, inconsistent_share=0.0)
    released = 0
    for head in range(6):
        plan = teacher.intended(w.new_scene(head, t=0.0))
        w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
        t = w.move(plan.position + up(120.0), plan.rotation, 1000.0, 1.0).arrival
        t = w.move(plan.position, plan.rotation, 1000.0, t).arrival
        w.hand_velocity(np.full(3, 0.3), t)
        tick = int(np.ceil(t / w.period))
        while significant_pressure(w.hand_sample(tick * w.period, tick).pressure).max() \
                < plan.spt[0] and tick * w.period < t + 6.0:
            tick += 1
        t = tick * w.period
        w.hand_stop(t)
        place = np.asarray(w.cfg.place_point)
        # carried to just above the table: the head hangs 4 mm up when the hand opens
        for target in (plan.position + up(150.0), place + up(plan.position[2] + 150.0),
                       place + up(plan.position[2] + 4.0)):
            t = w.move(target, plan.rotation, 250.0, t).arrival
        if w.state != "held":
            continue
        tick = int(np.ceil(t / w.period)) + 1
        held = w.hand_sample(tick * w.period, tick).pressure.max()
        w.hand_position(np.zeros(3), plan.pre, tick * w.period)
        after = [w.hand_sample((tick + i) * w.period, tick + i).pressure.max()
                 for i in range(1, 12)]
        assert max(after) <= held + 5.0, (held, after)
        assert w.state in ("placed", "dropped")
        assert w.truth_at((tick + 12) * w.period).centre[2] == 0.0
        released += 1
    assert released >= 3


def _release_from(w: World, head: int, offset: float, height: float) -> list[float] | None:
    """The teacher's grasp moved ``offset`` mm along the closing axis (as a learned pose is
    off), closed, lifted, carried over the place point with the head's bottom ``height`` mm up,
    opened: the per-sample peak raw value from the last held sample on (None: not held)."""
    plan = SimTeacher(seed=1, inconsistent_share=0.0).intended(w.new_scene(head, t=0.0))
    d2 = plan.rotation[:, 0].copy()
    d2[2] = 0.0
    pos = plan.position + offset * d2 / np.linalg.norm(d2)
    w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
    t = w.move(pos + up(120.0), plan.rotation, 1000.0, 1.0).arrival
    t = w.move(pos, plan.rotation, 1000.0, t).arrival
    w.hand_velocity(np.full(3, 1.0), t)
    tick = int(np.ceil(t / w.period))
    while significant_pressure(w.hand_sample(tick * w.period, tick).pressure).max() \
            < plan.spt.min() and tick * w.period < t + 4.0:
        tick += 1
    t = tick * w.period
    w.hand_stop(t)
    place = np.asarray(w.cfg.place_point)
    for target in (pos + up(180.0), place + up(pos[2] + height)):
        t = w.move(target, plan.rotation, 250.0, t).arrival
    tick = int(np.ceil(t / w.period)) + 1
    held = float(w.hand_sample(tick * w.period, tick).pressure.max())
    if w.state != "held":
        return None
    w.hand_position(np.zeros(3), plan.pre, tick * w.period)
    peaks = [held] + [float(w.hand_sample((tick + i) * w.period, tick + i).pressure.max())
                      for i in range(1, 24)]
    assert w.state in ("placed", "dropped")
    return peaks


@pytest.mark.parametrize(("head", "offset"), [(12, -11.0), (12, 4.0), (13, -12.0), (13, 8.0)])
def test_a_head_released_30_mm_up_falls_only_once_the_fingers_are_clear(
        head: int, offset: float) -> None:
    """The supervisor releases with the head's bottom place_height (30 mm) above the table.
    It used to fall a fixed 0.1 s after the hand began to open, through fingertips still
    curled under its bulge: 40 → 85 counts in one sample on a finger that was opening (the
    fault harness's monitor read 103 past the ceiling of 100 in arm-position-error)."""
    from cellctl.settings import LayoutSettings

    w = make(seed=0)
    w.use_batch("test")
    peaks = _release_from(w, head, offset, LayoutSettings().place_height)
    assert peaks is not None, "the grasp did not hold: the case no longer tests a release"
    rises = np.diff(peaks)
    # the opening fingers only relieve the head: no sample presses harder than the one before
    assert rises.max() < 5.0, (rises.max(), peaks)
    assert peaks[0] > 30.0  # it was really held
    # and it is down on the table once they have let go
    assert w.truth_at(w.clock.now() + 100.0).centre[2] == 0.0
