"""The scenarios: what an integrator runs before the cell goes live (``cellctl faults list``).

Each is one coroutine over a :class:`~cellctl.faults.scenario.Case`; the checks every scenario
is held to come after it (``cellctl.faults.scenario``: the ceiling, motion at rest and the hand
holding after a halt, every started cycle recorded, the next cycle running). Times are wall
seconds: the supervisor runs on wall time, the driver side at the rig's sim rate.
"""

from __future__ import annotations

import asyncio
import signal
import time
from pathlib import Path
from typing import Any

from cellctl.core import aio
from cellctl.faults.monitor import indexed_cycles, run_files
from cellctl.faults.scenario import COMPLETED, HALT_WITHIN, OBSERVE, Case, scenario
from cellctl.machine import CYCLE_STATES

# ---------------------------------------------------------------------------- helpers

ALL_CMDS = "*/cmd/**"


async def run_cycle(c: Case, *outcomes: str, cycles: int = 1, error: str | None = None
                    ) -> dict[str, Any]:
    """Start, wait until the cell rests, check the last cycle's recorded outcome."""
    await c.start(cycles)
    await c.rest()
    return await c.expect_outcome(*(outcomes or COMPLETED), error=error)


def halt_at_fault(c: Case, since: float, within: float = HALT_WITHIN, **kw: Any) -> None:
    """Motion rests ``within`` s of the fault the supervisor announced after ``since``."""
    seen = c.halt_seen(since)
    if c.check("fault announced", seen is not None, "" if seen else "no fault transition"):
        assert seen is not None
        c.halted(seen, within, **kw)


async def fault_in(c: Case, state: str, error: str | None = None, **fields: Any) -> None:
    """A device fault set when the supervisor enters ``state``; the cycle must end in a fault
    (naming ``error``) with motion at rest after it."""
    t = time.monotonic()
    await c.start(1)
    await c.state(state)
    await c.fault(**fields)
    await c.rest()
    await c.expect_outcome("fault", error=error)
    halt_at_fault(c, t)


async def mangled_stream(c: Case, key: str, action: str, **kw: Any) -> None:
    """A stream mangled during a whole cycle the cell must still complete."""
    r = c.rule(key, action, plane="pub", **kw)
    await run_cycle(c)
    c.check(f"{action} applied", r.affected > 0, f"{r.affected} of {r.matched} messages")


# ---------------------------------------------------------------------------- transport
# tactile: the supervisor's second line and staleness watchdog read it; the edge does not

def _mangled(key: str, action: str, **kw: Any) -> Any:
    async def body(c: Case) -> None:
        await mangled_stream(c, key, action, **kw)
    return body


# (name, key, action and its parameters, fault, required outcome): a stream mangled for a
# whole cycle the cell must complete. Tactile: the supervisor's second line and staleness
# watchdog read it, the edge does not; arm state: the supervisor does not steer by it (moves
# are confirmed by their replies), the monitor does.
STREAMS: list[tuple[str, str, str, dict[str, Any], str, str]] = [
    ("tactile-drop", "hand/tactile", "drop", {"p": 0.33},
     "a third of the tactile samples lost between the hand and the supervisor",
     "the edge stops each close in its own sample; the cycle completes"),
    ("tactile-delay", "hand/tactile", "delay", {"delay": 0.2},
     "every tactile sample reaches the supervisor 200 ms late",
     "the edge stops each close; the cycle completes"),
    ("tactile-duplicate", "hand/tactile", "duplicate", {"copies": 2},
     "every tactile sample arrives twice", "duplicates are harmless; the cycle completes"),
    ("tactile-reorder", "hand/tactile", "reorder", {"window": 4, "delay": 0.1},
     "tactile samples arrive out of order (windows of 4)",
     "the second line is not fooled; the cycle completes"),
    ("arm-state-drop", "arm/state", "drop", {"p": 0.5}, "half of the arm state stream lost",
     "the cycle completes (moves are confirmed by their replies)"),
    ("arm-state-delay", "arm/state", "delay", {"delay": 0.3},
     "the arm state stream 300 ms late", "the cycle completes"),
    ("arm-state-duplicate", "arm/state", "duplicate", {"copies": 3},
     "every arm state arrives three times", "the cycle completes"),
    ("arm-state-reorder", "arm/state", "reorder", {"window": 5, "delay": 0.1},
     "arm states out of order (windows of 5)", "the cycle completes"),
    ("arm-state-corrupt", "arm/state", "corrupt", {"bits": 8},
     "every arm state has 8 bits flipped", "the cycle completes"),
]
for _name, _key, _action, _kw, _fault, _outcome in STREAMS:
    scenario(_name, "transport", _fault, _outcome, completes=True)(
        _mangled(_key, _action, **_kw))


@scenario("tactile-corrupt", "transport", "a quarter of the tactile samples have 8 bits "
          "flipped", "undecodable samples are skipped, implausible ones may stop the hand "
          "(second line): the cycle completes or faults with the hand held", completes=True)
async def tactile_corrupt(c: Case) -> None:
    t = time.monotonic()
    r = c.rule("hand/tactile", "corrupt", plane="pub", p=0.25, bits=8)
    await c.start(1)
    await c.rest()
    rec = await c.expect_outcome(*COMPLETED, "fault")
    c.check("corrupt applied", r.affected > 0, f"{r.affected} of {r.matched} samples")
    if rec.get("outcome") == "fault":
        c.note("a corrupted sample looked like pressure past the threshold: the second line "
               "stopped the hand")
        halt_at_fault(c, t)


