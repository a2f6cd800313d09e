"""The simulated teacher: drives ``cell/<id>/teleop/input`` over zenoh the way a person with a
6-DOF controller would, on a simulated cell (``cellctl sim``), and labels its demonstrations.

Per demonstration: wait until the teaching session is idle, place a new head
(``sim/cmd/scene``), rebuild its ground truth with the head's shape model (the teach process
builds the same batch from the same ``[sim]`` options: batch seeds fix the heads), ask
:class:`drivers.sim.teacher.SimTeacher` for a plan (intended grasp + hand jitter, or a labelled
inconsistency: wrong end / wrong orientation / missed position / bad grip), then publish:
pose 120 mm above the grasp with preshape and flex, wait for the arm to arrive; pose at the
grasp, wait; hold ``close`` until the tactile stream shows the plan's significant pressure on
any finger (or the close ended by itself); release ``close``; press ``grasp``; press ``lift``;
wait for the session's "done". The label goes to the labels file through the session's
annotator, with the sim's own outcome next to the verified one.

:func:`teach_sim` runs the session and this teacher in one process (``cellctl teach --teacher
sim``; ``cellctl run`` can call it for a first-use policy).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from cellctl.core import aio
from cellctl.core import log as cell_log
from cellctl.core.bus import PRIO_CONTROL, Inbox, publisher, query
from cellctl.core.config import Config
from cellctl.core.errors import CellError, ConfigError, DeviceError, DeviceTimeout, WireError
from cellctl.core.keys import DEVICES, Keys
from cellctl.recorder import Recorder, config_metadata
from cellctl.settings import RecorderSettings, Settings, load_settings
from cellctl.teach import (
    Demonstration,
    DemoWriter,
    TeachSession,
    TeachSettings,
    TeachStatus,
    load_teach_settings,
    wait_for_devices,
)
from drivers.messages import ArmState, TactileSample, TeleopInput
from drivers.reflex.tactile import significant_pressure
from drivers.sim.config import WorldConfig
from drivers.sim.lettuce import make_batch
from drivers.sim.teacher import SimTeacher
from drivers.simcell import SceneRequest, SimScene

APPROACH_HEIGHT = 120.0  # mm above the grasp before the straight descent (as execute_plan)
ARRIVE_MM = 2.0  # the arm counts as arrived within this distance of the commanded pose


@dataclass
class TeachReport:
    """What a teaching run produced."""

    csv: Path
    labels: Path
    logs: list[Path]
    n_demos: int  # demonstrations attempted
    n_written: int  # rows appended to the CSV
    n_success: int  # verified successes
    not_written: dict[str, int]  # reason -> count (state failed, fault, ...)
    by_label: dict[str, dict[str, int]]  # teacher label -> {n, written, success}
    wall_s: float
    demos: list[dict[str, Any]] = field(default_factory=list)

    @property
    def wall_per_demo(self) -> float:
        return self.wall_s / max(1, self.n_demos)

    def summary(self) -> str:
        labs = ", ".join(f"{k} {v['success']}/{v['n']} ok"
                         for k, v in sorted(self.by_label.items()))
        return (f"{self.n_demos} demonstrations, {self.n_written} written to {self.csv}, "
                f"{self.n_success} verified successes; {labs}; "
                f"{self.wall_per_demo:.2f} s wall per demonstration")


class _Batches:
    """The heads of the sim cell's batches (``SimScene.to_truth`` wants ``.batches``)."""

    def __init__(self, sim_options: dict[str, Any]) -> None:
        c = WorldConfig.from_dict(dict(sim_options))
        self.batches = {"teach": make_batch(c.n_lettuces, c.batch_seed, c.lettuce),
                        "test": make_batch(c.test_n_lettuces, c.test_batch_seed, c.lettuce)}


