"""Presence and staleness: a killed node vanishes from liveliness, a frozen one is caught by the
receiver's stream watchdog (the supervisor's, ``cellctl.supervisor.tactile``), and nodes shut
down cleanly on SIGTERM and on cancellation."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.bus import BusConfig, Liveliness, free_port, open_session
from cellctl.core.clock import FakeClock, WallClock
from cellctl.core.errors import DeviceTimeout, WireError
from cellctl.core.keys import Keys
from cellctl.supervisor.tactile import TactileMonitor
from drivers.clients import HandClient
from drivers.denso.node import ArmNode
from drivers.messages import TactileSample
from drivers.node import serve
from drivers.reflex.node import HandNode
from tests.drivers.node_fakes import FakeArm, PhysHand

ROOT = Path(__file__).resolve().parents[2]

CHILD = """
import asyncio, sys
from cellctl.core.bus import BusConfig
from cellctl.core.clock import WallClock
from cellctl.core.keys import Keys
from drivers.denso.node import ArmNode
from drivers.node import serve
from tests.drivers.node_fakes import FakeArm

class Arm(FakeArm):
    async def close(self):
        print("CLOSED", flush=True)

clock = WallClock()
arm = Arm(clock)
asyncio.run(serve(BusConfig(connect=[sys.argv[1]]),
                  lambda s: [ArmNode(s, Keys(sys.argv[2]), arm, clock)],
                  ready=lambda nodes: print("READY", flush=True)))
print("EXIT", flush=True)
"""


async def _next(watch: Liveliness, timeout: float) -> tuple[str, bool]:
    return await aio.wait_for(watch.queue.get(), timeout)


def _spawn(ep: str, cell: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-c", CHILD, ep, cell], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize(("sig", "clean"), [(signal.SIGKILL, False), (signal.SIGTERM, True)])
async def test_node_process_gone_is_seen_through_liveliness(sig: int, clean: bool) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(BusConfig(listen=[ep])) as s:
        watch = Liveliness(s, "cell/lv/*/alive")
        proc = _spawn(ep, "lv")
        try:
            assert await _next(watch, 20) == ("cell/lv/arm/alive", True)
            t0 = time.monotonic()
            proc.send_signal(sig)
            key, alive = await _next(watch, 3)
            seen_after = time.monotonic() - t0
            assert (key, alive) == ("cell/lv/arm/alive", False)
            assert seen_after < 2.0
            out, err = await asyncio.to_thread(proc.communicate, timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if clean:
        # SIGTERM: the node released its backend and the process exited normally
        assert proc.returncode == 0, err
        marks = [ln for ln in out.splitlines() if ln in ("READY", "CLOSED", "EXIT")]
        assert marks == ["READY", "CLOSED", "EXIT"]
        assert "node_down" in out
    else:
        assert proc.returncode == -signal.SIGKILL


async def test_cancelled_node_withdraws_its_token_and_closes_the_backend() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    clock = WallClock()
    arm = FakeArm(clock)
    with open_session(BusConfig(listen=[ep])) as s:
        watch = Liveliness(s, "cell/cx/*/alive")
        task = asyncio.create_task(serve(BusConfig(connect=[ep]),
                                         lambda z: [ArmNode(z, Keys("cx"), arm, clock)]))
        assert await _next(watch, 5) == ("cell/cx/arm/alive", True)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert await _next(watch, 3) == ("cell/cx/arm/alive", False)
    assert arm.started and arm.closed


async def test_frozen_node_keeps_liveliness_but_the_stream_watchdog_catches_it() -> None:
    """The pitfall (docs/architecture.md): a frozen node's token stays (lease 10 s); its stream
    goes stale, and the supervisor's tactile watchdog says so."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    clock = WallClock()
    frozen = asyncio.Event()

    class FreezingHand(PhysHand):
        async def read(self) -> TactileSample:
            if frozen.is_set():
                await asyncio.Event().wait()  # hangs like a wedged USB/serial link
            return await super().read()

    hand = FreezingHand(clock=clock)
    stop = asyncio.Event()
    task = asyncio.create_task(serve(BusConfig(listen=[ep]),
                                     lambda z: [HandNode(z, Keys("fz"), hand, clock)], stop))
    try:
        with open_session(BusConfig(connect=[ep])) as s:
            watch = Liveliness(s, "cell/fz/*/alive")
            assert await _next(watch, 5) == ("cell/fz/hand/alive", True)
            monitor = TactileMonitor(HandClient(s, Keys("fz")), clock, 0.3, on_trip=_no_trip)
            reader = asyncio.create_task(monitor.run())
            try:
                for _ in range(100):
                    await asyncio.sleep(0.02)
                    if monitor.last is not None and monitor.last.seq > 5:
                        break
                first = monitor.last
                assert first is not None
                # a live stream: the watchdog stays quiet for longer than its limit
                with pytest.raises(TimeoutError):
                    await aio.wait_for(monitor.staleness(clock.now()), 0.6)
                frozen.set()
                t0 = clock.now()
                with pytest.raises(DeviceTimeout, match="no tactile sample"):
                    await aio.wait_for(monitor.staleness(t0), 3.0)
                assert clock.now() - t0 < 1.0
            finally:
                reader.cancel()
            # liveliness still says alive: nothing arrived on the watch
            assert watch.queue.empty()
    finally:
        stop.set()
        await aio.wait_for(task, 5)


