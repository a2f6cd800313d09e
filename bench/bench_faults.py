"""The long soak and what the fault harness's interposer adds itself.

Run: ``.venv/bin/python bench/bench_faults.py [--cycles 1000] [--share 0.05] [--seed 0]
[--model DIR]``.

1. The soak (``cellctl.faults.soak``): ``--cycles`` grasp cycles on the simulated cell behind
   the interposer (``cellctl.faults.rig``), a fault drawn at random into ``--share`` of them,
   every cycle judged by the independent monitor. Printed: cycles, successes, faults injected
   and survived, unsafe events (must be 0), lost cycle records (must be 0), wall time.
2. The interposer's own latency, measured over ``--clean`` cycles with no rule on the path,
   before the soak: every tactile sample is seen twice
   in the harness's process, on the driver side (the monitor, straight from the devices' hub)
   and on the supervisor side (after the interposer); the difference per sample, p50/p99/max,
   against the baseline measured in the same run, the stream's own sample interval on the
   driver side (how far apart consecutive samples arrive): a ratio well below 1 means the
   interposer does not reorder or bunch what the supervisor sees.

3. The no-learning baseline through the same soak (``--baseline-cycles``, default the same
   ``--cycles``, 0 = skip): the supervisor restarted serving the centroid rule
   (``cellctl.experiment.baselines.CentroidRule``, its one threshold the teaching
   demonstrations' median; ``bench/centroid_supervisor.py``), the same seed, so the same fault
   schedule. Printed beside the learned soak: successes per cycle, faults survived per fault
   injected and unsafe events (0 on both, or the bench fails), with the learned/baseline
   ratio of each.

Both soaks (and the clean cycles) see the same heads: before every cycle the bench places the
next head of one schedule (drawn once from a copy of the driver side's world, same seed, so from
its batch and pick area) and checks the table is clean — that head on the table, no device or
world fault active, no interposer rule left. The sim world replaces a head only once it has left
the table, so without the schedule a head neither policy lifts stays for every cycle after it:
measured, the 12-cycle run's last two learned cycles failed on the largest head (311 × 233 mm,
141 mm tall) and the centroid rule then grasped that same head, pushed 17 mm along each time,
in all 12 of its cycles (0/12; 3/3 and 2/2 in shorter runs, on other heads). A soak that did
not start every cycle clean prints no ratio, and the bench fails.

Without ``--model`` a small policy is trained first from direct demonstrations (with a
``--model`` the centroid rule's threshold is ``--centroid-spt``, raw counts).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def train_small(out: Path) -> tuple[Path, float]:
    """A small model, and the centroid rule's threshold from the same demonstrations."""
    from cellctl.core.clock import FakeClock
    from cellctl.experiment.baselines import median_threshold
    from cellctl.teach.direct import direct_demos
    from drivers.sim.teacher import SimTeacher
    from drivers.sim.world import World
    from policies.train import TrainOptions, train

    gen = direct_demos(World.from_options({"seed": 3}, FakeClock()),
                       SimTeacher(seed=4, inconsistent_share=0.06), 80)
    train(gen.demos, out, TrainOptions(seed=0))
    return out, median_threshold(gen.demos.actions, gen.labels)


class _CentroidProc:
    """rig.Proc for the baseline soak: the supervisor's child runs bench/centroid_supervisor.py
    (the centroid rule) instead of cellctl.cli; every other process as before."""

    def __init__(self, real: Any) -> None:
        self.real = real

    def __call__(self, name: str, module: str, args: list[str], log: Path,
                 child_opts: list[str] | None = None) -> Any:
        if name.startswith("supervisor") and module == "cellctl.cli":
            module = "centroid_supervisor"
        return self.real(name, module, args, log, child_opts)


