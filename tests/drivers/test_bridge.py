"""Close-until-threshold at the edge, sample-exactly, over scripted and physical fake hands."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.clock import FakeClock
from cellctl.core.errors import CommandRefused, ConfigError, DeviceError
from cellctl.core.limits import TACTILE_SATURATION
from drivers.messages import CloseCommand, CloseResult, HandCommand, TactileSample
from drivers.reflex.bridge import Bridge, BridgeConfig, significant_pressure_rows
from drivers.reflex.tactile import significant_pressure
from tests.drivers.node_fakes import PATTERN, LateHand, PhysHand, ScriptedHand

N = 60  # samples per script (1.5 s at 40 Hz)
# a bridge that accepts ceilings up to the sensor's saturation (the default stops at 100)
UP_TO_SATURATION = BridgeConfig(max_ceiling=TACTILE_SATURATION)


def cmd(thr: tuple[float, float, float] = (20.0, 20.0, 20.0), ceiling: float = 80.0,
        **kw: Any) -> CloseCommand:
    return CloseCommand(thresholds=np.array(thr, dtype=np.float64), ceiling=ceiling, **kw)


def ramps(rates: tuple[float, float, float], starts: tuple[int, int, int] = (5, 5, 5),
          n: int = N, offset: float = 0.0, noise: float = 0.0, seed: int = 0
          ) -> list[np.ndarray]:
    """Finger k presses from sample starts[k] on, its peak sensor rising rates[k] per sample."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        p = np.zeros((3, 9), np.float32) + offset
        for k in range(3):
            p[k] += max(0, i - starts[k]) * rates[k] * PATTERN
        if noise:
            p += rng.uniform(-noise, noise, (3, 9)).astype(np.float32)
        out.append(np.minimum(p, 127.0).astype(np.float32))
    return out


def oracle_threshold(pressures: list[np.ndarray], thr: tuple[float, float, float]
                     ) -> tuple[int, int]:
    """First sample where the shared numpy significant_pressure reaches a threshold, and the
    finger furthest past its threshold in it (independent of the bridge's own arithmetic)."""
    t = np.asarray(thr)
    for i, p in enumerate(pressures):
        ratio = significant_pressure(p) / t
        if np.any(ratio >= 1.0):
            return i, int(np.argmax(ratio))
    return -1, -1


async def run_close(hand: Any, command: CloseCommand, cfg: BridgeConfig | None = None,
                    hooks_bridge: list[Bridge] | None = None, clock: FakeClock | None = None
                    ) -> tuple[CloseResult, Bridge, list[Any]]:
    clock = clock or FakeClock()
    published: list[Any] = []
    bridge = Bridge(hand, clock, cfg, on_sample=published.append, on_result=published.append)
    if hooks_bridge is not None:
        hooks_bridge.append(bridge)
    close = asyncio.create_task(bridge.close_until(command))
    await asyncio.sleep(0)
    loop = asyncio.create_task(bridge.run())
    try:
        result = await aio.wait_for(close, 5)
    finally:
        loop.cancel()
        with pytest.raises(asyncio.CancelledError):
            await loop
    return result, bridge, published


def _with(pressures: list[np.ndarray], i: int, finger: int, sensor: int, value: float,
          hold: bool = True) -> list[np.ndarray]:
    out = [p.copy() for p in pressures]
    for j in range(i, len(out) if hold else i + 1):
        out[j][finger, sensor] = value
    return out


# ------------------------------------------------------------ the table: scenario → outcome

QUIET = ramps((0.0, 0.0, 0.0))
SLOW = ramps((1.5, 1.5, 1.5), starts=(5, 5, 5))
THR = (20.0, 20.0, 20.0)


