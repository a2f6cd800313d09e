"""The supervisor against fake devices sharing one small world; timeouts on a FakeClock."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellctl.core import aio
from cellctl.core.clock import FakeClock
from cellctl.core.errors import CommandRefused, DeviceTimeout, ProtectiveStop
from cellctl.core.geometry import top_grasp_rotation
from cellctl.settings import LayoutSettings, Settings, SupervisorSettings
from cellctl.supervisor import SecondLineWatch, Supervisor, release_drop
from drivers.sim.hand import FLEX_MAX, PRESHAPE_MAX, HandGeometry
from tests.cellctl.supervisor_fakes import Rig, Tactile, device_error


async def settle(sup: Supervisor, *states: str, timeout: float = 5.0) -> str:
    return await sup.wait_state(*states, timeout=timeout)


@pytest.fixture
async def rig() -> Rig:
    return Rig()


@pytest.fixture
async def sup(rig: Rig) -> AsyncIterator[Supervisor]:
    clock = FakeClock()
    s = Supervisor(rig.config, None, rig.policy, clock=clock, **rig.kwargs())
    s.fake_clock = clock  # type: ignore[attr-defined]
    async with s:
        rig.presence.all()
        for _ in range(20):
            await asyncio.sleep(0)
        yield s


async def test_cycles_succeed_and_count(rig: Rig, sup: Supervisor) -> None:
    events: list[dict[str, Any]] = []
    sup.event_hooks.append(events.append)
    await sup.start(cycles=3)
    assert await sup.wait_resting(5) == "idle"
    st = sup.status()
    assert (st["cycle_count"], st["successes"], st["failures"]) == (3, 3, 0)
    assert rig.world.placed == 3
    cycles = [e for e in events if e["kind"] == "cycle"]
    assert [c["outcome"] for c in cycles] == ["success"] * 3
    assert set(cycles[0]["phases"]) >= {"capture", "predict", "approach",
                                        "close_until_threshold", "lift", "place", "verify"}
    # the close carried the predicted thresholds, the ceiling, preshape and finger flex
    cmd = rig.hand.closes[0]
    assert list(cmd.thresholds) == [25.0, 25.0, 30.0] and cmd.ceiling == 100.0
    assert cmd.flex_start == pytest.approx(0.3) and cmd.preshape == pytest.approx(0.2)
    # the fingers were preshaped and pre-curled to f before the approach, not at the grasp
    assert rig.hand.preshapes[0] == pytest.approx((0.2, 0.3))
    # approach: pre-grasp 120 mm above p along -d1, then a linear move down to p
    home, pre, down = rig.arm.moves[0], rig.arm.moves[1], rig.arm.moves[2]
    assert list(home.position) == [350.0, 100.0, 450.0]  # sent home before the first capture
    assert not pre.linear and down.linear
    assert pre.position[2] - down.position[2] == pytest.approx(120.0)
    # release: the held lettuce hangs p_z (40 mm) below the palm, but the closed fingers may
    # reach 120 mm below it (top-down palm): their tips end 30 mm above the place point
    release = rig.arm.moves[5]
    assert release.linear and list(release.position) == pytest.approx([550.0, 480.0, 150.0])
    assert rig.arm.stops == 0 and rig.hand.stops == 0


async def test_missed_close_backs_off_and_counts_failure(rig: Rig, sup: Supervisor) -> None:
    rig.hand.close_reason = "timeout"
    await sup.start(cycles=1)
    assert await sup.wait_resting(5) == "idle"
    assert sup.failures == 1 and sup.successes == 0
    assert rig.hand.opens >= 1 and rig.world.where == "pick"


async def test_repeated_failures_fault(rig: Rig, sup: Supervisor) -> None:
    rig.hand.close_reason = "timeout"
    await sup.start()
    assert await sup.wait_resting(5) == "fault"
    assert sup.failures == 3 and sup.last_fault is not None
    assert "3 failed cycles" in sup.last_fault["message"]


async def test_empty_pick_area_idles(rig: Rig, sup: Supervisor) -> None:
    rig.world.where = "place"
    rig.world.placed = 1
    rig.world.respawn = False
    await sup.start(cycles=5)
    assert await sup.wait_resting(5) == "idle"
    assert sup.cycle is not None and sup.cycle.outcome == "empty"
    assert rig.arm.moves[-1].position[2] == 450.0  # went home


# (gate verb, call index that hangs, phase it hangs in); arm moves of the first cycle:
# 0 home (capture), 1 pre-grasp, 2 down (approach), 3 lift, 4 above place, 5 down, 6 up,
# 7 home (place), then 8 home (stopping); hand opens: 0 homing, 1 release at the place point
TIMEOUTS = [
    ("move", 0, "capture"),
    ("reference", 0, "capture"),
    ("capture", 0, "capture"),
    ("preshape", 0, "approach"),
    ("move", 1, "approach"),
    ("move", 2, "approach"),
    ("close", 0, "close_until_threshold"),
    ("move", 3, "lift"),
    ("move", 5, "place"),
    ("open", 1, "place"),
    ("capture", 1, "verify"),
    ("move", 8, "stopping"),
]


@pytest.mark.parametrize(("verb", "index", "phase"), TIMEOUTS)
async def test_device_timeout_in_each_phase_faults_with_motion_stopped(
        rig: Rig, sup: Supervisor, verb: str, index: int, phase: str) -> None:
    rig.gate.hang[verb] = index
    await sup.start(cycles=1)
    await aio.wait_for(rig.gate.entered.wait(), 5)
    assert sup.state == phase
    await sup.fake_clock.advance(60.0)  # type: ignore[attr-defined]
    assert await settle(sup, "fault") == "fault"
    assert sup.last_fault is not None
    assert sup.last_fault["error"] in ("DeviceTimeout", "PhaseTimeout")
    assert sup.last_fault["state"] == phase
    assert rig.arm.stops >= 1 and rig.hand.stops >= 1
    # a fault while going home after the cycle does not undo the cycle's own outcome
    assert sup.cycle is not None
    assert sup.cycle.outcome == ("success" if phase == "stopping" else "fault")


async def test_phase_timeout_bounds_a_slow_predict(rig: Rig, sup: Supervisor) -> None:
    rig.policy.block_s = 0.3  # the policy thread is stuck longer than predict_timeout
    await sup.start(cycles=1)
    await settle(sup, "predict")
    await asyncio.sleep(0.05)
    await sup.fake_clock.advance(10.0)  # type: ignore[attr-defined]
    assert await settle(sup, "fault") == "fault"
    assert sup.last_fault is not None and sup.last_fault["error"] == "PhaseTimeout"
    assert sup.last_fault["state"] == "predict"


@pytest.mark.parametrize(("verb", "index", "err", "expected"), [
    ("move", 1, ProtectiveStop("workspace limit z", device="arm"), "ProtectiveStop"),
    ("capture", 0, device_error("camera"), "DeviceError"),
    ("close", 0, device_error("hand"), "DeviceError"),
])
async def test_error_reply_faults(rig: Rig, sup: Supervisor, verb: str, index: int,
                                  err: Exception, expected: str) -> None:
    rig.gate.errors[verb] = (index, err)
    await sup.start(cycles=1)
    assert await sup.wait_resting(5) == "fault"
    assert sup.last_fault is not None and sup.last_fault["error"] == expected
    assert rig.arm.stops == 1 and rig.hand.stops == 1


@pytest.mark.parametrize("device", ["arm", "hand", "camera"])
async def test_device_gone_mid_cycle_faults(rig: Rig, sup: Supervisor, device: str) -> None:
    rig.gate.hang["move"] = 2  # the arm is on its way down to the lettuce
    await sup.start(cycles=1)
    await aio.wait_for(rig.gate.entered.wait(), 5)
    rig.presence.set(device, False)
    assert await settle(sup, "fault") == "fault"
    assert sup.last_fault is not None and sup.last_fault["device"] == device
    assert rig.arm.stops >= 1 and rig.hand.stops >= 1
    # the cell resumes only when told, and only once the device is back
    with pytest.raises(CommandRefused, match=device):
        await sup.start()
    rig.presence.set(device, True)
    await asyncio.sleep(0.01)
    assert sup.alive[device]
    rig.gate.hang.clear()
    await sup.reset()
    assert sup.state == "idle" and rig.arm.resets >= 1


@pytest.mark.parametrize("token_first", [True, False])
async def test_a_device_killed_mid_call_is_a_device_gone_whichever_arrives_first(
        rig: Rig, sup: Supervisor, token_first: bool) -> None:
    """A killed driver's call ends at once with no reply (a DeviceTimeout from the bus) in the
    same instant its liveliness token goes: whichever reaches the loop first, the fault says
    the device went away (the fault harness's driver-killed scenario raced on this)."""
    move, stop = rig.arm.move, rig.arm.stop

    async def killed(cmd: Any, timeout: float | None = None) -> Any:
        if len(rig.arm.moves) < 2:
            return await move(cmd, timeout)
        if token_first:
            rig.presence.set("arm", False)
            for _ in range(20):
                await asyncio.sleep(0)
        raise DeviceTimeout("arm did not answer cell/c1/arm/cmd/move within 1.3 s",
                            device="arm", key="cell/c1/arm/cmd/move")

    async def stopped() -> None:
        if not token_first:  # the token's loss reaches the loop while the fault halts motion
            rig.presence.set("arm", False)
            for _ in range(20):
                await asyncio.sleep(0)
        await stop()

    rig.arm.move = killed  # type: ignore[method-assign]
    rig.arm.stop = stopped  # type: ignore[method-assign]
    await sup.start(cycles=1)
    assert await settle(sup, "fault") == "fault"
    assert sup.last_fault is not None
    assert (sup.last_fault["error"], sup.last_fault["device"]) == ("DeviceError", "arm")
    # the state it went away in, the phase's (the third move: on the way down)
    assert sup.last_fault["message"] == ("the arm went away during approach; check its "
                                         "driver and link, then start or reset")
    assert sup.last_fault["state"] == "approach"
    assert rig.arm.stops >= 1 and rig.hand.stops >= 1


async def test_a_timeout_of_a_device_still_present_stays_a_timeout(rig: Rig,
                                                                    sup: Supervisor) -> None:
    rig.gate.errors["move"] = (2, DeviceTimeout("arm did not answer", device="arm"))
    await sup.start(cycles=1)
    assert await settle(sup, "fault") == "fault"
    assert sup.last_fault is not None and sup.last_fault["error"] == "DeviceTimeout"


async def test_device_loss_while_idle_only_blocks_start(rig: Rig, sup: Supervisor) -> None:
    rig.presence.set("camera", False)
    await asyncio.sleep(0.01)
    assert sup.state == "idle"
    with pytest.raises(CommandRefused, match="camera"):
        await sup.start()


async def test_ood_state_logged_but_run_by_default(rig: Rig, sup: Supervisor) -> None:
    rig.policy.score = -0.4
    await sup.start(cycles=1)
    assert await sup.wait_resting(5) == "idle"
    assert sup.successes == 1
    assert sup.cycle is not None and sup.cycle.score == pytest.approx(-0.4)


async def test_ood_state_refused_when_configured() -> None:
    rig = Rig(settings=Settings(supervisor=SupervisorSettings(refuse_out_of_distribution=True)))
    rig.policy.score = -0.4
    async with Supervisor(rig.config, None, rig.policy, clock=FakeClock(), **rig.kwargs()) as s:
        rig.presence.all()
        await asyncio.sleep(0.01)
        await s.start(cycles=1)
        assert await s.wait_resting(5) == "fault"
        assert s.last_fault is not None
        assert s.last_fault["error"] == "StateOutOfDistribution"
        assert len(rig.arm.moves) == 1  # homing only: nothing moved toward the lettuce


async def test_stop_finishes_the_cycle_then_idles(rig: Rig, sup: Supervisor) -> None:
    rig.gate.hang["move"] = 3  # holding the lettuce, lifting
    await sup.start()
    await aio.wait_for(rig.gate.entered.wait(), 5)
    assert await sup.stop() == "lift"
    rig.gate.release.set()
    assert await sup.wait_resting(5) == "idle"
    assert sup.successes == 1 and sup.cycle_count == 1
    assert rig.world.placed == 1  # the held lettuce was placed, not dropped
    assert rig.arm.stops == 0


async def test_stop_before_motion_goes_home_at_once(rig: Rig, sup: Supervisor) -> None:
    rig.gate.hang["capture"] = 0
    await sup.start()
    await aio.wait_for(rig.gate.entered.wait(), 5)
    assert await sup.stop() == "stopping"
    assert await sup.wait_resting(5) == "idle"
    assert rig.arm.moves[-1].position[2] == 450.0 and rig.arm.stops == 0


async def test_abort_halts_motion_now(rig: Rig, sup: Supervisor) -> None:
    rig.gate.hang["move"] = 2
    await sup.start()
    await aio.wait_for(rig.gate.entered.wait(), 5)
    assert await sup.abort(sender="test") == "aborted"
    assert rig.arm.stops == 1 and rig.hand.stops == 1
    assert len(rig.arm.moves) == 2  # home, pre-grasp; the hanging move never completed
    with pytest.raises(CommandRefused):
        await sup.abort()
    with pytest.raises(CommandRefused):
        await sup.stop()
    rig.gate.hang.clear()
    rig.gate.release.set()
    await sup.start(cycles=1)  # from aborted: resets the arm, sends it home, runs
    assert await sup.wait_resting(5) == "idle"
    assert rig.arm.resets == 1 and sup.successes == 1
    assert list(rig.arm.moves[2].position) == [350.0, 100.0, 450.0]


@pytest.mark.parametrize(("verb", "state"), [("stop", "idle"), ("reset", "idle")])
async def test_refusals_are_clear(sup: Supervisor, verb: str, state: str) -> None:
    with pytest.raises(CommandRefused) as info:
        await getattr(sup, verb)()
    assert info.value.state == state and verb in info.value.message


async def test_start_while_running_refused(rig: Rig, sup: Supervisor) -> None:
    rig.gate.hang["move"] = 0
    await sup.start()
    await aio.wait_for(rig.gate.entered.wait(), 5)
    with pytest.raises(CommandRefused, match="already running"):
        await sup.start()


async def test_second_line_stops_a_hand_whose_edge_ignores_the_threshold(
        rig: Rig, sup: Supervisor) -> None:
    rig.hand.edge_ignores = True
    await sup.start(cycles=1)
    assert await sup.wait_resting(5) == "fault"
    assert sup.second_line_stops == 1
    assert rig.hand.stops >= 1
    assert sup.last_fault is not None and sup.last_fault["error"] == "GraspError"
    assert "did not stop" in sup.last_fault["message"]
    assert sup.cycle is not None and "threshold" in sup.cycle.second_line


async def test_second_line_quiet_when_the_edge_stops(rig: Rig, sup: Supervisor) -> None:
    await sup.start(cycles=2)
    assert await sup.wait_resting(5) == "idle"
    assert sup.second_line_stops == 0 and rig.hand.stops == 0


async def test_ceiling_trips_second_line() -> None:
    w = SecondLineWatch([30.0, 30.0, 30.0], ceiling=100.0, grace=8.0)
    p = np.zeros((3, 9), np.float32)
    p[0, 0] = 101.0  # one sensor at the ceiling, its finger's spt still low
    s = Tactile(0.0, 1, p, np.zeros(3), closing=True)
    spt = np.array([20.0, 0.0, 0.0])
    assert w.check(s, spt) == ""  # the edge gets the sample it crosses in
    assert "ceiling" in w.check(s, spt)
    w2 = SecondLineWatch([30.0, 30.0, 30.0], ceiling=100.0, grace=8.0)
    s.closing = False  # the edge already stopped: settling pressure is not its fault
    assert w2.check(s, spt) == "" and w2.check(s, spt) == ""


async def test_real_feature_module_sees_only_the_pick_area() -> None:
    """policies.features on the fake world: the lettuce already placed at the place point is in
    view but outside the pick area, so it is neither a second object nor the next one; verify
    uses find_blobs on the pick and place regions."""
    rig = Rig()
    kw = rig.kwargs()
    kw.pop("features")
    async with Supervisor(rig.config, None, rig.policy, clock=FakeClock(), **kw) as s:
        rig.presence.all()
        await asyncio.sleep(0.01)
        await s.start(cycles=3)
        assert await s.wait_resting(20) == "idle"
        assert s.successes == 3 and rig.world.placed == 3
        assert s.cycle is not None and s.cycle.state is not None
        assert abs(s.cycle.state[0] - rig.world.pos[0]) > 100  # the new lettuce's state


async def test_frozen_tactile_stream_during_close_faults(rig: Rig, sup: Supervisor) -> None:
    """Liveliness sees a frozen bridge only at lease expiry; the close has its own watchdog."""
    rig.gate.hang["close"] = 0  # the bridge accepted the close and then went silent
    await sup.start(cycles=1)
    await aio.wait_for(rig.gate.entered.wait(), 5)
    await sup.fake_clock.advance(0.3)  # type: ignore[attr-defined]
    assert sup.state == "close_until_threshold"  # within tactile_stale (0.5 s)
    await sup.fake_clock.advance(0.4)  # type: ignore[attr-defined]
    assert await settle(sup, "fault") == "fault"
    assert sup.last_fault is not None and "no tactile sample" in sup.last_fault["message"]
    assert rig.hand.stops >= 1 and rig.arm.stops >= 1


async def test_before_cycle_hooks_run_each_cycle_inside_capture(rig: Rig, sup: Supervisor
                                                                ) -> None:
    seen: list[tuple[int, str]] = []

    async def hook(n: int) -> None:
        seen.append((n, sup.state))

    sup.before_cycle.append(hook)
    await sup.start(cycles=2)
    assert await sup.wait_resting(5) == "idle"
    assert seen == [(1, "capture"), (2, "capture")]


@pytest.mark.parametrize(("grasp_z", "tilt", "expected"), [
    (40.0, 0.0, 120.0),  # a low head: the fingers reach further down than its bottom
    (150.0, 0.0, 150.0),  # a tall head hangs below the fingertips
    (40.0, 0.3, 120.0 + 51.5 * np.sin(0.3)),  # a tilted palm lowers one knuckle
])
def test_release_drop_bounds_fingers_and_head(grasp_z: float, tilt: float,
                                              expected: float) -> None:
    r = Rotation.from_rotvec([tilt, 0.0, 0.0]).as_matrix() @ top_grasp_rotation(0.4)
    assert release_drop(grasp_z, r, LayoutSettings()) == pytest.approx(expected)


def test_release_drop_clears_the_sim_hand_at_any_flex() -> None:
    """The bound holds for the sim hand's geometry: every flex, preshape and a tilted palm."""
    geo, lay = HandGeometry(), LayoutSettings()
    worst = 0.0
    for tilt in (0.0, 0.15, 0.4):
        r = Rotation.from_rotvec([0.0, tilt, 0.0]).as_matrix() @ top_grasp_rotation(1.0)
        bound = release_drop(0.0, r, lay)
        for flex in np.linspace(0.0, FLEX_MAX, 29):
            for pre in np.linspace(0.0, PRESHAPE_MAX, 5):
                tips = geo.tips(np.zeros(3), r, np.full(3, flex), pre)
                worst = max(worst, float(-tips[:, 2].min()) - bound)
    assert worst <= 1e-6


async def test_wait_devices_wakes_on_presence_and_names_the_missing() -> None:
    rig = Rig()
    async with Supervisor(rig.config, None, rig.policy, clock=FakeClock(),
                          **rig.kwargs()) as sup:
        rig.presence.set("arm", True)
        with pytest.raises(DeviceTimeout, match="hand, camera"):
            await sup.wait_devices(0.2)
        waiter = asyncio.create_task(sup.wait_devices(5.0))
        await asyncio.sleep(0.05)
        assert not waiter.done()
        rig.presence.set("hand", True)
        rig.presence.set("camera", True)
        await aio.wait_for(waiter, 1.0)


@pytest.mark.parametrize(("opens", "outcome"), [(True, "moves"), (False, "fault")])
async def test_homing_waits_for_the_fingers_to_open_before_the_arm_moves(
        rig: Rig, sup: Supervisor, opens: bool, outcome: str) -> None:
    # an abort left the fingers closed around a head (flex 1.2 rad in the tactile stream): the
    # next start opens the hand and moves the arm only once a sample shows them open; a hand
    # that never opens faults at the hand's deadline with the arm where it was
    from tests.cellctl.supervisor_fakes import Tactile

    def sample(flex: float) -> Tactile:
        rig.hand.seq += 1
        return Tactile(float(rig.hand.seq), rig.hand.seq, np.zeros((3, 9), np.float32),
                       np.full(3, flex, np.float32))

    rig.hand.queue.put_nowait(sample(1.2))
    for _ in range(20):
        await asyncio.sleep(0)
    moves = len(rig.arm.moves)
    start = asyncio.create_task(sup.start(cycles=1))
    for _ in range(50):
        await asyncio.sleep(0)
    assert rig.hand.opens == 1 and len(rig.arm.moves) == moves  # opened, the arm waits
    if opens:
        rig.hand.queue.put_nowait(sample(0.6))  # still opening: not yet
        for _ in range(20):
            await asyncio.sleep(0)
        assert len(rig.arm.moves) == moves
        rig.hand.queue.put_nowait(sample(0.0))
        await start
        assert await settle(sup, "idle", "fault") == "idle"
        assert len(rig.arm.moves) > moves
    else:
        await start
        await sup.fake_clock.advance(sup.deadlines["hand"] + 0.1)  # type: ignore[attr-defined]
        assert await settle(sup, "fault") == "fault"
        assert len(rig.arm.moves) == moves
        assert sup.last_fault is not None and "did not open" in sup.last_fault["message"]
