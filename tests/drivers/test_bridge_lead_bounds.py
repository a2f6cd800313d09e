"""The threshold stop's lead (``CloseRun._lead_stop``) at its boundaries: the sample's age it
adds, a finger it skips while another leads, a finger exactly at the speed its slow-down is
taken to have landed at, a rise of a fraction of a count, the slow-down's share of the lead,
and two fingers tied.

Same time base as tests/drivers/test_bridge_lead.py (period 1/32 s, max sample age 1/32 s,
command lag 1/8 s, lead share 0.75: a lead of 3/32 s with no slow-down and no age given;
threshold 60): a finger whose significant pressure rises by r counts a sample is led by 3r
counts. Each case's stopping sample is worked out by hand in its comment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.core.errors import ConfigError
from drivers.messages import CloseCommand, TactileSample
from drivers.reflex.bridge import STOP, BridgeConfig, CloseRun
from tests.drivers.node_fakes import ScriptedHand
from tests.drivers.test_bridge import cmd, run_close

PERIOD = 1 / 32


def _run(deceleration: float = math.inf, final_speed: float = 0.3) -> CloseRun:
    cfg = BridgeConfig(max_sample_age=1 / 32, threshold_lead=0.75)
    cmd = CloseCommand(thresholds=np.full(3, 60.0), ceiling=100.0, timeout=5.0,
                       final_speed=final_speed)
    return CloseRun(cmd, cfg, None, PERIOD, 1 / 8, deceleration)


def _sample(seq: int, p: tuple[float, float, float], flex0: float = 0.0,
            touch: tuple[bool, bool, bool] = (True, True, True)) -> TactileSample:
    """One sensor per finger at ``p`` (its significant pressure); contact as ``touch`` says."""
    pr = np.zeros((3, 9), np.float32)
    c = np.zeros((3, 9), bool)
    for k in range(3):
        pr[k, 4] = p[k]
        c[k, :] = touch[k]
    return TactileSample(stamp=seq * PERIOD, seq=seq, pressure=pr, contact=c,
                         flex=np.array([flex0, 0.0, 0.0], np.float32), preshape=0.0)


def _first_stop(r: CloseRun, samples: list[TactileSample], age: float | None = None) -> int:
    for s in samples:
        if r.step(s, None if age is None else s.stamp + age) == STOP:
            return s.seq
    return -1


def _rising(per_sample: float, fingers: tuple[int, ...] = (0,), start: float = 0.0,
            n: int = 40, **kw: object) -> list[TactileSample]:
    out = []
    for i in range(n):
        p = [0.0, 0.0, 0.0]
        for k in fingers:
            p[k] = start + per_sample * i
        out.append(_sample(i, (p[0], p[1], p[2]), **kw))  # type: ignore[arg-type]
    return out


@pytest.mark.parametrize(("age", "stop_seq"), [
    (None, 17),  # 3 a sample, led by 9: 51 + 9 = 60 at seq 17
    # each sample 1/32 s old when decided (the oldest still decided on): led by 4/32 s, 12
    # counts, 48 + 12 = 60 at seq 16
    (1 / 32, 16),
    # a bridge clock 1/32 s behind the hand's stamps: no negative age, the lead stays 3/32 s
    (-1 / 32, 17),
])
def test_the_lead_adds_the_samples_age(age: float | None, stop_seq: int) -> None:
    r = _run()
    assert _first_stop(r, _rising(3.0), age) == stop_seq
    assert (r.reason, r.finger) == ("threshold", 0)


@pytest.mark.parametrize("touch0", [
    False,  # finger 0 free, closing at the close speed (no contact, no pressure)
    True,  # finger 0 touching, its slow-down not landed: 0.02 rad a sample, 0.64 rad/s
])
def test_a_finger_not_in_its_final_approach_is_skipped_and_the_next_one_leads(
        touch0: bool) -> None:
    # finger 0 is not led, and finger 1, in its final approach, is: 3 a sample, 51 + 9 = 60
    # at seq 17
    r = _run()
    samples = [_sample(i, (0.0, 3.0 * i, 0.0), flex0=0.02 * i, touch=(touch0, True, True))
               for i in range(40)]
    assert _first_stop(r, samples) == 17
    assert (r.reason, r.finger) == ("threshold", 1)


@pytest.mark.parametrize(("step", "stop_seq"), [
    # 3/256 rad a sample = 0.375 rad/s, exactly 1.25 × the final speed: its slow-down counts
    # as landed, led (seq 17)
    (3 / 256, 17),
    # a hair faster: not yet slowed, not led; the crossing sample, 60 at seq 20
    (3 / 256 + 1 / 4096, 20),
])
def test_the_slow_down_has_landed_at_exactly_one_and_a_quarter_final_speeds(
        step: float, stop_seq: int) -> None:
    r = _run()
    samples = [_sample(i, (3.0 * i, 0.0, 0.0), flex0=step * i) for i in range(40)]
    assert _first_stop(r, samples) == stop_seq


def test_a_rise_of_a_count_a_second_is_led_by_its_fraction_of_a_count() -> None:
    # 1/32 count a sample (1 count/s) from 59.75: led by 3/32 count, 59.90625 + 0.09375 = 60
    # exactly at seq 5; unled it would cross at seq 8
    r = _run()
    assert _first_stop(r, _rising(1 / 32, start=59.75, n=12)) == 5


@pytest.mark.parametrize(("deceleration", "stop_seq"), [
    # final speed 0.25 rad/s, 4 rad/s²: the slow-down adds 0.25 · 0.5/4 = 1/32 s, a lead of
    # 4/32 s (12 counts): 48 + 12 = 60 at seq 16
    (4.0, 16),
    (math.inf, 17),
])
def test_the_lead_adds_the_slow_down_of_the_final_speed(deceleration: float,
                                                        stop_seq: int) -> None:
    r = _run(deceleration, final_speed=0.25)
    assert r.final_speed == 0.25
    assert _first_stop(r, _rising(3.0)) == stop_seq


def test_fingers_tied_on_a_lead_stop_report_the_lowest_index() -> None:
    # fingers 1 and 2 rise alike: both led to 60 at seq 17; as in a crossing, the lowest
    r = _run()
    assert _first_stop(r, _rising(3.0, fingers=(1, 2))) == 17
    assert (r.reason, r.finger) == ("threshold", 1)


@pytest.mark.parametrize(("value", "ok"), [(1.0, True), (1.0 + 1 / 1024, False)])
def test_the_lead_share_may_be_the_whole_lag_and_no_more(value: float, ok: bool) -> None:
    """1 (the whole command lag) is the largest share; above it the error names its field."""
    if ok:
        assert BridgeConfig(threshold_lead=value).threshold_lead == value
        return
    with pytest.raises(ConfigError) as err:
        BridgeConfig(threshold_lead=value)
    assert err.value.context == {"field": "hand.node.threshold_lead"}


class _LateHand(ScriptedHand):
    command_lag = 0.1  # s: its stops land this late (the lead leads by 0.75 of it)


async def test_a_bridge_close_ended_by_a_lead_stop_reports_it_before_the_crossing() -> None:
    """Through the bridge loop (its log of the lead included): finger 0 touching from the
    start, its sensors rising 2 counts a sample; the close ends on a threshold stop led ahead,
    below the threshold, where the paper's rule alone would end it past it."""
    n = 60
    pressures = []
    for i in range(n):
        p = np.zeros((3, 9), np.float32)
        p[0, :] = 2.0 * i
        pressures.append(p)
    contact = [np.zeros((3, 9), bool) for _ in range(n)]
    for c in contact:
        c[0, :] = True
    for lead, led in ((0.75, True), (0.0, False)):
        hand = _LateHand(pressures, contact=contact)
        result, _, _ = await run_close(hand, cmd((40.0, 90.0, 90.0), 100.0, timeout=2.0),
                                       BridgeConfig(threshold_lead=lead))
        assert (result.reason, result.finger) == ("threshold", 0)
        assert (result.spt[0] < 40.0) == led, (lead, result.spt)


