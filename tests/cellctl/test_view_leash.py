"""The embedded cell's clock (drivers.sim.clock.ViewLeash): the world may run no further than a
margin past the newest tactile sample the supervisor took, the bridge's own hold still applies,
and a supervisor that stops taking samples is let go like a silent bridge (no deadlock)."""

from __future__ import annotations

import asyncio
import time

from drivers.sim.clock import ViewLeash

RATE = 50.0  # sim s per wall s: the holds below are reached within a few wall ms


async def _run_for(clock: object, wall: float) -> float:
    end = time.monotonic() + wall
    while time.monotonic() < end:
        t = clock.now()  # type: ignore[attr-defined]
        await asyncio.sleep(0.005)
    return float(t)


async def test_the_world_waits_for_what_the_supervisor_took() -> None:
    clock = ViewLeash(RATE, margin=0.2)
    clock.hold(5.0)  # the bridge asks for a sample due at ~5 s
    clock.seen(1.0)  # the supervisor has taken the one stamped 1.0 s
    assert await _run_for(clock, 0.3) == 1.2  # 15 s of sim at RATE: held at 1.0 + margin
    clock.seen(2.0)
    assert await _run_for(clock, 0.1) == 2.2
    clock.seen(1.5)  # an older stamp (reordered) never pulls the leash back
    assert await _run_for(clock, 0.05) == 2.2
    clock.seen(10.0)  # the bridge's own hold still applies
    assert await _run_for(clock, 0.1) == 5.0


async def test_no_view_before_the_first_sample_and_after_the_bridge_let_go() -> None:
    clock = ViewLeash(RATE, margin=0.2)
    clock.hold(3.0)
    assert await _run_for(clock, 0.2) == 3.0  # nothing taken yet: only the bridge's hold
    clock.seen(1.0)
    clock.let_go()  # the bridge stopped: the clock runs free, whatever was taken
    clock.seen(2.0)
    assert await _run_for(clock, 0.2) > 5.0


async def test_a_supervisor_that_stops_taking_samples_is_let_go() -> None:
    clock = ViewLeash(RATE, margin=0.2)
    clock.hold(100.0)
    clock.seen(1.0)
    assert await _run_for(clock, 0.5) == 1.2
    # the release (2 s of running without a new hold or a newer sample) lets it go
    assert await _run_for(clock, clock.release + 0.6) > 5.0
