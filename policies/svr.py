"""ε-SVR policy (paper §IV-B, eq. 4–5): fast cross-validated grid search, fit, fused inference.

One RBF ε-SVR per action dimension on standardised inputs and outputs; C and γ per output by a
grid search minimising the ε-insensitive loss (eq. 4) on grouped validation folds (copies of one
demonstration never straddle a fold; docs/architecture.md, "Pitfalls").

Where the time goes (525 demonstrations, 2 augmented copies, 5×5 grid, 5 folds, measured in
``bench/bench_policy.py``): libsvm's solver, not the kernel; almost all of it in the large-C /
small-γ corner where it needs 10⁵–10⁶ iterations. So the search

- computes one RBF kernel matrix per γ over all training rows and slices every fold's blocks from
  it, shared by all 17 outputs and all C (libsvm then only looks kernel values up);
- walks C upward per (output, γ); once no dual coefficient sits at the bound C, every larger C has
  the same optimum, so its loss is copied without a fit (exact); and it stops once the validation
  loss rises (``prune_after_rises``; the loss along C is unimodal in practice, and the skipped
  points are the slow ones);
- caps libsvm's iterations (``max_iter``) so a hopeless corner cannot eat the budget; a capped
  point that ends up best (or within the tie tolerance of best) is re-fitted uncapped before it is
  chosen, so the choice is always made on exact losses;
- runs the independent (output, fold) fits of one grid point through joblib (threads by default:
  libsvm releases the GIL, so both cores work; a cluster's joblib backend — Dask, Ray — takes
  the same calls unchanged, ``tests/policies/test_scale.py`` runs it on a local Dask cluster).

At scale (more training rows than ``GridOptions.exact_max_rows``) exact ε-SVR no longer fits in
time or memory (its kernel matrix is rows² — 30,000 rows are 7 GB), so

- the grid search runs as above on a grouped subsample of ``grid_max_demos`` demonstrations;
- the fit is a kernel approximation of the same model: Nystroem features (scikit-learn) on
  ``landmarks`` training rows, and an ε-insensitive linear model on them solved for all outputs
  at once by ADMM (one Cholesky factor per (γ, C), then matrix products only). The result is
  eq. (5) with the landmarks as support vectors, so the artifact and the fused inference are
  the same. ``bench/bench_policy.py --scale`` measures it against exact ε-SVR where both run.

``tests/policies/test_svr.py`` checks the choice against a naive per-output ``GridSearchCV``;
``bench/bench_policy.py`` measured 17/17 identical choices at 4–11× its speed (2 cores).
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from joblib import Parallel, delayed
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve
from sklearn.exceptions import ConvergenceWarning
from sklearn.kernel_approximation import Nystroem
from sklearn.model_selection import GroupKFold
from sklearn.svm import SVR

Array = NDArray[np.float64]
Progress = Callable[[str, int, int], None]

C_GRID: tuple[float, ...] = (0.1, 1.0, 10.0, 100.0, 1000.0)
GAMMA_GRID: tuple[float, ...] = (0.003, 0.01, 0.03, 0.1, 0.3)


@dataclass(frozen=True)
class GridOptions:
    # Box constraints C tried for every output (ascending order is used for pruning).
    c_grid: tuple[float, ...] = C_GRID
    # RBF γ tried, in units of 1/(standardised unit)²; inputs are standardised (12-dim).
    gamma_grid: tuple[float, ...] = GAMMA_GRID
    # ε of the ε-insensitive loss (eq. 4), in standardised output units (0.1 σ of each output).
    epsilon: float = 0.1
    # Cross-validation folds, grouped by demonstration.
    n_folds: int = 5
    # Stop walking C upward for an (output, γ) after this many consecutive loss increases;
    # 0 disables pruning (exhaustive grid).
    prune_after_rises: int = 1
    # libsvm iteration cap during the search (None = unbounded); points that hit it and could win
    # are re-fitted exactly.
    max_iter: int | None = 10_000
    # Parallel fits through joblib (threads unless a joblib backend is configured);
    # default = CPU count.
    n_jobs: int | None = None
    # libsvm stopping tolerance (scikit-learn default).
    tol: float = 1e-3
    # Above this many (augmented) training rows: grid search on a subsample, Nystroem + ADMM
    # fit (module doc). 6000 rows of exact ε-SVR: ~0.3 GB kernel, a minute of grid search.
    exact_max_rows: int = 6000
    # Demonstrations the grid search sees at scale (grouped subsample, copies included).
    grid_max_demos: int = 400
    # Nystroem landmarks of the approximate fit (training rows drawn at random).
    landmarks: int = 1000
    # ADMM iterations of the approximate fit (warm-started from kernel ridge; measured: within
    # 0.001 R² of exact ε-SVR after 25).
    admm_iterations: int = 40

    def __post_init__(self) -> None:
        if not self.c_grid or min(self.c_grid) <= 0:
            raise ValueError("GridOptions.c_grid must be non-empty and positive")
        if not self.gamma_grid or min(self.gamma_grid) <= 0:
            raise ValueError("GridOptions.gamma_grid must be non-empty and positive")
        if not self.epsilon >= 0:
            raise ValueError("GridOptions.epsilon must be >= 0")
        if self.n_folds < 2:
            raise ValueError("GridOptions.n_folds must be >= 2")
        if self.prune_after_rises < 0:
            raise ValueError("GridOptions.prune_after_rises must be >= 0")
        if self.max_iter is not None and self.max_iter < 1:
            raise ValueError("GridOptions.max_iter must be None or >= 1")
        if self.n_jobs is not None and self.n_jobs < 1:
            raise ValueError("GridOptions.n_jobs must be None or >= 1")
        for name in ("exact_max_rows", "grid_max_demos", "landmarks", "admm_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"GridOptions.{name} must be >= 1")


def eps_loss(y_true: Array, y_pred: Array, epsilon: float) -> float:
    """Mean ε-insensitive loss, eq. (4)."""
    return float(np.mean(np.maximum(np.abs(np.asarray(y_true) - np.asarray(y_pred)) - epsilon,
                                    0.0)))


def rbf(x: Array, y: Array, gamma: float) -> Array:
    """exp(−γ‖x − y‖²) for all pairs, (len(x), len(y))."""
    if len(x) * len(y) <= 20_000:
        d2 = np.sum((x[:, None, :] - y[None, :, :]) ** 2, axis=2)
    else:
        d2 = (np.sum(x * x, axis=1)[:, None] + np.sum(y * y, axis=1)[None, :]
              - 2.0 * (x @ y.T))
        np.maximum(d2, 0.0, out=d2)
    return np.exp(-gamma * d2)


def grouped_folds(groups: NDArray[np.int64], n_folds: int) -> list[tuple[NDArray[np.intp],
                                                                           NDArray[np.intp]]]:
    n_groups = len(np.unique(groups))
    if n_groups < n_folds:
        raise ValueError(f"{n_groups} demonstrations cannot fill {n_folds} folds")
    # GroupKFold reads only the number of rows of X: the groups themselves serve
    return list(GroupKFold(n_splits=n_folds).split(groups, groups=groups))


@dataclass
class GridResult:
    losses: Array  # (n_out, n_gamma, n_C) mean validation ε-loss; NaN = pruned
    capped: NDArray[np.bool_]  # (n_out, n_gamma, n_C) a fit hit the iteration cap
    best_c: Array  # (n_out,)
    best_gamma: Array  # (n_out,)
    best_loss: Array  # (n_out,)
    n_fits: int
    seconds: float
    constant: NDArray[np.bool_]  # outputs with no variance (not searched)
    cell_seconds: Array | None = None  # (n_gamma, n_C) wall time per grid point, all outputs
    n_refits: int = 0  # capped winners re-fitted without the cap

    def summary(self, names: tuple[str, ...]) -> dict[str, Any]:
        return {
            "n_fits": self.n_fits, "n_exact_refits": self.n_refits,
            "seconds": round(self.seconds, 3),
            "cell_seconds": (None if self.cell_seconds is None
                             else np.round(self.cell_seconds, 3).tolist()),
            "per_output": {
                n: {"C": float(c), "gamma": float(g), "cv_eps_loss": float(lo),
                    "constant": bool(k)}
                for n, c, g, lo, k in zip(names, self.best_c, self.best_gamma, self.best_loss,
                                          self.constant, strict=True)
            },
        }


def _fit_eval(k_tr: Array, y_tr: Array, k_va: Array, y_va: Array, c: float, eps: float,
              max_iter: int | None, tol: float) -> tuple[float, bool, bool]:
    """(validation ε-loss, hit the iteration cap, some |α| at the box bound C)."""
    m = SVR(kernel="precomputed", C=c, epsilon=eps, tol=tol,
            max_iter=-1 if max_iter is None else max_iter)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(k_tr, y_tr)
    capped = max_iter is not None and int(np.max(m.n_iter_)) >= max_iter
    bounded = bool(m.dual_coef_.size and np.max(np.abs(m.dual_coef_)) >= c * (1.0 - 1e-6))
    return eps_loss(y_va, m.predict(k_va), eps), capped, bounded


def _parallel(n_jobs: int | None) -> Parallel:
    """joblib's Parallel: threads by default (libsvm and BLAS release the GIL); inside a
    ``joblib.parallel_config(backend=...)`` block, that backend."""
    return Parallel(n_jobs=n_jobs or os.cpu_count() or 1, prefer="threads")


def grid_search(x: Array, y: Array, groups: NDArray[np.int64], options: GridOptions | None = None,
                progress: Progress | None = None) -> GridResult:
    """Per-output (C, γ) minimising the grouped-CV ε-loss; ``x``, ``y`` standardised."""
    opt = options or GridOptions()
    t0 = time.perf_counter()
    n_out = y.shape[1]
    cs, gs = np.asarray(opt.c_grid, float), np.asarray(opt.gamma_grid, float)
    order_c = np.argsort(cs)
    folds = grouped_folds(groups, opt.n_folds)
    constant = np.ptp(y, axis=0) <= 1e-12
    losses = np.full((n_out, len(gs), len(cs)), np.nan)
    capped = np.zeros_like(losses, dtype=bool)
    live_outputs = [k for k in range(n_out) if not constant[k]]
    n_fits = n_refits = 0
    cell_s = np.zeros((len(gs), len(cs)))
    total = len(gs) * len(cs)
    with _parallel(opt.n_jobs) as pool:
        for gi, g in enumerate(gs):
            kfull = rbf(x, x, g)
            blocks = [(np.ascontiguousarray(kfull[np.ix_(tr, tr)]),
                       np.ascontiguousarray(kfull[np.ix_(va, tr)]), tr, va) for tr, va in folds]
            del kfull
            rises = dict.fromkeys(live_outputs, 0)
            free = dict.fromkeys(live_outputs, False)  # box inactive at the last C
            for step, ci in enumerate(order_c):
                t_cell = time.perf_counter()
                for k in live_outputs:
                    if free[k]:
                        # No α reached the bound C, so every larger C has the same optimum:
                        # the same loss, exactly, without a fit.
                        prev_ci = order_c[step - 1]
                        losses[k, gi, ci] = losses[k, gi, prev_ci]
                active = [k for k in live_outputs if not free[k] and (
                    opt.prune_after_rises == 0 or rises[k] < opt.prune_after_rises)]
                keys = [(k, f) for k in active for f in range(len(blocks))]
                outs = pool(delayed(_fit_eval)(blocks[f][0], y[blocks[f][2], k], blocks[f][1],
                                               y[blocks[f][3], k], cs[ci], opt.epsilon,
                                               opt.max_iter, opt.tol) for k, f in keys)
                futs = dict(zip(keys, outs, strict=True))
                n_fits += len(futs)
                for k in active:
                    res = [futs[(k, f)] for f in range(len(blocks))]
                    losses[k, gi, ci] = float(np.mean([r[0] for r in res]))
                    capped[k, gi, ci] = any(r[1] for r in res)
                    free[k] = not any(r[1] or r[2] for r in res)
                    if step > 0:
                        prev = losses[k, gi, order_c[step - 1]]
                        rises[k] = rises[k] + 1 if losses[k, gi, ci] > prev else 0
                cell_s[gi, ci] = time.perf_counter() - t_cell
                if progress:
                    progress("grid search", gi * len(cs) + step + 1, total)
            # exact re-fit of capped points that could still win
        for k in live_outputs:
            for _ in range(len(gs) * len(cs)):
                bi, bj = (int(v) for v in np.unravel_index(np.nanargmin(losses[k]),
                                                            losses[k].shape))
                if not capped[k, bi, bj]:
                    break
                kfull = rbf(x, x, float(gs[bi]))
                res = [_fit_eval(np.ascontiguousarray(kfull[np.ix_(tr, tr)]), y[tr, k],
                                 np.ascontiguousarray(kfull[np.ix_(va, tr)]), y[va, k], cs[bj],
                                 opt.epsilon, None, opt.tol) for tr, va in folds]
                n_fits += len(res)
                n_refits += 1
                losses[k, bi, bj] = float(np.mean([r[0] for r in res]))
                capped[k, bi, bj] = False
    best_c = np.full(n_out, cs[order_c[0]])
    best_g = np.full(n_out, gs[0])
    best_l = np.zeros(n_out)
    for k in live_outputs:
        bi, bj = (int(v) for v in np.unravel_index(np.nanargmin(losses[k]), losses[k].shape))
        best_c[k], best_g[k], best_l[k] = cs[bj], gs[bi], losses[k, bi, bj]
    return GridResult(losses, capped, best_c, best_g, best_l, n_fits,
                      time.perf_counter() - t0, constant, cell_s, n_refits)


@dataclass
class FittedSVR:
    """17 fitted ε-SVRs reduced to arrays (standardised space), ready for fused inference."""

    CHUNK: ClassVar[int] = 4096  # states per batch in predict()

    support_vectors: Array  # (m, 12) union of every output's support vectors
    dual_coef: Array  # (m, n_out); zero where a row is not a support vector of that output
    intercept: Array  # (n_out,) = −b_k of eq. (5)
    gamma: Array  # (n_out,)
    c: Array  # (n_out,)
    epsilon: float
    groups: list[tuple[float, NDArray[np.intp], NDArray[np.intp]]] = field(
        default_factory=list, repr=False)  # (γ, rows of the union, outputs) per distinct γ

    def __post_init__(self) -> None:
        self.regroup()

    def regroup(self) -> None:
        self.groups = []
        for g in np.unique(self.gamma):
            outs = np.flatnonzero(self.gamma == g)
            rows = np.flatnonzero(np.any(self.dual_coef[:, outs] != 0.0, axis=1))
            if len(rows):
                self.groups.append((float(g), rows, outs))
        self._sv = np.ascontiguousarray(self.support_vectors)
        self._sv_sq = np.sum(self._sv * self._sv, axis=1)
        # Per γ the full-height coefficient block (zero rows for the union's other members): one
        # exp over all distances beats gathering a sub-matrix first.
        self._prepared = [(g, np.ascontiguousarray(self.dual_coef[:, outs]), outs)
                          for g, _rows, outs in self.groups]

    def predict(self, z: Array) -> Array:
        """Eq. (5) fused: squared distances of the states to the union of all support vectors
        once, one exp per distinct γ, then one matrix product for that γ's outputs."""
        z = np.atleast_2d(np.asarray(z, dtype=float))
        if len(z) > self.CHUNK:  # bound memory: (chunk × n_sv) distance matrices
            return np.vstack([self.predict(z[i:i + self.CHUNK])
                              for i in range(0, len(z), self.CHUNK)])
        out = np.broadcast_to(self.intercept, (len(z), len(self.intercept))).copy()
        if not self._prepared:
            return out
        if len(z) <= 8:  # exact differences: cheap for a few states, no cancellation
            d2 = np.sum((z[:, None, :] - self._sv[None, :, :]) ** 2, axis=2)
        else:  # ‖z‖² + ‖s‖² − 2 z·s, in place (memory traffic dominates at this size)
            d2 = z @ self._sv.T
            d2 *= -2.0
            d2 += np.sum(z * z, axis=1)[:, None]
            d2 += self._sv_sq[None, :]
            np.maximum(d2, 0.0, out=d2)
        k = np.empty_like(d2)
        for g, w, outs in self._prepared:
            np.multiply(d2, -g, out=k)
            np.exp(k, out=k)
            out[:, outs] += k @ w
        return out


