"""Sensitivity of the simulated test bed to its constants that no public figure pins down.

For each variant of ``[sim]`` (one constant moved at a time from the default), the unseen test
batch (14 heads × ``--poses`` poses, the same poses for every row) is grasped by direct
execution (``drivers.sim.teacher.execute_plan``: no supervisor, no bridge; fast) with

- the teacher's intended grasp (pose and per-head threshold from the world's truth), and
- the same pose with one constant threshold for every head, for several constants,

and prints the successes of each. The baseline is the default row measured in the same run;
what a reader should look for: whether the teacher's intent stays near 100 % (the bed is not
harsh for its own sake) and whether some single constant matches it (then per-head thresholds
are not tested). Run: ``.venv/bin/python bench/bench_testbed.py [--poses 3]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.core.clock import FakeClock
from drivers.sim.teacher import SimTeacher, execute_plan
from drivers.sim.world import World

CONSTANTS = (30.0, 45.0, 60.0, 75.0)
VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("default", {}),
    ("newton_per_count 0.04", {"tactile": {"newton_per_count": 0.04}}),
    ("newton_per_count 0.16", {"tactile": {"newton_per_count": 0.16}}),
    ("mass_visible 0.3", {"lettuce": {"mass_visible": 0.3}}),
    ("mass_visible 0.9", {"lettuce": {"mass_visible": 0.9}}),
    ("friction_scale 1–1 (none)", {"lettuce": {"friction_scale": [1.0, 1.0]}}),
    ("friction_scale 0.6–1.4", {"lettuce": {"friction_scale": [0.6, 1.4]}}),
    ("bruise_share 1 (instant only)", {"tactile": {"bruise_share": 1.0}}),
    ("bruise_dose 10", {"tactile": {"bruise_dose": 10.0}}),
    ("relax_share 0 (no carry slip)", {"tactile": {"relax_share": 0.0}}),
    ("relax_share 0.4", {"tactile": {"relax_share": 0.4}}),
    ("tip_give 0", {"tactile": {"tip_give": 0.0}}),
    ("root_rise 0.25–0.5 (old)", {"lettuce": {"root_rise": [0.25, 0.5]}}),
]


def score(options: dict[str, Any], poses: int) -> dict[str, int]:
    world = World.from_options({"seed": 0, **options}, FakeClock())
    world.use_batch("test")
    rng = np.random.default_rng(7)
    teacher = SimTeacher()
    out = {"intent": 0, **{f"{c:g}": 0 for c in CONSTANTS}, "n": 0}
    t = 0.0
    scenes = [(h, rng.uniform(-np.pi, np.pi), rng.uniform(440, 660), rng.uniform(-210, 110))
              for h in range(len(world.batch)) for _ in range(poses)]
    from drivers.sim.lettuce import LettucePose

    for h, yaw, x, y in scenes:
        out["n"] += 1
        for key in ("intent", *(f"{c:g}" for c in CONSTANTS)):
            truth = world.new_scene(h, t=t, pose=LettucePose(x, y, yaw))
            plan = teacher.intended(truth)
            if key != "intent":
                plan.spt = np.full(3, float(key))
            ex = execute_plan(world, plan, t0=t + 0.01)
            t = ex.t_end + 1.0
            out[key] += int(ex.success)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=3)
    args = ap.parse_args()
    base = None
    print(f"direct execution, unseen batch 14 heads × {args.poses} poses; successes of the "
          "teacher's intent and of its pose with one constant threshold")
    print(f"{'variant':32s} {'intent':>7s} " + " ".join(f"{'spt ' + f'{c:g}':>7s}"
                                                      for c in CONSTANTS) + "  best const/intent")
    for name, opts in VARIANTS:
        t0 = time.perf_counter()
        r = score(opts, args.poses)
        best = max(r[f"{c:g}"] for c in CONSTANTS)
        base = base or r
        print(f"{name:32s} {r['intent']:3d}/{r['n']:<3d} " + " ".join(
            f"{r[f'{c:g}']:7d}" for c in CONSTANTS)
              + f"  {best / max(r['intent'], 1):.2f}  ({time.perf_counter() - t0:.0f} s)",
              flush=True)


if __name__ == "__main__":
    main()