def _scen() -> list[Any]:
    cases: list[Any] = []
    # each finger reaching its threshold first (the others slower)
    for f in range(3):
        rates = [1.0, 1.0, 1.0]
        rates[f] = 2.5
        p = ramps(tuple(rates))  # type: ignore[arg-type]
        i, k = oracle_threshold(p, THR)
        assert k == f
        cases.append(pytest.param(p, THR, 80.0, "threshold", f, i, id=f"finger{f}-first"))
    # per-finger thresholds: finger 2 has the lowest threshold and wins though all press alike
    thr2 = (30.0, 30.0, 12.0)
    i, _ = oracle_threshold(SLOW, thr2)
    cases.append(pytest.param(SLOW, thr2, 80.0, "threshold", 2, i, id="own-threshold"))
    # noise below threshold never stops early; the stop comes with the real press
    noisy = ramps((0.0, 2.0, 0.0), starts=(5, 20, 5), noise=4.0, seed=3)
    i, k = oracle_threshold(noisy, THR)
    assert i > 20
    cases.append(pytest.param(noisy, THR, 80.0, "threshold", k, i, id="noise-below"))
    # a sensor jumping past the ceiling in one sample: that very sample stops, reason ceiling
    jump = _with(QUIET, 9, 2, 4, 95.0)
    cases.append(pytest.param(jump, (90.0, 90.0, 90.0), 92.0, "ceiling", 2, 9, id="jump"))
    # a saturated sensor (127) from the first sample: stop before moving, reason ceiling
    sat = _with(QUIET, 0, 0, 3, 127.0)
    cases.append(pytest.param(sat, (100.0, 100.0, 100.0), 126.0, "ceiling", 0, 0,
                              id="saturated-at-start"))
    # the ceiling at the saturation: a sensor reaching 127 can no longer be trusted → ceiling
    saturating = _with(QUIET, 14, 1, 2, 127.0)
    cases.append(pytest.param(saturating, (126.0, 126.0, 126.0), 127.0, "ceiling", 1, 14,
                              id="saturating-at-the-ceiling"))
    # a stuck sensor below its threshold does not stop the close; finger 1's press does
    stuck = _with(ramps((0.0, 2.0, 0.0), starts=(5, 8, 5)), 0, 0, 3, 12.0)
    i, k = oracle_threshold(stuck, THR)
    assert k == 1
    cases.append(pytest.param(stuck, THR, 80.0, "threshold", 1, i, id="stuck-below"))
    # a sensor stuck above threshold stops at the first sample (safe: the grasp then fails)
    stuck_hi = _with(QUIET, 0, 1, 0, 40.0)
    cases.append(pytest.param(stuck_hi, THR, 80.0, "threshold", 1, 0, id="stuck-above"))
    # negative offsets: a finger reading -6 everywhere has no significant pressure; its press
    # counts from the offset
    neg = ramps((0.0, 2.5, 0.0), starts=(5, 10, 5), offset=-6.0)
    i, k = oracle_threshold(neg, THR)
    assert k == 1 and i > 10
    cases.append(pytest.param(neg, THR, 80.0, "threshold", 1, i, id="negative-offset"))
    # a fast rise toward a threshold close to the ceiling: stop predictively, as soon as the
    # rise (× the margin) over the stop latency — one period until the next sample decides, the
    # oldest that sample may be, the hand's lag (none here) — would reach the ceiling
    fast = ramps((9.0, 0.0, 0.0), starts=(2, 2, 2))
    mx = [float(p.max()) for p in fast]
    cfg = BridgeConfig()
    latency = 0.025 + cfg.max_sample_age
    pred = next(i for i in range(1, N) if mx[i] + cfg.rise_margin * (mx[i] - mx[i - 1])
                / 0.025 * latency >= 75.0)
    assert max(mx[: pred + 1]) < 75.0 and pred < next(i for i in range(N) if mx[i] >= 70.0)
    cases.append(pytest.param(fast, (70.0, 70.0, 70.0), 75.0, "ceiling", 0, pred,
                              id="predictive-ceiling"))
    # nothing ever touches: timeout at the first sample 1 s after the start
    cases.append(pytest.param(QUIET, THR, 80.0, "timeout", -1, 40, id="timeout"))
    return cases


@pytest.mark.parametrize(("pressures", "thr", "ceiling", "reason", "finger", "index"), _scen())
async def test_stop_is_issued_in_the_sample_that_decides(
        pressures: list[np.ndarray], thr: tuple[float, float, float], ceiling: float,
        reason: str, finger: int, index: int) -> None:
    hand = ScriptedHand(pressures)
    result, _, published = await run_close(hand, cmd(thr, ceiling, timeout=1.0),
                                           UP_TO_SATURATION)
    assert (result.reason, result.finger, result.seq) == (reason, finger, index)
    # the stop command went to the backend right after that sample, not one later
    assert hand.stop_after() == index
    # the reported values are the stopping sample's
    np.testing.assert_array_equal(result.pressure, pressures[index])
    np.testing.assert_allclose(result.spt, significant_pressure(pressures[index]))
    assert result.stamp == pytest.approx(index * hand.period)
    assert result.samples == index + 1
    # the result went out on the close_result callback, and the stopping sample was published
    # only after the stop had been commanded
    results = [m for m in published if isinstance(m, CloseResult)]
    assert results == [result]
    assert np.all(result.overshoot >= 0)
    # nothing moves the fingers after the stop; a close that starts over a limit never moves
    kinds = [e[0] for e in hand.events]
    assert not {"velocity", "position"} & set(kinds[kinds.index("stop"):])
    if index == 0:
        assert kinds.index("stop") < min((kinds.index(k) for k in ("velocity", "position")
                                          if k in kinds), default=len(kinds))