def fit(x: Array, y: Array, c: Array, gamma: Array, epsilon: float, n_jobs: int | None = None,
        tol: float = 1e-3) -> tuple[FittedSVR, list[SVR | None]]:
    """Fit one ε-SVR per output (precomputed kernel shared per γ); constant outputs get no SVR."""
    n_out = y.shape[1]
    models: list[SVR | None] = [None] * n_out
    intercept = np.zeros(n_out)
    coef_cols: list[dict[int, float]] = [{} for _ in range(n_out)]
    constant = np.ptp(y, axis=0) <= 1e-12
    for k in np.flatnonzero(constant):
        intercept[k] = float(y[0, k])

    def one(k: int, kmat: Array) -> tuple[int, SVR]:
        m = SVR(kernel="precomputed", C=float(c[k]), epsilon=epsilon, tol=tol)
        m.fit(kmat, y[:, k])
        return k, m

    with _parallel(n_jobs) as pool:
        for g in np.unique(gamma):
            outs = [int(k) for k in np.flatnonzero(gamma == g) if not constant[k]]
            if not outs:
                continue
            kmat = rbf(x, x, float(g))
            fitted_models: Iterable[tuple[int, SVR]] = pool(delayed(one)(j, kmat) for j in outs)
            for kk, m in fitted_models:
                models[kk] = m
                intercept[kk] = float(m.intercept_[0])
                for i, a in zip(m.support_, m.dual_coef_[0], strict=True):
                    coef_cols[kk][int(i)] = float(a)
    rows = sorted({i for col in coef_cols for i in col})
    pos = {r: j for j, r in enumerate(rows)}  # training row -> row of the SV union
    w = np.zeros((len(rows), n_out))
    for kk, col in enumerate(coef_cols):
        for i, a in col.items():
            w[pos[i], kk] = a
    sv = x[np.asarray(rows, dtype=np.intp)] if rows else np.zeros((0, x.shape[1]))
    fitted = FittedSVR(np.asarray(sv, float), w, intercept, np.asarray(gamma, float).copy(),
                       np.asarray(c, float).copy(), float(epsilon))
    return fitted, models


