"""No-learning baselines and the teacher's own grasps, as policies the supervisor can run.

Every success figure of the study is printed beside these, scored on the same heads and poses
through the same supervisor (docs/experiment.md):

- ``centroid``: a rule an engineer writes without demonstrations' learning — grip on the major
  axis 0.18 of the length from the centroid toward the end the state calls the root (b), close
  across the major axis, the palm 5 mm into the top at b's height (the teacher's own habit),
  the fingers pre-curled by the teacher's clearance rule from b's width and height, one
  preshape and **one constant threshold** for every head;
- ``constant``: the learned policy's pose and gripper with **one constant threshold** for every
  head instead of the learned per-head thresholds (what the per-head half of the paper buys);
- ``teacher``: the simulated teacher's intended grasp read from the world's truth (an upper
  reference no policy can see: it knows the true root end, mass and stiffness).

The constant is the median of the consistent demonstrations' thresholds (what one would read
off the teaching data); :func:`best_constant` finds the best one on the teaching heads for the
sweep.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.core.geometry import top_grasp_rotation
from drivers.sim.hand import HandGeometry
from drivers.sim.teacher import PALM_OVER_TOP, SimTeacher
from drivers.sim.world import World
from policies.policy import SPT_FLOOR, GraspAction
from policies.representation import canonical_states

Array = NDArray[np.float64]
# share of the length from the centroid toward b at which the rule grips (the teacher's range
# is 0.14–0.24; 0.18 is its middle)
RULE_SHARE = 0.18


def _action(position: Array, rotation: Array, f: float, pre: float, spt: Array,
            ceiling: float) -> GraspAction:
    spt = np.clip(np.asarray(spt, float), SPT_FLOOR, ceiling)
    vec = np.concatenate([position, rotation[:, 2], rotation[:, 0], rotation[:, 1], [f, pre],
                          spt])
    return GraspAction(np.asarray(position, float).copy(), rotation, float(f), float(pre), spt,
                       vec)


@dataclass
class CentroidRule:
    """The centroid rule (module doc): state → grasp with no learning."""

    spt: float  # raw counts, the one threshold for every finger and head
    pre: float = 0.35  # rad, one preshape (the teacher's mid value)
    checksum: str = "baseline:centroid"
    geometry: HandGeometry = field(default_factory=HandGeometry)

    def act(self, state: Any, ceiling: float) -> GraspAction:
        s = canonical_states(np.asarray(state, float))[0][0]
        x, y, _, _, length, _, c, sn, h_b, w_b = s[:10]
        xy = np.array([x, y]) + RULE_SHARE * length * np.array([c, sn])
        g = self.geometry
        pz_want = h_b + PALM_OVER_TOP
        lean_w = np.arcsin(np.clip((w_b / 2 + 12.0 - g.knuckle_offset) / g.finger_length, -1, 1))
        lean_z = np.arccos(np.clip((pz_want - 15.0) / g.finger_length, -1.0, 1.0))
        f = float(np.clip(g.splay - max(lean_w, lean_z), 0.0, 1.2))
        pz = max(pz_want, 15.0 + g.finger_length * np.cos(g.splay - f))
        rot = np.asarray(top_grasp_rotation(float(np.arctan2(sn, c)) + np.pi / 2), float)
        return _action(np.array([xy[0], xy[1], pz]), rot, f, self.pre, np.full(3, self.spt),
                       ceiling)

    def state_score(self, state: Any) -> float:
        return 1.0


@dataclass
class ConstantThreshold:
    """The learned pose and gripper, one constant threshold (module doc)."""

    policy: Any  # policies.policy.Policy
    spt: float

    @property
    def checksum(self) -> str:
        return f"baseline:constant:{self.policy.checksum}"

    def act(self, state: Any, ceiling: float) -> GraspAction:
        a = self.policy.act(state, ceiling)
        return _action(a.position, a.rotation, a.f, a.pre, np.full(3, self.spt), ceiling)

    def state_score(self, state: Any) -> float:
        return float(self.policy.state_score(state))


@dataclass
class TeacherOracle:
    """The teacher's intended grasp from the world's truth (no jitter, never inconsistent)."""

    world: World
    checksum: str = "reference:teacher"

    def act(self, state: Any, ceiling: float) -> GraspAction:
        plan = SimTeacher().intended(self.world.truth)
        return _action(plan.position, plan.rotation, plan.f, plan.pre, plan.spt, ceiling)

    def state_score(self, state: Any) -> float:
        return 1.0


def median_threshold(actions: Array, labels: list[str]) -> float:
    """The median threshold of the consistent demonstrations (raw counts)."""
    a = np.asarray(actions, float)
    ok = np.array([lb == "consistent" for lb in labels], bool)
    return float(np.median(a[ok][:, 14:17] if ok.any() else a[:, 14:17]))


__all__ = [
    "RULE_SHARE",
    "CentroidRule",
    "ConstantThreshold",
    "TeacherOracle",
    "median_threshold",
]
