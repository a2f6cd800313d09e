"""The sim's clock: accelerated sim time that may not run ahead of the hand bridge.

``cellctl run`` and ``cellctl sim`` run the world, the three driver nodes (the hand bridge's
40 Hz loop among them) and the supervisor on one event loop at ``rate`` times wall time. On a
busy host that loop is late now and then (measured in the embedded run: samples handled up to
180 ms of sim time late at rate 5, a 36 ms wall hiccup): with a plain scaled clock the sim's
fingers go on closing during the hiccup, a real hand's would not (the bridge runs on its own
Pi), and the ceiling the bridge guards is passed through no fault of the bridge. A host's
hiccups are multiplied by the rate, so no rate is safe on a loaded host.

So the sim hand keeps the clock on a leash: each time the bridge asks for its next sample it
``hold``s the clock at that sample's time + ``slack``. Sim time runs at ``rate`` up to the hold
and waits there until the bridge asks again; the time it waited is ``slipped`` (the world is
paused, not skipped). A bridge that stops asking while the rest of the process runs on
(cancelled, crashed, frozen on purpose) lets the clock go after ``release`` s of that, so
watchdogs that run on sim time still fire; a whole process frozen by its host (measured: 2 s
once on the shared machine) does not count, since nothing, the bridge included, ran meanwhile.

The sim camera's render is the sim's own cost, not the camera's (a real Kinect delivers a frame
in ~33 ms whatever the cell PC does): while a frame renders the clock is ``paused`` at the
capture's time, so a loaded host cannot turn a 20 ms render into a missed 5 s camera deadline at
accelerated sim time (seen under load at rate 5–10: capture faults). The camera's own latency
is the backend's ``latency``, slept on sim time before the render.

Where the supervisor shares the process (``cellctl run``, in-process test rigs) the clock is a
:class:`ViewLeash`: held to the supervisor's view of the tactile stream as well, since zenoh's
delivery threads can fall behind the event loop on a loaded host.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Iterator

from cellctl.core.aio import wait_event


class LeashedClock:
    """Sim time at ``rate`` × wall time, held back to the hand bridge's pace (see above)."""

    def __init__(self, rate: float = 1.0, start: float = 0.0, release: float = 2.0) -> None:
        if not rate > 0:
            raise ValueError(f"rate must be > 0, got {rate}")
        if not release > 0:
            raise ValueError(f"release must be > 0 s, got {release}")
        self.rate = rate
        self.release = release  # s of running without a new hold after which the leash lets go
        self._t0_wall = time.monotonic()
        self._t0_sim = start
        self._slip = 0.0  # sim s the world has waited for the bridge so far
        self._limit = math.inf  # sim time the clock may not pass (the hold)
        # wall s the process has run on since the last hold (each gap between two looks at the
        # clock counts at most GAP: a frozen process is not a silent bridge)
        self._silent = 0.0
        self._last_look = self._t0_wall
        self._last = start
        self._moved = asyncio.Event()  # set (and replaced) by every hold: held sleepers wake
        self._pauses = 0  # renders in flight (paused): time stands at _pause_at meanwhile
        self._pause_at = math.inf

    GAP = 0.05  # s: the most one gap between two looks at the clock counts as silence

    def now(self) -> float:
        wall = time.monotonic()
        self._silent += min(wall - self._last_look, self.GAP)
        self._last_look = wall
        t = self._t0_sim + (wall - self._t0_wall) * self.rate - self._slip
        # a bridge silent for `release` s of running is gone: the limit starts moving again
        limit = self._limit + max(0.0, self._silent - self.release) * self.rate
        if self._pauses:
            limit = min(limit, self._pause_at)
        if t > limit:
            self._slip += t - limit
            t = limit
        if t < self._last:  # never backwards (a new hold below the time already shown)
            t = self._last
        self._last = t
        return t

    def hold(self, limit: float) -> None:
        """Sim time may run up to ``limit`` and waits there (until the next hold)."""
        self.now()  # account the slip up to here against the old limit
        self._limit = float(limit)
        self._silent = 0.0
        self._wake()

    def _wake(self) -> None:
        moved, self._moved = self._moved, asyncio.Event()
        moved.set()

    @contextlib.contextmanager
    def paused(self) -> Iterator[float]:
        """Sim time stands while the block runs (the sim camera's render; see above)."""
        t = self.now()
        if not self._pauses:
            self._pause_at = t
        self._pauses += 1
        try:
            yield t
        finally:
            self.now()  # the pause counts as slip, like a hold
            self._silent = 0.0  # the bridge could not ask for a sample while time stood
            self._pauses -= 1
            if not self._pauses:
                self._pause_at = math.inf
                self._wake()

    def let_go(self) -> None:
        """No reader any more (the bridge stopped): sim time runs free."""
        self.now()
        self._limit = math.inf
        self._wake()

    @property
    def slipped(self) -> float:
        """Sim seconds the world has waited for the bridge (the rate it fell short by)."""
        self.now()
        return self._slip

    async def sleep(self, seconds: float) -> None:
        await self.sleep_until(self.now() + max(0.0, seconds))

    async def sleep_until(self, target: float) -> None:
        """Wait until sim time ``target``. The hand's reader waits for its tick this way: a
        relative sleep computed from an earlier look at the clock could aim past its own hold
        when the host preempts it in between, and wait for a hold only it would make."""
        while (left := target - self.now()) > 1e-9:
            if self.now() >= self._limit:
                # held: time stands until the next hold (or the release); wait for it rather
                # than poll, which would only load the loop the bridge is waiting for
                # (look again now and then: a bridge gone for good lets go). Not asyncio's
                # wait_for: it loses a cancel that lands as the hold moves (cellctl.core.aio)
                await wait_event(self._moved, 0.02)
            else:
                await asyncio.sleep(left / self.rate)