def _led(pressures: list[float], seqs: list[int] | None = None) -> int:
    """Finger 0 in its final approach with these significant pressures (sample i at seq
    ``seqs[i]``, stamped by it): the index of the sample the close stops in, or -1."""
    r = _run()
    for i, p in enumerate(pressures):
        seq = i if seqs is None else seqs[i]
        s = _sample(seq, (p, 0.0, 0.0))
        if r.step(s) == STOP:
            assert (r.reason, r.finger) == ("threshold", 0)
            return i
    return -1


def test_the_rise_of_a_sample_after_a_gap_is_spread_over_the_gap() -> None:
    # every other sample lost (seq 0, 2, 4, …), 6 counts between them: still 96 counts/s,
    # led by 9: 54 + 9 = 63 ≥ 60 at the 10th sample (seq 18); 48 + 9 = 57 at the 9th does not
    assert _led([6.0 * i for i in range(20)], [2 * i for i in range(20)]) == 9


def test_a_repeated_seq_counts_as_one_period() -> None:
    # 3 counts a sample, sample 16 repeating seq 15 (a burst's duplicate stamp): its rise is
    # one period's, 96/s like the others, and the stop is the steady one's: 51 + 9 = 60 at
    # sample 17
    seqs = [i if i <= 15 else i - 1 for i in range(30)]
    assert _led([3.0 * i for i in range(30)], seqs) == 17


