"""The bridge loop when the hand misbehaves: a read that fails during a close, failures that go
on until the bridge gives up (exactly at its limit, counted afresh after a recovery), a sensor
at the floor of what it vouches for, the stall watchdog on a hand slower than its timeout, and
the publishing hook. Each case is one a mutant of drivers/reflex/bridge.py showed untested."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from cellctl.core.clock import FakeClock
from cellctl.core.errors import DeviceError
from drivers.messages import CloseCommand, TactileSample
from drivers.reflex.bridge import Bridge, BridgeConfig
from tests.drivers.node_fakes import ScriptedHand

QUIET = [np.zeros((3, 9), np.float32) for _ in range(64)]


def cmd() -> CloseCommand:
    return CloseCommand(thresholds=np.full(3, 20.0), ceiling=80.0, timeout=5.0)


class FlakyHand(ScriptedHand):
    """Quiet samples; the reads numbered in ``fail`` (1-based) raise, as an unplugged hand."""

    period = 1 / 32  # binary-exact times on the fake clock

    def __init__(self, fail: set[int] | range) -> None:
        super().__init__(QUIET)
        self.fail, self.calls = set(fail), 0

    async def read(self) -> TactileSample:
        self.calls += 1
        if self.calls in self.fail:
            await asyncio.sleep(0)
            raise DeviceError("hand_state timed out", device="hand")
        return await super().read()


async def spin(n: int = 20) -> None:
    for _ in range(n):
        await asyncio.sleep(0)


async def test_a_failed_read_during_a_close_stops_the_hand_and_fails_the_close() -> None:
    clock = FakeClock()
    hand = FlakyHand(fail={4})
    bridge = Bridge(hand, clock, BridgeConfig(read_fail_limit=10.0))
    close = asyncio.create_task(bridge.close_until(cmd()))
    await asyncio.sleep(0)
    loop = asyncio.create_task(bridge.run())  # reads 1-3 step the close, read 4 fails
    for _ in range(10):
        await spin()
        if close.done():
            break
        await clock.advance(1 / 32)
    assert close.done()
    with pytest.raises(DeviceError) as err:
        await close
    assert err.value.message == ("hand stopped sending samples during a close: hand_state "
                                 "timed out")
    assert err.value.context["device"] == "hand"
    assert ("stop",) in hand.events and not bridge.closing
    # the hand is back: the bridge takes the next close
    again = asyncio.create_task(bridge.close_until(cmd()))
    await spin()
    assert bridge.closing and not again.done()
    again.cancel()
    loop.cancel()


@pytest.mark.parametrize(("fail", "gives_up_at_call", "failed_reads"), [
    # reads 4.. fail, one period apart: the 5th failure is 4/32 = 1/8 s after the first, the
    # limit exactly
    (range(4, 100), 8, 5),
    # three failures, two good reads, then failures for good: the count and the time start
    # again with the second streak
    ({4, 5, 6, *range(9, 100)}, 13, 5),
    (range(1, 100), 5, 5),  # a hand that never delivers a sample, from the first read on
])
async def test_read_failures_give_up_exactly_at_the_limit_counted_per_streak(
        fail: Any, gives_up_at_call: int, failed_reads: int) -> None:
    clock = FakeClock()
    hand = FlakyHand(fail)
    bridge = Bridge(hand, clock, BridgeConfig(read_fail_limit=1 / 8))
    loop = asyncio.create_task(bridge.run())
    for _ in range(64):
        await spin(5)
        if loop.done():
            break
        await clock.advance(1 / 32)
    assert loop.done() and hand.calls == gives_up_at_call
    with pytest.raises(DeviceError) as err:
        await loop
    assert err.value.message.startswith(
        f"the hand has not delivered a sample for 0.1 s ({failed_reads} failed reads, last: "
        "hand_state timed out); the bridge gives up")
    assert err.value.context["device"] == "hand"


@pytest.mark.parametrize(("low", "vouched"), [(-20.0, True), (-20.5, False)])
async def test_a_sensor_at_the_floor_is_still_read(low: float, vouched: bool) -> None:
    """SENSOR_FLOOR (-20 counts) is the lowest reading the bridge vouches for."""
    p = [q.copy() for q in QUIET[:4]]
    p[3][1, 5] = low
    hand = ScriptedHand(p)
    bridge = Bridge(hand, FakeClock(), BridgeConfig(read_fail_limit=10.0))
    loop = asyncio.create_task(bridge.run())
    await spin(40)
    assert hand.i == 4 and bridge.latest is not None
    assert bridge.latest.seq == (3 if vouched else 2)
    loop.cancel()


async def test_every_sample_read_is_published_and_a_failing_publisher_is_survived() -> None:
    got: list[int] = []

    def publish(s: TactileSample) -> None:
        got.append(s.seq)
        if s.seq == 1:
            raise RuntimeError("the bus is down")

    hand = ScriptedHand(QUIET[:5])
    bridge = Bridge(hand, FakeClock(), on_sample=publish)
    loop = asyncio.create_task(bridge.run())
    await spin(40)
    assert got == [0, 1, 2, 3, 4]
    loop.cancel()


class SlowHand(ScriptedHand):
    period = 1.0  # s: a hand far slower than the stall timeout


@pytest.mark.parametrize(("after", "stalled"), [(0.25 - 1 / 64, False), (0.25, True)])
async def test_the_stall_watchdog_of_a_slow_hand_trips_at_its_timeout(after: float,
                                                                      stalled: bool) -> None:
    """With stall_timeout 1/4 s the watchdog polls every 1/8 s (half the timeout, not the
    hand's 1 s period): the close fails at exactly 1/4 s without a sample."""
    clock = FakeClock()
    hand = SlowHand([])  # no sample ever comes
    bridge = Bridge(hand, clock, BridgeConfig(stall_timeout=0.25))
    close = asyncio.create_task(bridge.close_until(cmd()))
    await spin()
    await clock.advance(after)
    await spin()
    assert close.done() == stalled
    if not stalled:
        close.cancel()
        return
    with pytest.raises(DeviceError) as err:
        await close
    assert (err.value.context["device"], err.value.context["reason"]) == ("hand", "stalled")
    assert ("stop",) in hand.events and not bridge.closing
    again = asyncio.create_task(bridge.close_until(cmd()))  # the hand is free again
    await spin()
    assert bridge.closing
    again.cancel()


async def test_a_close_that_sets_only_the_preshape_holds_the_fingers_where_they_are() -> None:
    flex = [np.array([0.25, 0.5, 0.75], np.float32)] * 64
    hand = ScriptedHand(QUIET, flex=flex)
    bridge = Bridge(hand, FakeClock())
    loop = asyncio.create_task(bridge.run())
    await spin(40)  # the bridge has seen where the fingers are
    c = CloseCommand(thresholds=np.full(3, 20.0), ceiling=80.0, timeout=5.0, preshape=0.5)
    close = asyncio.create_task(bridge.close_until(c))
    hand.extend(QUIET[:4])
    await spin(40)
    assert ("position", (0.25, 0.5, 0.75), 0.5) in hand.events
    close.cancel()
    loop.cancel()


class DecelHand(ScriptedHand):
    deceleration = 4.0  # rad/s²: its fingers take time to stop


async def test_a_hand_that_takes_time_to_stop_gets_a_slower_first_touch() -> None:
    """The speed cap counts the hand's own deceleration: the same close on a hand that
    decelerates at 4 rad/s² starts slower than on one that stops dead."""
    speeds = {}
    for cls in (ScriptedHand, DecelHand):
        hand = cls(QUIET[:8])
        bridge = Bridge(hand, FakeClock())
        close = asyncio.create_task(bridge.close_until(
            CloseCommand(thresholds=np.full(3, 20.0), ceiling=80.0, timeout=5.0, speed=2.0)))
        await asyncio.sleep(0)
        loop = asyncio.create_task(bridge.run())
        await spin(40)
        speeds[cls] = next(ev[1][0] for ev in hand.events if ev[0] == "velocity")
        close.cancel()
        loop.cancel()
    assert speeds[DecelHand] < speeds[ScriptedHand]
