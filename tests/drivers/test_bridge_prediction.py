"""The predictive ceiling and the other per-sample decisions, on ``CloseRun`` directly.

Times are binary fractions (period 1/32 s, max sample age 1/32 s: a look-ahead of exactly
1/16 s) so that a prediction lands exactly on the ceiling when the test says it does. With the
default rise margin 1.25 a finger whose peak sensor rose by r counts over the last sample is
predicted to reach ``mx + 1.25 · (r / (1/32 s)) · 1/16 s = mx + 2.5 r`` (paper §V-C; the rule in
drivers/reflex/bridge.py). Each case says what the sample-by-sample rule implies, worked out by
hand, and checks the decision sample by sample."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from drivers.messages import CloseCommand, TactileSample
from drivers.reflex.bridge import (
    CLOSING,
    NONE,
    SET_POSITION,
    SET_VELOCITY,
    STOP,
    BridgeConfig,
    CloseRun,
)

PERIOD = 1 / 32
# noise_margin 0: the arithmetic below is the rise rule alone (the margin has its own test)
CFG = BridgeConfig(max_sample_age=1 / 32, noise_margin=0.0)


def sample(seq: int, peaks: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
           flex: tuple[float, float, float] = (0.0, 0.0, 0.0), stamp: float | None = None,
           contact: bool = True, preshape: float = 0.0) -> TactileSample:
    """One sensor per finger at its peak (so the finger's significant pressure is that peak);
    contact flags set (every finger touching: the rise margin, not the free-finger one)."""
    p = np.zeros((3, 9), np.float32)
    for k in range(3):
        p[k, 4] = peaks[k]
    return TactileSample(stamp=seq * PERIOD if stamp is None else stamp, seq=seq, pressure=p,
                         contact=np.full((3, 9), contact), flex=np.asarray(flex, np.float32),
                         preshape=preshape)


def run(cfg: BridgeConfig = CFG, deceleration: float = math.inf, **kw: Any) -> CloseRun:
    kw.setdefault("timeout", 5.0)
    cmd = CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, **kw)
    return CloseRun(cmd, cfg, None, PERIOD, 0.0, deceleration)


def decisions(r: CloseRun, samples: list[TactileSample], now: list[float] | None = None
              ) -> list[int]:
    out = []
    for i, s in enumerate(samples):
        out.append(r.step(s, None if now is None else now[i]))
        if out[-1] == STOP:
            break
    return out


def test_a_prediction_exactly_at_the_ceiling_stops() -> None:
    # 30 → 50: 50 + 2.5·20 = 100, the ceiling exactly
    r = run()
    assert decisions(r, [sample(0, (30, 0, 0)), sample(1, (50, 0, 0))]) == [SET_VELOCITY, STOP]
    assert (r.reason, r.finger) == ("ceiling", 0)
    r = run()  # 30 → 49.5: 49.5 + 48.75 = 98.25, under it
    assert decisions(r, [sample(0, (30, 0, 0)), sample(1, (49.5, 0, 0))]) == [SET_VELOCITY,
                                                                               NONE]



@pytest.mark.parametrize(("peak", "noise_margin", "expect"), [
    (49.5, 3.0, STOP),   # 49.5 + 2.5·19.5 = 98.25: under the ceiling, not under it by 3
    (49.0, 3.0, NONE),   # 49 + 47.5 = 96.5: 3.5 under
    (49.5, 0.0, NONE),   # the same rise without the margin: 98.25 < 100
    (50.0, 0.0, STOP),
])
def test_the_prediction_leaves_the_sensors_noise_under_the_ceiling(
        peak: float, noise_margin: float, expect: int) -> None:
    """A grip comes to rest where the prediction put it and then reads its pressure ± the
    sensor's noise: a prediction must stay noise_margin under the ceiling."""
    r = run(BridgeConfig(max_sample_age=1 / 32, noise_margin=noise_margin))
    assert decisions(r, [sample(0, (30, 0, 0)), sample(1, (peak, 0, 0))]) == [SET_VELOCITY,
                                                                              expect]
    if expect == STOP:
        assert (r.reason, r.finger) == ("ceiling", 0)


def test_a_still_sensor_near_the_ceiling_is_not_a_predicted_stop() -> None:
    # no rise, no prediction: a sensor resting at 98 (inside the margin) closes on; only the
    # reading itself at the ceiling stops
    r = run(BridgeConfig(max_sample_age=1 / 32, noise_margin=3.0))
    out = decisions(r, [sample(0, (98, 0, 0)), sample(1, (98, 0, 0)), sample(2, (98, 0, 0)),
                        sample(3, (100, 0, 0))])
    assert out == [SET_VELOCITY, NONE, NONE, STOP] and r.reason == "ceiling"

def test_the_rise_is_the_steepest_of_the_last_three() -> None:
    # a 20-count jump, then 2 counts a sample (mx = 18 + 2i): while the jump is among the last
    # three rises the prediction is mx + 50 (samples 1-3: 70, 72, 74); once it has left the
    # window, mx + 5, which first reaches 100 at sample 39 (mx 96). A window that kept the jump
    # would stop at mx 50 (sample 16), a third of the way.
    peaks = [0.0, 20.0] + [18.0 + 2 * i for i in range(2, 60)]
    r = run()
    got = decisions(r, [sample(i, (v, 0, 0)) for i, v in enumerate(peaks)])
    assert got == [SET_VELOCITY] + [NONE] * 38 + [STOP]
    assert r.stop_sample is not None and r.stop_sample.seq == 39 and r.reason == "ceiling"


@pytest.mark.parametrize("finger", [0, 1, 2])
def test_each_finger_rises_from_its_own_first_reading(finger: int) -> None:
    # finger `finger` reads 30 from the start, the others 0: its first rise is 1 count, not 31
    first = [0.0, 0.0, 0.0]
    first[finger] = 30.0
    then = list(first)
    then[finger] = 31.0
    r = run()
    assert decisions(r, [sample(0, tuple(first)), sample(1, tuple(then))]) == [  # type: ignore[arg-type]
        SET_VELOCITY, NONE]


@pytest.mark.parametrize(("seqs", "peaks", "expected"), [
    # 40 counts over a gap of two periods is 20 per period: 40 + 50 = 90, no stop
    ((0, 2), (0, 40), [SET_VELOCITY, NONE]),
    # the same rise in one period: 40 + 100
    ((0, 1), (0, 40), [SET_VELOCITY, STOP]),
    # a repeated sequence number (a burst): counted as one period, never zero
    ((0, 0), (0, 40), [SET_VELOCITY, STOP]),
    ((0, 0), (0, 20), [SET_VELOCITY, NONE]),  # 20 + 50 = 70
])
def test_the_rise_is_timed_by_sample_count(seqs: tuple[int, int], peaks: tuple[float, float],
                                           expected: list[int]) -> None:
    r = run()
    samples = [sample(q, (v, 0, 0), stamp=i * PERIOD) for i, (q, v) in enumerate(
        zip(seqs, peaks, strict=True))]
    assert decisions(r, samples) == expected


def test_a_finger_moving_faster_than_commanded_looks_further_ahead() -> None:
    # deceleration 10 rad/s² adds v/2a = v/20 s of look-ahead. The finger is commanded at
    # 0.2 rad/s but seen moving 1/32 rad a sample (1 rad/s, a slow-down not landed yet):
    # look-ahead 1/16 + 1/20 = 0.1125 s; a rise of 10 counts a sample predicts
    # mx + 1.25 · 320 · 0.1125 = mx + 45 → stops at mx 60 (sample 6). Commanded speed alone
    # (look-ahead 0.0725 s: mx + 29) would stop only at mx 80.
    r = run(deceleration=10.0, speed=0.2, final_speed=0.2)
    samples = [sample(i, (10.0 * i, 0, 0), flex=(i / 32, 0, 0)) for i in range(10)]
    got = decisions(r, samples)
    assert got[-1] == STOP and len(got) == 7, got
    assert r.lookahead == pytest.approx(1 / 16 + 1 / 20)


def test_the_timeout_counts_from_the_first_sample_of_the_close() -> None:
    r = run(timeout=0.5)
    t0 = 100.0  # the bridge clock is not zero at a close's start
    got = decisions(r, [sample(i, stamp=t0 + i * PERIOD) for i in range(40)])
    assert got[-1] == STOP and r.reason == "timeout" and len(got) == 17  # 16 periods = 0.5 s


@pytest.mark.parametrize(("flex", "preshape", "expected"), [
    ((0.4375, 0.5, 0.5625), 0.0, SET_VELOCITY),  # each finger exactly within 1/16 rad
    ((0.4, 0.5, 0.5), 0.0, NONE),  # one finger still short
    ((0.5, 0.5, 0.5), 0.0625, SET_VELOCITY),  # the preshape exactly within it
    ((0.5, 0.5, 0.5), 0.07, NONE),
])
def test_the_precurl_is_reached_within_its_tolerance(flex: tuple[float, float, float],
                                                     preshape: float, expected: int) -> None:
    r = run(BridgeConfig(max_sample_age=1 / 32, precurl_tolerance=0.0625), flex_start=0.5,
            preshape=0.0)
    assert r.step(sample(0, contact=False)) == SET_POSITION
    assert r.step(sample(1, flex=flex, preshape=preshape, contact=False)) == expected


@pytest.mark.parametrize(("age", "expected"), [(1 / 32, NONE), (1 / 32 + 1 / 1024, STOP)])
def test_a_sample_exactly_max_sample_age_old_is_still_decided_on(age: float,
                                                                 expected: int) -> None:
    r = run()
    assert r.step(sample(0), 0.0) == SET_VELOCITY
    assert r.step(sample(1), PERIOD + age) == expected
    if expected == STOP:
        assert (r.reason, r.finger) == ("behind", -1)
    assert r.max_lag == pytest.approx(age)


@pytest.mark.parametrize(("travel", "latency", "decel_time"), [
    (0.1, 0.075, 0.0), (0.1, 0.205, 0.05), (0.2, 0.1, 0.5), (0.05, 0.3, 0.01)])
def test_the_speed_cap_travels_exactly_max_travel_before_rest(travel: float, latency: float,
                                                              decel_time: float) -> None:
    # v·latency + v²·decel_time (= v²/2a) = travel: the distance a finger first touching at v
    # covers before a stop decided on that sample has it at rest
    from drivers.reflex.bridge import safe_speed

    v = safe_speed(travel, latency, decel_time)
    assert v > 0
    assert v * latency + v * v * decel_time == pytest.approx(travel, rel=1e-12)


def test_a_hand_that_stops_at_once_adds_no_look_ahead() -> None:
    # deceleration inf: no v/2a term, whatever the finger's speed
    r = run(deceleration=math.inf, speed=0.2, final_speed=0.2)
    got = decisions(r, [sample(i, (10.0 * i, 0, 0), flex=(i / 32, 0, 0)) for i in range(12)])
    # look-ahead 1/16 s: mx + 1.25 · 320 / 16 = mx + 25 → stops at mx 80 (sample 8)
    assert got[-1] == STOP and len(got) == 9 and r.lookahead == pytest.approx(1 / 16)


@pytest.mark.parametrize(("flex1", "expected"), [
    ((0.0, 0.05), SET_VELOCITY),  # finger 1 still closing: finger 0 stops on its own
    ((0.0, 0.0), NONE),   # finger 1 at rest
    ((0.3, 0.3), NONE),   # at rest away from zero: its flex, not its motion
])
def test_the_shipped_free_finger_margin_doubles_the_caution(flex1: tuple[float, float],
                                                            expected: int) -> None:
    # finger 0 touches and rises 30 → 48 (18 counts): with the shipped rise margin 1.25 that
    # predicts 48 + 45 = 93; while finger 1, not touching yet, still closes, the shipped free
    # margin 2.0 predicts 48 + 72 = 120 ≥ 100: finger 0 stops (velocity 0), the others close
    # on to reach the head (the per-finger stop). Defaults as shipped: no margin passed.
    r = run()
    contact = np.zeros((3, 9), bool)
    contact[0, :] = True

    def s(seq: int, peak: float, flex1: float) -> TactileSample:
        x = sample(seq, (peak, 0, 0), flex=(0.0, flex1, 0.0))
        x.contact = contact
        return x

    assert r.step(s(0, 30.0, flex1[0])) == SET_VELOCITY
    assert r.step(s(1, 48.0, flex1[1])) == expected
    stopped = expected == SET_VELOCITY
    assert r.held == [stopped, False, False] and not r.stopped
    assert (r.velocity[0] == 0.0) == stopped and r.velocity[1] > 0.0


@pytest.mark.parametrize(("quiet", "failed"), [(0.15, False), (0.25, True)])
async def test_the_shipped_stall_timeout_fails_a_silent_close_within_a_fifth_of_a_second(
        quiet: float, failed: bool) -> None:
    import asyncio

    from cellctl.core.clock import FakeClock
    from drivers.reflex.bridge import Bridge
    from tests.drivers.node_fakes import ScriptedHand

    clock = FakeClock()
    hand = ScriptedHand([np.zeros((3, 9), np.float32)] * 3)  # then silence
    bridge = Bridge(hand, clock)  # the shipped config
    close = asyncio.create_task(bridge.close_until(
        CloseCommand(thresholds=np.full(3, 20.0), ceiling=80.0)))
    await asyncio.sleep(0)
    loop = asyncio.create_task(bridge.run())
    for _ in range(20):
        await asyncio.sleep(0)
    await clock.advance(quiet, step=0.01)
    for _ in range(20):
        await asyncio.sleep(0)
    assert close.done() == failed
    assert (("stop",) in hand.events) == failed
    close.cancel()
    loop.cancel()


@pytest.mark.parametrize(("deceleration", "settle"), [
    # fingers at the final speed 0.3 rad/s decelerating at 4 rad/s² come to rest 0.3 / 4 =
    # 0.075 s after the stop = 2.4 periods: 3 samples more than the 3 the config settles for
    (4.0, 3 + 3),
    (math.inf, 3),  # a hand that stops at once: the config's 3 samples only
])
def test_the_settle_watch_lasts_until_the_fingers_can_have_stopped(deceleration: float,
                                                                   settle: int) -> None:
    r = run(deceleration=deceleration)
    assert decisions(r, [sample(0), sample(1)]) == [SET_VELOCITY, NONE]
    assert r.velocity == (0.3, 0.3, 0.3) and r.cfg.settle_samples == 3
    assert r.step(sample(2, (99.5, 0, 0))) == STOP and r.reason == "threshold"
    for i in range(settle - 1):
        assert r.step(sample(3 + i, (99.5, 0, 0))) == NONE and r.result is None, i
    r.step(sample(3 + settle, (99.5, 0, 0)))
    assert r.result is not None and r.result.reason == "threshold"


@pytest.mark.parametrize(("peaks", "reason"), [
    ((100.0, 100.0, 0.0), "ceiling"), ((0.0, 120.0, 120.0), "ceiling"),
    ((99.5, 99.5, 0.0), "threshold"), ((0.0, 99.5, 99.5), "threshold"),
])
def test_fingers_tied_at_a_stop_report_the_lowest_index(peaks: tuple[float, float, float],
                                                        reason: str) -> None:
    r = run()
    assert r.step(sample(0, peaks)) == STOP
    assert (r.reason, r.finger) == (reason, next(k for k in range(3) if peaks[k]))


def test_a_precurl_keeps_what_the_command_leaves_out_where_the_hand_is() -> None:
    """A close that sets only the preshape keeps each finger at its present flex, and one that
    sets only the flex keeps the present preshape: the pre-curl moves nothing it was not told
    to (the hand's state read off the latest sample)."""
    now = sample(0, flex=(0.25, 0.5, 0.75), preshape=1.0, contact=False)
    cmd = CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=5.0, preshape=0.5)
    r = CloseRun(cmd, CFG, now, PERIOD, 0.0, math.inf)
    assert r.step(now) == SET_POSITION
    assert (r.target_flex, r.target_pre) == ((0.25, 0.5, 0.75), 0.5)
    cmd = CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=5.0, flex_start=0.5)
    r = CloseRun(cmd, CFG, now, PERIOD, 0.0, math.inf)
    assert r.step(now) == SET_POSITION
    assert (r.target_flex, r.target_pre) == ((0.5, 0.5, 0.5), 1.0)
    # the preshape reached while away from zero: the first close command follows
    r = CloseRun(CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=5.0,
                              preshape=0.5), CFG, now, PERIOD, 0.0, math.inf)
    assert r.step(now) == SET_POSITION
    assert r.step(sample(1, flex=(0.25, 0.5, 0.75), preshape=0.52, contact=False)) == SET_VELOCITY


