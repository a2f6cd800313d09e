"""The motion skill: how the cell moves its arm, for the supervisor and teaching alike.

- :func:`move_deadline` — the arm replies on arrival, so a move's deadline grows with its
  distance: the device deadline plus twice the travel time (mm / mm/s);
- :func:`release_drop` / :func:`release_position` — how high over the place point a held
  lettuce is let go, so neither the head nor the closed fingertips touch the table;
- :func:`home` — the home pose, tool pointing down, out of the camera's view;
- :func:`arrived` — a move's reply with a protective stop is an error, not an arrival;
- :class:`Mover` — one arm's moves made with all of the above.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.core.errors import DeviceError, ProtectiveStop
from cellctl.core.geometry import top_grasp_rotation
from cellctl.settings import LayoutSettings
from drivers.messages import ArmState, MoveCommand

Array = NDArray[np.float64]

# mm: the distance assumed for a move from an unknown pose (after start-up or a fault): the
# longest straight line in the ~1 m cell, so the first move home is never cut short
UNKNOWN_DISTANCE = 1500.0


def up(mm: float) -> Array:
    """A vertical offset of ``mm`` (base frame, +z)."""
    return np.array([0.0, 0.0, float(mm)])


def move_deadline(device_deadline: float, here: Any, target: Any, speed: float) -> float:
    """Seconds to wait for a move from ``here`` (a position, or None if unknown) to ``target``
    at ``speed`` mm/s: the device's deadline plus twice the travel time."""
    dist = UNKNOWN_DISTANCE if here is None else float(
        np.linalg.norm(np.asarray(target, dtype=float) - np.asarray(here, dtype=float)))
    return float(device_deadline) + 2.0 * dist / float(speed)


def arrived(st: ArmState) -> ArmState:
    """The arm's reply to a move; a protective stop raises (the cause must be cleared)."""
    if st.fault:
        raise ProtectiveStop(f"the arm reports {st.fault}; clear the cause, then reset",
                             device="arm", fault=st.fault)
    return st


def release_drop(grasp_z: float, rotation: Any, layout: LayoutSettings) -> float:
    """How far below the TCP the held gripper + lettuce may reach (mm): the head hangs
    ``grasp_z`` below the palm (its base was on the table at the grasp), and the fingertips at
    most ``finger_length`` below their knuckles, which sit within ``palm_radius`` of the TCP in
    the palm plane (lower by that radius × the palm's tilt from level). A bound for any flex."""
    r = np.asarray(rotation, dtype=float)
    tilt = float(np.hypot(r[2, 0], r[2, 1]))  # |z| reach of a unit vector in the d2-d3 plane
    fingers = layout.finger_length + layout.palm_radius * tilt
    return max(float(grasp_z), fingers)


def release_position(layout: LayoutSettings, grasp_z: float, rotation: Any,
                     clearance: float = 0.0) -> Array:
    """The TCP position at release: over the place point, the lowest reach of gripper and
    lettuce (:func:`release_drop`) ``place_height`` (+ ``clearance``) above it."""
    pp = np.asarray(layout.place_point, dtype=float)
    return pp + up(release_drop(grasp_z, rotation, layout) + layout.place_height + clearance)


def home(layout: LayoutSettings) -> tuple[Array, Array]:
    """The home pose: ``[layout] home_position``, tool pointing down."""
    return np.asarray(layout.home_position, dtype=float), top_grasp_rotation(0.0)


#: awaits a device call within a deadline (s); the supervisor bounds it on the cell's clock
Bound = Callable[[Awaitable[ArmState], float], Awaitable[ArmState]]


class Mover:
    """One arm's moves, as the supervisor and teaching both make them: the deadline grows with
    the distance from where the arm last was (:attr:`state`, which a state stream may also
    update), a protective stop raises, ``on_arrival`` sees every arrival (the recording's 3-D
    view follows the TCP move by move)."""

    def __init__(self, arm: Any, device_deadline: float, *, bound: Bound | None = None,
                 on_arrival: Callable[[ArmState], None] | None = None,
                 tolerance: float | None = None) -> None:
        self.arm = arm
        self.device_deadline = float(device_deadline)
        self.bound = bound
        self.on_arrival = on_arrival
        self.tolerance = tolerance  # mm an arrival may be off its target (None: not checked)
        self.state: ArmState | None = None  # the arm's latest known state
        self.sent = 0  # moves sent

    async def move(self, position: Any, rotation: Any, speed: float, linear: bool = True
                   ) -> ArmState:
        pos = np.asarray(position, dtype=float)
        here = None if self.state is None else self.state.position
        deadline = move_deadline(self.device_deadline, here, pos, speed)
        self.sent += 1
        call = self.arm.move(MoveCommand(pos, np.asarray(rotation, dtype=float), speed=speed,
                                         linear=linear), timeout=deadline)
        st = arrived(await (self.bound(call, deadline) if self.bound is not None else call))
        self.state = st
        off = float(np.linalg.norm(np.asarray(st.position, dtype=float) - pos))
        if self.tolerance is not None and off > self.tolerance:
            raise DeviceError(f"the arm reports arriving {off:.1f} mm from its target (more "
                              f"than {self.tolerance:g} mm): check its calibration, tool and "
                              "load, then start", device="arm", reason="position_error",
                              error_mm=round(off, 2))
        if self.on_arrival is not None:
            self.on_arrival(st)
        return st

    async def home(self, layout: LayoutSettings, speed: float) -> ArmState:
        position, rotation = home(layout)
        return await self.move(position, rotation, speed, linear=False)


__all__ = ["UNKNOWN_DISTANCE", "Bound", "Mover", "arrived", "home", "move_deadline",
           "release_drop", "release_position", "up"]
