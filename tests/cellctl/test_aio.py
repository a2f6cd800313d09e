"""cellctl.core.aio: waits that never lose a cancellation.

The race: the awaited thing completes in the same loop step as a cancel of the waiting task.
Python 3.11's asyncio.wait_for then returns the result and the cancel is gone (the first test
shows the race is real on this interpreter); ours must raise CancelledError every time.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Awaitable, Callable
from typing import Any

import pytest

from cellctl.core import aio

Waiter = Callable[[asyncio.Event], Awaitable[Any]]


async def _cancel_as_it_completes(wait: Waiter) -> asyncio.Task[Any]:
    """A task waiting on an event; the event set and the task cancelled in one step."""
    ev = asyncio.Event()

    async def body() -> str:
        await wait(ev)
        return "ran on"

    task = asyncio.create_task(body())
    await asyncio.sleep(0.01)
    ev.set()
    task.cancel()
    await asyncio.wait({task}, timeout=2.0)
    return task


def _std_wait_for(ev: asyncio.Event) -> Awaitable[Any]:
    return asyncio.wait_for(ev.wait(), 5.0)  # noqa: TID251 - the bug this module avoids


@pytest.mark.skipif(sys.version_info >= (3, 12), reason="3.12 rebuilt wait_for on timeout()")
async def test_the_race_is_real_stdlib_wait_for_swallows_the_cancel() -> None:
    task = await _cancel_as_it_completes(_std_wait_for)
    assert task.done() and not task.cancelled() and task.result() == "ran on"


@pytest.mark.parametrize("wait", [
    lambda ev: aio.wait_for(ev.wait(), 5.0),
    lambda ev: aio.wait_for(ev.wait(), None),
    lambda ev: aio.wait_event(ev, 5.0),
], ids=["wait_for", "wait_for-no-timeout", "wait_event"])
async def test_a_cancel_as_the_wait_completes_is_never_lost(wait: Waiter) -> None:
    task = await _cancel_as_it_completes(wait)
    assert task.cancelled()


async def test_wait_for_times_out_and_cancels_what_it_waited_for() -> None:
    inner = asyncio.create_task(asyncio.sleep(10))
    with pytest.raises(TimeoutError):
        await aio.wait_for(inner, 0.02)
    assert inner.cancelled()
    assert await aio.wait_for(asyncio.sleep(0, "x"), 1.0) == "x"


async def test_wait_event_says_whether_the_event_came() -> None:
    ev = asyncio.Event()
    assert await aio.wait_event(ev, 0.01) is False
    asyncio.get_running_loop().call_later(0.01, ev.set)
    assert await aio.wait_event(ev, 2.0) is True


async def test_cancel_and_wait_reaps_tasks_and_reports_a_stubborn_one() -> None:
    free = asyncio.Event()

    async def stubborn() -> None:
        while not free.is_set():
            try:
                await asyncio.sleep(10)
            except asyncio.CancelledError:
                continue  # a bug: swallows every cancel

    async def failing() -> None:
        raise RuntimeError("boom")

    ok = asyncio.create_task(asyncio.sleep(10))
    bad = asyncio.create_task(failing())
    mule = asyncio.create_task(stubborn())
    await asyncio.sleep(0)
    left = await aio.cancel_and_wait([ok, bad, mule], timeout=0.1)
    assert left == {mule}
    assert ok.cancelled() and isinstance(bad.exception(), RuntimeError)
    assert await aio.cancel_and_wait([]) == set()
    free.set()
    mule.cancel()
    await asyncio.wait({mule}, timeout=2.0)


async def test_cancel_and_wait_does_not_swallow_the_callers_cancel() -> None:
    async def reaper() -> str:
        inner = asyncio.create_task(_ignores_one_cancel())
        await asyncio.sleep(0)  # inner is asleep in its try
        await aio.cancel_and_wait([inner])
        return "reaped"

    task = asyncio.create_task(reaper())
    await asyncio.sleep(0.01)
    task.cancel()
    await asyncio.wait({task}, timeout=2.0)
    assert task.cancelled()


async def _ignores_one_cancel() -> None:
    try:
        await asyncio.sleep(10)
    except asyncio.CancelledError:
        await asyncio.sleep(0.5)  # slow to wind down: the caller is cancelled meanwhile