async def test_threshold_during_the_precurl_stops_in_that_sample() -> None:
    # fingers pre-curling onto the head already press it: the checks run in every phase
    p = ramps((4.0, 0.0, 0.0), starts=(1, 50, 50))
    i, k = oracle_threshold(p, THR)
    flex = [np.full(3, 0.01 * j, np.float32) for j in range(N)]  # far from flex_start
    hand = ScriptedHand(p, flex=flex)
    result, _, _ = await run_close(hand, cmd(THR, flex_start=0.9))
    assert (result.reason, result.finger, result.seq) == ("threshold", k, i)
    assert hand.stop_after() == i
    assert [e[0] for e in hand.events if e[0] != "read"] == ["position", "stop"]


async def test_stop_requested_mid_close_reports_the_last_sample() -> None:
    holder: list[Bridge] = []

    async def stop_now() -> None:
        assert await holder[0].stop()

    hand = ScriptedHand(SLOW, hooks={12: stop_now})
    result, _, _ = await run_close(hand, cmd(THR), hooks_bridge=holder)
    assert (result.reason, result.finger, result.seq) == ("stopped", -1, 11)
    assert hand.stop_after() == 11
    # no motion command after the stop
    after = hand.events[[e[0] for e in hand.events].index("stop"):]
    assert not [e for e in after if e[0] in ("velocity", "position")]


async def test_contact_switches_that_finger_to_the_final_speed_in_that_sample() -> None:
    p = ramps((1.0, 0.0, 0.0), starts=(10, 50, 50))
    first_contact = next(i for i, s in enumerate(p) if s[0].max() >= 5.0)
    hand = ScriptedHand(p)
    await run_close(hand, cmd((95.0, 95.0, 95.0), 100.0, speed=1.0, final_speed=0.2,
                              timeout=1.3))
    vel = [(i, e) for i, e in enumerate(hand.events) if e[0] == "velocity"]
    assert [e for _, e in vel] == [("velocity", (1.0, 1.0, 1.0)), ("velocity", (0.2, 1.0, 1.0))]
    # the slow-down was issued right after the first sample with contact on finger 0
    reads_before = [e for e in hand.events[: vel[1][0]] if e[0] == "read"]
    assert reads_before[-1][1] == first_contact


async def test_a_sensor_offset_near_the_contact_level_is_not_contact() -> None:
    # sensor 3 of the thumb sits 4 counts high and flickers by ±1.5: its finger must not creep
    # to the head at the final speed; the real press later slows it in its first sample
    rng = np.random.default_rng(5)
    p = ramps((0.0, 0.0, 1.0), starts=(50, 50, 30), noise=0.0)
    for i, s in enumerate(p):
        s[2, 3] += 4.0 + float(rng.uniform(-1.5, 1.5)) if i else 4.0
    first = next(i for i, s in enumerate(p) if np.any(s[2] - np.minimum(p[0][2], 2.5) >= 5.0))
    hand = ScriptedHand(p)
    await run_close(hand, cmd((100.0, 100.0, 100.0), 100.5, speed=1.0, final_speed=0.2,
                              timeout=1.3), UP_TO_SATURATION)
    vel = [(i, e) for i, e in enumerate(hand.events) if e[0] == "velocity"]
    assert [e for _, e in vel] == [("velocity", (1.0, 1.0, 1.0)), ("velocity", (1.0, 1.0, 0.2))]
    reads_before = [e for e in hand.events[: vel[1][0]] if e[0] == "read"]
    assert reads_before[-1][1] == first and first > 30


async def test_contact_flag_from_the_backend_also_slows_the_finger() -> None:
    contact = [np.zeros((3, 9), bool) for _ in range(N)]
    for c in contact[7:]:
        c[2, 4] = True
    hand = ScriptedHand(QUIET, contact=contact)
    await run_close(hand, cmd(THR, speed=1.0, final_speed=0.25, timeout=0.5))
    assert ("velocity", (1.0, 1.0, 0.25)) in hand.events


async def test_precurl_then_close() -> None:
    hand = PhysHand(contact_at=(0.9, 0.9, 0.9))
    result, _, _ = await run_close(hand, cmd(THR, flex_start=0.6, preshape=0.4, speed=1.0,
                                             final_speed=0.3))
    kinds = [e[0] for e in hand.events if e[0] != "read"]
    assert kinds[:2] == ["position", "velocity"]
    assert hand.events[1] == ("position", (0.6, 0.6, 0.6), 0.4)
    # closing starts only once the pre-curl is reached
    i_vel = next(i for i, e in enumerate(hand.events) if e[0] == "velocity")
    last_read = [e for e in hand.events[:i_vel] if e[0] == "read"][-1][1]
    s = hand.history[last_read]
    assert np.all(np.abs(s.flex - 0.6) <= 0.05 + 1e-6) and abs(s.preshape - 0.4) <= 0.05 + 1e-6
    assert result.reason == "threshold"


