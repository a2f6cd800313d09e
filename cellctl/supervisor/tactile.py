"""The supervisor's tactile task: every hand sample recorded at full rate, and the second line
behind the bridge's edge stop.

The ReFlex bridge stops the close in the very tactile sample in which a finger's significant
pressure (paper §V-C) reaches its threshold, and before any sensor passes the ceiling. During a
close the supervisor watches the same stream a second time (:class:`SecondLineWatch`): a second
crossing sample still marked "closing" means the edge did not stop, and the supervisor stops
the hand itself and faults the cell. A stream that goes silent during a close is a frozen hand
or bridge (:meth:`TactileMonitor.staleness`): zenoh liveliness would only notice at lease expiry
(10 s), far too late for a close (docs/architecture.md, pitfalls).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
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


class TactileMonitor:
    """Reads the hand's tactile stream for the supervisor's whole session.

    ``on_trip`` is awaited with the reason when the second line trips (it stops the hand and
    faults the cell); ``record`` gets every decoded sample with its significant pressures.
    """

    def __init__(self, hand: HandLike, clock: Clock, stale_after: float,
                 on_trip: Callable[[str], Awaitable[None]],
                 record: Callable[[Any, Any], None] | None = None) -> None:
        self.hand = hand
        self.clock = clock
        self.stale_after = stale_after  # s of the cell's clock without a sample during a close
        self.on_trip = on_trip
        self.record = record
        self.watch: SecondLineWatch | None = None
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


__all__ = ["SecondLineWatch", "TactileMonitor"]
