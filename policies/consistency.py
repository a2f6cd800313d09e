"""Discovering the demonstrations consistent with the teacher's intended policy (paper §IV-A).

Two one-class SVMs (scikit-learn, RBF) on robustly standardised data (median, MAD — so the
outliers sought do not widen the yardstick; measured: recall on planted inconsistencies rose from
about 0.8 to 0.95 at the same precision): g_D on the demonstration space
D = S × A (29-dim, in the representation of :mod:`policies.representation`) and g_S on the state
space S (12-dim). Eq. (3): keep d_i iff g_D(d_i) > 0 OR g_S(s_i) < 0 — a demonstration is dropped
only when it is an outlier of D while its state lies in a populated region of S, where the other
demonstrations tell what the teacher intended. State outliers are kept so the policy stays defined
in extreme states.

γ of each SVM: the paper picks it by a 1-D cross-validated search "minimising the number of
predicted outliers". Taken literally that favours a tiny γ (a huge smooth region that contains
everything) and a too-large γ makes every held-out point an outlier, so the bare count has no
useful minimum. Held-out points are drawn from the same distribution as the training points, so a
boundary that generalises predicts about the share ν of them outside; we therefore minimise
|held-out outlier share − ν| (ties → the larger γ, the more detailed boundary). The held-out
outlier count is what is measured and compared, only against its expected value ν instead of 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sklearn.model_selection import KFold
from sklearn.svm import OneClassSVM

from policies.representation import Representation, demo_space

Array = NDArray[np.float64]

KEPT_INLIER = "kept: D-inlier"
KEPT_STATE_OUTLIER = "kept: state outlier"
REJECTED = "rejected: D-outlier in a populated state region"

# Default γ grid, multiplied by 1/dim so it means the same in 12 and 29 dimensions: for
# standardised data the mean squared distance between two points is about 2·dim.
GAMMA_FACTORS: tuple[float, ...] = tuple(float(x) for x in np.geomspace(0.05, 20.0, 13))


@dataclass(frozen=True)
class FilterOptions:
    # ν of the demonstration-space SVM: the share of demonstrations allowed outside g_D.
    # Keep it a little above the share of inconsistent demonstrations you expect.
    nu_d: float = 0.12
    # ν of the state-space SVM: the share of states considered extreme (kept whatever their action).
    nu_s: float = 0.05
    # Representation of D seen by g_D ("relative" separates planted inconsistencies far better).
    representation: Representation = "relative"
    # Folds of the 1-D γ search.
    n_folds: int = 5
    # γ candidates as multiples of 1/dim (see GAMMA_FACTORS).
    gamma_factors: tuple[float, ...] = GAMMA_FACTORS
    # Seed of the fold shuffling.
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("nu_d", "nu_s"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ValueError(f"FilterOptions.{name} must be in (0, 1), got {v}")
        if self.representation not in ("raw", "relative"):
            raise ValueError("FilterOptions.representation must be 'raw' or 'relative'")
        if self.n_folds < 2:
            raise ValueError("FilterOptions.n_folds must be >= 2")
        if not self.gamma_factors or min(self.gamma_factors) <= 0:
            raise ValueError("FilterOptions.gamma_factors must be positive and non-empty")


@dataclass
class Scaler:
    """Standardisation with a unit scale for constant columns (they carry no information)."""

    mean: Array
    scale: Array

    @classmethod
    def fit(cls, x: Array) -> Scaler:
        mean = x.mean(axis=0)
        sd = x.std(axis=0)
        scale = np.where(sd > 1e-12 * np.maximum(1.0, np.abs(mean)), sd, 1.0)
        return cls(mean, scale)

    @classmethod
    def fit_robust(cls, x: Array) -> Scaler:
        """Median and 1.4826·MAD (= σ for normal data): the outliers the filter looks for do not
        inflate the scale they are measured in. Falls back to σ, then 1, for degenerate columns."""
        med = np.median(x, axis=0)
        mad = 1.4826 * np.median(np.abs(x - med), axis=0)
        sd = x.std(axis=0)
        tiny = 1e-12 * np.maximum(1.0, np.abs(med))
        scale = np.where(mad > tiny, mad, np.where(sd > tiny, sd, 1.0))
        return cls(med, scale)

    def transform(self, x: Array) -> Array:
        return (np.asarray(x, dtype=float) - self.mean) / self.scale

    def inverse(self, z: Array) -> Array:
        return np.asarray(z, dtype=float) * self.scale + self.mean


@dataclass
class OneClassModel:
    """A fitted one-class SVM with its scaler, reduced to arrays (artifact-friendly)."""

    scaler: Scaler
    gamma: float
    nu: float
    support_vectors: Array  # standardised
    dual_coef: Array  # (n_sv,)
    intercept: float  # decision = K(x, sv) @ dual_coef + intercept  (= −ρ)
    search: list[dict[str, float]] = field(default_factory=list)  # γ search, for the report

    def decision(self, x: Array) -> Array:
        z = self.scaler.transform(np.atleast_2d(x))
        d2 = np.sum((z[:, None, :] - self.support_vectors[None, :, :]) ** 2, axis=2)
        return np.asarray(np.exp(-self.gamma * d2) @ self.dual_coef + self.intercept)


def choose_gamma(z: Array, nu: float, factors: tuple[float, ...], n_folds: int,
                 seed: int) -> tuple[float, list[dict[str, float]]]:
    """1-D CV search: held-out outlier share closest to ν (see module doc)."""
    dim = z.shape[1]
    folds = list(KFold(n_splits=min(n_folds, len(z)), shuffle=True, random_state=seed).split(z))
    rows: list[dict[str, float]] = []
    for fac in factors:
        g = fac / dim
        out = 0
        for tr, va in folds:
            m = OneClassSVM(kernel="rbf", gamma=g, nu=nu).fit(z[tr])
            out += int(np.sum(m.decision_function(z[va]) < 0))
        rows.append({"gamma": g, "heldout_outliers": out, "heldout_share": out / len(z)})
    best = min(rows, key=lambda r: (abs(r["heldout_share"] - nu), -r["gamma"]))
    return float(best["gamma"]), rows


def fit_one_class(x: Array, nu: float, factors: tuple[float, ...] = GAMMA_FACTORS,
                  n_folds: int = 5, seed: int = 0) -> OneClassModel:
    scaler = Scaler.fit_robust(x)
    z = scaler.transform(x)
    gamma, rows = choose_gamma(z, nu, factors, n_folds, seed)
    m = OneClassSVM(kernel="rbf", gamma=gamma, nu=nu).fit(z)
    return OneClassModel(
        scaler, gamma, nu, np.asarray(m.support_vectors_, dtype=float),
        np.asarray(m.dual_coef_[0], dtype=float), float(m.intercept_[0]), rows,
    )


@dataclass
class FilterResult:
    keep: NDArray[np.bool_]  # eq. (3)
    reasons: list[str]  # per demonstration, one of KEPT_INLIER / KEPT_STATE_OUTLIER / REJECTED
    g_d: Array  # decision values of the D-space SVM (> 0 inlier)
    g_s: Array  # decision values of the S-space SVM (< 0 state outlier)
    model_d: OneClassModel
    model_s: OneClassModel
    representation: str

    def summary(self) -> dict[str, Any]:
        return {
            "representation": self.representation,
            "nu_d": self.model_d.nu, "nu_s": self.model_s.nu,
            "gamma_d": self.model_d.gamma, "gamma_s": self.model_s.gamma,
            "n_kept": int(self.keep.sum()), "n_rejected": int((~self.keep).sum()),
            "n_state_outliers": int(np.sum(self.g_s < 0)),
            "n_d_outliers": int(np.sum(self.g_d <= 0)),
            "gamma_search_d": self.model_d.search, "gamma_search_s": self.model_s.search,
        }


def consistency_filter(states: Array, actions: Array, options: FilterOptions | None = None,
                       state_model: OneClassModel | None = None) -> FilterResult:
    """Apply eq. (3) to a demonstration set. ``state_model`` reuses an already fitted g_S."""
    opt = options or FilterOptions()
    s = np.asarray(states, dtype=float)
    d = demo_space(s, actions, opt.representation)
    md = fit_one_class(d, opt.nu_d, opt.gamma_factors, opt.n_folds, opt.seed)
    ms = state_model or fit_one_class(s, opt.nu_s, opt.gamma_factors, opt.n_folds, opt.seed)
    g_d = md.decision(d)
    g_s = ms.decision(s)
    keep = (g_d > 0) | (g_s < 0)
    reasons = [KEPT_INLIER if gd > 0 else (KEPT_STATE_OUTLIER if gs < 0 else REJECTED)
               for gd, gs in zip(g_d, g_s, strict=True)]
    return FilterResult(keep, reasons, g_d, g_s, md, ms, opt.representation)


def precision_recall(rejected: NDArray[np.bool_], inconsistent: NDArray[np.bool_]
                     ) -> tuple[float, float]:
    """Of the rejected, the share truly inconsistent; of the inconsistent, the share rejected."""
    tp = int(np.sum(rejected & inconsistent))
    p = tp / max(1, int(rejected.sum()))
    r = tp / max(1, int(inconsistent.sum()))
    return p, r