class SimTeleop:
    """The teacher's hand on the controller: publishes TeleopInput, watches the arm state,
    tactile and session status streams."""

    def __init__(self, session: zenoh.Session, keys: Keys, teacher: Any, batches: Any, *,
                 step_timeout: float = 30.0) -> None:
        self.session = session
        self.keys = keys
        self.teacher = teacher
        self.batches = batches
        self.step_timeout = step_timeout
        self.log = cell_log.get("cellctl.sim_teacher", cell=keys.cell_id)
        self.seq = 0
        self.arm: ArmState | None = None
        self.tactile: TactileSample | None = None
        self.status: TeachStatus | None = None
        self.done_demos: set[int] = set()
        self.plans: dict[int, Any] = {}
        self.scenes: dict[int, Any] = {}
        self._changed = asyncio.Event()
        self._pub: Any = None
        self._inboxes: list[Inbox] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._input: TeleopInput | None = None

    async def __aenter__(self) -> SimTeleop:
        self._pub = publisher(self.session, self.keys.teleop("input"), PRIO_CONTROL,
                              drop_when_congested=False)
        for key, handler in ((self.keys.topic("arm", "state"), self._on_arm),
                             (self.keys.topic("hand", "tactile"), self._on_tactile),
                             (self.keys.teleop("status"), self._on_status)):
            inbox = Inbox(self.session, key, maxsize=256)
            self._inboxes.append(inbox)
            self._tasks.append(asyncio.create_task(self._pump(inbox, handler)))
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await aio.cancel_and_wait(self._tasks)
        for inbox in self._inboxes:
            inbox.undeclare()
        if self._pub is not None:
            with contextlib.suppress(Exception):
                self._pub.undeclare()

    async def _pump(self, inbox: Inbox, handler: Callable[[bytes], None]) -> None:
        async for sample in inbox:
            with contextlib.suppress(CellError):
                handler(sample.payload.to_bytes())
            self._changed.set()

    def _on_arm(self, data: bytes) -> None:
        self.arm = ArmState.decode(data)

    def _on_tactile(self, data: bytes) -> None:
        self.tactile = TactileSample.decode(data)

    def _on_status(self, data: bytes) -> None:
        st = TeachStatus.decode(data)
        self.status = st
        if st.phase == "done":
            self.done_demos.add(st.demo)

    # ------------------------------------------------------------ publishing
    def publish(self, **change: Any) -> TeleopInput:
        base = self._input
        fields: dict[str, Any] = {} if base is None else {
            "position": base.position, "rotation": base.rotation, "preshape": base.preshape,
            "flex": base.flex, "close": base.close, "grasp": base.grasp, "lift": base.lift,
            "release": base.release}
        fields.update(change)
        self.seq += 1
        inp = TeleopInput(stamp=time.time(), seq=self.seq, **fields)
        self._input = inp
        self._pub.put(inp.encode())
        return inp

    async def until(self, what: str, pred: Callable[[], bool], demo: int | None = None,
                    timeout: float | None = None) -> bool:
        """Wait for ``pred``; False if the session ended demonstration ``demo`` meanwhile."""
        loop = asyncio.get_running_loop()
        end = loop.time() + (timeout or self.step_timeout)
        while True:
            if pred():
                return True
            if demo is not None and demo in self.done_demos:
                return False
            left = end - loop.time()
            if left <= 0:
                waited = timeout or self.step_timeout
                raise DeviceTimeout(f"the simulated teacher waited {waited:.0f} s for {what}; "
                                    "is the sim cell running at a usable rate?",
                                    device="sim", step=what)
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await aio.wait_for(self._changed.wait(), min(left, 0.5))

    def _arrived(self, target: np.ndarray) -> Callable[[], bool]:
        def pred() -> bool:
            a = self.arm
            return (a is not None and not a.moving
                    and float(np.linalg.norm(a.position - target)) <= ARRIVE_MM)
        return pred

    # ------------------------------------------------------------ one demonstration
    async def new_scene(self) -> SimScene:
        return await query(self.session, self.keys.cmd("sim", "scene"), SceneRequest(),
                           SimScene, timeout=10.0, device="sim")

    async def sim_truth(self) -> SimScene:
        return await query(self.session, self.keys.cmd("sim", "truth"), None, SimScene,
                           timeout=10.0, device="sim")

    def truth_of(self, scene: Any) -> Any:
        try:
            truth = scene.to_truth(self.batches)
        except (KeyError, IndexError) as err:
            raise ConfigError(f"the sim cell placed head {scene.batch}:{scene.lettuce_index}, "
                              "which this process's [sim] batch does not have; give `cellctl "
                              "teach` the same --config as `cellctl sim`", field="sim") from err
        lt = truth.lettuce
        if abs(lt.length - scene.length) > 1e-6 * max(1.0, scene.length):
            raise ConfigError(
                f"head {scene.batch}:{scene.lettuce_index} is {scene.length:.1f} mm long in the "
                f"sim cell but {lt.length:.1f} mm in this process's [sim] batch; give `cellctl "
                "teach` the same --config as `cellctl sim`", field="sim")
        return truth

    async def demonstrate(self) -> int:
        """One demonstration; returns its number in the session."""
        await self.until("the teaching session to be idle",
                         lambda: self.status is not None and self.status.phase == "idle"
                         and self.status.demo not in self.done_demos)
        assert self.status is not None
        demo = self.status.demo
        scene = await self.new_scene()
        plan = self.teacher.plan(self.truth_of(scene))
        self.plans[demo], self.scenes[demo] = plan, scene
        above = plan.position + np.array([0.0, 0.0, APPROACH_HEIGHT])
        self.publish(position=above, rotation=plan.rotation, preshape=plan.pre, flex=plan.f,
                     close=False, grasp=False, lift=False, release=False)
        if not await self.until("the arm above the grasp", self._arrived(above), demo):
            return demo
        self.publish(position=plan.position)
        if not await self.until("the arm at the grasp", self._arrived(plan.position), demo):
            return demo
        self.publish(close=True)
        seen = {"closing": False, "session": False}
        target = np.asarray(plan.spt, float)

        def squeezed() -> bool:
            st = self.status
            if st is not None and st.phase == "closing":
                seen["session"] = True
            elif seen["session"]:
                return True  # the session's close ended by itself (or failed)
            t = self.tactile
            if t is None:
                return False
            if t.closing:
                seen["closing"] = True
            if not seen["closing"]:
                return False
            spt = significant_pressure(np.asarray(t.pressure, float))
            return bool(np.any(spt >= target)) or not t.closing  # reached, or ended by itself

        if not await self.until("the plan's pressure", squeezed, demo):
            return demo
        self.publish(close=False)
        if not await self.until("the hand to stop",
                                lambda: self.tactile is not None and not self.tactile.closing,
                                demo):
            return demo
        self.publish(grasp=True)
        if not await self.until("the grasp to be recorded",
                                lambda: self.status is not None and self.status.grasped, demo):
            return demo
        self.publish(grasp=False)
        self.publish(lift=True)
        # lift stays held: the session starts the next demonstration only at an input with
        # lift released, which the next demonstrate() sends after placing a new head
        await self.until("the demonstration to finish", lambda: demo in self.done_demos,
                         timeout=self.step_timeout * 3)
        return demo

    async def annotate(self, d: Demonstration) -> dict[str, str]:
        plan, scene = self.plans.get(d.index), self.scenes.get(d.index)
        out: dict[str, str] = {}
        if scene is not None:
            out["lettuce"] = f"{scene.batch}:{scene.lettuce_index}"
        if plan is not None:
            out["teacher_label"] = plan.label
            out["detail"] = plan.detail
        try:
            out["sim_outcome"] = str((await self.sim_truth()).outcome)
        except CellError as err:
            self.log.warning("sim_truth_failed", error=err.message)
        return out


