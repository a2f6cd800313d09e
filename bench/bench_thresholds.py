"""How much of the simulated teacher's intended pressure threshold can any policy learn?

The teacher's per-head threshold (``drivers.sim.teacher.SimTeacher.intended``) grows with the
head's mass, the stiffness at the grasp and its slipperiness, capped below its bruise limit.
Drawn over many heads from the bed's ranges, this prints the R² (5-fold cross-validated,
quadratic) of that intent from what the camera sees of a head (length, width, height, root rise
and narrowing: what the 12-dim state carries) against the same plus each property nobody sees,
and then what the paper's design can learn: a regression on the head's true visible shape
(better than any policy has: no feature noise) taught on 20 heads (the paper's teaching batch,
one intended threshold each, the teacher's 6 % jitter) and scored on 14 unseen heads (the
paper's test batch), and on more heads. The baseline each row is read against is the first
(what the camera sees, unlimited heads), measured in the same run.

    .venv/bin/python bench/bench_thresholds.py                         # the bed as shipped
    .venv/bin/python bench/bench_thresholds.py --friction-visible 0 --damage-visible 0
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim.config import LettuceRanges
from drivers.sim.lettuce import make_batch
from drivers.sim.teacher import SPT_BASE, SPT_MAX_SHARE, SPT_PER_KG, SimTeacher

Array = NDArray[np.float64]


def heads_table(n: int, ranges: LettuceRanges, seed: int) -> dict[str, Array]:
    """Per head: what the camera sees, what it does not, and the teacher's intent."""
    cols: dict[str, list[float]] = {k: [] for k in (
        "length", "width", "height", "rise", "narrowing", "friction", "limit", "density",
        "mass", "intent", "capped")}
    for lt in make_batch(n, seed, ranges):
        # the teacher's grasp point and threshold, as SimTeacher.intended computes them
        u_share = 0.14 + 0.10 * float(np.clip((lt.width - 140.0) / 70.0, 0.0, 1.0))
        k = float(lt.stiffness_at(np.array([u_share * lt.length]))[0])
        raw = SPT_BASE + SPT_PER_KG * lt.mass * (k / 3.0) ** 0.3 / lt.friction_scale
        cap = SPT_MAX_SHARE * lt.damage_limit
        for name, v in (("length", lt.length), ("width", lt.width), ("height", lt.height),
                        ("rise", lt.rise), ("narrowing", lt.narrowing),
                        ("friction", lt.friction_scale), ("limit", lt.damage_limit),
                        ("density", lt.density), ("mass", lt.mass),
                        ("intent", float(np.clip(raw, 12.0, cap))), ("capped", float(raw > cap))):
            cols[name].append(v)
    return {k: np.asarray(v, float) for k, v in cols.items()}


def cv_r2(x: Array, y: Array, degree: int = 2) -> float:
    from sklearn.linear_model import LinearRegression
    from sklearn.model_selection import cross_val_score
    from sklearn.preprocessing import PolynomialFeatures

    xp = PolynomialFeatures(degree).fit_transform(x)
    return float(cross_val_score(LinearRegression(), xp, y, cv=5, scoring="r2").mean())


def taught_r2(x: Array, y: Array, n_teach: int, n_test: int, reps: int, seed: int,
              jitter: float) -> tuple[float, float]:
    """Ridge on standardised features taught on ``n_teach`` heads (intent × (1 + jitter·N)),
    R² on ``n_test`` other heads; mean and sd over ``reps`` draws of the heads."""
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(reps):
        idx = rng.permutation(len(y))
        tr, te = idx[:n_teach], idx[n_teach:n_teach + n_test]
        m = make_pipeline(StandardScaler(), Ridge(alpha=1.0))
        m.fit(x[tr], y[tr] * (1.0 + rng.normal(0.0, jitter, len(tr))))
        p = m.predict(x[te])
        out.append(1.0 - float(((p - y[te]) ** 2).sum() / ((y[te] - y[te].mean()) ** 2).sum()))
    return float(np.mean(out)), float(np.std(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--heads", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--friction-visible", type=float, default=None)
    ap.add_argument("--damage-visible", type=float, default=None)
    ap.add_argument("--mass-visible", type=float, default=None)
    a = ap.parse_args()
    kw = {k: v for k, v in (("friction_visible", a.friction_visible),
                            ("damage_visible", a.damage_visible),
                            ("mass_visible", a.mass_visible)) if v is not None}
    ranges = LettuceRanges(**kw)  # type: ignore[arg-type]
    t = heads_table(a.heads, ranges, a.seed)
    y = t["intent"]
    print(f"bed: mass_visible {ranges.mass_visible}, friction_visible "
          f"{ranges.friction_visible}, damage_visible {ranges.damage_visible}; {a.heads} heads")
    print(f"intent: mean {y.mean():.1f} counts, sd {y.std():.1f}, {y.min():.0f}–{y.max():.0f}; "
          f"capped at {SPT_MAX_SHARE:g} of the bruise limit for {t['capped'].mean():.0%}")
    seen = np.c_[t["length"], t["width"], t["height"], t["rise"], t["narrowing"]]
    print("R² of the intent (5-fold, quadratic), from:")
    base = cv_r2(seen, y)
    print(f"  what the camera sees (length, width, height, root rise, narrowing): {base:.2f}"
          "  (baseline)")
    for name in ("friction", "limit", "density"):
        print(f"  ... + the head's true {name}: {cv_r2(np.c_[seen, t[name]], y):.2f}")
    every = np.c_[seen, t["friction"], t["limit"], t["density"]]
    print(f"  ... + all three: {cv_r2(every, y, 3):.2f}")
    jitter = SimTeacher().jitter.pressure
    print(f"taught on N heads (one intent each, {jitter:.0%} jitter), R² on unseen heads "
          "(ridge on the true visible shape; mean ± sd over draws):")
    for n_teach, n_test, reps in ((20, 14, 300), (20, 200, 100), (100, 200, 100),
                                  (500, 200, 50)):
        m, s = taught_r2(seen, y, n_teach, n_test, reps, a.seed, jitter)
        print(f"  {n_teach:4d} heads → {n_test:3d} unseen: {m:+.2f} ± {s:.2f}")
    m, s = taught_r2(every, y, 20, 14, 300, a.seed, jitter)
    print(f"    20 heads → 14 unseen, knowing every unseen property too: {m:+.2f} ± {s:.2f}")


if __name__ == "__main__":
    main()
