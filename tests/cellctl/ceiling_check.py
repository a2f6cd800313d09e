"""The pressure ceiling, checked from recordings alone — and a lean way to record many closes.

``check_recording`` is the independent check. It does not reuse the code under test: it reads
the MCAP with the ``mcap`` library's own indexed reader, decodes the tactile JSON itself,
recomputes significant pressure in plain Python (per finger, the mean of its values at or
above 70 % of its maximum, 0 when the maximum is ≤ 0: paper §V-C), and for every close (the
samples from entering ``close_until_threshold`` until the fingers are at rest after the
stop: the next phase starts only then, and a sample sent just before the bridge's reply may
be recorded just after the transition) asserts: every raw value ≤ the configured ceiling; no
sample the bridge still marked as closing had crossed a threshold (a crossing stops in its
very sample); the close holds every sample (no sequence gap) and the bridge stopped it.

``run_closes`` drives closes through the real stack without the supervisor's full cycle, so
CI can afford hundreds: the embedded sim cell (``drivers.simcell.sim_cell``: world, the three
driver nodes and the hand bridge on loopback zenoh, the leashed sim clock), a client session
with the same device clients the supervisor uses, and the supervisor's ``Recorder`` writing
the tactile stream, transitions, actions and config exactly as a cycle does. Per close: a
fresh head (cycling through the unseen test batch), the simulated teacher's intended grasp,
the arm above it and down at full speed, a close with a threshold drawn from a mix meant to
press the ceiling (the teacher's; just under the ceiling, as in teleoperated teaching; high
random ones), then open. ~2.5 s of sim time per close.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FRACTION = 0.7  # the paper's "70 % of the finger's maximum"
CLOSE = "close_until_threshold"


# ---------------------------------------------------------------------- the independent check


def spt(row: list[float]) -> float:
    m = max(row)
    if m <= 0.0:
        return 0.0
    sel = [v for v in row if v >= FRACTION * m]
    return sum(sel) / len(sel)


@dataclass
class CloseCheck:
    cycle: int
    thresholds: list[float]
    samples: int = 0
    peak: float = float("-inf")  # highest raw value in the close
    stop_seq: int = -1  # first sample the bridge no longer marked as closing
    stop_crossed: bool = False  # ... and it had crossed a threshold
    immediate: bool = False  # the bridge stopped in the first sample it handled
    problems: list[str] = field(default_factory=list)


@dataclass
class Report:
    path: str
    ceiling: float
    closes: list[CloseCheck] = field(default_factory=list)

    @property
    def problems(self) -> list[str]:
        return [f"cycle {c.cycle}: {p}" for c in self.closes for p in c.problems]

    @property
    def peak(self) -> float:
        return max((c.peak for c in self.closes), default=float("-inf"))

    def line(self) -> str:
        n = len(self.closes)
        thr = sum(c.stop_crossed for c in self.closes)
        return (f"{n} closes, {sum(c.samples for c in self.closes)} samples: peak raw "
                f"{self.peak:.0f} (ceiling {self.ceiling:g}), {thr} threshold stops in their "
                f"crossing sample, {len(self.problems)} problems")


def _config(reader: Any) -> dict[str, Any]:
    for m in reader.iter_metadata():
        if m.name == "config" and "config" in m.metadata:
            return dict(json.loads(m.metadata["config"]))
    raise AssertionError("the recording has no config metadata record")


def check_recordings(paths: list[Path] | list[str]) -> Report:
    """:func:`check_recording` over the files of one run (the recorder rotates them)."""
    reports = [check_recording(p) for p in paths]
    if not reports:
        raise AssertionError("no recording to check")
    out = Report(", ".join(r.path for r in reports), reports[0].ceiling)
    for r in reports:
        assert r.ceiling == out.ceiling, "the ceiling changed between files of one run"
        out.closes.extend(r.closes)
    return out


def check_recording(path: str | Path) -> Report:
    from mcap.reader import make_reader

    from cellctl.settings import SupervisorSettings

    with open(path, "rb") as f:
        reader = make_reader(f)
        sup = (_config(reader).get("extra") or {}).get("supervisor") or {}
        ceiling = float(sup.get("pressure_ceiling", SupervisorSettings.pressure_ceiling))
        floor = float(sup.get("min_threshold", SupervisorSettings.min_threshold))
        report = Report(str(path), ceiling)
        thresholds: dict[int, list[float]] = {}
        current: CloseCheck | None = None
        window: list[dict[str, Any]] = []
        tail = False  # the close state has been left: the window runs on until the fingers rest

        def finish() -> None:
            nonlocal current, tail
            assert current is not None
            _judge(current, window, ceiling)
            report.closes.append(current)
            current, tail = None, False

        for _schema, channel, message in reader.iter_messages(
                topics=["/hand/tactile", "/cell/transition", "/cell/action"],
                log_time_order=True):
            msg = json.loads(message.data)
            if channel.topic == "/cell/action":
                # the supervisor sends the policy's spt clipped to [floor, ceiling − 1]
                thresholds[int(msg["cycle"])] = [
                    min(max(float(msg[f"spt_{k}"]), floor), ceiling - 1.0) for k in (1, 2, 3)]
            elif channel.topic == "/cell/transition":
                if current is not None and (msg["target"] == CLOSE or tail):
                    finish()  # a new close, or the next phase's own transition
                if msg["target"] == CLOSE:
                    cycle = int(msg["cycle"])
                    current = CloseCheck(cycle, thresholds.get(cycle, []))
                    window = []
                elif msg["source"] == CLOSE and current is not None:
                    # samples the bridge sent before its reply may be recorded just after the
                    # transition: a close ends where its fingers have come to rest
                    tail = True
                    if _at_rest(window):
                        finish()
            elif current is not None:
                window.append(msg)
                if tail and _at_rest(window):
                    finish()
        if current is not None:
            finish()
    return report


def _at_rest(window: list[dict[str, Any]]) -> bool:
    """The bridge has stopped the close and the last two samples show no finger moving."""
    if len(window) < 2 or window[-1]["closing"] or window[-2]["closing"]:
        return False
    a, b = window[-2]["flex"], window[-1]["flex"]
    return max(abs(float(x) - float(y)) for x, y in zip(a, b, strict=True)) <= 1e-4


def _judge(c: CloseCheck, window: list[dict[str, Any]], ceiling: float) -> None:
    if len(c.thresholds) != 3:
        c.problems.append("no action (thresholds) recorded before the close")
        return
    if not window:
        c.problems.append("no tactile sample recorded during the close")
        return
    window.sort(key=lambda m: int(m["seq"]))
    seqs = [int(m["seq"]) for m in window]
    gaps = [b for a, b in itertools.pairwise(seqs) if b != a + 1]
    if gaps:
        c.problems.append(f"samples missing from the recording before seq {gaps[:5]}")
    was_closing = False
    for m in window:
        rows = [[float(v) for v in m[f"finger_{k}"]] for k in (1, 2, 3)]
        top = max(max(r) for r in rows)
        c.samples += 1
        c.peak = max(c.peak, top)
        if top > ceiling:
            c.problems.append(f"seq {m['seq']}: a sensor read {top:.0f} > ceiling {ceiling:g}")
        crossed = any(spt(r) >= t for r, t in zip(rows, c.thresholds, strict=True))
        if m["closing"]:
            was_closing = True
            if crossed:
                c.problems.append(f"seq {m['seq']}: a threshold was crossed and the bridge "
                                  "still reported closing (no stop in the crossing sample)")
        elif was_closing and c.stop_seq < 0:
            c.stop_seq, c.stop_crossed = int(m["seq"]), crossed
    if not was_closing:
        # stopped in the first sample it handled (a threshold already met when the close
        # began, the fingers pressing from the approach): nothing was closing to stop
        c.immediate = True
    elif c.stop_seq < 0:
        c.problems.append("the close never stopped within its window")
    if not _at_rest(window):
        c.problems.append("the recording ends with the fingers still moving")


# ---------------------------------------------------------------------- many closes, lean


@dataclass
class Condition:
    """One way of running the cell (the issue's list)."""

    name: str
    rate: float = 5.0  # sim / wall time asked for
    hand: dict[str, Any] = field(default_factory=dict)  # [hand] sim backend (+ node) options
    busy: bool = False  # a busy-loop process beside the cell for the whole run
    # share of closes expected to end on their threshold (the rest: the predictive ceiling).
    # A hand 130 ms late at the final speed leaves the ceiling to decide most closes: its
    # pressure runs on for the whole latency, so the bridge stops far earlier
    threshold_share: float = 1 / 6


DEFAULT = Condition("default rate 5")
FAST = Condition("rate 20", rate=20.0)
LOADED = Condition("rate 5, host loaded", busy=True)
LATE = Condition("hand obeys 40–130 ms late", rate=10.0,
                 hand={"command_lag_min": 0.04, "command_lag_max": 0.13, "deceleration": 10.0},
                 threshold_share=1 / 100)
# the same hand with the threshold stop leading by 0.75 of its lag (cellctl run's embedded
# default: cellctl.run.EMBEDDED_HAND): the stops it sends early must keep the ceiling too
LATE_LEAD = Condition("hand 40–130 ms late, threshold stop leading", rate=10.0,
                      hand={"command_lag_min": 0.04, "command_lag_max": 0.13,
                            "deceleration": 10.0, "node": {"threshold_lead": 0.75}},
                      threshold_share=1 / 100)


@contextmanager
def busy_loop(on: bool) -> Iterator[None]:
    """A CPU-bound process beside the cell (ended by its pid when done)."""
    import subprocess

    if not on:
        yield
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        proc.kill()
        proc.wait(timeout=10)


@dataclass
class RunResult:
    recordings: list[Path]
    closes: int
    reasons: dict[str, int]
    wall_s: float
    sim_s: float
    # counts per threshold stop: how far the highest significant pressure after the stop (the
    # fingers at rest) ended past that finger's threshold; negative: short of it
    overshoot: list[float] = field(default_factory=list)


THRESHOLD_MIX = ("teacher", "under_ceiling", "high")


async def run_closes(condition: Condition, n: int, out_dir: Path, seed: int = 0,
                     ceiling: float = 100.0) -> RunResult:
    import time

    from cellctl.core import config as cfgmod
    from cellctl.core.bus import BusConfig, open_session
    from cellctl.core.keys import Keys
    from cellctl.recorder import Recorder, config_metadata
    from cellctl.settings import RecorderSettings
    from drivers.clients import ArmClient, HandClient
    from drivers.messages import CloseCommand, MoveCommand
    from drivers.reflex.tactile import significant_pressure
    from drivers.sim.lettuce import LettucePose
    from drivers.sim.teacher import SimTeacher
    from drivers.simcell import sim_cell

    cfg = cfgmod.from_dict({"cell": {"cell_id": "ceil", "data_dir": str(out_dir)},
                            "hand": dict(condition.hand),
                            "supervisor": {"pressure_ceiling": ceiling}},
                           source=f"<ceiling check: {condition.name}>")
    rng = np.random.default_rng(seed)
    teacher = SimTeacher(seed=seed + 1, inconsistent_share=0.0)
    reasons: dict[str, int] = {}
    overshoot: list[float] = []
    rec = Recorder(out_dir / "recordings", RecorderSettings(images=False, max_cycles=0),
                   cell_id="ceil", metadata={"config": config_metadata(cfg)})
    rec.open()
    with busy_loop(condition.busy):
        async with sim_cell(cfg, rate=condition.rate, seed=seed, auto_scene=False) as cell:
            with open_session(BusConfig(connect=list(cell.bus.listen))) as session:
                keys = Keys("ceil")
                arm, hand = ArmClient(session, keys), HandClient(session, keys)
                inbox = hand.tactile(maxsize=4096)
                last_seq = -1

                async def record() -> None:
                    nonlocal last_seq
                    while True:
                        s = hand.decode(await inbox.get())
                        rec.tactile(s, significant_pressure(s.pressure))
                        last_seq = s.seq

                recorder_task = asyncio.create_task(record())
                world = cell.world
                world.use_batch("test")
                period = world.period
                t_wall, t_sim = time.monotonic(), cell.clock.now()
                try:
                    home_yaw = float(np.arctan2(world.arm.home_rotation[1, 0],
                                                world.arm.home_rotation[0, 0]))
                    for i in range(n):
                        # the head turned so its grasp needs little tool rotation from home
                        # (the 2 rad/s wrist would take most of the close's sim time)
                        first = world.new_scene(i % len(world.batch))
                        yaw = home_yaw - np.pi / 2 + float(rng.uniform(-0.3, 0.3))
                        truth = world.new_scene(i % len(world.batch), pose=LettucePose(
                            float(first.centre[0]), float(first.centre[1]), yaw, 0.0))
                        plan = teacher.plan(truth, "consistent")
                        kind = THRESHOLD_MIX[i % len(THRESHOLD_MIX)]
                        thr = {"teacher": plan.spt,
                               "under_ceiling": np.full(3, ceiling - 2.0),
                               "high": rng.uniform(0.6 * ceiling, ceiling - 1.0, 3)}[kind]
                        thr = np.clip(np.asarray(thr, float), 5.0, ceiling - 1.0)
                        vec = np.concatenate([plan.position, plan.rotation[:, 2],
                                              plan.rotation[:, 0], plan.rotation[:, 1],
                                              [plan.f, plan.pre], thr])
                        rec.action(i + 1, vec)
                        await hand.preshape(float(plan.pre), flex=float(plan.f))
                        above = plan.position + np.array([0.0, 0.0, 120.0])
                        for target in (above, plan.position):
                            await arm.move(MoveCommand(target, plan.rotation, speed=1000.0,
                                                       linear=True), timeout=30.0)
                        rec.transition("approached", "approach", CLOSE, i + 1)
                        res = await hand.close_until(CloseCommand(
                            thresholds=thr, ceiling=ceiling, speed=1.0, final_speed=0.3,
                            timeout=4.0, preshape=float(plan.pre), flex_start=float(plan.f)),
                            timeout=30.0)
                        reasons[res.reason] = reasons.get(res.reason, 0) + 1
                        if res.reason == "threshold":
                            overshoot.append(float(np.max(np.asarray(res.peak_after_stop)
                                                          - np.asarray(thr))))
                        # the recorder is fed over zenoh and may lag: let it catch up with the
                        # hand (the close's last samples) before the phase changes
                        latest = int(cell.clock.now() / period) - 2
                        deadline = time.monotonic() + 2.0
                        while last_seq < latest and time.monotonic() < deadline:
                            await asyncio.sleep(0.002)
                        rec.transition("closed", CLOSE, "lift", i + 1)
                        if recorder_task.done():
                            recorder_task.result()  # raises why recording stopped
                        await hand.open()
                        rec.end_cycle()
                    # the last close's settle samples are on their way: record them
                    settled, deadline = last_seq + 8, time.monotonic() + 5.0
                    while last_seq < settled and time.monotonic() < deadline:
                        if recorder_task.done():
                            recorder_task.result()  # raises why recording stopped
                        await asyncio.sleep(0.005)
                finally:
                    wall = time.monotonic() - t_wall
                    sim = cell.clock.now() - t_sim
                    recorder_task.cancel()
                    inbox.undeclare()
    rec.close()
    return RunResult(list(rec.files), n, reasons, wall, sim, overshoot)


