"""The driver side of the fault harness: the sim world and the three device nodes, each node on
its own zenoh session as on a real cell, with the device fault seams between each node and its
device (``cellctl.faults.seams``).

Run by the harness as its own process (``python -m cellctl.faults.simhost``): a *hub* session
listens on the driver-side endpoint and holds the world's node (``cell/<id>/sim/cmd/{scene,
truth}``, as ``cellctl sim`` serves it) and the fault control node; each device node is a client
of the hub with a session of its own, so a killed driver drops its own link and liveliness
token and nothing else. The interposer and the independent monitor of the harness connect to
the hub; the supervisor never does (it sees the devices only through the interposer).

Fault control, ``cell/<id>/faults/cmd/order`` (a :class:`~cellctl.faults.seams.FaultOrder` →
:class:`~cellctl.faults.seams.FaultReply`):

- ``set`` {field: value}: a device fault (``DeviceFaults``) or one of the world's own seams;
  ``clear``: every fault off;
- ``kill`` {device}: the node goes the way of a SIGKILLed driver — its session and token go, no
  teardown runs, the device keeps its last command; ``revive`` {device}: a new node on it;
  ``restart`` {device, down, graceful}: down for ``down`` s (graceful: the node's own teardown
  first, which brings motion to rest), then up again (a driver rebooting);
- ``clear_scene``: the head is taken away (the next live capture places a new one);
  ``place`` {x, y, yaw, index}: a head at that pose (while idle: the arm goes home);
- ``bcap`` {on}: the arm node on the real b-CAP backend against the repository's RC8 stand-in
  (or back on the sim arm); ``bcap_drop``: the stand-in cuts every connection (cable pulled);
- ``truth`` {reset_peak}: the world's truth (head state, bruise, the arm's pose; the peak true
  pressure since the scene was placed or the peak reset, at any instant the world evaluated it
  and in the tactile samples alone).

The hub announces a short lease (``--lease``), so a frozen host (SIGSTOP) is seen gone in that
time rather than zenoh's 10 s default.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import functools
import importlib
import json
import signal
import sys
import tempfile
from pathlib import Path
from typing import Any

from cellctl.core import aio, log
from cellctl.core import config as cfgmod
from cellctl.core.bus import BusConfig, open_session
from cellctl.core.clock import Clock, WallClock
from cellctl.core.errors import CellError, ConfigError
from cellctl.core.keys import DEVICES, Keys
from cellctl.faults.seams import (
    WORLD_FAULTS,
    DeviceFaults,
    FaultArm,
    FaultCamera,
    FaultHand,
    FaultOrder,
    FaultReply,
)
from drivers.base import REGISTRY, BackendContext
from drivers.node import Node, run_nodes, serve
from drivers.sim.clock import LeashedClock
from drivers.sim.lettuce import LettucePose
from drivers.sim.world import Faults
from drivers.simcell import (  # the world's node and its handle, as `cellctl sim` has them
    AutoSceneCamera,
    SimNode,
    _WorldHandle,
    build_world,
    device_options,
    make_node,
    sim_backends,
)

KILL_WAIT = 5.0  # s a killed node's session close and task may take before the kill goes on
RESTART_SEC = 1.0  # s before a failed node comes back (systemd RestartSec, shortened)
CONTROL = "faults"  # the fault control node's device chunk (not a device: the supervisor
# ignores it, the interposer does not relay it)


def lease_config(directory: Path, lease_ms: int) -> str:
    """A zenoh config file announcing ``lease_ms`` (how soon peers declare this session dead
    when it falls silent)."""
    path = directory / "lease.json5"
    path.write_text(json.dumps({"transport": {"link": {"tx": {"lease": int(lease_ms)}}}}))
    return str(path)


class _NullBackend:
    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass


class SimHost:
    """The world, its three device nodes (one session each) and the fault control."""

    def __init__(self, cfg: cfgmod.Config, *, listen: str, rate: float = 5.0,
                 seed: int | None = None, lease_ms: int = 2000,
                 clock: Clock | None = None) -> None:
        self.cfg = cfg
        self.keys = Keys(cfg.cell.cell_id)
        self.listen = listen
        self.lease_ms = lease_ms
        # the world waits for the hand bridge rather than close the fingers on while the
        # loaded host keeps the bridge from running (drivers/sim/clock.py, issue 14)
        self.clock: Clock = clock or LeashedClock(rate)
        self.world = build_world(cfg, self.clock, seed)
        self.world.new_scene()
        inner = sim_backends(cfg, self.clock, self.world)
        self.faults = DeviceFaults()
        self.backends: dict[str, Any] = {
            "arm": FaultArm(inner["arm"], self.faults),
            "hand": FaultHand(inner["hand"], self.faults, self.world),
            "camera": FaultCamera(AutoSceneCamera(inner["camera"], self.world), self.faults,
                                  self.world),
        }
        self.nodes: dict[str, Node] = {}
        self.tasks: dict[str, asyncio.Task[None]] = {}
        self._up: dict[str, asyncio.Event] = {}
        self._log = log.get("cellctl.faults.simhost", cell=cfg.cell.cell_id)
        self._later: set[asyncio.Task[None]] = set()
        self._stopping = False
        self._standin: Any = None  # the RC8 stand-in while the arm runs on b-CAP
        self._sim_arm: Any = None

    # ------------------------------------------------------------------ nodes
    def node_bus(self) -> BusConfig:
        return BusConfig(mode="client", connect=[self.listen])

    async def start_device(self, device: str) -> None:
        """A device node on a session of its own (a driver process coming up)."""
        if device not in DEVICES:
            raise ConfigError(f"unknown device {device!r}", field="device")
        old = self.tasks.get(device)
        if old is not None and not old.done():
            return
        up = self._up[device] = asyncio.Event()
        node_opts, _ = device_options(self.cfg, device)

        def make(session: Any) -> list[Node]:
            node = make_node(device, session, self.keys, self.backends[device], self.clock,
                             node_opts)
            self.nodes[device] = node
            return [node]

        task = self.tasks[device] = asyncio.create_task(
            serve(self.node_bus(), make, ready=lambda _n: up.set(), signals=False),
            name=f"node:{device}")
        task.add_done_callback(functools.partial(self._ended, device))
        waiter = asyncio.ensure_future(up.wait())
        done, _ = await asyncio.wait({waiter, self.tasks[device]}, timeout=20,
                                     return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        if self.tasks[device] in done:
            self.tasks[device].result()
        if not up.is_set():
            raise CellError(f"the {device} node did not come up within 20 s")

    def _ended(self, device: str, task: asyncio.Task[None]) -> None:
        """A node that failed on its own (its task raised: a bridge that gave up on its
        hand) comes back after ``RESTART_SEC``, as systemd's Restart=on-failure would."""
        if task.cancelled() or task.exception() is None or self._stopping:
            return
        self._log.warning("node_failed", device=device, error=repr(task.exception()),
                          restart_in=RESTART_SEC)

        async def again() -> None:
            await asyncio.sleep(RESTART_SEC)
            await self.start_device(device)

        self._spawn_later(again())

    async def kill(self, device: str) -> None:
        """As a SIGKILL: the session and its token go, no teardown brings motion to rest."""
        node, task = self.nodes.get(device), self.tasks.get(device)
        if task is None or task.done():
            return
        if node is not None:
            # a killed process runs no teardown: its device keeps its last command
            node._started = False  # Node's teardown halts only a started node
            # its link goes first, as a SIGKILL's does. Off the loop: zenoh's close waits for
            # the session's callbacks and in-flight queries, whose last references the loop
            # may hold (closed on the loop, a kill mid-move once blocked the host for > 10 s)
            with contextlib.suppress(Exception):
                await aio.wait_for(asyncio.to_thread(node.session.close), KILL_WAIT)
        await aio.cancel_and_wait([task], KILL_WAIT)

    async def stop_device(self, device: str) -> None:
        """As a SIGTERM: the node's own teardown (motion brought to rest), then gone."""
        task = self.tasks.get(device)
        if task is None or task.done():
            return
        await aio.cancel_and_wait([task])

    def _spawn_later(self, coro: Any) -> None:
        t = asyncio.create_task(coro)
        self._later.add(t)
        t.add_done_callback(self._later.discard)

    async def _restart(self, device: str, down: float, graceful: bool) -> None:
        await (self.stop_device(device) if graceful else self.kill(device))
        await asyncio.sleep(down)
        await self.start_device(device)

    # ------------------------------------------------------------------ orders
    def truth(self) -> dict[str, Any]:
        w = self.world
        now = w.clock.now()
        arm = w.arm_state(now)
        out: dict[str, Any] = {
            "t": now, "scene": w.scene, "state": w.state, "bruised": bool(w.bruised),
            "peak_pressure": float(w.peak_pressure),
            "sampled_peak": float(self.backends["hand"].true_peak),
            "sampled_peak_held": float(self.backends["hand"].true_peak_held),
            "damage_limit": float(w.lettuce.damage_limit) if w.lettuce is not None else None,
            "arm": {"position": [float(v) for v in arm.position], "moving": bool(arm.moving),
                    "fault": arm.fault},
            "nodes": {d: (d in self.tasks and not self.tasks[d].done()) for d in DEVICES},
            "bcap": None if self._standin is None else {
                "pose": [float(v) for v in self._standin.pose()[:3]],
                "calls": len(self._standin.calls), "connections": self._standin.connections},
            "faults": self.active_faults()}
        return out

    def active_faults(self) -> dict[str, Any]:
        out = {k: v for k, v in self.faults.active().items()}
        wf = self.world.faults
        for name in WORLD_FAULTS:
            v = getattr(wf, name)
            if v not in (None, False):
                out[name] = v
        return out

    async def order(self, payload: bytes | None) -> FaultReply:
        if payload is None:
            raise ConfigError("a fault order needs a FaultOrder payload", field="payload")
        o = FaultOrder.decode(payload)
        a = o.args
        if o.op == "set":
            for name, value in a.items():
                if name in WORLD_FAULTS:
                    setattr(self.world.faults, name, tuple(value) if isinstance(value, list)
                            else value)
                else:
                    self.faults.set(name, value)
        elif o.op == "clear":
            self.world.faults = Faults()
            for f in dataclasses.fields(DeviceFaults):
                setattr(self.faults, f.name, getattr(DeviceFaults(), f.name))
        elif o.op == "kill":
            await self.kill(str(a["device"]))
        elif o.op == "revive":
            await self.start_device(str(a["device"]))
        elif o.op == "restart":
            self._spawn_later(self._restart(str(a["device"]), float(a.get("down", 1.0)),
                                            bool(a.get("graceful", True))))
        elif o.op == "bcap":
            await self._bcap(bool(a.get("on", True)))
        elif o.op == "bcap_drop":
            if self._standin is None:
                raise ConfigError("no b-CAP stand-in is running (order bcap first)", field="op")
            self._standin.drop_all()
        elif o.op == "truth" and a.get("reset_peak"):
            # the peaks from here on (a scenario's own window)
            self.world.peak_pressure = 0.0
            self.backends["hand"].true_peak = 0.0
            self.backends["hand"].true_peak_held = 0.0
        elif o.op == "clear_scene":
            self.world.clear_scene()
        elif o.op == "place":
            idx = a.get("index")
            self.world.new_scene(None if idx is None else int(idx),
                                 pose=LettucePose(float(a["x"]), float(a["y"]),
                                                  float(a.get("yaw", 0.0)), 0.0))
        self._log.info("fault_order", op=o.op, args=a)
        return FaultReply(o.op, self.truth())

    async def _bcap(self, on: bool) -> None:
        """The arm node on the real b-CAP backend against the repository's RC8 stand-in
        (``on``), or back on the sim arm. The stand-in is test code: a clone has it."""
        if on == (self._standin is not None):
            return
        await self.stop_device("arm")
        if on:
            try:
                standin = importlib.import_module("tests.drivers.standins.bcap_server")
            except ImportError as err:
                raise ConfigError("the b-CAP protocol stand-in (tests/drivers/standins/"
                                  "bcap_server.py) is not importable: run the harness from a "
                                  "clone's root", field="bcap") from err
            srv = standin.BcapStandin(motor_on_time=0.0)
            srv.start()
            self._standin = srv
            opts = {"host": "127.0.0.1", "port": srv.port, "call_timeout": 0.5,
                    "connect_timeout": 1.0, "poll_period": 0.005, "move_timeout": 5.0}
            self._sim_arm = self.backends["arm"]
            self.backends["arm"] = FaultArm(REGISTRY.create(
                "arm", "bcap", opts, BackendContext(clock=WallClock())), self.faults)
        else:
            assert self._standin is not None
            self._standin.stop()
            self._standin = None
            self.backends["arm"] = self._sim_arm
        await self.start_device("arm")

    # ------------------------------------------------------------------ run
    async def run(self, stop: asyncio.Event) -> None:
        with tempfile.TemporaryDirectory(prefix="cellctl-simhost-") as tmp:
            hub = BusConfig(mode="peer", listen=[self.listen],
                            zenoh_config=lease_config(Path(tmp), self.lease_ms))
            with open_session(hub) as session:
                host = self

                class Control(Node):
                    device = CONTROL

                    def declare(self) -> None:
                        self.service("order", host.order)

                hub_nodes = [SimNode(session, self.keys, _WorldHandle(self.world), self.clock),
                             Control(session, self.keys, _NullBackend(), self.clock)]
                hub_up = asyncio.Event()
                hub_task = asyncio.create_task(run_nodes(hub_nodes, stop,
                                                         lambda _n: hub_up.set()))
                try:
                    await hub_up.wait()
                    for dev in DEVICES:
                        await self.start_device(dev)
                    waiters = [asyncio.ensure_future(stop.wait()), hub_task]
                    await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    stop.set()
                    self._stopping = True
                    for t in list(self._later):
                        t.cancel()
                    for dev in DEVICES:
                        await self.stop_device(dev)
                    with contextlib.suppress(Exception):
                        await hub_task


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cellctl.faults.simhost",
                                 description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--config", type=Path, required=True, help="the cell TOML ([sim], [hand])")
    ap.add_argument("--listen", required=True, help="driver-side endpoint, tcp/127.0.0.1:P")
    ap.add_argument("--rate", type=float, default=5.0, help="sim time / wall time")
    ap.add_argument("--seed", type=int, default=None, help="world seed (overrides sim.seed)")
    ap.add_argument("--lease", type=int, default=2000, help="the hub's zenoh lease, ms")
    ap.add_argument("--log-level", default="warning")
    args = ap.parse_args(argv)
    log.configure(args.log_level)
    try:
        cfg = cfgmod.load(args.config)
        host = SimHost(cfg, listen=args.listen, rate=args.rate, seed=args.seed,
                       lease_ms=args.lease)

        async def go() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, stop.set)
            await host.run(stop)

        asyncio.run(go())
    except CellError as err:
        print(f"error: {err.message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
