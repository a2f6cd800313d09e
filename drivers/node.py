"""The shared driver-node runner: each device is a zenoh node.

A node holds, on one zenoh session: its queryables (:class:`cellctl.core.bus.Service`), its
publishers, background tasks, its backend's ``start()/close()`` and — last, once it can serve —
the liveliness token ``cell/<id>/<device>/alive`` (held in ``with``, so it goes when the node
does). :func:`serve` runs nodes until SIGINT/SIGTERM, cancellation, or a node's task failing
(a failed node must disappear from liveliness, not linger half-alive).

Liveliness sees a killed node at once but a *frozen* one only when its lease expires (10 s by
default): whoever depends on a stream watches its age on the receiving side (the supervisor's
tactile watchdog, ``cellctl.supervisor.tactile``; docs/architecture.md, pitfalls).
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import signal
from collections.abc import Awaitable, Callable, Coroutine, Sequence
from typing import Any, ClassVar, TypeVar

import zenoh

from cellctl.core import log
from cellctl.core.aio import cancel_and_wait
from cellctl.core.bus import BusConfig, Service, open_session, publisher
from cellctl.core.clock import Clock
from cellctl.core.config import build
from cellctl.core.errors import CellError, ConfigError, DeviceError, WireError
from cellctl.core.keys import Keys
from cellctl.core.wire import Message

M = TypeVar("M", bound=Message)
T = TypeVar("T")

# s a node's shutdown waits for a cancelled task (twice) before it goes down without it: a stop
# under systemd must end, even past a task that swallowed its cancellation (cellctl.core.aio)
TASK_STOP_WAIT = 5.0
NODE_OPTIONS = "node"  # [<device>.node] sub-table: the node's own settings, not the backend's
# keys of [<device>.node] that make the bus of a driver run on its own (`cellctl driver`): its
# endpoints (a driver on the cell PC must not listen on the supervisor's endpoint), its mode
# (production: "client" of the supervisor's session, so no link goes around its access
# control) and its own identity and secrets (see drivers.cli.driver_bus)
NODE_BUS_KEYS = ("listen", "connect", "mode", "user", "password", "password_file",
                 "zenoh_config", "tls_root_ca", "tls_certificate", "tls_private_key")


def split_options(options: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """A device section's options → (node settings, backend settings)."""
    opts = dict(options)
    node = opts.pop(NODE_OPTIONS, {})
    if not isinstance(node, dict):
        raise ConfigError(f"[<device>.{NODE_OPTIONS}] must be a table", field=NODE_OPTIONS)
    return node, opts


def build_config(cls: type[T], data: dict[str, Any], section: str) -> T:
    """A node config dataclass from its table; unknown fields are named."""
    return build(cls, data, section)


def decode_payload(payload: bytes | None, cls: type[M], where: str) -> M:
    """Validate a query payload through the wire codec: garbage, a wrong message type or an
    out-of-range field is a WireError (the Service turns it into a typed ErrorReply)."""
    if payload is None:
        raise WireError(f"{where} needs a {cls.__name__} payload, got none",
                        expected=cls.__name__)
    try:
        return cls.decode(payload)
    except WireError as err:
        raise WireError(f"{where}: {err.message}", expected=cls.__name__) from err


