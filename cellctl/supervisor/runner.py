"""The Supervisor: runs the cell's state machine (``cellctl.machine``) from asyncio, answers the
operator's verbs, and keeps the session's background tasks.

The runner starts each active state's phase (``cellctl.supervisor.phases``) within the state's
timeout, every device call within its own deadline, both on the cell's clock (a fake clock in
tests, sim time under an accelerated sim), and sends the phase's outcome to the machine.
Alongside run the tactile task (``cellctl.supervisor.tactile``: recording, the second line
behind the bridge's edge stop), the presence task (``cellctl.skills.devices``: a device lost
during a cycle faults it with motion stopped) and the health task (``cellctl.health``: systemd
READY once the devices are present, WATCHDOG from this loop).

``stop`` lets the cycle end safely (a held lettuce is always placed) and then idles; ``abort``
halts motion now; a fault (device error, timeout, device gone, refused state) halts motion and
waits. The cell resumes only when told (``start`` or ``reset``).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import structlog

from cellctl.core import aio
from cellctl.core import log as cell_log
from cellctl.core.bus import Liveliness
from cellctl.core.clock import Clock, WallClock
from cellctl.core.config import Config
from cellctl.core.errors import (
    CellError,
    CommandRefused,
    DataError,
    DeviceError,
    DeviceTimeout,
    GraspError,
)
from cellctl.core.keys import Keys
from cellctl.health import Health
from cellctl.machine import ACTIVE_STATES, CYCLE_STATES, CellMachine, TransitionNotAllowed
from cellctl.recorder import Recorder, config_metadata
from cellctl.settings import Settings, load_settings
from cellctl.skills.devices import (
    ArmLike,
    CameraLike,
    DevicePresence,
    HandLike,
    PresenceSource,
    device_clients,
)
from cellctl.skills.motion import Mover
from cellctl.skills.scene import FeaturesLike, Scene
from cellctl.supervisor.cycle import Cycle, PhaseTimeout, PolicyLike
from cellctl.supervisor.phases import PHASES
from cellctl.supervisor.tactile import HoldEvent, HoldGuard, TactileMonitor
from drivers.messages import ArmState, DepthFrame
from policies.camera import CameraModel

T = TypeVar("T")
# rad: fingers this open hold nothing (opening from around a head, the sim's fingers let go of
# it by ~0.9 rad; the preshape is left as it is)
OPEN_FLEX = 0.15
CLAIM_WAIT = 1.0  # s for the bus to name another supervisor of the cell (answers in ms)


class Supervisor:
    """Runs one cell. Build it from a Config, a zenoh session and a policy::

        async with Supervisor(cfg, session, policy) as sup:
            await sup.start(cycles=10)
            await sup.wait_resting()

    Device clients, features, presence, clock, recorder and health can be injected (tests,
    the embedded default); otherwise they are built from the session and the config.
    """

    def __init__(self, config: Config, session: Any, policy: PolicyLike, *,
                 settings: Settings | None = None, features: FeaturesLike | None = None,
                 arm: ArmLike | None = None, hand: HandLike | None = None,
                 camera: CameraLike | None = None, presence: PresenceSource | None = None,
                 clock: Clock | None = None, recorder: Recorder | None = None,
                 health: Health | None = None, camera_model: CameraModel | None = None) -> None:
        self.config = config
        self.settings = settings or load_settings(config)
        self.keys = Keys(config.cell.cell_id)
        self.session = session
        self.policy = policy
        self.clock: Clock = clock or WallClock()
        self.camera_model = camera_model or CameraModel()
        self.scene = Scene(self.settings.layout, self.camera_model, features)
        if arm is None or hand is None or camera is None:
            clients = device_clients(session, self.keys, config)
            arm, hand, camera = arm or clients[0], hand or clients[1], camera or clients[2]
        self.arm: ArmLike = arm
        self.hand: HandLike = hand
        self.camera: CameraLike = camera
        self.deadlines = {"arm": config.arm.deadline, "hand": config.hand.deadline,
                          "camera": config.camera.deadline}
        self._presence_source = presence
        self._liveliness: Liveliness | None = None
        self.presence = DevicePresence(self.keys, listeners=[self._device_changed])
        self.recorder = recorder
        self.health = health or Health()
        self.machine = CellMachine(
            max_consecutive_failures=self.settings.supervisor.max_consecutive_failures,
            listeners=[_TransitionListener(self)])
        self.tactile = TactileMonitor(self.hand, self.clock,
                                      self.settings.supervisor.tactile_stale,
                                      on_trip=self._second_line_stop,
                                      record=self._record_tactile, on_hold=self._on_hold)
        self._relief: asyncio.Task[None] | None = None  # the grip guard's ease in flight
        self.hold_reliefs = 0
        self.cycle_count = 0
        self.successes = 0
        self.failures = 0
        self.last_fault: dict[str, Any] | None = None
        self.second_line_stops = 0
        self.cycle: Cycle | None = None
        self.event_hooks: list[Callable[[dict[str, Any]], None]] = []
        # awaited at the start of every cycle's capture, with the cycle number, inside the
        # capture timeout (the embedded sim cell asks its world for a new scene here)
        self.before_cycle: list[Callable[[int], Awaitable[None]]] = []
        # what the phases carry from one to the next
        self.reference: DepthFrame | None = None  # the empty table, captured once
        self.last_frame_seq: int | None = None  # a camera repeating a frame is an error
        # the arm's moves, each bounded on the cell's clock; the 3-D view follows the TCP
        self.mover = Mover(self.arm, self.deadlines["arm"],
                           bound=lambda aw, deadline: self.call("arm", aw, deadline),
                           on_arrival=self._record_tcp,
                           tolerance=self.settings.supervisor.position_tolerance)
        self.needs_homing = True  # the arm's pose is unknown until it has been sent home
        self._lock = asyncio.Lock()
        self._changed = asyncio.Event()
        self._phase_task: asyncio.Task[str] | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._log = cell_log.get("cellctl.supervisor", cell=self.keys.cell_id)
        self._opened = False
        self._ready_sent = False
        self._phase_started: tuple[str, float] | None = None
        self._flush_task: asyncio.Task[None] | None = None
        self._phase_state = ""
        self._starting = False  # a start from fault/aborted is resetting the arm
        self._start_cancelled = False
        self._halting = False  # abort/fault in progress: the runner must not restart a phase
        self._claim: Any = None  # our presence token as the cell's one supervisor

    @property
    def state(self) -> str:
        return self.machine.state_id

    @property
    def alive(self) -> dict[str, bool]:
        """Which devices hold their liveliness token."""
        return self.presence.alive

    @property
    def bad_tactile(self) -> int:
        return self.tactile.bad

    # ------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Supervisor:
        await self.open()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def open(self) -> None:
        if self._opened:
            return
        if self.session is not None:
            await self._claim_cell()
        self._opened = True
        await self.machine.activate_initial_state()
        if self._presence_source is None:
            self._liveliness = Liveliness(self.session, self.keys.alive_all)
            self._presence_source = self._liveliness
        if self.recorder is not None:
            self.recorder.set_metadata("cellctl", {
                "model_checksum": str(self.policy.checksum), "cell_id": self.keys.cell_id})
            if "config" not in self.recorder.metadata:
                self.recorder.set_metadata("config", config_metadata(self.config))
            if self.recorder.path is None:
                self.recorder.open()
        critical = [asyncio.create_task(c) for c in (self._runner(),
                                                     self.presence.run(self._presence_source),
                                                     self.tactile.run())]
        for t in critical:
            t.add_done_callback(self._critical_done)
        self._tasks.extend(critical)
        self._tasks.append(asyncio.create_task(self._ready_timer()))
        self._tasks.append(asyncio.create_task(self.health.watchdog_loop(
            lambda: not any(t.done() for t in critical))))
        self.emit("info", "supervisor_started", model_checksum=self.policy.checksum)

    async def _claim_cell(self) -> None:
        """One supervisor per cell: two would both drive the devices. Refuse to run when
        another one holds a presence token of this cell on the bus, else hold ours."""
        session = self.session
        zid = str(session.zid())

        def holders() -> list[str]:
            return [str(r.ok.key_expr) for r in session.liveliness().get(
                self.keys.supervisors, timeout=CLAIM_WAIT) if r.ok is not None]

        mine = self.keys.supervisor_alive(zid)
        others = [k for k in await asyncio.to_thread(holders) if k != mine]
        if others:
            raise CellError(
                f"another supervisor of cell {self.keys.cell_id} is on this bus ({others[0]}); "
                "two would both drive the devices: stop it (or fix this one's cell_id) first",
                cell=self.keys.cell_id, other=others[0])
        self._claim = session.liveliness().declare_token(mine)

    def _critical_done(self, task: asyncio.Task[Any]) -> None:
        if task.cancelled() or not self._opened:
            return
        err = task.exception()
        self._log.critical("supervisor_task_died", task=task.get_name(),
                           error=repr(err), cycle=self.cycle.number if self.cycle else None,
                           state=self.state)

    async def close(self) -> None:
        """Halt motion if a cycle is running, stop the tasks, close the recording."""
        if not self._opened:
            return
        if self.state in ACTIVE_STATES:
            await self.abort(sender="shutdown")
        await aio.cancel_and_wait(self._tasks)
        self._tasks.clear()
        if self._liveliness is not None:  # ours: declared in open()
            self._liveliness.undeclare()
            self._liveliness = None
            self._presence_source = None
        if self._claim is not None:
            with contextlib.suppress(Exception):
                self._claim.undeclare()
            self._claim = None
        if self.recorder is not None:
            if self.cycle is not None and not self.cycle.finished:
                self.finish_cycle("aborted", "supervisor shut down")
            if self._flush_task is not None:
                await asyncio.wait({self._flush_task})
            self.recorder.close()
        self._opened = False

    # ------------------------------------------------------------ logging and events
    def emit(self, level: str, event: str, **kw: Any) -> None:
        """Log ``event`` (bound to the cycle and state) and copy it into the recording."""
        bound = {"cycle": self.cycle.number if self.cycle else None, "state": self.state}
        getattr(self._log, level)(event, **bound, **kw)
        if self.recorder is not None:
            extra = " ".join(f"{k}={v}" for k, v in kw.items())
            self.recorder.log(level, f"{event} {extra}".strip(), name="cellctl.supervisor")

    def _publish(self, event: dict[str, Any]) -> None:
        for hook in list(self.event_hooks):
            try:
                hook(event)
            except Exception as err:  # a broken listener must not stop the cell
                self._log.warning("event_hook_failed", error=str(err))

    async def _on_transition(self, event: str, source: str, target: str) -> None:
        structlog.contextvars.bind_contextvars(state=target)
        number = self.cycle.number if self.cycle else 0
        if self.recorder is not None:
            self.recorder.transition(event, source, target, number)
        self._log.info("transition", transition_event=event, source=source, target=target,
                       cycle=number, state=target)
        self._publish({"kind": "transition", "event": event, "source": source,
                       "target": target, "cycle": number})
        self._pulse()

    def _pulse(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    def _record_tactile(self, sample: Any, spt: Any) -> None:
        if self.recorder is not None:
            self.recorder.tactile(sample, spt)

    # ------------------------------------------------------------ operator verbs
    def status(self) -> dict[str, Any]:
        return {
            "cell_id": self.keys.cell_id, "state": self.state,
            "cycle": self.cycle.number if self.cycle else 0,
            "cycle_count": self.cycle_count, "successes": self.successes,
            "failures": self.failures, "last_fault": self.last_fault,
            "devices": dict(self.alive), "model_checksum": str(self.policy.checksum),
            "stop_requested": self.machine.stop_is_requested,
            "cycles_left": self.machine.cycles_left,
            "second_line_stops": self.second_line_stops,
            "hold_reliefs": self.hold_reliefs,
            "recording": str(self.recorder.path) if self.recorder and self.recorder.path
            else "",
        }

    def _refuse(self, verb: str, why: str) -> CommandRefused:
        return CommandRefused(f"{verb} refused in state {self.state}: {why}", verb=verb,
                              state=self.state, allowed=",".join(self.machine.allowed()))

    async def start(self, cycles: int | None = None, sender: str = "unknown") -> str:
        """Begin cycles (None = until stopped). From fault/aborted this also resets the arm."""
        if cycles is not None and (not isinstance(cycles, int) or cycles < 1):
            raise CommandRefused(f"start: cycles must be a positive integer, got {cycles!r}",
                                 verb="start", state=self.state)
        if self.state == "stopping":
            raise self._refuse("start", "the cell is stopping; start again once it is idle")
        if self.state in ACTIVE_STATES:
            raise self._refuse("start", "the cell is already running; send stop or abort "
                                        "first")
        missing = [d for d, ok in self.alive.items() if not ok]
        if missing:
            raise self._refuse("start", f"device(s) not present: {', '.join(missing)}; start "
                                        "their drivers and check the bus")
        if self.recorder is not None and self.recorder.failed:
            try:
                self.recorder.reopen()
            except DataError as err:
                raise self._refuse("start", f"the recording cannot be written ({err.message})"
                                   ) from err
            self.emit("info", "recording_reopened", path=str(self.recorder.path))
        before = self.state
        if before in ("fault", "aborted"):
            self._starting, self._start_cancelled = True, False
            try:
                await self.call("arm", self.arm.reset())
            except CellError as err:
                raise self._refuse("start", f"the arm did not reset ({err.message})") from err
            finally:
                self._starting = False
            if self._start_cancelled:
                raise self._refuse("start", "an abort arrived while the arm was resetting")
        if self.state != before:  # e.g. an abort arrived while the arm was resetting
            raise self._refuse("start", f"the cell went from {before} to {self.state} while "
                                        "starting; send start again")
        self.machine.cycles_left = cycles
        self.machine.consecutive_failures = 0
        await self._send("start", expect=before)
        self.emit("info", "started", cycles=cycles, sender=sender)
        return self.state

    async def stop(self, sender: str = "unknown") -> str:
        if self.state not in CYCLE_STATES:
            raise self._refuse("stop", "no cycle is running" if self.state in
                               ("idle", "fault", "aborted") else "already stopping")
        # sent in whatever state it finds once it has the machine: a phase result may move the
        # cycle on while it waits (it was dropped then, and answered as accepted); the machine
        # refuses it if the cycle has ended meanwhile
        await self._send("stop")
        self.emit("info", "stop_requested", sender=sender)
        if self.state == "stopping" and self._phase_state in ("capture", "predict"):
            self._cancel_phase()  # nothing moved toward the lettuce yet
        return self.state

    async def abort(self, sender: str = "unknown") -> str:
        if self.state == "aborted":
            if self._starting:  # a start is resetting the arm: the abort cancels it
                self._start_cancelled = True
                self.emit("warning", "pending_start_cancelled", sender=sender)
                return self.state
            raise self._refuse("abort", "already aborted; send reset or start")
        self._halting = True
        self.needs_homing = True
        try:
            halt = asyncio.create_task(self._halt_motion())
            self._cancel_phase()
            async with self._lock:
                await self.machine.send("abort")
            await halt
        finally:
            self._halting = False
            self._pulse()
        if self.cycle is not None and not self.cycle.finished:
            self.finish_cycle("aborted", f"aborted by {sender}")
        self.emit("warning", "aborted", sender=sender)
        return self.state

    async def reset(self, sender: str = "unknown") -> str:
        before = self.state
        if before not in ("fault", "aborted"):
            raise self._refuse("reset", "only fault or aborted can be reset")
        try:
            await self.call("arm", self.arm.reset())
        except CellError as err:  # reset still clears the cell; start retries the arm reset
            self.emit("warning", "arm_reset_failed", error=err.message)
        if not await self._send("reset", expect=before):
            raise self._refuse("reset", f"the cell went from {before} to {self.state} while "
                                        "resetting; send reset again")
        self.emit("info", "reset", sender=sender)
        return self.state

    async def wait_state(self, *states: str, timeout: float | None = None) -> str:
        """Wait (wall time) until the machine is in one of ``states``."""
        async def _wait() -> str:
            while self.state not in states:
                await self._changed.wait()
            return self.state
        return await aio.wait_for(_wait(), timeout)

    async def wait_devices(self, timeout: float | None = None) -> None:
        """Wait (wall time) until every device's liveliness token has been seen; a
        DeviceTimeout names the missing ones."""
        await self.presence.wait_all(timeout)

    async def wait_resting(self, timeout: float | None = None) -> str:
        return await self.wait_state("idle", "fault", "aborted", timeout=timeout)

    async def run_cycles(self, n: int, timeout: float | None = None) -> dict[str, Any]:
        """The lead's ``cellctl run``: n cycles, then the status."""
        await self.start(cycles=n, sender="run")
        await self.wait_resting(timeout)
        return self.status()

    # ------------------------------------------------------------ what the phases use
    async def call(self, device: str, aw: Awaitable[T], deadline: float | None = None) -> T:
        """A device call bounded by its deadline on the cell's clock."""
        return await self._bounded(aw, deadline or self.deadlines[device],
                                   f"the {device} call", device=device)

    @property
    def arm_state(self) -> ArmState | None:
        """The arm's reply to the last move."""
        return self.mover.state

    async def move(self, position: Any, rotation: Any, speed: float, linear: bool) -> ArmState:
        """One arm move (``cellctl.skills.motion.Mover``)."""
        return await self.mover.move(position, rotation, speed, linear)

    async def open_hand(self) -> None:
        """Open the hand and, when its fingers were closed, wait until they are open before
        the arm moves on: until then they are still around the head (on the table after a
        fault or an abort, falling at the place point), and an arm leaving while they open
        drags it through them (the fault harness measured saturated sensors, 127 counts, on
        the way home after an abort, and 121 backing up from the place point). The grip
        guard ends here: an ease still in flight is let finish first, so it cannot land after
        the open and curl the fingers back in."""
        await self.disarm_hold(wait=True)
        await self.call("hand", self.hand.open())
        flex = self.tactile.flex()
        if flex is None or flex <= OPEN_FLEX:
            return
        try:
            await self._bounded(self.tactile.opened(OPEN_FLEX), self.deadlines["hand"],
                                "opening the hand", device="hand")
        except DeviceTimeout as err:
            now = self.tactile.flex()
            raise DeviceTimeout(
                f"the hand did not open within {self.deadlines['hand']:.1f} s (a finger still "
                f"at {now if now is not None else float('nan'):.2f} rad): the arm stays where "
                "it is rather than drag what the fingers hold; check the hand, clear the cell "
                "and start again", device="hand") from err

    def arm_hold(self) -> None:
        """The grip guard from now (a close ended on its threshold or the ceiling) until the
        release opens the hand, or an abort, a fault or a stop halts it."""
        s = self.settings.supervisor
        self.tactile.hold = HoldGuard(s.pressure_ceiling, s.hold_relief_step, s.hold_relief_max,
                                      s.hold_debounce, s.hold_relief_settle)

    async def disarm_hold(self, wait: bool = False) -> None:
        """The grip guard off; with ``wait`` an ease in flight is let finish (bounded by the
        hand's deadline, its errors handled by its own task), else it is cancelled."""
        g, self.tactile.hold = self.tactile.hold, None
        self._keep_hold_peak(g)
        relief, self._relief = self._relief, None
        if relief is None or relief.done():
            return
        if not wait:
            relief.cancel()
            return
        # asyncio.wait neither raises the ease's error (its task handles it) nor cancels it
        with contextlib.suppress(DeviceTimeout):
            await self._bounded(asyncio.wait({relief}), self.deadlines["hand"], "an ease",
                                device="hand")

    def _on_hold(self, ev: HoldEvent) -> None:
        """The grip guard's events (the tactile task: schedule, never wait)."""
        g = self.tactile.hold
        where = {"finger": ev.finger + 1, "sensor": ev.sensor + 1, "value": round(ev.value, 1)}
        if ev.kind == "over":
            self.emit("warning", "grip_over_ceiling", **where,
                      ceiling=self.settings.supervisor.pressure_ceiling)
        elif ev.kind == "under":
            self.emit("info", "grip_relieved", **where, reliefs=g.steps if g else 0,
                      eased=[round(v, 3) for v in g.relieved] if g else [])
        elif ev.kind == "relieve" and g is not None and ev.ease is not None:
            self.hold_reliefs += 1
            if self.cycle is not None:
                self.cycle.hold_reliefs += 1
            self._relief = asyncio.create_task(self._ease(g, ev.ease))
        elif ev.kind == "fault":
            state = self.state
            self.tactile.hold = None
            self._keep_hold_peak(g)
            self._tasks.append(asyncio.create_task(self._fault(GraspError(
                f"the grip pressed past the pressure ceiling ({ev.reason}, in {state}); the "
                "arm and hand are stopped with the head held. Take the head out of the "
                "fingers, check that sensor (one that reads high with nothing in the "
                "hand is stuck: restart the hand to re-zero it, or replace the finger), then "
                "start", device="hand", finger=ev.finger + 1, sensor=ev.sensor + 1,
                value=round(ev.value, 1), held_state=state))))

    def _keep_hold_peak(self, g: HoldGuard | None) -> None:
        """The cycle record keeps the highest reading a grip guard saw while it was armed."""
        if self.cycle is not None and g is not None:
            self.cycle.hold_peak = max(self.cycle.hold_peak, g.peak)

    async def _ease(self, guard: HoldGuard, by: list[float]) -> None:
        try:
            await self.call("hand", self.hand.ease(by))
        except CellError as err:
            if self.tactile.hold is not guard:
                return  # disarmed meanwhile (released, aborted): nothing left to ease
            self.tactile.hold = None
            self.emit("error", "grip_ease_failed", error=err.message)
            fault = GraspError(
                f"the grip pressed past the pressure ceiling while holding and the hand did "
                f"not ease it ({err.message}); the arm and hand are stopped. Check the hand, "
                "take the head out of the fingers, then start", device="hand")
            fault.__cause__ = err  # as `raise … from err`: the fault is handed on, not raised
            self._tasks.append(asyncio.create_task(self._fault(fault)))
            return
        guard.landed()

    async def go_home(self) -> None:
        await self.mover.home(self.settings.layout, self.settings.supervisor.move_speed)

    def _record_tcp(self, st: ArmState) -> None:
        if self.recorder is not None:
            self.recorder.transforms(self.camera_model.base_from_camera, st.position,
                                     st.rotation)

    # ------------------------------------------------------------ machine plumbing
    async def _send(self, event: str, expect: str | None = None) -> bool:
        """Send an event if the machine is still in ``expect`` (a phase result that arrives
        after an abort or fault is dropped, not an error)."""
        async with self._lock:
            if expect is not None and self.state != expect:
                return False
            try:
                await self.machine.send(event)
            except TransitionNotAllowed as err:
                raise self._refuse(event, str(err)) from err
        return True

    def _cancel_phase(self) -> None:
        t = self._phase_task
        if t is not None and not t.done() and t is not asyncio.current_task():
            t.cancel()

    async def _runner(self) -> None:
        while True:
            state = self.state
            if state not in ACTIVE_STATES or self._halting:
                await self._changed.wait()
                continue
            if state == "capture" and (self.cycle is None or self.cycle.finished):
                self._begin_cycle()
            self._phase_state = state
            self._phase_task = asyncio.create_task(self._run_phase(state))
            await asyncio.wait({self._phase_task})
            task, self._phase_task = self._phase_task, None
            if task.cancelled():
                continue  # abort or fault took over and already moved the machine
            err = task.exception()
            if err is None:
                try:
                    await self._send(task.result(), expect=state)
                    continue
                except CellError as refused:  # a phase result the machine does not accept
                    err = refused
            await self._fault(err, phase=state)

    def _begin_cycle(self) -> None:
        self.cycle_count += 1
        self.cycle = Cycle(self.cycle_count, self.clock.now())
        structlog.contextvars.bind_contextvars(cycle=self.cycle_count)

    def finish_cycle(self, outcome: str, fault: str = "") -> None:
        """Close the cycle's record once: summary to the log, the recording and the events."""
        c = self.cycle
        if c is None or c.finished:
            return
        self._close_phase_timer()
        c.finished = True
        c.outcome = c.outcome or outcome
        c.fault = c.fault or fault
        summary = c.summary(self.clock.now())
        self.emit("info", "cycle_done", outcome=c.outcome, fault=c.fault,
                  duration_s=summary["duration_s"])
        if self.recorder is not None:
            self.recorder.cycle(summary)
            # the chunk flush compresses a cycle's worth of images: off the loop, in order
            prev = self._flush_task
            self._flush_task = asyncio.create_task(self._end_recording_cycle(prev))
        self._publish({"kind": "cycle", **summary})

    async def _end_recording_cycle(self, prev: asyncio.Task[None] | None) -> None:
        if prev is not None:
            await asyncio.wait({prev})
        assert self.recorder is not None
        try:
            await asyncio.to_thread(self.recorder.flush_cycle)
            self.recorder.rotate_if_due()
        except Exception as err:  # a full disk: no cycle may run unrecorded
            self.emit("error", "recording_failed", error=str(err))
            if self.state in ACTIVE_STATES:
                # a task of its own: _fault cancels the phase, not this flush
                self._tasks.append(asyncio.create_task(self._fault(DataError(
                    f"the recording stopped ({err}); the cell stops cycling: free space in "
                    f"{self.recorder.dir}, then start (a fresh recording is opened)",
                    path=str(self.recorder.dir)))))
            else:
                self.last_fault = {"error": "DataError", "state": self.state,
                                   "message": f"the recording stopped ({err})"}

    async def _run_phase(self, state: str) -> str:
        structlog.contextvars.bind_contextvars(state=state)
        self._phase_started = (state, self.clock.now())
        try:
            return await self._bounded(PHASES[state](self),
                                       self.settings.supervisor.timeout(state),
                                       f"state {state}")
        finally:
            self._close_phase_timer()

    def _close_phase_timer(self) -> None:
        if self._phase_started is None:
            return
        state, t0 = self._phase_started
        self._phase_started = None
        if self.cycle is not None and not self.cycle.finished:
            self.cycle.phases[state] = self.cycle.phases.get(state, 0.0) + (self.clock.now() - t0)

    async def _bounded(self, aw: Awaitable[T], seconds: float, what: str,
                       device: str = "cell") -> T:
        """Await ``aw`` for at most ``seconds`` of the cell's clock."""
        work = asyncio.ensure_future(aw)
        timer = asyncio.ensure_future(self.clock.sleep(seconds))
        try:
            done, _ = await asyncio.wait({work, timer}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            work.cancel()
            timer.cancel()
            raise
        if work in done:
            timer.cancel()
            return work.result()
        work.cancel()
        cls = PhaseTimeout if device == "cell" else DeviceTimeout
        raise cls(f"{what} took longer than {seconds:.1f} s; check the {device} and its "
                  "driver", device=device, timeout=seconds)

    async def _halt_motion(self) -> None:
        """arm stop + hand stop at once, each with a short deadline; failures are logged."""
        d = self.settings.supervisor.stop_deadline
        await self.disarm_hold()

        async def one(device: str, aw: Awaitable[None]) -> None:
            try:
                await self.call(device, aw, d)
            except Exception as err:  # never let a failed stop keep the cell out of fault
                self.emit("error", "stop_failed", device=device,
                          error=getattr(err, "message", repr(err)))

        await asyncio.gather(one("arm", self.arm.stop()), one("hand", self.hand.stop()))

    async def _fault(self, err: BaseException, phase: str | None = None) -> None:
        """Phase cancelled, motion stopped, the fault recorded, the machine in fault (a phase
        that failed by itself has ended already: the runner faults after it)."""
        if self.state not in ACTIVE_STATES or self._halting:
            return  # the first fault (or an abort) already stops the cell
        self._halting = True
        self.needs_homing = True
        try:
            self._cancel_phase()
            await self._halt_motion()
            await self._record_fault(err, phase)
        finally:
            self._halting = False
            self._pulse()

    def _device_gone(self, device: str, state: str) -> DeviceError:
        return DeviceError(f"the {device} went away during {state}; check its driver and "
                           "link, then start or reset", device=device)

    async def _record_fault(self, err: BaseException, phase: str | None) -> None:
        device = getattr(err, "device", None)
        if (isinstance(err, DeviceTimeout) and not isinstance(err, PhaseTimeout)
                and device in self.alive and not self.alive[device]):
            # A device killed mid-call ends its call at once with no reply (zenoh finalises a
            # query whose queryable left) and drops its liveliness token in the same instant;
            # whichever reaches the loop first faults the cell. By now (motion halted) both
            # have: the cause is the device gone, not a deadline nobody waited out.
            err = self._device_gone(device, phase or self.state)
        if isinstance(err, CellError):
            info = err.to_dict()
        else:
            info = {"error": type(err).__name__, "message": f"internal error: {err}"}
        info["state"] = phase or self.state
        self.last_fault = info
        self.emit("error", "fault", **{k: v for k, v in info.items()
                                       if k not in ("state", "cycle")},
                  fault_state=info["state"])
        self._publish({"kind": "fault", **info})
        if self.cycle is not None:
            self.finish_cycle("fault", f"{info['error']}: {info['message']}")
        async with self._lock:
            if self.state in ACTIVE_STATES:
                await self.machine.send("fail")

    # ------------------------------------------------------------ background tasks
    async def _device_changed(self, device: str, alive: bool) -> None:
        """The presence task's listener: log, publish, READY once all are present, and a
        device lost during a cycle faults it with motion stopped."""
        self.machine.all_devices_present = all(self.alive.values())
        if alive:
            self.emit("info", "device_present", device=device)
        else:
            self.emit("warning", "device_lost", device=device)
        self._publish({"kind": "device", "device": device, "alive": alive})
        self._pulse()
        if self.machine.all_devices_present and not self._ready_sent:
            self._ready_sent = True
            self.health.ready("devices present")
        if not alive and self.state in ACTIVE_STATES:
            await self._fault(self._device_gone(device, self.state))

    async def _ready_timer(self) -> None:
        await self.clock.sleep(self.settings.supervisor.ready_timeout)
        if not self._ready_sent:
            self._ready_sent = True
            missing = [d for d, ok in self.alive.items() if not ok]
            self.emit("warning", "ready_without_devices", missing=",".join(missing))
            self.health.ready(f"waiting for devices: {', '.join(missing)}")

    async def _second_line_stop(self, reason: str) -> None:
        self.second_line_stops += 1
        if self.cycle is not None:
            self.cycle.second_line = reason
        self.emit("error", "second_line_stop", reason=reason)
        try:
            await self.call("hand", self.hand.stop(), self.settings.supervisor.stop_deadline)
        except CellError as err:
            self.emit("error", "stop_failed", device="hand", error=err.message)
        # a task: _fault cancels the close phase and must not cancel this tactile reader
        self._tasks.append(asyncio.create_task(self._fault(GraspError(
            f"the hand's edge did not stop the close ({reason}); the supervisor stopped the "
            "hand. Check the ReFlex bridge before restarting", device="hand"))))


class _TransitionListener:
    """Async listener: its presence makes python-statemachine pick the async engine."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup

    async def after_transition(self, event: Any, source: Any, target: Any) -> None:
        await self.sup._on_transition(str(getattr(event, "id", event)), str(source.id),
                                      str(target.id))


__all__ = ["Supervisor"]
