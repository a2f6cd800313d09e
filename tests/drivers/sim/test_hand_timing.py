"""The sim hand obeys late and comes to rest gradually, like the real ReFlex (command lag +
deceleration from config), and the sim's clock never runs ahead of the hand bridge."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.clock import FakeClock
from cellctl.core.errors import ConfigError
from drivers.base import REGISTRY
from drivers.sim.backends import SimHand, make_sim_context
from drivers.sim.clock import LeashedClock
from drivers.sim.world import World


def open_world() -> World:
    """A world with a head far from the open hand (the fingers move freely)."""
    w = World.from_options({"seed": 3}, FakeClock())
    w.new_scene(0)
    return w


def flex(w: World, t: float) -> np.ndarray:
    return w.hand_sample(t, round(t / w.period)).flex.astype(float)


def test_a_lagged_command_lands_late_and_in_the_order_sent() -> None:
    w = open_world()
    w.hand_velocity(np.full(3, 0.5), 1.0, lag=0.1)
    # a stop sent 20 ms later with a shorter lag still lands after the velocity command
    w.hand_stop(1.02, lag=0.01)
    assert np.allclose(flex(w, 1.05), 0.0)  # not yet obeyed
    f_stop = flex(w, 1.2)
    # moved from 1.1 (landing) to the stop, which landed right after it: nothing
    assert np.allclose(f_stop, 0.0, atol=1e-9)
    w.hand_velocity(np.full(3, 0.5), 2.0, lag=0.1)
    w.hand_stop(2.05, lag=0.1)  # lands at 2.15: 50 ms of motion at 0.5 rad/s
    assert np.allclose(flex(w, 3.0) - f_stop, 0.025, atol=1e-6)


def test_lag_zero_with_nothing_pending_acts_at_once_as_before() -> None:
    w = open_world()
    w.hand_velocity(np.full(3, 0.4), 1.0)
    assert np.allclose(flex(w, 1.5), 0.2)
    w.hand_stop(1.5)
    assert np.allclose(flex(w, 2.0), 0.2)


@pytest.mark.parametrize(("decel", "v"), [(10.0, 0.3), (10.0, 1.0), (3.0, 0.3), (math.inf, 0.5)])
def test_a_stopped_finger_decelerates_v2_over_2a_further(decel: float, v: float) -> None:
    w = open_world()
    w.joints.deceleration = decel
    w.hand_velocity(np.full(3, v), 1.0)
    w.hand_stop(1.5)
    extra = 0.0 if math.isinf(decel) else v * v / (2 * decel)
    np.testing.assert_allclose(flex(w, 3.0), v * 0.5 + extra, atol=1e-9)
    # halfway through the slow-down it has gone the integral of the ramp
    if not math.isinf(decel):
        h = 0.5 * v / decel
        np.testing.assert_allclose(flex(w, 1.5 + h), v * 0.5 + v * h - 0.5 * decel * h * h,
                                   atol=1e-9)


async def test_the_sim_hand_draws_its_lag_from_the_configured_range() -> None:
    clock = FakeClock()
    c = make_sim_context(3, clock=clock)
    hand = REGISTRY.create("hand", "sim", {"command_lag_min": 0.04, "command_lag_max": 0.13,
                                           "deceleration": 10.0}, c)
    assert isinstance(hand, SimHand)
    assert (hand.command_lag, hand.deceleration) == (0.13, 10.0)
    lags = [hand._lag_now() for _ in range(500)]
    assert 0.04 <= min(lags) < 0.05 and 0.12 < max(lags) <= 0.13
    # through the backend: a stop sent at t lands between t + 40 ms and t + 130 ms
    w = c.world
    w.hand_velocity(np.full(3, 0.5), 0.0)  # at once, straight on the world
    await clock.advance(0.5)
    await hand.stop()
    f = flex(w, 2.0)
    moved = (f - 0.0) / 0.5  # s the fingers moved at 0.5 rad/s (+ the slow-down)
    extra = 0.5 / (2 * 10.0)
    assert np.all(moved > 0.5 + 0.04 + extra - 1e-6) and np.all(moved < 0.5 + 0.13 + extra)


@pytest.mark.parametrize(("options", "field"), [
    ({"command_lag_min": 0.2, "command_lag_max": 0.1}, "hand.command_lag_max"),
    ({"command_lag_max": 2.0}, "hand.command_lag_max"),
    ({"deceleration": -1.0}, "hand.deceleration"),
])
def test_bad_timing_options_name_the_field(options: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        REGISTRY.create("hand", "sim", options, make_sim_context(3, clock=FakeClock()))
    assert err.value.context["field"] == field


# ------------------------------------------------------------------ the leash


def test_the_leashed_clock_waits_at_the_hold_and_counts_the_slip() -> None:
    clock = LeashedClock(rate=100.0)
    clock.hold(0.05)
    time.sleep(0.01)  # 1 s of sim time at rate 100, held at 0.05
    assert clock.now() == pytest.approx(0.05)
    assert clock.slipped > 0.9
    clock.hold(0.2)
    time.sleep(0.01)
    assert clock.now() == pytest.approx(0.2)
    clock.let_go()
    t = clock.now()
    time.sleep(0.01)
    assert clock.now() > t + 0.5  # runs again at the rate from where it waited


def test_a_silent_bridge_lets_the_clock_go_after_the_release_time() -> None:
    clock = LeashedClock(rate=10.0, release=0.02)
    clock.hold(0.01)
    for _ in range(10):  # the process runs on (looks at the clock), the bridge holds no more
        time.sleep(0.005)
        clock.now()
    # 50 ms of running, 30 of them past the release: ~0.3 s of sim time after the hold
    assert 0.15 < clock.now() - 0.01 < 0.6


def test_a_frozen_process_is_not_a_silent_bridge() -> None:
    # the whole process stalls (the host): nothing ran, the bridge did not fall silent
    clock = LeashedClock(rate=10.0, release=0.1)
    clock.hold(0.01)
    time.sleep(0.2)
    assert clock.now() == pytest.approx(0.01)


async def test_sleep_on_a_held_clock_waits_for_the_next_hold() -> None:
    clock = LeashedClock(rate=50.0)
    clock.hold(0.1)
    sleeper = asyncio.ensure_future(clock.sleep(0.5))
    await asyncio.sleep(0.03)  # 1.5 s sim at rate 50, but the clock is held at 0.1
    assert not sleeper.done()
    clock.hold(10.0)
    await aio.wait_for(sleeper, 1.0)
    assert clock.now() >= 0.5


@pytest.mark.parametrize("release", ["let_go", "hold"])
async def test_a_sleeper_on_a_held_clock_is_cancelled_as_the_hold_moves(release: str) -> None:
    """The shutdown race two CI runs hung on: the hand's close lets the clock go and the arm
    node's teardown cancels its state loop (asleep on the held clock) in the same loop step.
    With asyncio.wait_for in the clock the cancel was swallowed and the loop slept on for ever."""
    clock = LeashedClock(rate=5.0)
    clock.hold(clock.now() + 0.01)

    async def state_loop() -> None:
        while True:
            await clock.sleep(0.02)

    task = asyncio.create_task(state_loop())
    await asyncio.sleep(0.1)  # held: waiting for the next hold
    if release == "let_go":
        clock.let_go()
    else:
        clock.hold(clock.now() + 10.0)
    task.cancel()
    done, _ = await asyncio.wait({task}, timeout=2.0)
    assert done and task.cancelled(), "the sleeper swallowed its cancellation"


class FirstLookPreempted(LeashedClock):
    """The host preempts the first reader between its look at the clock and its first hold
    (3 ms wall, 150 ms of sim time at rate 50: the one window where nothing holds the clock)."""

    preempted = False

    def hold(self, limit: float) -> None:
        if not self.preempted and limit > 0:  # a reader's hold (the test's own start is at 0)
            self.preempted = True
            time.sleep(0.003)
        super().hold(limit)


@pytest.mark.parametrize("clock_type", [LeashedClock, FirstLookPreempted])
async def test_the_sim_hand_holds_the_world_to_the_bridge_pace(clock_type: type) -> None:
    """A bridge stuck for 50 ms of wall time (2.5 s of sim time at rate 50) comes back to the
    next sample at most SLACK periods late: the world waited instead of closing the fingers.
    The clock starts held at 0: building the context takes ~0.2 s of wall time (10 s of sim
    time at rate 50) with nothing holding the clock, and a host that preempted the first
    reader for > 1.75 ms between its look and its hold (seen once under load; forced by
    FirstLookPreempted) carried the clock past the first sample's hold + 2 periods. Start-up
    is not what this test is about; the hold after each read is."""
    clock = clock_type(rate=50.0)
    clock.hold(0.0)
    c = make_sim_context(3, clock=clock)
    hand = REGISTRY.create("hand", "sim", {}, c)
    first = await hand.read()
    await hand.set_velocity((0.5, 0.5, 0.5))
    s = await hand.read()
    slipped = clock.slipped
    time.sleep(0.05)  # the loop is blocked: no read, no decision
    slack = SimHand.SLACK * hand.period
    assert clock.now() - s.stamp <= hand.period + slack + 1e-9
    nxt = await hand.read()
    assert nxt.seq == s.seq + 1 and clock.now() - nxt.stamp <= slack + 1e-9
    assert nxt.stamp - first.stamp == pytest.approx(2 * hand.period)
    # the blocked 50 ms, not the held start-up: 2.5 s of sim time less at most slack + period
    assert clock.slipped - slipped > 2.0


async def test_a_cancelled_reader_lets_the_clock_go() -> None:
    # nothing else may wait on a bridge that is gone (a long period: the read must wait)
    clock = LeashedClock(rate=20.0)
    hand = REGISTRY.create("hand", "sim", {"period": 0.5}, make_sim_context(3, clock=clock))
    await hand.read()
    task = asyncio.ensure_future(hand.read())
    await asyncio.sleep(0.001)
    assert not task.done()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    t = clock.now()
    await asyncio.sleep(0.05)  # 1 s of sim time, past the hold at the next tick + slack
    assert clock.now() > t + 0.8


async def test_a_reader_preempted_before_it_sleeps_still_gets_its_sample() -> None:
    """The host preempts the reader between its look at the clock and its sleep: a relative
    sleep from that look would aim past the reader's own hold and wait for a hold only it
    makes (seen: the leash let go after 2 s, stale samples followed). It sleeps until its
    tick instead."""
    class Preempted(LeashedClock):
        looks = 0  # time passes unseen right after the second look from now on (the hold's)

        def now(self) -> float:
            t = super().now()
            if self.looks:
                self.looks -= 1
                if not self.looks:
                    time.sleep(0.06 / self.rate)  # 60 ms of sim time: past the slack
            return t

    clock = Preempted(rate=10.0, release=60.0)
    hand = REGISTRY.create("hand", "sim", {}, make_sim_context(3, clock=clock))
    first = await hand.read()
    for _ in range(5):
        for _ in range(3):  # plain reads that wait for their tick: the reader is now early
            await hand.read()
        clock.looks = 2
        s = await aio.wait_for(hand.read(), 1.0)
    assert s.seq == first.seq + 20