@pytest.mark.parametrize("final_speed", [0.1, 0.3, 1.0])
async def test_overshoot_is_bounded_by_the_final_speed(final_speed: float) -> None:
    hand = PhysHand(stiffness=(150.0, 150.0, 150.0), lag=0.5)
    result, _, _ = await run_close(hand, cmd((30.0, 120.0, 120.0), 127.0, speed=1.5,
                                             final_speed=final_speed), UP_TO_SATURATION)
    assert result.reason == "threshold" and result.finger == 0
    # between samples and during the stop latency a finger moves at most
    # final_speed · period · (1 + lag) rad; that is the bound on the rise of its spt
    top = float(PATTERN.max())
    bound = 150.0 * final_speed * hand.period * (1 + hand.lag) * top
    over_after = result.peak_after_stop[0] - 30.0
    assert 0 <= result.overshoot[0] <= over_after + 1e-9
    assert over_after <= bound + 1e-6
    # and the fingers really came to rest: the last samples show no more rise
    tail = [significant_pressure(s.pressure)[0] for s in hand.history[-2:]]
    assert tail[0] == pytest.approx(tail[1])


async def test_ceiling_is_never_passed_even_when_the_model_asks_too_much() -> None:
    # thresholds just under the ceiling, a stiff object, the fast speed all the way
    hand = PhysHand(stiffness=(300.0, 300.0, 300.0), lag=0.3)
    result, _, _ = await run_close(hand, cmd((79.0, 79.0, 79.0), 80.0, speed=1.0,
                                             final_speed=1.0))
    # the rise toward a sensor at 80 is seen long before any finger's significant pressure
    # reaches 79: the predictive ceiling stops it (a threshold stop here would mean the
    # lookahead never fired), and no sensor reaches the ceiling even after the stop
    assert result.reason == "ceiling"
    assert np.all(result.spt < 79.0)
    assert max(float(s.pressure.max()) for s in hand.history) < 80.0


async def test_stalled_stream_stops_the_hand_and_fails_the_close() -> None:
    clock = FakeClock()
    hand = ScriptedHand(SLOW[:6])  # then silence
    bridge = Bridge(hand, clock, BridgeConfig(stall_timeout=0.2))
    close = asyncio.create_task(bridge.close_until(cmd(THR)))
    await asyncio.sleep(0)
    loop = asyncio.create_task(bridge.run())
    for _ in range(10):
        await asyncio.sleep(0)
    await clock.advance(0.3)
    with pytest.raises(DeviceError, match="no tactile sample"):
        await aio.wait_for(close, 2)
    assert ("stop",) in hand.events
    assert not bridge.closing
    loop.cancel()


async def test_second_close_while_closing_is_refused_and_open_ends_it() -> None:
    clock = FakeClock()
    hand = ScriptedHand(QUIET[:3])
    bridge = Bridge(hand, clock)
    loop = asyncio.create_task(bridge.run())
    for _ in range(10):
        await asyncio.sleep(0)
    first = asyncio.create_task(bridge.close_until(cmd(THR)))
    await asyncio.sleep(0)
    with pytest.raises(CommandRefused):
        await bridge.close_until(cmd(THR))
    with pytest.raises(CommandRefused):
        await bridge.command(HandCommand("preshape", preshape=0.5))
    ack = await bridge.command(HandCommand("open"))
    assert ack.what == "open"
    # the stop came before the opening, and the close ended as "stopped" (no samples came
    # after, so it needs the settle samples: the stall watchdog would end it; cancel instead)
    assert hand.events[-2:] == [("stop",), ("position", (0.0, 0.0, 0.0), 0.0)]
    first.cancel()
    loop.cancel()


def test_python_significant_pressure_equals_the_shared_definition() -> None:
    rng = np.random.default_rng(7)
    cases = [rng.normal(0, 4, (3, 9)) + rng.uniform(0, 127, (3, 9)) * rng.integers(0, 2, (3, 1))
             for _ in range(500)]
    cases += [np.full((3, 9), -3.0), np.zeros((3, 9)), np.full((3, 9), 127.0)]
    out, mx = [0.0] * 3, [0.0] * 3
    for c in cases:
        p = c.astype(np.float32)
        significant_pressure_rows(p.tolist(), out, mx)
        np.testing.assert_array_equal(np.asarray(out), significant_pressure(p))


