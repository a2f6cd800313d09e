"""A finger never presses a head harder than its motor's stall force, in any phase.

The forces checked here are the TRUE ones (``World.true_pressure``: what bruises the head and
what the sensors read before noise), summed per finger — not the hand's own stall check — so a
stall check that sees another geometry than the pressure (the head's slide left out), or a
finger that does not give way while at rest or opening, fails them. Each constructed case
below but two (marked) pressed past the stall on the world before this check: the numbers in
the comments are main's at 1a96970.
"""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.core.clock import FakeClock
from drivers.reflex.tactile import significant_pressure
from drivers.sim.config import WorldConfig
from drivers.sim.lettuce import LettucePose
from drivers.sim.teacher import SimTeacher
from drivers.sim.world import World

STALL = 40.0  # N, WorldConfig's tactile.stall_force
NPC = 0.1  # N per count, WorldConfig's tactile.newton_per_count
TOL = 0.5  # N: the give-way passes settle the slide's coupling to within this
# one sensor can carry at most the whole finger's stall force
SENSOR_MAX = STALL / NPC
POSE = LettucePose(605.2428234477471, -99.35261519164904, -0.18029982717864845, 0.0)
UP = np.array([0.0, 0.0, 1.0])


def scene(head: int = 5, pose: LettucePose = POSE) -> tuple[World, object]:
    w = World(WorldConfig(seed=0), FakeClock())
    assert w.cfg.tactile.stall_force == STALL and w.cfg.tactile.newton_per_count == NPC
    w.use_batch("test")
    plan = SimTeacher(seed=1, inconsistent_share=0.0).intended(w.new_scene(head, t=0.0,
                                                                            pose=pose))
    return w, plan


class Watch:
    """Looks at the world every 25 ms tick, as the hand node does, and keeps the worst."""

    def __init__(self, w: World, t0: float) -> None:
        # from t0 on: the world is driven forward in time (never looked at before a command)
        self.w, self.tick = w, int(np.ceil(t0 / w.period - 1e-9))
        self.force = np.zeros(3)  # N, highest summed true force per finger
        self.sensor = 0.0  # counts, highest true sensor
        self.excess: list[tuple[float, int, float, float]] = []  # (t, finger, N, flex)

    def until(self, t_end: float) -> float:
        w = self.w
        while self.tick * w.period <= t_end:
            t = self.tick * w.period
            s = w.hand_sample(t, self.tick)
            p = w.true_pressure(t)[0]
            f = p.sum(axis=1) * NPC
            self.force = np.maximum(self.force, f)
            self.sensor = max(self.sensor, float(p.max()))
            for k in np.flatnonzero(f > STALL + TOL):
                # at its open limit a finger can give no more (the arm presses the open hand)
                if s.flex[k] > 1e-6:
                    self.excess.append((t, int(k), float(f[k]), float(s.flex[k])))
            self.tick += 1
        return self.tick * w.period

    def check(self) -> None:
        assert not self.excess, f"fingers pressed past their {STALL} N stall: {self.excess[:5]}"
        assert self.force.max() <= STALL + TOL
        assert self.sensor <= SENSOR_MAX


def test_a_precurled_finger_brought_down_onto_a_head_gives_way() -> None:
    # the approach with the fingers pre-curled to 1.2 rad (at rest: a position target reached)
    # and the grasp 30 mm off along the head: 480.8 true counts on one sensor on main
    w, plan = scene()
    r = plan.rotation
    pos = plan.position - 30.0 * r[:, 1]
    w.hand_position(np.full(3, 1.2), plan.pre, 0.0)
    watch = Watch(w, 1.0)
    t = watch.until(w.move(pos - r[:, 2] * 60.0, r, 250.0, 1.0).arrival)
    m = w.move(pos, r, 80.0, t)
    watch.until(m.arrival + 0.5)
    watch.check()
    assert watch.force.max() > STALL - TOL  # it did reach the head and stall there
    assert float(w._finger_state(m.arrival + 0.5)[0].min()) < 1.2 - 0.05  # it gave way