@pytest.mark.parametrize(("after", "expected"), [(1.5, SET_VELOCITY), (1.5 - 1 / 32, NONE)])
def test_a_stuck_precurl_gives_up_exactly_at_its_timeout(after: float, expected: int) -> None:
    r = run(flex_start=0.5)  # the fingers never get there
    assert r.step(sample(0, contact=False, stamp=2.0)) == SET_POSITION
    assert r.step(sample(1, contact=False, stamp=2.0 + after)) == expected


def test_the_rise_window_holds_exactly_three_rises() -> None:
    # 0, 20, 35, 50: at sample 3 the last three rises are 20, 15, 15, so the prediction is
    # 50 + 2.5·20 = 100, the ceiling: stop. Two rises (15, 15) would give 87.5: no stop.
    r = run()
    got = decisions(r, [sample(i, (v, 0, 0)) for i, v in enumerate((0.0, 20.0, 35.0, 50.0))])
    assert got == [SET_VELOCITY, NONE, NONE, STOP] and r.reason == "ceiling"


@pytest.mark.parametrize(("pressed", "flagged"), [(6.0, False), (0.0, True)])
def test_either_its_own_pressure_or_the_hands_contact_flag_slows_a_finger(
        pressed: float, flagged: bool) -> None:
    """Mid-close, finger 1 touches: its sensor 6 counts above its start (contact level 5), or
    the backend flags contact; either alone drops that finger to the final speed."""
    r = run()
    assert r.step(sample(0, contact=False)) == SET_VELOCITY
    assert r.velocity == (1.0, 1.0, 1.0)  # nothing touching: all at the close speed
    s = sample(1, (0.0, pressed, 0.0), contact=False)
    s.contact[1, 4] = flagged
    assert r.step(s) == SET_VELOCITY
    assert r.velocity == (1.0, 0.3, 1.0)  # that finger alone at the final speed


