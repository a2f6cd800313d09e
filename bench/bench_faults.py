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

        # the interposer's own cost: clean cycles first (no rule on the path)
        clean = await soak(rig, args.clean, share=0.0, seed=args.seed)
        t_clean = time.monotonic()
        sub.undeclare()
        rep = await soak(rig, args.cycles, share=args.share, seed=args.seed,
                         progress=progress)
        assert rig.monitor is not None
        d_side = {s.seq: s.t for s in rig.monitor.hand if s.t <= t_clean}
        both = sorted(set(d_side) & set(seen_s))
        added = np.array([seen_s[q] - d_side[q] for q in both]) * 1e3
        gaps = np.diff(np.array([d_side[q] for q in sorted(d_side)])) * 1e3
        gaps = gaps[gaps > 0]
        base = None
        if args.baseline_cycles:
            base = await _baseline_soak(rig, args, progress)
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
    ok = not rep.unsafe and not rep.lost and not rep.errors
    if base is not None:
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


async def _baseline_soak(rig: Any, args: argparse.Namespace, progress: Any) -> Any:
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
                          progress=progress)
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
        return asyncio.run(main_async(args, Path(tmp) / "work", model))


if __name__ == "__main__":
    raise SystemExit(main())