@pytest.mark.parametrize(("field", "value"), [("stall_timeout", 0.0), ("settle_samples", -1),
                                              ("contact_level", "x"), ("saturation", -1.0)])
def test_bridge_config_names_the_bad_field(field: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=field):
        BridgeConfig(**{field: value})


async def test_samples_carry_the_closing_flag() -> None:
    hand = ScriptedHand(SLOW)
    result, _, published = await run_close(hand, cmd(THR))
    samples = [m for m in published if isinstance(m, TactileSample)]
    flags = [s.closing for s in samples]
    assert all(flags[: result.seq]) and not any(flags[result.seq:])


async def test_caller_cancelling_a_close_stops_the_hand_and_frees_it() -> None:
    clock = FakeClock()
    hand = ScriptedHand(QUIET[:4])
    bridge = Bridge(hand, clock)
    loop = asyncio.create_task(bridge.run())
    for _ in range(10):
        await asyncio.sleep(0)
    first = asyncio.create_task(bridge.close_until(cmd(THR)))
    await asyncio.sleep(0)
    first.cancel()
    with pytest.raises(asyncio.CancelledError):
        await first
    assert hand.events[-1] == ("stop",) and not bridge.closing
    # the hand is free for the next close (it would be refused as "already closing" otherwise)
    hand.extend([QUIET[0]] * 50)
    second = await aio.wait_for(bridge.close_until(cmd(THR, timeout=0.2)), 2)
    assert second.reason == "timeout"
    loop.cancel()


@pytest.mark.parametrize(("behind", "reason"), [(0.0, "ceiling"), (0.04, "ceiling"),
                                               (0.06, "behind"), (0.5, "behind")])
async def test_a_bridge_behind_its_hand_stops_rather_than_deciding_on_stale_samples(
        behind: float, reason: str) -> None:
    """Samples handled late (host overloaded; the sim's backlog) show the past while the
    fingers move on: one older than max_sample_age (0.05 s) stops the close in that sample."""
    fast = ramps((4.0, 0.0, 0.0), starts=(2, 2, 2))
    clock = FakeClock()
    hand = ScriptedHand(fast, lag=(clock, behind))
    result, _, _ = await run_close(hand, cmd((70.0, 70.0, 70.0), 75.0, timeout=5.0),
                                   BridgeConfig(stall_timeout=5.0), clock=clock)
    assert result.reason == reason
    if reason == "behind":
        assert result.seq == 0 and hand.stop_after() == 0
        assert not [e for e in hand.events if e[0] in ("velocity", "position")]
    else:
        assert max(float(p.max()) for p in fast[: result.seq + 1]) < 75.0


class FailingHand(ScriptedHand):
    """Good samples, then reads that raise (a hand unplugged), optionally recovering."""

    def __init__(self, good: int, bad: int) -> None:
        super().__init__(QUIET)
        self.good, self.bad, self.calls = good, bad, 0

    async def read(self) -> TactileSample:
        self.calls += 1
        if self.good < self.calls <= self.good + self.bad:
            await asyncio.sleep(0)
            raise DeviceError("hand_state timed out", device="hand")
        return await super().read()


@pytest.mark.parametrize(("bad", "gives_up"), [(400, True), (20, False)])
async def test_unbroken_read_failures_end_the_loop_and_recovery_resets(
        bad: int, gives_up: bool) -> None:
    clock = FakeClock()
    hand = FailingHand(good=3, bad=bad)
    bridge = Bridge(hand, clock, BridgeConfig(read_fail_limit=1.0))
    loop = asyncio.create_task(bridge.run())
    for _ in range(200):  # 1 s of failures at one read per 25 ms period
        await clock.advance(0.025)
        if loop.done():
            break
    if gives_up:
        assert loop.done()
        with pytest.raises(DeviceError, match="gives up"):
            await loop
    else:
        assert not loop.done() and bridge.latest is not None
        assert bridge.latest.seq > 3  # samples flow again after the 20 failed reads
        loop.cancel()


# ------------------------------------------------------------ a hand that obeys late

async def close_on(hand: LateHand, command: CloseCommand, cfg: BridgeConfig | None = None
                   ) -> tuple[CloseResult, list[TactileSample]]:
    """One close through the real bridge loop; the loop runs on until the fingers are at rest
    (every sample of the close and after it is in the hand's history)."""
    bridge = Bridge(hand, hand.clock, cfg or UP_TO_SATURATION)
    close = asyncio.create_task(bridge.close_until(command))
    await asyncio.sleep(0)
    loop = asyncio.create_task(bridge.run())
    try:
        result = await aio.wait_for(close, 5)
        for _ in range(200):
            if hand.at_rest():
                break
            await asyncio.sleep(0)
        start = hand.seq
        while hand.seq < start + 4:  # a few samples at rest
            await asyncio.sleep(0)
    finally:
        loop.cancel()
        with pytest.raises(asyncio.CancelledError):
            await loop
    assert hand.at_rest()
    return result, hand.history