def test_a_stop_before_the_fingers_move_settles_for_the_config_only() -> None:
    """Nothing moved yet (a ceiling on the very first sample): no deceleration to wait for,
    whatever the hand's (4 rad/s² here); the config's 3 settle samples."""
    r = run(deceleration=4.0)
    assert r.step(sample(0, (100.0, 0.0, 0.0))) == STOP and r.reason == "ceiling"
    for i in range(2):
        assert r.step(sample(1 + i)) == NONE and r.result is None
    r.step(sample(3))
    assert r.result is not None


def test_a_precurl_before_any_sample_keeps_the_fingers_open() -> None:
    cmd = CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=5.0, preshape=0.5)
    r = CloseRun(cmd, CFG, None, PERIOD, 0.0, math.inf)
    assert (r.target_flex, r.target_pre) == ((0.0, 0.0, 0.0), 0.5)


def test_a_finger_pressing_without_the_backends_flag_is_not_a_free_finger() -> None:
    # finger 0 presses (30 → 48, far above its start) and still moves, with no contact flag
    # from the backend: its own pressure says it touches, so the rise margin applies
    # (48 + 45 = 93), not the free-finger one (48 + 72 = 120, a stop)
    r = run()
    assert r.step(sample(0, (30.0, 0, 0), contact=False)) == SET_VELOCITY
    assert r.step(sample(1, (48.0, 0, 0), flex=(0.05, 0.0, 0.0), contact=False)) == NONE


