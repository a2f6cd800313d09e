"""Device fault seams: what a device does wrong, injected between a driver node and its device.

The harness's driver-side host (``cellctl.faults.simhost``) puts these wrappers around the sim
backends, where a real device would misbehave: the node above them (the arm node, the hand
bridge, the camera node) is the production code under test and cannot tell a wrapped backend
from a faulty device. The world's own seams (``drivers.sim.world.Faults``: a stuck or saturated
sensor, no frame, a protective stop) are used as they are; the wrappers add the rest.

Every fault is one field of :class:`DeviceFaults` (or of the world's ``Faults``), set and cleared
over the driver-side bus with a :class:`FaultOrder` (see ``simhost``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellctl.core.errors import ConfigError, DeviceError
from cellctl.core.wire import Message
from cellctl.faults.monitor import FLEX_MOVING
from drivers.base import Arm, Camera, Hand
from drivers.messages import ArmState, DepthFrame, MoveCommand, TactileSample
from drivers.sim.lettuce import LettucePose
from drivers.sim.render import SceneView

# the world's own seams (drivers.sim.world.Faults), set through the same orders
WORLD_FAULTS = ("stuck_sensor", "saturated_sensor", "no_frame", "stop_next_move")
NEGATIVE_READING = -60.0  # raw counts a drifted finger reads (far below any offset)


@dataclass
class DeviceFaults:
    """What the devices do wrong right now (all off by default)."""

    # hand: (finger, sensor) reads NaN (a broken ADC word), 0-based
    nan_sensor: tuple[int, int] | None = None
    # hand: every sensor of this finger (0-based) reads this far below zero (a drifted offset:
    # the finger says nothing about what it presses)
    negative_finger: int | None = None
    # hand: this finger (0-based) no longer moves, whatever it is told (a jammed tendon)
    jammed_finger: int | None = None
    # camera: every depth pixel invalid (0), e.g. the IR projector failed
    invalid_depth: bool = False
    # camera: the table without the head (the head is there; the camera does not see it)
    empty_table: bool = False
    # camera: a second head beside the first, this far from it (mm, toward the pick area's
    # middle)
    second_head: float | None = None
    # camera: the previous frame comes back again (a driver replaying its buffer)
    replay: bool = False
    # camera: the head is seen this many times its size (an object unlike any demonstrated)
    scale_head: float | None = None
    # arm: the next move's target is moved by this (mm), e.g. out of the workspace (one shot)
    target_offset: tuple[float, float, float] | None = None
    # arm: moves run at this share of the commanded speed (worn gearbox, wrong override)
    speed_factor: float = 1.0
    # arm: moves are taken but the arm never moves nor replies (a wedged controller)
    no_motion: bool = False
    # arm: the arm arrives this far (mm) from where it was sent, and says so
    position_error: tuple[float, float, float] | None = None

    def set(self, name: str, value: Any) -> None:
        if name not in {f.name for f in dataclasses.fields(self)}:
            raise ConfigError(f"unknown device fault {name!r}; known: "
                              f"{sorted(f.name for f in dataclasses.fields(self))} and "
                              f"{list(WORLD_FAULTS)}", field=name)
        if isinstance(value, list):
            value = tuple(value)
        setattr(self, name, value)

    def active(self) -> dict[str, Any]:
        default = DeviceFaults()
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) != getattr(default, f.name)}


@dataclass
class FaultOrder(Message):
    """An order to the driver-side host: set or clear device faults, kill or restart a node,
    change the scene, read the world's truth (``op`` and its ``args``, see simhost)."""

    op: str
    args: dict[str, Any] = field(default_factory=dict)

    OPS = ("set", "clear", "kill", "revive", "restart", "clear_scene", "place", "truth",
           "status", "bcap", "bcap_drop")

    def validate(self) -> None:
        if self.op not in self.OPS:
            raise ValueError(f"op must be one of {self.OPS}, got {self.op!r}")
        if not isinstance(self.args, dict):
            raise ValueError("args must be a JSON object")


@dataclass
class FaultReply(Message):
    """What the host did, and what it knows (the world's truth for ``truth``)."""

    op: str
    info: dict[str, Any] = field(default_factory=dict)


class FaultArm(Arm):
    """The sim arm with the arm faults of :class:`DeviceFaults`."""

    def __init__(self, inner: Arm, faults: DeviceFaults) -> None:
        self.inner = inner
        self.faults = faults
        self._stopped = asyncio.Event()

    async def start(self) -> None:
        await self.inner.start()

    async def close(self) -> None:
        await self.inner.close()

    async def move(self, cmd: MoveCommand) -> ArmState:
        f = self.faults
        if f.no_motion:
            self._stopped = stopped = asyncio.Event()
            await stopped.wait()  # only a stop ends it, as on a wedged controller
            raise DeviceError("arm move stopped before arrival (stop)", device="arm",
                              reason="stopped")
        pos = np.asarray(cmd.position, dtype=float)
        if f.target_offset is not None:
            pos = pos + np.asarray(f.target_offset, dtype=float)
            f.target_offset = None
        if f.position_error is not None:
            pos = pos + np.asarray(f.position_error, dtype=float)
        speed = max(1e-3, float(cmd.speed) * float(f.speed_factor))
        return await self.inner.move(dataclasses.replace(cmd, position=pos, speed=speed))

    async def stop(self) -> None:
        self._stopped.set()
        await self.inner.stop()

    async def reset(self) -> None:
        await self.inner.reset()

    def state(self) -> ArmState:
        return self.inner.state()


