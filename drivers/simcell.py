"""``cellctl sim``: the shared simulated world and the three device nodes in one process.

The world (drivers.sim.world) and the three sim backends share one ``ScaledClock(rate)``, so
what the camera sees, what the hand feels and where the arm is happen at the same sim instant,
``rate`` times faster than wall time if asked. The nodes are the same ArmNode / HandNode /
CameraNode a real cell runs, on one zenoh session; the supervisor and the teacher connect to
``--listen`` like they would to real drivers. Sim is a backend name ("sim"), not a branch.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from cellctl.bus import BusConfig
from cellctl.clock import Clock, ScaledClock
from cellctl.config import Config
from cellctl.keys import DEVICES, Keys
from drivers.base import REGISTRY, BackendContext
from drivers.denso.node import ArmNode, ArmNodeConfig
from drivers.kinect.node import CameraNode, CameraNodeConfig
from drivers.node import NODE_BUS_KEYS, Node, serve, split_options
from drivers.reflex.node import HandNode, hand_node_config

SIM_BACKEND = "sim"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def make_node(device: str, session: zenoh.Session, keys: Keys, backend: Any, clock: Clock,
              node_options: dict[str, Any]) -> Node:
    """The node for ``device`` with its ``[<device>.node]`` settings (bus keys aside)."""
    node_options = {k: v for k, v in node_options.items() if k not in NODE_BUS_KEYS}
    if device == "arm":
        return ArmNode(session, keys, backend, clock, ArmNodeConfig.from_options(node_options))
    if device == "hand":
        return HandNode(session, keys, backend, clock, hand_node_config(node_options))
    if device == "camera":
        return CameraNode(session, keys, backend, clock,
                          CameraNodeConfig.from_options(node_options))
    raise ValueError(f"unknown device {device!r}; expected one of {DEVICES}")


def device_options(cfg: Config, device: str) -> tuple[dict[str, Any], dict[str, Any]]:
    section = getattr(cfg, device)
    return split_options(section.options)


def build_world(cfg: Config, clock: Clock, seed: int | None = None) -> Any:
    """The shared world from the ``[sim]`` section (``seed`` overrides ``sim.seed``)."""
    from drivers.sim.world import World

    options = dict(cfg.extra.get("sim", {}))
    if seed is not None:
        options["seed"] = seed
    return World.from_options(options, clock)


def sim_backends(cfg: Config, clock: Clock, world: Any) -> dict[str, Any]:
    ctx = BackendContext(clock=clock, world=world, cell_id=cfg.cell.cell_id)
    return {dev: REGISTRY.create(dev, SIM_BACKEND, device_options(cfg, dev)[1], ctx)
            for dev in DEVICES}


def cell_nodes(cfg: Config, backends: dict[str, Any], clock: Clock
               ) -> Callable[[zenoh.Session], Sequence[Node]]:
    keys = Keys(cfg.cell.cell_id)

    def make(session: zenoh.Session) -> Sequence[Node]:
        return [make_node(dev, session, keys, backends[dev], clock, device_options(cfg, dev)[0])
                for dev in DEVICES]
    return make


def sim_bus(cfg: Config, listen: list[str] | None = None) -> BusConfig:
    bus = cfg.bus
    eps = list(listen) if listen else (list(bus.listen) or [DEFAULT_LISTEN])
    return BusConfig(mode=bus.mode, listen=eps, connect=list(bus.connect),
                     multicast_scouting=bus.multicast_scouting, user=bus.user,
                     password=bus.password, zenoh_config=bus.zenoh_config)


async def run_sim(cfg: Config, *, rate: float = 1.0, seed: int | None = None,
                  listen: list[str] | None = None, stop: asyncio.Event | None = None,
                  ready: Callable[[Sequence[Node]], None] | None = None,
                  clock: Clock | None = None, backends: dict[str, Any] | None = None) -> None:
    """Run the simulated cell until SIGINT/SIGTERM or ``stop``. ``backends`` (with ``clock``)
    replaces the sim world and backends, for tests."""
    clock = clock or ScaledClock(rate)
    if backends is None:
        world = build_world(cfg, clock, seed)
        backends = sim_backends(cfg, clock, world)
    await serve(sim_bus(cfg, listen), cell_nodes(cfg, backends, clock), stop, ready)