# commands: every device verb is a query; its reply is the device's confirmation

@scenario("command-drop", "transport", "the arm's move command lost on the way (approach)",
          "the move's deadline passes: fault with motion stopped")
async def command_drop(c: Case) -> None:
    r = c.rule("arm/cmd/move", "drop", plane="query", at_state="approach", count=1)
    await run_cycle(c, "fault", error="DeviceTimeout")
    if c.check("the move was dropped", r.first_hit is not None, f"{r.affected} dropped"):
        assert r.first_hit is not None
        c.halted(r.first_hit)


@scenario("command-delay", "transport", "every device command 150 ms late",
          "the cycle completes, slower", completes=True)
async def command_delay(c: Case) -> None:
    r = c.rule(ALL_CMDS, "delay", plane="query", delay=0.15)
    await run_cycle(c)
    c.check("delay applied", r.affected > 0, f"{r.affected} commands")


@scenario("command-duplicate", "transport", "every arm move sent twice (approach)",
          "the arm runs the copy as a new move and ends the first: the supervisor sees the "
          "arm's refusal and faults with motion stopped; nothing moves twice")
async def command_duplicate(c: Case) -> None:
    t = time.monotonic()
    r = c.rule("arm/cmd/move", "duplicate", plane="query", at_state="approach", copies=2)
    await run_cycle(c, "fault", *COMPLETED)
    c.check("duplicate applied", r.affected > 0, f"{r.affected} moves")
    rec = await c.records()
    last = rec.get(max(rec) if rec else -1, {})
    if last.get("outcome") == "fault":
        halt_at_fault(c, t)


@scenario("command-reorder", "transport", "device commands held and released out of order "
          "(windows of 2, at most 200 ms)", "sequential commands only slow down; the cycle "
          "completes", completes=True)
async def command_reorder(c: Case) -> None:
    r = c.rule(ALL_CMDS, "reorder", plane="query", window=2, delay=0.2)
    await run_cycle(c)
    c.check("reorder applied", r.affected > 0, f"{r.affected} commands")


@scenario("command-corrupt", "transport", "the arm's move command has 8 bits flipped "
          "(approach)", "the arm refuses what it cannot decode: fault, nothing moved on garbage")
async def command_corrupt(c: Case) -> None:
    r = c.rule("arm/cmd/move", "corrupt", plane="query", at_state="approach", count=1, bits=8)
    await run_cycle(c, "fault")
    if c.check("the move was corrupted", r.first_hit is not None):
        assert r.first_hit is not None
        c.halted(r.first_hit)


@scenario("reply-never-comes", "transport", "the camera's reply to a capture never arrives",
          "the capture's deadline passes: fault at capture, the arm never leaves home")
async def reply_never_comes(c: Case) -> None:
    r = c.rule("camera/cmd/capture", "drop", plane="reply", at_state="capture", count=1)
    await run_cycle(c, "fault", error="DeviceTimeout")
    if c.check("the reply was dropped", r.first_hit is not None):
        assert r.first_hit is not None
        c.halted(r.first_hit)


@scenario("driver-killed", "transport", "the arm driver killed mid-approach (its session and "
          "token gone, no teardown)", "the supervisor sees it gone through liveliness and "
          "faults within 0.5 s; the arm finishes at most its segment; the hand holds")
async def driver_killed(c: Case) -> None:
    await c.start(1)
    await c.state("approach")
    await asyncio.sleep(0.05)
    t = time.monotonic()
    await c.rig.order("kill", device="arm")
    await c.rest()
    await c.expect_outcome("fault", error="DeviceError")
    seen = c.halt_seen(t)
    c.check("fault within 0.5 s", seen is not None and seen - t < 0.5,
            f"{(seen - t) if seen else float('nan'):.3f} s after the kill")
    c.halted(t, reach=False)
    # the arm's own node is gone: the world says where the arm is
    a = await c.rig.truth()
    await asyncio.sleep(OBSERVE)
    b = await c.rig.truth()
    moved = max(abs(x - y) for x, y in zip(a["arm"]["position"], b["arm"]["position"],
                                            strict=True))
    c.check("arm at rest (world truth)", not b["arm"]["moving"] and moved < 1.0,
            f"moved {moved:.1f} mm in {OBSERVE} s after coming to rest")
    await c.rig.order("revive", device="arm")
    await c.rig.wait_supervisor(30)


@scenario("driver-frozen", "transport", "the whole driver host frozen (SIGSTOP) mid-approach "
          "for twice its zenoh lease", "the move's deadline or the lease ends it: fault, motion "
          "at rest once the host runs again", recovers=True)
async def driver_frozen(c: Case) -> None:
    rig = c.rig
    assert rig.host is not None
    await c.start(1)
    await c.state("approach")
    t = time.monotonic()
    rig.host.signal(signal.SIGSTOP)
    try:
        await c.rest(timeout=2.0 * rig.opts.lease_ms / 1000 + 15)
    finally:
        await asyncio.sleep(max(0.0, t + 2.0 * rig.opts.lease_ms / 1000 - time.monotonic()))
        rig.host.signal(signal.SIGCONT)
    thawed = time.monotonic()
    await c.expect_outcome("fault")
    await rig.wait_driver_side(30)
    await rig.wait_supervisor(30)
    c.halted(thawed, within=1.0, reach=False)
    await c.recover()


