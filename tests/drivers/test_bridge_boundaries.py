"""The bridge at its edges: pressure held exactly at the threshold and the ceiling (integer
sensor counts make "exactly" ordinary), a stop racing a motion command already decided, a
stop before any sample, the hand commands, and every config field's bad value.

Written against the mutants that survived the older tests (issue 15, bench/mutation.py)."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.clock import FakeClock
from cellctl.core.errors import CommandRefused, ConfigError, DeviceError
from cellctl.core.limits import TACTILE_SATURATION
from drivers.messages import CloseCommand, HandCommand, TactileSample
from drivers.reflex.bridge import STOP, Bridge, BridgeConfig, CloseRun
from tests.drivers.node_fakes import ScriptedHand
from tests.drivers.test_bridge import QUIET, cmd, run_close


def held(finger: int, value: float, start: int, n: int = 60, sensors: int = 9
         ) -> list[np.ndarray]:
    """Finger ``finger``'s first ``sensors`` sensors read exactly ``value`` from ``start`` on
    (integer counts, as the TakkTile sensors report them); everything else reads 0."""
    out = []
    for i in range(n):
        p = np.zeros((3, 9), np.float32)
        if i >= start:
            p[finger, :sensors] = value
        out.append(p)
    return out


# (held value, threshold, expected reason): the significant pressure of nine equal sensors is
# that value; a threshold equal to it is reached ("reaches its threshold", paper §V-C)
@pytest.mark.parametrize(("value", "thr", "reason"), [
    (20.0, 20.0, "threshold"),  # exactly at: stops in the sample it arrives
    (19.0, 20.0, "timeout"),    # one count under: never
    (33.0, 33.0, "threshold"),
])
async def test_pressure_held_exactly_at_the_threshold_stops_in_that_sample(
        value: float, thr: float, reason: str) -> None:
    pressures = held(1, value, start=8)
    hand = ScriptedHand(pressures)
    result, _, _ = await run_close(hand, cmd((90.0, thr, 90.0), 100.0, timeout=1.0))
    assert result.reason == reason
    if reason == "threshold":
        assert (result.finger, result.seq) == (1, 8) and hand.stop_after() == 8
        assert result.spt[1] == pytest.approx(thr) and result.overshoot[1] == 0.0
    else:
        assert result.seq == 40  # the 1 s timeout at 40 Hz, not a threshold stop


# the hard ceiling: a sensor at exactly the ceiling from the first sample (no rise seen yet, so
# only the hard check can stop it) stops at once; one count under does not
@pytest.mark.parametrize(("value", "reason", "seq"), [(80.0, "ceiling", 0), (79.0, "timeout", 40)])
async def test_a_sensor_held_exactly_at_the_ceiling_stops(value: float, reason: str,
                                                          seq: int) -> None:
    pressures = held(2, value, start=0, sensors=1)
    hand = ScriptedHand(pressures)
    result, _, _ = await run_close(hand, cmd((100.0, 100.0, 100.0), 80.0, timeout=1.0))
    assert (result.reason, result.seq) == (reason, seq)
    if reason == "ceiling":
        assert result.finger == 2
        # stopped before any motion command
        assert next(e[0] for e in hand.events if e[0] != "read") == "stop"


async def test_the_finger_furthest_past_its_threshold_is_reported() -> None:
    # two fingers cross in one sample; finger 2 is further past its own threshold (ratio 1.5
    # against 1.25): it is the one reported
    p = [np.zeros((3, 9), np.float32) for _ in range(20)]
    for s in p[5:]:
        s[0, :] = 25.0
        s[2, :] = 30.0
    result, _, _ = await run_close(ScriptedHand(p), cmd((20.0, 90.0, 20.0), 100.0))
    assert (result.reason, result.finger, result.seq) == ("threshold", 2, 5)


class SlowStopHand(ScriptedHand):
    """A hand whose stop takes until the test releases it (a ReFlex stop over ROS: 40–130 ms),
    and whose commands are stamped with the moment the test marks as "stop requested"."""

    def __init__(self, pressures: list[np.ndarray]) -> None:
        super().__init__(pressures)
        self.release = asyncio.Event()
        self.stopping = asyncio.Event()

    async def stop(self) -> None:
        self.events.append(("stop",))
        self.stopping.set()
        await self.release.wait()


async def test_a_stop_overtakes_a_motion_command_decided_before_it() -> None:
    """An operator stop while the hand is busy with an earlier stop, a close started meanwhile:
    the bridge's first sample decides to start the fingers and queues that command behind the
    lock; the operator stops again. No motion may reach the hand after that stop request."""
    clock = FakeClock()
    hand = SlowStopHand(QUIET)
    bridge = Bridge(hand, clock, BridgeConfig(stall_timeout=5.0))
    first_stop = asyncio.create_task(bridge.stop())  # no close yet: the hand is just stopped
    await hand.stopping.wait()
    close = asyncio.create_task(bridge.close_until(cmd((20.0, 20.0, 20.0), timeout=5.0)))
    await asyncio.sleep(0)
    loop = asyncio.create_task(bridge.run())
    while not [e for e in hand.events if e[0] == "read"]:
        await asyncio.sleep(0)
    for _ in range(5):  # the loop decides SET_VELOCITY on sample 0 and waits for the lock
        await asyncio.sleep(0)
    assert bridge.closing
    hand.events.append(("stop requested",))
    second_stop = asyncio.create_task(bridge.stop())
    await asyncio.sleep(0)
    hand.release.set()  # the first stop lands; the queued motion and the second stop follow
    assert await aio.wait_for(second_stop, 2)
    await first_stop
    hand.extend(QUIET)
    result = await aio.wait_for(close, 2)
    loop.cancel()
    assert result.reason == "stopped"
    after = [e[0] for e in hand.events[hand.events.index(("stop requested",)):]]
    assert "stop" in after
    assert not {"velocity", "position"} & set(after), after


async def test_a_stop_before_any_sample_fails_the_close_and_stops_the_hand() -> None:
    clock = FakeClock()
    hand = ScriptedHand([])
    bridge = Bridge(hand, clock)
    close = asyncio.create_task(bridge.close_until(cmd()))
    await asyncio.sleep(0)
    assert bridge.closing
    assert await bridge.stop() is True
    with pytest.raises(DeviceError, match="before any tactile sample") as err:
        await aio.wait_for(close, 2)
    ctx = err.value.context
    assert ctx.get("device") == "hand" and ctx.get("reason") == "stopped"
    assert hand.events == [("stop",)] and not bridge.closing
    # a second stop has no close to end, and still stops the hand
    assert await bridge.stop() is False
    assert hand.events == [("stop",), ("stop",)]


async def test_stop_ends_a_close_with_the_last_sample_it_saw() -> None:
    holder: list[Bridge] = []
    p = held(0, 3.0, start=0)

    async def stop_now() -> None:
        assert await holder[0].stop()

    hand = ScriptedHand(p, hooks={6: stop_now})
    result, bridge, published = await run_close(hand, cmd(), hooks_bridge=holder)
    assert (result.reason, result.finger, result.seq) == ("stopped", -1, 5)
    np.testing.assert_array_equal(result.pressure, p[5])
    assert result.samples == 6
    assert not bridge.closing
    assert [m for m in published if m is result] == [result]


async def _bridge_with_a_sample(flex: float = 0.4, preshape: float = 0.3
                                ) -> tuple[Bridge, ScriptedHand, asyncio.Task[None]]:
    hand = ScriptedHand(QUIET[:1], flex=[np.full(3, flex, np.float32)])
    hand.preshape = preshape
    bridge = Bridge(hand, FakeClock())
    loop = asyncio.create_task(bridge.run())
    while bridge.latest is None:
        await asyncio.sleep(0)
    return bridge, hand, loop


async def test_open_stops_then_opens_keeping_the_preshape() -> None:
    bridge, hand, loop = await _bridge_with_a_sample(preshape=0.3)
    ack = await bridge.command(HandCommand("open"))
    loop.cancel()
    assert ack.what == "open"
    assert [e for e in hand.events if e[0] != "read"] == [
        ("stop",), ("position", (0.0, 0.0, 0.0), pytest.approx(0.3))]


@pytest.mark.parametrize(("flex", "expected"), [(None, 0.4), (0.7, 0.7)])
async def test_preshape_keeps_or_sets_the_finger_flex(flex: float | None,
                                                      expected: float) -> None:
    bridge, hand, loop = await _bridge_with_a_sample(flex=0.4)
    ack = await bridge.command(HandCommand("preshape", preshape=0.9, flex=flex))
    loop.cancel()
    assert ack.what == "preshape"
    (pos,) = [e for e in hand.events if e[0] == "position"]
    assert pos[1] == pytest.approx((expected,) * 3) and pos[2] == pytest.approx(0.9)
    assert ("stop",) not in hand.events


async def test_preshape_without_any_sample_starts_from_open_fingers() -> None:
    hand = ScriptedHand([])
    bridge = Bridge(hand, FakeClock())
    await bridge.command(HandCommand("preshape", preshape=0.5))
    assert hand.events == [("position", (0.0, 0.0, 0.0), 0.5)]
    await bridge.command(HandCommand("open"))
    assert hand.events[-2:] == [("stop",), ("position", (0.0, 0.0, 0.0), 0.0)]


async def test_stop_verb_stops_and_acks() -> None:
    hand = ScriptedHand([])
    clock = FakeClock()
    await clock.advance(2.5)
    ack = await Bridge(hand, clock).command(HandCommand("stop"))
    assert (ack.what, ack.stamp) == ("stop", 2.5) and hand.events == [("stop",)]


class StopFails(ScriptedHand):
    async def stop(self) -> None:
        self.events.append(("stop",))
        raise DeviceError("hand stop failed", device="hand")


async def test_a_failing_stop_during_a_stall_still_fails_the_close() -> None:
    clock = FakeClock()
    hand = StopFails(QUIET[:4])
    bridge = Bridge(hand, clock, BridgeConfig(stall_timeout=0.2))
    close = asyncio.create_task(bridge.close_until(cmd()))
    await asyncio.sleep(0)
    loop = asyncio.create_task(bridge.run())
    for _ in range(20):
        await asyncio.sleep(0)
    await clock.advance(0.3)
    with pytest.raises(DeviceError, match="no tactile sample"):
        await aio.wait_for(close, 2)
    assert ("stop",) in hand.events and not bridge.closing
    assert not loop.done()  # the failed stop was logged, the loop goes on
    loop.cancel()


async def test_an_operator_stop_that_fails_reaches_the_operator() -> None:
    hand = StopFails([])
    with pytest.raises(DeviceError, match="hand stop failed"):
        await Bridge(hand, FakeClock()).stop()


# ------------------------------------------------------------ config: every field, every way

NON_NEGATIVE = ("contact_level", "precurl_tolerance", "precurl_timeout", "read_fail_limit",
                "command_lag", "noise_margin")
POSITIVE = ("stall_timeout", "max_sample_age", "max_ceiling", "deceleration", "max_travel")
MARGINS = ("rise_margin", "free_margin")


def _bad_cases() -> list[Any]:
    cases = []
    for name in (*NON_NEGATIVE, *POSITIVE, *MARGINS, "saturation"):
        for bad in (-1.0, math.nan, math.inf, True, "1"):
            cases.append(pytest.param(name, bad, id=f"{name}-{bad!r}"))
    for name in POSITIVE:
        cases.append(pytest.param(name, 0.0, id=f"{name}-zero"))
    for name in MARGINS:
        cases.append(pytest.param(name, 0.99, id=f"{name}-below-1"))
    for name, lo, hi in (("settle_samples", 0, 100), ("rise_window", 1, 40)):
        for bad in (lo - 1, hi + 1, 2.0, True, "3"):
            cases.append(pytest.param(name, bad, id=f"{name}-{bad!r}"))
    cases.append(pytest.param("max_ceiling", TACTILE_SATURATION + 1, id="ceiling-over-sat"))
    # a margin as large as the ceiling would stop every close at its first rise
    cases.append(pytest.param("noise_margin", 100.0, id="noise-margin-at-ceiling"))
    return cases


@pytest.mark.parametrize(("name", "value"), _bad_cases())
def test_every_bad_bridge_setting_is_refused_naming_its_field(name: str, value: Any) -> None:
    with pytest.raises(ConfigError) as err:
        BridgeConfig(**{name: value})
    assert err.value.context.get("field") == f"hand.node.{name}"
    assert f"hand.node.{name}" in err.value.message


@pytest.mark.parametrize(("name", "value"), [
    ("command_lag", None), ("deceleration", None), ("command_lag", 0.0), ("contact_level", 0),
    ("rise_margin", 1.0), ("free_margin", 1.0), ("max_ceiling", TACTILE_SATURATION),
    ("settle_samples", 0), ("settle_samples", 100), ("rise_window", 1), ("rise_window", 40),
    ("max_travel", 1e-3), ("precurl_timeout", 0.0), ("noise_margin", 0.0),
    ("noise_margin", 99.0),
])
def test_bridge_settings_at_their_limits_are_accepted(name: str, value: Any) -> None:
    assert getattr(BridgeConfig(**{name: value}), name) == value


def test_a_refused_ceiling_names_both_limits() -> None:
    bridge = Bridge(ScriptedHand([]), FakeClock(), BridgeConfig(max_ceiling=90.0))

    async def go() -> None:
        await bridge.close_until(cmd(ceiling=95.0))

    with pytest.raises(CommandRefused) as err:
        asyncio.run(go())
    assert err.value.context.get("ceiling") == 95.0
    assert err.value.context.get("max_ceiling") == 90.0
    assert (err.value.context.get("state"), err.value.context.get("verb")) == ("idle", "close")
    assert "hand.node.max_ceiling" in err.value.message
    assert not bridge.closing


async def test_a_second_close_is_refused_naming_the_state() -> None:
    bridge = Bridge(ScriptedHand(QUIET[:2]), FakeClock())
    loop = asyncio.create_task(bridge.run())
    first = asyncio.create_task(bridge.close_until(cmd()))
    await asyncio.sleep(0)
    with pytest.raises(CommandRefused) as err:
        await bridge.close_until(cmd())
    assert (err.value.context.get("state"), err.value.context.get("verb")) == ("closing", "close")
    assert "stop it first" in err.value.message
    first.cancel()
    loop.cancel()


async def test_the_result_reports_the_stop_sample_and_the_settle_window_exactly() -> None:
    # finger 0 crosses its threshold (20) at sample 5 by 5 counts, then goes on rising while the
    # fingers come to rest: the settle window is settle_samples (3) samples after the stop for
    # a hand that obeys at once; a rise after it is not the close's
    levels = {5: 25.0, 6: 26.0, 7: 27.5, 8: 28.0, 9: 40.0, 10: 41.0}
    p = [np.zeros((3, 9), np.float32) for _ in range(30)]
    flex = [np.full(3, 0.01 * i, np.float32) for i in range(30)]
    for i, v in levels.items():
        p[i][0, :] = v
    for i in range(11, 30):
        p[i][0, :] = 41.0
    hand = ScriptedHand(p, flex=flex)
    result, _, _ = await run_close(hand, cmd((20.0, 90.0, 90.0), 100.0),
                                   BridgeConfig(settle_samples=3))
    assert (result.reason, result.finger, result.seq, result.samples) == ("threshold", 0, 5, 6)
    np.testing.assert_allclose(result.overshoot, [5.0, 0.0, 0.0])
    np.testing.assert_allclose(result.spt, [25.0, 0.0, 0.0])
    np.testing.assert_allclose(result.peak_after_stop, [28.0, 0.0, 0.0])
    np.testing.assert_allclose(result.flex, flex[5])
    assert result.flex.dtype == np.float32 and result.pressure.dtype == np.float32
    assert result.spt.dtype == np.float64 and result.peak_after_stop.dtype == np.float64
    assert result.stamp == pytest.approx(5 * hand.period)


@pytest.mark.parametrize(("settle", "lag", "peak"), [(0, 0.0, 25.0), (1, 0.0, 26.0),
                                                     (1, 0.05, 28.0)])
async def test_the_settle_window_covers_the_hands_own_stop_latency(
        settle: int, lag: float, peak: float) -> None:
    # a hand that obeys 50 ms (2 samples) late keeps moving that long after the stop: the
    # bridge watches those samples too
    p = [np.zeros((3, 9), np.float32) for _ in range(30)]
    for i, v in {5: 25.0, 6: 26.0, 7: 27.0, 8: 28.0}.items():
        p[i][0, :] = v
    for i in range(9, 30):
        p[i][0, :] = 60.0
    hand = ScriptedHand(p)
    hand.command_lag = lag  # type: ignore[misc]
    result, _, _ = await run_close(hand, cmd((20.0, 90.0, 90.0), 100.0),
                                   BridgeConfig(settle_samples=settle))
    assert result.seq == 5 and result.peak_after_stop[0] == pytest.approx(peak)


async def test_a_stop_while_the_fingers_settle_ends_nothing_new() -> None:
    # the close stopped on its threshold at sample 5 and is settling: an operator stop now
    # stops the hand again but reports that no close was ended, and the result stands
    holder: list[Bridge] = []
    answers: list[bool] = []

    async def stop_now() -> None:
        answers.append(await holder[0].stop())

    p = held(0, 25.0, start=5)
    hand = ScriptedHand(p, hooks={7: stop_now})
    result, _, _ = await run_close(hand, cmd((20.0, 90.0, 90.0), 100.0), hooks_bridge=holder)
    assert answers == [False]
    assert (result.reason, result.seq) == ("threshold", 5)
    assert [e[0] for e in hand.events].count("stop") == 2


async def test_a_stop_before_the_close_saw_its_first_sample_reports_the_last_one() -> None:
    # the bridge has samples from before the close; the stop lands before the close handled any
    clock = FakeClock()
    hand = ScriptedHand(QUIET[:3])
    bridge = Bridge(hand, clock)
    loop = asyncio.create_task(bridge.run())
    while bridge.latest is None or bridge.latest.seq < 2:
        await asyncio.sleep(0)
    close = asyncio.create_task(bridge.close_until(cmd()))
    await asyncio.sleep(0)
    assert await bridge.stop() is True
    hand.extend(QUIET[:5])
    result = await aio.wait_for(close, 2)
    loop.cancel()
    assert (result.reason, result.finger, result.seq, result.samples) == ("stopped", -1, 2, 0)


async def test_a_stop_during_the_precurl_counts_the_samples_seen() -> None:
    holder: list[Bridge] = []

    async def stop_now() -> None:
        assert await holder[0].stop()

    flex = [np.zeros(3, np.float32) for _ in range(60)]  # never reaches flex_start
    hand = ScriptedHand(QUIET, flex=flex, hooks={4: stop_now})
    result, _, _ = await run_close(hand, cmd(flex_start=0.8), hooks_bridge=holder)
    assert (result.reason, result.seq, result.samples) == ("stopped", 3, 4)
    assert [e[0] for e in hand.events if e[0] != "read"][:2] == ["position", "stop"]


async def test_a_preshape_while_closing_is_refused_naming_the_state() -> None:
    clock = FakeClock()
    hand = ScriptedHand(QUIET[:2])
    bridge = Bridge(hand, clock)
    loop = asyncio.create_task(bridge.run())
    close = asyncio.create_task(bridge.close_until(cmd()))
    await asyncio.sleep(0)
    with pytest.raises(CommandRefused) as err:
        await bridge.command(HandCommand("preshape", preshape=0.5))
    assert (err.value.context.get("state"), err.value.context.get("verb")) == (
        "closing", "preshape")
    assert "stop or open it first" in err.value.message
    assert not [e for e in hand.events if e[0] == "position"]
    close.cancel()
    loop.cancel()


async def test_the_timeout_counts_from_the_close_start_through_a_stuck_precurl() -> None:
    # the fingers never reach flex_start: the close's own timeout (0.5 s) still counts from its
    # first sample, before the precurl's 1.5 s give-up
    flex = [np.zeros(3, np.float32) for _ in range(60)]
    hand = ScriptedHand(QUIET, flex=flex)
    result, _, _ = await run_close(hand, cmd(flex_start=0.8, timeout=0.5))
    assert (result.reason, result.seq) == ("timeout", 20)
    assert [e[0] for e in hand.events if e[0] != "read"] == ["position", "stop"]


class VelocityFails(ScriptedHand):
    async def set_velocity(self, flex_velocity: tuple[float, float, float]) -> None:
        raise DeviceError("set_speed timed out", device="hand")


async def test_a_failed_close_publishes_no_result() -> None:
    hand = VelocityFails(QUIET)
    results: list[Any] = []
    bridge = Bridge(hand, FakeClock(), on_result=results.append)
    close = asyncio.create_task(bridge.close_until(cmd()))
    await asyncio.sleep(0)
    loop = asyncio.create_task(bridge.run())
    with pytest.raises(DeviceError, match="hand command failed during a close") as err:
        await aio.wait_for(close, 2)
    loop.cancel()
    assert err.value.context.get("device") == "hand"
    assert results == [] and not bridge.closing
    assert ("stop",) in hand.events  # the failed command was followed by a stop


def test_the_result_has_the_dtypes_close_result_declares_whatever_the_hand_sends() -> None:
    """A backend may hand the bridge float64 pressures and flex (TactileSample.validate checks
    their shape and finiteness, not their dtype): the close's result still carries float32
    ones, as CloseResult declares (the wire sends each array in its own dtype), copied from
    the stopping sample."""
    p = np.zeros((3, 9))  # float64
    p[1, 4] = 100.0  # at the ceiling: the first sample stops the close
    flex = np.array([0.125, 0.25, 0.375])
    s = TactileSample(stamp=0.0, seq=0, pressure=p, contact=np.zeros((3, 9), bool), flex=flex)
    s.validate()
    r = CloseRun(CloseCommand(thresholds=np.full(3, 60.0), ceiling=100.0),
                 BridgeConfig(settle_samples=0), None, 0.025, 0.0, math.inf)
    assert r.step(s) == STOP and r.result is not None  # no settling: the result at once
    res = r.result
    assert (res.reason, res.finger) == ("ceiling", 1)
    assert res.pressure.dtype == np.float32 and res.flex.dtype == np.float32
    assert res.pressure[1, 4] == 100.0 and res.flex.tolist() == [0.125, 0.25, 0.375]
    p[1, 4], flex[0] = 0.0, 0.0  # the hand's buffers reused: the result keeps its own
    assert res.pressure[1, 4] == 100.0 and res.flex[0] == 0.125


def test_the_ceiling_holds_at_the_lowest_one_a_close_may_ask_for() -> None:
    """CloseCommand accepts a ceiling from 1 count: a sensor reading exactly 1 is at it, and
    the close stops for the ceiling (not for the threshold below it, checked after)."""
    cmd = CloseCommand(thresholds=np.full(3, 0.5), ceiling=1.0)
    cmd.validate()
    p = np.zeros((3, 9), np.float32)
    p[2, 0] = 1.0
    s = TactileSample(stamp=0.0, seq=0, pressure=p, contact=np.zeros((3, 9), bool),
                      flex=np.zeros(3, np.float32))
    r = CloseRun(cmd, BridgeConfig(), None, 0.025, 0.0, math.inf)
    assert r.step(s) == STOP and (r.reason, r.finger) == ("ceiling", 2)
