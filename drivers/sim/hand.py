"""ReFlex-like hand: finger geometry (where the 27 TakkTile sensors are) and joint motion.

Fingers 1 and 2 (index 0, 1) sit on one side of the palm and rotate by the preshape angle about
the approach axis; finger 3 (index 2) is the fixed thumb opposite them. Each finger is modelled
as one rigid link pivoting at its knuckle (flex 0 = open, slightly splayed outward; flex grows
as it closes), with 5 proximal sensors at 17–49 mm and 4 distal at 88–112 mm from the knuckle.

Joint motion is event-driven: a command fixes (time, flex, velocity or target); the flex at a
later time is computed from it, and a finger stops advancing where its contact force reaches the
motor's stall force (found by bisection on the force the world computes) — no stepping loop. A
closing finger told to stop or slow down decelerates at ``deceleration`` rad/s² (travelling
v²/2a further), so the sim can come to rest as late as a real motor does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

N_FINGERS = 3
N_SENSORS = 9
FLEX_MIN = 0.0
FLEX_MAX = 2.8  # rad, ReFlex flex travel
PRESHAPE_MAX = 1.6  # rad
STALL_STEP = 0.04  # rad: sweep resolution of the stall search (< a sensor's width)


@dataclass(frozen=True)
class HandGeometry:
    # palm centre → each knuckle along the closing axis, mm (ReFlex palm ≈ 90 mm across)
    knuckle_offset: float = 45.0
    # fingers 1 and 2 sit this far either side of the closing axis, mm
    finger_spread: float = 25.0
    # knuckle → fingertip, mm
    finger_length: float = 120.0
    # outward tilt of an open finger, rad (flex 0 is splayed wide open, flex = splay points
    # straight down): lets the open hand reach around a wide, flat head
    splay: float = 1.2
    # sensor distances from the knuckle, mm: 5 proximal, 4 distal (ReFlex TakkTile layout)
    sensors: tuple[float, ...] = (17.0, 25.0, 33.0, 41.0, 49.0, 88.0, 96.0, 104.0, 112.0)

    def closing_dirs(self, rot: Array, preshape: float) -> Array:
        """(3, 3) horizontal closing direction of each finger in the base frame."""
        d2, d3 = rot[:, 0], rot[:, 1]
        c, s = np.cos(preshape), np.sin(preshape)
        return np.stack([-c * d2 - s * d3, -c * d2 + s * d3, d2])

    def knuckles(self, pos: Array, rot: Array) -> Array:
        d2, d3 = rot[:, 0], rot[:, 1]
        a, w = self.knuckle_offset, self.finger_spread
        return np.stack([pos + a * d2 + w * d3, pos + a * d2 - w * d3, pos - a * d2])

    def finger_dirs(self, rot: Array, flex: Array, preshape: float) -> Array:
        """(3, 3) unit direction knuckle → tip for each finger."""
        d1 = rot[:, 2]
        cl = self.closing_dirs(rot, preshape)
        ang = self.splay - np.asarray(flex, float)  # > 0 leans outward, < 0 inward
        return np.cos(ang)[:, None] * d1[None, :] - np.sin(ang)[:, None] * cl

    def sensor_points(self, pos: Array, rot: Array, flex: Array, preshape: float) -> Array:
        """(3, 9, 3) base-frame positions of the sensors."""
        k = self.knuckles(pos, rot)
        d = self.finger_dirs(rot, flex, preshape)
        r = np.asarray(self.sensors, float)
        return k[:, None, :] + r[None, :, None] * d[:, None, :]

    def tips(self, pos: Array, rot: Array, flex: Array, preshape: float) -> Array:
        return self.knuckles(pos, rot) + self.finger_length * self.finger_dirs(rot, flex,
                                                                                preshape)

    def finger_points(self, finger: int, pos: Array, rot: Array, flex: float,
                      preshape: float) -> Array:
        """(9, 3) sensor positions of one finger at a given flex (the stall search's inner
        loop: only that finger is computed)."""
        d1, d2, d3 = rot[:, 2], rot[:, 0], rot[:, 1]
        a, w = self.knuckle_offset, self.finger_spread
        c, s = np.cos(preshape), np.sin(preshape)
        if finger == 0:
            knuckle, closing = pos + a * d2 + w * d3, -c * d2 - s * d3
        elif finger == 1:
            knuckle, closing = pos + a * d2 - w * d3, -c * d2 + s * d3
        else:
            knuckle, closing = pos - a * d2, d2
        ang = self.splay - float(flex)
        direction = np.cos(ang) * d1 - np.sin(ang) * closing
        return knuckle[None, :] + np.asarray(self.sensors, float)[:, None] * direction[None, :]


@dataclass
class _Joint:
    t0: float = 0.0
    q0: float = 0.0
    velocity: float = 0.0  # rad/s; used when target is None
    target: float | None = None
    speed: float = 0.0  # rad/s toward target
    lo: float = FLEX_MIN
    hi: float = FLEX_MAX
    # rad/s at t0 while slowing down to ``velocity`` at ``decel`` rad/s² (a closing finger
    # told to stop or slow does not halt at once); equal to ``velocity`` when not ramping
    v_from: float = 0.0
    decel: float = math.inf

    def _ramp(self) -> float:
        """Seconds the slow-down from ``v_from`` to ``velocity`` lasts (0: none)."""
        if self.target is not None or self.v_from <= self.velocity or not math.isfinite(
                self.decel):
            return 0.0
        return (self.v_from - self.velocity) / self.decel

    def free(self, t: float) -> float:
        dt = max(0.0, t - self.t0)
        if self.target is None:
            ramp = self._ramp()
            if ramp <= 0.0:
                q = self.q0 + self.velocity * dt
            elif dt < ramp:
                q = self.q0 + self.v_from * dt - 0.5 * self.decel * dt * dt
            else:
                q = (self.q0 + 0.5 * (self.v_from + self.velocity) * ramp
                     + self.velocity * (dt - ramp))
        else:
            step = self.speed * dt
            q = self.q0 + float(np.clip(self.target - self.q0, -step, step))
        return float(np.clip(q, self.lo, self.hi))

    def rate(self, t: float) -> float:
        """Free velocity at ``t``, rad/s (what the motor is doing, the body aside)."""
        if self.target is not None:
            return 0.0
        ramp = self._ramp()
        dt = max(0.0, t - self.t0)
        return self.v_from - self.decel * dt if dt < ramp else self.velocity

    def closing(self, t: float) -> bool:
        if self.target is None:
            return self.rate(t) > 0 and self.free(t) < self.hi
        return self.free(t) < self.target - 1e-9


# force(finger, flex, t) → summed contact force of that finger, N
ForceFn = Callable[[int, float, float], float]


@dataclass
class HandJoints:
    stall_force: float = 30.0
    # rad/s for position targets: the ReFlex driver's default motor speed, 3.0 rad/s (max 3.5)
    # in RightHandRobotics/reflex-ros-pkg reflex/yaml/reflex_takktile.yaml, over its 1.42 motor
    # gear ratio (reflex_driver/yaml/motor_constants.yaml) = 2.1 rad/s at the finger
    position_speed: float = 2.0
    # rad/s²: a closing finger told to stop or slow down decelerates at this (inf = at once);
    # set by the sim hand backend from its config
    deceleration: float = math.inf
    flex: list[_Joint] = field(default_factory=lambda: [_Joint() for _ in range(N_FINGERS)])
    pre: _Joint = field(default_factory=lambda: _Joint(lo=0.0, hi=PRESHAPE_MAX))
    generation: int = 0  # bumped on every command (invalidates cached contact states)
    # per finger: (key, flex checked free of stall up to, stall flex or None)
    _memo: list[tuple[object, float, float | None]] = field(
        default_factory=lambda: [(None, 0.0, None) for _ in range(N_FINGERS)])

    def flex_at(self, t: float, force: ForceFn, static_key: object = None
                ) -> tuple[Array, Array]:
        """Flex of each finger at ``t`` and whether it is stalled against the body.

        ``static_key`` (not None) says the geometry the force depends on does not change with
        time under this key (arm at rest): then the sweep already checked is not walked again.
        """
        out = np.zeros(N_FINGERS)
        stalled = np.zeros(N_FINGERS, bool)
        for k, j in enumerate(self.flex):
            q = j.free(t)
            if q > j.q0 + 1e-9:
                start = j.q0
                memo = self._memo[k]
                key = (static_key, self.generation)
                if static_key is not None and memo[0] == key:
                    if memo[2] is not None and q >= memo[2]:
                        out[k], stalled[k] = memo[2], True
                        continue
                    start = max(j.q0, min(memo[1], q))
                # Walk the sweep in small steps so a finger cannot pass through the body
                # between two evaluations; bisect the step where the force reaches the stall.
                grid = np.append(np.arange(start, q, STALL_STEP), q)
                prev = start
                stall_q = None
                for g in grid:
                    if force(k, float(g), t) >= self.stall_force:
                        lo, hi = prev, float(g)
                        if force(k, lo, t) >= self.stall_force:
                            q = lo
                        else:
                            for _ in range(16):  # 0.04 rad / 2¹⁶ < 1e-6 rad
                                mid = 0.5 * (lo + hi)
                                if force(k, mid, t) >= self.stall_force:
                                    hi = mid
                                else:
                                    lo = mid
                            q = lo
                        stalled[k] = True
                        stall_q = q
                        break
                    prev = float(g)
                if static_key is not None:
                    self._memo[k] = (key, q, stall_q)
            out[k] = q
        return out, stalled

    def preshape_at(self, t: float) -> float:
        return self.pre.free(t)

    def rebase(self, t: float, force: ForceFn) -> None:
        """Make ``t`` the new reference of every joint (keeps the motion, drops history)."""
        q, stalled = self.flex_at(t, force)
        self.generation += 1
        for k, j in enumerate(self.flex):
            # a finger stalled against the body is at rest; one still slowing down goes on
            j.v_from = 0.0 if stalled[k] else max(j.rate(t), j.velocity)
            j.t0, j.q0 = t, float(q[k])
        self.pre.q0, self.pre.t0 = self.pre.free(t), t

    def set_velocity(self, t: float, v: Array, force: ForceFn) -> None:
        self.rebase(t, force)
        for k, j in enumerate(self.flex):
            j.velocity, j.target, j.decel = float(v[k]), None, self.deceleration
            if not 0.0 <= j.velocity < j.v_from:
                j.v_from = j.velocity  # speeding up or opening: at once (the stop matters)

    def set_position(self, t: float, flex: Array, preshape: float, force: ForceFn,
                     speed: float | None = None) -> None:
        self.rebase(t, force)
        sp = self.position_speed if speed is None else speed
        for k, j in enumerate(self.flex):
            j.target, j.speed, j.velocity = float(np.clip(flex[k], FLEX_MIN, FLEX_MAX)), sp, 0.0
            j.v_from = 0.0
        self.pre.target = float(np.clip(preshape, 0.0, PRESHAPE_MAX))
        self.pre.speed = sp

    def stop(self, t: float, force: ForceFn) -> None:
        self.set_velocity(t, np.zeros(N_FINGERS), force)
        self.pre.target, self.pre.velocity = None, 0.0

    def reset(self, t: float) -> None:
        self.generation += 1
        for j in self.flex:
            j.t0, j.q0, j.velocity, j.target, j.v_from = t, 0.0, 0.0, None, 0.0
        self.pre.t0, self.pre.q0, self.pre.velocity, self.pre.target = t, 0.0, 0.0, None

    def closing(self, t: float) -> bool:
        return any(j.closing(t) for j in self.flex)
