"""The grip guard while holding: from the end of a successful close until the release opens
the hand, a sensor at or over the ceiling for 2 consecutive samples eases the fingers over it
open by a step, up to a bounded total; still over after it, the cell faults.

Sample by sample on :class:`HoldGuard` (a table of streams and the events they must give),
then in the supervisor against the fake devices (the ease sent, logged once each way, the
fault with the arm stopped, disarmed by the release, an abort or a fault), on the fake clock.
The end-to-end test on the simulated cell is tests/cellctl/test_hold_guard_sim.py."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.clock import FakeClock
from cellctl.core.errors import ConfigError
from cellctl.settings import SupervisorSettings
from cellctl.supervisor import HoldGuard, Supervisor
from cellctl.supervisor.tactile import TactileMonitor
from tests.cellctl.supervisor_fakes import Rig, Tactile
from tests.cellctl.test_tactile_watch import Hand

CEILING, STEP, LIMIT, SETTLE = 100.0, 0.05, 0.2, 6  # the table's own, not the defaults


def sample(peak: float, finger: int = 0, others: float = 10.0) -> Tactile:
    p = np.full((3, 9), others, np.float32)
    p[finger, 4] = peak
    return Tactile(0.0, 1, p, np.ones(3, np.float32), closing=False)


def guard() -> HoldGuard:
    return HoldGuard(CEILING, STEP, LIMIT, debounce=2, settle=SETTLE)


def run(peaks: list[float], land: bool = True) -> tuple[HoldGuard, list[tuple[int, str]]]:
    """Feed finger 1's peaks; every relief is acknowledged at once when ``land``."""
    g, seen = guard(), []
    for i, v in enumerate(peaks):
        for ev in g.check(sample(v)):
            seen.append((i, ev.kind))
            if ev.kind == "relieve" and land:
                g.landed()
    return g, seen


# (finger 1's peak per sample, expected (sample index, event) list)
STREAMS = [
    pytest.param([99.0] * 20, [], id="under-the-ceiling"),
    pytest.param([99.0, 100.0, 99.0, 127.0, 99.0], [], id="one-sample-over-debounced"),
    pytest.param([50.0, 100.0, 101.0], [(2, "over"), (2, "relieve")], id="two-over-one-relief"),
    # each relief is given SETTLE samples to land before the next; 4 × 0.05 rad, then the fault
    pytest.param([120.0] * 40, [(1, "over"), (1, "relieve"), (7, "relieve"), (13, "relieve"),
                                (19, "relieve"), (25, "fault")], id="stays-over-steps-then-fault"),
    # back under is reported once, after as many samples under as it took to go over
    pytest.param([120.0, 120.0] + [80.0] * 8 + [120.0, 80.0],
                 [(1, "over"), (1, "relieve"), (3, "under")], id="returns-under-logged-once"),
    # a sensor hovering at the ceiling: over, then one sample under and over again is not news
    pytest.param([120.0, 120.0, 99.0, 100.0, 99.0, 100.0, 99.0, 98.0, 97.0],
                 [(1, "over"), (1, "relieve"), (7, "under")], id="hovering-reported-once"),
    # over again after coming back under: logged again; the next step waits out the settle
    pytest.param([120.0, 120.0, 80.0, 80.0, 120.0, 120.0, 120.0, 120.0],
                 [(1, "over"), (1, "relieve"), (3, "under"), (5, "over"), (7, "relieve")],
                 id="over-again-after-under"),
]


@pytest.mark.parametrize(("peaks", "expected"), STREAMS)
def test_the_guard_on_a_stream(peaks: list[float], expected: list[tuple[int, str]]) -> None:
    _, seen = run(peaks)
    assert seen == expected


def test_an_unacknowledged_relief_is_never_followed_by_another() -> None:
    g, seen = run([120.0] * 30, land=False)
    assert seen == [(1, "over"), (1, "relieve")] and g.pending and g.steps == 1


def test_the_relief_eases_only_the_fingers_over_and_the_total_is_bounded() -> None:
    g = guard()
    p = np.full((3, 9), 10.0, np.float32)
    p[1, 2], p[2, 7] = 104.0, 100.0  # fingers 2 and 3 at or over, finger 1 not
    s = Tactile(0.0, 1, p, np.ones(3, np.float32))
    assert g.check(s) == []
    over, relieve = g.check(s)
    assert (over.kind, over.finger, over.sensor, over.value) == ("over", 1, 2, 104.0)
    assert relieve.ease == [0.0, STEP, STEP]
    eased = np.array(relieve.ease)
    g.landed()
    for _ in range(200):
        for ev in g.check(s):
            if ev.kind == "relieve":
                assert ev.ease is not None
                eased += ev.ease
                g.landed()
    assert eased.tolist() == pytest.approx([0.0, LIMIT, LIMIT]) and g.tripped
    # the hottest exhausted finger is named, with its sensor and value
    assert g.tripped == ("finger 2 sensor 3 read 104 >= ceiling 100 while holding, after "
                         "opening it by 0.20 rad")
    assert g.check(s) == []  # tripped: it reports nothing more (the supervisor acts once)