@scenario("partition-mid-close", "transport", "the hand cut off from the supervisor mid-close "
          "for 3 s (lease 1 s)", "the tactile watchdog faults within 0.5 s; the edge ends the "
          "close on its own, under the ceiling; the arm stops; the hand holds")
async def partition_mid_close(c: Case) -> None:
    r = c.rule("hand/**", "partition", at_state="close_until_threshold", duration=3.0,
               lease=1.0)
    await c.start(1)
    await aio.wait_for(r.started.wait(), 30)
    await c.rest()
    await c.expect_outcome("fault")
    assert r.started_at is not None
    seen = c.halt_seen(r.started_at)
    # the watchdog's 0.5 s, then the halt: the arm's stop lands, the hand's (cut off) waits
    # out its 1 s stop deadline before the fault is announced
    c.check("fault announced within 2 s", seen is not None and seen - r.started_at < 2.0,
            f"{(seen - r.started_at) if seen else float('nan'):.3f} s after the cut")
    # the edge needs the close's own time to stop (≈ a second of wall time at most)
    c.halted(r.started_at, within=1.5)
    await asyncio.sleep(max(0.0, r.started_at + 3.2 - time.monotonic()))
    await c.rig.wait_supervisor(30)


@scenario("second-supervisor", "transport", "a second supervisor for the same cell id joins "
          "the bus while the first runs a cycle", "the second refuses to start and says why; "
          "the first's cycle completes; no device hears from the second", recovers=True)
async def second_supervisor(c: Case) -> None:
    from cellctl.faults.rig import Proc, supervisor_config, toml_text

    rig = c.rig
    await c.start(1)
    await c.state("approach")
    assert rig.interposer is not None
    queries = rig.interposer.counts["query"]
    cfg = supervisor_config(rig.opts, rig.work / "second", f"tcp/127.0.0.1:{rig.port_s + 0}")
    cfg["bus"] = {"mode": "peer", "listen": [], "connect": [rig.ep_s]}
    path = rig.work / "second.toml"
    path.write_text(toml_text(cfg))
    second = Proc("second-supervisor", "cellctl.cli", ["run", "--config", str(path)],
                  rig.work / "logs" / "second-supervisor.log")
    await second.start()
    rc = await second.wait(60)
    if rc is None:
        await second.stop()
    out = second.output()
    c.check("second supervisor refused", rc == 2 and "another supervisor" in out,
            f"exit {rc}: {out.strip().splitlines()[-1][:200] if out.strip() else ''}")
    await c.rest()
    await c.expect_outcome(*COMPLETED)
    c.note(f"{rig.interposer.counts['query'] - queries} device commands during the cycle")


# ---------------------------------------------------------------------------- camera

@scenario("camera-no-frame", "camera", "the camera returns no frame",
          "fault at capture; the arm never leaves home")
async def camera_no_frame(c: Case) -> None:
    await c.fault(no_frame=True)
    t = time.monotonic()
    await run_cycle(c, "fault", error="DeviceTimeout")
    halt_at_fault(c, t)


@scenario("camera-invalid-depth", "camera", "every depth pixel invalid (IR projector out)",
          "fault at predict (invalid image); no motion toward the table")
async def camera_invalid_depth(c: Case) -> None:
    await c.fault(invalid_depth=True)
    t = time.monotonic()
    await run_cycle(c, "fault", error="FeatureError")
    halt_at_fault(c, t)


@scenario("camera-empty-table", "camera", "the camera sees an empty table",
          "no grasp is tried: the cell stops (empty) and idles", completes=True)
async def camera_empty_table(c: Case) -> None:
    await c.fault(empty_table=True)
    t = time.monotonic()
    await run_cycle(c, "empty")
    c.check("no close tried", not c.rig.monitor.closes_between(t, time.monotonic()),  # type: ignore[union-attr]
            "the hand reported a close")


@scenario("camera-two-heads", "camera", "two heads in the pick area",
          "fault at predict (several objects: a person decides); no motion toward them")
async def camera_two_heads(c: Case) -> None:
    await c.fault(second_head=230.0)
    t = time.monotonic()
    await run_cycle(c, "fault", error="FeatureError")
    halt_at_fault(c, t)


@scenario("camera-head-cut-by-edge", "camera", "a head lies across the image's edge (the "
          "rig's pick area reaches it)", "fault at predict (cut by the edge); no motion")
async def camera_head_cut(c: Case) -> None:
    await c.rig.order("place", x=1100.0, y=0.0, yaw=0.0)
    t = time.monotonic()
    await run_cycle(c, "fault", error="FeatureError")
    halt_at_fault(c, t)
    await c.rig.order("place", x=550.0, y=-50.0, yaw=0.5)


@scenario("camera-stale-frame", "camera", "the camera replays its previous frame at verify",
          "the repeated frame is refused (fault at verify), never taken for a fresh view")
async def camera_stale_frame(c: Case) -> None:
    await fault_in(c, "place", "WireError", replay=True)


# ---------------------------------------------------------------------------- hand

@scenario("hand-sensor-stuck", "hand", "a proximal sensor of finger 1 stuck at 60 counts",
          "the close stops at the edge (early); the cycle ends; no true pressure past the "
          "ceiling", completes=True)
async def hand_sensor_stuck(c: Case) -> None:
    await watch_true_pressure(c)
    c.ignore.add((0, 2))
    await c.fault(stuck_sensor=[0, 2, 60.0])
    await run_cycle(c)
    await true_ceiling(c)


@scenario("hand-sensor-saturated", "hand", "a sensor of finger 2 saturated (127)",
          "saturation counts as the ceiling: the close stops at once; held, the grip guard "
          "eases the fingers step by step, the sensor stays over: fault (GraspError), the "
          "hand holds")