def _per_finger(seq: int, peak0: float, flex0: float, flex1: float, touch1: bool = False
                ) -> TactileSample:
    """Finger 0 pressing at ``peak0``; finger 1 not touching yet (unless ``touch1``), finger 2
    not touching, at rest."""
    x = sample(seq, (peak0, 0.0, 0.0), flex=(flex0, flex1, 0.0))
    c = np.zeros((3, 9), bool)
    c[0, :] = True
    c[1, :] = touch1
    x.contact = c
    return x


@pytest.mark.parametrize(("last", "expected", "why"), [
    # finger 1 has touched and pushes the head into the stopped finger 0: 61 → 75 (14
    # counts), plain margin now that no finger is free: 75 + 1.25·14·2 = 110 ≥ 100
    ((75.0, True), STOP, "ceiling"),
    # the same push, 61 → 66: 66 + 12.5 = 78.5, the close goes on (finger 1, touching, slows
    # to the final speed)
    ((66.0, True), SET_VELOCITY, ""),
    # the hard ceiling on the stopped finger stops the whole hand, whatever the prediction
    ((100.0, False), STOP, "ceiling"),
])
def test_a_finger_stopped_alone_is_watched_on_and_stops_the_hand(
        last: tuple[float, bool], expected: int, why: str) -> None:
    r = run()
    assert r.step(_per_finger(0, 30.0, 0.0, 0.0)) == SET_VELOCITY  # closing starts
    # 30 → 50 while finger 1 still closes free: free margin, 50 + 2·20·2 = 130 ≥ 100: finger
    # 0 alone stops
    assert r.step(_per_finger(1, 50.0, 0.02, 0.05)) == SET_VELOCITY
    assert r.held == [True, False, False] and r.velocity[0] == 0.0 and not r.stopped
    # its stop has not landed (its flex still moves): 50 → 60 was foreseen when it was held
    # (60 + 2·10·2 = 100 would stop a finger not yet held)
    assert r.step(_per_finger(2, 60.0, 0.04, 0.10)) == NONE
    # at rest from here on: its earlier rise is forgotten (61 + 2·1·2 = 65)
    assert r.step(_per_finger(3, 61.0, 0.04, 0.15)) == NONE
    assert r.rested == [True, False, False]
    peak, touch = last
    assert r.step(_per_finger(4, peak, 0.04, 0.20, touch1=touch)) == expected
    assert r.reason == why and (not why or r.finger == 0)