def test_a_step_that_does_not_divide_the_total_is_cut_to_fit() -> None:
    g = HoldGuard(CEILING, 0.15, 0.2, settle=0)
    eases = []
    for _ in range(10):
        for ev in g.check(sample(120.0)):
            if ev.kind == "relieve":
                eases.append(ev.ease[0] if ev.ease else None)
                g.landed()
    assert eases == pytest.approx([0.15, 0.05]) and "0.20 rad" in g.tripped


@pytest.mark.parametrize(("field", "value", "says"), [
    ("hold_relief_step", 0.0, "positive"),
    ("hold_relief_max", float("nan"), "positive"),
    ("hold_relief_step", 0.3, "larger than hold_relief_max"),
    ("hold_relief_max", 1.5, "at most 1.0"),
    ("hold_debounce", 0, "integer >= 1"),
    ("hold_debounce", 2.0, "integer >= 1"),
    ("hold_relief_settle", -1, "integer >= 0"),
])
def test_the_settings_are_validated_naming_the_field(field: str, value: Any, says: str) -> None:
    with pytest.raises(ConfigError, match=says) as err:
        SupervisorSettings(**{field: value})
    assert err.value.field == field


# ------------------------------------------------------------------ the monitor


async def _drain() -> None:
    for _ in range(10):
        await asyncio.sleep(0)


async def test_the_monitor_hands_events_only_while_the_guard_is_armed() -> None:
    hand, events = Hand(), []

    async def on_trip(reason: str) -> None:
        raise AssertionError("the second line is not armed")

    mon = TactileMonitor(hand, FakeClock(), 0.5, on_trip, on_hold=events.append)
    task = asyncio.create_task(mon.run())
    for _ in range(5):
        hand.inbox.queue.put_nowait(sample(127.0))  # not holding: nothing
    await _drain()
    assert events == []
    mon.hold = guard()
    for _ in range(2):
        hand.inbox.queue.put_nowait(sample(127.0))
    await _drain()
    assert [e.kind for e in events] == ["over", "relieve"]
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)


# ------------------------------------------------------------------ in the supervisor

DEFAULT = SupervisorSettings()  # the supervisor tests run the shipped step and total
LIFT_MOVE = 3  # the cycle's moves: home, pre-grasp, down to p, lift (then carry, release…)


async def _held(rig: Rig, sup: Supervisor) -> None:
    """Start one cycle and wait until it holds the head in lift (the lift move hangs)."""
    rig.gate.hang["move"] = LIFT_MOVE
    await sup.start(cycles=1)
    await aio.wait_for(rig.gate.entered.wait(), 5)
    assert sup.state == "lift" and sup.tactile.hold is not None


def _events(sup: Supervisor) -> list[tuple[str, dict[str, Any]]]:
    seen: list[tuple[str, dict[str, Any]]] = []
    emit = sup.emit

    def spy(level: str, event: str, **kw: Any) -> None:
        seen.append((event, kw))
        emit(level, event, **kw)
    sup.emit = spy  # type: ignore[method-assign]
    return seen


@pytest.fixture
async def cell() -> Any:
    rig = Rig()
    sup = Supervisor(rig.config, None, rig.policy, clock=FakeClock(), **rig.kwargs())
    async with sup:
        rig.presence.all()
        await _drain()
        yield rig, sup


async def test_a_squeeze_while_held_is_eased_and_logged_once_each_way(cell: Any) -> None:
    rig, sup = cell
    seen = _events(sup)
    cycles: list[dict[str, Any]] = []
    sup.event_hooks.append(lambda e: cycles.append(e) if e["kind"] == "cycle" else None)
    await _held(rig, sup)
    for level in (120.0, 120.0, 120.0, 80.0, 80.0, 60.0):
        rig.hand.publish(level, closing=False)
    await _drain()
    assert rig.hand.eases == [[DEFAULT.hold_relief_step] * 3]  # the fake presses every finger
    kinds = [e for e, _ in seen if e.startswith("grip_")]
    assert kinds == ["grip_over_ceiling", "grip_relieved"]
    over = dict(seen)["grip_over_ceiling"]
    assert (over["finger"], over["value"], over["ceiling"]) == (1, 120.0, 100.0)
    rig.gate.release.set()
    assert await sup.wait_resting(5) == "idle"
    assert sup.status()["hold_reliefs"] == 1 and sup.successes == 1
    assert cycles[-1]["hold_reliefs"] == 1 and cycles[-1]["hold_peak"] == 120.0
    assert sup.tactile.hold is None  # the release disarmed it


