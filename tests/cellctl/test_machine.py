"""The state machine alone: which events each state accepts, and where they lead."""

from __future__ import annotations

import inspect

import pytest

from cellctl.machine import CellMachine, TransitionNotAllowed

# path of events from idle to the state under test
PATH = {
    "idle": [],
    "capture": ["start"],
    "predict": ["start", "captured"],
    "approach": ["start", "captured", "predicted"],
    "close_until_threshold": ["start", "captured", "predicted", "approached"],
    "lift": ["start", "captured", "predicted", "approached", "closed"],
    "place": ["start", "captured", "predicted", "approached", "closed", "lifted"],
    "verify": ["start", "captured", "predicted", "approached", "closed", "lifted", "placed"],
    "stopping": ["start", "empty"],
    "fault": ["start", "fail"],
    "aborted": ["abort"],
}


class Recorder:
    def __init__(self) -> None:
        self.seen: list[tuple[str, str, str]] = []

    async def after_transition(self, event, source, target) -> None:  # type: ignore[no-untyped-def]
        self.seen.append((str(event.id), source.id, target.id))


async def machine_in(state: str, **kw: object) -> CellMachine:
    m = CellMachine(listeners=[Recorder()], **kw)  # type: ignore[arg-type]
    await m.activate_initial_state()
    m.all_devices_present = True
    for ev in PATH[state]:
        await m.send(ev)
    assert m.state_id == state
    return m


# (state, event, expected target or None = refused)
TABLE = [
    ("idle", "start", "capture"), ("idle", "stop", None), ("idle", "reset", None),
    ("idle", "abort", "aborted"), ("idle", "captured", None), ("idle", "fail", None),
    ("capture", "start", None), ("capture", "stop", "stopping"), ("capture", "abort", "aborted"),
    ("capture", "captured", "predict"), ("capture", "fail", "fault"), ("capture", "reset", None),
    ("capture", "empty", "stopping"),
    ("predict", "stop", "stopping"), ("predict", "predicted", "approach"),
    ("predict", "empty", "stopping"), ("predict", "approached", None),
    ("approach", "stop", "approach"), ("approach", "approached", "close_until_threshold"),
    ("approach", "abort", "aborted"), ("approach", "fail", "fault"), ("approach", "start", None),
    ("close_until_threshold", "closed", "lift"), ("close_until_threshold", "missed", "verify"),
    ("close_until_threshold", "stop", "close_until_threshold"),
    ("lift", "lifted", "place"), ("lift", "stop", "lift"), ("lift", "closed", None),
    ("place", "placed", "verify"), ("place", "stop", "place"),
    ("verify", "verified", "capture"), ("verify", "stop", "verify"),
    ("stopping", "stopped", "idle"), ("stopping", "stop", None), ("stopping", "start", None),
    ("stopping", "abort", "aborted"), ("stopping", "fail", "fault"),
    ("fault", "reset", "idle"), ("fault", "start", "capture"), ("fault", "stop", None),
    ("fault", "abort", "aborted"), ("fault", "fail", None),
    ("aborted", "reset", "idle"), ("aborted", "start", "capture"), ("aborted", "abort", None),
    ("aborted", "stop", None),
]


@pytest.mark.parametrize(("state", "event", "target"), TABLE)
async def test_transition_table(state: str, event: str, target: str | None) -> None:
    m = await machine_in(state)
    if target is None:
        with pytest.raises(TransitionNotAllowed):
            await m.send(event)
        assert m.state_id == state
    else:
        await m.send(event)
        assert m.state_id == target


async def test_start_needs_devices() -> None:
    m = await machine_in("idle")
    m.all_devices_present = False
    with pytest.raises(TransitionNotAllowed):
        await m.send("start")
    assert m.state_id == "idle"


async def test_stop_late_in_cycle_marks_it_last() -> None:
    m = await machine_in("lift")
    await m.send("stop")
    assert m.stop_is_requested and m.state_id == "lift"
    for ev in ("lifted", "placed", "verified"):
        await m.send(ev)
    assert m.state_id == "stopping"
    await m.send("stopped")
    assert m.state_id == "idle" and m.stop_is_requested is False


@pytest.mark.parametrize(("cycles_left", "failures", "target"), [
    (None, 0, "capture"), (2, 0, "capture"), (1, 0, "capture"), (0, 0, "stopping"),
    (None, 3, "fault"), (None, 2, "capture"),
])
async def test_verified_guards(cycles_left: int | None, failures: int, target: str) -> None:
    m = await machine_in("verify", max_consecutive_failures=3)
    m.cycles_left = cycles_left
    m.consecutive_failures = failures
    await m.send("verified")
    assert m.state_id == target