def test_with_every_finger_touching_the_prediction_still_stops_the_whole_hand() -> None:
    # no finger is free: nothing can land and push, nothing is gained by stopping one alone
    r = run()
    assert r.step(_per_finger(0, 30.0, 0.0, 0.0, touch1=True)) == SET_VELOCITY
    assert r.step(_per_finger(1, 50.0, 0.02, 0.05, touch1=True)) == STOP
    assert r.held == [False, False, False] and (r.reason, r.finger) == ("ceiling", 0)


def test_a_threshold_met_by_a_finger_still_closing_stops_the_hand_with_one_held() -> None:
    # the paper's stop is the whole gripper's, held finger or not
    r = run()
    r.thr = [99.0, 20.0, 99.0]
    assert r.step(_per_finger(0, 30.0, 0.0, 0.0)) == SET_VELOCITY
    assert r.step(_per_finger(1, 50.0, 0.02, 0.05)) == SET_VELOCITY
    s = sample(2, (50.0, 21.0, 0.0), flex=(0.02, 0.10, 0.0))
    assert r.step(s) == STOP and (r.reason, r.finger) == ("threshold", 1)


def test_every_touching_finger_stops_with_the_one_predicted_and_the_free_ones_go_on() -> None:
    # finger 2 touches too and closes on: stopping finger 0 alone would leave finger 2
    # pushing the head into it (the late soak read 105 on 1 of 400 closes that way): both
    # stop, as in a whole-hand stop; finger 1, free, closes on
    r = run()
    x0 = _per_finger(0, 30.0, 0.0, 0.0)
    assert r.step(x0) == SET_VELOCITY
    x1 = _per_finger(1, 50.0, 0.02, 0.05)
    x1.pressure[2, 4] = 12.0  # finger 2 has touched (a sensor 12 counts above its start)
    assert r.step(x1) == SET_VELOCITY
    assert r.held == [True, False, True] and not r.stopped
    assert r.velocity[0] == 0.0 and r.velocity[2] == 0.0 and r.velocity[1] > 0.0
    # finger 2's flex keeps moving past its stop latency (1/16 s here): watched again, and its
    # rise from 12 to 60 (60 + 2·48·2 ≥ 100) stops the whole hand
    x2 = _per_finger(2, 50.0, 0.02, 0.10)
    x2.pressure[2, 4] = 30.0
    x2.flex[2] = 0.05
    # within its stop latency: foreseen when it was held (finger 2's touch now slows it: it
    # stays stopped)
    assert r.step(x2) == SET_VELOCITY and r.velocity[2] == 0.0 and not r.stopped
    x3 = _per_finger(3, 50.0, 0.02, 0.15)
    x3.pressure[2, 4] = 60.0
    x3.flex[2] = 0.10
    x3.stamp = 1 / 32 + 1 / 16 + 0.001  # past the latency of its hold at sample 1
    assert r.step(x3) == STOP and (r.reason, r.finger) == ("ceiling", 2)


