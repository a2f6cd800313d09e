"""The threshold stop leading by the hand's stop latency (``BridgeConfig.threshold_lead``,
``CloseRun._lead_stop``): on a late hand the pressure runs on after a stop sent in the
crossing sample (8.6 counts median, 21 at most, through the embedded cell 50–100 ms late),
and the held grip bruised by its dose in the carry; a stop sent when the pressure, rising as
it has, would meet the threshold by the time the stop lands settles on it.

Times are binary fractions: period 1/32 s, max sample age 1/32 s, command lag 1/8 s, lead
share 0.75 → a lead of 3/32 s (no slow-down, no sample age given): a finger whose significant
pressure rises by r counts a sample is led by 3r counts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.core.errors import ConfigError
from drivers.messages import CloseCommand, TactileSample
from drivers.reflex.bridge import NONE, SET_VELOCITY, STOP, BridgeConfig, CloseRun

PERIOD = 1 / 32


def _run(lead: float, thr: float = 60.0) -> CloseRun:
    cfg = BridgeConfig(max_sample_age=1 / 32, threshold_lead=lead)
    return CloseRun(CloseCommand(thresholds=np.full(3, thr), ceiling=100.0, timeout=5.0), cfg,
                    None, PERIOD, 1 / 8, math.inf)


def _sample(seq: int, p0: float, flex0: float = 0.0, contact: bool = True) -> TactileSample:
    p = np.zeros((3, 9), np.float32)
    p[0, 4] = p0
    return TactileSample(stamp=seq * PERIOD, seq=seq, pressure=p,
                         contact=np.full((3, 9), contact), flex=np.array([flex0, 0.0, 0.0],
                                                                         np.float32),
                         preshape=0.0)


def _first_stop(r: CloseRun, peaks: list[float]) -> int:
    for seq, p in enumerate(peaks):
        if r.step(_sample(seq, p)) == STOP:
            return seq
    return -1


@pytest.mark.parametrize(("lead", "stop_seq", "why"), [
    # finger 0 in its final approach (touching from the start), 3 counts a sample (96/s): led
    # by 0.75 · 1/8 s = 3/32 s, 9 counts; 51 + 9 = 60 meets the threshold at seq 17 (48 + 9
    # = 57 at seq 16 does not); the ceiling's prediction (1.25 · 96 · 3/16 = 22.5 ahead)
    # never fires below 77.5
    (0.75, 17, "led: settles on the threshold"),
    # the paper's rule alone (the default): in the crossing sample, 60 at seq 20
    (0.0, 20, "the crossing sample"),
    # the whole command lag: 12 counts ahead, 48 + 12 = 60 at seq 16
    (1.0, 16, "led by the whole lag"),
])
def test_the_threshold_stop_leads_by_its_share_of_the_lag(lead: float, stop_seq: int,
                                                          why: str) -> None:
    r = _run(lead)
    assert _first_stop(r, [3.0 * i for i in range(40)]) == stop_seq, why
    assert (r.reason, r.finger) == ("threshold", 0)


def test_a_first_touch_is_not_led_by_the_fast_approach() -> None:
    # finger 0 free at the start (no contact, nothing pressed): its first touch jumps 0 → 8
    # in one sample (256/s: 8 + 24 = 32 led, past the threshold 30): the slow-down sent on
    # that sample is about to end that rise, so no lead stop
    r = _run(0.75, thr=30.0)
    assert r.step(_sample(0, 0.0, contact=False)) == SET_VELOCITY
    assert r.fast[0]
    assert r.step(_sample(1, 8.0, flex0=0.01, contact=False)) == SET_VELOCITY
    assert not r.stopped and not r.fast[0]  # slowed to the final approach instead
    # the slow-down has not landed yet (the flex still moves faster than 1.25 × the final
    # speed): no lead either (led, 14 + 224 · 3/32 = 35 would pass 30)
    fast_step = 1.25 * r.final_speed * PERIOD + 0.001
    assert r.step(_sample(2, 14.0, flex0=0.01 + fast_step, contact=False)) == NONE
    assert not r.stopped
    # once it has landed (the flex moves at the final speed), the same rise is led: a stop
    slow_step = r.final_speed * PERIOD
    assert r.step(_sample(3, 20.0, flex0=0.01 + fast_step + slow_step, contact=False)) == STOP
    assert (r.reason, r.finger) == ("threshold", 0) and r.spt[0] < 30.0


def test_a_falling_or_flat_pressure_is_never_led() -> None:
    r = _run(1.0)
    assert _first_stop(r, [59.0, 58.0, 58.0, 59.0, 59.0, 58.5, 57.0]) == -1


@pytest.mark.parametrize("value", [-0.1, 1.5, float("inf")])
def test_the_lead_share_is_checked(value: float) -> None:
    with pytest.raises(ConfigError, match=r"hand\.node\.threshold_lead"):
        BridgeConfig(threshold_lead=value)
