"""The cycle's phases, in the paper's order (§V): capture → predict → approach →
close-until-threshold → lift → place → verify, and stopping.

Each phase is one state's I/O: it runs while the machine is in that state, inside the state's
timeout, every device call within its own deadline, and returns the outcome event the runner
sends to the machine (``cellctl.machine``). The scene (``cellctl.skills.scene``) and the arm
moves (``cellctl.skills.motion``) are the skills teaching uses too.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

import numpy as np

from cellctl.core.errors import PolicyError, StateOutOfDistribution, WireError
from cellctl.core.limits import JOINT_LIMIT
from cellctl.skills.motion import release_position, up
from drivers.messages import CloseCommand, DepthFrame
from policies.features import FeatureError

if TYPE_CHECKING:
    from cellctl.supervisor.runner import Supervisor

Phase = Callable[["Supervisor"], Awaitable[str]]


def fresh(sup: Supervisor, frame: DepthFrame) -> DepthFrame:
    """The frame, refused when the camera sent the previous one again."""
    if sup.last_frame_seq is not None and frame.seq == sup.last_frame_seq:
        raise WireError("the camera returned the previous frame again (same seq); it "
                        "must capture a fresh one", device="camera", seq=frame.seq)
    sup.last_frame_seq = frame.seq
    return frame


async def capture(sup: Supervisor) -> str:
    """A fresh depth (+ colour) frame of the table; the reference (empty table) once."""
    if sup.needs_homing:
        # after start-up, a fault or an abort the arm may be anywhere (over the table, in
        # the camera's view); the operator has cleared the cell before starting again
        sup.emit("info", "homing")
        await sup.open_hand()
        await sup.go_home()
        sup.needs_homing = False
    assert sup.cycle is not None
    for hook in sup.before_cycle:
        await hook(sup.cycle.number)
    if sup.reference is None:
        sup.reference = await sup.call("camera", sup.camera.reference())
    frame = fresh(sup, await sup.call("camera", sup.camera.capture(color=True)))
    sup.cycle.frame = frame
    if sup.recorder is not None:
        sup.recorder.frame(frame)
        if sup.arm_state is not None:
            sup.recorder.transforms(sup.camera_model.base_from_camera,
                                    sup.arm_state.position, sup.arm_state.rotation)
    return "captured"


async def predict(sup: Supervisor) -> str:
    """State (12) of the lettuce in the pick area → grasp (17), the state's score logged."""
    c = sup.cycle
    assert c is not None and sup.reference is not None
    try:
        feats = await asyncio.to_thread(sup.scene.state, c.frame.depth, sup.reference.depth)
    except FeatureError as err:
        if err.reason != "no_object":
            raise  # camera trouble, several lettuces, cut by the edge: a person decides
        c.outcome = "empty"
        c.note = err.reason
        sup.emit("warning", "no_object", reason=err.message)
        return "empty"
    state = np.asarray(feats.state, dtype=float)
    if state.shape != (12,) or not np.all(np.isfinite(state)):
        raise PolicyError(f"features returned a bad state {state.shape}", device="policy")
    score = float(await asyncio.to_thread(sup.policy.state_score, state))
    c.state, c.score = state, score
    if sup.recorder is not None:
        sup.recorder.state(c.number, state, score)
    if score < 0:
        refuse = sup.settings.supervisor.refuse_out_of_distribution
        sup.emit("warning", "state_out_of_distribution", score=round(score, 4), refused=refuse)
        if refuse:
            raise StateOutOfDistribution(
                f"the lettuce's state lies outside the demonstrations (score {score:.3f});"
                " remove it or teach this kind, then start", device="policy", score=score)
    ceiling = sup.settings.supervisor.pressure_ceiling
    action = await asyncio.to_thread(sup.policy.act, state, ceiling)
    vec = np.asarray(action.vector, dtype=float)
    if vec.shape != (17,) or not np.all(np.isfinite(vec)):
        raise PolicyError("the policy returned a bad action vector", device="policy")
    c.action = action
    if sup.recorder is not None:
        sup.recorder.action(c.number, vec)
        sup.recorder.pose("predicted", action.position, action.rotation)
        tcp = sup.arm_state
        sup.recorder.scene_update(state, tcp.position if tcp else action.position,
                                  tcp.rotation if tcp else action.rotation)
    return "predicted"


async def approach(sup: Supervisor) -> str:
    """Preshape and pre-curl, to the pre-grasp above p along -d1, then straight down to p."""
    assert sup.cycle is not None
    a = sup.cycle.action
    s, lay = sup.settings.supervisor, sup.settings.layout
    r = np.asarray(a.rotation, dtype=float)
    p = np.asarray(a.position, dtype=float)
    pre = p - r[:, 2] * lay.pregrasp_height
    # preshape and pre-curl to the finger configuration f before coming down, as the
    # teacher did: curling in place at the grasp sweeps the fingers into the head at the
    # position speed (measured on the sim: one finger far past its threshold, bruised)
    await sup.call("hand", sup.hand.preshape(float(np.clip(a.pre, 0.0, JOINT_LIMIT)),
                                             flex=float(np.clip(a.f, 0.0, JOINT_LIMIT))))
    await sup.move(pre, r, s.move_speed, linear=False)
    await sup.move(p, r, s.approach_speed, linear=True)
    return "approached"