@pytest.mark.parametrize(("offset", "main_newton"), [(-12.0, 47.3), (0.0, 47.7), (12.0, 48.4)])
def test_the_stall_check_includes_the_slide_on_the_table(offset: float,
                                                         main_newton: float) -> None:
    # a close at 1 rad/s looked at 1 s later: on main each finger stalled at 40 N in a check
    # without the head's slide, while the true force with it was `main_newton` N on the thumb
    w, plan = scene()
    d2 = plan.rotation[:, 0].copy()
    d2[2] = 0.0
    pos = plan.position + offset * d2 / np.linalg.norm(d2)
    w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
    t = w.move(pos + 120.0 * UP, plan.rotation, 1000.0, 1.0).arrival
    t = w.move(pos, plan.rotation, 80.0, t).arrival
    w.hand_velocity(np.full(3, 1.0), t)
    p = w.true_pressure(t + 1.0)[0]
    f = p.sum(axis=1) * NPC
    assert f.max() <= STALL + TOL, (f, main_newton)
    assert f.max() > STALL - TOL  # closed until a finger stalled
    assert float(p.max()) <= SENSOR_MAX


@pytest.mark.parametrize("keep", [0, 1, 2])
def test_a_held_slide_counts_in_the_stall_check(keep: int) -> None:
    # close to a threshold, stop all fingers but `keep` (it stays commanded closing, as a
    # blocked finger may), lift and carry: on main the thumb kept on reached 58.4 N true
    # (the held slide of −4.8 mm left out of its check), one sensor 121 counts; fingers 1
    # and 2 kept on stayed within their stall there too (the slide pushes the head away)
    w, plan = scene()
    d2 = plan.rotation[:, 0].copy()
    d2[2] = 0.0
    pos = plan.position - 8.0 * d2 / np.linalg.norm(d2)
    w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
    t = w.move(pos + 120.0 * UP, plan.rotation, 1000.0, 1.0).arrival
    t = w.move(pos, plan.rotation, 80.0, t).arrival
    w.hand_velocity(np.full(3, 0.3), t)
    tick = int(np.ceil(t / w.period))
    while True:
        s = w.hand_sample(tick * w.period, tick)
        if significant_pressure(s.pressure).max() >= plan.spt.min() or tick * w.period > t + 6:
            break
        tick += 1
    t = tick * w.period
    v = np.zeros(3)
    v[keep] = 0.3
    w.hand_velocity(v, t)
    watch = Watch(w, t)
    m = w.move(pos + 100.0 * UP, plan.rotation, 80.0, t)
    watch.until(m.arrival + 1.0)
    assert w.state == "held"
    watch.check()


