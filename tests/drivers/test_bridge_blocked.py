"""A close whose touching fingers were held ends once the fingers closing on make no more
progress toward the head (``CloseRun.step``; docs/experiment.md, "missed").

Times are binary fractions as in test_bridge_prediction.py: period 1/32 s, max sample age
1/32 s, no command lag, so the stop latency is exactly 1/16 s and a finger is blocked once its
flex has not advanced by ``progress_step`` (0.01 rad) for 1/16 + 0.1 s."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from cellctl.core.errors import ConfigError
from drivers.messages import CloseCommand, TactileSample
from drivers.reflex.bridge import SET_VELOCITY, STOP, BridgeConfig, CloseRun

PERIOD = 1 / 32
CFG = BridgeConfig(max_sample_age=1 / 32)


def _sample(seq: int, peaks: tuple[float, float, float],
            flex: tuple[float, float, float]) -> TactileSample:
    p = np.zeros((3, 9), np.float32)
    for k in range(3):
        p[k, 4] = peaks[k]
    contact = np.zeros((3, 9), bool)
    contact[0, :] = True  # finger 0 presses from the start
    return TactileSample(stamp=seq * PERIOD, seq=seq, pressure=p, contact=contact,
                         flex=np.asarray(flex, np.float32), preshape=0.0)


def _close(f1: list[float], f2: list[float], p1: list[float] | None = None,
           peak0: tuple[float, float] = (30.0, 50.0)) -> tuple[CloseRun, int, int]:
    """Finger 0 presses 30 → 50 at once: predicted past the ceiling while fingers 1 and 2
    still close free (50 + 2·20·2 = 130), so it is held; then it rests at 50. Fingers 1
    and 2 follow the flex lists (and finger 1 the pressures ``p1``), the last value held.
    Returns the run, the action of the last sample stepped and its seq."""
    r = CloseRun(CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=5.0), CFG,
                 None, PERIOD, 0.0, math.inf)
    n = 160  # 5 s: the close's timeout
    act = 0
    for seq in range(n + 1):
        a = f1[min(seq, len(f1) - 1)]
        b = f2[min(seq, len(f2) - 1)]
        q = 0.0 if p1 is None else p1[min(seq, len(p1) - 1)]
        peak = peak0[0] if seq == 0 else peak0[1]
        act = r.step(_sample(seq, (peak, q, 0.0), (min(seq, 1) * 0.02, a, b)))
        if seq == 1 and peak0[1] >= 50.0:
            assert r.held == [True, False, False] and not r.stopped, "finger 0 is held"
        if act == STOP:
            return r, act, seq
    return r, act, n


def _ramp(to: float, per: float, n: int = 200) -> list[float]:
    return [min(to, per * i) for i in range(n)]


@pytest.mark.parametrize(("f1", "f2", "p1", "stop_seq", "reason"), [
    # finger 1 blocked at 0.20 rad from seq 4 (0.125 s) on, finger 2 likewise at 0.25 from
    # seq 5: the last progress is at 0.15625 s, blocked once a sample is more than 1/16 + 0.1
    # s after it: seq 11 (0.34375 s; seq 10 is 0.3125 − 0.1625 = 0.15 < 0.15625, not yet)
    (_ramp(0.20, 0.05), _ramp(0.25, 0.05), None, 11, "ceiling"),
    # the same with finger 2 at the end of its travel (2.8 rad, reached at seq 56)
    (_ramp(0.20, 0.05), _ramp(2.8, 0.05), None, 62, "ceiling"),
    # finger 1 has touched (12 counts from seq 4) and stalls on the head's flank short of
    # max_travel into it (0.22 − 0.15 < 0.1); finger 2 creeps on at 0.005 rad a sample (0.01
    # every 2 samples, 0.16 rad/s): progress, so the close goes on while it may yet reach the
    # head (its travel's end, 2.8 rad, would come at seq 560, past the timeout)
    (_ramp(0.22, 0.05), _ramp(2.8, 0.005, 600), [0, 0, 0, 0] + [12.0] * 200, 160, "timeout"),
    # finger 1 touched and stalled, finger 2 blocked too: both stopped advancing at seq 5
    # (0.25 rad): seq 11
    (_ramp(0.22, 0.05), _ramp(0.25, 0.05), [0, 0, 0, 0] + [12.0] * 200, 11, "ceiling"),
])
def test_a_close_ends_when_the_fingers_closing_on_are_blocked(
        f1: list[float], f2: list[float], p1: list[float] | None, stop_seq: int,
        reason: str) -> None:
    r, act, seq = _close(f1, f2, p1)
    assert act == STOP and (seq, r.reason) == (stop_seq, reason)
    if reason == "ceiling":
        assert r.finger == 0  # the finger whose prediction held the pressing ones


def test_a_close_with_no_finger_held_still_times_out_when_a_finger_is_blocked() -> None:
    # finger 0 presses gently (30 → 31: no prediction, no hold): every finger closes on and a
    # blocked one is a plain miss, as before: the timeout
    r, act, seq = _close(_ramp(0.20, 0.05), _ramp(0.25, 0.05), peak0=(30.0, 31.0))
    assert r.held == [False, False, False]
    assert act == STOP and (seq, r.reason) == (160, "timeout")


def test_the_fingers_closing_on_keep_their_speed_after_the_hold() -> None:
    r = CloseRun(CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=5.0), CFG,
                 None, PERIOD, 0.0, math.inf)
    assert r.step(_sample(0, (30.0, 0.0, 0.0), (0.0, 0.0, 0.0))) == SET_VELOCITY
    assert r.step(_sample(1, (50.0, 0.0, 0.0), (0.02, 0.05, 0.05))) == SET_VELOCITY
    assert r.velocity[0] == 0.0 and r.velocity[1] > 0.0 and r.velocity[2] > 0.0


@pytest.mark.parametrize(("kw", "field"), [
    ({"progress_step": 0.0}, "progress_step"), ({"progress_time": -1.0}, "progress_time"),
    ({"progress_time": float("nan")}, "progress_time")])
def test_the_progress_settings_are_checked(kw: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError, match=rf"hand\.node\.{field}"):
        BridgeConfig(**kw)