async def teach_sim(session: zenoh.Session, keys: Keys, out_csv: str | Path, n: int,
                    inconsistent: float = 0.06, seed: int = 0, *, config: Config | None = None,
                    log_dir: str | Path | None = None, settings: Settings | None = None,
                    teach: TeachSettings | None = None, run_id: str | None = None,
                    progress: Callable[[Demonstration], None] | None = None,
                    presence_timeout: float | None = None, world: Any = None) -> TeachReport:
    """Teach ``n`` demonstrations with the simulated teacher on a running sim cell reached by
    ``session`` (in-process; no subprocess). Appends to ``out_csv`` and its labels file; with
    ``log_dir`` also writes an MCAP teaching log there. The teacher needs the heads' shape
    models: from ``world`` (the sim cell's World, when it runs in this process) or else built
    from ``config``'s ``[sim]`` section, which must then be the sim cell's."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"n must be a whole number >= 1, got {n!r}", field="n")
    if not 0.0 <= inconsistent <= 1.0:
        raise ConfigError(f"inconsistent must be a share in [0, 1], got {inconsistent}",
                          field="inconsistent")
    cfg = config or Config()
    settings = settings or load_settings(cfg)
    teach = teach or load_teach_settings(cfg.extra)
    await wait_for_devices(session, keys, presence_timeout or teach.presence_timeout,
                           devices=(*DEVICES, "sim"),
                           hint=" (the simulated teacher also needs the sim node of "
                                "`cellctl sim`)")
    batches = world if world is not None else _Batches(cfg.extra.get("sim", {}))
    teacher = SimTeacher(seed=seed, inconsistent_share=inconsistent)
    recorder = _recorder(cfg, log_dir, run_id)
    t0 = time.monotonic()
    try:
        with DemoWriter(out_csv) as writer:
            async with SimTeleop(session, keys, teacher, batches) as tele:
                ts = TeachSession(session, keys, writer, settings=settings, teach=teach,
                                  config=cfg, recorder=recorder, annotate=tele.annotate,
                                  progress=progress)
                run = asyncio.create_task(ts.run(n=n))
                try:
                    for _ in range(n):
                        drive = asyncio.ensure_future(tele.demonstrate())
                        await asyncio.wait({drive, run}, return_when=asyncio.FIRST_COMPLETED)
                        if not drive.done():  # the session ended (or failed) first
                            drive.cancel()
                            break
                        drive.result()
                    demos = await run
                finally:
                    if not run.done():
                        await aio.cancel_and_wait([run])
    finally:
        if recorder is not None:
            recorder.close()
    wall = time.monotonic() - t0
    return _report(writer, demos, tele, wall, recorder)


def _recorder(cfg: Config, log_dir: str | Path | None, run_id: str | None) -> Any:
    if log_dir is None:
        return None
    rec = Recorder(Path(log_dir), RecorderSettings(max_cycles=0), cell_id=cfg.cell.cell_id,
                   run_id=run_id or "teach_" + time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()),
                   metadata={"config": config_metadata(cfg)})
    rec.open()
    from cellctl.live import attach

    attach(rec, cfg)  # [live] port: watch the teaching live
    return rec


def _report(writer: DemoWriter, demos: list[Demonstration], tele: SimTeleop | None,
            wall: float, recorder: Any) -> TeachReport:
    not_written: Counter[str] = Counter()
    by_label: dict[str, dict[str, int]] = {}
    rows = []
    for d in demos:
        label = d.annotation.get("teacher_label", "") or "unlabelled"
        b = by_label.setdefault(label, {"n": 0, "written": 0, "success": 0})
        b["n"] += 1
        b["written"] += int(d.written)
        b["success"] += int(d.outcome == "success")
        if not d.written:
            not_written[d.reason.split(":")[0] or "unknown"] += 1
        rows.append({"demo": d.index, "row": d.row, "outcome": d.outcome, "label": label,
                     "reason": d.reason, "sim_outcome": d.annotation.get("sim_outcome", ""),
                     "wall_s": round(d.finished - d.started, 3)})
    logs = list(recorder.files) if recorder is not None else []
    return TeachReport(csv=writer.path, labels=writer.labels_path, logs=logs,
                       n_demos=len(demos), n_written=sum(d.written for d in demos),
                       n_success=sum(d.outcome == "success" for d in demos),
                       not_written=dict(not_written), by_label=by_label, wall_s=wall,
                       demos=rows)


__all__ = ["DeviceError", "SimTeleop", "TeachReport", "WireError", "teach_sim"]