def _random_cycle(seed: int) -> Watch:
    """One grasp cycle with random head, pose, grasp offsets, pre-curl, close speed and
    command times, looked at every tick through approach, close, lift, carry, place, open and
    retreat; some cycles leave one finger commanded closing through the carry."""
    rng = np.random.default_rng([seed, 0x57A11])
    w = World(WorldConfig(seed=int(seed)), FakeClock())
    w.use_batch("test")
    head = int(rng.integers(len(w.batch)))
    x0, x1, y0, y1 = w.cfg.pick_area
    pose = LettucePose(float(rng.uniform(x0 + 120, x1 - 120)),
                       float(rng.uniform(y0 + 120, y1 - 120)),
                       float(rng.uniform(-np.pi, np.pi)))
    plan = SimTeacher(seed=int(seed), inconsistent_share=0.0).intended(
        w.new_scene(head, t=0.0, pose=pose))
    r = plan.rotation
    pos = (plan.position + rng.uniform(-30, 30) * r[:, 1] + rng.uniform(-15, 15) * r[:, 0]
           + rng.uniform(-20, 15) * UP)
    f = float(rng.uniform(max(0.0, plan.f - 0.3), 1.3))
    lag = float(rng.uniform(0.0, 0.1))
    w.hand_position(np.full(3, f), plan.pre, 0.0)
    watch = Watch(w, 0.8)
    t = watch.until(w.move(pos - r[:, 2] * 80.0, r, 300.0, 0.8).arrival)
    m = w.move(pos, r, float(rng.uniform(60, 200)), t)
    if m.fault:
        watch.until(m.arrival + 0.2)
        return watch
    t = watch.until(m.arrival + float(rng.uniform(0.0, 0.2)))
    w.hand_velocity(np.full(3, float(rng.uniform(0.3, 2.0))), t, lag=lag)
    t = watch.until(t + float(rng.uniform(0.2, 2.5)))
    if rng.random() < 0.3:
        v = np.zeros(3)
        v[int(rng.integers(3))] = float(rng.uniform(0.1, 0.5))
        w.hand_velocity(v, t, lag=lag)
    else:
        w.hand_stop(t, lag=lag)
    place = np.asarray(w.cfg.place_point, float)
    z = float(pos[2])
    for target, speed in ((pos + 150.0 * UP, 80.0),
                          (place + (z + 150.0) * UP, float(rng.uniform(200, 600))),
                          (place + (z + 30.0) * UP, 80.0)):
        m = w.move(target, r, speed, t)
        t = watch.until(m.arrival)
        if m.fault:
            return watch
    w.hand_position(np.zeros(3), plan.pre, t, lag=lag)
    t = watch.until(t + float(rng.uniform(0.1, 0.8)))
    m = w.move(place + (z + 200.0) * UP, r, 200.0, t)
    watch.until(m.arrival + 0.3)
    return watch


def test_no_finger_presses_past_its_stall_in_any_phase_of_random_cycles() -> None:
    worst = 0.0
    for seed in range(12):
        watch = _random_cycle(seed)
        watch.check()
        worst = max(worst, float(watch.force.max()))
    assert worst > STALL - TOL  # the cycles do grip: some finger reached its stall



def test_the_world_records_where_and_when_its_peaks_were() -> None:
    # the true peak (what bruises) and the highest reading the hand reported (clipped at
    # 127): their value, time, sensor and the head's state then, checked against every look
    w, plan = scene()
    w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
    watch = Watch(w, 0.8)
    t = watch.until(w.move(plan.position + 120.0 * UP, plan.rotation, 1000.0, 0.8).arrival)
    t = watch.until(w.move(plan.position, plan.rotation, 80.0, t).arrival)
    w.hand_velocity(np.full(3, 1.0), t)
    best_true, best_raw = (0.0, -1.0, (0, 0)), (-1e9, -1.0, (0, 0))
    for tick in range(watch.tick, watch.tick + 80):
        ts = tick * w.period
        raw = w.hand_sample(ts, tick).pressure
        p = w.true_pressure(ts)[0]
        if p.max() > best_true[0]:
            best_true = (float(p.max()), ts, np.unravel_index(int(np.argmax(p)), p.shape))
        if raw.max() > best_raw[0]:
            best_raw = (float(raw.max()), ts, np.unravel_index(int(np.argmax(raw)), raw.shape))
    tr = w.truth_at(ts)
    assert tr.peak is not None and tr.reading_peak is not None and tr.started == 0.0
    assert tr.peak.value == pytest.approx(tr.peak_pressure) == pytest.approx(best_true[0])
    assert tr.peak.t == pytest.approx(best_true[1])
    assert (tr.peak.finger, tr.peak.sensor) == tuple(int(x) for x in best_true[2])
    assert tr.peak.world_state == "on_table" and tr.peak.closing
    assert tr.reading_peak.value == best_raw[0] <= 127
    assert tr.reading_peak.t == pytest.approx(best_raw[1])
    assert (tr.reading_peak.finger, tr.reading_peak.sensor) == tuple(int(x) for x in best_raw[2])
    w.new_scene(3, t=ts + 1.0)  # a new scene starts its own record
    tr = w.truth_at(ts + 1.0)
    assert tr.peak is None and tr.reading_peak is None and tr.started == ts + 1.0