# ------------------------------------------------------------------ the watchdog, fake clock

async def _no_trip(reason: str) -> None:
    raise AssertionError(f"no second-line watch is armed here: {reason}")


class FeedHand:
    """A hand port whose tactile stream the test feeds."""

    def __init__(self) -> None:
        self.queue: asyncio.Queue[Any] = asyncio.Queue()

    def tactile(self, maxsize: int = 512) -> FeedHand:
        return self

    async def get(self) -> Any:
        return await self.queue.get()

    def undeclare(self) -> None:
        pass

    @staticmethod
    def decode(raw: Any) -> Any:
        return raw


def _sample(seq: int) -> TactileSample:
    return TactileSample(float(seq), seq, np.zeros((3, 9), np.float32),
                         np.zeros((3, 9), bool), np.zeros(3, np.float32))


@pytest.mark.parametrize(("gaps", "limit", "received", "stale_at"), [
    # checks every limit/4 from the start: stale at the first check more than limit after the
    # last sample (or the start)
    # (gaps are binary fractions, so the sums are exact)
    ([0.125] * 8, 0.25, 8, 1.3125),                # steady 8 Hz, then silence
    ([0.125, 0.125, 0.5, 0.125], 0.25, 2, 0.5625),  # a 0.5 s gap trips a 0.25 s watchdog
    ([0.125, 0.125, 0.25, 0.125], 0.25, 4, 0.9375),  # a 0.25 s gap is just within it
    ([0.4], 0.25, 0, 0.3125),                      # nothing within the limit of the start
])
async def test_tactile_watchdog_table(gaps: list[float], limit: float, received: int,
                                      stale_at: float) -> None:
    clock = FakeClock()
    hand = FeedHand()
    monitor = TactileMonitor(hand, clock, limit, on_trip=_no_trip)
    reader = asyncio.create_task(monitor.run())

    async def watched() -> tuple[float, DeviceTimeout]:
        try:
            await monitor.staleness(clock.now())
        except DeviceTimeout as err:
            return clock.now(), err
        raise AssertionError("the watchdog returned")

    watchdog = asyncio.create_task(watched())
    await asyncio.sleep(0)
    for seq, gap in enumerate(gaps):
        await clock.advance(gap)
        if watchdog.done():
            break
        hand.queue.put_nowait(_sample(seq))
        for _ in range(5):  # let the reader take it
            await asyncio.sleep(0)
    for _ in range(40):
        if watchdog.done():
            break
        await clock.advance(limit / 4)
    reader.cancel()
    assert watchdog.done()
    when, err = watchdog.result()
    assert "no tactile sample" in err.message and err.device == "hand"  # type: ignore[attr-defined]
    got = 0 if monitor.last is None else monitor.last.seq + 1
    assert got == received
    assert when == pytest.approx(stale_at)


async def test_undecodable_samples_are_counted_not_fatal() -> None:
    clock = FakeClock()
    hand = FeedHand()

    def decode(raw: Any) -> Any:
        if raw == "garbage":
            raise WireError("bad magic")
        return raw

    hand.decode = decode  # type: ignore[method-assign]
    seen: list[Any] = []
    monitor = TactileMonitor(hand, clock, 0.5, on_trip=_no_trip,
                             record=lambda sample, spt: seen.append(sample.seq))
    reader = asyncio.create_task(monitor.run())
    for item in (_sample(0), "garbage", _sample(1)):
        hand.queue.put_nowait(item)
    for _ in range(10):
        await asyncio.sleep(0)
    reader.cancel()
    assert seen == [0, 1] and monitor.bad == 1

