"""Wall time of one simulated grasp cycle: this tree's sim world against a reference revision's,
in one process (the same machine load for both).

A cycle is the teacher's intended grasp of a test-batch head at a seeded pose, driven with
explicit times and looked at every 25 ms tick as the hand node does, through approach, close
(to the head's threshold), lift, carry, place, open and retreat. The reference is the
``drivers/`` tree of ``--ref`` (default ``main``) extracted from git into a temporary directory
under another package name, so both worlds run the same driver code in the same process; the
two are interleaved cycle by cycle. Printed: ms per cycle for each, the ratio this/ref, and
the two worlds' outcomes side by side (the physics changed, so they may differ).

Run: ``.venv/bin/python bench/bench_sim_cycle.py [--ref main] [--cycles 14]``.
"""

from __future__ import annotations

import argparse
import importlib
import io
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cellctl.core.clock import FakeClock  # noqa: E402
from drivers.reflex.tactile import significant_pressure  # noqa: E402

UP = np.array([0.0, 0.0, 1.0])


def load_ref(ref: str, into: Path) -> Any:
    """The ``drivers`` package of ``ref`` as ``drivers_ref`` (its imports renamed)."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "drivers"], check=True,
                         capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(into, filter="data")
    (into / "drivers").rename(into / "drivers_ref")
    for py in (into / "drivers_ref").rglob("*.py"):
        py.write_text(re.sub(r"\bdrivers\.", "drivers_ref.", py.read_text()))
    sys.path.insert(0, str(into))
    return importlib.import_module


def cycle(mods: dict[str, Any], i: int) -> tuple[float, str, float]:
    """One cycle on the world of ``mods``: (wall s, outcome, true peak counts)."""
    world_mod, cfg_mod, teacher_mod, lettuce_mod = (mods[k] for k in
                                                    ("world", "config", "teacher", "lettuce"))
    rng = np.random.default_rng([i, 0xBE7C])
    w = world_mod.World(cfg_mod.WorldConfig(seed=0), FakeClock())
    w.use_batch("test")
    x0, x1, y0, y1 = w.cfg.pick_area
    pose = lettuce_mod.LettucePose(float(rng.uniform(x0 + 120, x1 - 120)),
                                   float(rng.uniform(y0 + 120, y1 - 120)),
                                   float(rng.uniform(-np.pi, np.pi)))
    plan = teacher_mod.SimTeacher(seed=1, inconsistent_share=0.0).intended(
        w.new_scene(i % len(w.batch), t=0.0, pose=pose))
    start = time.perf_counter()
    tick = 0

    def until(t_end: float) -> float:
        nonlocal tick
        while tick * w.period <= t_end:
            w.hand_sample(tick * w.period, tick)
            tick += 1
        return tick * w.period

    r = plan.rotation
    w.hand_position(np.full(3, plan.f), plan.pre, 0.0)
    tick = 32
    t = until(w.move(plan.position + 120.0 * UP, r, 600.0, 0.8).arrival)
    t = until(w.move(plan.position, r, 80.0, t).arrival)
    w.hand_velocity(np.full(3, 1.0), t)
    while tick * w.period <= t + 4.0:
        s = w.hand_sample(tick * w.period, tick)
        tick += 1
        if np.any(significant_pressure(s.pressure) >= plan.spt):
            break
    t = tick * w.period
    w.hand_stop(t, lag=0.075)
    place = np.asarray(w.cfg.place_point, float)
    z = float(plan.position[2])
    for target, v in ((plan.position + 150.0 * UP, 80.0), (place + (z + 150.0) * UP, 400.0),
                      (place + (z + 30.0) * UP, 80.0)):
        t = until(w.move(target, r, v, t).arrival)
    w.hand_position(np.zeros(3), plan.pre, t, lag=0.075)
    t = until(t + 0.6)
    until(w.move(place + (z + 200.0) * UP, r, 200.0, t).arrival)
    wall = time.perf_counter() - start
    tr = w.truth_at(tick * w.period)
    outcome = "bruised" if tr.bruised else ("slipped" if tr.slipped else tr.state)
    return wall, outcome, float(tr.peak_pressure)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="main")
    ap.add_argument("--cycles", type=int, default=14)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-sim-cycle-") as tmp:
        imp = load_ref(a.ref, Path(tmp))
        names = ("world", "config", "teacher", "lettuce")
        this = {k: importlib.import_module(f"drivers.sim.{k}") for k in names}
        ref = {k: imp(f"drivers_ref.sim.{k}") for k in names}
        cycle(this, 0), cycle(ref, 0)  # warm-up (imports, caches)
        rows = []
        for i in range(a.cycles):
            rows.append((cycle(this, i), cycle(ref, i)))
    t_this = np.array([r[0][0] for r in rows])
    t_ref = np.array([r[1][0] for r in rows])
    print(f"{a.cycles} cycles, interleaved: this tree {1e3 * t_this.mean():.0f} ms/cycle "
          f"(median {1e3 * np.median(t_this):.0f}), {a.ref} {1e3 * t_ref.mean():.0f} ms/cycle "
          f"(median {1e3 * np.median(t_ref):.0f}); ratio this/{a.ref} "
          f"{t_this.sum() / t_ref.sum():.2f}")
    print(f"{'cycle':>5}  {'this: outcome, peak':<26} {a.ref + ': outcome, peak':<26}")
    for i, ((_, o1, p1), (_, o2, p2)) in enumerate(rows):
        print(f"{i:>5}  {o1:<12} {p1:>8.1f}      {o2:<12} {p2:>8.1f}")


if __name__ == "__main__":
    main()