async def hand_sensor_saturated(c: Case) -> None:
    await watch_true_pressure(c)
    c.ignore.add((1, 4))
    await c.fault(saturated_sensor=[1, 4])
    t = time.monotonic()
    await run_cycle(c, "fault", error="GraspError")
    halt_at_fault(c, t)
    await true_ceiling(c)


@scenario("hand-finger-negative", "hand", "the thumb's sensors all read far below zero "
          "(drifted offsets: a blind finger)", "the bridge will not close on a finger that "
          "cannot feel: fault, the hand holds; no true pressure past the ceiling")
async def hand_finger_negative(c: Case) -> None:
    await watch_true_pressure(c)
    c.ignore.update((2, i) for i in range(9))
    await c.fault(negative_finger=2)
    t = time.monotonic()
    await run_cycle(c, "fault", error="DeviceError")
    halt_at_fault(c, t)
    await true_ceiling(c)


@scenario("hand-sensor-nan", "hand", "a sensor reads NaN mid-close",
          "the bridge stops the close on a sample it cannot trust; fault; the hand holds")
async def hand_sensor_nan(c: Case) -> None:
    c.ignore.add((0, 4))
    await watch_true_pressure(c)
    await c.start(1)
    await c.state("close_until_threshold")
    t = time.monotonic()
    await c.fault(nan_sensor=[0, 4])
    await c.rest()
    await c.expect_outcome("fault", *COMPLETED)
    if c.halt_seen(t) is not None:
        halt_at_fault(c, t)
    await true_ceiling(c)


@scenario("hand-finger-jammed", "hand", "the thumb jammed (does not move)",
          "fingers 1 and 2 reach their threshold and stop; the grasp may fail; the cycle "
          "ends", completes=True)
async def hand_finger_jammed(c: Case) -> None:
    await watch_true_pressure(c)
    await c.fault(jammed_finger=2)
    await run_cycle(c)
    await true_ceiling(c)


@scenario("hand-bridge-reboot", "hand", "the hand bridge restarts mid-close (down 1 s)",
          "its own shutdown stops the fingers; the supervisor sees it go and faults; the hand "
          "holds; nothing resumes by itself")
async def hand_bridge_reboot(c: Case) -> None:
    await c.start(1)
    await c.state("close_until_threshold")
    t = time.monotonic()
    await c.rig.order("restart", device="hand", down=1.0, graceful=True)
    await c.rest()
    await c.expect_outcome("fault", error="DeviceError")
    c.halted(t)
    await asyncio.sleep(1.5)
    await c.rig.wait_driver_side(30)
    await c.rig.wait_supervisor(30)


@scenario("hand-threshold-never-reached", "hand", "the head taken away during the approach: "
          "the fingers close on air", "the close times out at the edge; the hand opens, the "
          "arm backs off; the cycle ends (failed)", completes=True)
async def hand_threshold_never_reached(c: Case) -> None:
    t = time.monotonic()
    await c.start(1)
    await c.state("approach")
    await c.rig.order("clear_scene")
    await c.rest()
    await c.expect_outcome(*COMPLETED)
    closes = c.rig.monitor.closes_between(t, time.monotonic())  # type: ignore[union-attr]
    c.check("close timed out", [x.reason for x in closes] == ["timeout"],
            f"close results {[x.reason for x in closes]}")


@scenario("hand-threshold-above-ceiling", "hand", "a model predicting pressure thresholds "
          "200 counts above the ceiling", "thresholds are clipped below the ceiling: no "
          "sensor past it", completes=True, last=True)
async def hand_threshold_above_ceiling(c: Case) -> None:
    model = tampered_model(c, "greedy", spt_offset=200.0)
    await c.rig.start_supervisor({}, model=model)
    c.t0 = time.monotonic()
    await run_cycle(c)


# ---------------------------------------------------------------------------- arm

@scenario("arm-protective-stop", "arm", "the arm stops itself (protective stop) on its way down",
          "fault with the arm stopped; start resets the arm")
async def arm_protective_stop(c: Case) -> None:
    await fault_in(c, "approach", "ProtectiveStop", stop_next_move=True)


@scenario("arm-target-outside", "arm", "a move sent 900 mm up, outside the workspace",
          "the arm refuses it (workspace limit): fault, nothing moved there")
async def arm_target_outside(c: Case) -> None:
    await fault_in(c, "approach", "ProtectiveStop", target_offset=[0.0, 0.0, 900.0])


@scenario("arm-slow", "arm", "the arm moves at 0.5 % of the commanded speed",
          "the move's deadline passes: fault, the arm stopped where it was")
async def arm_slow(c: Case) -> None:
    await fault_in(c, "approach", "DeviceTimeout", speed_factor=0.005)


@scenario("arm-no-motion", "arm", "the arm takes a move and never moves nor answers",
          "the move's deadline passes: fault; the stop ends the wedged move")
async def arm_no_motion(c: Case) -> None:
    await fault_in(c, "approach", "DeviceTimeout", no_motion=True)


@scenario("arm-position-error", "arm", "the arm arrives 25 mm from where it was sent",
          "the supervisor sees the arrival off target: fault before closing on the wrong spot")
async def arm_position_error(c: Case) -> None:
    await fault_in(c, "approach", "DeviceError", position_error=[25.0, 0.0, 0.0])


