"""The supervisor's second line and its frozen-stream watchdog, sample by sample.

Boundaries matter here as at the edge: integer counts put a sensor exactly at the ceiling and a
finger exactly at its threshold + grace; the edge gets the sample it crosses in, a second
consecutive crossing sample still marked closing trips the line."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from cellctl.core.clock import FakeClock
from cellctl.core.errors import DeviceTimeout, WireError
from cellctl.supervisor import SecondLineWatch
from cellctl.supervisor.tactile import TactileMonitor
from drivers.reflex.tactile import significant_pressure
from tests.cellctl.supervisor_fakes import FakeInbox, Tactile

THR = [30.0, 50.0, 30.0]


def sample(peak: float = 0.0, spt_finger: int = 0, closing: bool = True) -> Tactile:
    p = np.zeros((3, 9), np.float32)
    p[spt_finger, 0] = peak
    return Tactile(0.0, 1, p, np.zeros(3), closing=closing)


def spt(values: tuple[float, float, float]) -> np.ndarray:
    return np.asarray(values, float)


# (two samples' (peak sensor, spt) while closing, expected reason fragment or "" = no trip)
CASES = [
    pytest.param((100.0, (0, 0, 0)), (100.0, (0, 0, 0)), "ceiling 100", id="peak-at-ceiling"),
    pytest.param((99.0, (0, 0, 0)), (99.0, (0, 0, 0)), "", id="peak-under-ceiling"),
    pytest.param((0.0, (38, 0, 0)), (0.0, (38, 0, 0)), "", id="spt-at-threshold+grace"),
    pytest.param((0.0, (38.5, 0, 0)), (0.0, (38.5, 0, 0)), "finger 1", id="spt-past"),
    # each finger against its own threshold: finger 2's is 50
    pytest.param((0.0, (0, 57.9, 0)), (0.0, (0, 57.9, 0)), "", id="own-threshold-under"),
    pytest.param((0.0, (0, 58.5, 0)), (0.0, (0, 58.5, 0)), "finger 2", id="own-threshold-past"),
    pytest.param((0.0, (0, 0, 45)), (0.0, (0, 0, 45)), "finger 3", id="third-finger"),
    # the finger furthest past is named
    pytest.param((0.0, (39, 0, 45)), (0.0, (39, 0, 45)), "finger 3", id="furthest"),
    # one crossing sample is the edge's own (it stops in it): no trip
    pytest.param((100.0, (0, 0, 0)), (0.0, (0, 0, 0)), "", id="one-crossing-only"),
]


@pytest.mark.parametrize(("first", "second", "expected"), CASES)
def test_second_line_trips_on_the_second_crossing_sample(
        first: tuple[float, Any], second: tuple[float, Any], expected: str) -> None:
    w = SecondLineWatch(THR, ceiling=100.0, grace=8.0)
    assert w.check(sample(first[0]), spt(first[1])) == ""
    got = w.check(sample(second[0]), spt(second[1]))
    if expected:
        assert expected in got and w.tripped == got
    else:
        assert got == "" and w.tripped == ""


def test_the_count_restarts_after_a_quiet_or_a_stopped_sample() -> None:
    w = SecondLineWatch(THR, ceiling=100.0, grace=8.0)
    hot, cool = (sample(100.0), spt((0, 0, 0))), (sample(0.0), spt((0, 0, 0)))
    stopped = (sample(100.0, closing=False), spt((0, 0, 0)))
    for pattern in ([hot, cool, hot], [hot, stopped, hot]):
        w = SecondLineWatch(THR, ceiling=100.0, grace=8.0)
        assert [w.check(*x) for x in pattern] == ["", "", ""] and w.over == 1
    w = SecondLineWatch(THR, ceiling=100.0, grace=8.0)
    assert [bool(w.check(*x)) for x in (hot, hot)] == [False, True]
    # once tripped it reports nothing new (the monitor acts once) and stays tripped
    assert w.check(*hot) == "" and "ceiling" in w.tripped


def test_the_reason_names_the_numbers() -> None:
    w = SecondLineWatch(THR, ceiling=100.0, grace=8.0)
    w.check(sample(), spt((0, 61.25, 0)))
    assert w.check(sample(), spt((0, 61.25, 0))) == (
        "finger 2 significant pressure 61.2 passed its threshold 50.0 + 8 grace while still "
        "closing")
    w = SecondLineWatch(THR, ceiling=80.0, grace=8.0)
    w.check(sample(93.0), spt((0, 0, 0)))
    assert w.check(sample(93.0), spt((0, 0, 0))) == "a sensor read 93 >= ceiling 80 while closing"


class Hand:
    """What the monitor reads: an inbox of raw samples and a decoder that may refuse one."""

    def __init__(self) -> None:
        self.inbox = FakeInbox()

    def tactile(self) -> FakeInbox:
        return self.inbox

    @staticmethod
    def decode(raw: Any) -> Any:
        if raw == "garbage":
            raise WireError("not a TactileSample")
        return raw


async def _drain() -> None:
    for _ in range(10):
        await asyncio.sleep(0)


async def test_the_monitor_records_every_sample_and_trips_once() -> None:
    hand, clock = Hand(), FakeClock(5.0)
    trips: list[str] = []
    recorded: list[tuple[Any, Any]] = []

    async def on_trip(reason: str) -> None:
        trips.append(reason)

    mon = TactileMonitor(hand, clock, 0.5, on_trip, record=lambda s, p: recorded.append((s, p)))
    assert (mon.last, mon.last_at, mon.bad, mon.watch) == (None, float("-inf"), 0, None)
    task = asyncio.create_task(mon.run())
    hand.inbox.queue.put_nowait(sample(10.0))
    hand.inbox.queue.put_nowait("garbage")
    hand.inbox.queue.put_nowait("garbage")
    await _drain()
    assert mon.bad == 2 and len(recorded) == 1 and mon.last_at == 5.0
    assert mon.last is recorded[0][0]
    await clock.advance(1.0)
    hand.inbox.queue.put_nowait(sample(11.0))  # a bad sample does not end the reader
    await _drain()
    assert len(recorded) == 2 and mon.last_at == 6.0 and float(mon.last.pressure.max()) == 11.0
    np.testing.assert_array_equal(recorded[0][1], significant_pressure(recorded[0][0].pressure))
    with mon.watching(THR, 100.0, 8.0):
        assert mon.watch is not None
        for _ in range(4):
            hand.inbox.queue.put_nowait(sample(120.0))
        await _drain()
    assert mon.watch is None
    assert len(trips) == 1 and "ceiling" in trips[0]
    assert len(recorded) == 6 and mon.last is recorded[-1][0]
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert hand.inbox.undeclared


async def test_the_watch_is_disarmed_even_when_the_close_raises() -> None:
    async def on_trip(reason: str) -> None:
        pass

    mon = TactileMonitor(Hand(), FakeClock(), 0.5, on_trip)
    with pytest.raises(RuntimeError), mon.watching(THR, 100.0, 8.0):
        raise RuntimeError("close failed")
    assert mon.watch is None


@pytest.mark.parametrize(("quiet", "raises"), [(0.45, False), (0.7, True)])
async def test_staleness_trips_after_stale_after_without_a_sample(quiet: float,
                                                                  raises: bool) -> None:
    async def on_trip(reason: str) -> None:
        pass

    clock = FakeClock(10.0)
    mon = TactileMonitor(Hand(), clock, 0.5, on_trip)
    mon.last_at = 4.0  # long ago: the watch counts from the close's start (since) at the earliest
    watch = asyncio.create_task(mon.staleness(since=10.0))
    await clock.advance(quiet, step=0.05)
    await _drain()
    assert watch.done() == raises
    if raises:
        with pytest.raises(DeviceTimeout, match=r"no tactile sample for 0\.62 s") as err:
            await watch
        assert err.value.context.get("device") == "hand"
    else:
        mon.last_at = clock.now()  # a sample arrives: the count starts again
        await clock.advance(0.45, step=0.05)
        await _drain()
        assert not watch.done()
        await clock.advance(0.2, step=0.05)
        await _drain()
        assert watch.done()
        with pytest.raises(DeviceTimeout):
            await watch