async def test_a_new_machine_waits_for_devices_and_has_no_stop_pending() -> None:
    m = CellMachine(listeners=[Recorder()])  # type: ignore[arg-type]
    await m.activate_initial_state()
    assert m.all_devices_present is False and m.stop_is_requested is False
    assert (m.cycles_left, m.consecutive_failures) == (None, 0)
    with pytest.raises(TransitionNotAllowed):
        await m.send("start")  # no presence seen yet


@pytest.mark.parametrize(("failures", "target"), [(2, "capture"), (3, "fault")])
async def test_three_failed_cycles_fault_by_default(failures: int, target: str) -> None:
    m = CellMachine(listeners=[Recorder()])  # type: ignore[arg-type]
    await m.activate_initial_state()
    m.all_devices_present = True
    for ev in PATH["verify"]:
        await m.send(ev)
    m.consecutive_failures = failures
    await m.send("verified")
    assert m.state_id == target


async def test_one_allowed_failure_counts_from_zero() -> None:
    m = await machine_in("verify", max_consecutive_failures=1)
    await m.send("verified")  # no failure yet: the cycle goes on
    assert m.state_id == "capture"


async def test_cycle_budget_counts_down_on_capture() -> None:
    m = await machine_in("idle")
    m.cycles_left = 2
    await m.send("start")
    assert m.cycles_left == 1


async def test_uses_async_engine_and_reports_transitions() -> None:
    rec = Recorder()
    m = CellMachine(listeners=[rec])
    await m.activate_initial_state()
    m.all_devices_present = True
    await m.send("start")
    await m.send("abort")
    assert rec.seen == [("start", "idle", "capture"), ("abort", "capture", "aborted")]


async def test_send_is_awaited_and_a_refusal_leaves_the_state() -> None:
    # the async engine: send returns an awaitable, and the transition happens only once it is
    # awaited (the supervisor awaits it under its lock)
    m = await machine_in("idle")
    pending = m.send("start")
    assert inspect.isawaitable(pending) and m.state_id == "idle"
    await pending
    assert m.state_id == "capture"


# The resting states as the spec (docs/architecture.md, "The cycle") names them, written out
# here rather than read off the machine: abort and fail are judged against the spec.
SPEC_RESTING = ("idle", "fault", "aborted")
EVERY_STATE = [s.id for s in CellMachine.states]


def test_every_state_has_a_path_here() -> None:
    # a state added to the machine must be added to PATH, or abort/fail from it go untested
    assert set(PATH) == set(EVERY_STATE)


@pytest.mark.parametrize("state", EVERY_STATE)
async def test_abort_from_every_state(state: str) -> None:
    m = await machine_in(state)
    if state == "aborted":
        with pytest.raises(TransitionNotAllowed):
            await m.send("abort")
        assert m.state_id == "aborted"
    else:
        await m.send("abort")
        assert m.state_id == "aborted"
        assert "abort" not in m.allowed()


@pytest.mark.parametrize("state", EVERY_STATE)
async def test_fail_from_every_state(state: str) -> None:
    m = await machine_in(state)
    if state in SPEC_RESTING:
        with pytest.raises(TransitionNotAllowed):
            await m.send("fail")
        assert m.state_id == state and "fail" not in m.allowed()
    else:
        assert "fail" in m.allowed()
        await m.send("fail")
        assert m.state_id == "fault"


def test_state_groups_are_read_off_the_machine() -> None:
    """Resting: the initial state and where abort/fail lead; active: the rest; the cycle: the
    active states that lead back to capture. Every active state has a phase and a timeout."""
    from cellctl.machine import ACTIVE_STATES, CYCLE_STATES, RESTING_STATES, _derive
    from cellctl.settings import SupervisorSettings
    from cellctl.supervisor.phases import PHASES

    assert RESTING_STATES == ("idle", "fault", "aborted")
    assert CYCLE_STATES == ("capture", "predict", "approach", "close_until_threshold", "lift",
                            "place", "verify")
    assert ACTIVE_STATES[:-1] == CYCLE_STATES and ACTIVE_STATES[-1] == "stopping"
    assert {s.id for s in CellMachine.states} == {*RESTING_STATES, *ACTIVE_STATES}
    assert set(PHASES) == set(ACTIVE_STATES)
    assert all(SupervisorSettings().timeout(s) > 0 for s in ACTIVE_STATES)
    # the derivation itself, run again (the groups above were computed at import)
    assert _derive() == (RESTING_STATES, ACTIVE_STATES, CYCLE_STATES)


@pytest.mark.parametrize(("state", "allowed"), [
    ("idle", ["abort", "start"]),
    ("capture", ["abort", "captured", "empty", "fail", "stop"]),
    ("lift", ["abort", "fail", "lifted", "stop"]),
    ("fault", ["abort", "reset", "start"]),
    ("aborted", ["reset", "start"]),
])
async def test_allowed_events_name_what_the_state_accepts(state: str, allowed: list[str]) -> None:
    m = await machine_in(state)
    assert m.allowed() == allowed