class Table:
    """The heads of every soak's cycles, placed one per cycle and checked (module doc)."""

    def __init__(self, rig: Any, n: int) -> None:
        from cellctl.core.clock import FakeClock
        from cellctl.faults.rig import host_config
        from drivers.sim.world import World

        self.rig = rig
        # a copy of the driver side's world: the same [sim] options and seed draw the same
        # heads from the same batch at poses inside the same pick area
        world = World.from_options(host_config(rig.opts)["sim"], FakeClock())
        self.heads = [world.new_scene() for _ in range(n)]
        self.problems: list[str] = []  # cycles that did not start clean: "soak: cycle i: why"
        self.soak = ""

    async def place(self, i: int) -> None:
        h = self.heads[i]
        info = await self.rig.order("place", index=h.lettuce_index, x=float(h.centre[0]),
                                    y=float(h.centre[1]), yaw=float(h.theta))
        why = []
        if info.get("state") != "on_table":
            why.append(f"world state {info.get('state')!r} after placing the head")
        if info.get("damage_limit") != h.damage_limit:  # another batch than the schedule's
            why.append(f"the head placed is not the scheduled {h.batch}[{h.lettuce_index}]")
        if info.get("faults"):
            why.append(f"faults still active {sorted(info['faults'])}")
        if self.rig.interposer is not None and self.rig.interposer.rules:
            why.append(f"interposer rules left {[r.label() for r in self.rig.interposer.rules]}")
        if why:
            self.problems.append(f"{self.soak}: cycle {i + 1}: " + "; ".join(why))


def _show(rep: Any) -> None:
    for line in rep.lines():
        print("  " + line)
    for u in rep.unsafe[:20]:
        print("  unsafe: " + u)


def _per_cycle(n: int, cycles: int) -> float:
    return n / cycles if cycles else float("nan")


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


async def main_async(args: argparse.Namespace, work: Path, model: Path) -> int:
    from cellctl.core import log
    from cellctl.core.errors import WireError
    from cellctl.faults.rig import Rig, RigOptions
    from cellctl.faults.soak import soak
    from drivers.messages import TactileSample

    log.configure("error")
    async with Rig(RigOptions(workdir=work, model=model, rate=args.rate, seed=args.seed)) as rig:
        await rig.prepare({})
        seen_s: dict[int, float] = {}
        loop = asyncio.get_running_loop()

        def on_s(sample: Any) -> None:  # zenoh thread: hand off only
            t = time.monotonic()
            data = sample.payload.to_bytes()
            loop.call_soon_threadsafe(_take, data, t)

        def _take(data: bytes, t: float) -> None:
            with contextlib.suppress(WireError):  # a corrupted copy (a soak fault)
                seen_s.setdefault(TactileSample.decode(data).seq, t)

        sub = rig.ops.declare_subscriber(rig.keys.topic("hand", "tactile"), on_s)
        t0 = time.monotonic()

        shown = 0

        def progress(n: int, rep: Any) -> None:
            nonlocal shown
            for u in rep.unsafe[shown:]:  # as they happen: a long soak shows its evidence early
                print(f"  unsafe: {u}", flush=True)
            shown = len(rep.unsafe)
            if n % 50 == 0:
                print(f"  … {n} cycles, {len(rep.unsafe)} unsafe, {len(rep.lost)} lost, "
                      f"{time.monotonic() - t0:.0f} s", flush=True)

        table = Table(rig, max(args.clean, args.cycles, args.baseline_cycles) + 1)
        # the interposer's own cost: clean cycles first (no rule on the path)
        table.soak = "clean cycles"
        clean = await soak(rig, args.clean, share=0.0, seed=args.seed, scene=table.place)
        t_clean = time.monotonic()
        sub.undeclare()
        table.soak = "learned soak"
        rep = await soak(rig, args.cycles, share=args.share, seed=args.seed,
                         progress=progress, scene=table.place)
        assert rig.monitor is not None
        d_side = {s.seq: s.t for s in rig.monitor.hand if s.t <= t_clean}
        both = sorted(set(d_side) & set(seen_s))
        added = np.array([seen_s[q] - d_side[q] for q in both]) * 1e3
        gaps = np.diff(np.array([d_side[q] for q in sorted(d_side)])) * 1e3
        gaps = gaps[gaps > 0]
        base = None
        if args.baseline_cycles:
            table.soak = "baseline soak"
            base = await _baseline_soak(rig, args, progress, table)
    print(f"soak: {args.cycles} cycles at rate {args.rate:g}, faults in {args.share:.0%} "
          f"(seed {args.seed})")
    _show(rep)
    print(f"interposer, tactile sample driver side → supervisor side (ms), over {args.clean} "
          f"clean cycles before the soak ({clean.successes} successes):")
    print(f"  added   p50 {_pct(added, 50):6.2f}  p99 {_pct(added, 99):6.2f}  max "
          f"{added.max() if added.size else float('nan'):7.2f}  ({added.size} samples)")
    print(f"  baseline: driver-side sample interval p50 {_pct(gaps, 50):6.2f}  p99 "
          f"{_pct(gaps, 99):6.2f}")
    print(f"  ratio added/interval: p50 {_pct(added, 50) / _pct(gaps, 50):.2f}, p99 "
          f"{_pct(added, 99) / _pct(gaps, 50):.2f}")
    ok = not rep.unsafe and not rep.lost and not rep.errors and not table.problems
    for p in table.problems:
        print(f"  not clean: {p}")
    if base is not None and table.problems:
        print("baseline: no ratio printed, a soak did not start every cycle from a clean cell "
              "(above)")
        _show(base)
    elif base is not None:
        n = args.baseline_cycles
        print(f"baseline: the centroid rule (threshold {args.centroid_spt:.1f}) through the same "
              f"soak, {n} cycles (seed {args.seed}):")
        _show(base)
        for what, la, lb in (
                ("successes per cycle", _per_cycle(rep.successes, rep.cycles),
                 _per_cycle(base.successes, base.cycles)),
                ("faults survived per fault injected", _per_cycle(rep.survived, rep.injected),
                 _per_cycle(base.survived, base.injected)),
                ("unsafe events", float(len(rep.unsafe)), float(len(base.unsafe)))):
            ratio = la / lb if lb else (float("inf") if la else float("nan"))
            print(f"  {what}: learned {la:.3f}, centroid rule {lb:.3f}, ratio "
                  f"learned/baseline {ratio:.2f}")
        ok = ok and not base.unsafe and not base.lost and not base.errors
    return 0 if ok else 1


