"""Where the bruise dose accrues, through the full supervisor (docs/experiment.md, "Where the
bruises came from").

Runs the centroid rule with one constant threshold (no learning, no model to train) on
``--heads`` unseen heads × ``--poses`` poses through ``cellctl run``'s embedded cell
(``cellctl.experiment.trials.run_trials``: the hand 50–100 ms late) and attributes every
increment of the world's bruise dose (``World.dose``: ∫(p − 0.85·limit)⁺dt) and the peak
pressure to the phase the world is in: ``close`` (on the table, fingers moving),
``hold_table`` (on the table, fingers at rest, before lift-off), ``held`` (lifted: lift,
carry, place), ``after`` (released). It also reads the true pressure when the bridge sends
its stop and at lift-off: how far the pressure ran on after the stop.

The reference is the sim world's own truth (its dose, its bruise verdict), not the bridge's
view. ``--lead`` sets the bridge's ``hand.node.threshold_lead`` (0 = the paper's stop in the
crossing sample; the embedded default is 0.75): run it twice to compare.

    .venv/bin/python bench/bench_bruise.py --heads 14 --poses 3 --lead 0     # ~2.5 min
    .venv/bin/python bench/bench_bruise.py --heads 14 --poses 3 --lead 0.75
"""

from __future__ import annotations

import argparse
import asyncio
import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

PHASES = ("close", "hold_table", "held", "after")


def instrument(world: Any, cur: dict[str, Any], done: list[dict[str, Any]]) -> None:
    """Wrap the world's look (``_update``), stop and new scene to fill ``cur`` per cycle."""
    from drivers.reflex.tactile import significant_pressure

    look, stop, new_scene = world._update, world.hand_stop, world.new_scene

    def update(t: float) -> Any:
        d0, b0, st = world.dose, world.bruised, world.state
        closing = world.joints.closing(t)
        p = look(t)
        ph = ("close" if closing else "hold_table") if st == "on_table" else (
            "held" if st == "held" else "after")
        cur["dose"][ph] += world.dose - d0
        mx = float(p.max()) if p.size else 0.0
        cur["peak"][ph] = max(cur["peak"][ph], mx)
        if world.bruised and not b0:
            cur["bruised_in"] = ph
        if world.state == "held" and "lift_max" not in cur:
            cur["lift_max"] = mx
            cur["lift_spt"] = [float(x) for x in significant_pressure(p)]
        return p

    def hand_stop(t: float | None = None, lag: float = 0.0) -> None:
        if world.state == "on_table" and "stop_max" not in cur:
            p = world.true_pressure(world._t(t))[0]
            cur["stop_max"] = float(p.max())
        stop(t, lag)

    def scene(*a: Any, **k: Any) -> Any:
        if cur.get("started"):
            done.append(_frozen(cur))
        cur.clear()
        cur.update(started=True, dose=defaultdict(float), peak=defaultdict(float))
        return new_scene(*a, **k)

    world._update, world.hand_stop, world.new_scene = update, hand_stop, scene


def _frozen(cur: dict[str, Any]) -> dict[str, Any]:
    out = dict(cur)
    out["dose"], out["peak"] = dict(cur["dose"]), dict(cur["peak"])
    out.pop("started", None)
    return out


async def measure(heads: int, poses: int, spt: float, lead: float) -> list[dict[str, Any]]:
    from cellctl.experiment.baselines import CentroidRule
    from cellctl.experiment.trials import Schedule, run_trials
    from cellctl.run import EMBEDDED_HAND
    from drivers.sim.world import World

    schedule = Schedule.make(heads, poses, World().cfg.pick_area, 0)
    cur: dict[str, Any] = {}
    done: list[dict[str, Any]] = []
    overrides = {"hand": {**EMBEDDED_HAND, "node": {"threshold_lead": lead}}}
    rows = await run_trials(CentroidRule(spt), schedule, overrides=overrides,
                            world_hook=lambda w: instrument(w, cur, done))
    done.append(_frozen(cur))
    cycles = done[-len(rows):]
    for r, c in zip(rows, cycles, strict=True):
        c.update(outcome=r.outcome, cause=r.cause, limit=r.damage_limit,
                 close=r.close_reason, bruised=r.bruised)
    return cycles


def report(cycles: list[dict[str, Any]], spt: float) -> list[str]:
    tot: dict[str, float] = defaultdict(float)
    for c in cycles:
        for k, v in c["dose"].items():
            tot[k] += v
    total = sum(tot.values())
    causes = Counter(c["cause"] for c in cycles)
    lines = [f"{len(cycles)} cycles: {causes.get('success', 0)} success, "
             f"{sum(c['bruised'] for c in cycles)} bruised; causes {dict(causes)}; "
             f"stops {dict(Counter(c['close'] for c in cycles))}",
             "bruise dose by phase (count·s): " + ", ".join(
                 f"{k} {tot.get(k, 0.0):.1f}" for k in PHASES)
             + (f"; held {100 * tot.get('held', 0.0) / total:.1f} % of {total:.1f}"
                if total > 0 else ""),
             "bruises crossed in: "
             f"{dict(Counter(c['bruised_in'] for c in cycles if 'bruised_in' in c))}"]
    ok = [c for c in cycles if "stop_max" in c and "lift_max" in c]
    if ok:
        rise = np.array([c["lift_max"] - c["stop_max"] for c in ok])
        lim = np.array([c["limit"] for c in ok])
        held = np.array([c["lift_max"] for c in ok])
        at_stop = np.array([c["stop_max"] for c in ok])
        lines.append(f"max sensor from the stop to lift-off ({len(ok)} closes): median "
                     f"{np.median(rise):.1f}, 90th percentile {np.percentile(rise, 90):.1f}, max "
                     f"{rise.max():.1f} counts; held over 0.85 of the bruise limit: "
                     f"{int((held > 0.85 * lim).sum())}, at the stop already: "
                     f"{int((at_stop > 0.85 * lim).sum())}")
    thr = [max(c["lift_spt"]) - spt for c in cycles
           if "lift_spt" in c and c["close"] == "threshold"]
    if thr:
        lines.append(f"threshold stops ({len(thr)}): held significant pressure − threshold "
                     f"median {np.median(thr):.1f} (min {min(thr):.1f}, max {max(thr):.1f})")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heads", type=int, default=14)
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--spt", type=float, default=56.8,
                    help="the constant threshold (the study's consistent-demonstration median)")
    ap.add_argument("--lead", type=float, default=0.75, help="hand.node.threshold_lead")
    ap.add_argument("--out", type=Path, help="also write every cycle's numbers as JSON")
    args = ap.parse_args()
    cycles = asyncio.run(measure(args.heads, args.poses, args.spt, args.lead))
    print(f"lead {args.lead}: " + "\n".join(report(cycles, args.spt)))
    if args.out is not None:
        args.out.write_text(json.dumps(cycles, default=float))


if __name__ == "__main__":
    main()
