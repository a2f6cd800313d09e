"""asyncio waits that never lose a cancellation.

Python 3.11's ``asyncio.wait_for`` returns the awaited result when that completes in the same
loop step as a cancellation of the waiting task, and the cancellation is gone (cpython
gh-86296; 3.12 rebuilt ``wait_for`` on ``asyncio.timeout``). Measured here: a sim node's state
loop sleeping on a held sim clock (drivers.sim.clock) was cancelled in the very step the hand's
shutdown let the clock go; it swallowed the cancel and slept on, and the node's shutdown waited
for it for ever (two CI runs hung 240–300 s). The same race in a device query would lose an
operator's abort. So nothing in cellctl calls ``asyncio.wait_for`` (ruff bans it, see
pyproject's ``banned-api``): :func:`wait_for` here has its signature, on ``asyncio.timeout``.

Likewise "cancel a task, then ``await`` it under ``suppress(CancelledError)``" swallows a
cancellation of the *caller* that lands during that await: :func:`cancel_and_wait` waits with
``asyncio.wait``, which raises only for the caller's own cancellation.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Iterable
from typing import Any, TypeVar

T = TypeVar("T")


async def wait_for(aw: Awaitable[T], timeout: float | None) -> T:
    """``await aw`` for at most ``timeout`` s (None: no limit); TimeoutError after it, and
    ``aw`` cancelled (as ``asyncio.wait_for``), but a cancellation of the caller always
    propagates."""
    async with asyncio.timeout(timeout):
        return await aw


async def wait_event(event: asyncio.Event, timeout: float) -> bool:
    """Wait for ``event`` at most ``timeout`` s; whether it is set."""
    if event.is_set():
        return True
    try:
        async with asyncio.timeout(timeout):
            await event.wait()
    except TimeoutError:
        return event.is_set()
    return True


async def cancel_and_wait(tasks: Iterable[asyncio.Future[Any]], timeout: float | None = None
                          ) -> set[asyncio.Future[Any]]:
    """Cancel ``tasks`` and wait until they have finished, at most ``timeout`` s; the ones
    still running then (a task that swallowed its cancellation) are returned. Their outcomes
    (errors included) are collected, never raised; the caller's own cancellation is."""
    tasks = list(tasks)
    pending = {t for t in tasks if not t.done()}
    finished = {t for t in tasks if t.done()}
    for t in pending:
        t.cancel()
    if pending:
        done, pending = await asyncio.wait(pending, timeout=timeout)
        finished |= done
    for t in finished:  # retrieve: no "exception was never retrieved" at exit
        if not t.cancelled():
            t.exception()
    return pending


__all__ = ["cancel_and_wait", "wait_event", "wait_for"]