class Node(abc.ABC):
    """One device on the bus. Subclasses declare services/publishers in ``declare`` and start
    their loops with ``spawn``; use as ``async with node: ...``."""

    device: ClassVar[str]

    def __init__(self, session: zenoh.Session, keys: Keys, backend: Any, clock: Clock) -> None:
        self.session = session
        self.keys = keys
        self.backend = backend
        self.clock = clock
        self.log = log.get(f"drivers.{self.device}", cell=keys.cell_id, device=self.device)
        self.failed = asyncio.Event()
        self.error: BaseException | None = None
        self._services: list[Service] = []
        self._publishers: list[Any] = []
        self._tasks: set[asyncio.Task[Any]] = set()
        self._stack = contextlib.ExitStack()
        self._started = False

    # ------------------------------------------------------------------ for subclasses

    @abc.abstractmethod
    def declare(self) -> None:
        """Declare services and publishers; start background loops."""

    def service(self, verb: str, handler: Callable[[bytes | None], Awaitable[Message]]
                ) -> Service:
        svc = Service(self.session, self.keys.cmd(self.device, verb), handler,
                      device=self.device)
        self._services.append(svc)
        return svc

    def publisher(self, topic: str, priority: zenoh.Priority, drop_when_congested: bool = True
                  ) -> Any:
        # DROP by default: a node's loop must never block on a congested network (the hand's
        # stop decision runs in the same loop)
        pub = publisher(self.session, self.keys.topic(self.device, topic), priority,
                        drop_when_congested)
        self._publishers.append(pub)
        return pub

    def spawn(self, coro: Coroutine[Any, Any, Any], name: str) -> asyncio.Task[Any]:
        task = asyncio.get_running_loop().create_task(coro, name=f"{self.device}:{name}")
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            return
        err = task.exception()
        if err is not None and self.error is None:
            self.error = err
            self.log.error("node_task_failed", task=task.get_name(), error=repr(err))
            self.failed.set()

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> Node:
        try:
            await self.backend.start()
        except Exception as err:
            if isinstance(err, CellError):
                raise
            raise DeviceError(f"{self.device} backend failed to start: {err}",
                              device=self.device) from err
        try:
            self.declare()
            token = self.session.liveliness().declare_token(self.keys.alive(self.device))
            self._stack.enter_context(token)
        except BaseException:
            await self._teardown()
            raise
        self._started = True
        self.log.info("node_up", alive=self.keys.alive(self.device))
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._teardown()

    async def halt(self) -> None:  # noqa: B027 - optional hook
        """Bring motion to rest before the node goes down (nobody would supervise it)."""

    async def _teardown(self) -> None:
        # the token goes first: the supervisor must stop relying on us before we stop serving
        with contextlib.suppress(Exception):
            self._stack.close()
        if self._started:
            try:
                await self.halt()
            except Exception as err:
                self.log.error("halt_on_shutdown_failed", error=str(err))
        tasks = list(self._tasks)
        # queries still being served (a move, a close) end with the node
        for svc in self._services:
            tasks.extend(getattr(svc, "_tasks", ()))
        pending = await cancel_and_wait(tasks, TASK_STOP_WAIT)
        if pending:  # a task that swallowed its cancel: ask again, then go down without it
            pending = await cancel_and_wait(pending, TASK_STOP_WAIT)
        if pending:
            self.log.error("tasks_would_not_stop", tasks=sorted(
                t.get_name() if isinstance(t, asyncio.Task) else repr(t) for t in pending),
                hint="a bug: a task swallows its cancellation; the node goes down anyway")
        for svc in self._services:
            svc.undeclare()
        for pub in self._publishers:
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._services.clear()
        self._publishers.clear()
        try:
            await self.backend.close()
        except Exception as err:
            self.log.warning("backend_close_failed", error=str(err))
        if self._started:
            self.log.info("node_down")
        self._started = False


async def run_nodes(nodes: Sequence[Node], stop: asyncio.Event | None = None,
                    ready: Callable[[Sequence[Node]], None] | None = None) -> None:
    """Enter every node, wait for ``stop`` (or a failing node), then leave them in reverse."""
    stop = stop or asyncio.Event()
    async with contextlib.AsyncExitStack() as stack:
        for n in nodes:
            await stack.enter_async_context(n)
        if ready is not None:
            ready(nodes)
        waiters = [asyncio.ensure_future(stop.wait())]
        waiters += [asyncio.ensure_future(n.failed.wait()) for n in nodes]
        try:
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waiters:
                w.cancel()
    failed = [n for n in nodes if n.error is not None]
    if failed:
        n = failed[0]
        raise DeviceError(f"{n.device} node failed: {n.error!r}; it was shut down",
                          device=n.device) from n.error


async def serve(bus: BusConfig, make_nodes: Callable[[zenoh.Session], Sequence[Node]],
                stop: asyncio.Event | None = None,
                ready: Callable[[Sequence[Node]], None] | None = None,
                signals: bool = True) -> None:
    """Open one session, run the nodes on it until SIGINT/SIGTERM (or ``stop``).
    ``signals=False`` leaves the process's signals to an embedding host."""
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    installed: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM) if signals else ():
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass  # not the main thread (tests): cancellation and ``stop`` still work
    try:
        with open_session(bus) as session:
            await run_nodes(make_nodes(session), stop, ready)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