class FaultHand(Hand):
    """The sim hand with the hand faults of :class:`DeviceFaults` (the world's stuck and
    saturated sensors are applied by the world itself)."""

    def __init__(self, inner: Hand, faults: DeviceFaults, world: Any = None) -> None:
        self.inner = inner
        self.faults = faults
        self.world = world
        self.last: TactileSample | None = None
        self.period = float(inner.period)  # type: ignore[misc]  # the bridge reads its backend's
        # the bridge plans its predictive stop with its backend's lag and deceleration: the
        # wrapped hand's own figures, not the real ReFlex's defaults
        self.command_lag = float(inner.command_lag)  # type: ignore[misc]
        self.deceleration = float(inner.deceleration)  # type: ignore[misc]
        # the highest true pressure (counts, before noise, saturation and any sensor fault) in
        # the samples read in which the hand pressed (its fingers moved and the peak rose, as
        # the monitor judges the raw ceiling: cellctl.faults.monitor.Monitor.ceiling), and in
        # the others (a grasp held still or let go of): what working sensors would have shown
        self.true_peak = 0.0
        self.true_peak_held = 0.0
        self._prev: tuple[np.ndarray, float] | None = None  # (flex, true peak) of the last read

    async def start(self) -> None:
        await self.inner.start()

    async def close(self) -> None:
        await self.inner.close()

    async def read(self) -> TactileSample:
        s = await self.inner.read()
        self.last = s
        if self.world is not None:
            true, _, _ = self.world.true_pressure(s.stamp)
            m, flex = float(np.max(true)), np.asarray(s.flex, float)
            prev = self._prev
            pressed = prev is not None and (float(np.abs(flex - prev[0]).max()) > FLEX_MOVING
                                            and m > prev[1])
            self._prev = (flex, m)
            if pressed:
                self.true_peak = max(self.true_peak, m)
            else:
                self.true_peak_held = max(self.true_peak_held, m)
        nan, neg = self.faults.nan_sensor, self.faults.negative_finger
        if nan is not None or neg is not None:
            p = np.array(s.pressure, dtype=np.float32)
            if neg is not None:
                p[int(neg), :] = NEGATIVE_READING
            if nan is not None:
                p[int(nan[0]), int(nan[1])] = math.nan
            s = dataclasses.replace(s, pressure=p)
        return s

    def _held(self, values: tuple[float, float, float], current: float
              ) -> tuple[float, float, float]:
        k = self.faults.jammed_finger
        if k is None:
            return values
        out = list(values)
        out[int(k)] = current
        return (out[0], out[1], out[2])

    async def set_velocity(self, flex_velocity: tuple[float, float, float]) -> None:
        await self.inner.set_velocity(self._held(tuple(flex_velocity), 0.0))  # type: ignore[arg-type]

    async def set_position(self, flex: tuple[float, float, float], preshape: float) -> None:
        k = self.faults.jammed_finger
        here = 0.0
        if k is not None and self.last is not None:
            here = float(self.last.flex[int(k)])
        await self.inner.set_position(self._held(tuple(flex), here), preshape)  # type: ignore[arg-type]

    async def stop(self) -> None:
        await self.inner.stop()


class FaultCamera(Camera):
    """The sim camera with the camera faults of :class:`DeviceFaults` (the world's ``no_frame``
    is applied by the sim camera itself). Scenes the world does not hold (the table without
    its head, a second head) are rendered by the world's own renderer."""

    def __init__(self, inner: Camera, faults: DeviceFaults, world: Any) -> None:
        self.inner = inner
        self.faults = faults
        self.world = world
        self.last: DepthFrame | None = None

    async def start(self) -> None:
        await self.inner.start()

    async def close(self) -> None:
        await self.inner.close()

    async def capture(self, color: bool = True) -> DepthFrame:
        f = self.faults
        frame = await self.inner.capture(color=color)  # the device does capture
        if f.replay and self.last is not None:
            return self.last  # … and its driver hands back the previous buffer
        if f.invalid_depth:
            frame = dataclasses.replace(frame, depth=np.zeros_like(frame.depth))
        elif f.empty_table or f.second_head is not None or f.scale_head is not None:
            depth = await asyncio.to_thread(self._render, frame.seq, f.empty_table,
                                            f.second_head, f.scale_head)
            frame = dataclasses.replace(frame, depth=depth)
        self.last = frame
        return frame

    def _render(self, seq: int, empty: bool, second: float | None, scale: float | None
                ) -> Any:
        w = self.world
        t = w.clock.now()
        items: list[Any] = []
        lp = w.lettuce_pose(t)
        if not empty and lp is not None and w.lettuce is not None:
            head = w.lettuce
            if scale is not None:
                head = dataclasses.replace(head, length=head.length * scale,
                                           width=head.width * scale,
                                           height=head.height * scale, a=head.a * scale,
                                           b=head.b * scale, c=head.c * scale)
            items.append((head, lp))
            if second is not None:  # beside it, toward the middle of the pick area
                other = w.batch[(w.lettuce.index + 1) % len(w.batch)]
                _x0, _x1, y0, y1 = w.cfg.pick_area
                dy = float(second) if lp.y < (y0 + y1) / 2 else -float(second)
                items.append((other, LettucePose(lp.x, lp.y + dy, lp.yaw + 1.0, 0.0)))
        rng = np.random.default_rng([0xFA17, int(seq)])
        return w.renderer.depth(SceneView(items, None), rng)

    async def reference(self) -> DepthFrame:
        return await self.inner.reference()


__all__ = ["WORLD_FAULTS", "DeviceFaults", "FaultArm", "FaultCamera", "FaultHand", "FaultOrder",
           "FaultReply"]