def from_sklearn(models: list[SVR], n_features: int) -> FittedSVR:
    """Fused form of RBF-kernel scikit-learn SVRs (one per output) fitted on the same training
    rows: support vectors are united by their training-row index (``support_``)."""
    rows: dict[int, Array] = {}
    for m in models:
        for i, v in zip(m.support_, np.asarray(m.support_vectors_, float), strict=True):
            rows.setdefault(int(i), v)
    order = sorted(rows)
    pos = {r: j for j, r in enumerate(order)}
    w = np.zeros((len(order), len(models)))
    for k, m in enumerate(models):
        for i, a in zip(m.support_, np.asarray(m.dual_coef_, float).ravel(), strict=True):
            w[pos[int(i)], k] = a
    return FittedSVR(
        np.array([rows[r] for r in order]).reshape(-1, n_features), w,
        np.array([float(m.intercept_[0]) for m in models]),
        np.array([float(m._gamma) for m in models]), np.array([float(m.C) for m in models]),
        float(models[0].epsilon),
    )


# --------------------------------------------------------------------------- at scale


def grouped_subsample(groups: NDArray[np.int64], max_groups: int, seed: int
                      ) -> NDArray[np.intp]:
    """Rows of at most ``max_groups`` randomly drawn groups (demonstrations), all their
    copies included, in their original order."""
    uniq = np.unique(groups)
    # with max_groups or fewer demonstrations the draw takes them all: every row, in order
    pick = np.random.default_rng(seed).choice(uniq, size=min(max_groups, len(uniq)),
                                              replace=False)
    return np.flatnonzero(np.isin(groups, pick))