def test_a_finger_only_flagged_in_contact_is_not_stopped_with_the_pressing_one() -> None:
    # finger 1's backend flags contact at 1–2 counts (it has not reached the head); finger 2
    # is free and closing. Finger 0's prediction stops finger 0 only: finger 1 closes on
    # (holding it too left it at 2 counts and the head slipped, in the embedded cell)
    r = run()

    def x(seq: int, peak0: float, flex: tuple[float, float, float]) -> TactileSample:
        s = sample(seq, (peak0, 1.0, 0.0), flex=flex)
        c = np.zeros((3, 9), bool)
        c[0, :] = True
        c[1, 0] = True
        s.contact = c
        return s

    assert r.step(x(0, 30.0, (0.0, 0.0, 0.0))) == SET_VELOCITY
    assert r.step(x(1, 50.0, (0.02, 0.05, 0.05))) == SET_VELOCITY
    assert r.held == [True, False, False] and r.velocity[1] > 0.0 and r.velocity[2] > 0.0


def _f64(x: TactileSample, flex: tuple[float, float, float]) -> TactileSample:
    """The sample with float64 flex, as a backend may send it (validate checks shape and
    finiteness, not dtype): a move of exactly 1e-6 rad from 0 is then exactly 1e-6."""
    x.flex = np.asarray(flex, np.float64)
    return x


