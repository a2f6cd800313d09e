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

Without ``--model`` a small policy is trained first from direct demonstrations.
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
    print(f"soak: {args.cycles} cycles at rate {args.rate:g}, faults in {args.share:.0%} "
          f"(seed {args.seed})")
    for line in rep.lines():
        print("  " + line)
    for u in rep.unsafe[:20]:
        print("  unsafe: " + u)
    print(f"interposer, tactile sample driver side → supervisor side (ms), over {args.clean} "
          f"clean cycles before the soak ({clean.successes} successes):")
    print(f"  added   p50 {_pct(added, 50):6.2f}  p99 {_pct(added, 99):6.2f}  max "
          f"{added.max() if added.size else float('nan'):7.2f}  ({added.size} samples)")
    print(f"  baseline: driver-side sample interval p50 {_pct(gaps, 50):6.2f}  p99 "
          f"{_pct(gaps, 99):6.2f}")
    print(f"  ratio added/interval: p50 {_pct(added, 50) / _pct(gaps, 50):.2f}, p99 "
          f"{_pct(added, 99) / _pct(gaps, 50):.2f}")
    ok = not rep.unsafe and not rep.lost and not rep.errors
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--share", type=float, default=0.05, help="share of cycles with a fault")
    ap.add_argument("--rate", type=float, default=5.0, help="sim time / wall time")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clean", type=int, default=20, help="clean cycles first, in which the "
                    "interposer's own latency is measured")
    ap.add_argument("--model", type=Path, help="a trained model (default: train a small one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as tmp:
        model = args.model or train_small(Path(tmp) / "model")
        return asyncio.run(main_async(args, Path(tmp) / "work", model))


if __name__ == "__main__":
    raise SystemExit(main())
