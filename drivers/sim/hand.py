"""ReFlex-like hand: finger geometry (where the 27 TakkTile sensors are) and joint motion.

Fingers 1 and 2 (index 0, 1) sit on one side of the palm and rotate by the preshape angle about
the approach axis; finger 3 (index 2) is the fixed thumb opposite them. Each finger is modelled
as one rigid link pivoting at its knuckle (flex 0 = open, slightly splayed outward; flex grows
as it closes), with 5 proximal sensors at 17–49 mm and 4 distal at 88–112 mm from the knuckle.

Joint motion is event-driven: a command fixes (time, flex, velocity or target); the flex at a
later time is computed from it — no stepping loop. The motor drives each finger toward its free
flex (where the command alone would put it) and the body stops it: a finger's flex is the
largest one ≤ its free flex, reached from where it was without passing through the body, at
which its summed contact force is ≤ the motor's stall force (found by bisection on the forces
the world computes, with every finger where it is, so the head's slide between them counts).
That holds in every phase, not only while a finger closes: a ReFlex finger is back-drivable
through its tendon and motor, so a finger at rest or opening that the arm brings down onto a
head, or that a slide pushes on, gives way (opens) until its force is back at the stall. A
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
# passes of the give-way step: one finger opening moves the head's slide and so the others'
# force; a few passes settle it (each pass only opens fingers, so it cannot oscillate)
YIELD_PASSES = 4
# N: a finger stalled at the latest look that still presses within this of its stall is left
# there (the other fingers moving the head's slide shift it by less between two looks)
HOLD_TOL = 0.25
BISECT = 16  # halvings of a STALL_STEP bracket: 0.04 rad / 2¹⁶ < 1e-6 rad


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


# force(flex (3,), t) → summed contact force (N) of each finger (3,) with every finger at the
# given flex at time t (one geometry for all three: the head's slide depends on them all)
ForceFn = Callable[[Array, float], Array]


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
    # (key, time, flex of each finger then): where the fingers were at the latest look under
    # an unchanged static geometry, so a later look walks on from there, not from the command
    _memo: tuple[object, float, Array, NDArray[np.bool_]] | None = None

    def flex_at(self, t: float, force: ForceFn, static_key: object = None
                ) -> tuple[Array, Array]:
        """Flex of each finger at ``t`` and whether it is held at its stall by the body.

        Each finger starts where it was (its flex at the last command, or at the latest look
        while ``static_key`` — not None: the arm and head at rest under this key — is
        unchanged) or at its free flex if that is less (opening); a finger whose free flex is
        beyond its start walks on in small steps until its force reaches the stall; then any
        finger pressed past its stall (the arm moved it onto the head, a slide pushed on it)
        gives way to the largest flex at which its force is back at the stall.
        """
        free = np.array([j.free(t) for j in self.flex])
        q = np.array([j.q0 for j in self.flex])
        was = np.zeros(N_FINGERS, bool)  # stalled at the latest look under the same key
        key = (static_key, self.generation)
        memo = self._memo
        if static_key is not None and memo is not None and memo[0] == key and memo[1] <= t:
            q, was = memo[2].copy(), memo[3].copy()
        q = np.minimum(q, free)
        stalled = np.zeros(N_FINGERS, bool)
        stall = self.stall_force
        ahead = free > q + 1e-9
        # a finger that was stalled and still presses at its stall stays (one look at the
        # forces instead of a new search per look while the motor pushes on)
        f0 = force(q, t) if bool((ahead & was).any()) else None
        for k in range(N_FINGERS):
            if not ahead[k]:
                continue
            if f0 is not None and was[k] and f0[k] >= stall - HOLD_TOL:
                stalled[k] = True
                continue
            q[k], stalled[k] = self._advance(k, q, float(free[k]), t, force)
        for _ in range(YIELD_PASSES):
            over = np.flatnonzero(force(q, t) > stall)
            if over.size == 0:
                break
            for k in over.tolist():
                q[k] = self._give_way(k, q, t, force)
                stalled[k] = True
        if static_key is not None:
            self._memo = (key, t, q.copy(), stalled.copy())
        return q, stalled

    def _force_of(self, k: int, q: Array, qk: float, t: float, force: ForceFn) -> float:
        trial = q.copy()
        trial[k] = qk
        return float(force(trial, t)[k])

    def _advance(self, k: int, q: Array, q_free: float, t: float, force: ForceFn
                 ) -> tuple[float, bool]:
        """Finger ``k`` from ``q[k]`` toward ``q_free``: (flex, stalled). Walks the sweep in
        small steps so a finger cannot pass through the body between two evaluations, and
        bisects the step where the force reaches the stall."""
        start, stall = float(q[k]), self.stall_force
        prev = start
        for g in np.append(np.arange(start, q_free, STALL_STEP), q_free):
            if self._force_of(k, q, float(g), t, force) >= stall:
                lo, hi = prev, float(g)
                if lo == hi or self._force_of(k, q, lo, t, force) >= stall:
                    return lo, True
                for _ in range(BISECT):
                    mid = 0.5 * (lo + hi)
                    if self._force_of(k, q, mid, t, force) >= stall:
                        hi = mid
                    else:
                        lo = mid
                return lo, True
            prev = float(g)
        return q_free, False

    def _give_way(self, k: int, q: Array, t: float, force: ForceFn) -> float:
        """Largest flex ≤ ``q[k]`` at which finger ``k``'s force is ≤ the stall (the others
        where they are): the back-driven finger opens until the body's push is back at the
        motor's stall. At its open limit it can give no more (the arm is pressing the open
        hand onto the head)."""
        stall, lo_limit = self.stall_force, self.flex[k].lo
        hi = float(q[k])
        while True:
            lo = max(lo_limit, hi - STALL_STEP)
            if self._force_of(k, q, lo, t, force) <= stall:
                break
            if lo <= lo_limit:
                return lo_limit
            hi = lo
        for _ in range(BISECT):
            mid = 0.5 * (lo + hi)
            if self._force_of(k, q, mid, t, force) <= stall:
                lo = mid
            else:
                hi = mid
        return lo

    def preshape_at(self, t: float) -> float:
        return self.pre.free(t)

    def rebase(self, t: float, force: ForceFn, static_key: object = None) -> None:
        """Make ``t`` the new reference of every joint (keeps the motion, drops history)."""
        q, stalled = self.flex_at(t, force, static_key)
        self.generation += 1
        for k, j in enumerate(self.flex):
            # a finger stalled against the body is at rest; one still slowing down goes on
            j.v_from = 0.0 if stalled[k] else max(j.rate(t), j.velocity)
            j.t0, j.q0 = t, float(q[k])
        self.pre.q0, self.pre.t0 = self.pre.free(t), t

    def set_velocity(self, t: float, v: Array, force: ForceFn,
                     static_key: object = None) -> None:
        self.rebase(t, force, static_key)
        for k, j in enumerate(self.flex):
            j.velocity, j.target, j.decel = float(v[k]), None, self.deceleration
            if not 0.0 <= j.velocity < j.v_from:
                j.v_from = j.velocity  # speeding up or opening: at once (the stop matters)

    def set_position(self, t: float, flex: Array, preshape: float, force: ForceFn,
                     speed: float | None = None, static_key: object = None) -> None:
        self.rebase(t, force, static_key)
        sp = self.position_speed if speed is None else speed
        for k, j in enumerate(self.flex):
            j.target, j.speed, j.velocity = float(np.clip(flex[k], FLEX_MIN, FLEX_MAX)), sp, 0.0
            j.v_from = 0.0
        self.pre.target = float(np.clip(preshape, 0.0, PRESHAPE_MAX))
        self.pre.speed = sp

    def stop(self, t: float, force: ForceFn, static_key: object = None) -> None:
        self.set_velocity(t, np.zeros(N_FINGERS), force, static_key)
        self.pre.target, self.pre.velocity = None, 0.0

    def reset(self, t: float) -> None:
        self.generation += 1
        for j in self.flex:
            j.t0, j.q0, j.velocity, j.target, j.v_from = t, 0.0, 0.0, None, 0.0
        self.pre.t0, self.pre.q0, self.pre.velocity, self.pre.target = t, 0.0, 0.0, None

    def closing(self, t: float) -> bool:
        return any(j.closing(t) for j in self.flex)
