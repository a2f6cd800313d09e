"""Algorithm 1: consistent demonstrations (eq. 3) → ε-SVR policy (eq. 4–5) → model artifact.

Order of work, and why:

1. validate the set; turn every state so that b is the root end (root cue) and map every action
   to its canonical orientation (``policies.representation``);
2. seeded 75 % / 25 % split by demonstration (paper §V-B);
3. the consistency filter over *all* demonstrations (it is unsupervised, and ``rejected`` must name
   CSV rows); its state-space SVM g_S goes into the artifact to score live states;
4. augmentation of the training split only (copies keep their demonstration id);
5. grouped-CV grid search and fit, on the consistent training demonstrations;
6. Table I: the same hyper-parameters fitted on the whole training split (consistent and
   inconsistent), both models scored by R² on the validation demonstrations the filter judged
   consistent (the only targets that are the teacher's intention; on real data there are no
   labels). Re-using the hyper-parameters keeps the comparison within the time budget and isolates
   the effect of the data;
7. the artifact, written atomically (a failed run leaves any previous model untouched).

The artifact's policy is the one trained on the training split, i.e. the one the report validates.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import sklearn
from numpy.typing import NDArray

from cellctl.core import __version__
from cellctl.core.errors import DataError, PolicyError
from cellctl.core.geometry import rotation_angle_between, rotation_from_d
from policies import artifact
from policies.augment import AugmentOptions, augment
from policies.columns import ACTION_COLUMNS, ACTION_GROUPS, STATE_COLUMNS, STATE_GEOMETRY
from policies.consistency import (
    KEPT_INLIER,
    FilterOptions,
    OneClassModel,
    Scaler,
    consistency_filter,
    fit_one_class,
)
from policies.dataset import Demonstrations, check_demos
from policies.representation import ROOT_CUE, canonical_actions, canonical_states
from policies.svr import (
    FittedSVR,
    GridOptions,
    GridResult,
    fit,
    fit_approx,
    grid_search,
    grouped_subsample,
)

Array = NDArray[np.float64]
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class TrainOptions:
    # Apply the consistency filter, eq. (3) (CLI --no-filter turns it off).
    use_filter: bool = True
    # ν_D, ν_S, representation and γ search of the filter.
    filter: FilterOptions = field(default_factory=FilterOptions)
    # Augmentation of the training split (§V-B).
    augment: AugmentOptions = field(default_factory=AugmentOptions)
    # SVR grid search.
    grid: GridOptions = field(default_factory=GridOptions)
    # Share of demonstrations held out for validation (paper: 25 %).
    validation_share: float = 0.25
    # Seed of the split, the augmentation and the filter's folds.
    seed: int = 0
    # Also train on consistent + inconsistent demonstrations for the report's Table I.
    compare_inconsistent: bool = True

    def __post_init__(self) -> None:
        if not 0.05 <= self.validation_share <= 0.5:
            raise ValueError("TrainOptions.validation_share must be in [0.05, 0.5]")
        if self.seed < 0:
            raise ValueError("TrainOptions.seed must be >= 0")

    def min_demos(self) -> int:
        """Fewest demonstrations that fill the folds after the split and the filter."""
        need_train = 2 * self.grid.n_folds  # ≥ 2 demonstrations per fold
        return int(np.ceil(need_train / ((1.0 - self.validation_share) * 0.8))) + 2


def _r2_columns(y_true: Array, y_pred: Array) -> list[float | None]:
    out: list[float | None] = []
    for k in range(y_true.shape[1]):
        var = float(np.var(y_true[:, k]))
        if len(y_true) < 2 or var <= 1e-12 * max(1.0, float(np.mean(y_true[:, k]) ** 2)):
            out.append(None)  # R² undefined for a constant target
            continue
        out.append(1.0 - float(np.mean((y_true[:, k] - y_pred[:, k]) ** 2)) / var)
    return out


def r2_table(y_true: Array, y_pred: Array) -> dict[str, Any]:
    """R² mean/std per action group (Table I) plus per column; undefined columns skipped."""
    cols = _r2_columns(y_true, y_pred)
    by_name = dict(zip(ACTION_COLUMNS, cols, strict=True))
    groups: dict[str, Any] = {}
    for g, names in ACTION_GROUPS.items():
        vals = [v for n in names if (v := by_name[n]) is not None]
        groups[g] = {"r2_mean": float(np.mean(vals)) if vals else None,
                     "r2_std": float(np.std(vals)) if vals else None, "n_columns": len(vals)}
    # the paper's Table I row: one mean/std over position, orientation and pressure columns
    paper = [v for g in ("position", "orientation", "pressure") for n in ACTION_GROUPS[g]
             if (v := by_name[n]) is not None]
    overall = {"r2_mean": float(np.mean(paper)) if paper else None,
               "r2_std": float(np.std(paper)) if paper else None, "n_columns": len(paper)}
    # R² of near-constant jitter columns (d1_x, d1_y, d2_z, ...) is noise; the rebuilt grasp's
    # angular error says what orientation accuracy means for the cell
    ang = [rotation_angle_between(rotation_from_d(t[3:6], t[6:9], t[9:12]),
                                  rotation_from_d(p[3:6], p[6:9], p[9:12]))
           for t, p in zip(y_true, y_pred, strict=True)]
    err = np.degrees(np.asarray(ang)) if ang else np.zeros(1)
    return {"groups": groups, "overall": overall, "columns": by_name,
            "orientation_error_deg": {"median": float(np.median(err)),
                                      "p90": float(np.percentile(err, 90))},
            "position_error_mm": {"median": float(np.median(np.linalg.norm(
                y_true[:, 0:3] - y_pred[:, 0:3], axis=1))) if len(y_true) else 0.0}}


@dataclass
class FittedPolicy:
    svr: FittedSVR
    state_scaler: Scaler
    action_scaler: Scaler
    grid: GridResult | None
    n_rows: int
    solver: str = "exact"  # "exact" ε-SVR (libsvm) or "nystroem-admm" (at scale)

    def predict(self, states: Array) -> Array:
        return self.action_scaler.inverse(self.svr.predict(self.state_scaler.transform(states)))


def fit_policy(states: Array, actions: Array, ids: NDArray[np.int64], options: TrainOptions,
               rng: np.random.Generator, hyper: tuple[Array, Array] | None = None,
               progress: Progress | None = None) -> FittedPolicy:
    """Augment, standardise, grid-search (unless ``hyper`` = (C, γ) is given) and fit; above
    ``grid.exact_max_rows`` rows, the search on a grouped subsample and the approximate fit
    (``policies.svr``, "At scale")."""
    s, a, g = augment(states, actions, ids, options.augment, rng)
    ss, sa = Scaler.fit(s), Scaler.fit(a)
    x, y = ss.transform(s), sa.transform(a)
    go = options.grid
    exact = len(x) <= go.exact_max_rows
    grid: GridResult | None = None
    if hyper is None:
        sub = (np.arange(len(x)) if exact
               else grouped_subsample(g, go.grid_max_demos, options.seed))
        grid = grid_search(x[sub], y[sub], g[sub], go, progress)
        c, gamma = grid.best_c, grid.best_gamma
    else:
        c, gamma = hyper
    if exact:
        svr, _ = fit(x, y, c, gamma, go.epsilon, go.n_jobs, go.tol)
    else:
        if progress:
            progress("approximate fit", 0, 1)
        svr = fit_approx(x, y, c, gamma, go.epsilon, go.landmarks, go.admm_iterations,
                         options.seed)
    return FittedPolicy(svr, ss, sa, grid, len(x), "exact" if exact else "nystroem-admm")


def model_arrays(fp: FittedPolicy, state_model: OneClassModel) -> dict[str, NDArray[Any]]:
    return {
        "state_mean": fp.state_scaler.mean, "state_scale": fp.state_scaler.scale,
        "action_mean": fp.action_scaler.mean, "action_scale": fp.action_scaler.scale,
        "sv": fp.svr.support_vectors, "dual_coef": fp.svr.dual_coef,
        "intercept": fp.svr.intercept, "gamma": fp.svr.gamma, "C": fp.svr.c,
        "oc_sv": state_model.support_vectors, "oc_coef": state_model.dual_coef,
        "oc_intercept": np.asarray(state_model.intercept),
        "oc_gamma": np.asarray(state_model.gamma),
        "oc_nu": np.asarray(state_model.nu), "oc_mean": state_model.scaler.mean,
        "oc_scale": state_model.scaler.scale,
    }


def versions() -> dict[str, str]:
    return {"cellctl": __version__, "numpy": np.__version__, "scikit-learn": sklearn.__version__,
            "python": platform.python_version()}


def train(demos: Demonstrations, out_dir: str | os.PathLike[str],
          options: TrainOptions | None = None, progress: Progress | None = None) -> dict[str, Any]:
    """Run Algorithm 1 on ``demos`` and write the artifact to ``out_dir``; returns the report."""
    opt = options or TrainOptions()
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    check_demos(demos)
    n = len(demos)
    if n < opt.min_demos():
        raise DataError(
            f"{demos.path or 'the demonstration set'} has {n} demonstrations; at least "
            f"{opt.min_demos()} are needed for a {opt.validation_share:.0%} validation split and "
            f"{opt.grid.n_folds} cross-validation folds", path=demos.path, rows=n)
    s, turned = canonical_states(demos.states)
    a = canonical_actions(s, demos.actions)
    rng = np.random.default_rng(opt.seed)
    perm = rng.permutation(n)
    n_val = max(2, round(opt.validation_share * n))
    val, tr = np.sort(perm[:n_val]), np.sort(perm[n_val:])

    if progress:
        progress("consistency filter", 0, 1)
    t = time.perf_counter()
    fopt = FilterOptions(**{**asdict(opt.filter), "seed": opt.seed})
    if opt.use_filter:
        fres = consistency_filter(s, a, fopt)
        keep, reasons, state_model = fres.keep, fres.reasons, fres.model_s
        filter_summary: dict[str, Any] = fres.summary()
        filter_summary["g_d"] = np.round(fres.g_d, 5).tolist()  # per CSV row, > 0 = D-inlier
        filter_summary["g_s"] = np.round(fres.g_s, 5).tolist()  # per CSV row, < 0 = state outlier
    else:
        state_model = fit_one_class(s, fopt.nu_s, fopt.gamma_factors, fopt.n_folds, fopt.seed)
        keep = np.ones(n, dtype=bool)
        reasons = [f"{KEPT_INLIER} (filter disabled)"] * n
        filter_summary = {"disabled": True, "gamma_s": state_model.gamma, "nu_s": state_model.nu}
    timings["filter_s"] = time.perf_counter() - t
    if progress:
        progress("consistency filter", 1, 1)

    tr_kept = tr[keep[tr]]
    if len(tr_kept) < 2 * opt.grid.n_folds:
        raise DataError(
            f"only {len(tr_kept)} consistent training demonstrations remain; need at least "
            f"{2 * opt.grid.n_folds} for {opt.grid.n_folds} folds (add demonstrations or raise "
            "--nu-s / lower --nu-d)", path=demos.path)
    t = time.perf_counter()
    main = fit_policy(s[tr_kept], a[tr_kept], demos.rows[tr_kept], opt, rng, progress=progress)
    timings["train_s"] = time.perf_counter() - t
    assert main.grid is not None
    timings["grid_search_s"] = main.grid.seconds

    val_eval = val[keep[val]] if keep[val].sum() >= 2 else val
    table: dict[str, Any] = {
        "evaluated_on": "validation demonstrations judged consistent by the filter",
        "n_evaluated": len(val_eval),
        "consistent_only": r2_table(a[val_eval], main.predict(s[val_eval])),
        "consistent_only_all_validation": r2_table(a[val], main.predict(s[val])),
    }
    if opt.compare_inconsistent:
        t = time.perf_counter()
        if opt.use_filter and not np.all(keep[tr]):
            if progress:
                progress("including-inconsistent fit", 0, 1)
            incl = fit_policy(s[tr], a[tr], demos.rows[tr], opt, np.random.default_rng(opt.seed),
                              hyper=(main.svr.c, main.svr.gamma))
        else:
            incl = main
        table["including_inconsistent"] = r2_table(a[val_eval], incl.predict(s[val_eval]))
        table["including_inconsistent_all_validation"] = r2_table(a[val], incl.predict(s[val]))
        timings["compare_s"] = time.perf_counter() - t

    names = ACTION_COLUMNS
    rejected = [int(r) for r in demos.rows[~keep]]
    timings["total_s"] = time.perf_counter() - t0
    report: dict[str, Any] = {
        "n_demos": n,
        "n_kept": int(keep.sum()),
        "rejected": rejected,
        "reasons": list(reasons),  # one per CSV data row, in file order
        "n_train": len(tr), "n_train_kept": len(tr_kept), "n_validation": len(val),
        "n_train_augmented": main.n_rows,
        "validation_rows": [int(r) for r in demos.rows[val]],
        "hyperparameters": {
            "epsilon": opt.grid.epsilon,
            "per_output": {k: {"C": float(c), "gamma": float(g)}
                           for k, c, g in zip(names, main.svr.c, main.svr.gamma, strict=True)},
            "c_grid": list(opt.grid.c_grid), "gamma_grid": list(opt.grid.gamma_grid),
            "n_folds": opt.grid.n_folds,
        },
        "grid_search": main.grid.summary(names),
        "filter": filter_summary,
        "table_i": table,
        "n_support_vectors": len(main.svr.support_vectors),
        "solver": main.solver,
        "orientation": "canonical: d2 · (−sinθ, cosθ, 0) ≥ 0 (see policies.representation)",
        "state_direction": ROOT_CUE,
        "n_states_turned": int(turned.sum()),  # rows whose b was the leaf end in the file
        "quarantined": [asdict(q) for q in demos.quarantined],
        "n_quarantined": len(demos.quarantined),
        "options": _jsonable(asdict(opt)),
        "timings": {k: round(v, 3) for k, v in timings.items()},
        "versions": versions(),
        "source": demos.path,
    }
    meta = {
        "format": artifact.FORMAT, "format_version": artifact.FORMAT_VERSION,
        "state_columns": list(STATE_COLUMNS), "action_columns": list(ACTION_COLUMNS),
        "epsilon": opt.grid.epsilon, "representation": opt.filter.representation,
        "orientation": report["orientation"], "versions": report["versions"],
        "state_direction": ROOT_CUE, "filter_method": opt.filter.method,
        "state_geometry": STATE_GEOMETRY,
    }
    if progress:
        progress("writing model", 0, 1)
    try:
        checksum = artifact.write_model(out_dir, model_arrays(main, state_model), meta, report)
    except OSError as err:
        raise PolicyError(f"cannot write the model to {out_dir}: {err}",
                          path=str(out_dir)) from None
    report["checksum"] = checksum
    if progress:
        progress("writing model", 1, 1)
    return report


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    return o