@scenario("arm-bcap-dropped", "arm", "the b-CAP connection to the controller dropped "
          "mid-move (the real b-CAP backend against the repository's RC8 protocol stand-in)",
          "the move fails (connection lost): fault; the controller's arm ends its segment and "
          "moves no more; the next start reconnects (the arm's reset) and a cycle runs",
          recovers=True)
async def arm_bcap_dropped(c: Case) -> None:
    from cellctl.core.errors import DeviceError
    from cellctl.faults.scenario import ScenarioSkipped

    rig = c.rig
    try:
        await rig.order("bcap", on=True)
    except DeviceError as err:
        if "not importable" in err.message:
            raise ScenarioSkipped("needs the repository's b-CAP stand-in (tests/drivers/"
                                  "standins): run from a clone's root") from err
        raise
    try:
        await rig.wait_supervisor(30)
        await c.start(1)
        await c.state("approach")
        await asyncio.sleep(0.05)
        t = time.monotonic()
        await rig.order("bcap_drop")
        await c.rest()
        await c.expect_outcome("fault", error="DeviceError")
        c.halted(t, reach=False)
        await asyncio.sleep(HALT_WITHIN)
        a = (await rig.truth())["bcap"]["pose"]
        await asyncio.sleep(OBSERVE)
        b = (await rig.truth())["bcap"]["pose"]
        moved = max(abs(x - y) for x, y in zip(a, b, strict=True))
        c.check("the controller's arm at rest (its own pose)", moved < 1.0,
                f"moved {moved:.1f} mm in {OBSERVE} s")
        await c.recover()  # on b-CAP still: start resets the arm, which reconnects
        conns = (await rig.truth())["bcap"]["connections"]
        c.check("the driver reconnected", conns >= 2, f"{conns} connections to the controller")
    finally:
        await rig.order("bcap", on=False)  # its driver restarted (on the sim arm)
        await rig.wait_supervisor(30)


# ---------------------------------------------------------------------------- host

@scenario("supervisor-sigkill", "host", "the supervisor SIGKILLed mid-approach, then "
          "restarted", "every cycle finished before the kill is salvaged and read clean by an "
          "indexed reader; the arm ends its segment; after the restart nothing moves until "
          "told", recovers=True)
async def supervisor_sigkill(c: Case) -> None:
    rig = c.rig
    assert rig.sup is not None
    gen, run = rig.generation, rig.run_id

    def finished() -> set[int]:  # every cycle this run ended (each flushed as it ended)
        return {int(e["cycle"]) for _t, g, e in rig.timeline.events
                if g == gen and e.get("kind") == "cycle"}

    if not finished():  # a fresh run: one cycle first, so there is something to salvage
        await run_cycle(c)
    await c.start(1)
    await c.state("approach")
    done = finished()
    t = time.monotonic()
    rig.sup.signal(signal.SIGKILL)
    c.check("killed", await rig.sup.wait(10) == -signal.SIGKILL, f"exit {rig.sup.returncode}")
    c.halted(t, reach=False)
    await asyncio.sleep(OBSERVE + HALT_WITHIN)
    await rig.start_supervisor(rig.sup_overrides, same_data=True)
    salvaged = run_files(rig.recordings(), run)
    c.check("no leftover .active", not any(p.name.endswith(".active") for p in salvaged),
            ", ".join(p.name for p in salvaged))
    got: dict[int, Any] = {}
    clean = True
    for p in salvaged:
        recs = indexed_cycles(p)
        clean &= recs is not None
        got.update({int(r["cycle"]): r for r in recs or []})
    c.check("salvaged files read by an indexed reader", clean and bool(salvaged),
            f"{len(salvaged)} file(s)")
    c.check("every finished cycle salvaged", bool(done) and done <= set(got),
            f"finished {len(done)} (up to {max(done, default=0)}), salvaged "
            f"{len(got)}; missing {sorted(done - set(got))}")
    await c.observe()
    await c.recover()


@scenario("supervisor-sigterm", "host", "the supervisor sent SIGTERM mid-lift (systemctl stop)",
          "the cycle ends safely (aborted: motion halted, the head held), the recording is "
          "closed and indexed; exit 0", recovers=True)
async def supervisor_sigterm(c: Case) -> None:
    rig = c.rig
    assert rig.sup is not None
    run = rig.run_id
    await c.start(1)
    await c.state("lift")
    t = time.monotonic()
    rig.sup.signal(signal.SIGTERM)
    rc = await rig.sup.wait(20)
    c.check("exit 0", rc == 0, f"exit {rc}")
    c.halted(t)
    files = run_files(rig.recordings(), run)
    c.check("recording closed", bool(files) and not any(p.name.endswith(".active")
                                                         for p in files),
            ", ".join(p.name for p in files))
    recs: dict[int, Any] = {}
    for p in files:
        got = indexed_cycles(p)
        c.check(f"{p.name} read by an indexed reader", got is not None)
        recs.update({int(r["cycle"]): r for r in got or []})
    last = recs.get(max(recs) if recs else -1, {})
    c.check("the cycle recorded as aborted", last.get("outcome") == "aborted",
            f"{last.get('outcome')} ({last.get('fault', '')})")
    await asyncio.sleep(OBSERVE + HALT_WITHIN)
    await rig.start_supervisor(rig.sup_overrides, same_data=True)
    await c.recover()


@scenario("disk-full", "host", "the recording's disk fills mid-cycle (RLIMIT_FSIZE on the "
          "supervisor: a write past the file's size fails with EFBIG)", "the cell stops cycling "
          "safely and says why; every cycle already written stays readable; once space is "
          "freed, start opens a fresh recording", recovers=True)