LATE = (0.04, 0.13)  # s: the real ReFlex hand node's command latency


def _late_cases() -> list[Any]:
    c: list[Any] = []
    # (hand, thresholds, ceiling, speed, final speed) — thresholds the ceiling must overrule
    for lag in (LATE, (0.13, 0.13), (0.0, 0.0)):
        for k in (1.5, 3.0, 4.5):
            c.append(pytest.param(dict(lag=lag, stiffness=(k, k * 0.8, k * 0.9)),
                                  (99.0, 99.0, 99.0), 100.0, 1.0, 0.3,
                                  id=f"lag{lag[1]:g}-k{k:g}-thr99"))
    c.append(pytest.param(dict(lag=LATE, stiffness=(3.0, 3.0, 3.0), decel=3.0),
                          (99.0, 99.0, 99.0), 100.0, 1.0, 0.3, id="slow-deceleration"))
    c.append(pytest.param(dict(lag=LATE, stiffness=(3.5, 3.0, 3.2), noise=0.7, seed=4),
                          (99.0, 99.0, 99.0), 100.0, 1.0, 0.3, id="noisy"))
    c.append(pytest.param(dict(lag=LATE, stiffness=(3.0, 3.0, 3.0), behind=0.045),
                          (99.0, 99.0, 99.0), 100.0, 1.0, 0.3, id="bridge-45ms-behind"))
    c.append(pytest.param(dict(lag=LATE, stiffness=(3.0, 3.0, 3.0),
                               contact_at=(0.05, 0.5, 0.6)),
                          (99.0, 99.0, 99.0), 100.0, 1.0, 0.3, id="contact-at-full-speed"))
    # a threshold stop close to the ceiling on a late hand: the pressure goes on rising after it
    c.append(pytest.param(dict(lag=LATE, stiffness=(3.0, 3.0, 3.0)), (80.0, 90.0, 90.0),
                          100.0, 1.0, 0.3, id="threshold-80-late"))
    c.append(pytest.param(dict(lag=LATE, stiffness=(3.0, 3.0, 3.0)), (18.0, 90.0, 90.0),
                          100.0, 1.0, 0.3, id="threshold-18-late"))
    c.append(pytest.param(dict(lag=(0.13, 0.13), stiffness=(3.6, 3.0, 3.0)),
                          (8.0, 90.0, 90.0), 100.0, 1.0, 0.3, id="threshold-8-late-stiff"))
    c.append(pytest.param(dict(lag=LATE, stiffness=(6.0, 6.0, 6.0)), (60.0, 60.0, 60.0),
                          100.0, 2.0, 1.0, id="fast-and-stiff"))
    return c


@pytest.mark.parametrize(("hand_kw", "thr", "ceiling", "speed", "final"), _late_cases())
async def test_a_late_hand_never_passes_the_ceiling(hand_kw: dict[str, Any],
                                                    thr: tuple[float, float, float],
                                                    ceiling: float, speed: float,
                                                    final: float) -> None:
    hand = LateHand(FakeClock(), **hand_kw)
    result, history = await close_on(hand, cmd(thr, ceiling, speed=speed, final_speed=final,
                                              flex_start=0.3, timeout=4.0))
    assert result.reason in ("threshold", "ceiling")
    peak = max(float(s.pressure.max()) for s in history)
    assert peak < ceiling, (peak, result.reason, result.seq)
    # the fingers really pressed (a stop far too early would pass trivially); while a finger
    # is still free the bridge is twice as cautious (free_margin), so this bound is low
    assert peak > 0.2 * ceiling
    if thr[0] < 20.0:  # a threshold the ceiling does not overrule: the paper's stop
        assert result.reason == "threshold"
    # a threshold crossing stops in its sample: no earlier sample crossed
    crossings = [s.seq for s in history
                 if np.any(significant_pressure(s.pressure) >= np.asarray(thr))]
    if result.reason == "threshold":
        assert crossings and crossings[0] == result.seq
    else:
        assert not crossings or crossings[0] > result.seq
    # peak_after_stop saw the fingers come to rest (the settle covers the hand's lag)
    after = max(float(significant_pressure(s.pressure).max()) for s in history[result.seq:])
    assert float(result.peak_after_stop.max()) == pytest.approx(after)


