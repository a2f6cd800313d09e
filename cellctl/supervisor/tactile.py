"""The supervisor's tactile task: every hand sample recorded at full rate, and the second line
behind the bridge's edge stop.

The ReFlex bridge stops the close in the very tactile sample in which a finger's significant
pressure (paper §V-C) reaches its threshold, and before any sensor passes the ceiling. During a
close the supervisor watches the same stream a second time (:class:`SecondLineWatch`): a second
crossing sample still marked "closing" means the edge did not stop, and the supervisor stops
the hand itself and faults the cell. A stream that goes silent during a close is a frozen hand
or bridge (:meth:`TactileMonitor.staleness`): zenoh liveliness would only notice at lease expiry
(10 s), far too late for a close (docs/architecture.md, pitfalls).

While the hand holds a head — from the end of a successful close until the release opens the
hand — the same stream feeds the grip guard (:class:`HoldGuard`): a sensor at or over the
ceiling for ``debounce`` consecutive samples eases the fingers over it open by a small step,
step after step up to a bounded total, and a grip still over the ceiling after that faults the
cell. The bridge's ceiling governs only what a close does; a held head settling in the grip,
the arm pressing it down at the release or a finger creeping are seen here.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellctl.core.clock import Clock
from cellctl.core.errors import DeviceTimeout, WireError
from cellctl.skills.devices import HandLike
from drivers.reflex.tactile import significant_pressure


@dataclass
class SecondLineWatch:
    """Second-line tactile watch during one close (paper §V-C thresholds, config ceiling)."""

    thresholds: Any  # (3,) counts
    ceiling: float
    grace: float
    over: int = 0  # consecutive violating samples
    tripped: str = ""

    def check(self, sample: Any, spt: Any) -> str:
        """Reason to stop, once two consecutive samples say the edge is not stopping."""
        if self.tripped or not bool(sample.closing):
            self.over = 0
            return ""
        reason = ""
        peak = float(np.max(sample.pressure))
        if peak >= self.ceiling:
            reason = f"a sensor read {peak:.0f} >= ceiling {self.ceiling:.0f} while closing"
        else:
            excess = np.asarray(spt, float) - (np.asarray(self.thresholds, float) + self.grace)
            if np.any(excess > 0):
                k = int(np.argmax(excess))
                reason = (f"finger {k + 1} significant pressure {float(spt[k]):.1f} passed its "
                          f"threshold {float(self.thresholds[k]):.1f} + {self.grace:.0f} grace "
                          "while still closing")
        if not reason:
            self.over = 0
            return ""
        # The edge stops in the very sample that crosses; a second crossing sample still
        # marked "closing" means it did not.
        self.over += 1
        if self.over >= 2:
            self.tripped = reason
        return self.tripped


@dataclass
class HoldEvent:
    """What the grip guard decided on a sample (``kind``), about the highest sensor in it."""

    kind: str  # "over" | "relieve" | "under" | "fault"
    finger: int  # 0-based
    sensor: int  # 0-based, of the finger's 9
    value: float  # raw counts
    ease: list[float] | None = None  # rad per finger, for "relieve"
    reason: str = ""  # for "fault"


@dataclass
class HoldGuard:
    """The grip guard while holding, sample by sample (no I/O: the monitor hands its events to
    the supervisor, which sends the relief and faults)."""

    ceiling: float  # raw counts, the cell's pressure ceiling
    step: float  # rad a relief opens each finger over the ceiling by
    limit: float  # rad a finger may be opened by in all
    debounce: int = 2  # consecutive samples at or over the ceiling before acting
    settle: int = 6  # samples a landed relief is given before the next one
    over: int = 0  # consecutive samples at or over the ceiling
    under: int = 0  # consecutive samples under it since "over" was reported
    relieved: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # rad per finger
    pending: bool = False  # a relief sent, not yet acknowledged
    quiet: int = 0  # samples still to wait after a relief landed
    above: bool = False  # "over" reported, "under" not yet
    steps: int = 0  # reliefs sent
    peak: float = 0.0  # highest reading while armed
    tripped: str = ""

    def check(self, sample: Any) -> list[HoldEvent]:
        if self.tripped:
            return []
        p = np.asarray(sample.pressure, float)
        k, j = divmod(int(np.argmax(p)), p.shape[1])
        value = float(p[k, j])
        self.peak = max(self.peak, value)
        if self.quiet and not self.pending:
            self.quiet -= 1
        if value < self.ceiling:
            self.over = 0
            if self.above:
                # back under for as many samples as it took to go over: a sensor hovering at
                # the ceiling (±1 count of noise) is reported once, not once per sample
                self.under += 1
                if self.under >= self.debounce:
                    self.above, self.under = False, 0
                    return [HoldEvent("under", k, j, value)]
            return []
        self.under = 0
        self.over += 1
        if self.over < self.debounce:
            return []  # one sample over may be noise
        events: list[HoldEvent] = []
        if not self.above:
            self.above = True
            events.append(HoldEvent("over", k, j, value))
        if self.pending or self.quiet:
            return events  # the last relief has not had its effect yet
        hot = [f for f in range(p.shape[0]) if float(p[f].max()) >= self.ceiling]
        spent = [f for f in hot if self.relieved[f] >= self.limit - 1e-9]
        if spent:
            f = max(spent, key=lambda i: float(p[i].max()))
            s = int(np.argmax(p[f]))
            self.tripped = (f"finger {f + 1} sensor {s + 1} read {float(p[f, s]):.0f} >= ceiling "
                            f"{self.ceiling:.0f} while holding, after opening it by "
                            f"{self.relieved[f]:.2f} rad")
            events.append(HoldEvent("fault", f, s, float(p[f, s]), reason=self.tripped))
            return events
        ease = [0.0] * len(self.relieved)
        for f in hot:
            ease[f] = min(self.step, self.limit - self.relieved[f])
            self.relieved[f] += ease[f]
        self.pending = True
        self.steps += 1
        events.append(HoldEvent("relieve", k, j, value, ease=ease))
        return events

    def landed(self) -> None:
        """The relief was acknowledged: give it ``settle`` samples to take effect."""
        self.pending = False
        self.quiet = self.settle


class TactileMonitor:
    """Reads the hand's tactile stream for the supervisor's whole session.

    ``on_trip`` is awaited with the reason when the second line trips (it stops the hand and
    faults the cell); ``record`` gets every decoded sample with its significant pressures;
    ``on_hold`` gets the grip guard's events while it is armed (it must not block: it only
    schedules what they call for).
    """

    def __init__(self, hand: HandLike, clock: Clock, stale_after: float,
                 on_trip: Callable[[str], Awaitable[None]],
                 record: Callable[[Any, Any], None] | None = None,
                 on_hold: Callable[[HoldEvent], None] | None = None) -> None:
        self.hand = hand
        self.clock = clock
        self.stale_after = stale_after  # s of the cell's clock without a sample during a close
        self.on_trip = on_trip
        self.record = record
        self.watch: SecondLineWatch | None = None
        self.on_hold = on_hold
        self.hold: HoldGuard | None = None  # armed while the hand holds a head
        self.last: Any = None  # the latest decoded sample
        self.last_at = float("-inf")  # when it arrived, on the cell's clock
        self.bad = 0  # samples that did not decode
        self._arrived = asyncio.Event()  # set (and replaced) by every decoded sample

    async def run(self) -> None:
        inbox = self.hand.tactile()
        try:
            while True:
                raw = await inbox.get()
                try:
                    sample = self.hand.decode(raw)
                except WireError:
                    self.bad += 1
                    continue
                spt = significant_pressure(sample.pressure)
                self.last = sample
                self.last_at = self.clock.now()
                arrived, self._arrived = self._arrived, asyncio.Event()
                arrived.set()
                if self.record is not None:
                    self.record(sample, spt)
                w = self.watch
                if w is not None and not w.tripped and w.check(sample, spt):
                    await self.on_trip(w.tripped)
                g = self.hold
                if g is not None and self.on_hold is not None:
                    for event in g.check(sample):
                        self.on_hold(event)
        finally:
            inbox.undeclare()

    @contextlib.contextmanager
    def watching(self, thresholds: Any, ceiling: float, grace: float) -> Iterator[None]:
        """The second line is armed for the duration of one close."""
        self.watch = SecondLineWatch(thresholds, ceiling, grace)
        try:
            yield
        finally:
            self.watch = None

    def flex(self) -> float | None:
        """rad: the most-closed finger's flex in the latest sample (None before any)."""
        return None if self.last is None else float(np.max(self.last.flex))

    async def opened(self, below: float) -> None:
        """Wait for a sample whose fingers are all open to ``below`` rad or less."""
        while (f := self.flex()) is None or f > below:
            await self._arrived.wait()

    async def staleness(self, since: float) -> None:
        """Raise when no sample arrives for ``stale_after`` s (counted from ``since`` at the
        earliest): a frozen hand or bridge."""
        limit = self.stale_after
        while True:
            await self.clock.sleep(limit / 4)
            last = max(since, self.last_at)
            if self.clock.now() - last > limit:
                raise DeviceTimeout(f"no tactile sample for {self.clock.now() - last:.2f} s "
                                    "during a close; the hand or its bridge is frozen",
                                    device="hand")


__all__ = ["HoldEvent", "HoldGuard", "SecondLineWatch", "TactileMonitor"]