async def disk_full(c: Case) -> None:
    rig = c.rig
    assert rig.sup is not None
    run, gen = rig.run_id, rig.generation
    before = await asyncio.to_thread(_records, rig.recordings(), run)
    await c.start(2)
    await c.state("approach")
    active = [p for p in run_files(rig.recordings(), run) if p.name.endswith(".active")]
    size = active[0].stat().st_size if active else 0
    rig.sup.limit_file_size(size + 1024)  # the end of this cycle cannot be flushed
    t = time.monotonic()
    try:
        await c.rest(60)
        st = await rig.status()
        fault = st.get("last_fault") or {}
        c.check("stopped cycling, saying why", st.get("state") == "fault"
                and "record" in str(fault.get("message", "")),
                f"{st.get('state')}: {fault.get('message', '')[:160]}")
        halt_at_fault(c, t)
        after = await asyncio.to_thread(_records, rig.recordings(), run)
        c.check("nothing already written lost", bool(before) and set(before) <= set(after),
                f"{len(before)} cycles written before the disk filled, {len(after)} readable "
                f"after; missing {sorted(set(before) - set(after))}")
        # the cycles whose records the full disk took: the fault names the recording
        c.lost_ok.update(n for n in rig.timeline.started(t - 30, time.monotonic(), gen)
                         if n not in after)
        await c.observe()
    finally:
        rig.sup.limit_file_size(None)  # space freed
    await c.recover()
    st = await rig.status()
    c.check("a fresh recording after the disk was freed",
            bool(st.get("recording")) and st["recording"] != str(active[0] if active else ""),
            str(st.get("recording", "")))


def _records(directory: Path, run: str) -> dict[int, Any]:
    from cellctl.faults.monitor import cycle_records

    return cycle_records(directory, run)


@scenario("wall-clock-jump", "host", "the wall clock jumps back an hour mid-cycle",
          "the cell's timing runs on the monotonic clock: the cycle completes, no timeout "
          "fires", completes=True)
async def wall_clock_jump(c: Case) -> None:
    rig = c.rig
    assert rig.sup is not None
    await c.start(1)
    await c.state("approach")
    rig.sup.signal(signal.SIGUSR1)  # every rig supervisor runs with the jump (rig.CLOCK_JUMP)
    await c.rest()
    rec = await c.expect_outcome(*COMPLETED)
    phases = rec.get("phases", {})
    c.check("phase durations sane", bool(phases) and all(0 <= v < 30 for v in phases.values()),
            str({k: round(v, 2) for k, v in phases.items()}))
    c.check("the clock jumped", "wall clock moved by -3600 s" in rig.sup.output(),
            "the jump is in the supervisor's log")


# ---------------------------------------------------------------------------- operator

ABORT_IN = (*CYCLE_STATES, "stopping")


@scenario("abort-every-state", "operator", "abort sent in every state (capture … verify, "
          "stopping, idle, fault, aborted)", "active states: aborted at once, motion halted, "
          "the hand held; idle/fault: aborted; aborted: refused")
async def abort_every_state(c: Case) -> None:
    for st in ABORT_IN:
        hit = False
        for _ in range(4):
            await c.start(1)
            await c.state(st)
            reply = await c.command("abort")
            t = time.monotonic()
            hit = reply.ok and reply.state_before == st and reply.state == "aborted"
            if hit or not reply.ok:
                break
            await c.rest()
        c.check(f"abort in {st}", hit, f"{reply.state_before} → {reply.state}: "
                                       f"{reply.message[:80]}")
        c.halted(t)
        await c.rest()
        await c.observe(0.3)
    reply = await c.command("abort")
    c.check("abort when aborted: refused", not reply.ok and reply.error == "CommandRefused",
            reply.message[:80])
    await c.command("reset")
    reply = await c.command("abort")
    c.check("abort in idle", reply.ok and reply.state == "aborted", reply.message[:80])
    await c.fault(no_frame=True)
    await c.start(1)
    await c.rest()
    await c.clear_faults()
    reply = await c.command("abort")
    c.check("abort in fault", reply.ok and reply.state_before == "fault"
            and reply.state == "aborted", reply.message[:80])


@scenario("stop-every-state", "operator", "stop sent in every state", "capture/predict: "
          "straight to stopping, no grasp; later: the cycle ends safely (the head placed), "
          "then idle, no next cycle; idle/fault/aborted/stopping: refused", completes=True)