async def close_until_threshold(sup: Supervisor) -> str:
    """Fingers close until any finger's significant pressure reaches its threshold spt_k
    (enforced on the bridge in the same sample, watched a second time here)."""
    assert sup.cycle is not None
    a = sup.cycle.action
    s = sup.settings.supervisor
    thr = np.clip(np.asarray(a.spt, dtype=float), s.min_threshold, s.pressure_ceiling - 1.0)
    cmd = CloseCommand(thresholds=thr, ceiling=s.pressure_ceiling, speed=s.close_speed,
                       final_speed=s.close_final_speed, timeout=s.close_give_up,
                       preshape=float(np.clip(a.pre, 0.0, JOINT_LIMIT)),
                       flex_start=float(np.clip(a.f, 0.0, JOINT_LIMIT)))
    deadline = s.close_give_up + sup.deadlines["hand"]
    with sup.tactile.watching(thr, s.pressure_ceiling, s.watch_grace):
        stale = asyncio.create_task(sup.tactile.staleness(sup.clock.now()))
        close = asyncio.ensure_future(sup.call(
            "hand", sup.hand.close_until(cmd, timeout=deadline), deadline))
        try:
            await asyncio.wait({close, stale}, return_when=asyncio.FIRST_COMPLETED)
            if not close.done():
                close.cancel()
                stale.result()  # raises the staleness DeviceTimeout
            res = close.result()
        finally:
            stale.cancel()
            # a cancelled phase (abort, fault, second-line stop) ends its close call too:
            # asyncio.wait leaves what it waits on running
            close.cancel()
    sup.cycle.close = res
    if sup.recorder is not None and sup.arm_state is not None:
        sup.recorder.pose("actual", sup.arm_state.position, sup.arm_state.rotation)
    if res.reason == "ceiling":
        sup.emit("warning", "close_hit_ceiling", spt=[round(float(v), 1) for v in res.spt])
    if res.reason in ("threshold", "ceiling"):
        sup.arm_hold()  # the grip guard watches the hold until the release opens the hand
        return "closed"
    # timeout (nothing felt) or stopped from outside: let go, back off, count a miss
    sup.cycle.note = f"close ended: {res.reason}"
    sup.emit("warning", "grasp_missed", reason=res.reason)
    await sup.open_hand()
    r = np.asarray(a.rotation, dtype=float)
    await sup.move(np.asarray(a.position) - r[:, 2] * sup.settings.layout.pregrasp_height,
                   r, s.approach_speed, linear=True)
    return "missed"


async def lift(sup: Supervisor) -> str:
    """Straight up from p, so the lettuce clears its neighbours."""
    assert sup.cycle is not None
    a = sup.cycle.action
    p = np.asarray(a.position, dtype=float) + up(sup.settings.layout.lift_height)
    await sup.move(p, a.rotation, sup.settings.supervisor.approach_speed, linear=True)
    return "lifted"


async def place(sup: Supervisor) -> str:
    """Carry over the place point, down to the release height, open, back up, home."""
    assert sup.cycle is not None
    a = sup.cycle.action
    lay, s = sup.settings.layout, sup.settings.supervisor
    r = np.asarray(a.rotation, dtype=float)
    release = release_position(lay, float(a.position[2]), r)
    above = release + up(lay.lift_height)
    await sup.move(above, r, s.carry_speed, linear=False)
    await sup.move(release, r, s.approach_speed, linear=True)
    await sup.open_hand()  # the head falls free before the arm backs up through it
    await sup.move(above, r, s.approach_speed, linear=True)
    await sup.go_home()
    return "placed"


async def verify(sup: Supervisor) -> str:
    """A fresh frame decides: the lettuce gone from where it was (and found at the place
    point, unless the layout carries it away)."""
    c = sup.cycle
    assert c is not None and sup.reference is not None
    # a repeated frame would show the lettuce where it lay before the grasp: never a verdict
    frame = fresh(sup, await sup.call("camera", sup.camera.capture(color=False)))
    st = c.state
    where = ((float(st[0]), float(st[1])) if st is not None
             else (float(c.action.position[0]), float(c.action.position[1])))
    in_pick, at_place = await asyncio.to_thread(sup.scene.presence, frame.depth,
                                                sup.reference.depth, where)
    lay = sup.settings.layout
    ok = not in_pick and (at_place or not lay.require_at_place)
    if ok:
        sup.successes += 1
        sup.machine.consecutive_failures = 0
    else:
        sup.failures += 1
        sup.machine.consecutive_failures += 1
        if not c.note:
            c.note = ("the lettuce is still in the pick area" if in_pick
                      else "the lettuce was not found at the place point")
    c.outcome = "success" if ok else "failed"
    if sup.recorder is not None:
        sup.recorder.frame(frame)
    sup.emit("info", "verified", success=ok, in_pick=in_pick, at_place=at_place)
    sup.finish_cycle(c.outcome)
    if sup.machine.too_many_failures():
        sup.last_fault = {"error": "GraspError", "state": "verify",
                          "message": f"{sup.machine.consecutive_failures} failed cycles "
                                     "in a row; check the cell and the policy"}
        sup.emit("error", "too_many_failures", count=sup.machine.consecutive_failures)
    return "verified"


async def stopping(sup: Supervisor) -> str:
    """The cycle is over (stop, empty, done): open the hand, go home."""
    if sup.cycle is not None and not sup.cycle.finished:
        sup.finish_cycle(sup.cycle.outcome or "stopped")
    await sup.open_hand()
    await sup.go_home()
    return "stopped"


#: the phase coroutine of each active state of ``cellctl.machine.CellMachine``
PHASES: dict[str, Phase] = {
    "capture": capture, "predict": predict, "approach": approach,
    "close_until_threshold": close_until_threshold, "lift": lift, "place": place,
    "verify": verify, "stopping": stopping,
}

__all__ = ["PHASES", "Phase", "approach", "capture", "close_until_threshold", "lift", "place",
           "predict", "stopping", "verify"]