async def test_a_squeeze_that_does_not_yield_faults_with_the_arm_stopped(cell: Any) -> None:
    rig, sup = cell
    await _held(rig, sup)
    for _ in range(60):
        rig.hand.publish(127.0, closing=False)
        await _drain()
    assert await sup.wait_resting(5) == "fault"
    steps = round(DEFAULT.hold_relief_max / DEFAULT.hold_relief_step)
    assert len(rig.hand.eases) == steps and np.sum(rig.hand.eases, axis=0) == pytest.approx(
        [DEFAULT.hold_relief_max] * 3)
    f = sup.last_fault
    assert f is not None and f["error"] == "GraspError" and f["state"] == "lift"
    assert (f["finger"], f["value"], f["held_state"]) == (1, 127.0, "lift")
    assert "while holding" in f["message"] and "Take the head out" in f["message"]
    assert rig.arm.stops >= 1 and rig.hand.stops >= 1 and rig.hand.opens == 1  # homing only
    assert sup.tactile.hold is None


async def test_not_armed_outside_holding(cell: Any) -> None:
    rig, sup = cell
    await sup.start(cycles=2)
    assert await sup.wait_resting(5) == "idle"
    assert sup.tactile.hold is None
    for _ in range(10):  # a squeeze with nothing held (after the release): nothing is eased
        rig.hand.publish(127.0, closing=False)
    await _drain()
    assert rig.hand.eases == [] and sup.state == "idle"


async def test_a_missed_close_does_not_arm_the_guard(cell: Any) -> None:
    rig, sup = cell
    rig.hand.close_reason = "timeout"
    armed: list[bool] = []
    sup.event_hooks.append(lambda e: armed.append(sup.tactile.hold is not None)
                           if e["kind"] == "transition" else None)
    await sup.start(cycles=1)
    assert await sup.wait_resting(5) == "idle"
    assert not any(armed) and sup.failures == 1


async def test_an_abort_during_a_relief_disarms_and_cancels_it(cell: Any) -> None:
    rig, sup = cell
    await _held(rig, sup)
    rig.gate.hang["ease"], rig.gate.entered = 0, asyncio.Event()
    rig.hand.publish(120.0, closing=False)
    rig.hand.publish(120.0, closing=False)
    await aio.wait_for(rig.gate.entered.wait(), 5)  # the ease is in flight
    relief = sup._relief
    assert relief is not None and not relief.done()
    assert await sup.abort(sender="test") == "aborted"
    await _drain()
    assert relief.cancelled() and sup.tactile.hold is None and sup._relief is None
    for _ in range(10):
        rig.hand.publish(127.0, closing=False)
    await _drain()
    assert sup.state == "aborted" and rig.hand.eases == [] and sup.last_fault is None


async def test_a_failed_ease_faults_the_cell(cell: Any) -> None:
    from cellctl.core.errors import DeviceError

    rig, sup = cell
    await _held(rig, sup)
    rig.gate.errors["ease"] = (0, DeviceError("hand refused", device="hand"))
    rig.hand.publish(120.0, closing=False)
    rig.hand.publish(120.0, closing=False)
    assert await sup.wait_resting(5) == "fault"
    f = sup.last_fault
    assert f is not None and "did not ease it (hand refused)" in f["message"]


async def test_the_release_waits_for_an_ease_in_flight(cell: Any) -> None:
    rig, sup = cell
    await _held(rig, sup)
    order: list[str] = []
    ease, opn = rig.hand.ease, rig.hand.open
    gate = asyncio.Event()

    async def slow_ease(by: Any) -> None:
        await gate.wait()
        order.append("ease")
        await ease(by)

    async def logged_open() -> None:
        order.append("open")
        await opn()
    rig.hand.ease, rig.hand.open = slow_ease, logged_open  # type: ignore[method-assign]
    rig.hand.publish(120.0, closing=False)
    rig.hand.publish(120.0, closing=False)
    await _drain()
    rig.gate.release.set()  # the lift ends, the carry and the release follow
    await _drain()
    assert order == [] and sup.state in ("lift", "place")
    gate.set()
    assert await sup.wait_resting(5) == "idle"
    assert order[:2] == ["ease", "open"]  # (the stopping phase opens once more)