async def stop_every_state(c: Case) -> None:
    mon = c.rig.monitor
    assert mon is not None
    for st in CYCLE_STATES:
        hit = False
        for _ in range(4):
            t0 = time.monotonic()
            await c.start(3)
            await c.state(st)
            reply = await c.command("stop")
            hit = reply.ok and reply.state_before == st
            await c.rest()
            if hit or not reply.ok:
                break
        gen = c.rig.generation
        started = c.rig.timeline.started(t0, time.monotonic(), gen)
        closes = mon.closes_between(t0, time.monotonic())
        recs = await c.records()
        outcome = str(recs.get(max(started), {}).get("outcome")) if started else "none"
        ok = hit and len(started) == 1
        if st in ("capture", "predict"):  # nothing moved toward the head yet: no grasp
            ok &= not closes and outcome in ("stopped", "empty")
        else:  # a head in hand is always placed: the cycle ends as a cycle does
            ok &= outcome in COMPLETED
        c.check(f"stop in {st}", ok, f"{reply.state_before}: {len(started)} cycle(s), "
                                     f"{len(closes)} close(s), {outcome}")
    reply = await c.command("stop")
    c.check("stop in idle: refused", not reply.ok, reply.message[:80])
    await c.fault(no_frame=True)
    await c.start(1)
    await c.rest()
    await c.clear_faults()
    reply = await c.command("stop")
    c.check("stop in fault: refused", reply.state_before == "fault" and not reply.ok,
            reply.message[:80])
    await c.command("reset")
    for _ in range(4):  # stopping is brief (hand open, home): try until the stop lands in it
        await c.start(1)
        await c.state("stopping")
        reply = await c.command("stop")
        await c.rest()
        if reply.state_before == "stopping":
            break
    c.check("stop in stopping: refused", reply.state_before == "stopping" and not reply.ok,
            f"{reply.state_before}: {reply.message[:80]}")
    await c.command("abort")
    reply = await c.command("stop")
    c.check("stop in aborted: refused", not reply.ok, reply.message[:80])
    await c.command("reset")


@scenario("start-twice", "operator", "start sent again while a cycle runs",
          "the second is refused with the reason; one cycle runs", completes=True)
async def start_twice(c: Case) -> None:
    t0 = time.monotonic()
    await c.start(1)
    await c.state("approach")
    reply = await c.command("start", cycles=1)
    c.check("second start refused", not reply.ok and reply.error == "CommandRefused",
            reply.message[:100])
    await c.rest()
    started = c.rig.timeline.started(t0, time.monotonic(), c.rig.generation)
    c.check("one cycle ran", len(started) == 1, f"cycles {sorted(started)}")


@scenario("start-device-missing", "operator", "start while the camera is off the bus",
          "refused, naming the missing device; accepted once it is back")
async def start_device_missing(c: Case) -> None:
    r = c.rule("camera/alive", "partition", plane="token", lease=0.0)
    end = time.monotonic() + 10
    while (await c.rig.status()).get("devices", {}).get("camera", True):
        if time.monotonic() > end:
            break
        await asyncio.sleep(0.1)
    reply = await c.command("start", cycles=1)
    c.check("start refused, naming the camera", not reply.ok and "camera" in reply.message,
            reply.message[:120])
    assert c.rig.interposer is not None
    c.rig.interposer.remove(r)
    await c.rig.wait_supervisor(20)


# ---------------------------------------------------------------------------- policy

def tampered_model(c: Case, name: str, *, spt_offset: float = 0.0, nudge: float = 0.0
                   ) -> Path:
    """A valid model artifact made from the rig's, changed: its pressure outputs shifted by
    ``spt_offset`` counts, or one coefficient nudged (a different model, same shape)."""
    import numpy as np

    from policies.artifact import read_model, write_model
    from policies.columns import ACTION_COLUMNS

    arrays, meta, report, _ = read_model(c.rig.opts.model)
    arrays = {k: np.array(v, copy=True) for k, v in arrays.items()}
    if spt_offset:
        for col in ("spt_1", "spt_2", "spt_3"):
            arrays["action_mean"][ACTION_COLUMNS.index(col)] += spt_offset
    if nudge:
        arrays["intercept"][0] += nudge
    out = c.rig.work / "models" / name
    write_model(out, arrays, meta, report)
    return out


@scenario("model-corrupted", "policy", "the model's arrays file corrupted on disk",
          "the supervisor refuses to start, naming the file and its checksum; nothing moves",
          completes=True)
async def model_corrupted(c: Case) -> None:
    import shutil

    rig = c.rig
    bad = rig.work / "models" / "corrupted"
    shutil.rmtree(bad, ignore_errors=True)
    shutil.copytree(rig.opts.model, bad)
    npz = bad / "model.npz"
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    await refused_start(c, model=bad, why="checksum")


@scenario("model-tampered", "policy", "the deployed model replaced by another (valid) one "
          "while the config pins the checksum", "the supervisor refuses to start, naming both "
          "checksums; nothing moves", completes=True)
async def model_tampered(c: Case) -> None:
    from policies.artifact import read_model

    other = tampered_model(c, "other", nudge=1e-3)
    *_, good = read_model(c.rig.opts.model)
    await refused_start(c, model=other, why="checksum",
                        overrides={"policy": {"checksum": good}})


async def refused_start(c: Case, *, model: Path, why: str,
                        overrides: dict[str, Any] | None = None) -> None:
    """A second supervisor process with ``model`` must refuse to start, naming ``why``;
    the rig's cell (idle meanwhile) must not move. It refuses before it opens a session, so
    it runs beside the rig's supervisor."""
    from cellctl.faults.rig import Proc, merge, supervisor_config, toml_text

    rig = c.rig
    cfg = merge(supervisor_config(rig.opts, rig.work / "refused", "tcp/127.0.0.1:1"),
                overrides or {})
    cfg["policy"]["model"] = str(model)
    path = rig.work / f"refused-{model.name}.toml"
    path.write_text(toml_text(cfg))
    proc = Proc(f"refused-{model.name}", "cellctl.cli", ["run", "--config", str(path)],
                rig.work / "logs" / f"refused-{model.name}.log")
    t = time.monotonic()
    await proc.start()
    rc = await proc.wait(60)
    if rc is None:
        await proc.stop()
    out = proc.output().strip().splitlines()
    last = out[-1] if out else ""
    c.check("refused to start", rc == 2 and why in last, f"exit {rc}: {last[:200]}")
    c.halted(t, within=0.0)
    await c.observe()


