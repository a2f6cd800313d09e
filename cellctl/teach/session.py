"""Teaching session (paper §V-A/B): follow a teleop device, record demonstrations durably.

Teleop protocol
---------------
Any 6-DOF teleop device (the STEM controllers are one) publishes
:class:`drivers.messages.TeleopInput` on ``cell/<id>/teleop/input``: the commanded TCP pose
(base frame, mm, rotation columns [d2 d3 d1]), the requested preshape and finger flex (rad), and
four buttons as *levels* (held = True; the session acts on their edges):

- pose: the arm follows the latest commanded pose. Latest target wins: while the arm is moving
  newer inputs only overwrite the pending target, so a stale pose is never queued behind.
- ``preshape``: set on the hand whenever it changes (not while a close runs).
- ``flex``: the finger configuration f. The ReFlex bridge has no free flex command, so it is
  applied as the close's pre-curl (``CloseCommand.flex_start``), which is what f means in the
  action: the flex the fingers are pre-curled to before closing.
- ``close`` held: the hand closes through the edge-enforced close (``HandClient.close_until``)
  with every threshold just under the configured hard ceiling, so the teacher decides when to
  stop and the bridge's ceiling still protects the food; releasing ``close`` stops the hand.
- ``grasp`` pressed: "this is the grasp" — the action is recorded now (arm pose → p, d1, d2, d3;
  joint state → pre; the pre-curl f; latest tactile sample → spt per finger, the paper's
  significant pressure) with an image.
- ``lift`` pressed: automatic from here, as the paper's LabVIEW flow did: lift, carry to the
  place point, an image before release, open, back home, an image after return, which also
  verifies the outcome (the lettuce gone from the pick area and present at the place point).
- ``release`` pressed: open the hand; a recorded grasp without a lift is withdrawn (retry).

A demonstration starts at the first input after the previous one ended with ``lift`` released
and the commanded pose moved away (``[teach] start_motion_mm``) from where the last one left it,
so a device that streams while it lies still does not start one: the initial image and the
state are captured then, before the arm moves — place the next head before moving the
controller. The session publishes :class:`TeachStatus` on
``cell/<id>/teleop/status`` (phase, demonstration number, outcome) for the teacher's display
and for the simulated teacher (``cellctl.sim_teacher``).

What the session sees is what running sees: the state at a demonstration's start and its verify
go through the cell's scene skill (``cellctl.skills.scene``), the arm moves and the release
height through its motion skill (``cellctl.skills.motion``), exactly as the supervisor's.

Durability: each finished demonstration is one CSV row (exactly
``policies.columns.DEMO_COLUMNS``, :class:`policies.dataset.DemoWriter`) written with flush +
fsync, its evaluation labels one row of ``<name>.labels.csv``, and its
states/actions/tactile/images/outcome one flushed chunk of the MCAP teaching log
(cellctl.recorder). A crash loses at most the demonstration in progress; a torn last line left
by a crash is cut off when the file is opened again.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.core import aio
from cellctl.core import log as cell_log
from cellctl.core.bus import PRIO_CONTROL, Inbox, publisher
from cellctl.core.clock import Clock, WallClock
from cellctl.core.config import Config
from cellctl.core.errors import CellError
from cellctl.core.geometry import rotation_angle_between
from cellctl.core.keys import DEVICES, Keys
from cellctl.core.limits import JOINT_LIMIT
from cellctl.settings import Settings
from cellctl.skills.devices import ArmLike, CameraLike, HandLike, device_clients
from cellctl.skills.devices import wait_for_devices as wait_on_bus
from cellctl.skills.motion import Mover, home, release_position, up
from cellctl.skills.scene import FeaturesLike, Scene
from cellctl.teach.demonstration import Annotator, Demonstration, grasp_action
from cellctl.teach.settings import TeachSettings, TeachStatus
from drivers.messages import (
    ArmState,
    CloseCommand,
    CloseResult,
    DepthFrame,
    TactileSample,
    TeleopInput,
)
from drivers.reflex.tactile import significant_pressure
from policies.camera import CameraModel
from policies.dataset import DemoWriter
from policies.features import FeatureError

Array = NDArray[np.float64]

#: what to start when teaching finds no devices
START_CELL = ("start the simulated cell with `cellctl sim --listen tcp/127.0.0.1:7447` (then "
              "--connect tcp/127.0.0.1:7447 here) or the drivers with `cellctl driver "
              "arm|hand|camera --config FILE`")


async def wait_for_devices(session: Any, keys: Keys, timeout: float,
                           devices: tuple[str, ...] = DEVICES, hint: str = "") -> None:
    """The cell's devices on the bus before teaching starts (``cellctl.skills.devices``), or a
    DeviceError naming the missing ones and how to start them (+ ``hint``)."""
    await wait_on_bus(session, keys, timeout, devices, START_CELL + hint)


class TeachSession:
    """Follows teleop input and records demonstrations (see the module docstring).

    ``arm``/``hand``/``camera`` default to the zenoh clients with ``config``'s deadlines; tests
    pass fakes. ``recorder`` is a cellctl.recorder.Recorder (or None). ``annotate`` adds
    evaluation labels to a finished demonstration (the simulated teacher's label, the sim
    outcome).
    """

    def __init__(self, session: Any, keys: Keys, writer: DemoWriter, *,
                 settings: Settings | None = None, teach: TeachSettings | None = None,
                 config: Config | None = None, recorder: Any = None,
                 arm: ArmLike | None = None, hand: HandLike | None = None,
                 camera: CameraLike | None = None, features: FeaturesLike | None = None,
                 camera_model: CameraModel | None = None, clock: Clock | None = None,
                 annotate: Annotator | None = None,
                 progress: Callable[[Demonstration], None] | None = None) -> None:
        self.session = session
        self.keys = keys
        self.writer = writer
        self.settings = settings or Settings()
        self.teach = teach or TeachSettings()
        self.config = config or Config()
        self.recorder = recorder
        if arm is None or hand is None or camera is None:
            clients = device_clients(session, keys, self.config)
            arm, hand, camera = arm or clients[0], hand or clients[1], camera or clients[2]
        self.arm: ArmLike = arm
        self.hand: HandLike = hand
        self.camera: CameraLike = camera
        self.camera_model = camera_model or CameraModel()
        self.scene = Scene(self.settings.layout, self.camera_model, features)
        self.clock = clock or WallClock()
        self.annotate = annotate
        self.progress = progress
        self.log = cell_log.get("cellctl.teach", cell=keys.cell_id)
        self.demos: list[Demonstration] = []
        # the arm's moves as the supervisor makes them, in wall seconds: teaching has no
        # phase timeouts on the cell's clock (a sim clock only arrives sooner)
        self.mover = Mover(self.arm, self.config.arm.deadline, on_arrival=self._record_tcp)
        self.tactile: TactileSample | None = None
        self.phase = "idle"
        self.last_seq = -1
        # latest-target-wins slot of the follower
        self._target: tuple[Array, Array] | None = None
        self._target_event = asyncio.Event()
        self._commanded: tuple[Array, Array] | None = None
        self._moving = False
        self._idle_moves = asyncio.Event()
        self._idle_moves.set()
        self._demo: Demonstration | None = None
        self._prev: TeleopInput | None = None
        self._close_task: asyncio.Task[CloseResult | None] | None = None
        self._close_flex = 0.0
        self._preshape: float | None = None
        self._place_task: asyncio.Task[None] | None = None
        self._reference: DepthFrame | None = None
        self._after_lift_seq = -1
        self._rest_pose: Array | None = None  # the pose the last demonstration's inputs left
        self._finished = asyncio.Event()  # wakes run() when a demonstration ends
        self._status_pub: Any = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._fatal: BaseException | None = None
        self._aborting: Demonstration | None = None
        self._discarding = ""  # why the demonstration in progress is being thrown away

    # ------------------------------------------------------------ status
    def _status(self, **kw: Any) -> None:
        d = self._demo
        st = TeachStatus(stamp=self.clock.now(), phase=self.phase,
                         demo=d.index if d is not None else len(self.demos), seq=self.last_seq,
                         grasped=bool(d is not None and d.action is not None), **kw)
        if self._status_pub is not None:
            with contextlib.suppress(Exception):
                self._status_pub.put(st.encode())

    def _set_phase(self, phase: str, **kw: Any) -> None:
        self.phase = phase
        self._status(**kw)

    # ------------------------------------------------------------ follower
    def submit(self, position: Array, rotation: Array) -> None:
        """A new commanded pose: overwrites the pending one (latest target wins)."""
        self._target = (np.asarray(position, float).copy(), np.asarray(rotation, float).copy())
        self._target_event.set()

    def _near(self, a: tuple[Array, Array], b: tuple[Array, Array]) -> bool:
        dp = float(np.linalg.norm(a[0] - b[0]))
        da = rotation_angle_between(a[1], b[1])
        return dp <= self.teach.deadband_mm and da <= self.teach.deadband_rad

    async def _follow(self) -> None:
        while True:
            await self._target_event.wait()
            self._target_event.clear()
            if self.phase not in ("following", "closing") or self._target is None:
                continue
            target = self._target
            if self._commanded is not None and self._near(target, self._commanded):
                continue
            self._moving = True
            self._idle_moves.clear()
            try:
                await self._move(target[0], target[1], self.teach.follow_speed, linear=True)
                self._commanded = target
            except CellError as err:
                await self._abort_demo("fault", f"arm: {err.message}")
            finally:
                self._moving = False
                self._idle_moves.set()

    @property
    def arm_state(self) -> ArmState | None:
        """The arm's latest state: a move's reply or the arm state stream."""
        return self.mover.state

    @property
    def moves_sent(self) -> int:
        return self.mover.sent

    async def _move(self, position: Array, rotation: Array, speed: float,
                    linear: bool = True) -> ArmState:
        return await self.mover.move(position, rotation, speed, linear)

    async def _go_home(self) -> None:
        await self.mover.home(self.settings.layout, self.settings.supervisor.move_speed)

    def _record_tcp(self, st: ArmState) -> None:
        if self.recorder is not None:
            self.recorder.transforms(self.camera_model.base_from_camera, st.position,
                                     st.rotation)

    # ------------------------------------------------------------ streams
    async def _arm_loop(self) -> None:
        inbox = self.arm.states()
        try:
            while True:
                sample = await inbox.get()
                with contextlib.suppress(CellError):
                    self.mover.state = self.arm.decode(sample)
        finally:
            inbox.undeclare()

    async def _tactile_loop(self) -> None:
        inbox = self.hand.tactile()
        try:
            while True:
                sample = await inbox.get()
                try:
                    s = self.hand.decode(sample)
                except CellError:
                    continue
                self.tactile = s
                if self.recorder is not None and self.phase in ("following", "closing",
                                                                "placing"):
                    self.recorder.tactile(s, significant_pressure(
                        np.asarray(s.pressure, float)))
        finally:
            inbox.undeclare()

    # ------------------------------------------------------------ inputs
    def _is_new_demo_input(self, inp: TeleopInput) -> bool:
        if self.phase != "idle" or inp.seq <= self._after_lift_seq or inp.lift:
            return False
        rest = self._rest_pose
        return rest is None or float(np.linalg.norm(inp.position - rest)) \
            > self.teach.start_motion_mm

    async def handle(self, inp: TeleopInput) -> None:
        """Act on one teleop input (edges of the buttons against the previous input)."""
        if inp.discard:
            await self.discard(inp.reason or "discarded by the teacher")
            return
        if self.phase in ("placing", "done"):
            self._rest_pose = np.asarray(inp.position, float).copy()
            return
        if self.phase == "idle":
            if not self._is_new_demo_input(inp):
                return
            await self._start_demo(inp)
            if self.phase != "following":
                return
        prev = self._prev
        self._prev = inp
        self.last_seq = inp.seq

        def rose(name: str) -> bool:
            return bool(getattr(inp, name)) and not (prev is not None and getattr(prev, name))

        def fell(name: str) -> bool:
            return prev is not None and bool(getattr(prev, name)) and not getattr(inp, name)

        self.submit(inp.position, inp.rotation)
        closing = self._close_task is not None and not self._close_task.done()
        if not closing and (self._preshape is None
                            or abs(inp.preshape - self._preshape) > 0.01):
            self._preshape = float(inp.preshape)
            try:
                await self.hand.preshape(float(np.clip(inp.preshape, 0.0, JOINT_LIMIT)))
            except CellError as err:
                self.log.warning("preshape_failed", error=err.message)
        if rose("close") and not closing:
            self._start_close(inp)
        elif fell("close") and closing:
            await self._stop_close()
        if rose("release"):
            await self._release()
        if rose("grasp"):
            await self._record_grasp()
        if rose("lift"):
            self._start_place(inp.seq)

    async def _start_demo(self, inp: TeleopInput) -> None:
        d = Demonstration(index=len(self.demos), started=time.monotonic())
        self._demo = d
        self._prev = None
        self._preshape = None
        self._commanded = None
        self._set_phase("following")
        try:
            if self._reference is None:
                self._reference = await self.camera.reference()
            frame = await self._capture("initial")
        except CellError as err:
            await self._abort_demo("fault", f"camera: {err.message}")
            return
        assert self._reference is not None
        try:
            # the state the supervisor would see of this scene (the pick area's whole objects)
            feats = await asyncio.to_thread(self.scene.state, frame.depth,
                                            self._reference.depth)
            d.state = np.asarray(feats.state, dtype=float)
            if self.recorder is not None:
                self.recorder.state(d.index, d.state, None)
        except FeatureError as err:  # no object, cut by the image edge, several lettuces, ...
            d.state_error = err.reason
            self.log.warning("state_failed", demo=d.index, reason=d.state_error,
                             message=err.message)
            if self.recorder is not None:
                self.recorder.log("warning", f"demo {d.index}: state failed "
                                  f"({d.state_error}): {err.message}", name="teach")

    async def _capture(self, moment: str) -> DepthFrame:
        frame: DepthFrame = await self.camera.capture(color=True)
        if self._demo is not None:
            self._demo.images[moment] = int(frame.seq)
        if self.recorder is not None:
            self.recorder.frame(frame)
            self.recorder.log("info", f"image {moment}", name="teach")
        return frame

    # ------------------------------------------------------------ close / grasp / release
    def _start_close(self, inp: TeleopInput) -> None:
        s = self.settings.supervisor
        thr = s.pressure_ceiling - self.teach.ceiling_margin
        self._close_flex = float(np.clip(inp.flex, 0.0, JOINT_LIMIT))
        cmd = CloseCommand(thresholds=np.full(3, thr), ceiling=s.pressure_ceiling,
                           speed=min(self.teach.close_speed, s.close_speed),
                           final_speed=min(self.teach.close_speed, s.close_final_speed),
                           timeout=self.teach.close_timeout,
                           preshape=float(np.clip(inp.preshape, 0.0, JOINT_LIMIT)),
                           flex_start=self._close_flex)
        self._set_phase("closing")
        self._close_task = asyncio.create_task(self._run_close(cmd))

    async def _run_close(self, cmd: CloseCommand) -> CloseResult | None:
        try:
            res: CloseResult = await self.hand.close_until(cmd)
        except CellError as err:
            self.log.warning("close_failed", error=err.message)
            return None
        finally:
            if self.phase == "closing":
                self._set_phase("following")
        if self._demo is not None:
            self._demo.close = res
        if self.recorder is not None:
            self.recorder.log("info", f"close ended: {res.reason} spt "
                              f"{[round(float(v), 1) for v in res.spt]}", name="teach")
        return res

    async def _stop_close(self) -> None:
        try:
            await self.hand.stop()
        except CellError as err:
            self.log.warning("hand_stop_failed", error=err.message)
        if self._close_task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._close_task

    async def _record_grasp(self) -> None:
        d = self._demo
        if d is None:
            return
        if self._close_task is not None and not self._close_task.done():
            await self._stop_close()  # grasp while still closing: the hand stops here
        await self._idle_moves.wait()
        arm, hand = self.arm_state, self.tactile
        if arm is None or hand is None:
            self.log.warning("grasp_without_state", arm=arm is not None, hand=hand is not None)
            return
        d.action = grasp_action(arm, hand, self._close_flex)
        if self.recorder is not None:
            self.recorder.action(d.index, d.action)
            self.recorder.pose("actual", arm.position, arm.rotation)
        self._status()
        with contextlib.suppress(CellError):
            await self._capture("grasp")
        self._status()

    async def _release(self) -> None:
        if self._close_task is not None and not self._close_task.done():
            await self._stop_close()
        try:
            await self.hand.open()
        except CellError as err:
            self.log.warning("open_failed", error=err.message)
        if self._demo is not None and self._demo.action is not None:
            self.log.info("grasp_withdrawn", demo=self._demo.index)
            self._demo.action = None
            self._status()

    # ------------------------------------------------------------ lift → place → verify
    def _start_place(self, seq: int) -> None:
        d = self._demo
        if d is None or d.action is None:
            self.log.warning("lift_without_grasp", demo=None if d is None else d.index)
            return
        self._after_lift_seq = seq
        if self._prev is not None:
            self._rest_pose = np.asarray(self._prev.position, float).copy()
        self._set_phase("placing")
        self._place_task = asyncio.create_task(self._place_and_verify(d))

    async def _place_and_verify(self, d: Demonstration) -> None:
        lay, s = self.settings.layout, self.settings.supervisor
        assert d.action is not None
        await self._idle_moves.wait()
        p = d.action[:3]
        arm = self.arm_state
        rot = arm.rotation if arm is not None else home(lay)[1]
        # the supervisor's release height (head and fingertips clear), plus teaching's margin
        release = release_position(lay, float(p[2]), rot, self.teach.place_clearance)
        above = release + up(lay.lift_height)
        try:
            await self._move(p + up(lay.lift_height), rot, s.approach_speed)
            await self._move(above, rot, s.carry_speed, linear=False)
            await self._move(release, rot, s.approach_speed)
            with contextlib.suppress(CellError):
                await self._capture("before_release")
            await self.hand.open()
            await self._move(above, rot, s.approach_speed)
            await self._go_home()
            frame = await self._capture("after_return")
        except CellError as err:
            await self._abort_demo("fault", f"{err.context.get('device') or 'cell'}: "
                                   f"{err.message}")
            return
        assert self._reference is not None
        where = ((float(d.state[0]), float(d.state[1])) if d.state is not None
                 else (float(p[0]), float(p[1])))
        in_pick, at_place = await asyncio.to_thread(self.scene.presence, frame.depth,
                                                    self._reference.depth, where)
        ok = not in_pick and (at_place or not lay.require_at_place)
        d.outcome = "success" if ok else "failed"
        if not ok:
            d.reason = ("the lettuce is still in the pick area" if in_pick
                        else "the lettuce was not found at the place point")
        await self._finish(d)

    async def discard(self, reason: str) -> None:
        """The teacher marked the demonstration bad, or the teleop device went away in the
        middle of it: the arm and hand stop now, and the demonstration is discarded (no CSV row;
        its label row says why), then the cell recovers as after a fault."""
        if self._demo is None or self.phase not in ("following", "closing"):
            return  # nothing in progress (a placing demonstration is the session's own)
        self.phase = "placing"  # nothing follows the teacher from here
        self._discarding = reason  # the stop below may fault the move in flight: still this
        self._target = None
        with contextlib.suppress(CellError):
            await self.arm.stop()
        if self._close_task is not None and not self._close_task.done():
            await self._stop_close()
        await self._abort_demo("discarded", reason)

    async def _abort_demo(self, outcome: str, reason: str) -> None:
        d = self._demo
        if d is None or self.phase in ("done", "idle") or self._aborting is d:
            return
        self._aborting = d  # a second fault while this one recovers (a stopped move) is moot
        if self._discarding:
            outcome, reason = "discarded", self._discarding
        self.log.warning("demo_aborted", demo=d.index, reason=reason)
        self.phase = "placing"  # nothing follows the teacher while the cell recovers
        self._after_lift_seq = self.last_seq
        if self._prev is not None:
            self._rest_pose = np.asarray(self._prev.position, float).copy()
        with contextlib.suppress(CellError):
            await self.hand.open()
        with contextlib.suppress(CellError):
            await self.arm.reset()
        with contextlib.suppress(CellError):
            await self._go_home()
        d.outcome, d.reason = outcome, reason
        d.action = None  # an interrupted demonstration is not a demonstration
        await self._finish(d)
        self._discarding = ""

    async def _finish(self, d: Demonstration) -> None:
        if d.action is not None and d.state is not None:
            d.row = self.writer.write_demo(d.state, d.action)
        elif not d.reason:
            d.reason = f"state failed: {d.state_error}" if d.state is None else "no grasp"
        elif d.state is None:
            d.reason += f"; state failed: {d.state_error}"
        if self.annotate is not None:
            try:
                d.annotation = await self.annotate(d)
            except CellError as err:
                self.log.warning("annotate_failed", error=err.message)
        a = d.annotation
        reason = "; ".join(r for r in (d.reason, a.get("detail", "")) if r)
        self.writer.write_label(d.row, d.index, a.get("lettuce", ""), d.outcome,
                                a.get("teacher_label", ""), reason, a.get("sim_outcome", ""))
        d.finished = time.monotonic()
        if self.recorder is not None:
            self.recorder.cycle({"cycle": d.index, "outcome": d.outcome, "fault": d.reason,
                                 "duration_s": d.finished - d.started, "phases": {}})
            self.recorder.log("info" if d.outcome == "success" else "warning",
                              f"demo {d.index}: {d.outcome}"
                              f"{f' (row {d.row})' if d.row is not None else ' (not written)'}"
                              f"{': ' + d.reason if d.reason else ''}", name="teach")
            self.recorder.end_cycle()  # the demonstration is safe on disk
        self.demos.append(d)
        self.log.info("demo_done", demo=d.index, outcome=d.outcome, row=d.row, reason=d.reason)
        if self.progress is not None:
            self.progress(d)
        self._set_phase("done", outcome=d.outcome, written=d.written,
                        row=-1 if d.row is None else d.row, reason=d.reason)
        self._demo = None
        self._close_task = None
        self._phase_idle()

    def _phase_idle(self) -> None:
        self._set_phase("idle")
        self._finished.set()

    # ------------------------------------------------------------ run
    async def prepare(self) -> None:
        """Open the hand and home the arm (it may be anywhere after a previous session)."""
        with contextlib.suppress(CellError):
            await self.arm.reset()
        await self.hand.open()
        await self._go_home()

    async def run(self, n: int | None = None, stop: asyncio.Event | None = None,
                  inputs: Inbox | None = None) -> list[Demonstration]:
        """Follow and record until ``n`` demonstrations are done or ``stop`` is set (``inputs``:
        the teleop samples, by default subscribed here)."""
        own_inbox = inputs is None
        if inputs is None:
            inputs = Inbox(self.session, self.keys.teleop("input"), maxsize=1024)
            self._status_pub = publisher(self.session, self.keys.teleop("status"),
                                         PRIO_CONTROL, drop_when_congested=False)
        stop = stop or asyncio.Event()
        self._tasks = [asyncio.create_task(self._follow()),
                       asyncio.create_task(self._arm_loop()),
                       asyncio.create_task(self._tactile_loop()),
                       asyncio.create_task(self._status_repeat())]
        start = len(self.demos)
        try:
            await self.prepare()
            self._set_phase("idle")
            getter: asyncio.Task[Any] | None = None
            stopper = asyncio.ensure_future(stop.wait())
            while n is None or len(self.demos) - start < n:
                if getter is None:
                    getter = asyncio.ensure_future(inputs.get())
                self._finished.clear()
                finished = asyncio.ensure_future(self._finished.wait())
                done, _ = await asyncio.wait({getter, stopper, finished},
                                             return_when=asyncio.FIRST_COMPLETED)
                finished.cancel()
                if stopper in done:
                    break
                if getter not in done:
                    continue
                sample = getter.result()
                getter = None
                try:
                    inp = TeleopInput.decode(sample.payload.to_bytes())
                except CellError as err:
                    self.log.warning("bad_teleop_input", error=err.message)
                    continue
                await self.handle(inp)
                if n is not None and len(self.demos) - start >= n:
                    break
            stopper.cancel()
            if getter is not None:
                getter.cancel()
            if self._place_task is not None and not self._place_task.done():
                with contextlib.suppress(Exception):
                    await self._place_task
        finally:
            await aio.cancel_and_wait(self._tasks)
            if own_inbox:
                inputs.undeclare()
                with contextlib.suppress(Exception):
                    self._status_pub.undeclare()
                self._status_pub = None
        return self.demos[start:]

    async def _status_repeat(self) -> None:
        while True:
            await asyncio.sleep(self.teach.status_period)
            if self.phase == "idle":
                self._status()
