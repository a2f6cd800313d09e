"""Speed of the learning half, as ratios against baselines measured in the same run.

1. Fused inference (eq. 5: one kernel per distinct γ against the union of support vectors, then
   17 dot products) vs scikit-learn ``SVR.predict`` on the same 17 models: one state and a batch.
2. Our grid search vs a naive per-output ``GridSearchCV`` over the same grid and the same grouped
   folds (on a smaller set so the baseline finishes): time ratio and whether each output's choice
   is the same or within 1 % of the naive validation loss. Also "shared kernels only" (no
   pruning, no cap) to show what each idea buys.
3. All of Algorithm 1 (filter + augmentation + grid search + fit + Table I comparison + artifact)
   on 525 demonstrations, and where the grid-search time went (per grid point).

Usage: ``.venv/bin/python bench/bench_policy.py [--demos 525] [--naive-demos 160] [--jobs 2]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
from sklearn.metrics import make_scorer
from sklearn.model_selection import GridSearchCV
from sklearn.svm import SVR

from policies.augment import AugmentOptions, augment
from policies.columns import ACTION_COLUMNS
from policies.consistency import Scaler
from policies.representation import canonical_actions
from policies.svr import GridOptions, eps_loss, from_sklearn, grid_search, grouped_folds
from policies.synthetic import make_demos, sample_states
from policies.train import TrainOptions, train


def _best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def bench_inference(report: dict, jobs: int) -> None:
    print("\n== 1. fused inference vs scikit-learn predict (17 outputs)")
    d, _ = make_demos(525, 0.08, seed=1)
    a = canonical_actions(d.states, d.actions)
    s, a, _ = augment(d.states, a, d.rows, AugmentOptions(), np.random.default_rng(0))
    ss, sa = Scaler.fit(s), Scaler.fit(a)
    x, y = ss.transform(s), sa.transform(a)
    hp = report["hyperparameters"]["per_output"]
    models = [SVR(C=hp[c]["C"], gamma=hp[c]["gamma"], epsilon=0.1).fit(x, y[:, k])
              for k, c in enumerate(ACTION_COLUMNS)]
    fused = from_sklearn(models, x.shape[1])
    n_sv = sum(len(m.support_) for m in models)
    print(f"   {len(x)} training rows, {n_sv} support vectors over 17 outputs, "
          f"{len(fused.support_vectors)} stored, {len(fused.groups)} distinct γ")
    q = ss.transform(sample_states(1000, np.random.default_rng(5)))

    def sk(z):
        return np.column_stack([m.predict(z) for m in models])

    err = float(np.max(np.abs(fused.predict(q) - sk(q))))
    one = q[:1]
    t_sk1 = _best_of(lambda: [sk(one) for _ in range(200)], 3) / 200
    t_fu1 = _best_of(lambda: [fused.predict(one) for _ in range(200)], 3) / 200
    t_skb = _best_of(lambda: sk(q), 3)
    t_fub = _best_of(lambda: fused.predict(q), 3)
    print(f"   max |fused − sklearn| = {err:.2e} (standardised units)")
    print(f"   one state : sklearn {t_sk1 * 1e6:8.1f} µs  fused {t_fu1 * 1e6:8.1f} µs  "
          f"ratio {t_sk1 / t_fu1:6.1f}x  (target ≥ 10x)")
    print(f"   1000 batch: sklearn {t_skb * 1e3:8.2f} ms  fused {t_fub * 1e3:8.2f} ms  "
          f"ratio {t_skb / t_fub:6.1f}x")


def bench_grid(n_demos: int, jobs: int) -> None:
    print(f"\n== 2. grid search vs naive per-output GridSearchCV ({n_demos} demos, augmented)")
    d, _ = make_demos(n_demos, 0.0, seed=2)
    a = canonical_actions(d.states, d.actions)
    rng = np.random.default_rng(0)
    idx = rng.permutation(n_demos)[: int(0.75 * n_demos)]
    s, a, g = augment(d.states[idx], a[idx], d.rows[idx], AugmentOptions(), rng)
    x, y = Scaler.fit(s).transform(s), Scaler.fit(a).transform(a)
    opt = GridOptions(n_jobs=jobs)
    folds = grouped_folds(g, opt.n_folds)
    print(f"   {len(x)} rows, grid {len(opt.c_grid)}×{len(opt.gamma_grid)}, {opt.n_folds} folds, "
          f"{jobs} jobs")
    t = time.perf_counter()
    ours = grid_search(x, y, g, opt)
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    grid_search(x, y, g, GridOptions(n_jobs=jobs, prune_after_rises=0, max_iter=None))
    t_shared = time.perf_counter() - t
    scorer = make_scorer(lambda yt, yp: eps_loss(yt, yp, opt.epsilon), greater_is_better=False)
    t = time.perf_counter()
    naive = []
    for k in range(y.shape[1]):
        gs = GridSearchCV(SVR(epsilon=opt.epsilon),
                          {"C": list(opt.c_grid), "gamma": list(opt.gamma_grid)},
                          scoring=scorer, cv=folds, n_jobs=jobs).fit(x, y[:, k])
        naive.append(gs)
    t_naive = time.perf_counter() - t
    same = within = 0
    worst = 0.0
    for k, gs in enumerate(naive):
        res = gs.cv_results_
        m = ((np.asarray(res["param_C"], float) == ours.best_c[k])
             & (np.asarray(res["param_gamma"], float) == ours.best_gamma[k]))
        ours_loss = -float(res["mean_test_score"][m][0])
        best = -gs.best_score_
        rel = ours_loss / best - 1.0 if best > 0 else 0.0
        worst = max(worst, rel)
        if (gs.best_params_["C"], gs.best_params_["gamma"]) == (ours.best_c[k],
                                                                 ours.best_gamma[k]):
            same += 1
        elif rel <= 0.01:
            within += 1
    print(f"   naive GridSearchCV       {t_naive:7.1f} s  ({len(naive) * 25 * opt.n_folds} fits)")
    print(f"   shared kernels only      {t_shared:7.1f} s  ratio {t_naive / t_shared:5.1f}x")
    print(f"   ours (+prune, cap, exact re-fit) {t_ours:7.1f} s  ratio {t_naive / t_ours:5.1f}x "
          f"(target ≥ 3x), {ours.n_fits} fits, {ours.n_refits} exact re-fits")
    print(f"   choices: {same}/17 identical, {within}/17 different but within 1 %, "
          f"worst naive-loss excess {worst * 100:.2f} %")


def bench_algorithm1(n_demos: int, jobs: int) -> dict:
    print(f"\n== 3. Algorithm 1 on {n_demos} demonstrations with augmentation ({jobs} jobs)")
    d, _ = make_demos(n_demos, 0.08, seed=1)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        report = train(d, os.path.join(tmp, "model"),
                       TrainOptions(grid=GridOptions(n_jobs=jobs)))
        total = time.perf_counter() - t
    tm = report["timings"]
    print(f"   total {total:.1f} s (target ≤ 60 s): filter {tm['filter_s']:.1f} s, grid search "
          f"{tm['grid_search_s']:.1f} s, train incl. fit {tm['train_s']:.1f} s, Table I "
          f"comparison {tm.get('compare_s', 0):.1f} s; {report['n_train_augmented']} rows, "
          f"{report['grid_search']['n_fits']} fits")
    print(f"   kept {report['n_kept']}/{report['n_demos']}")
    cells = np.asarray(report["grid_search"]["cell_seconds"])
    hp = report["hyperparameters"]
    print("   grid-search wall time per point (s), rows γ, columns C " + str(hp["c_grid"]))
    for g, row in zip(hp["gamma_grid"], cells, strict=True):
        print(f"     γ={g:<6}" + "".join(f"{v:7.2f}" for v in row))
    for name in ("consistent_only", "including_inconsistent"):
        t = report["table_i"][name]
        print(f"   R² {name:<24}" + "  ".join(
            f"{k} {v['r2_mean']:.3f}±{v['r2_std']:.3f}" for k, v in t["groups"].items()
            if v["r2_mean"] is not None)
            + f"  | Table I row {t['overall']['r2_mean']:.3f}±{t['overall']['r2_std']:.3f}"
            f", orientation error median {t['orientation_error_deg']['median']:.1f}°")
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demos", type=int, default=525)
    ap.add_argument("--naive-demos", type=int, default=160)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--skip-naive", action="store_true")
    args = ap.parse_args()
    report = bench_algorithm1(args.demos, args.jobs)
    bench_inference(report, args.jobs)
    if not args.skip_naive:
        bench_grid(args.naive_demos, args.jobs)


if __name__ == "__main__":
    main()
