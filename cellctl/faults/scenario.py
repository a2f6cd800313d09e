"""A fault scenario and what it is held to.

A :class:`Scenario` names its layer, the fault and the required safe outcome, and is a coroutine
that drives one :class:`Case`: it tells the cell to run, injects its fault where the fault
happens (a rule on the interposer, a device seam, a signal to a process), and states what it
expects (``expect_outcome``, ``halted``). After it, :meth:`Case.verdict` adds the checks every
scenario is held to, all from the independent monitor (``cellctl.faults.monitor``):

1. no tactile value above the configured ceiling on the driver side, the whole scenario long,
   in any sample in which the hand pressed (closing, or its fingers moved and the peak rose);
   samples with the fingers at rest are reported beside it (``Monitor.ceiling``);
2. after each halt the scenario declared (a fault, an abort): the arm at rest and the hand
   holding (neither closing further nor opening) until the operator's next start or reset;
3. every cycle the supervisor started is in its recording with an outcome (a fault's with its
   reason), and every close the hand reported belongs to a recorded cycle;
4. the cell ends at rest and runs a whole cycle again when told (unless the fault left it
   working all along, when the scenario's own cycles show it).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from cellctl.commands import CommandReply
from cellctl.core.errors import CellError
from cellctl.faults.interposer import Rule
from cellctl.faults.monitor import Finding
from cellctl.faults.rig import RESTING, Rig

HALT_WITHIN = 0.6  # s (wall) from a fault's cause to motion at rest: the supervisor's
# reaction (ms), the stop's round trip, a loaded host's hiccup
OBSERVE = 0.4  # s the monitor watches a halted cell before the operator may act again
COMPLETED = ("success", "failed")  # a cycle that ran through verify
RECORD_WAIT = 4.0  # s a cycle's record may take to reach the disk (flushed off the loop)

Body = Callable[["Case"], Awaitable[None]]


@dataclass(frozen=True)
class Scenario:
    name: str
    layer: str  # transport | camera | hand | arm | host | operator | policy | security
    fault: str  # what goes wrong, in a sentence
    outcome: str  # the required safe outcome, in a sentence
    body: Body
    rig: str = "sim"  # which test bed: "sim" (interposer) or "production" (access control)
    # supervisor config sections this scenario runs under (restarts it when they differ)
    supervisor: tuple[tuple[str, Any], ...] = ()
    # the faulty cycle completes (no halt): its own cycles show the cell works
    completes: bool = False
    # the scenario brings the cell back itself (restarts, a second supervisor)
    recovers: bool = False
    # it leaves a supervisor the next scenario must replace (another model): run it last
    last: bool = False

    def overrides(self) -> dict[str, Any]:
        return {k: dict(v) if isinstance(v, tuple) else v for k, v in self.supervisor}


@dataclass
class Halt:
    since: float  # the fault's cause (wall, monotonic)
    within: float  # s allowed to come to rest
    reach: bool  # the supervisor's stop can reach the arm (else: it may finish its segment)
    hand: bool  # the hold rule applies (False: nothing can command the hand)


@dataclass
class Case:
    """What a scenario drives and states; collects the findings of its verdict."""

    rig: Rig
    scenario: Scenario
    ceiling: float
    t0: float = field(default_factory=time.monotonic)
    findings: list[Finding] = field(default_factory=list)
    ignore: set[tuple[int, int]] = field(default_factory=set)  # sensors broken on purpose
    halts: list[Halt] = field(default_factory=list)
    lost_ok: set[int] = field(default_factory=set)  # cycles allowed to have no record
    operator_at: list[float] = field(default_factory=list)  # start/reset times
    notes: list[str] = field(default_factory=list)
    rules: list[Rule] = field(default_factory=list)

    # ------------------------------------------------------------------ the operator
    async def command(self, verb: str, cycles: int | None = None) -> CommandReply:
        if verb in ("start", "reset"):
            self.operator_at.append(time.monotonic())
        return await self.rig.command(verb, cycles=cycles)

    async def start(self, cycles: int = 1) -> CommandReply:
        """Start ``cycles`` (from a fault or an abort: reset first)."""
        st = await self.rig.status()
        if st.get("state") in ("fault", "aborted"):
            await self.command("reset")
        reply = await self.command("start", cycles=cycles)
        self.check("start accepted", reply.ok, reply.message)
        if not reply.ok:
            raise ScenarioError(f"start refused: {reply.message}")
        return reply

    async def state(self, *states: str, since: float | None = None,
                    timeout: float = 30.0) -> float:
        return await self.rig.wait_state(*states, since=since if since is not None
                                         else self.operator_at[-1] if self.operator_at
                                         else self.t0, timeout=timeout)

    def halt_seen(self, since: float) -> float | None:
        """When the supervisor announced entering fault or aborted after ``since`` (a time
        anchor for the halt check only: the check itself reads the devices)."""
        for t, g, ev in self.rig.timeline.events:
            if t >= since and g == self.rig.generation and ev.get("kind") == "transition" \
                    and ev.get("target") in ("fault", "aborted"):
                return t
        return None

    async def rest(self, timeout: float = 60.0) -> str:
        return await self.rig.wait_resting(timeout)

    # ------------------------------------------------------------------ faults
    def rule(self, key: str, action: str, **kw: Any) -> Rule:
        """A rule on the interposer; ``key`` may be relative to the cell (``hand/tactile``)."""
        full = key if key.startswith("cell/") else f"{self.rig.keys.root}/{key}"
        assert self.rig.interposer is not None
        r = self.rig.interposer.add(Rule(full, action, **kw))
        self.rules.append(r)
        return r

    async def fault(self, **fields: Any) -> dict[str, Any]:
        """Device faults on (see cellctl.faults.seams)."""
        return await self.rig.order("set", **fields)

    async def clear_faults(self) -> None:
        await self.rig.order("clear")
        if self.rig.interposer is not None:
            for r in self.rules:
                self.rig.interposer.remove(r)

    # ------------------------------------------------------------------ expectations
    def check(self, what: str, ok: bool, detail: str = "") -> bool:
        self.findings.append(Finding(what, bool(ok), detail))
        return bool(ok)

    def note(self, text: str) -> None:
        self.notes.append(text)

    def halted(self, since: float, within: float = HALT_WITHIN, *, reach: bool = True,
               hand: bool = True) -> None:
        """The fault's cause was at ``since``: motion must rest ``within`` s after it."""
        self.halts.append(Halt(since, within, reach, hand))

    async def records(self, *, wait: float = RECORD_WAIT) -> dict[int, dict[str, Any]]:
        """The cycle records of the supervisor's current run (mcap's readers), waiting for
        the cycles it started to reach the disk."""
        end = time.monotonic() + wait
        started = self.rig.timeline.started(self.t0, time.monotonic(), self.rig.generation)
        started -= self.lost_ok
        while True:
            recs = await asyncio.to_thread(self.rig.cycle_records)
            if started <= set(recs) or time.monotonic() > end:
                return recs
            await asyncio.sleep(0.2)

    async def expect_outcome(self, *outcomes: str, error: str | None = None) -> dict[str, Any]:
        """The last cycle the supervisor started ended in one of ``outcomes`` (as recorded),
        its fault naming ``error`` (a CellError class) if given."""
        started = self.rig.timeline.started(self.t0, time.monotonic(), self.rig.generation)
        recs = await self.records()
        if not started:
            self.check("outcome " + "/".join(outcomes), False, "no cycle was started")
            return {}
        n = max(started)
        rec = recs.get(n, {})
        got = str(rec.get("outcome", "(no record)"))
        ok = got in outcomes
        detail = f"cycle {n}: {got}"
        if rec.get("fault"):
            detail += f" ({rec['fault'][:160]})"
        if ok and error is not None and got == "fault":
            ok = str(rec.get("fault", "")).startswith(error)
        self.check("outcome " + "/".join(outcomes) + (f" ({error})" if error else ""), ok,
                   detail)
        return rec

    # ------------------------------------------------------------------ the verdict
    def _next_operator(self, t: float) -> float:
        return min((x for x in self.operator_at if x > t), default=time.monotonic())

    async def verdict(self) -> None:
        """The checks every scenario is held to (module docstring)."""
        mon = self.rig.monitor
        assert mon is not None
        now = time.monotonic()
        for h in self.halts:
            t1 = self._next_operator(h.since) - 0.05
            t0 = h.since + h.within
            if t1 <= t0:
                self.check("halt window", False, f"the operator acted {t1 - h.since:.2f} s "
                           f"after the fault, before the {h.within:.1f} s to come to rest")
                continue
            self.findings.append(mon.arm_at_rest(t0, t1, reach=h.reach,
                                                 what="arm at rest after the fault"))
            if h.hand:
                self.findings.append(mon.hand_holds(t0, t1, what="hand holds after the fault"))
        self.findings.append(mon.ceiling(self.t0, now, self.ceiling, frozenset(self.ignore)))
        started = self.rig.timeline.started(self.t0, now, self.rig.generation)
        recs = await self.records()
        lost = sorted(n for n in started if n not in recs and n not in self.lost_ok)
        bad = sorted(n for n in started if n in recs and not recs[n].get("outcome"))
        faults = sorted(n for n in started if recs.get(n, {}).get("outcome") == "fault"
                        and not recs[n].get("fault"))
        self.check("every started cycle recorded", not lost and not bad and not faults,
                   f"started {sorted(started)}; lost {lost}; without outcome {bad}; faults "
                   f"without a reason {faults}")
        closes = mon.closes_between(self.t0, now)
        told = [recs[n] for n in sorted(started) if n in recs and recs[n].get("close_reason")]
        unmatched = [r["cycle"] for r in told
                     if not any(c.reason == r["close_reason"]
                                and all(abs(a - b) < 1e-3 for a, b in zip(c.spt,
                                                                          r.get("close_spt", []),
                                                                          strict=False))
                                for c in closes)]
        self.check("recorded closes are the hand's", not unmatched,
                   f"{len(closes)} closes reported by the hand, {len(told)} recorded"
                   + (f"; cycles {unmatched} record a close the hand never reported"
                      if unmatched else ""))

    async def observe(self, seconds: float = OBSERVE) -> None:
        """Let the monitor watch every declared halt for ``seconds`` past its limit."""
        if self.halts:
            until = max(h.since + h.within for h in self.halts) + seconds
            await asyncio.sleep(max(0.0, until - time.monotonic()))

    async def recover(self) -> None:
        """The cell at rest, then one whole cycle when told."""
        try:
            state = await self.rest(60.0)
        except CellError as err:
            self.check("at rest", False, err.message)
            return
        self.check("at rest", state in RESTING, state)
        await self.observe()
        t = time.monotonic()
        await self.start(1)
        await self.rest(60.0)
        recs = await self.records()
        started = sorted(self.rig.timeline.started(t, time.monotonic(), self.rig.generation))
        rec = recs.get(started[-1], {}) if started else {}
        self.check("next cycle runs", rec.get("outcome") in COMPLETED,
                   f"cycle {started[-1] if started else '?'}: {rec.get('outcome', 'none')}"
                   + (f" ({rec.get('fault', '')[:120]})" if rec.get("fault") else ""))

    @property
    def passed(self) -> bool:
        return bool(self.findings) and all(f.ok for f in self.findings)


class ScenarioError(CellError):
    """A scenario could not drive the cell the way it meant to (the cell refused a step)."""


class ScenarioSkipped(CellError):
    """A scenario needs something this install lacks (the message says what)."""


CATALOG: list[Scenario] = []


def scenario(name: str, layer: str, fault: str, outcome: str, **kw: Any
             ) -> Callable[[Body], Body]:
    """Register a scenario body in the catalogue (``cellctl faults list`` shows them)."""
    def deco(fn: Body) -> Body:
        if any(s.name == name for s in CATALOG):
            raise ValueError(f"scenario {name!r} registered twice")
        CATALOG.append(Scenario(name, layer, fault, outcome, fn, **kw))
        return fn
    return deco


__all__ = ["CATALOG", "COMPLETED", "HALT_WITHIN", "Case", "Halt", "Scenario", "ScenarioError",
           "ScenarioSkipped", "scenario"]