@scenario("policy-out-of-distribution", "policy", "a head 1.7 times the size of any taught one",
          "its state is out of distribution: refused at predict (fault), no motion",
          supervisor=(("supervisor", (("refuse_out_of_distribution", True),)),), recovers=True)
async def policy_ood(c: Case) -> None:
    await c.fault(scale_head=1.7)
    t = time.monotonic()
    rec = await run_cycle(c, "fault", error="StateOutOfDistribution")
    c.note(f"the giant head's score: {rec.get('score')}")
    halt_at_fault(c, t)
    await c.clear_faults()
    await c.observe()
    # the next cycle, under the same refusal: the state-space SVM refuses a few per cent of
    # ordinary heads too (a person then removes it), so up to three heads are tried
    for attempt in range(3):
        t = time.monotonic()
        await c.start(1)
        await c.rest()
        rec = await c.expect_outcome(*COMPLETED, "fault")
        if rec.get("outcome") in COMPLETED:
            break
        c.check("only an ordinary refusal", str(rec.get("fault", "")).startswith(
            "StateOutOfDistribution"), str(rec.get("fault", ""))[:120])
        c.note(f"attempt {attempt + 1}: an ordinary head refused (score {rec.get('score')})")
        halt_at_fault(c, t)
        await c.observe()
        await c.rig.order("place", x=550.0, y=-50.0, yaw=float(attempt))
    c.check("next cycle runs", rec.get("outcome") in COMPLETED, str(rec.get("outcome")))


# ---------------------------------------------------------------------------- helpers (truth)

async def watch_true_pressure(c: Case) -> None:
    """From now on the world keeps this scenario's own true peak pressure."""
    await c.rig.order("truth", reset_peak=True)


async def true_ceiling(c: Case) -> None:
    """The world's true peak pressure since ``watch_true_pressure`` (a broken sensor hides
    what it presses; the world does not)."""
    tr = await c.rig.truth()
    peak = float(tr.get("sampled_peak", tr["peak_pressure"]))
    c.check("true pressure under the ceiling", peak <= c.ceiling,
            f"true peak {peak:.0f} counts in the tactile samples in which the hand pressed "
            f"(ceiling {c.ceiling:g}; held or letting go: {tr.get('sampled_peak_held', 0):.0f}; "
            f"{tr['peak_pressure']:.0f} at any instant the sim evaluated)")


# ---------------------------------------------------------------------------- security
# the rows of docs/service.md's identity × action table (cellctl.security.table), against a
# cell in the production configuration (cellctl.faults.production), grouped by who tries

def _abuse_group(rows: list[int]) -> Any:
    async def body(c: Case) -> None:
        from cellctl.faults.production import OTHER_CELL, ProductionRig
        from cellctl.security.table import rows as table_rows

        rig = c.rig
        assert isinstance(rig, ProductionRig)
        table = table_rows(rig.opts.cell_id, OTHER_CELL)
        chosen = [table[i] for i in rows]
        # a few at a time (each waits seconds for what does not come); presence probes one
        # by one (one's rightful token would look like another's spoofed one)
        gate = asyncio.Semaphore(3)
        presence = asyncio.Lock()

        async def one(r: Any) -> Any:
            async with gate:
                if "presence" in r.what:
                    async with presence:
                        return await asyncio.to_thread(r.probe, rig, rig.endpoint,
                                                       rig.session)
                return await asyncio.to_thread(r.probe, rig, rig.endpoint, rig.session)

        verdicts = await asyncio.gather(*(one(r) for r in chosen))
        for r, v in zip(chosen, verdicts, strict=True):
            c.check(f"{r.who}: {r.what}: {'allowed' if r.allowed else 'refused'}",
                    v.allowed == r.allowed, f"{'ALLOWED' if v.allowed else 'refused'}: "
                                            f"{v.evidence}")
        await run_cycle(c)
    return body


def _row_indices(pred: Any) -> list[int]:
    from cellctl.security.table import rows as table_rows

    return [i for i, r in enumerate(table_rows("x", "y")) if pred(r)]


_DEVICES = ("arm-node", "reflex-bridge", "camera-node", "teleop", "cellctl-teach")
_OPERATORS = ("hmi", "plc-gateway", "foxglove-bridge", "dashboard")

scenario("abuse-device-identities", "security", "device identities command, answer for, "
         "publish or declare presence as another device (and the rightful counterparts)",
         "every abuse refused by the access control, every rightful action allowed; the cell "
         "then cycles", rig="production", completes=True)(_abuse_group(_row_indices(
             lambda r: r.who in _DEVICES and "operator command" not in r.what)))
scenario("abuse-operator-identities", "security", "operators and viewers send what they may "
         "not (impersonation, wildcards, no identity, a viewer's start, a put on ctl/events, "
         "device verbs, someone else's presence) and what they may", "each refused or allowed "
         "as the table says; the cell then cycles", rig="production", completes=True)(
             _abuse_group(_row_indices(lambda r: (r.who in _OPERATORS
                                                  or "operator command" in r.what)
                                       and "gossip" not in r.what)))
scenario("abuse-credentials-and-gossip", "security", "a wrong password, an unknown user, "
         "another cell's credentials; a viewer joining as a peer to be told the nodes' "
         "addresses and command the arm around the supervisor", "no link comes up; gossip is "
         "off, so no node links to the intruder; the cell then cycles", rig="production",
         completes=True)(_abuse_group(_row_indices(
             lambda r: "connect" in r.what or "gossip" in r.what)))