def _eps_prox(t: Array, eps: float, lam: float) -> Array:
    """argmin_w λ·max(0, |w| − ε) + ½(w − t)², elementwise."""
    at = np.abs(t)
    shrink = np.where(at <= eps + lam, eps, at - lam)
    return np.where(at <= eps, t, np.sign(t) * shrink)


def admm_eps_linear(phi: Array, y: Array, c: float, epsilon: float, iterations: int,
                    rho: float = 1.0, alpha: float = 1.6) -> Array:
    """Minimise ½‖β‖² + C Σ max(0, |y − Φβ − b| − ε) for every column of ``y`` at once
    (ε-insensitive linear model, eq. 4, with an unpenalised intercept b).

    ADMM on the split z = Φβ + b: the β-step solves one fixed system (one Cholesky factor for
    all outputs and iterations), the z-step is the ε-insensitive loss's proximal map. Warm start:
    the kernel-ridge solution of the same features. Over-relaxation α = 1.6. Returns the
    (m + 1, k) coefficients, intercept last."""
    n, m = phi.shape
    p1 = np.hstack([phi, np.ones((n, 1))])
    gram = p1.T @ p1
    reg = np.full(m + 1, 1.0 / c)
    reg[-1] = 1e-9 * max(1.0, float(np.trace(gram)) / (m + 1))  # intercept: not penalised
    b = cho_solve(cho_factor(np.diag(reg) + gram), p1.T @ y)
    factor = cho_factor(np.diag(reg) + rho * gram)
    z = p1 @ b
    u = np.zeros_like(z)
    lam = 1.0 / rho
    for _ in range(iterations):
        b = cho_solve(factor, rho * (p1.T @ (z - u)))
        pb = p1 @ b
        relaxed = alpha * pb + (1.0 - alpha) * z
        z_new = y - _eps_prox(y - relaxed - u, epsilon, lam)
        u += relaxed - z_new
        z = z_new
    return np.asarray(b)