@pytest.mark.parametrize(("moved", "expected"), [
    (1e-6, NONE),          # exactly the tolerance: not closing; the rise margin: 48 + 45 = 93
    (2e-6, SET_VELOCITY),  # past it: closing, the free margin: 48 + 72 = 120, finger 0 held
])
def test_a_finger_not_touching_closes_only_past_a_micro_radian_a_sample(
        moved: float, expected: int) -> None:
    r = run()
    contact = np.zeros((3, 9), bool)
    contact[0, :] = True

    def s(seq: int, peak: float, flex1: float) -> TactileSample:
        x = _f64(sample(seq, (peak, 0, 0)), (0.0, flex1, 0.0))
        x.contact = contact
        return x

    assert r.step(s(0, 30.0, 0.0)) == SET_VELOCITY
    assert r.step(s(1, 48.0, moved)) == expected
    assert r.held == [expected == SET_VELOCITY, False, False]


@pytest.mark.parametrize(("moved", "expected"), [
    # its flex moved exactly 1e-6 rad: at rest, its stop has landed, so its rise 50 → 70 is
    # the free finger pushing the head into it: 70 + 2·20·2 = 150 ≥ 100 stops the hand
    (1e-6, STOP),
    # moved 2e-6 rad before its stop is due to land (3/32 s): still in flight, its rise was
    # foreseen when it was held, the close goes on
    (2e-6, NONE),
])
def test_a_held_finger_has_landed_once_it_moves_no_more_than_a_micro_radian(
        moved: float, expected: int) -> None:
    r = run()
    assert r.step(_f64(_per_finger(0, 30.0, 0.0, 0.0), (0.0, 0.0, 0.0))) == SET_VELOCITY
    # 30 → 50 while finger 1 closes free: finger 0 alone is held (50 + 2·20·2 = 130)
    assert r.step(_f64(_per_finger(1, 50.0, 0.0, 0.05), (0.0, 0.05, 0.0))) == SET_VELOCITY
    assert r.held == [True, False, False] and r.held_until[0] == 3 / 32
    assert r.step(_f64(_per_finger(2, 70.0, 0.0, 0.10), (moved, 0.10, 0.0))) == expected
    assert r.rested[0] == (expected == STOP)
    if expected == STOP:
        assert (r.reason, r.finger) == ("ceiling", 0)


