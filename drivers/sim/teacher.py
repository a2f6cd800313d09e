"""The simulated teacher's intentions: what grasp a skilled operator means to demonstrate on a
given lettuce, with hand jitter, and a labelled share of inconsistent demonstrations (paper
§IV-A: deviations in intention — wrong end, wrong orientation — or in execution — missed
position, bad grip). The teleop teaching command turns a :class:`TeacherPlan` into teleop
input; :func:`execute_plan` runs one directly on a :class:`World` for tests and benchmarks.

The intended policy (all from ground truth the teacher sees):
- position: on the major axis, 14–24 % of the length from the centre toward the root end
  (stiffer, nearer the centre of mass; the wider the head the nearer the narrower root), palm
  just over the top and high enough that the open fingertips clear the table;
- orientation: top-down, closing axis d2 across the body (θ + 90°, so d2 is a continuous
  function of the state's cos θ, sin θ);
- finger configuration f: pre-curled so the open fingertips land just outside the flanks;
- preshape: wider/longer heads get fingers 1 and 2 spread more (resists tipping);
- significant-pressure target: grows with weight and with stiffness at the grasp, and for a
  slippery head (its friction, felt by the teacher), kept below the head's bruise limit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from cellctl.core.geometry import top_grasp_rotation
from drivers.reflex.tactile import significant_pressure
from drivers.sim.hand import FLEX_MAX, HandGeometry
from drivers.sim.lettuce import LettucePose
from drivers.sim.world import Truth, World

Array = NDArray[np.float64]

LABELS = ("consistent", "wrong_end", "wrong_orientation", "missed_position", "bad_grip")
INCONSISTENT = LABELS[1:]
PALM_OVER_TOP = -5.0  # mm: the palm settles this far over the head's top (−: into the leaves)
SPT_BASE = 16.0  # raw counts: the lightest squeeze the teacher uses
SPT_PER_KG = 95.0  # raw counts per kg at root-side stiffness 3 counts/mm
SPT_MAX_SHARE = 0.8  # never squeeze past this share of the head's bruise limit (held
# pressure bruises above 0.85 of it: drivers/sim/config.py bruise_share)


@dataclass
class Jitter:
    position: float = 4.0  # mm σ of the hand's position error (teleop at the grasp)
    angle: float = 0.05  # rad σ of the closing-axis yaw
    tilt: float = 0.03  # rad σ of the approach axis away from vertical
    flex: float = 0.03  # rad σ on f
    preshape: float = 0.03  # rad σ on pre
    pressure: float = 0.06  # relative σ on the pressure target

    def __post_init__(self) -> None:
        for name in ("position", "angle", "tilt", "flex", "preshape", "pressure"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"teacher jitter {name} must be a number >= 0, got {v!r}")


@dataclass
class TeacherPlan:
    """One intended demonstration (the action the teacher means to execute)."""

    position: Array  # (3,) TCP at the grasp, mm
    rotation: Array  # (3,3) columns [d2 d3 d1]
    f: float  # rad, finger pre-curl before closing
    pre: float  # rad, preshape of fingers 1 and 2
    spt: Array  # (3,) significant-pressure target per finger, raw counts
    label: str = "consistent"
    detail: str = ""

    @property
    def consistent(self) -> bool:
        return self.label == "consistent"

    def action(self) -> Array:
        """The 17-vector in policies.columns.ACTION_COLUMNS order (intended, not measured)."""
        r = self.rotation
        return np.concatenate([self.position, r[:, 2], r[:, 0], r[:, 1],
                               [self.f, self.pre], self.spt]).astype(float)


def _yaw_rotation(yaw: float, tilt: Array) -> Array:
    r = top_grasp_rotation(yaw)
    if np.any(tilt):
        r = Rotation.from_rotvec([tilt[0], tilt[1], 0.0]).as_matrix() @ r
    return np.asarray(r, float)


@dataclass
class SimTeacher:
    seed: int = 0
    inconsistent_share: float = 0.06
    jitter: Jitter = field(default_factory=Jitter)
    # relative frequency of each inconsistency kind
    kinds: tuple[str, ...] = INCONSISTENT
    geometry: HandGeometry = field(default_factory=HandGeometry)

    def __post_init__(self) -> None:
        if not 0.0 <= self.inconsistent_share <= 1.0:
            raise ValueError(f"inconsistent_share must be in [0, 1], got "
                             f"{self.inconsistent_share}")
        bad = [k for k in self.kinds if k not in INCONSISTENT]
        if bad or not self.kinds:
            raise ValueError(f"kinds must be a non-empty subset of {INCONSISTENT}, got {bad}")
        if isinstance(self.jitter, dict):
            self.jitter = Jitter(**self.jitter)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x7EAC]))

    # ------------------------------------------------------------------ the intended policy

    def intended(self, truth: Truth, u_share: float | None = None, yaw_offset: float = 0.0
                 ) -> TeacherPlan:
        """The noise-free intended grasp at ``u_share`` of the length toward the root (default:
        the teacher's choice, further toward the narrower root for wide heads)."""
        lt = truth.lettuce
        if lt is None:
            raise ValueError("truth has no lettuce model")
        if u_share is None:
            u_share = 0.14 + 0.10 * float(np.clip((lt.width - 140.0) / 70.0, 0.0, 1.0))
        pose = LettucePose(float(truth.centre[0]), float(truth.centre[1]), truth.theta,
                           float(truth.centre[2]))
        ug = u_share * lt.length
        gp = pose.point_to_base(ug)
        hw = lt.half_width_at(ug)
        top = lt.top_at(ug)
        g = self.geometry
        # Open fingertips ~12 mm outside the flank, leaning out far enough that with the
        # palm just over the top they stay ≥ 15 mm above the table: f = splay − lean.
        pz_want = top + PALM_OVER_TOP
        lean_w = np.arcsin(np.clip((hw + 12.0 - g.knuckle_offset) / g.finger_length, -1, 1))
        lean_z = np.arccos(np.clip((pz_want - 15.0) / g.finger_length, -1.0, 1.0))
        f = float(np.clip(g.splay - max(lean_w, lean_z), 0.0, 1.2))
        pz = max(pz_want, 15.0 + g.finger_length * np.cos(g.splay - f))
        pre = float(np.clip(0.1 + 0.5 * (lt.length - 170.0) / 150.0, 0.0, 0.7))
        k = float(lt.stiffness_at(np.array([ug]))[0])
        # a slippery head needs a firmer squeeze for the same weight (the teacher feels it)
        spt = SPT_BASE + SPT_PER_KG * lt.mass * (k / 3.0) ** 0.3 / lt.friction_scale
        spt = float(np.clip(spt, 12.0, SPT_MAX_SHARE * lt.damage_limit))
        rot = top_grasp_rotation(truth.theta + np.pi / 2 + yaw_offset)
        return TeacherPlan(np.array([gp[0], gp[1], pz]), rot, f, pre, np.full(3, spt))

    # ------------------------------------------------------------------ one demonstration

    def plan(self, truth: Truth, label: str | None = None) -> TeacherPlan:
        """The teacher's plan for this scene: intended + jitter, or (with the configured share,
        or when ``label`` says so) a labelled inconsistency."""
        rng = self._rng
        if label is None:
            label = "consistent"
            if rng.random() < self.inconsistent_share:
                label = str(self.kinds[int(rng.integers(len(self.kinds)))])
        if label not in LABELS:
            raise ValueError(f"label must be one of {LABELS}, got {label!r}")
        j = self.jitter
        detail = ""
        u_share: float | None = None
        yaw_off = 0.0
        if label == "wrong_end":
            u_share = -float(rng.uniform(0.28, 0.38))  # over the spread leaves
            detail = f"grasp at {u_share:+.2f}·length (leaf end)"
        elif label == "wrong_orientation":
            yaw_off = float(rng.choice([-1.0, 1.0]) * np.pi / 2 + rng.normal(0, 0.15))
            detail = f"closing axis turned {np.degrees(yaw_off):+.0f}° (along the major axis)"
        plan = self.intended(truth, u_share, yaw_off)
        yaw = float(np.arctan2(plan.rotation[1, 0], plan.rotation[0, 0]))
        yaw += rng.normal(0, j.angle)
        plan.rotation = _yaw_rotation(yaw, rng.normal(0, j.tilt, 2))
        plan.position = plan.position + rng.normal(0, j.position, 3) * [1, 1, 0.5]
        plan.f = float(np.clip(plan.f + rng.normal(0, j.flex), 0.0, FLEX_MAX))
        plan.pre = float(np.clip(plan.pre + rng.normal(0, j.preshape), 0.0, 1.5))
        plan.spt = plan.spt * (1 + rng.normal(0, j.pressure, 3))
        if label == "missed_position":
            d2 = plan.rotation[:, 0]
            ang = rng.normal(0, 0.3)
            off = float(rng.uniform(55.0, 85.0)) * float(rng.choice([-1.0, 1.0]))
            c, s = np.cos(ang), np.sin(ang)
            vec = np.array([c * d2[0] - s * d2[1], s * d2[0] + c * d2[1], 0.0])
            plan.position = plan.position + off * vec
            detail = f"missed by {abs(off):.0f} mm across the head"
        elif label == "bad_grip":
            lt = truth.lettuce
            assert lt is not None
            if rng.random() < 0.5:
                plan.spt = np.full(3, float(rng.uniform(3.5, 6.0)))
                detail = "too light a squeeze"
            else:
                plan.spt = np.full(3, float(lt.damage_limit * rng.uniform(1.05, 1.25)))
                detail = "squeezed past the bruise limit"
        plan.spt = np.clip(plan.spt, 3.0, 126.0)
        plan.label, plan.detail = label, detail
        return plan


# ---------------------------------------------------------------------- direct execution

@dataclass
class Execution:
    truth: Truth  # after the cycle
    spt: Array  # (3,) significant pressure measured when the close stopped
    stop_reason: str  # threshold | ceiling | timeout | fault
    fault: str = ""
    t_end: float = 0.0

    @property
    def success(self) -> bool:
        return self.truth.success


def execute_plan(world: World, plan: TeacherPlan, t0: float | None = None,
                 speed: float = 1.0, final_speed: float = 0.3, ceiling: float = 120.0,
                 timeout: float = 4.0) -> Execution:
    """Run a plan on the world with explicit times (no clock waits): preshape and pre-curl,
    approach from 120 mm above, close until any finger's significant pressure reaches its
    target (slower once contact is seen, never past ``ceiling``), lift, carry, open."""
    t = world.clock.now() if t0 is None else t0
    period = world.period
    world.hand_position(np.full(3, plan.f), plan.pre, t)
    t += 0.8
    above = plan.position + np.array([0.0, 0.0, 120.0])
    for target, v in ((above, 600.0), (plan.position, 120.0)):
        m = world.move(target, plan.rotation, v, t)
        t = m.arrival
        if m.fault:
            return Execution(world.truth_at(t), np.zeros(3), "fault", m.fault, t)
    world.hand_velocity(np.full(3, speed), t)
    tick = int(np.ceil(t / period - 1e-9))
    slow = False
    reason, spt = "timeout", np.zeros(3)
    t_limit = t + timeout
    while tick * period <= t_limit:
        ts = tick * period
        s = world.hand_sample(ts, tick)
        spt = significant_pressure(s.pressure)
        if np.any(spt >= plan.spt):
            reason = "threshold"
        elif s.pressure.max() >= ceiling:
            reason = "ceiling"
        if reason != "timeout":
            world.hand_stop(ts)
            t = ts
            break
        if not slow and np.any(s.contact):
            world.hand_velocity(np.full(3, final_speed), ts)
            slow = True
        tick += 1
    else:
        world.hand_stop(tick * period)
        t = tick * period
        reason = "timeout"
    t += period
    place = np.asarray(world.cfg.place_point, float)
    for target, v in ((plan.position + np.array([0.0, 0.0, 180.0]), 250.0),
                      (place + np.array([0.0, 0.0, plan.position[2] + 150.0]), 600.0),
                      (place + np.array([0.0, 0.0, plan.position[2] + 100.0]), 250.0)):
        m = world.move(target, plan.rotation, v, t)
        t = m.arrival
        if m.fault:
            return Execution(world.truth_at(t), spt, reason, m.fault, t)
    world.hand_position(np.zeros(3), plan.pre, t)
    t += 0.8
    m = world.move(world.arm.home_position, world.arm.home_rotation, 600.0, t)
    t = m.arrival
    return Execution(world.truth_at(t), spt, reason, m.fault, t)
