"""systemd notify: READY once, watchdog pings fed by the event loop (they stop when it stalls)."""

from __future__ import annotations

import asyncio
import os
import time

import pytest

from cellctl.core import aio
from cellctl.health import Health, watchdog_interval


class Notes:
    def __init__(self) -> None:
        self.sent: list[str] = []

    def notify(self, state: str) -> None:
        self.sent.append(state)


@pytest.mark.parametrize(("env", "expected"), [
    ({}, None),
    ({"WATCHDOG_USEC": "10000000"}, 5.0),  # half of WatchdogSec=10
    ({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}, None),  # meant for another process
    ({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())}, 5.0),
    ({"WATCHDOG_USEC": "junk"}, None),
])
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    assert watchdog_interval(env) == expected


def test_ready_once_with_status() -> None:
    n = Notes()
    h = Health(n, env={})
    h.ready("devices present")
    h.ready()
    assert n.sent == ["READY=1\nSTATUS=devices present"]
    h.ready("later")
    assert n.sent[-1] == "STATUS=later"


async def test_no_watchdog_no_pings() -> None:
    n = Notes()
    await aio.wait_for(Health(n, env={}).watchdog_loop(), 1)  # returns at once
    assert n.sent == []


async def test_pings_come_from_the_loop_and_stop_when_it_stalls() -> None:
    n = Notes()
    h = Health(n, interval=0.01)
    task = asyncio.create_task(h.watchdog_loop())
    await asyncio.sleep(0.1)
    pings = n.sent.count("WATCHDOG=1")
    assert pings >= 3
    time.sleep(0.3)  # a blocking call stalls the loop: no ping can go out meanwhile
    assert n.sent.count("WATCHDOG=1") == pings
    await asyncio.sleep(0.05)
    task.cancel()
    assert h.max_gap >= 0.3  # systemd would have seen the gap


async def test_pings_stop_when_a_supervisor_task_died() -> None:
    n = Notes()
    ok = [True]
    h = Health(n, interval=0.01)
    task = asyncio.create_task(h.watchdog_loop(lambda: ok[0]))
    await asyncio.sleep(0.05)
    ok[0] = False
    await aio.wait_for(task, 1)  # the loop ends: systemd restarts after WatchdogSec
    pings = n.sent.count("WATCHDOG=1")
    await asyncio.sleep(0.05)
    assert pings >= 2 and n.sent.count("WATCHDOG=1") == pings
    assert "task died" in n.sent[-1]
