"""Embedded cell: how late the hand bridge handles its 40 Hz samples at each sim rate, how fast
sim time really runs, and the pressure ceiling read back from each run's recording.

Run: ``.venv/bin/python bench/bench_embedded.py [--rates 2 5 10 --cycles 6 --model DIR]``.

The sim world, the three driver nodes, the supervisor and the recorder share one event loop
in ``cellctl run``'s embedded default; at sim rate R the hand produces 40·R samples per wall
second. For every sample the bridge handles during a close, its age when handled (bridge clock
minus the sample's stamp, sim ms) is collected; the sim clock waits for the bridge
(drivers/sim/clock.py), so the age stays under 1.5 periods (37.5 ms) whatever the rate and the
host's load, and what a busy host costs shows as the sim rate achieved instead (asked vs
ran). Printed per rate: p50/p95/p99/max age, the share of samples more than two periods (50 ms)
late, the p95 as a ratio to the lowest rate's p95 measured in the same run (the baseline),
the sim rate achieved, and the recording's closes checked independently
(tests/cellctl/ceiling_check.py: peak raw value vs the ceiling, problems). Without ``--model``
a small policy is trained first from direct demonstrations (``cellctl.teach.direct``).

The learned policy's successes are printed beside a no-learning baseline run in the same
bench: the centroid rule with one constant threshold (``cellctl.experiment.baselines``) on
``--cycles`` scheduled unseen heads at the lowest rate (its own scenes: a few cycles say little
either way; ``cellctl experiment paper`` compares both on the same 70 scenes).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checker lives in tests/

import drivers.reflex.bridge as bridge_mod
from cellctl.core import log

AGES: list[float] = []
_step = bridge_mod.CloseRun.step


def _timed_step(self: Any, s: Any, now: float | None = None) -> int:
    if now is not None and self.phase in (bridge_mod.PRECURL, bridge_mod.CLOSING):
        AGES.append(now - float(s.stamp))
    return _step(self, s, now)


bridge_mod.CloseRun.step = _timed_step  # type: ignore[method-assign]


BASELINE_SPT = 56.8  # counts: the study's constant (the consistent demonstrations' median)


def train_small(out: Path) -> Path:
    from cellctl.core.clock import FakeClock
    from cellctl.teach.direct import direct_demos
    from drivers.sim.teacher import SimTeacher
    from drivers.sim.world import World
    from policies.train import TrainOptions, train

    gen = direct_demos(World.from_options({"seed": 3}, FakeClock()),
                       SimTeacher(seed=4, inconsistent_share=0.06), 80)
    train(gen.demos, out, TrainOptions(seed=0))
    return out


async def one_rate(model: Path, rate: float, cycles: int, data_dir: Path) -> dict[str, Any]:
    from cellctl.run import EmbeddedOptions, run_embedded

    AGES.clear()
    res = await run_embedded(EmbeddedOptions(cycles=cycles, rate=rate, model=model,
                                             data_dir=data_dir), echo=lambda _m: None)
    from tests.cellctl.ceiling_check import check_recordings

    a = np.array(AGES) * 1000.0
    st = res["status"]
    reps = [check_recordings(res["recordings"])]
    return {"rate": rate, "n": int(a.size), "p50": float(np.percentile(a, 50)),
            "p95": float(np.percentile(a, 95)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "late": float((a > 50.0).mean()),
            "ok": f"{st['successes']}/{st['cycle_count']}", "wall": res["wall_s"],
            "ran": res["sim_rate"], "closes": sum(len(r.closes) for r in reps),
            "peak": max(r.peak for r in reps), "problems": sum(len(r.problems) for r in reps)}


def baseline(rate: float, cycles: int) -> str:
    """The centroid rule (no learning) through the same embedded cell: successes/cycles."""
    from cellctl.experiment.baselines import CentroidRule
    from cellctl.experiment.trials import Schedule, run_trials, tally
    from drivers.sim.config import WorldConfig

    sched = Schedule.make(min(cycles, 14), 1 + (cycles - 1) // 14, WorldConfig().pick_area, 0)
    t = tally(asyncio.run(run_trials(CentroidRule(BASELINE_SPT), sched, rate=rate)))
    return f"{t['successes']}/{t['n']} ({t['bruised']} bruised)"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rates", type=float, nargs="+", default=[2.0, 5.0, 10.0])
    ap.add_argument("--cycles", type=int, default=6)
    ap.add_argument("--model", type=Path, default=None)
    args = ap.parse_args()
    log.configure(level="error")
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model or train_small(Path(tmp) / "model")
        rows = [asyncio.run(one_rate(model, r, args.cycles, Path(tmp) / f"r{r:g}"))
                for r in sorted(args.rates)]
        base_ok = baseline(rows[0]["rate"], args.cycles)
    base = rows[0]["p95"]
    print("bridge sample age during closes (sim ms); baseline = rate "
          f"{rows[0]['rate']:g} p95 {base:.1f} ms")
    for r in rows:
        print(f"rate {r['rate']:>4g}: n {r['n']:5d}  p50 {r['p50']:6.1f}  p95 {r['p95']:6.1f}"
              f"  p99 {r['p99']:6.1f}  max {r['max']:6.1f}  >50 ms {r['late']:6.1%}"
              f"  p95/baseline {r['p95'] / max(base, 1e-9):5.2f}  successes {r['ok']}"
              f"  wall {r['wall']:.0f} s  ran at {r['ran']:.1f}x  closes {r['closes']}: peak "
              f"raw {r['peak']:.0f} (ceiling 100), problems {r['problems']}")
    print(f"baseline, same run: centroid rule (no learning, threshold {BASELINE_SPT}) at rate "
          f"{rows[0]['rate']:g} on scheduled unseen heads (1 pose each up to 14): successes "
          f"{base_ok}")


if __name__ == "__main__":
    main()
