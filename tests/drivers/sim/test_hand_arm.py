"""Hand contact physics and arm kinematics of the sim world (explicit times, no clock)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.core.clock import FakeClock
from cellctl.core.geometry import top_grasp_rotation
from drivers.messages import CloseCommand
from drivers.reflex.bridge import STOP, BridgeConfig, CloseRun
from drivers.reflex.tactile import significant_pressure
from drivers.sim.config import WorldConfig
from drivers.sim.lettuce import LettucePose
from drivers.sim.teacher import SimTeacher
from drivers.sim.world import World

POSE = LettucePose(550.0, -50.0, 0.0)  # root end toward +x


def world(seed: int = 3, index: int = 5) -> World:
    w = World(WorldConfig(seed=seed), FakeClock())
    w.new_scene(lettuce_index=index, t=0.0, pose=POSE)
    return w


def grasp_at(w: World, u_share: float, t: float = 0.0) -> float:
    """Put the open hand across the head at ``u_share`` of its length (the teacher's intended
    palm height and pre-curl there); return the arrival time."""
    plan = SimTeacher(seed=0).intended(w.truth_at(t), u_share)
    w.hand_position(np.full(3, plan.f), plan.pre, t)
    m = w.move(plan.position, plan.rotation, 1000.0, t + 1.0)
    assert not m.fault
    return m.arrival


def close_samples(w: World, t0: float, speed: float, n: int) -> list:
    w.hand_velocity(np.full(3, speed), t0)
    k0 = int(np.ceil(t0 / 0.025))
    return [w.hand_sample(k * 0.025, k) for k in range(k0, k0 + n)]


def test_open_hand_reads_offsets_around_zero() -> None:
    w = world()
    s = [w.hand_sample(k * 0.025, k) for k in range(40)]
    p = np.stack([x.pressure for x in s])
    assert np.abs(p).max() < 10 and p.min() < 0  # near zero, some negative
    assert not np.any([x.contact for x in s])
    assert s[1].stamp - s[0].stamp == pytest.approx(0.025)
    assert not np.array_equal(s[0].pressure, s[1].pressure)  # per-sample noise


def test_pressure_rises_on_contact_and_keeps_rising_while_closing() -> None:
    w = world()
    t = grasp_at(w, 0.12)
    s = close_samples(w, t, 0.3, 200)
    spt = np.array([significant_pressure(x.pressure).max() for x in s])
    first = int(np.argmax(spt > 10))
    assert 0 < first < 100
    assert spt[first + 40] > spt[first] + 15  # keeps rising while the velocity lasts
    # a finger goes back only where the others push the head onto it past its stall (it is
    # back-driven, drivers/sim/hand.py): never while its own force is below the stall
    flex = np.array([x.flex for x in s])
    force = np.array([w.true_pressure(x.stamp)[0].sum(axis=1) for x in s]) * 0.1
    back = np.diff(flex, axis=0) < -1e-6
    assert back.any()  # the thumb gives way to fingers 1 + 2 (two stalls against one)
    assert np.all(force[1:][back] > 40.0 - 0.5)
    assert force.max() <= 40.0 + 0.5


def test_root_end_reads_higher_than_leaf_end_for_the_same_closure() -> None:
    peaks = {}
    for name, share in (("root", 0.3), ("leaf", -0.3)):
        w = world()
        t = grasp_at(w, share)
        s = close_samples(w, t, 0.2, 200)
        first = next(x for x in s if x.contact.any())
        # the same closure past first contact on both ends: flex +0.3 rad, then read
        w.hand_position(first.flex + 0.3, first.preshape, s[-1].stamp)
        k = round(s[-1].stamp / 0.025) + 80
        at = w.hand_sample(k * 0.025, k)
        peaks[name] = float(at.pressure.max())
    assert peaks["root"] > 1.3 * peaks["leaf"], peaks


def test_saturates_at_127_and_finger_stalls() -> None:
    w = world()
    t = grasp_at(w, 0.3)  # toward the stiff root
    s = close_samples(w, t, 1.5, 200)
    p = np.stack([x.pressure for x in s])
    assert p.max() == 127.0 and (p == 127).sum() > 3
    flex = np.array([x.flex for x in s])
    blocked = flex[-1] < 2.7  # fingers stopped by the body, not the joint limit
    assert blocked.sum() >= 2
    assert np.allclose(flex[-1], flex[-10], atol=1e-3)  # stalled: force = effort
    assert w.truth_at(s[-1].stamp).bruised  # far past the damage limit


def test_injected_sensor_faults() -> None:
    clean, w = world(), world()
    w.faults.stuck_sensor = (0, 3, -40.0)
    w.faults.saturated_sensor = (2, 8)
    s, ref = w.hand_sample(0.0, 0), clean.hand_sample(0.0, 0)
    assert s.pressure[0, 3] == -40.0 and s.pressure[2, 8] == 127.0 and s.contact[2, 8]
    # only those two sensors differ from the same world without the faults
    others = np.ones((3, 9), bool)
    others[0, 3] = others[2, 8] = False
    np.testing.assert_array_equal(s.pressure[others], ref.pressure[others])
    np.testing.assert_array_equal(s.contact[others], ref.contact[others])
    # and the edge sees the fault for what it is: a saturated sensor counts as at the ceiling,
    # the close stops in that very sample, naming its finger
    run = CloseRun(CloseCommand(thresholds=np.full(3, 60.0), ceiling=100.0), BridgeConfig(),
                   None, 0.025, 0.0, math.inf)
    assert run.step(s) == STOP and (run.reason, run.finger) == ("ceiling", 2)
    assert CloseRun(CloseCommand(thresholds=np.full(3, 60.0), ceiling=100.0), BridgeConfig(),
                    None, 0.025, 0.0, math.inf).step(ref) != STOP


# --------------------------------------------------------------------------- arm

def test_move_respects_speed_and_rotation_limits() -> None:
    w = world()
    home = w.arm.home_position
    target = home + np.array([300.0, 0.0, -200.0])
    m = w.move(target, w.arm.home_rotation, 100.0, 0.0)
    assert m.arrival == pytest.approx(np.linalg.norm(target - home) / 100.0)
    mid, _ = w.arm.pose_at(m.arrival / 2)
    assert np.allclose(mid, (home + target) / 2)
    assert w.arm_state(m.arrival / 2).moving and not w.arm_state(m.arrival + 0.1).moving
    # clamped to the 1000 mm/s limit; a big turn is bounded by the 2 rad/s limit
    m2 = w.move(target, top_grasp_rotation(np.pi), 50000.0, 10.0)
    assert m2.arrival - 10.0 == pytest.approx(np.pi / 2.0, rel=1e-3)


@pytest.mark.parametrize(("target", "reason"), [
    ((1200.0, 0.0, 300.0), "reach"),
    ((50.0, 0.0, 300.0), "radius"),
    ((500.0, 0.0, 1500.0), "z"),
    ((500.0, 0.0, -20.0), "floor"),
])
def test_workspace_limit_is_a_protective_stop_until_reset(target: tuple, reason: str) -> None:
    w = world()
    m = w.move(np.array(target), w.arm.home_rotation, 200.0, 0.0)
    assert m.refused and reason in m.fault
    assert "protective_stop" in w.arm_state(0.0).fault
    up = w.arm.home_position + np.array([0.0, 0.0, 10.0])
    again = w.move(up, w.arm.home_rotation, 200.0, 1.0)
    assert again.refused and "reset" in again.fault
    w.reset_arm(2.0)
    ok = w.move(w.arm.home_position + np.array([0.0, 0.0, 10.0]), w.arm.home_rotation, 200.0, 2.0)
    assert not ok.fault


def test_table_collision_stops_where_the_fingertips_touch() -> None:
    w = world()
    w.clear_scene()
    p = np.array([500.0, 300.0, 300.0])
    m0 = w.move(p, w.arm.home_rotation, 1000.0, 0.0)
    m = w.move(np.array([500.0, 300.0, 20.0]), w.arm.home_rotation, 100.0, m0.arrival)
    assert m.fault.startswith("collision") and not m.refused
    stop_p, stop_r = w.arm.pose_at(m.arrival + 1.0)
    tips = w.geometry.tips(stop_p, stop_r, np.zeros(3), 0.0)
    give = w.cfg.tactile.tip_give  # compliant fingertips give this far against the table
    assert give > 0
    assert tips[:, 2].min() == pytest.approx(-give, abs=1.0)  # stopped at the table
    assert stop_p[2] > 20.0
    assert w.arm_state(m.arrival - 0.01).fault == ""  # not before it happens
    assert w.arm_state(m.arrival).fault.startswith("protective_stop")
    assert w.move(p, w.arm.home_rotation, 100.0, m.arrival + 1).refused


def test_halt_freezes_the_arm_and_cancels_a_pending_collision() -> None:
    w = world()
    w.clear_scene()
    m = w.move(np.array([500.0, 300.0, 20.0]), w.arm.home_rotation, 100.0, 0.0)
    assert m.fault
    w.halt(0.5)
    p_a, _ = w.arm.pose_at(0.5)
    p_b, _ = w.arm.pose_at(5.0)
    assert np.allclose(p_a, p_b) and w.arm_state(5.0).fault == ""


def test_injected_protective_stop_on_next_move() -> None:
    w = world()
    w.faults.stop_next_move = True
    m = w.move(w.arm.home_position + np.array([10.0, 0.0, 0.0]), w.arm.home_rotation, 100.0, 0.0)
    assert m.refused and "injected" in m.fault and not w.faults.stop_next_move
