"""The supervisor's safety verbs against what can happen while they wait: an abort arriving
while reset or start resets the arm, the close phase left running after a second-line stop, a
hand stop that never returns, a stop that waits for the machine's lock while the cycle moves
on. Each case is one a mutant of cellctl/supervisor/runner.py showed untested."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from cellctl.core.aio import wait_for
from cellctl.core.clock import FakeClock
from cellctl.core.errors import CommandRefused, DataError
from cellctl.settings import Settings
from cellctl.supervisor import Supervisor
from tests.cellctl.supervisor_fakes import Rig, device_error
from tests.cellctl.test_supervisor import rig, settle, sup  # noqa: F401 (fixtures)
from tests.cellctl.test_supervisor_halt import record_events
from tests.cellctl.test_supervisor_safety import into


async def test_an_abort_while_reset_resets_the_arm_wins(rig: Rig, sup: Supervisor  # noqa: F811
                                                        ) -> None:
    await into(rig, sup, "fault")
    rig.gate.hang["reset"] = 0  # the arm's reset takes its time
    resetting = asyncio.create_task(sup.reset(sender="ops"))
    await wait_for(rig.gate.entered.wait(), 5)
    assert await sup.abort(sender="floor") == "aborted"
    rig.gate.release.set()
    with pytest.raises(CommandRefused) as err:
        await resetting
    # the abort stands: the reset does not carry the cell from aborted on to idle
    assert err.value.message == ("reset refused in state aborted: the cell went from fault to "
                                 "aborted while resetting; send reset again")
    assert (err.value.context["verb"], err.value.context["state"]) == ("reset", "aborted")
    assert sup.state == "aborted"


async def test_an_abort_while_start_resets_the_arm_cancels_the_start(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    await into(rig, sup, "aborted")
    rig.gate.hang["reset"] = 0
    starting = asyncio.create_task(sup.start(cycles=1, sender="ops"))
    await wait_for(rig.gate.entered.wait(), 5)
    # already aborted: the abort is not refused, it cancels the pending start
    assert await sup.abort(sender="floor") == "aborted"
    rig.gate.release.set()
    with pytest.raises(CommandRefused) as err:
        await starting
    assert err.value.message == ("start refused in state aborted: an abort arrived while the "
                                 "arm was resetting")
    assert err.value.context["verb"] == "start"
    await asyncio.sleep(0.01)
    assert sup.state == "aborted" and rig.arm.moves == []
    # the start is over: the next abort in aborted is refused again, not taken for another
    # pending start's cancel
    with pytest.raises(CommandRefused, match="already aborted"):
        await sup.abort(sender="floor")


class _UnwritableRecording:
    """A recording whose disk filled: failed, and reopening it fails too."""

    failed = True
    path = None

    def reopen(self) -> None:
        raise DataError("no space left on /var/lib/cellctl", path="/var/lib/cellctl")


# (what is wrong, the state start is sent in, the refusal's message)
START_REFUSALS = [
    ("hand and camera missing", "idle", "start refused in state idle: device(s) not "
                                        "present: hand, camera; start their drivers and check "
                                        "the bus"),
    ("arm reset fails", "fault", "start refused in state fault: the arm did not reset (arm "
                                 "broke)"),
    ("recording unwritable", "idle", "start refused in state idle: the recording cannot be "
                                     "written (no space left on /var/lib/cellctl)"),
    ("cycling", "capture", "start refused in state capture: the cell is already running; send "
                           "stop or abort first"),
]


@pytest.mark.parametrize(("wrong", "state", "message"), START_REFUSALS)
async def test_start_refuses_saying_what_is_wrong(rig: Rig, sup: Supervisor, wrong: str,  # noqa: F811
                                                  state: str, message: str) -> None:
    await into(rig, sup, state)
    moves = len(rig.arm.moves)
    if wrong == "hand and camera missing":
        rig.presence.set("hand", False)
        rig.presence.set("camera", False)
        for _ in range(20):
            await asyncio.sleep(0)
    elif wrong == "arm reset fails":
        rig.gate.errors["reset"] = (0, device_error("arm"))
    elif wrong == "recording unwritable":
        sup.recorder = _UnwritableRecording()  # type: ignore[assignment]
    try:
        with pytest.raises(CommandRefused) as err:
            await sup.start(cycles=1, sender="ops")
    finally:
        sup.recorder = None
        rig.gate.release.set()
    assert err.value.message == message
    assert (err.value.context["verb"], err.value.context["state"]) == ("start", state)
    assert sup.state == state and len(rig.arm.moves) == moves  # nothing moved


async def test_every_second_line_stop_is_counted(rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    rig.hand.edge_ignores = True
    for n in (1, 2):
        rig.hand.stopped.clear()
        await sup.start(cycles=1)
        assert await sup.wait_resting(5) == "fault"
        assert sup.second_line_stops == n
        assert sup.status()["second_line_stops"] == n


async def test_a_second_line_stop_cancels_a_close_that_does_not_end(
        rig: Rig, sup: Supervisor, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: F811
    """The edge neither stops nor answers (its close call never returns, even after the stop):
    the supervisor's fault cancels the close phase at once, not at its deadline."""
    cancelled = asyncio.Event()

    async def close_until(cmd: Any, timeout: float | None = None) -> Any:
        rig.hand.closes.append(cmd)
        level = 0.0
        try:
            while True:
                level = min(level + 10.0, 127.0)
                rig.hand.publish(level, closing=True)
                await asyncio.sleep(0.005)
        except asyncio.CancelledError:
            cancelled.set()
            raise

    monkeypatch.setattr(rig.hand, "close_until", close_until)
    await sup.start(cycles=1)
    assert await settle(sup, "fault") == "fault"
    await wait_for(cancelled.wait(), 2)  # the fake clock never reaches the deadline
    assert sup.second_line_stops == 1 and sup.last_fault is not None
    assert sup.last_fault["error"] == "GraspError" and sup.last_fault["device"] == "hand"


