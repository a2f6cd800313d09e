"""The teleop node: an input device (cellctl.teleop.devices) → :class:`Mapper` → TeleopInput on
``cell/<id>/teleop/input``, as zenoh identity ``teleop@<cell_id>`` (its ACL grants: put
``teleop/input``, its presence token ``teleop/alive``, read ``arm/state``, ``hand/tactile`` and
``teleop/status``).

The device is read on a thread of its own (its libraries block); readings are handed to the
event loop (``call_soon_threadsafe``) and mapped there, at most ``rate_hz`` inputs a second.
When the device goes away mid-demonstration the node publishes a ``discard`` input naming why
(the teaching session stops the arm and discards the demonstration), then tries to reopen the
device every ``reopen_period`` (``reconnect``) or ends. Stopping the node discards too.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cellctl.core import aio
from cellctl.core import log as cell_log
from cellctl.core.bus import PRIO_CONTROL, BusConfig, Inbox, publisher
from cellctl.core.errors import CellError, ConfigError
from cellctl.core.keys import Keys
from cellctl.teleop.devices import DeviceGone, InputDevice, ReplayEnded
from cellctl.teleop.mapper import Mapper, Reading
from cellctl.teleop.settings import TeleopSettings
from drivers.messages import ArmState

STOPPED = "the teleop node stopped"


@dataclass
class TeleopReport:
    device: str
    published: int = 0
    readings: int = 0
    discards: list[str] = field(default_factory=list)
    reopened: int = 0


def teleop_bus(cfg: Any, settings: TeleopSettings, connect: list[str] | None = None
               ) -> BusConfig:
    """The node's bus: mode, scouting and endpoints from ``[bus]``, then ``[teleop.node]``, then
    ``--connect``; identity and secrets from ``[teleop.node]`` only (the cell's ``[bus]`` is the
    supervisor's session: its password is not the teleop station's)."""
    from drivers.node import NODE_BUS_KEYS

    node = settings.node
    unknown = sorted(set(node) - set(NODE_BUS_KEYS))
    if unknown:
        raise ConfigError(f"unknown field teleop.node.{unknown[0]}; known: "
                          f"{list(NODE_BUS_KEYS)}", field=f"teleop.node.{unknown[0]}")
    bus = cfg.bus
    fields: dict[str, Any] = {
        "mode": node.get("mode", bus.mode), "multicast_scouting": bus.multicast_scouting,
        "gossip": bus.gossip,
        "listen": list(node.get("listen", bus.listen)),
        "connect": list(connect) if connect else list(node.get("connect", bus.connect)),
        **{k: node[k] for k in NODE_BUS_KEYS if k in node and k not in
           ("listen", "connect", "mode")}}
    try:
        return BusConfig(**fields)
    except ConfigError as err:
        f = str(err.context.get("field", ""))
        if f.startswith("bus."):
            err.context["field"] = "teleop.node." + f[4:]
        raise
    except TypeError as err:
        raise ConfigError(f"[teleop.node]: {err}", field="teleop.node") from err


class TeleopNode:
    """Runs one device against one cell (``run`` until ``stop`` is set or, with
    ``reconnect`` off, the device is gone)."""

    def __init__(self, session: Any, keys: Keys, device: InputDevice,
                 settings: TeleopSettings, bindings: dict[str, frozenset[str]], *,
                 clock: Callable[[], float] = time.monotonic,
                 stamp: Callable[[], float] = time.time) -> None:
        self.session = session
        self.keys = keys
        self.device = device
        self.settings = settings
        self.mapper = Mapper(settings, bindings)
        self.clock = clock
        self.stamp = stamp
        self.report = TeleopReport(device=getattr(device, "name", "?"))
        self.log = cell_log.get("cellctl.teleop", cell=keys.cell_id)
        self.connected = asyncio.Event()
        self._queue: asyncio.Queue[tuple[str, Any]] = asyncio.Queue()
        self._halt = threading.Event()
        self._pub: Any = None

    # ------------------------------------------------------------ device thread
    def _reader(self, loop: asyncio.AbstractEventLoop) -> None:
        def hand(kind: str, value: Any) -> None:
            with contextlib.suppress(RuntimeError):  # the loop closed during shutdown
                loop.call_soon_threadsafe(self._queue.put_nowait, (kind, value))

        first = True
        while not self._halt.is_set():
            try:
                self.device.open()
            except DeviceGone as err:
                if first:
                    hand("gone", err.message)
                    if not self.settings.reconnect:
                        hand("end", err.message)
                        return
                first = False
                self._halt.wait(self.settings.reopen_period)
                continue
            hand("open", self.device.name)
            first = False
            try:
                while not self._halt.is_set():
                    readings = self.device.poll(0.05)
                    if readings:
                        hand("readings", readings)
            except ReplayEnded as err:
                hand("ended", err.message)
                return  # (the finally closes it)
            except DeviceGone as err:
                hand("gone", err.message)
            finally:
                self.device.close()
            if not self.settings.reconnect:
                hand("end", "device gone")
                return
            self._halt.wait(self.settings.reopen_period)

    # ------------------------------------------------------------ loop
    def _publish(self, force: bool = False) -> None:
        inp = self.mapper.tick(self.clock(), self.stamp(), force=force)
        if inp is None or self._pub is None:
            return
        self._pub.put(inp.encode())
        self.report.published += 1
        if inp.discard:
            self.report.discards.append(inp.reason)
            self.log.warning("teleop_discard", reason=inp.reason, seq=inp.seq)

    def _handle(self, kind: str, value: Any) -> bool:
        """One item from the device thread; False = the node should end."""
        if kind == "readings":
            for r in value:
                assert isinstance(r, Reading)
                self.mapper.on_reading(r)
            self.report.readings += len(value)
        elif kind == "open":
            if self.connected.is_set():
                return True
            if self.report.discards:
                self.report.reopened += 1
            self.connected.set()
            self.log.info("teleop_device", device=value,
                          buttons=len(getattr(self.device, "button_names", ())))
        elif kind == "gone":
            self.connected.clear()
            self.log.warning("teleop_device_gone", reason=value)
            self.mapper.unplugged(f"teleop device unplugged: {value}")
        elif kind == "ended":  # a replay is played out: the node's work is done
            self.connected.clear()
            self.mapper.unplugged(f"the teleop replay ended: {value}")
            return False
        elif kind == "end":
            return False
        return True

    async def _pump(self, inbox: Inbox, on: Callable[[bytes], None]) -> None:
        async for sample in inbox:
            with contextlib.suppress(CellError):
                on(sample.payload.to_bytes())

    def _on_status(self, data: bytes) -> None:
        from cellctl.teach import TeachStatus

        self.mapper.on_phase(TeachStatus.decode(data).phase)

    async def run(self, stop: asyncio.Event | None = None) -> TeleopReport:
        stop = stop or asyncio.Event()
        loop = asyncio.get_running_loop()
        token = self.session.liveliness().declare_token(self.keys.alive("teleop"))
        self._pub = publisher(self.session, self.keys.teleop("input"), PRIO_CONTROL,
                              drop_when_congested=False)
        inboxes = [Inbox(self.session, self.keys.topic("arm", "state"), maxsize=64),
                   Inbox(self.session, self.keys.teleop("status"), maxsize=64)]
        pumps = [asyncio.create_task(self._pump(inboxes[0], lambda d: self.mapper.on_arm(
                     ArmState.decode(d)))),
                 asyncio.create_task(self._pump(inboxes[1], self._on_status))]
        thread = threading.Thread(target=self._reader, args=(loop,), name="teleop-device",
                                  daemon=True)
        thread.start()
        period = 1.0 / self.settings.rate_hz
        stopper = asyncio.ensure_future(stop.wait())
        try:
            running = True
            while running and not stop.is_set():
                getter = asyncio.ensure_future(self._queue.get())
                done, _ = await asyncio.wait({getter, stopper}, timeout=period,
                                             return_when=asyncio.FIRST_COMPLETED)
                if getter in done:
                    running = self._handle(*getter.result())
                    while running and not self._queue.empty():
                        running = self._handle(*self._queue.get_nowait())
                else:
                    getter.cancel()
                self._publish()
            # the last word: whatever was underway is thrown away (the arm stops), with the
            # reason already pending if the device went away first
            last = self.mapper.last_sent
            if not self.mapper.discard_pending and not (last is not None and last.discard):
                self.mapper.unplugged(STOPPED if stop.is_set() else "the teleop device is gone")
            for _ in range(3):  # any pulse before it, then the discard (no pose: nothing)
                if not self.mapper.discard_pending:
                    break
                self._publish(force=True)
        finally:
            stopper.cancel()
            self._halt.set()
            await asyncio.to_thread(thread.join, 2.0)
            await aio.cancel_and_wait(pumps)
            for inbox in inboxes:
                inbox.undeclare()
            with contextlib.suppress(Exception):
                self._pub.undeclare()
            with contextlib.suppress(Exception):
                token.undeclare()
        return self.report
