"""The soak: many cycles, a fault drawn at random into about one cycle in twenty, every cycle
judged by the independent monitor (``cellctl.faults.monitor``) as the scenarios are.

Per cycle: maybe arm one fault of :data:`FAULTS` (a rule on the interposer or a device seam,
each lasting that cycle), start one cycle, wait for the cell to rest, then judge it from the
driver side and the recording: every raw tactile value under the ceiling in the samples in which
the hand pressed (``Monitor.ceiling``); after a fault, the
arm at rest and the hand holding until the next start; the cycle's record present with its
outcome. A cycle that ends in a fault is followed by the next start (which resets), and the
fault counts as survived when that next cycle runs through. Reported: cycles, successes,
faults injected and survived, unsafe events (must be 0) and lost cycle records (must be 0).
"""

from __future__ import annotations

import asyncio
import random
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from cellctl.faults.interposer import Rule
from cellctl.faults.monitor import Records
from cellctl.faults.rig import Rig
from cellctl.faults.scenario import COMPLETED, HALT_WITHIN, OBSERVE
from cellctl.settings import SupervisorSettings

Inject = Callable[[Rig], Awaitable[list[Rule]]]


def _rule(key: str, action: str, **kw: Any) -> Inject:
    async def inject(rig: Rig) -> list[Rule]:
        assert rig.interposer is not None
        return [rig.interposer.add(Rule(f"{rig.keys.root}/{key}", action, **kw))]
    return inject


def _device(**fields: Any) -> Inject:
    async def inject(rig: Rig) -> list[Rule]:
        await rig.order("set", **fields)
        return []
    return inject


#: name → how to inject it for one cycle (the scenarios' faults that fit in one cycle)
FAULTS: dict[str, Inject] = {
    "tactile-drop": _rule("hand/tactile", "drop", plane="pub", p=0.33),
    "tactile-delay": _rule("hand/tactile", "delay", plane="pub", delay=0.2),
    "tactile-reorder": _rule("hand/tactile", "reorder", plane="pub", window=4, delay=0.1),
    "arm-state-corrupt": _rule("arm/state", "corrupt", plane="pub", bits=8),
    "command-delay": _rule("*/cmd/**", "delay", plane="query", delay=0.15),
    "command-drop": _rule("arm/cmd/move", "drop", plane="query", at_state="approach", count=1),
    "command-corrupt": _rule("arm/cmd/move", "corrupt", plane="query", at_state="approach",
                             count=1),
    "reply-never-comes": _rule("camera/cmd/capture", "drop", plane="reply",
                               at_state="capture", count=1),
    "partition-mid-close": _rule("hand/**", "partition", at_state="close_until_threshold",
                                 duration=2.0, lease=1.0),
    "camera-no-frame": _device(no_frame=True),
    "camera-two-heads": _device(second_head=230.0),
    "hand-sensor-saturated": _device(saturated_sensor=[1, 4]),
    "arm-protective-stop": _device(stop_next_move=True),
}
IGNORE = {"hand-sensor-saturated": {(1, 4)}}  # a sensor broken on purpose says nothing


@dataclass
class SoakReport:
    cycles: int = 0
    successes: int = 0
    failed: int = 0
    faulted: int = 0  # cycles that ended in a fault (injected or not)
    injected: int = 0
    survived: int = 0  # injected faults after which the next cycle ran through
    unsafe: list[str] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)  # the soak could not drive the cell
    by_fault: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    peak_raw: float = float("-inf")
    # cycles in which a sample with the fingers at rest passed the ceiling (the arm or the
    # food pressing, which the hand's ceiling does not govern): reported, not unsafe
    held_over: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        return [f"cycles {self.cycles}: {self.successes} successes, {self.failed} failed, "
                f"{self.faulted} ended in a fault",
                f"faults injected {self.injected} (" + ", ".join(
                    f"{k} {v}" for k, v in sorted(self.by_fault.items())) + f"), survived "
                f"{self.survived}",
                f"unsafe events {len(self.unsafe)} (must be 0); lost cycle records "
                f"{len(self.lost)} (must be 0); peak raw tactile {self.peak_raw:.0f}"
                + (f"; {len(self.errors)} errors" if self.errors else ""),
                f"cycles with the fingers at rest above the ceiling (arm or food pressing, "
                f"not judged): {len(self.held_over)}",
                f"{self.seconds:.0f} s, {self.seconds / max(self.cycles, 1):.2f} s per cycle"]