def test_the_lead_forgets_a_rise_older_than_its_window() -> None:
    # a 10-count jump at sample 1 (a sensor entering the top 30 %), then 1 count a sample:
    # once the jump has left the last three rises the lead is 3 counts, 57 + 3 = 60 at sample
    # 48; a window that kept the jump (mean 104/s, 9.75 counts) would stop at 51, sample 42
    assert _led([0.0] + [10.0 + i for i in range(60)]) == 48


class _Progress:
    """Finger 0 pressing from the start (30 → 50 at sample 1: held on its own while finger 2
    still closes free), then at rest; finger 1 advancing ``step`` rad every 4 samples, finger
    2 blocked at 0.05 rad from sample 1 on. progress_step 1/64 rad, progress_time 1/8 s: a
    finger is blocked once its last progress is more than 1/16 + 1/8 = 6/32 s old."""

    cfg = BridgeConfig(max_sample_age=1 / 32, progress_step=1 / 64, progress_time=1 / 8)

    @classmethod
    def first_stop(cls, step: float) -> tuple[int, str]:
        r = CloseRun(CloseCommand(thresholds=np.full(3, 99.0), ceiling=100.0, timeout=1.0),
                     cls.cfg, None, PERIOD, 0.0, math.inf)
        for seq in range(40):
            p = np.zeros((3, 9), np.float32)
            p[0, 4] = 30.0 if seq == 0 else 50.0
            c = np.zeros((3, 9), bool)
            c[0, :] = True
            flex = (0.0 if seq == 0 else 0.02, (seq // 4) * step, 0.0 if seq == 0 else 0.05)
            s = TactileSample(stamp=seq * PERIOD, seq=seq, pressure=p, contact=c,
                              flex=np.asarray(flex, np.float32), preshape=0.0)
            if r.step(s) == STOP:
                return seq, r.reason
        return -1, ""


@pytest.mark.parametrize(("step", "stop"), [
    # exactly progress_step every 4 samples (1/8 s): progress each time, never 6/32 s old:
    # finger 1 closes on, the close runs to its 1 s timeout (sample 32)
    (1 / 64, (32, "timeout")),
    # a hair under it: only every second advance adds up to a step (samples 8, 16, …), so
    # the last progress is 8/32 s old at sample 15: blocked there (at sample 14 it is 6/32 s
    # old, not more), the close ends as a ceiling stop
    (15 / 1024, (15, "ceiling")),
])
def test_progress_is_an_advance_of_at_least_progress_step(step: float,
                                                          stop: tuple[int, str]) -> None:
    assert _Progress.first_stop(step) == stop
