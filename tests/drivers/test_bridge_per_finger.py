"""The per-finger stop's bookkeeping, on ``CloseRun`` directly, at its boundaries: when a held
finger's stop counts as landed, which finger the close's end names, the others still judged
while one is held, and a finger's travel into the head at exactly ``max_travel``.

Same time base as test_bridge_prediction.py (period 1/32 s, max sample age 1/32 s, no command
lag: a stop latency of exactly 1/16 s), so a sample lands exactly on a boundary when the test
says it does. Each case's expected decisions are worked out by hand in its comments from the
rules in drivers/reflex/bridge.py (a finger whose peak sensor rose by r counts over the last
sample is predicted to reach mx + margin · 32 r · look-ahead; margin 2 while a finger not yet
touching still closes, else 1.25)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.messages import CloseCommand, TactileSample
from drivers.reflex.bridge import NONE, SET_POSITION, SET_VELOCITY, STOP, BridgeConfig, CloseRun
from tests.drivers.test_bridge_prediction import CFG, PERIOD, sample


def touching(seq: int, peaks: tuple[float, float, float], flex: tuple[float, float, float],
             touch: tuple[bool, bool, bool], stamp: float | None = None) -> TactileSample:
    """A sample whose backend flags contact on the fingers ``touch`` names, none elsewhere."""
    x = sample(seq, peaks, flex=flex, stamp=stamp)
    x.contact = np.zeros((3, 9), bool)
    for k in range(3):
        x.contact[k, :] = touch[k]
    return x


ONLY0 = (True, False, False)


def held_alone(r: CloseRun) -> None:
    """Finger 0 pressing from the start, fingers 1 and 2 closing free: at sample 1 finger 0
    rises 30 → 50 (50 + 2·640·1/16 = 130 ≥ 100) and is held on its own at 1/32 s."""
    assert r.step(touching(0, (30.0, 0.0, 0.0), (0.0, 0.0, 0.0), ONLY0)) == SET_VELOCITY
    assert r.step(touching(1, (50.0, 0.0, 0.0), (0.02, 0.05, 0.05), ONLY0)) == SET_VELOCITY
    assert r.held == [True, False, False] and not r.stopped


def close_run(deceleration: float = math.inf, cfg: BridgeConfig = CFG,
              final_speed: float = 0.3, **kw: float) -> CloseRun:
    cmd = CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=5.0,
                       final_speed=final_speed, **kw)  # type: ignore[arg-type]
    return CloseRun(cmd, cfg, None, PERIOD, 0.0, deceleration)


# (deceleration rad/s², final speed rad/s, stamp of sample 3 in s, decision): finger 0, held
# at 1/32 s at the final speed v, has its stop landed by 1/32 + 1/16 + v·(v/2a per rad/s):
#   no deceleration limit: 3/32 s;  a = 16 rad/s², v = 0.5 rad/s: 1/32 + 1/16 + 0.5/32 = 7/64 s.
# Sample 3 has finger 0's flex still moving and its peak jumping 60 → 80: up to that time the
# rise was foreseen when it was held (NONE); after it the finger counts as at rest, its rise
# is the others pushing the head into it, 80 + 2·640·(1/16 + 0.32/32) ≥ 100: STOP.
LANDING = [
    (math.inf, 0.3, 3 / 32, NONE),
    (math.inf, 0.3, 3 / 32 + 1 / 1024, STOP),
    (16.0, 0.5, 7 / 64, NONE),
    (16.0, 0.5, 7 / 64 + 1 / 1024, STOP),
]


@pytest.mark.parametrize(("deceleration", "final_speed", "stamp", "expected"), LANDING)
def test_a_held_fingers_stop_lands_at_latency_plus_its_slow_down(
        deceleration: float, final_speed: float, stamp: float, expected: int) -> None:
    r = close_run(deceleration, final_speed=final_speed)
    held_alone(r)
    # sample 2, 1/16 s: within the landing either way; the flex moves, 50 → 60 foreseen
    assert r.step(touching(2, (60.0, 0.0, 0.0), (0.04, 0.10, 0.10), ONLY0)) == NONE
    got = r.step(touching(3, (80.0, 0.0, 0.0), (0.05, 0.15, 0.15), ONLY0, stamp=stamp))
    assert got == expected
    assert r.rested[0] == (expected == STOP)
    if expected == STOP:
        assert (r.reason, r.finger) == ("ceiling", 0)


def test_the_other_fingers_are_still_judged_while_one_is_held() -> None:
    """Finger 0 held, its stop not landed (skipped for this sample): finger 1, later in the
    same pass, touches and rises 0 → 40 while finger 2 rests untouched (no free finger: margin
    1.25): 40 + 1.25·1280·1/16 = 140 ≥ 100, a whole-hand stop, named by finger 1."""
    r = close_run()
    held_alone(r)
    s = touching(2, (60.0, 40.0, 0.0), (0.04, 0.10, 0.05), (True, True, False))
    assert r.step(s) == STOP
    assert (r.reason, r.finger) == ("ceiling", 1)


# flex of finger 2 at sample 4, after it touched at 0.25 rad (max_travel 0.125 rad here: both
# exact in float32), and the decision: it has pressed max_travel into the head → the close
# ends, named by the finger first held (0), not the one held since (1)
TRAVEL = [(0.375, STOP), (0.375 - 1 / 1024, NONE)]


@pytest.mark.parametrize(("flex2", "expected"), TRAVEL)
def test_the_close_ends_when_the_last_free_finger_has_pressed_max_travel(
        flex2: float, expected: int) -> None:
    cfg = BridgeConfig(max_sample_age=1 / 32, max_travel=0.125)
    r = close_run(cfg=cfg)
    held_alone(r)  # finger 0 held first
    # sample 2: finger 1 touches and rises 0 → 40 while finger 2 still closes free (margin 2):
    # 40 + 2·1280·1/16 = 200 ≥ 100 → finger 1 held too, finger 2 closes on
    s = touching(2, (60.0, 40.0, 0.0), (0.04, 0.10, 0.10), (True, True, False))
    assert r.step(s) == SET_VELOCITY
    assert r.held == [True, True, False] and r.velocity[2] > 0.0 and not r.stopped
    # sample 3: fingers 0 and 1 at rest; finger 2 touches at 0.25 rad, no pressure yet
    s = touching(3, (60.0, 40.0, 0.0), (0.04, 0.10, 0.25), (True, True, True))
    assert r.step(s) == SET_VELOCITY  # finger 2 drops to the final speed
    s = touching(4, (60.0, 40.0, 0.0), (0.04, 0.10, flex2), (True, True, True))
    assert r.step(s) == expected
    if expected == STOP:
        assert (r.reason, r.finger) == ("ceiling", 0)


def test_a_flex_only_precurl_before_any_sample_keeps_the_preshape_at_zero() -> None:
    """No sample yet: the hand's preshape is unknown and the pre-curl keeps it at 0 (the
    fingers' flex goes to flex_start); reached at preshape 0, the close starts."""
    r = close_run(flex_start=0.5)
    assert (r.target_flex, r.target_pre) == ((0.5, 0.5, 0.5), 0.0)
    assert r.step(sample(0, contact=False)) == SET_POSITION
    assert r.step(sample(1, flex=(0.5, 0.5, 0.5), contact=False)) == SET_VELOCITY


