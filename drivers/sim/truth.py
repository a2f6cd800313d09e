"""What the sim world reports besides its sensors: the ground truth of a scene (for tests, the
sim teacher and the study), the lift's grip evaluation, and the fault-injection seams."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.sim.lettuce import Lettuce

Array = NDArray[np.float64]


@dataclass
class Faults:
    """Seams for the fault-injection harness (set them, the sim backends honour them)."""

    # (finger, sensor, raw value): that sensor reads this value whatever it touches
    stuck_sensor: tuple[int, int, float] | None = None
    # (finger, sensor): that sensor reads the saturation value
    saturated_sensor: tuple[int, int] | None = None
    # the camera returns no frame (SimCamera.capture raises DeviceTimeout)
    no_frame: bool = False
    # the next arm move ends in a protective stop at once (cleared when it fires)
    stop_next_move: bool = False


@dataclass(frozen=True)
class Peak:
    """Where and when a scene's highest pressure was (so a bruise explains itself)."""

    value: float  # counts (true pressure before noise and clipping, or the reported reading)
    t: float  # s on the world's clock
    finger: int  # 0, 1 (the pair) or 2 (the thumb)
    sensor: int  # 0–4 proximal, 5–8 distal (hand.HandGeometry.sensors)
    world_state: str  # the head's state then: on_table | held | placed | dropped
    closing: bool  # a finger was closing then (the hand's own flag, as in its samples)


@dataclass
class Truth:
    """Ground truth of the current scene (for tests, the sim teacher and evaluation)."""

    scene: int
    batch: str
    lettuce_index: int
    centre: Array  # (3,) mm: footprint centre (z = the body's base height)
    theta: float  # rad: direction of the major axis toward the root end
    length: float  # mm
    width: float  # mm
    height: float  # mm
    root_stiffness: float  # counts/mm
    leaf_stiffness: float  # counts/mm
    mass: float  # kg
    weight: float  # N
    damage_limit: float  # raw counts per sensor
    com: Array  # (3,) mm, centre of mass on the table plane
    state: str  # on_table | held | placed | dropped
    bruised: bool
    slipped: bool
    peak_pressure: float  # highest true per-sensor pressure so far this scene, counts
    events: list[tuple[float, str, str]] = field(default_factory=list)
    lettuce: Lettuce | None = None  # the full shape model
    started: float = 0.0  # s on the world's clock: when the scene was placed
    peak: Peak | None = None  # the highest true pressure so far this scene
    # the highest raw reading the hand reported this scene (its samples, clipped at 127)
    reading_peak: Peak | None = None

    @property
    def success(self) -> bool:
        """Placed at the place point without bruising (the cycle's goal)."""
        return self.state == "placed" and not self.bruised

    @property
    def outcome(self) -> str:
        if self.success:
            return "success"
        if self.bruised:
            return "bruised"
        if self.state in ("on_table", "dropped") and self.slipped:
            return "slipped"
        return self.state


@dataclass
class GripEval:
    capacity: float  # N friction + support capacity
    required: float  # N weight × margin × torque factor
    squeeze: tuple[float, float]  # N: thumb side, finger side
    mu: float
    lever: float  # mm
    holds: bool


__all__ = ["Faults", "GripEval", "Truth"]