@pytest.mark.parametrize("lag", [(0.0, 0.0), LATE, (0.13, 0.13)])
async def test_a_finger_predicted_past_the_ceiling_stops_alone_and_the_others_reach_the_head(
        lag: tuple[float, float]) -> None:
    """Finger 0 lands early on a stiff root, fingers 1 and 2 far later on soft leaves. The
    predictive ceiling stops finger 0 alone (they have yet to touch); they close on until they
    meet their threshold (the paper's stop) or have pressed max_travel into the head. Stopping
    the whole hand there (the rule before) left them short of the head, 0 counts: the head
    slipped. The ceiling still holds."""
    hand = LateHand(FakeClock(), lag=lag, stiffness=(4.5, 1.0, 1.0),
                    contact_at=(0.35, 0.9, 0.95))
    thr = (99.0, 30.0, 30.0)
    result, history = await close_on(hand, cmd(thr, 100.0, flex_start=0.3, timeout=4.0))
    peak = max(float(s.pressure.max()) for s in history)
    assert peak < 100.0, peak
    assert result.reason in ("threshold", "ceiling"), result
    # fingers 1 and 2 pressed the head (the rule before: 0 counts)
    assert float(result.peak_after_stop[1:].min()) >= 10.0, result.peak_after_stop
    # finger 0 was told to stop on its own, then the whole hand once a threshold was met
    velocities = [e[1] for e in hand.events if e[0] == "velocity"]
    assert any(v[0] == 0.0 and v[1] > 0.0 and v[2] > 0.0 for v in velocities), velocities
    assert float(result.spt[0]) > 10.0  # it had pressed: its stop was the ceiling's


@pytest.mark.parametrize("lag", [(0.0, 0.0), LATE])
async def test_with_every_finger_touching_the_bridge_is_not_overcautious(
        lag: tuple[float, float]) -> None:
    # all three touch together: no free finger can land and push, the plain margin applies
    # and the close ends near the ceiling, not far below it
    hand = LateHand(FakeClock(), lag=lag, stiffness=(3.0, 3.0, 3.0),
                    contact_at=(0.55, 0.55, 0.55))
    result, history = await close_on(hand, cmd((99.0, 99.0, 99.0), 100.0, flex_start=0.3))
    peak = max(float(s.pressure.max()) for s in history)
    assert result.reason == "ceiling" and 60.0 < peak < 100.0, peak


async def test_a_bridge_not_told_of_the_lag_lets_a_late_hand_pass_the_ceiling() -> None:
    # the same hand, but the bridge plans with no command lag: the stop lands too late. This is
    # what the lookahead is for (and shows the test above can fail).
    hand = LateHand(FakeClock(), lag=(0.13, 0.13), stiffness=(3.0, 3.0, 3.0))
    unaware = BridgeConfig(command_lag=0.0, deceleration=1e9, max_sample_age=0.001,
                           max_ceiling=TACTILE_SATURATION)
    _, history = await close_on(hand, cmd((99.0, 99.0, 99.0), 100.0, flex_start=0.3), unaware)
    assert max(float(s.pressure.max()) for s in history) >= 100.0


async def test_the_lookahead_comes_from_config_over_the_backend() -> None:
    hand = LateHand(FakeClock(), lag=(0.0, 0.0), declared_lag=0.0)
    bridge = Bridge(hand, hand.clock, BridgeConfig(command_lag=0.2, deceleration=5.0))
    assert (bridge.command_lag, bridge.deceleration) == (0.2, 5.0)
    assert (Bridge(hand, hand.clock).command_lag, Bridge(hand, hand.clock).deceleration) \
        == (0.0, 10.0)


@pytest.mark.parametrize(("ceiling", "refused"), [(100.0, False), (100.5, True),
                                                  (127.0, True)])
async def test_the_bridge_refuses_a_ceiling_above_its_own_maximum(ceiling: float,
                                                                  refused: bool) -> None:
    hand = ScriptedHand(QUIET)
    if refused:
        with pytest.raises(CommandRefused, match="max_ceiling") as err:
            await run_close(hand, cmd(THR, ceiling, timeout=0.2))
        assert err.value.context["max_ceiling"] == 100.0
        assert not [e for e in hand.events if e[0] != "read"]  # nothing moved
    else:
        result, _, _ = await run_close(hand, cmd(THR, ceiling, timeout=0.2))
        assert result.reason == "timeout"


@pytest.mark.parametrize(("field", "value"), [("rise_margin", 0.9), ("free_margin", 0.5),
                                              ("max_ceiling", 130.0),
                                              ("command_lag", -0.1), ("max_sample_age", 0.0),
                                              ("rise_window", 0), ("deceleration", 0.0),
                                              ("noise_margin", -1.0), ("noise_margin", 100.0),
                                              ("noise_margin", float("nan"))])