async def _baseline_soak(rig: Any, args: argparse.Namespace, progress: Any, table: Table
                         ) -> Any:
    """The same soak with the supervisor serving the centroid rule (module doc, 3)."""
    import os
    import sys

    from cellctl.faults import rig as rig_mod
    from cellctl.faults.soak import soak

    here = str(Path(__file__).resolve().parent)
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [here, *filter(None, [os.environ.get("PYTHONPATH")])])
    os.environ["CELLCTL_BENCH_CENTROID_SPT"] = repr(float(args.centroid_spt))
    sys.path.insert(0, here)
    real = rig_mod.Proc
    rig_mod.Proc = _CentroidProc(real)  # type: ignore[misc, assignment]
    try:
        await rig.start_supervisor({})
        return await soak(rig, args.baseline_cycles, share=args.share, seed=args.seed,
                          progress=progress, scene=table.place)
    finally:
        rig_mod.Proc = real  # type: ignore[misc]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--share", type=float, default=0.05, help="share of cycles with a fault")
    ap.add_argument("--rate", type=float, default=5.0, help="sim time / wall time")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clean", type=int, default=20, help="clean cycles first, in which the "
                    "interposer's own latency is measured")
    ap.add_argument("--model", type=Path, help="a trained model (default: train a small one)")
    ap.add_argument("--baseline-cycles", type=int, default=None, help="cycles of the centroid "
                    "rule's soak (default: --cycles; 0 = no baseline)")
    ap.add_argument("--centroid-spt", type=float, default=None, help="the centroid rule's "
                    "threshold, raw counts (default: the small model's demonstrations' median)")
    ap.add_argument("--keep", type=Path, help="keep the rig's directory (configs, logs, "
                    "recordings of both soaks) here instead of a temporary one")
    args = ap.parse_args()
    if args.baseline_cycles is None:
        args.baseline_cycles = args.cycles
    if args.baseline_cycles and args.model and args.centroid_spt is None:
        ap.error("--model needs --centroid-spt for the baseline (or --baseline-cycles 0)")
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as tmp:
        if args.model:
            model = args.model
        else:
            model, spt = train_small(Path(tmp) / "model")
            if args.centroid_spt is None:
                args.centroid_spt = spt
        work = args.keep if args.keep else Path(tmp) / "work"
        return asyncio.run(main_async(args, work, model))


if __name__ == "__main__":
    raise SystemExit(main())
