"""The device ports: what the supervisor and teaching need of the arm, hand and camera, the zenoh
clients that provide it (built from the config), and the devices' presence on the bus.

The ports are Protocols, so a test hands in fakes with the same methods; production passes the
clients of ``drivers.clients``. :class:`DevicePresence` is the one way to know which devices
are on the bus: the supervisor runs it for the whole session (a device lost mid-cycle faults
the cell), teaching waits on it before following the teacher.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from typing import Any, Protocol

import zenoh

from cellctl.core import aio
from cellctl.core.bus import Liveliness
from cellctl.core.config import Config
from cellctl.core.errors import DeviceTimeout
from cellctl.core.keys import DEVICES, Keys
from drivers.clients import ArmClient, CameraClient, HandClient
from drivers.messages import ArmState, CloseCommand, CloseResult, DepthFrame, MoveCommand


class ArmLike(Protocol):
    async def move(self, cmd: MoveCommand, timeout: float | None = None) -> ArmState: ...
    async def stop(self) -> None: ...
    async def reset(self) -> None: ...
    def states(self, maxsize: int = 64) -> Any: ...
    def decode(self, sample: Any) -> ArmState: ...


class HandLike(Protocol):
    async def close_until(self, cmd: CloseCommand, timeout: float | None = None
                          ) -> CloseResult: ...
    async def open(self) -> None: ...
    async def preshape(self, angle: float, flex: float | None = None) -> None: ...
    async def stop(self) -> None: ...
    # open each finger by by[k] rad from where it is (the grip guard while holding)
    async def ease(self, by: Sequence[float]) -> None: ...
    def tactile(self, maxsize: int = 512) -> Any: ...
    def decode(self, sample: Any) -> Any: ...


class CameraLike(Protocol):
    async def capture(self, color: bool = True, timeout: float | None = None) -> DepthFrame: ...
    async def reference(self, timeout: float | None = None) -> DepthFrame: ...


class PresenceSource(Protocol):
    """Liveliness changes as (key, alive) pairs (``cellctl.core.bus.Liveliness``)."""

    queue: asyncio.Queue[tuple[str, bool]]


def device_clients(session: zenoh.Session, keys: Keys, config: Config
                   ) -> tuple[ArmClient, HandClient, CameraClient]:
    """The three devices' zenoh clients, each with its ``[<device>] deadline``."""
    return (ArmClient(session, keys, config.arm.deadline),
            HandClient(session, keys, config.hand.deadline),
            CameraClient(session, keys, config.camera.deadline))


#: what to do about a missing device, said by default when a wait times out
START_DRIVERS = "start their drivers and check the bus"

Listener = Callable[[str, bool], Awaitable[None]]


class DevicePresence:
    """Which of ``devices`` hold their liveliness token ``cell/<id>/<device>/alive``.

    :meth:`run` consumes a source's changes (another cell's keys and repeats are dropped),
    updates :attr:`alive` and awaits each listener with (device, alive), in order; whoever runs
    it, :meth:`wait_all` wakes on the change.
    """

    def __init__(self, keys: Keys, devices: tuple[str, ...] = DEVICES,
                 listeners: list[Listener] | None = None) -> None:
        self.keys = keys
        self.alive: dict[str, bool] = dict.fromkeys(devices, False)
        self.listeners: list[Listener] = list(listeners or [])
        self._changed = asyncio.Event()

    @property
    def all_present(self) -> bool:
        return all(self.alive.values())

    def missing(self) -> list[str]:
        return [d for d, up in self.alive.items() if not up]

    async def changes(self, source: PresenceSource) -> AsyncIterator[tuple[str, bool]]:
        while True:
            key, alive = await source.queue.get()
            device = self.keys.device_of(key)
            if device is None or device not in self.alive or self.alive[device] == alive:
                continue
            self.alive[device] = alive
            self._changed.set()
            self._changed = asyncio.Event()
            yield device, alive

    async def run(self, source: PresenceSource) -> None:
        async for device, alive in self.changes(source):
            for listener in list(self.listeners):
                await listener(device, alive)

    async def wait_all(self, timeout: float | None = None, hint: str = START_DRIVERS) -> None:
        """Wait (wall time) until every device is present; a DeviceTimeout names the missing
        ones and says what to do (``hint``)."""
        async def _wait() -> None:
            while not self.all_present:
                await self._changed.wait()
        try:
            await aio.wait_for(_wait(), timeout)
        except TimeoutError:
            missing = self.missing()
            raise DeviceTimeout(f"no {', '.join(missing)} of cell {self.keys.cell_id} on the "
                                f"bus after {timeout:.0f} s; {hint}",
                                device=",".join(missing)) from None


async def wait_for_devices(session: zenoh.Session, keys: Keys, timeout: float,
                           devices: tuple[str, ...] = DEVICES, hint: str = START_DRIVERS
                           ) -> None:
    """Wait until every one of ``devices`` is on the bus (a DeviceTimeout, which is a
    DeviceError, names the missing ones and ``hint``)."""
    watch = Liveliness(session, keys.alive_all)
    presence = DevicePresence(keys, devices)
    task = asyncio.create_task(presence.run(watch))
    try:
        await presence.wait_all(timeout, hint)
    finally:
        task.cancel()
        watch.undeclare()


__all__ = ["START_DRIVERS", "ArmLike", "CameraLike", "DevicePresence", "HandLike",
           "PresenceSource", "device_clients", "wait_for_devices"]