def fit_approx(x: Array, y: Array, c: Array, gamma: Array, epsilon: float, landmarks: int,
               iterations: int, seed: int = 0) -> FittedSVR:
    """ε-SVR per output approximated at scale (module doc): the same landmarks for every γ, so
    the fused model's support-vector union is just the landmarks."""
    n_out = y.shape[1]
    m = min(landmarks, len(x))
    constant = np.ptp(y, axis=0) <= 1e-12
    intercept = np.zeros(n_out)
    for k in np.flatnonzero(constant):
        intercept[k] = float(y[0, k])
    coef = np.zeros((m, n_out))
    sv = x[:0]
    for g in np.unique(gamma):
        outs = np.flatnonzero((gamma == g) & ~constant)
        if not len(outs):
            continue
        ny = Nystroem(kernel="rbf", gamma=float(g), n_components=m, random_state=seed).fit(x)
        if len(sv) and not np.array_equal(sv, ny.components_):
            raise RuntimeError("Nystroem drew other landmarks for another γ")  # never expected
        sv = np.asarray(ny.components_, dtype=float)
        phi = ny.transform(x)
        norm = np.asarray(ny.normalization_, dtype=float)  # transform = K(x, sv) @ norm.T
        for cv in np.unique(c[outs]):
            ko = outs[c[outs] == cv]
            b = admm_eps_linear(phi, y[:, ko], float(cv), epsilon, iterations)
            coef[:, ko] = norm.T @ b[:-1]
            intercept[ko] = b[-1]
        del phi
    if not len(sv):  # every output constant
        sv = np.zeros((0, x.shape[1]))
        coef = np.zeros((0, n_out))
    return FittedSVR(np.asarray(sv, float), coef, intercept, np.asarray(gamma, float).copy(),
                     np.asarray(c, float).copy(), float(epsilon))
