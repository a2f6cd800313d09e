"""The monitor's checks fail when they must: each rule fed what the devices would publish, a
violation planted (fault, expected verdict tables); and the recordings read through the mcap
library's readers, a crashed writer's file included."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from cellctl.faults.monitor import (
    ArmSeen,
    HandSeen,
    Monitor,
    cycle_records,
    indexed_cycles,
    run_of,
)
from cellctl.recorder import Recorder
from cellctl.settings import RecorderSettings


def _mon() -> Monitor:
    return Monitor(None, "m1")  # type: ignore[arg-type]  # checks only: no session needed


def _hand(t: float, peak: float = 20.0, flex: float = 1.0, closing: bool = False,
          where: tuple[int, int] = (0, 0)) -> HandSeen:
    p = np.full((3, 9), 3.0)
    p[where] = peak
    return HandSeen(t, int(t * 40), p, np.full(3, flex), closing)


def _arm(t: float, x: float = 500.0, moving: bool = False) -> ArmSeen:
    return ArmSeen(t, int(t * 50), np.array([x, 0.0, 300.0]), moving, "")


@pytest.mark.parametrize(("planted", "ignore", "ok"), [
    (None, frozenset(), True),
    (100.0, frozenset(), True),  # at the ceiling: not above it
    (101.0, frozenset(), False),
    (127.0, frozenset({(1, 4)}), True),  # a sensor broken on purpose says nothing
    (127.0, frozenset({(1, 3)}), False),  # … but only that one
    (float("nan"), frozenset(), True),  # NaN is no reading (the NaN scenario asks the world)
])
def test_ceiling(planted: float | None, ignore: frozenset[tuple[int, int]], ok: bool) -> None:
    m = _mon()
    m.hand = [_hand(t / 10, closing=True) for t in range(20)]
    if planted is not None:
        m.hand.insert(7, _hand(0.75, planted, closing=True, where=(1, 4)))
    f = m.ceiling(0.0, 10.0, 100.0, ignore)
    assert f.ok is ok, f.detail
    outside = m.ceiling(5.0, 10.0, 100.0)  # a violation before the window does not count
    assert outside.ok


@pytest.mark.parametrize(("flex_before", "peak_before", "closing", "ok"), [
    (1.0, 20.0, True, False),  # closing: the bridge's close pressed past it
    (1.2, 20.0, False, False),  # opening while the peak rose: the fingers dragged a head
    (0.9, 20.0, False, False),  # still closing after a stop (deceleration)
    (1.0, 20.0, False, True),  # a grasp held still (a head settling): reported, not judged
    (1.2, 130.0, False, True),  # letting go of a squeezed head only relieves it
])
def test_ceiling_counts_samples_in_which_the_hand_pressed(
        flex_before: float, peak_before: float, closing: bool, ok: bool) -> None:
    m = _mon()
    m.hand = [_hand(0.0, flex=flex_before), _hand(0.1, peak_before, flex=flex_before),
              _hand(0.2, 127.0, flex=1.0, closing=closing)]
    f = m.ceiling(0.15, 1.0, 100.0)
    assert f.ok is ok, f.detail
    if ok:
        assert "held or letting go: peak 127" in f.detail


@pytest.mark.parametrize(("states", "reach", "ok"), [
    ([(0.0, 500, False), (0.5, 500, False), (1.0, 500.4, False)], True, True),
    ([(0.0, 500, False), (0.5, 503, False)], True, False),  # drifted 3 mm
    ([(0.0, 500, True), (0.5, 500, False)], True, False),  # still marked moving
    ([(0.0, 480, True), (0.3, 500, False), (0.9, 500, False)], False, True),  # ends its segment
    ([(0.0, 480, True), (0.3, 500, False), (0.9, 520, True)], False, False),  # then moves again
    ([(0.0, 480, True), (0.5, 490, True)], False, False),  # never rests
    ([], True, True),  # a silent arm (its driver gone): nothing to hold against it
])
def test_arm_at_rest(states: list[tuple[float, float, bool]], reach: bool, ok: bool) -> None:
    m = _mon()
    m.arm = [_arm(t, x, mv) for t, x, mv in states]
    assert m.arm_at_rest(0.0, 5.0, reach=reach).ok is ok


@pytest.mark.parametrize(("flex", "closing", "ok"), [
    ([1.0, 1.0, 1.02], [False] * 3, True),
    ([1.0, 1.1, 1.2], [False] * 3, False),  # closes further
    ([1.0, 0.6, 0.2], [False] * 3, False),  # opens: a held head dropped
    ([1.0, 1.0, 1.0], [False, True, False], False),  # says it is closing
])
def test_hand_holds(flex: list[float], closing: list[bool], ok: bool) -> None:
    m = _mon()
    m.hand = [_hand(i * 0.1, flex=f, closing=c) for i, (f, c) in enumerate(zip(flex, closing,
                                                                            strict=True))]
    assert m.hand_holds(0.0, 5.0).ok is ok


def _record(tmp: Path, cycles: int, flush_last: bool = True) -> Recorder:
    rec = Recorder(tmp, RecorderSettings(), cell_id="m1", run_id="20261201T000000Z")
    rec.open()
    for n in range(1, cycles + 1):
        rec.log("info", f"cycle {n}")
        rec.cycle({"cycle": n, "outcome": "success", "fault": ""})
        if n < cycles or flush_last:
            rec.flush_cycle()
    return rec


def test_records_of_a_closed_run_through_the_indexed_reader(tmp_path: Path) -> None:
    rec = _record(tmp_path, 3)
    rec.close()
    (path,) = rec.files
    assert run_of(path) == "20261201T000000Z"
    assert sorted(cycle_records(tmp_path, "20261201T000000Z")) == [1, 2, 3]
    got = indexed_cycles(path)
    assert got is not None and [c["cycle"] for c in got] == [1, 2, 3]
    assert cycle_records(tmp_path, "20261202T000000Z") == {}  # another run's files apart


def test_records_of_a_crashed_writer(tmp_path: Path) -> None:
    """A file torn mid-chunk (the writer killed): the stream reader still yields every flushed
    cycle; the indexed reader refuses the file until it is salvaged."""
    rec = _record(tmp_path, 3, flush_last=False)
    path = rec.path
    assert path is not None
    data = path.read_bytes()
    torn = tmp_path / "torn" / path.name
    torn.parent.mkdir()
    torn.write_bytes(data + os.urandom(200))
    rec.close()
    assert sorted(cycle_records(torn.parent, run_of(torn))) == [1, 2]
    assert indexed_cycles(torn) is None


def test_a_record_without_its_cycle_number_is_not_counted(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, RecorderSettings(), cell_id="m1", run_id="20261201T000000Z")
    rec.open()
    rec.cycle(json.loads('{"outcome": "success"}'))
    rec.flush_cycle()
    rec.close()
    assert cycle_records(tmp_path, "20261201T000000Z") == {}