def test_bridge_latency_config_names_the_bad_field(field: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=field):
        BridgeConfig(**{field: value})


def _predicted_stop(mx: list[float], cautious: bool, start: int) -> int:
    """The first sample (from ``start``) whose one-sample rise, × the free margin if
    ``cautious`` else the rise margin, over the stop latency (one 25 ms period + the oldest a
    sample may be; no hand lag) would come within the noise margin of the ceiling (100)."""
    cfg = BridgeConfig()
    margin = cfg.free_margin if cautious else cfg.rise_margin
    latency = 0.025 + cfg.max_sample_age
    return next(i for i in range(start, N) if mx[i] + margin * (mx[i] - mx[i - 1]) / 0.025
                * latency >= 100.0 - cfg.noise_margin)


@pytest.mark.parametrize("free_closing", [False, True])
async def test_a_free_finger_still_closing_doubles_the_caution(free_closing: bool) -> None:
    """Finger 2 presses; finger 0 has not touched. If finger 0 is still closing it may land
    within the stop latency and shove the head into finger 2: the rise is taken at
    free_margin (2×) instead of rise_margin (1.25×), so the stop comes earlier."""
    p = ramps((0.0, 0.0, 6.0), starts=(2, 2, 2))
    flex = [np.array([0.02 * i if free_closing else 0.0, 0.0, 0.0], np.float32)
            for i in range(N)]
    expect = _predicted_stop([float(s.max()) for s in p], free_closing, start=1)
    hand = ScriptedHand(p, flex=flex)
    result, _, _ = await run_close(hand, cmd((99.0, 99.0, 99.0), 100.0, timeout=5.0))
    assert (result.reason, result.finger) == ("ceiling", 2)
    if not free_closing:
        assert result.seq == expect
        return
    # the per-finger stop: in sample `expect` finger 2 alone stops, finger 0 closes on; its
    # scripted pressure rises on with its flex at rest (the head pushed into it): the next
    # sample's rise stops the whole hand
    reads = [i for i, e in enumerate(hand.events) if e[0] == "read"]
    after = hand.events[reads[expect] + 1]
    assert after[0] == "velocity" and after[1][2] == 0.0 and after[1][0] > 0.0, after
    assert result.seq == expect + 1


@pytest.mark.parametrize("yielding", [False, True])
async def test_a_finger_giving_way_doubles_the_caution(yielding: bool) -> None:
    """Finger 2 presses; finger 0 touches the head (a steady 20 counts) and, if yielding, opens
    a little every sample while the close drives it shut: back-driven past its stall, the head
    sliding toward it. The others' rise steepens once it stops giving way, so it is taken at
    free_margin (2×): the stop comes earlier, and for the whole hand (finger 0 has touched)."""
    p = ramps((0.0, 0.0, 6.0), starts=(0, 2, 2))
    for s in p:
        s[0, 4] = 20.0
    flex = [np.array([0.6 - (0.01 * i if yielding else 0.0), 0.3, 0.3], np.float32)
            for i in range(N)]
    expect = _predicted_stop([float(s[2].max()) for s in p], yielding, start=3)
    hand = ScriptedHand(p, flex=flex)
    result, _, _ = await run_close(hand, cmd((99.0, 99.0, 99.0), 100.0, timeout=5.0))
    assert (result.reason, result.finger, result.seq) == ("ceiling", 2, expect)


async def test_a_sample_the_bridge_refuses_costs_no_sleep_on_top_of_its_read() -> None:
    # a blind finger (below SENSOR_FLOOR) from sample 3 on: each refused sample is a failed
    # read, but the hand's read already waited for it; a sleep on top would halve the rate
    # (and on the leashed sim clock aim past its hold: drivers/sim/clock.py). On a FakeClock
    # that nobody advances, such a sleep would block the loop at the first refused sample.
    blind = [p.copy() for p in QUIET]
    for p in blind[3:]:
        p[2, :] = -60.0
    hand = ScriptedHand(blind)
    clock = FakeClock()
    bridge = Bridge(hand, clock, BridgeConfig(read_fail_limit=100.0))
    loop = asyncio.create_task(bridge.run())
    for _ in range(20 * len(blind)):
        await asyncio.sleep(0)
        if hand.i >= len(blind):
            break
    loop.cancel()
    with pytest.raises(asyncio.CancelledError):
        await loop
    assert hand.i == len(blind), f"the loop stalled after {hand.i} reads"
    assert bridge.latest is not None and bridge.latest.seq == 2  # the last one it vouched for