@pytest.mark.parametrize(("rise", "expected"), [
    # 1/32 count a sample is 1 count/s: 99.921875 + 1.25 · 1 · 1/16 = 100, the ceiling exactly
    (1 / 32, STOP),
    # half that: 99.921875 + 0.0390625, under it
    (1 / 64, NONE),
])
def test_a_rise_of_one_count_a_second_is_foreseen(rise: float, expected: int) -> None:
    """Any rise is foreseen, however slow and however close to the ceiling it starts: the
    sim's and the ReFlex's counts are whole, but a TactileSample carries floats and the rule
    must not depend on a backend rounding them (threshold above the reading)."""
    cmd = CloseCommand(thresholds=np.full(3, 99.96875), ceiling=100.0, timeout=5.0)
    r = CloseRun(cmd, CFG, None, PERIOD, 0.0, math.inf)
    got = decisions(r, [sample(0, (99.921875 - rise, 0, 0)), sample(1, (99.921875, 0, 0))])
    assert got == [SET_VELOCITY, expected]
    if expected == STOP:
        assert (r.reason, r.finger, r.lookahead) == ("ceiling", 0, 1 / 16)


@pytest.mark.parametrize(("opened", "expected"), [
    (1e-6, NONE),  # exactly the tolerance: not giving way; the rise margin: 48 + 45 = 93
    (2e-6, STOP),  # past it: giving way, the free margin: 48 + 72 = 120 ≥ 100
])
def test_a_touching_finger_gives_way_only_past_a_micro_radian_a_sample(
        opened: float, expected: int) -> None:
    # every finger touches (contact flags) from the second sample on; finger 1 then opens
    r = run()
    assert r.step(_f64(sample(0, (30, 10, 10)), (0.0, opened, 0.0))) == SET_VELOCITY
    assert r.step(_f64(sample(1, (30, 10, 10)), (0.0, opened, 0.0))) == NONE
    assert r.phase == CLOSING and all(r.touched)
    assert r.step(_f64(sample(2, (48, 10, 10)), (0.0, 0.0, 0.0))) == expected
    if expected == STOP:
        assert (r.reason, r.finger) == ("ceiling", 0)