async def test_a_hand_stop_that_hangs_is_given_up_after_stop_deadline(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The second line's own stop is bounded by the short stop deadline (1 s), not the hand's
    5 s call deadline: the cell reaches fault after two stop deadlines (the second line's
    stop, then the fault's halt) of the cell's clock. The tactile stream's staleness limit is
    set above both here: the reader waits on that stop, and at the shipped 0.5 s a frozen
    stream would fault the cell first, by another path."""
    settings = Settings()
    settings.supervisor.tactile_stale = 3.0
    cell = Rig(settings=settings)
    clock = FakeClock()
    s = Supervisor(cell.config, None, cell.policy, clock=clock, **cell.kwargs())
    assert (s.settings.supervisor.stop_deadline, s.deadlines["hand"]) == (1.0, 5.0)
    cell.hand.edge_ignores = True
    stops: list[int] = []
    release = asyncio.Event()

    async def stop() -> None:
        stops.append(1)
        await release.wait()  # does not return while the test watches

    monkeypatch.setattr(cell.hand, "stop", stop)
    emitted = record_events(s)
    async with s:
        try:
            await hang_the_second_line_stop(cell, s, clock, stops)
        finally:
            release.set()  # the shutdown's own stop returns
    # the log names the stop that failed, once per stop given up: the second line's, then the
    # fault's halt's
    failed = [kw for _, event, kw in emitted if event == "stop_failed"]
    assert failed[:2] == [{"device": "hand", "error": "the hand call took longer than 1.0 s; "
                                                     "check the hand and its driver"}] * 2


async def hang_the_second_line_stop(rig: Rig, sup: Supervisor, clock: FakeClock,  # noqa: F811
                                    stops: list[int]) -> None:
    rig.presence.all()
    for _ in range(20):
        await asyncio.sleep(0)
    await sup.start(cycles=1)
    for _ in range(1000):  # up to 5 s of wall time on a loaded host
        if stops:
            break
        await asyncio.sleep(0.005)
    assert stops == [1] and sup.state == "close_until_threshold"
    await clock.advance(0.9)
    for _ in range(20):
        await asyncio.sleep(0)
    assert stops == [1] and sup.state == "close_until_threshold"  # still waiting for it
    await clock.advance(0.2)  # 1.1 s: given up; the fault's halt stops the hand again
    for _ in range(20):
        await asyncio.sleep(0)
    assert len(stops) == 2
    await clock.advance(1.1)
    assert await settle(sup, "fault", timeout=2) == "fault"
    assert sup.last_fault is not None and sup.last_fault["error"] == "GraspError"


async def test_a_stop_waiting_for_the_machine_while_the_cycle_moves_on_still_stops(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """The operator's stop waits for the machine's lock while a phase result holds it and
    moves the cycle on (capture → predict): the stop still takes effect in the new state. It
    was dropped: the stop was sent only if the state was still the one it saw before waiting,
    and answered as accepted all the same."""
    await into(rig, sup, "capture")
    async with sup._lock:
        stopping = asyncio.create_task(sup.stop(sender="ops"))
        for _ in range(5):
            await asyncio.sleep(0)
        assert not stopping.done()  # waiting for the lock
        await sup.machine.send("captured")  # the phase result that got the lock first
        assert sup.state == "predict"
    assert await wait_for(stopping, 2) == "stopping"
    rig.gate.release.set()
    assert await settle(sup, "idle") == "idle"


async def test_a_stop_after_the_cycle_ended_while_it_waited_is_refused(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    await into(rig, sup, "capture")
    async with sup._lock:
        stopping = asyncio.create_task(sup.stop(sender="ops"))
        for _ in range(5):
            await asyncio.sleep(0)
        await sup.machine.send("fail")  # a fault got there first
    with pytest.raises(CommandRefused) as err:
        await wait_for(stopping, 2)
    assert err.value.message.startswith("stop refused in state fault")
    rig.gate.release.set()


async def test_a_stop_during_predict_does_not_wait_for_the_policy(
        rig: Rig, sup: Supervisor, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: F811
    """Nothing has moved toward the lettuce yet: the stop cancels the predict phase and the
    cell goes home and idles while the policy thread is still busy."""
    import threading
    busy = threading.Event()
    free = threading.Event()
    real = rig.policy.act

    def act(state: Any, ceiling: float) -> Any:
        busy.set()
        free.wait(10)
        return real(state, ceiling)

    monkeypatch.setattr(rig.policy, "act", act)
    await sup.start(cycles=1)
    try:
        await settle(sup, "predict")
        for _ in range(1000):  # up to 5 s of wall time on a loaded host
            if busy.is_set():
                break
            await asyncio.sleep(0.005)
        assert busy.is_set()
        assert await sup.stop(sender="ops") == "stopping"
        assert await settle(sup, "idle", timeout=3) == "idle"
        assert not free.is_set()  # the policy has not answered
    finally:
        free.set()


async def test_an_abort_while_a_phase_result_moves_the_machine_starts_no_next_phase(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """predict's result carries the machine on to approach while an abort waits for it (the
    machine's lock: a transition awaits its listeners). The runner, free again before the abort
    has the machine, must see the cell halting and start nothing: an approach started then
    ran on in aborted, and its move reached the arm after the abort's stop."""
    aborting: list[asyncio.Task[str]] = []

    def on_event(e: dict[str, Any]) -> None:
        if e.get("kind") == "transition" and e.get("event") == "predicted" and not aborting:
            aborting.append(asyncio.create_task(sup.abort(sender="floor")))

    sup.event_hooks.append(on_event)
    await sup.start(cycles=1)
    await settle(sup, "aborted")
    assert aborting and await wait_for(aborting[0], 5) == "aborted"
    moves = len(rig.arm.moves)
    for _ in range(50):
        await asyncio.sleep(0)
    await sup.fake_clock.advance(30.0)  # type: ignore[attr-defined]
    for _ in range(50):
        await asyncio.sleep(0)
    # the moves of capture (home, over the lettuce) only: none toward it after the abort
    assert len(rig.arm.moves) == moves
    assert rig.gate.calls.get("preshape", 0) == 0  # approach's first hand call never came
    assert sup.state == "aborted"
    # the cycle's record says who ended it
    assert sup.cycle is not None and sup.cycle.finished
    assert (sup.cycle.outcome, sup.cycle.fault) == ("aborted", "aborted by floor")


async def test_a_reset_whose_arm_reset_hangs_clears_the_cell_and_says_so(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """The arm's reset is bounded by the arm's deadline (5 s); past it the reset still clears
    the cell (start retries the arm's reset) and the log says which call failed and why."""
    await into(rig, sup, "fault")
    emitted = record_events(sup)
    rig.gate.hang["reset"] = 0
    resetting = asyncio.create_task(sup.reset(sender="ops"))
    await wait_for(rig.gate.entered.wait(), 5)
    await sup.fake_clock.advance(4.9)  # type: ignore[attr-defined]
    for _ in range(20):
        await asyncio.sleep(0)
    assert not resetting.done()  # within the arm's deadline
    await sup.fake_clock.advance(0.2)  # type: ignore[attr-defined]
    try:
        assert await wait_for(resetting, 5) == "idle"
    finally:
        rig.gate.release.set()
    assert [kw for _, event, kw in emitted if event == "arm_reset_failed"] == [
        {"error": "the arm call took longer than 5.0 s; check the arm and its driver"}]


async def test_a_start_from_fault_overtaken_by_an_abort_while_the_arm_resets_is_refused(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """From fault the abort cannot cancel the pending start (that is for an abort in
    aborted): the start sees the cell moved on and is refused, its cycle budget untouched."""
    await into(rig, sup, "fault")
    budget = sup.status()["cycles_left"]
    rig.gate.hang["reset"] = 0
    starting = asyncio.create_task(sup.start(cycles=2, sender="ops"))
    await wait_for(rig.gate.entered.wait(), 5)
    assert await sup.abort(sender="floor") == "aborted"
    rig.gate.release.set()
    with pytest.raises(CommandRefused) as err:
        await starting
    assert err.value.message == ("start refused in state aborted: the cell went from fault to "
                                 "aborted while starting; send start again")
    assert sup.status()["cycles_left"] == budget and sup.state == "aborted"