#: sim s the world may run past the newest tactile sample the supervisor has taken: well under
#: its 0.5 s watchdog (settings.supervisor.tactile_stale), 8 samples at 40 Hz
VIEW_MARGIN = 0.2


class ViewLeash(LeashedClock):
    """The sim clock held to the hand bridge's pace and to the supervisor's view of the tactile
    stream as well. On a loaded host zenoh's delivery threads can fall behind the event loop:
    measured beside 3 busy threads, the supervisor took samples 0.3-1.6 s (wall) after the
    bridge published them while the bridge, and the world with it, ran on. A wall delay counts
    ``rate`` times on the sim clock, so at rate 5 a 100 ms one passed the supervisor's 0.5 s
    watchdog mid-close (test_embedded failed under load: "no tactile sample for 0.64 s"),
    where a real cell's would not. So the world may not run more than ``margin`` past the
    newest sample the supervisor has taken (:meth:`seen`); the bridge's own hold still applies,
    and a supervisor that stops taking samples is let go after ``release`` like a silent
    bridge."""

    def __init__(self, rate: float = 1.0, margin: float = VIEW_MARGIN, **kw: float) -> None:
        super().__init__(rate, **kw)
        if not margin > 0:
            raise ValueError(f"margin must be > 0 s, got {margin}")
        self.margin = margin
        self._asked = math.inf  # the bridge's latest hold
        self._seen: float | None = None  # newest stamp the supervisor took

    def _bound(self) -> float:
        if self._seen is None or self._asked == math.inf:
            return self._asked
        return min(self._asked, self._seen + self.margin)

    def hold(self, limit: float) -> None:
        self._asked = float(limit)
        super().hold(self._bound())

    def seen(self, stamp: float) -> None:
        """The supervisor took the sample stamped ``stamp`` (sim s)."""
        if self._asked != math.inf and (self._seen is None or stamp > self._seen):
            self._seen = float(stamp)
            super().hold(self._bound())

    def let_go(self) -> None:
        self._asked = math.inf
        super().let_go()


__all__ = ["VIEW_MARGIN", "LeashedClock", "ViewLeash"]