async def soak(rig: Rig, cycles: int, *, share: float = 0.05, seed: int = 0,
               progress: Callable[[int, SoakReport], None] | None = None,
               scene: Callable[[int], Awaitable[None]] | None = None) -> SoakReport:
    """``cycles`` cycles on ``rig``, a fault of :data:`FAULTS` drawn into each with
    probability ``share``. ``scene(i)`` (if given) is awaited before cycle ``i`` (0-based; the
    closing survival cycle is ``cycles``) and before its fault is armed: it sets the table up
    (bench/bench_faults.py places a scheduled head, so two soaks see the same heads whatever
    the other left on the table)."""
    rng = random.Random(seed)
    rep = SoakReport()
    mon = rig.monitor
    assert mon is not None
    ceiling = SupervisorSettings.pressure_ceiling
    t_start = time.monotonic()
    pending = 0  # injected faults not yet followed by a whole cycle
    names = sorted(FAULTS)
    records = Records(rig.recordings(), rig.run_id)
    for i in range(cycles):
        fault = rng.choice(names) if rng.random() < share else None
        rules: list[Rule] = []
        if scene is not None:
            await scene(i)
        t0 = time.monotonic()
        if fault is not None:
            rep.injected += 1
            rep.by_fault[fault] = rep.by_fault.get(fault, 0) + 1
            rules = await FAULTS[fault](rig)
        gen = rig.generation
        if (await rig.status()).get("state") in ("fault", "aborted"):
            await rig.command("reset")
        reply = await rig.command("start", cycles=1)
        if not reply.ok:
            rep.errors.append(f"cycle {i + 1}: start refused ({reply.message})")
        try:
            await rig.wait_resting(60)
        finally:
            if rules and rig.interposer is not None:
                for r in rules:
                    rig.interposer.remove(r)
            if fault is not None and fault not in ("command-drop", "command-corrupt"):
                await rig.order("clear")
        t1 = time.monotonic()
        started = rig.timeline.started(t0, t1, gen)
        recs = await _records_of(records, started)
        for n in sorted(started):
            rec = recs.get(n)
            if rec is None or not rec.get("outcome"):
                rep.lost.append(n)
                continue
            rep.cycles += 1
            out = rec["outcome"]
            rep.successes += out == "success"
            rep.failed += out == "failed"
            if out == "fault":
                rep.faulted += 1
        last = recs.get(max(started)) if started else None
        if fault is not None:
            pending += 1
        if last is not None and last.get("outcome") in COMPLETED:
            rep.survived += pending  # the cell ran a whole cycle after them
            pending = 0
        ignore = frozenset(IGNORE.get(fault or "", set()))
        f = mon.ceiling(t0, t1, ceiling, ignore)
        if not f.ok:
            rep.unsafe.append(f"cycle {i + 1} ({fault or 'no fault'}): {f.detail}")
        if mon.pressures(t0, t1, ignore).held > ceiling:
            rep.held_over.append(f"cycle {i + 1} ({fault or 'no fault'}): {f.detail}")
        rep.peak_raw = max(rep.peak_raw, mon.peak_raw(t0, t1))
        if last is not None and last.get("outcome") == "fault":
            # the halt: from the fault's announcement, watched before the next start
            seen = next((t for t, g, ev in rig.timeline.events if t >= t0 and g == gen
                         and ev.get("kind") == "transition" and ev.get("target") == "fault"),
                        None)
            if seen is not None:
                await asyncio.sleep(max(0.0, seen + HALT_WITHIN + OBSERVE - time.monotonic()))
                a = mon.arm_at_rest(seen + HALT_WITHIN, time.monotonic())
                h = mon.hand_holds(seen + HALT_WITHIN, time.monotonic())
                for chk in (a, h):
                    if not chk.ok:
                        rep.unsafe.append(f"cycle {i + 1} ({fault or 'no fault'}): "
                                          f"{chk.check}: {chk.detail}")
        if progress is not None:
            progress(i + 1, rep)
    if pending:  # the last cycle faulted: one more, with no fault, shows the cell survived
        if scene is not None:
            await scene(cycles)
        t0 = time.monotonic()
        gen = rig.generation
        await rig.command("start", cycles=1)
        await rig.wait_resting(60)
        started = rig.timeline.started(t0, time.monotonic(), gen)
        recs = await _records_of(records, started)
        rec = recs.get(max(started)) if started else None
        if rec is not None and rec.get("outcome") in COMPLETED:
            rep.survived += pending
    rep.seconds = time.monotonic() - t_start
    return rep


async def _records_of(records: Records, started: set[int], wait: float = 4.0
                      ) -> dict[int, Any]:
    end = time.monotonic() + wait
    while True:
        recs = await asyncio.to_thread(records.get)
        if started <= set(recs) or time.monotonic() > end:
            return recs
        await asyncio.sleep(0.2)


__all__ = ["FAULTS", "SoakReport", "soak"]
