"""Abort and device loss from every state of the machine, through the supervisor.

Parametrised over the machine's own state list (``CellMachine.states``), so a state added to
the machine is covered or fails here; the expected outcome is the spec's (docs/architecture.md,
"The cycle"): a device lost in any state a phase runs in faults the cell with motion stopped; in
a resting state it only blocks start; abort halts from every state but aborted."""

from __future__ import annotations

import asyncio

import pytest

from cellctl.core import aio
from cellctl.core.errors import CommandRefused
from cellctl.machine import CellMachine
from cellctl.supervisor import Supervisor
from tests.cellctl.supervisor_fakes import Rig, device_error
from tests.cellctl.test_supervisor import rig, settle, sup  # noqa: F401 (fixtures)

EVERY_STATE = [s.id for s in CellMachine.states]
SPEC_RESTING = ("idle", "fault", "aborted")

# how the test holds the supervisor in each active state: (gate verb, call index that hangs);
# arm moves of the first cycle: 0 home (capture), 1 pre-grasp, 2 down (approach), 3 lift, 5 down
# at the place, 8 home (stopping); the second capture is verify's
HOLD = {
    "capture": ("move", 0),
    "approach": ("move", 2),
    "close_until_threshold": ("close", 0),
    "lift": ("move", 3),
    "place": ("move", 5),
    "verify": ("capture", 1),
    "stopping": ("move", 8),
}


async def into(rig: Rig, sup: Supervisor, state: str) -> None:  # noqa: F811
    """Bring the supervisor into ``state`` and hold it there."""
    if state == "idle":
        return
    if state == "fault":
        rig.gate.errors["capture"] = (0, device_error("camera"))
        await sup.start(cycles=1)
        assert await sup.wait_resting(5) == "fault"
        return
    if state == "aborted":
        await sup.abort()
        return
    if state == "predict":
        rig.policy.block_s = 0.3  # the policy thread is busy: predict lasts that long
        await sup.start(cycles=1)
        await settle(sup, "predict")
        return
    verb, index = HOLD[state]
    rig.gate.hang[verb] = index
    await sup.start(cycles=1)
    await aio.wait_for(rig.gate.entered.wait(), 5)


def test_every_active_state_has_a_way_in() -> None:
    assert set(HOLD) | {"predict"} | set(SPEC_RESTING) == set(EVERY_STATE)


@pytest.mark.parametrize("device", ["arm", "hand", "camera"])
@pytest.mark.parametrize("state", EVERY_STATE)
async def test_device_lost_in_every_state(rig: Rig, sup: Supervisor,  # noqa: F811
                                          state: str, device: str) -> None:
    await into(rig, sup, state)
    assert sup.state == state
    stops = (rig.arm.stops, rig.hand.stops)
    rig.presence.set(device, False)
    if state in SPEC_RESTING:
        await asyncio.sleep(0.01)
        assert sup.state == state and not sup.alive[device]
        assert (rig.arm.stops, rig.hand.stops) == stops  # nothing to halt
    else:
        assert await settle(sup, "fault") == "fault"
        assert sup.last_fault is not None
        assert sup.last_fault["device"] == device and sup.last_fault["state"] == state
        assert device in sup.last_fault["message"]
        assert rig.arm.stops > stops[0] and rig.hand.stops > stops[1]
        assert sup.cycle is not None and sup.cycle.outcome == (
            "success" if state == "stopping" else "fault")
    # whatever the state, the cell does not start without the device
    with pytest.raises(CommandRefused, match=device):
        await sup.start()
    rig.gate.release.set()


@pytest.mark.parametrize("state", EVERY_STATE)
async def test_abort_from_every_state(rig: Rig, sup: Supervisor, state: str) -> None:  # noqa: F811
    await into(rig, sup, state)
    assert sup.state == state
    stops = (rig.arm.stops, rig.hand.stops)
    if state == "aborted":
        with pytest.raises(CommandRefused) as err:
            await sup.abort()
        assert err.value.message == ("abort refused in state aborted: already aborted; send "
                                     "reset or start")
        assert (err.value.context["verb"], err.value.context["state"]) == ("abort", "aborted")
        assert (rig.arm.stops, rig.hand.stops) == stops
    else:
        assert await sup.abort(sender="test") == "aborted"
        assert sup.state == "aborted" and sup.needs_homing
        assert rig.arm.stops == stops[0] + 1 and rig.hand.stops == stops[1] + 1
        if state not in SPEC_RESTING:
            assert sup.cycle is not None and sup.cycle.finished
            assert sup.cycle.outcome == ("success" if state == "stopping" else "aborted")
    rig.gate.release.set()
    # the cell leaves aborted only when told
    await asyncio.sleep(0.01)
    assert sup.state == "aborted"


# what each operator verb does in each state (the spec's table; docs/architecture.md)
def _verb_outcome(verb: str, state: str) -> tuple[str | None, str]:
    """(state after, or None if refused; the refusal's reason fragment)."""
    cycle = ("capture", "predict", "approach", "close_until_threshold", "lift", "place",
             "verify")
    if verb == "start":
        if state in SPEC_RESTING:
            return "capture", ""
        return None, ("start again once it is idle" if state == "stopping"
                      else "already running")
    if verb == "stop":
        if state in cycle:
            return ("stopping" if state in ("capture", "predict") else state), ""
        return None, "already stopping" if state == "stopping" else "no cycle is running"
    if state in ("fault", "aborted"):
        return "idle", ""
    return None, "only fault or aborted can be reset"


@pytest.mark.parametrize("verb", ["start", "stop", "reset"])
@pytest.mark.parametrize("state", EVERY_STATE)
async def test_operator_verbs_in_every_state(rig: Rig, sup: Supervisor,  # noqa: F811
                                             state: str, verb: str) -> None:
    await into(rig, sup, state)
    resets = rig.arm.resets
    after, why = _verb_outcome(verb, state)
    if after is None:
        with pytest.raises(CommandRefused) as err:
            await getattr(sup, verb)(sender="test")
        assert why in err.value.message and f"{verb} refused in state {state}" in \
            err.value.message
        assert err.value.context.get("state") == state
        assert err.value.context.get("allowed") == ",".join(sup.machine.allowed())
        assert sup.state == state and rig.arm.resets == resets
    else:
        if verb == "start":
            rig.gate.hang.clear()
            rig.gate.errors.clear()
            rig.gate.hang["capture"] = 0  # hold it in capture to look
        got = await getattr(sup, verb)(sender="test")
        assert got == after and sup.state == after
        # leaving fault or aborted resets the arm first; nothing else does
        assert rig.arm.resets == resets + (state in ("fault", "aborted"))
        if verb == "stop":
            assert sup.machine.stop_is_requested or sup.state == "stopping"
    rig.gate.release.set()


@pytest.mark.parametrize("cycles", [0, -1, 1.5, "2"])
async def test_start_refuses_a_cycle_count_that_is_not_positive(
        rig: Rig, sup: Supervisor, cycles: object) -> None:  # noqa: F811
    with pytest.raises(CommandRefused, match="cycles must be a positive integer") as err:
        await sup.start(cycles=cycles)  # type: ignore[arg-type]
    # its context, as every refusal's: the verb and the state it was refused in
    assert err.value.context == {"verb": "start", "state": "idle"} and sup.state == "idle"


async def test_start_with_a_cycle_budget_counts_it(rig: Rig, sup: Supervisor) -> None:  # noqa: F811
    rig.gate.hang["capture"] = 0
    await sup.start(cycles=2)
    assert sup.machine.cycles_left == 1 and sup.machine.consecutive_failures == 0
    rig.gate.release.set()
