"""Wire messages between driver nodes, the supervisor and the teacher (see cellctl.core.wire).

Units: millimetres, radians, seconds (of the publishing node's clock), raw tactile counts.
Each message validates itself; ``decode`` calls it, so a receiver never holds a bad message.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.core.limits import JOINT_LIMIT
from cellctl.core.wire import Message

N_FINGERS = 3
N_SENSORS = 9  # TakkTile sensors per ReFlex finger: 5 proximal, 4 distal


def _arr(name: str, value: Any, shape: tuple[int, ...], finite: bool = True) -> None:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{name} must be an array, got {type(value).__name__}")
    if value.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
    if finite and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise ValueError(f"{name} contains NaN or inf")


def _finite(name: str, value: Any, lo: float | None = None, hi: float | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if lo is not None and value < lo:
        raise ValueError(f"{name} must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise ValueError(f"{name} must be <= {hi}, got {value}")


# ---------------------------------------------------------------- errors on the wire

@dataclass
class Ack(Message):
    """A command done with nothing more to say."""

    what: str = ""
    stamp: float = 0.0


# ---------------------------------------------------------------- arm

@dataclass
class Pose(Message):
    position: NDArray[np.float64]  # (3,) mm, base frame
    rotation: NDArray[np.float64]  # (3,3) columns = tool x, y, z (= d2, d3, d1) in base frame

    def validate(self) -> None:
        _arr("position", self.position, (3,))
        _arr("rotation", self.rotation, (3, 3))
        r = self.rotation
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
            raise ValueError("rotation is not a proper orthonormal matrix")


@dataclass
class MoveCommand(Message):
    position: NDArray[np.float64]  # (3,) mm
    rotation: NDArray[np.float64]  # (3,3)
    speed: float = 250.0  # mm/s TCP speed; the backend clamps it to its own limit
    linear: bool = True  # straight line in Cartesian space (the final approach must be)

    def validate(self) -> None:
        Pose(self.position, self.rotation).validate()
        _finite("speed", self.speed, lo=1e-3, hi=5000.0)


@dataclass
class ArmState(Message):
    stamp: float
    position: NDArray[np.float64]  # (3,) mm
    rotation: NDArray[np.float64]  # (3,3)
    moving: bool = False
    fault: str = ""  # "" when healthy, else e.g. "protective_stop: workspace limit z"
    seq: int = 0

    def validate(self) -> None:
        _finite("stamp", self.stamp)
        Pose(self.position, self.rotation).validate()


# ---------------------------------------------------------------- hand

@dataclass
class TactileSample(Message):
    """One ReFlex hand_state sample (the firmware reports every 25 ms, 40 Hz)."""

    stamp: float
    seq: int
    pressure: NDArray[np.float32]  # (3, 9) raw counts, offset near zero, may be negative
    contact: NDArray[np.bool_]  # (3, 9) per-sensor contact flags
    flex: NDArray[np.float32]  # (3,) finger flex joint angles, rad (0 = open)
    preshape: float = 0.0  # rad, rotation of fingers 1 and 2 (finger 3 is the fixed thumb)
    closing: bool = False  # a close is in progress

    def validate(self) -> None:
        _finite("stamp", self.stamp)
        _arr("pressure", self.pressure, (N_FINGERS, N_SENSORS))
        _arr("contact", self.contact, (N_FINGERS, N_SENSORS))
        _arr("flex", self.flex, (N_FINGERS,))
        _finite("preshape", self.preshape, lo=-0.1, hi=3.3)


@dataclass
class CloseCommand(Message):
    """Close until the significant-pressure threshold of ANY finger is reached (paper §V-C)."""

    thresholds: NDArray[np.float64]  # (3,) spt per finger, raw counts
    ceiling: float  # hard per-sensor limit, raw counts: never exceeded whatever the model says
    speed: float = 1.0  # rad/s finger flex while free
    final_speed: float = 0.3  # rad/s once contact is seen (bounds the overshoot at 40 Hz)
    timeout: float = 4.0  # s: give up closing after this long (no contact → GraspError)
    preshape: float | None = None  # rad; None keeps the current preshape
    flex_start: float | None = None  # rad; the finger configuration ``f`` to pre-curl to

    def validate(self) -> None:
        _arr("thresholds", self.thresholds, (N_FINGERS,))
        if np.any(self.thresholds <= 0):
            raise ValueError("thresholds must be > 0 raw counts")
        _finite("ceiling", self.ceiling, lo=1.0)
        if np.any(self.thresholds >= self.ceiling):
            raise ValueError("every threshold must be below the ceiling")
        _finite("speed", self.speed, lo=1e-3, hi=10.0)
        _finite("final_speed", self.final_speed, lo=1e-3, hi=10.0)
        _finite("timeout", self.timeout, lo=0.01, hi=60.0)
        if self.preshape is not None:
            _finite("preshape", self.preshape, lo=0.0, hi=JOINT_LIMIT)
        if self.flex_start is not None:
            _finite("flex_start", self.flex_start, lo=0.0, hi=JOINT_LIMIT)


@dataclass
class CloseResult(Message):
    """What the bridge reports when a close ends: the stopping sample and why."""

    reason: str  # "threshold" | "ceiling" | "timeout" | "stopped" | "behind" (stale samples)
    finger: int  # finger (0-based) that reached its threshold first, -1 if none
    stamp: float  # time of the stopping sample
    seq: int
    pressure: NDArray[np.float32]  # (3, 9) the stopping sample's values
    spt: NDArray[np.float64]  # (3,) significant pressure per finger in that sample
    flex: NDArray[np.float32]  # (3,) flex at the stop
    overshoot: NDArray[np.float64]  # (3,) spt above threshold at the stop (>= 0), counts
    peak_after_stop: NDArray[np.float64]  # (3,) max spt seen while the fingers came to rest
    samples: int = 0  # tactile samples processed during the close

    REASONS = ("threshold", "ceiling", "timeout", "stopped", "behind")

    def validate(self) -> None:
        if self.reason not in self.REASONS:
            raise ValueError(f"reason must be one of {self.REASONS}")
        if not -1 <= self.finger < N_FINGERS:
            raise ValueError("finger out of range")
        _arr("pressure", self.pressure, (N_FINGERS, N_SENSORS))
        for name in ("spt", "flex", "overshoot", "peak_after_stop"):
            _arr(name, getattr(self, name), (N_FINGERS,))


@dataclass
class HandCommand(Message):
    """Open, set preshape, stop, or ease the grip."""

    verb: str  # "open" | "preshape" | "stop" | "ease"
    preshape: float = 0.0  # rad, for "preshape"
    speed: float = 1.5  # rad/s
    # rad, for "preshape": also pre-curl every finger to this flex (the finger configuration
    # f, set before the approach so the fingers come down around the head); None keeps them
    flex: float | None = None
    # rad, for "ease" (the supervisor's grip guard while holding): open each finger by this
    # much from where it is, preshape kept. Opening only (>= 0), so it can never squeeze;
    # per finger, because "preshape" with a flex moves all three to one angle and would close
    # the fingers that rest lower further onto the head
    ease: list[float] | None = None

    VERBS = ("open", "preshape", "stop", "ease")

    def validate(self) -> None:
        if self.verb not in self.VERBS:
            raise ValueError("verb must be open, preshape, stop or ease")
        _finite("preshape", self.preshape, lo=0.0, hi=JOINT_LIMIT)
        _finite("speed", self.speed, lo=1e-3, hi=10.0)
        if self.flex is not None:
            _finite("flex", self.flex, lo=0.0, hi=JOINT_LIMIT)
        if (self.ease is None) != (self.verb != "ease"):
            raise ValueError("ease (3 rad, one per finger) goes with the verb ease, and only "
                             "with it")
        if self.ease is not None:
            if not isinstance(self.ease, list) or len(self.ease) != N_FINGERS:
                raise ValueError(f"ease must be a list of {N_FINGERS} numbers (rad per finger)")
            for v in self.ease:
                _finite("ease", v, lo=0.0, hi=1.0)


# ---------------------------------------------------------------- camera

@dataclass
class CaptureRequest(Message):
    reference: bool = False  # True: the reference image of the empty table
    color: bool = True  # include the colour image (JPEG)


@dataclass
class DepthFrame(Message):
    stamp: float
    seq: int
    depth: NDArray[np.uint16]  # (424, 512) mm along the optical axis; 0 = invalid
    color_jpeg: NDArray[np.uint8] = field(default_factory=lambda: np.zeros(0, np.uint8))
    color_width: int = 0
    color_height: int = 0
    reference: bool = False

    def validate(self) -> None:
        _finite("stamp", self.stamp)
        if not isinstance(self.depth, np.ndarray) or self.depth.ndim != 2:
            raise ValueError("depth must be a 2-D array")
        if self.depth.dtype != np.uint16:
            raise ValueError(f"depth must be uint16 mm, got {self.depth.dtype}")
        if self.depth.size == 0:
            raise ValueError("depth is empty")
        if self.color_jpeg.dtype != np.uint8 or self.color_jpeg.ndim != 1:
            raise ValueError("color_jpeg must be a 1-D uint8 buffer")


# ---------------------------------------------------------------- teleoperation

@dataclass
class TeleopInput(Message):
    """One sample from a 6-DOF teleop device (e.g. STEM controllers) on ``teleop/input``."""

    stamp: float
    position: NDArray[np.float64]  # (3,) mm, commanded TCP position in the base frame
    rotation: NDArray[np.float64]  # (3,3) commanded TCP orientation
    preshape: float = 0.0  # rad
    flex: float = 0.0  # rad, requested finger flex (finger configuration f)
    close: bool = False  # button: close until contact pressure (teacher holds it)
    grasp: bool = False  # button: "this is the grasp": record the action now
    lift: bool = False  # button: lift and carry to the place point
    release: bool = False  # button: open the hand
    seq: int = 0
    # "throw this demonstration away" (the teacher marked it bad, or the device was unplugged
    # mid-demonstration): the arm stops and the demonstration is discarded with ``reason``
    discard: bool = False
    reason: str = ""

    def validate(self) -> None:
        _finite("stamp", self.stamp)
        Pose(self.position, self.rotation).validate()
        if not isinstance(self.reason, str) or len(self.reason) > 500:
            raise ValueError("reason must be a string of at most 500 characters")
