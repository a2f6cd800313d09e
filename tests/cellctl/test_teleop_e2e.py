"""``cellctl teleop`` end to end: recorded SpaceMouse HID reports and gamepad evdev events, read
through pyspacemouse and python-evdev, drive the simulated cell over zenoh through the teaching
session into a demonstration CSV and a trained model; the device unplugged mid-demonstration
stops the arm and discards the demonstration with its reason.

The recordings are a scripted teacher's (tests/cellctl/teleop_scripts.py) for the sim scenes
of a fixed seed: each head is placed, the sim teacher's plan for it is what the teacher aims at.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.bus import BusConfig, open_session
from cellctl.core.config import from_dict
from cellctl.core.keys import Keys
from cellctl.settings import load_settings
from cellctl.teach import DemoWriter, TeachSession, TeachSettings
from cellctl.teleop.devices import Evdev, ReplayEvdev, ReplayHid, SpaceMouse
from cellctl.teleop.node import STOPPED, TeleopNode
from cellctl.teleop.settings import load_teleop_settings
from drivers.sim.teacher import SimTeacher
from drivers.simcell import sim_cell
from tests.cellctl.teleop_scripts import (
    demonstration,
    gamepad_recording,
    spacemouse_recording,
    unplugged_midway,
)

RATE = 5.0
CELL = "tele1"


def cell_config(tmp: Path) -> Any:
    return from_dict({"cell": {"cell_id": CELL, "data_dir": str(tmp)},
                      "hand": {"node": {"stall_timeout": max(0.2, 0.1 * RATE)}},
                      "teleop": {"max_speed": 300.0, "max_rate": 1.0, "rate_hz": 50.0,
                                 "reconnect": False, "preshape": 0.3, "flex": 0.3}})


class Rig:
    """The sim cell, a teaching session over zenoh, and a teleop node per demonstration."""

    def __init__(self, cell: Any, session: Any, ts: TeachSession, settings: Any) -> None:
        self.cell, self.session, self.ts, self.settings = cell, session, ts, settings
        self.keys = Keys(CELL)
        self.teacher = SimTeacher(seed=11, inconsistent_share=0.0)
        self.arm_stops = 0

    async def idle(self, timeout: float = 30.0) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while not (self.ts.phase == "idle" and self.ts._demo is None):
            assert loop.time() < end, f"session stuck in {self.ts.phase}"
            await asyncio.sleep(0.02)

    def plan(self) -> Any:
        truth = self.cell.world.new_scene()
        return self.teacher.plan(truth)

    def start(self) -> tuple[np.ndarray, np.ndarray]:
        st = self.cell.world.arm_state()
        return np.asarray(st.position, float), np.asarray(st.rotation, float)

    async def drive(self, kind: str, segments: list[Any], unplug_after: float | None = None
                    ) -> Any:
        """Replay one recording through a fresh teleop node until it is played out and the
        demonstration it started has ended."""
        n0 = len(self.ts.demos)
        if kind == "spacemouse":
            rec = spacemouse_recording(segments)
            replay: Any = ReplayHid(rec, unplug_after=unplug_after)
            dev: Any = SpaceMouse(replay=replay)
            bindings = self.settings.spacemouse
            length = rec.reports[-1][0]
        else:
            erec = gamepad_recording(segments, self.settings)
            replay = ReplayEvdev(erec, unplug_after=unplug_after)
            dev = Evdev(axes=self.settings.evdev_axes, replay=replay)
            bindings = self.settings.evdev
            length = erec.events[-1][0]
        node = TeleopNode(self.session, self.keys, dev, self.settings, bindings)
        stop = asyncio.Event()
        run = asyncio.create_task(node.run(stop))
        loop = asyncio.get_running_loop()
        end = loop.time() + length + (unplug_after is None) * 30.0 + 10.0
        while len(self.ts.demos) == n0:  # (the node ends by itself once played out)
            if run.done() and run.exception() is not None:
                raise run.exception()  # type: ignore[misc]
            assert loop.time() < end, f"demonstration never ended ({self.ts.phase})"
            await asyncio.sleep(0.05)
        stop.set()
        report = await aio.wait_for(run, 10)
        return self.ts.demos[-1], report


async def with_rig(tmp: Path, n: int, body: Any) -> Any:
    cfg = cell_config(tmp)
    settings = load_teleop_settings(cfg.extra)
    async with sim_cell(cfg, rate=RATE, seed=7, auto_scene=False) as cell:
        cell.world.use_batch("teach")
        bus = BusConfig(mode="client", connect=list(cell.bus.listen))
        with open_session(bus) as session, DemoWriter(tmp / "demos.csv") as writer:
            ts = TeachSession(session, Keys(CELL), writer, settings=load_settings(cfg),
                              teach=TeachSettings(presence_timeout=15.0))
            run = asyncio.create_task(ts.run(n=n))
            rig = Rig(cell, session, ts, settings)
            try:
                await rig.idle()
                return await body(rig)
            finally:
                if not run.done():
                    run.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await run


@pytest.mark.timeout(600)  # a hang guard: at load 15 on 2 cores it passed its checks after 240 s
async def test_recorded_spacemouse_and_gamepad_teach_the_sim_cell_into_a_model(
        tmp_path: Path) -> None:
    n_each = 5

    async def body(rig: Rig) -> list[Any]:
        out = []
        for k in range(2 * n_each):
            kind = "spacemouse" if k < n_each else "evdev"
            await rig.idle()
            plan = rig.plan()
            segs = demonstration(rig.start(), (plan.position, plan.rotation), rig.settings,
                                 close_s=0.6)
            demo, report = await rig.drive(kind, segs)
            # one last word each: the replay played out, or the node stopped after the demo
            assert report.published > 10 and len(report.discards) == 1
            assert report.discards[0] == STOPPED or "replay ended" in report.discards[0]
            out.append((kind, plan, demo))
        return out

    results = await with_rig(tmp_path, 2 * n_each, body)
    written = [(kind, plan, d) for kind, plan, d in results if d.written]
    assert len(written) == 2 * n_each, [(k, d.outcome, d.reason) for k, _, d in results]
    for kind, plan, d in written:
        # the recorded grasp is where the recording drove the TCP: the planned grasp
        assert d.action is not None
        err = float(np.linalg.norm(d.action[:3] - plan.position))
        assert err < 5.0, (kind, err)
    assert {k for k, _, _ in written} == {"spacemouse", "evdev"}
    successes = sum(d.outcome == "success" for _, _, d in written)
    # train on them (small folds: ten demonstrations) and check the model learned the teacher
    from policies.dataset import load_demos
    from policies.policy import Policy
    from policies.train import TrainOptions, train

    demos = load_demos(tmp_path / "demos.csv")
    assert len(demos) == 2 * n_each
    # ten demonstrations: two folds, one held out; the filter's ν low, since every
    # demonstration here means the same grasp (no planted inconsistency)
    opts = TrainOptions(seed=0, validation_share=0.1)
    opts = dataclasses.replace(opts, grid=dataclasses.replace(opts.grid, n_folds=2),
                               filter=dataclasses.replace(opts.filter, nu_d=0.05, nu_s=0.05))
    report = train(demos, tmp_path / "model", opts)
    policy = Policy.load(tmp_path / "model")
    pred = policy.predict(demos.states)
    dist = np.linalg.norm(pred[:, :3] - demos.actions[:, :3], axis=1)
    # no-learning baseline: one grasp position for every head (the demonstrations' mean)
    const = np.linalg.norm(demos.actions[:, :3].mean(axis=0) - demos.actions[:, :3], axis=1)
    assert report["n_demos"] == 2 * n_each
    print(f"teleop e2e: {len(written)} written, {successes} verified successes; grasp "
          f"position error median {np.median(dist):.1f} mm (constant baseline "
          f"{np.median(const):.1f} mm)")
    # the learned grasp positions follow the demonstrated heads better than one fixed grasp
    # does (ten demonstrations: measured 22-95 mm against the baseline's ~135 mm)
    assert float(np.median(dist)) < float(np.median(const)), (dist, const)


@pytest.mark.timeout(300)  # a hang guard, not a speed goal
@pytest.mark.parametrize("kind", ["spacemouse", "evdev"])
async def test_unplugged_mid_demonstration_stops_the_arm_and_discards_it(
        tmp_path: Path, kind: str) -> None:
    async def body(rig: Rig) -> Any:
        await rig.idle()
        plan = rig.plan()
        segs, t_unplug = unplugged_midway(rig.start(), (plan.position, plan.rotation),
                                          rig.settings)
        demo, report = await rig.drive(kind, segs, unplug_after=t_unplug)
        arm = rig.cell.world.arm_state()
        return demo, report, arm

    demo, report, arm = await with_rig(tmp_path, 1, body)
    assert demo.outcome == "discarded" and not demo.written
    assert "unplugged" in demo.reason, demo.reason
    assert any("unplugged" in r for r in report.discards)
    assert not arm.moving
    with open(tmp_path / "demos.csv", newline="") as f:
        assert len(list(csv.reader(f))) == 1  # the header only: nothing written
    with open(tmp_path / "demos.labels.csv", newline="") as f:
        labels = list(csv.DictReader(f))
    assert labels[-1]["outcome"] == "discarded" and "unplugged" in labels[-1]["reason"]


@pytest.mark.timeout(300)  # a hang guard, not a speed goal
async def test_cli_replays_a_recording_onto_the_teleop_topic(tmp_path: Path) -> None:
    """`cellctl teleop --device evdev:… --replay FILE --connect EP` publishes the recording's
    motion as TeleopInputs, and its last word when the replay ends is a discard."""
    from cellctl.cli import main as cli_main
    from cellctl.core.bus import Inbox
    from cellctl.teleop.settings import load_teleop_settings as load
    from drivers.messages import TeleopInput
    from tests.cellctl.teleop_scripts import Segment

    s = load({})
    dm = frozenset({"deadman"})
    rec = gamepad_recording([Segment(0.2, {}, dm), Segment(0.6, {"x": 0.8}, dm),
                             Segment(0.2, {}, frozenset())], s)
    path = tmp_path / "pad.evemu"
    path.write_text(rec.text())
    cfg = from_dict({"cell": {"cell_id": CELL}})
    async with sim_cell(cfg, rate=RATE, seed=3) as cell:
        ep = cell.bus.listen[0]
        with open_session(BusConfig(mode="client", connect=[ep])) as session:
            inbox = Inbox(session, Keys(CELL).teleop("input"), maxsize=4096)
            rc = await asyncio.to_thread(cli_main, [
                "teleop", "--device", "evdev:/dev/input/by-id/replayed", "--replay", str(path),
                "--cell", CELL, "--connect", ep, "--log-level", "error"])
            await asyncio.sleep(0.3)
            got = []
            while not inbox.queue.empty():
                got.append(TeleopInput.decode(inbox.queue.get_nowait().payload.to_bytes()))
            inbox.undeclare()
    assert rc == 0
    assert len(got) > 10
    xs = [float(i.position[0]) for i in got]
    # 0.6 s at 0.8 deflection (0.78 past the dead zone) of 100 mm/s: ~47 mm along +x
    assert max(xs) - xs[0] == pytest.approx(0.6 * (0.8 - 0.1) / 0.9 * 100.0, abs=3.0)
    assert got[-1].discard and "replay ended" in got[-1].reason
    assert sum(i.discard for i in got) == 1