def test_a_free_finger_predicted_past_the_ceiling_with_the_others_held_stops_the_hand() -> None:
    """A hand 0.25 s late (stop latency 1/32 + 1/32 + 1/4 = 5/16 s): fingers 0 and 1 held one
    after the other while finger 2 still closes free; then finger 2, not yet touching (4.9
    counts, under the contact level 5), rises so fast that 4.9 + 2·(32·4.9)·5/16 = 102.9 ≥
    100. Held with the touching ones it leaves no finger closing: the whole hand stops, named
    by finger 2, whose prediction ended the close."""
    cmd = CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=5.0)
    r = CloseRun(cmd, CFG, None, PERIOD, 0.25, math.inf)
    assert r.latency == 5 / 16
    assert r.step(touching(0, (30.0, 0.0, 0.0), (0.0, 0.0, 0.0), ONLY0)) == SET_VELOCITY
    # finger 0: 30 → 40, 40 + 2·320·5/16 = 240 ≥ 100, held alone (1 and 2 close free)
    assert r.step(touching(1, (40.0, 0.0, 0.0), (0.02, 0.05, 0.05), ONLY0)) == SET_VELOCITY
    # finger 1 touches, 0 → 10: 10 + 2·320·5/16 = 210, held too; finger 2 closes on
    s = touching(2, (40.0, 10.0, 0.0), (0.02, 0.10, 0.10), (True, True, False))
    assert r.step(s) == SET_VELOCITY and r.held == [True, True, False]
    s = touching(3, (40.0, 10.0, 4.9), (0.02, 0.10, 0.15), (True, True, False))
    assert r.step(s) == STOP
    assert (r.reason, r.finger) == ("ceiling", 2) and r.held == [True, True, True]
    assert r.stop_sample is s
