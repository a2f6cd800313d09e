"""How the supervisor bounds what it waits for and halts on a fault: which timeout a hung call
is (the device's, or the phase's: never either), what the fault says, the short stop deadline a
halt keeps even when a device's stop hangs, and one halt per fault however many arrive."""

from __future__ import annotations

import asyncio

import pytest

from cellctl.core import aio
from cellctl.core.clock import FakeClock
from cellctl.core.errors import DeviceError
from cellctl.health import Health
from cellctl.supervisor import Supervisor
from tests.cellctl.supervisor_fakes import Rig
from tests.cellctl.test_supervisor import rig, settle, sup  # noqa: F401 (fixtures)


def record_events(cell: Supervisor) -> list[tuple[str, str, dict[str, object]]]:
    """Every (level, event, fields) the supervisor logs from now on, logged as before."""
    emitted: list[tuple[str, str, dict[str, object]]] = []
    emit = cell.emit

    def record(level: str, event: str, **kw: object) -> None:
        emitted.append((level, event, kw))
        emit(level, event, **kw)

    cell.emit = record  # type: ignore[method-assign]
    return emitted


# (gate verb, call index that hangs, phase, expected fault: error, device, timeout in s);
# the config's deadlines are 5 s per device, capture_timeout 10 s; the home move from far
# away is given longer than the capture phase, so the phase's own bound ends it first; the
# arm's moves toward the lettuce get their deadline from their length (Mover: over 5 s)
HANGS = [
    ("move", 0, "capture", "PhaseTimeout", "cell", 10.0),
    ("reference", 0, "capture", "DeviceTimeout", "camera", 5.0),
    ("capture", 0, "capture", "DeviceTimeout", "camera", 5.0),
    ("preshape", 0, "approach", "DeviceTimeout", "hand", 5.0),
    ("move", 2, "approach", "DeviceTimeout", "arm", None),
    ("open", 1, "place", "DeviceTimeout", "hand", 5.0),
    ("capture", 1, "verify", "DeviceTimeout", "camera", 5.0),
    ("move", 8, "stopping", "DeviceTimeout", "arm", 5.0),
]


@pytest.mark.parametrize(("verb", "index", "phase", "error", "device", "timeout"), HANGS)
async def test_a_hung_call_is_the_timeout_of_whatever_bounds_it(
        rig: Rig, sup: Supervisor, verb: str, index: int, phase: str, error: str,  # noqa: F811
        device: str, timeout: float | None) -> None:
    rig.gate.hang[verb] = index
    await sup.start(cycles=1)
    await aio.wait_for(rig.gate.entered.wait(), 5)
    await sup.fake_clock.advance(60.0)  # type: ignore[attr-defined]
    assert await settle(sup, "fault") == "fault"
    f = sup.last_fault
    assert f is not None
    assert (f["error"], f["device"], f["state"]) == (error, device, phase)
    if timeout is None:  # the move's own deadline: longer than the device's default
        assert f["timeout"] > sup.deadlines[device]
    else:
        assert f["timeout"] == timeout
    what = f"state {phase}" if device == "cell" else f"the {device} call"
    assert f["message"] == (f"{what} took longer than {f['timeout']:.1f} s; check the "
                            f"{device} and its driver")


async def _approach_with_a_held_arm_stop(rig: Rig, sup: Supervisor) -> asyncio.Event:  # noqa: F811
    """The cell on its way down to the lettuce, the arm's stop answering only once the
    returned event is set (the caller sets it, also when a check fails)."""
    release = asyncio.Event()

    async def held_stop() -> None:
        rig.arm.stops += 1
        await release.wait()

    rig.arm.stop = held_stop  # type: ignore[method-assign]
    rig.gate.hang["move"] = 2
    await sup.start(cycles=1)
    await aio.wait_for(rig.gate.entered.wait(), 5)
    return release


