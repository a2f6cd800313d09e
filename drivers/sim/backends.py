"""The sim backends: ``Arm``, ``Hand`` and ``Camera`` over one shared :class:`World`.

Registered as ``[arm|hand|camera] backend = "sim"``; each factory takes its config section and a
``BackendContext`` whose ``world`` is the shared World and whose ``clock`` is the world's clock.
Options: hand ``period`` (s, default the world's 25 ms; lower only to run sim faster),
``command_lag_min`` / ``command_lag_max`` (s: each command lands a uniform draw from this range
after it is sent, in the order sent — the real ReFlex hand node's 40–130 ms; default 0, at
once) and ``deceleration`` (rad/s² at which a closing finger comes to rest once a stop lands;
default 0 = at once); camera ``latency`` (s between the call and the frame, default 0).
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np

from cellctl.core.clock import Clock, ScaledClock
from cellctl.core.errors import ConfigError, DeviceError, DeviceTimeout, ProtectiveStop
from drivers.base import REGISTRY, Arm, BackendContext, Camera, Hand
from drivers.messages import ArmState, DepthFrame, MoveCommand, TactileSample
from drivers.sim.world import World


def _world(ctx: BackendContext, device: str) -> World:
    if not isinstance(ctx.world, World):
        raise ConfigError(f"[{device}] backend = 'sim' needs the shared sim world in the "
                          f"context (run it under `cellctl sim` or build a World)",
                          field=f"{device}.backend")
    return ctx.world


def _options(options: dict[str, Any], device: str, known: dict[str, float]
             ) -> dict[str, float]:
    unknown = sorted(set(options or {}) - set(known))
    if unknown:
        raise ConfigError(f"unknown field {device}.{unknown[0]} for the sim backend; known: "
                          f"{sorted(known)}", field=f"{device}.{unknown[0]}")
    out = dict(known)
    for k, v in (options or {}).items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or v < 0:
            raise ConfigError(f"{device}.{k} must be a number >= 0, got {v!r}",
                              field=f"{device}.{k}")
        out[k] = float(v)
    return out


class SimArm(Arm):
    def __init__(self, world: World, clock: Clock) -> None:
        self.world = world
        self.clock = clock
        self._halted = asyncio.Event()
        self._moves = 0

    async def move(self, cmd: MoveCommand) -> ArmState:
        cmd.validate()
        t = self.clock.now()
        motion = self.world.move(cmd.position, cmd.rotation, cmd.speed, t)
        if motion.refused and motion.arrival <= t:
            raise ProtectiveStop(f"arm protective stop: {motion.fault}; clear the cause, "
                                 f"then reset the arm", device="arm", reason=motion.fault)
        self._moves += 1
        mine = self._moves
        self._halted.set()  # a newer move supersedes a pending one: it ends as "stopped"
        self._halted = halted = asyncio.Event()
        sleeper = asyncio.ensure_future(self.clock.sleep(max(0.0, motion.arrival - t)))
        waiter = asyncio.ensure_future(halted.wait())
        try:
            await asyncio.wait({sleeper, waiter}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for fut in (sleeper, waiter):
                if not fut.done():
                    fut.cancel()
        if halted.is_set() or mine != self._moves:
            raise DeviceError("arm move stopped before arrival (stop or a newer move)",
                              device="arm", reason="stopped")
        if motion.fault:
            raise ProtectiveStop(f"arm protective stop: {motion.fault}; clear the cause, "
                                 f"then reset the arm", device="arm", reason=motion.fault)
        return self.world.arm_state(self.clock.now())

    async def stop(self) -> None:
        self.world.halt(self.clock.now())
        self._halted.set()

    async def reset(self) -> None:
        self.world.reset_arm(self.clock.now())

    def state(self) -> ArmState:
        return self.world.arm_state(self.clock.now())


class SimHand(Hand):
    BACKLOG = 8  # samples a slow reader may fall behind before older ones are dropped
    # periods the world may run past the sample the bridge waits for (a leashed clock,
    # drivers/sim/clock.py): a sample is never older than that when the bridge decides on it.
    # 1.5 (37.5 ms) stays under the bridge's max_sample_age (50 ms) and leaves the loop 7.5 ms
    # of wall time at rate 5 to wake the bridge before the world has to wait
    SLACK = 1.5

    def __init__(self, world: World, clock: Clock, period: float | None = None,
                 command_lag: tuple[float, float] = (0.0, 0.0),
                 deceleration: float = math.inf) -> None:
        self.world = world
        self.clock = clock
        p = float(period) if period else world.period
        if not 0.0 < p <= 1.0:
            raise ConfigError(f"hand.period must be in (0, 1] s, got {p}", field="hand.period")
        lo, hi = (float(v) for v in command_lag)
        if not 0.0 <= lo <= hi <= 1.0:
            raise ConfigError(f"hand.command_lag_min/max must satisfy 0 <= min <= max <= 1 s, "
                              f"got {lo}, {hi}", field="hand.command_lag_max")
        if not deceleration > 0:
            raise ConfigError(f"hand.deceleration must be > 0 rad/s² (0 in the config = at "
                              f"once), got {deceleration}", field="hand.deceleration")
        self.period = p  # type: ignore[misc]  # instance override of the ClassVar (sim only)
        # what the bridge plans its stops with: this hand's worst case
        self.command_lag = hi  # type: ignore[misc]
        self.deceleration = deceleration  # type: ignore[misc]
        self._lag = (lo, hi)
        self._rng = np.random.default_rng([int(world.cfg.seed), 0x1A6])
        world.joints.deceleration = deceleration
        self._last_tick = -1
        hold = getattr(clock, "hold", None)
        self._hold = hold if callable(hold) else None
        until = getattr(clock, "sleep_until", None)
        self._sleep_until = until if callable(until) else None

    def _lag_now(self) -> float:
        lo, hi = self._lag
        return lo if hi <= lo else float(self._rng.uniform(lo, hi))

    async def read(self) -> TactileSample:
        now = self.clock.now()
        # Like the ROS hand_state queue: a reader a little behind gets every sample in turn
        # (up to BACKLOG ticks late); one further behind skips to the newest.
        latest = math.floor(now / self.period + 1e-9)
        tick = self._last_tick + 1
        if tick < latest - self.BACKLOG or self._last_tick < 0:
            tick = max(tick, math.ceil(now / self.period - 1e-9))
        due = tick * self.period
        if self._hold is not None:
            self._hold(due + self.SLACK * self.period)
        if due > now:
            try:
                if self._sleep_until is not None:
                    await self._sleep_until(due)  # absolute: see LeashedClock.sleep_until
                else:
                    await self.clock.sleep(due - now)
            except asyncio.CancelledError:
                self._let_go()
                raise
        self._last_tick = tick
        return self.world.hand_sample(tick * self.period, tick)

    def _let_go(self) -> None:
        let_go = getattr(self.clock, "let_go", None)
        if callable(let_go):
            let_go()

    async def close(self) -> None:
        self._let_go()

    async def set_velocity(self, flex_velocity: tuple[float, float, float]) -> None:
        v = np.asarray(flex_velocity, float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise DeviceError(f"flex_velocity must be 3 finite rad/s, got {flex_velocity!r}",
                              device="hand")
        self.world.hand_velocity(v, self.clock.now(), lag=self._lag_now())

    async def set_position(self, flex: tuple[float, float, float], preshape: float) -> None:
        f = np.asarray(flex, float)
        if f.shape != (3,) or not np.all(np.isfinite(f)) or not math.isfinite(preshape):
            raise DeviceError(f"flex must be 3 finite rad and preshape finite, got {flex!r}, "
                              f"{preshape!r}", device="hand")
        self.world.hand_position(f, float(preshape), self.clock.now(), lag=self._lag_now())

    async def stop(self) -> None:
        self.world.hand_stop(self.clock.now(), lag=self._lag_now())


class SimCamera(Camera):
    def __init__(self, world: World, clock: Clock, latency: float = 0.0) -> None:
        self.world = world
        self.clock = clock
        self.latency = latency

    async def capture(self, color: bool = True) -> DepthFrame:
        await self.clock.sleep(self.latency)
        if self.world.faults.no_frame:
            raise DeviceTimeout("camera returned no frame (injected fault); check the "
                                "camera link", device="camera")
        # the scene is fixed on the loop; rendering it (~20 ms wall) runs in a worker thread
        # so the hand bridge's 40 Hz loop on this event loop is not held up, and sim time
        # stands meanwhile on a clock that can pause (drivers/sim/clock.py: the render is the
        # sim's cost, not the camera's)
        job = self.world.capture_job(self.clock.now(), color=color)
        paused = getattr(self.clock, "paused", None)
        if paused is None:
            return await asyncio.to_thread(job)
        with paused():
            return await asyncio.to_thread(job)

    async def reference(self) -> DepthFrame:
        return self.world.reference()


@REGISTRY.register("arm", "sim")
def make_arm(options: dict[str, Any], ctx: BackendContext) -> SimArm:
    _options(options, "arm", {})
    return SimArm(_world(ctx, "arm"), ctx.clock)


@REGISTRY.register("hand", "sim")
def make_hand(options: dict[str, Any], ctx: BackendContext) -> SimHand:
    world = _world(ctx, "hand")
    o = _options(options, "hand", {"period": world.period, "command_lag_min": 0.0,
                                   "command_lag_max": 0.0, "deceleration": 0.0})
    return SimHand(world, ctx.clock, o["period"],
                   command_lag=(o["command_lag_min"], o["command_lag_max"]),
                   deceleration=o["deceleration"] or math.inf)


@REGISTRY.register("camera", "sim")
def make_camera(options: dict[str, Any], ctx: BackendContext) -> SimCamera:
    o = _options(options, "camera", {"latency": 0.0})
    return SimCamera(_world(ctx, "camera"), ctx.clock, o["latency"])


def make_sim_context(seed: int = 0, clock: Clock | None = None, cell_id: str = "cell1",
                     new_scene: bool = True, **world_options: Any) -> BackendContext:
    """A ready BackendContext over a fresh World (for tests and the contract suite).

    ``clock`` defaults to ``ScaledClock(10)`` so moves and 25 ms ticks pass quickly in wall
    time; pass a ``FakeClock`` for exact, reproducible timing (then advance it)."""
    clk: Clock = clock if clock is not None else ScaledClock(10.0)
    world = World.from_options({"seed": seed, **world_options}, clk)
    if new_scene:
        world.new_scene()
    return BackendContext(clock=clk, world=world, cell_id=cell_id)


__all__ = ["SimArm", "SimCamera", "SimHand", "make_sim_context"]
