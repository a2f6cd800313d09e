"""The simulated teacher: consistent plans succeed on the world, inconsistent ones do not."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from cellctl.core.clock import FakeClock
from drivers.reflex.tactile import significant_pressure
from drivers.sim.config import WorldConfig
from drivers.sim.teacher import INCONSISTENT, SimTeacher, execute_plan
from drivers.sim.world import World

N = 16  # scenes per label: enough to separate ≥ 85 % from ≤ 40 % (runs in a few seconds)


def outcomes(label: str, seed: int = 11) -> collections.Counter:
    w = World(WorldConfig(seed=seed), FakeClock())
    teacher = SimTeacher(seed=5)
    out: collections.Counter = collections.Counter()
    for _ in range(N):
        tr = w.new_scene(t=0.0)
        out[execute_plan(w, teacher.plan(tr, label=label), t0=0.0).truth.outcome] += 1
    return out


def test_consistent_plans_mostly_succeed() -> None:
    out = outcomes("consistent")
    assert out["success"] >= 0.85 * N, out


@pytest.mark.parametrize(("label", "max_success", "expected"), [
    ("wrong_orientation", 0.25, "slipped"),
    ("missed_position", 0.25, None),
    # at most half: 7 of 16 with friction unseen, 8 of 16 since half of it follows the head's
    # look (flat, open heads grip better, at the leaf end too)
    ("wrong_end", 0.5, "slipped"),
    ("bad_grip", 0.1, None),
])
def test_inconsistent_plans_mostly_fail(label: str, max_success: float,
                                        expected: str | None) -> None:
    out = outcomes(label)
    assert out["success"] <= max_success * N, out
    if expected is not None:
        assert out[expected] >= 0.5 * N, out


def test_squeezing_past_the_limit_bruises() -> None:
    w = World(WorldConfig(seed=4), FakeClock())
    teacher = SimTeacher(seed=1)
    bruised = 0
    for _ in range(6):
        tr = w.new_scene(t=0.0)
        plan = teacher.plan(tr, label="consistent")
        plan.spt = np.full(3, 1.2 * tr.damage_limit)
        ex = execute_plan(w, plan, t0=0.0, ceiling=127.0)
        bruised += ex.truth.bruised
        assert ex.truth.peak_pressure >= 0.0
    assert bruised >= 5


def test_share_and_labels_of_inconsistent_plans() -> None:
    w = World(WorldConfig(seed=1), FakeClock())
    tr = w.new_scene(t=0.0)
    teacher = SimTeacher(seed=9, inconsistent_share=0.3)
    labels = [teacher.plan(tr).label for _ in range(400)]
    share = 1 - labels.count("consistent") / 400
    assert 0.22 < share < 0.38
    assert set(labels) - {"consistent"} == set(INCONSISTENT)
    none = SimTeacher(seed=9, inconsistent_share=0.0)
    assert all(none.plan(tr).consistent for _ in range(50))


def test_plan_is_top_down_across_the_body_toward_the_root() -> None:
    w = World(WorldConfig(seed=2), FakeClock())
    teacher = SimTeacher(seed=3)
    for _ in range(10):
        tr = w.new_scene(t=0.0)
        plan = teacher.plan(tr, label="consistent")
        a = plan.action()
        assert a.shape == (17,)
        d1, d2 = plan.rotation[:, 2], plan.rotation[:, 0]
        assert d1[2] < -0.99  # top-down
        axis = np.array([np.cos(tr.theta), np.sin(tr.theta), 0.0])
        assert abs(d2 @ axis) < 0.2  # closing across the major axis
        assert (plan.position[:2] - tr.centre[:2]) @ axis[:2] > 0  # toward the root end
        assert np.all(plan.spt < tr.damage_limit) and np.all(plan.spt > 10)
        assert 0.0 <= plan.f <= 1.2 and 0.0 <= plan.pre <= 1.5
        wrong = teacher.plan(tr, label="wrong_orientation")
        assert abs(wrong.rotation[:, 0] @ axis) > 0.8


def test_bad_teacher_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="inconsistent_share"):
        SimTeacher(inconsistent_share=1.5)
    with pytest.raises(ValueError, match="kinds"):
        SimTeacher(kinds=("sneeze",))
    w = World(WorldConfig(seed=2), FakeClock())
    with pytest.raises(ValueError, match="label"):
        SimTeacher().plan(w.new_scene(t=0.0), label="oops")


def test_too_light_a_squeeze_slips_and_an_early_release_drops() -> None:
    w = World(WorldConfig(seed=6), FakeClock())
    teacher = SimTeacher(seed=4)
    tr = w.new_scene(t=0.0)
    light = teacher.plan(tr, label="consistent")
    light.spt = np.full(3, 8.0)  # just past first touch
    ex = execute_plan(w, light, t0=0.0)
    assert ex.truth.outcome == "slipped" and ex.truth.state == "on_table", ex.truth.events
    assert any(e[1] == "slipped" for e in ex.truth.events)
    # a good grasp released on the way, far from the place point: dropped where it was
    for _ in range(5):
        tr = w.new_scene(t=0.0)
        plan = teacher.plan(tr, label="consistent")
        w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
        t = w.move(plan.position, plan.rotation, 600.0, 1.0).arrival
        w.hand_velocity(np.full(3, 0.3), t)
        k = int(np.ceil(t / 0.025))
        while True:
            s = w.hand_sample(k * 0.025, k)
            if significant_pressure(s.pressure).max() >= plan.spt[0] or k * 0.025 > t + 5:
                break
            k += 1
        w.hand_stop(k * 0.025)
        up = plan.position + np.array([0.0, 0.0, 200.0])
        t = w.move(up, plan.rotation, 300.0, k * 0.025 + 0.03).arrival
        if w.truth_at(t).state == "held":
            break
    else:
        pytest.fail("no grasp held in 5 tries")
    w.hand_position(np.zeros(3), plan.pre, t)
    after = w.truth_at(t + 1.0)
    assert after.state == "dropped" and not after.success
    assert np.hypot(*(after.centre[:2] - up[:2])) < 60  # fell under the gripper
    assert after.centre[2] == 0.0