async def test_a_halt_gives_a_hung_stop_the_stop_deadline_not_the_devices(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """A device whose stop never answers must not hold the cell out of abort for its whole
    call deadline: the halt gives each stop stop_deadline (1 s, the arm's deadline is 5 s) and
    logs the failure."""
    stop_deadline = sup.settings.supervisor.stop_deadline
    assert stop_deadline < sup.deadlines["arm"]
    hand_stops = rig.hand.stops
    never = await _approach_with_a_held_arm_stop(rig, sup)
    abort = asyncio.create_task(sup.abort())
    try:
        for _ in range(20):
            await asyncio.sleep(0)
        assert not abort.done()
        await sup.fake_clock.advance(stop_deadline + 0.01)  # type: ignore[attr-defined]
        assert await aio.wait_for(asyncio.shield(abort), 2) == "aborted"
        assert rig.arm.stops == 1 and rig.hand.stops == hand_stops + 1  # both, at once
    finally:  # a failing check must not leave the cell's teardown waiting on the stop
        never.set()
        await aio.wait_for(abort, 5)


async def test_a_failed_stop_is_logged_naming_its_device_and_its_error(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """The halt's log is where an operator learns which stop failed and why: the arm's stop
    hung (its stop deadline's timeout, named by the arm), the hand's raised a bug of its own
    (not a CellError: its repr, since it has no message). Both are logged, each once, and the
    cell still aborts."""
    emitted = record_events(sup)
    async def broken_stop() -> None:
        rig.hand.stops += 1
        raise RuntimeError("the hand driver's socket is closed")

    rig.hand.stop = broken_stop  # type: ignore[method-assign]
    never = await _approach_with_a_held_arm_stop(rig, sup)
    abort = asyncio.create_task(sup.abort())
    try:
        for _ in range(20):
            await asyncio.sleep(0)
        await sup.fake_clock.advance(sup.settings.supervisor.stop_deadline + 0.01)  # type: ignore[attr-defined]
        assert await aio.wait_for(asyncio.shield(abort), 2) == "aborted"
    finally:
        never.set()
        await aio.wait_for(abort, 5)
    d = sup.settings.supervisor.stop_deadline
    failed = sorted((kw["device"], kw["error"]) for level, event, kw in emitted
                    if (level, event) == ("error", "stop_failed"))
    assert failed == [
        ("arm", f"the arm call took longer than {d:.1f} s; check the arm and its driver"),
        ("hand", repr(RuntimeError("the hand driver's socket is closed"))),
    ]
    assert all(set(kw) == {"device", "error"} for level, event, kw in emitted
               if event == "stop_failed")


async def test_faults_arriving_while_the_first_halts_make_one_fault(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """A device lost while the cell is already halting for another fault (the arm's stop still
    on its way) is not a second halt: one stop per device, the first fault's reason kept."""
    release = await _approach_with_a_held_arm_stop(rig, sup)
    try:
        rig.presence.set("camera", False)  # the first fault: halting, the arm's stop pending
        for _ in range(20):
            await asyncio.sleep(0)
        assert rig.arm.stops == 1 and sup.state == "approach"
        rig.presence.set("hand", False)  # a second one while the first halts
        for _ in range(20):
            await asyncio.sleep(0)
    finally:  # a failing check must not leave the cell's teardown waiting on the stop
        release.set()
    assert await settle(sup, "fault") == "fault"
    assert rig.arm.stops == 1 and rig.hand.stops == 1
    assert sup.last_fault is not None and sup.last_fault["device"] == "camera"


async def test_a_fault_after_the_cell_came_to_rest_changes_nothing(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """A late fault (a phase's error landing once the cell was aborted) neither halts again
    nor replaces what the operator sees."""
    await sup.abort()
    stops = (rig.arm.stops, rig.hand.stops)
    await sup._fault(DeviceError("late", device="arm"))
    assert sup.state == "aborted" and sup.last_fault is None
    assert (rig.arm.stops, rig.hand.stops) == stops


async def test_the_cell_faults_again_after_a_fault_was_reset(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """The guard against a second halt ends with the halt: the next cycle's fault faults."""
    for _ in range(2):
        # the move down to the lettuce: after the home move and the pre-grasp
        rig.gate.hang["move"] = rig.gate.calls.get("move", 0) + 2
        rig.gate.entered.clear()
        await sup.start(cycles=1)
        await aio.wait_for(rig.gate.entered.wait(), 5)
        assert sup.state == "approach"
        rig.presence.set("camera", False)
        assert await settle(sup, "fault") == "fault"
        assert sup.last_fault is not None and sup.last_fault["device"] == "camera"
        rig.presence.set("camera", True)
        await asyncio.sleep(0.01)
        rig.gate.release.set()
        await asyncio.sleep(0.01)
        rig.gate.release.clear()
        sup.last_fault = None
        await sup.reset()
        assert sup.state == "idle"


async def test_an_internal_error_faults_the_cell_named_as_one(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    """A bug in a phase (not a CellError) still faults with motion stopped, and the fault
    names the exception's type and says it is internal: in last_fault, the published event
    and the cycle's record alike."""
    events: list[dict[str, object]] = []
    sup.event_hooks.append(events.append)
    rig.gate.errors["capture"] = (0, RuntimeError("index 3 is out of bounds"))
    await sup.start(cycles=1)
    assert await sup.wait_resting(5) == "fault"
    want = {"error": "RuntimeError", "message": "internal error: index 3 is out of bounds",
            "state": "capture"}
    assert sup.last_fault == want
    assert [e for e in events if e["kind"] == "fault"] == [{"kind": "fault", **want}]
    assert sup.cycle is not None and sup.cycle.outcome == "fault"
    assert sup.cycle.fault == "RuntimeError: internal error: index 3 is out of bounds"
    assert rig.arm.stops == 1 and rig.hand.stops == 1


async def test_a_device_lost_mid_cycle_is_published_and_recorded(
        rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    events: list[dict[str, object]] = []
    sup.event_hooks.append(events.append)
    rig.gate.hang["move"] = 2
    await sup.start(cycles=1)
    await aio.wait_for(rig.gate.entered.wait(), 5)
    rig.presence.set("camera", False)
    assert await settle(sup, "fault") == "fault"
    assert {"kind": "device", "device": "camera", "alive": False} in events
    assert not sup.machine.all_devices_present
    message = ("the camera went away during approach; check its driver and link, then start "
               "or reset")
    faults = [e for e in events if e["kind"] == "fault"]
    assert faults == [{"kind": "fault", "error": "DeviceError", "message": message,
                       "device": "camera", "state": "approach"}]
    assert sup.cycle is not None and sup.cycle.fault == f"DeviceError: {message}"
    rig.presence.set("camera", True)
    await asyncio.sleep(0.01)
    assert {"kind": "device", "device": "camera", "alive": True} in events
    assert sup.machine.all_devices_present


class _Notes:
    """systemd's notify socket, as Health writes to it."""

    def __init__(self) -> None:
        self.sent: list[str] = []

    def notify(self, state: str) -> None:
        self.sent.append(state)


async def test_ready_goes_to_systemd_once_when_the_last_device_appears(rig: Rig) -> None:  # noqa: F811
    """READY (Type=notify: systemd holds dependants until it) when every device is present,
    not before, and once: a device lost and back later sends nothing more. A device back or
    lost outside a cycle faults nothing."""
    notes = _Notes()
    cell = Supervisor(rig.config, None, rig.policy, clock=FakeClock(),
                      health=Health(notes, env={}), **rig.kwargs())

    async def present(device: str, alive: bool) -> None:
        rig.presence.set(device, alive)
        for _ in range(20):
            await asyncio.sleep(0)

    async with cell:
        await present("camera", True)
        await present("arm", True)
        assert notes.sent == [] and not cell.machine.all_devices_present
        await present("hand", True)
        assert notes.sent == ["READY=1\nSTATUS=devices present"]
        assert cell.machine.all_devices_present
        await present("camera", False)
        assert not cell.machine.all_devices_present
        await present("camera", True)
        await present("arm", True)  # no change: the presence reports none
        assert notes.sent == ["READY=1\nSTATUS=devices present"]
        assert cell.state == "idle" and cell.last_fault is None
