"""systemd integration: READY once the devices are present, WATCHDOG fed from the event loop.

The watchdog ping is an asyncio task, not a thread: if the loop stalls (a blocking call, a
deadlock), the pings stop and systemd restarts the service after ``WatchdogSec``. The interval is
half of what systemd asks for (``WATCHDOG_USEC``), as sd_watchdog_enabled(3) recommends. Outside
systemd (no ``NOTIFY_SOCKET``) every call is a no-op.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Callable
from typing import Any, Protocol

import sdnotify


class Notifier(Protocol):
    def notify(self, state: str) -> Any: ...


def watchdog_interval(env: dict[str, str] | None = None) -> float | None:
    """Seconds between pings, or None when systemd has no watchdog for us."""
    env = dict(os.environ) if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None  # the watchdog is meant for another process of this unit
    try:
        return max(0.05, int(usec) / 2e6)
    except ValueError:
        return None


class Health:
    def __init__(self, notifier: Notifier | None = None, interval: float | None = None,
                 env: dict[str, str] | None = None) -> None:
        self.notifier: Notifier = notifier or sdnotify.SystemdNotifier()
        self.interval = interval if interval is not None else watchdog_interval(env)
        self.is_ready = False
        self.pings = 0
        self.max_gap = 0.0  # longest wall-time gap between two pings, s (a loop-lag figure)

    def ready(self, status: str = "") -> None:
        if not self.is_ready:
            self.is_ready = True
            self.notifier.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))
        elif status:
            self.status(status)

    def status(self, text: str) -> None:
        self.notifier.notify(f"STATUS={text}")

    def stopping(self) -> None:
        self.notifier.notify("STOPPING=1")

    async def watchdog_loop(self, healthy: Callable[[], bool] | None = None) -> None:
        """Ping while the loop runs (and ``healthy()`` holds: a supervisor whose own tasks
        died is as stuck as a stalled loop); returns at once when there is no watchdog."""
        if self.interval is None:
            return
        last = time.monotonic()
        while True:
            if healthy is not None and not healthy():
                self.notifier.notify("STATUS=supervisor task died; waiting for the watchdog")
                return  # no more pings: systemd restarts the service after WatchdogSec
            self.notifier.notify("WATCHDOG=1")
            self.pings += 1
            await asyncio.sleep(self.interval)  # wall time on purpose: systemd counts wall time
            now = time.monotonic()
            self.max_gap = max(self.max_gap, now - last)
            last = now
