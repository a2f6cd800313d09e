"""Discovering the demonstrations consistent with the teacher's intended policy (paper §IV-A).

Two filters, chosen by ``FilterOptions.method``:

``"residual"`` (the default) — a cross-fitted residual test. Eq. (2) calls a demonstration
consistent when its action is probable *given* its state (or its state is too rare to judge).
The test asks exactly that: each demonstration's action is compared with the policy learned from
the *other* demonstrations (K-fold cross-fitting, ε-SVR on the object-relative action of
:mod:`policies.representation`, states canonicalised by the root cue), and its residual is
measured in robust units — per component the median absolute residual of the demonstrations
currently kept (position along / across / vertical in mm, the rotation between the demonstrated
and the predicted grasp as a rotation vector, f, pre, the three pressures). The score is the root
mean square of these eleven z-values; a demonstration is rejected when it exceeds
``cutoff`` (3.0: e.g. one component 10 robust σ off, or four 5 σ off) — then refit on the kept
ones, ``iterations`` times, so the outliers neither bend the policy nor widen the yardstick. The
share rejected is thus *estimated* from the data instead of fixed by ν: measured on an
independent generator (``tests/policies/messy_demos.py``) precision and recall stay ≥ 0.9 from
2 % to 30 % planted mistakes in either b/c order, where eq. (3) with a fixed ν removes ~ν whatever
the data hold. Eq. (3)'s second clause stays, without a fixed ν either: a demonstration whose
state lies far from all others (:func:`sparse_states`) is kept — its neighbours cannot tell what
the teacher intended there. (The state-space SVM g_S is still fitted: the model artifact uses it
to score live states.)

``"eq3"`` — eq. (3) as the paper states it. Two one-class SVMs (scikit-learn, RBF) on robustly
standardised data (median, MAD — so the outliers sought do not widen the yardstick; measured:
recall on planted inconsistencies rose from about 0.8 to 0.95 at the same precision): g_D on the
demonstration space D = S × A (29-dim, in the representation of :mod:`policies.representation`) and
g_S on the state space S (12-dim). Eq. (3): keep d_i iff g_D(d_i) > 0 OR g_S(s_i) < 0 — a
demonstration is dropped only when it is an outlier of D while its state lies in a populated region
of S, where the other demonstrations tell what the teacher intended. State outliers are kept so the
policy stays defined in extreme states.

γ of each SVM: the paper picks it by a 1-D cross-validated search "minimising the number of
predicted outliers". Taken literally that favours a tiny γ (a huge smooth region that contains
everything) and a too-large γ makes every held-out point an outlier, so the bare count has no
useful minimum. Held-out points are drawn from the same distribution as the training points, so a
boundary that generalises predicts about the share ν of them outside; we therefore minimise
|held-out outlier share − ν| (ties → the larger γ, the more detailed boundary). The held-out outlier
count is what is measured and compared, only against its expected value ν instead of 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from joblib import Parallel, delayed
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from sklearn.model_selection import KFold
from sklearn.svm import SVR, OneClassSVM

from policies.representation import (
    Representation,
    canonical_actions,
    canonical_states,
    demo_space,
    relative_actions,
)

Array = NDArray[np.float64]

KEPT_INLIER = "kept: D-inlier"
KEPT_STATE_OUTLIER = "kept: state outlier"
REJECTED = "rejected: D-outlier in a populated state region"
REJECTED_RESIDUAL = "rejected: far from the policy of the other demonstrations"
Method = Literal["residual", "eq3"]
METHODS: tuple[str, ...] = ("residual", "eq3")

# The eleven residual components of the residual test, and the smallest robust scale each may
# have (below these a deviation is measurement noise, not a teacher's inconsistency; they also
# keep a jitter-free teacher from dividing by zero).
RESIDUAL_COMPONENTS: tuple[str, ...] = (
    "along_mm", "across_mm", "vertical_mm", "rot_x", "rot_y", "rot_z", "f", "pre",
    "spt_1", "spt_2", "spt_3")
_SCALE_FLOOR = np.array([0.5, 0.5, 0.5] + [math.radians(0.3)] * 3 + [0.005, 0.005]
                        + [0.3] * 3)
# Which components make up each group named in a rejection reason.
_GROUPS = {"position": slice(0, 3), "orientation": slice(3, 6), "gripper": slice(6, 8),
           "pressure": slice(8, 11)}

# Default γ grid, multiplied by 1/dim so it means the same in 12 and 29 dimensions: for
# standardised data the mean squared distance between two points is about 2·dim.
GAMMA_FACTORS: tuple[float, ...] = tuple(float(x) for x in np.geomspace(0.05, 20.0, 13))


@dataclass(frozen=True)
class FilterOptions:
    # "residual": the cross-fitted residual test (contamination estimated from the data);
    # "eq3": eq. (3) as the paper states it (one-class SVMs with a fixed ν_D).
    method: Method = "residual"
    # Residual test: reject above this RMS of the eleven robust z-values (see the module doc).
    cutoff: float = 3.0
    # Residual test: fit → reject → refit rounds (the first fit sees the outliers too).
    iterations: int = 3
    # Residual test: ε-SVR of the cross-fit, C and γ·dim on robustly standardised data; fixed,
    # not searched — it only has to predict the teacher's intention well enough to judge it.
    residual_c: float = 3.0
    residual_gamma_factor: float = 0.6
    # Residual test: a state whose 5th neighbour is this many robust σ (log distance) further
    # than typical is too sparse to judge, and kept (eq. 3's second clause, without a fixed ν).
    state_outlier_z: float = 3.0
    # eq3: ν of the demonstration-space SVM: the share of demonstrations allowed outside g_D.
    # Keep it a little above the share of inconsistent demonstrations you expect.
    nu_d: float = 0.12
    # ν of the state-space SVM: the share of states considered extreme (kept whatever their action).
    nu_s: float = 0.05
    # Representation of D seen by g_D ("relative" separates planted inconsistencies far better).
    representation: Representation = "relative"
    # Folds of the 1-D γ search (eq3, g_S) and of the residual test's cross-fit.
    n_folds: int = 5
    # γ candidates as multiples of 1/dim (see GAMMA_FACTORS).
    gamma_factors: tuple[float, ...] = GAMMA_FACTORS
    # Seed of the fold shuffling.
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"FilterOptions.method must be one of {METHODS}, got "
                             f"{self.method!r}")
        if not (math.isfinite(self.cutoff) and self.cutoff > 0):
            raise ValueError("FilterOptions.cutoff must be a positive number of robust σ")
        if self.iterations < 1:
            raise ValueError("FilterOptions.iterations must be >= 1")
        if not (self.residual_c > 0 and self.residual_gamma_factor > 0):
            raise ValueError("FilterOptions.residual_c and residual_gamma_factor must be > 0")
        for name in ("nu_d", "nu_s"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ValueError(f"FilterOptions.{name} must be in (0, 1), got {v}")
        if self.representation not in ("raw", "relative", "published"):
            raise ValueError("FilterOptions.representation must be 'raw', 'relative' or "
                             "'published'")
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
        return z * self.scale + self.mean  # float whatever z is (a list, as JSON gives, too)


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
            m = OneClassSVM(gamma=g, nu=nu).fit(z[tr])  # scikit-learn's default kernel: RBF
            out += int(np.sum(m.decision_function(z[va]) < 0))
        rows.append({"gamma": g, "heldout_outliers": out, "heldout_share": out / len(z)})
    best = min(rows, key=lambda r: (abs(r["heldout_share"] - nu), -r["gamma"]))
    return float(best["gamma"]), rows


# A one-class SVM's γ search (factors × folds fits) and fit grow as rows²: at scale the search
# sees a random subsample of SEARCH_MAX_ROWS and the fit one of FIT_MAX_ROWS (the boundary of a
# 12-dim state density is set long before 10,000 points; the artifact stays small).
SEARCH_MAX_ROWS = 1500
FIT_MAX_ROWS = 4000


def fit_one_class(x: Array, nu: float, factors: tuple[float, ...] = GAMMA_FACTORS,
                  n_folds: int = 5, seed: int = 0) -> OneClassModel:
    scaler = Scaler.fit_robust(x)
    z = scaler.transform(x)
    rng = np.random.default_rng(seed)
    zs = z if len(z) <= SEARCH_MAX_ROWS else z[rng.choice(len(z), SEARCH_MAX_ROWS, False)]
    gamma, rows = choose_gamma(zs, nu, factors, n_folds, seed)
    zf = z if len(z) <= FIT_MAX_ROWS else z[rng.choice(len(z), FIT_MAX_ROWS, False)]
    m = OneClassSVM(gamma=gamma, nu=nu).fit(zf)  # RBF
    # libsvm's support vectors and dual coefficients are float64 arrays already
    return OneClassModel(scaler, gamma, nu, m.support_vectors_, m.dual_coef_[0],
                         float(m.intercept_[0]), rows)


@dataclass
class FilterResult:
    keep: NDArray[np.bool_]  # the consistent demonstrations
    reasons: list[str]  # per demonstration: KEPT_INLIER / KEPT_STATE_OUTLIER / a rejection
    g_d: Array  # > 0 inlier: eq3 the D-space SVM's decision; residual: cutoff − score
    g_s: Array  # < 0 state outlier: eq3 the S-space SVM's decision; residual: sparse_states
    model_d: OneClassModel | None  # eq3 only
    model_s: OneClassModel
    representation: str
    method: str = "eq3"
    scores: Array | None = None  # residual: RMS robust z per demonstration
    z: Array | None = None  # residual: (n, 11) robust z per component (RESIDUAL_COMPONENTS)
    scale: Array | None = None  # residual: (11,) robust scale per component, natural units
    cutoff: float | None = None
    rounds: list[int] = field(default_factory=list)  # residual: rejected after each round

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "method": self.method,
            "representation": self.representation,
            "nu_s": self.model_s.nu, "gamma_s": self.model_s.gamma,
            "n_kept": int(self.keep.sum()), "n_rejected": int((~self.keep).sum()),
            "estimated_contamination": float(np.mean(~self.keep)) if len(self.keep) else 0.0,
            "n_state_outliers": int(np.sum(self.g_s < 0)),
            "n_d_outliers": int(np.sum(self.g_d <= 0)),
            "gamma_search_s": self.model_s.search,
        }
        if self.model_d is not None:
            out.update({"nu_d": self.model_d.nu, "gamma_d": self.model_d.gamma,
                        "gamma_search_d": self.model_d.search})
        if self.scale is not None:
            out.update({"cutoff": self.cutoff, "rejected_per_round": self.rounds,
                        "robust_scale": dict(zip(RESIDUAL_COMPONENTS,
                                                 (round(float(v), 5) for v in self.scale),
                                                 strict=True))})
        return out


def consistency_filter(states: Array, actions: Array, options: FilterOptions | None = None,
                       state_model: OneClassModel | None = None) -> FilterResult:
    """Find the consistent demonstrations (``options.method``, see the module doc).
    ``state_model`` reuses an already fitted g_S."""
    opt = options or FilterOptions()
    if opt.method == "residual":  # it canonicalises (copies to float) the states and actions
        return residual_filter(states, actions, opt, state_model)
    s = np.asarray(states, dtype=float)
    d = demo_space(s, actions, opt.representation)
    md = fit_one_class(d, opt.nu_d, opt.gamma_factors, opt.n_folds, opt.seed)
    ms = state_model or fit_one_class(s, opt.nu_s, opt.gamma_factors, opt.n_folds, opt.seed)
    g_d = md.decision(d)
    g_s = ms.decision(s)
    inlier, state_outlier = g_d > 0, g_s < 0
    keep = inlier | state_outlier
    reasons = np.where(inlier, KEPT_INLIER,
                       np.where(state_outlier, KEPT_STATE_OUTLIER, REJECTED)).tolist()
    return FilterResult(keep, reasons, g_d, g_s, md, ms, opt.representation)


# --------------------------------------------------------------------------- residual test


def _rotations(rel: Array) -> Array:
    """(n, 3, 3) nearest proper rotations to the grasp frames [d1 d2 d3] of object-relative
    actions (columns 3:12), as matrices of columns [d2 d3 d1]."""
    m = np.stack([rel[:, 6:9], rel[:, 9:12], rel[:, 3:6]], axis=2)
    u, _, vt = np.linalg.svd(m)
    # u and vt are orthogonal: det(u vt) is ±1, never 0; a reflection flips the last axis
    det = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= det[:, None]
    return np.asarray(u @ vt)


def residual_components(states: Array, rel: Array, rel_pred: Array) -> Array:
    """(n, 11) residuals in natural units (RESIDUAL_COMPONENTS) between demonstrated and
    predicted object-relative actions of canonical ``states``."""
    s = np.atleast_2d(states)
    e = rel - rel_pred
    pos = np.column_stack([e[:, 0] * np.maximum(s[:, 4], 1.0),  # fractions of l back to mm
                           e[:, 1] * np.maximum(s[:, 5], 1.0), e[:, 2]])
    rd, rp = _rotations(rel), _rotations(rel_pred)
    rot = Rotation.from_matrix(np.einsum("nji,njk->nik", rp, rd)).as_rotvec()
    return np.column_stack([pos, rot, e[:, 12:]])  # f, pre and the three pressures


def _fit_predict(x_tr: Array, y_tr: Array, x_va: Array, c: float, gamma: float) -> Array:
    if np.ptp(y_tr) <= 1e-12:
        return np.full(len(x_va), float(y_tr[0]))
    m = SVR(C=c, gamma=gamma, epsilon=0.1).fit(x_tr, y_tr)  # RBF, scikit-learn's default
    return np.asarray(m.predict(x_va))


# Above this many training rows per fold the cross-fit uses the approximate ε-SVR
# (policies.svr "At scale") with this many landmarks: exact libsvm fits of 17 outputs × folds ×
# rounds grow as rows² (measured: 8,000 rows, 5 s per output and fold).
CROSS_FIT_EXACT_MAX = 2500
CROSS_FIT_LANDMARKS = 600


def _training_rows(tr: NDArray[np.intp], keep: NDArray[np.bool_]) -> NDArray[np.intp]:
    """A fold's training rows: its kept ones, or all of them when the last round rejected every
    one (a handful of demonstrations, each off in its own way): the fold's prediction stays
    out-of-fold either way, and an empty fit has nothing to predict with."""
    kept = tr[keep[tr]]
    return kept if len(kept) else tr


def cross_fit(x: Array, y: Array, keep: NDArray[np.bool_], n_folds: int, seed: int,
              c: float, gamma: float, n_jobs: int | None = None) -> Array:
    """Out-of-fold predictions of every row of ``y`` from ε-SVRs fitted on the *kept* rows of
    the other folds (standardised on them), one per output; through joblib (threads: libsvm
    releases the GIL; a joblib backend such as Dask's takes it unchanged)."""
    folds = list(KFold(n_splits=min(n_folds, len(x)), shuffle=True,
                       random_state=seed).split(x))
    if max(int(keep[tr].sum()) for tr, _ in folds) > CROSS_FIT_EXACT_MAX:
        return _cross_fit_approx(x, y, keep, folds, c, gamma, seed)
    jobs = []
    for tr, va in folds:
        tr = _training_rows(tr, keep)
        mu, sd = y[tr].mean(axis=0), y[tr].std(axis=0)
        sd = np.where(sd > 1e-12, sd, 1.0)
        for k in range(y.shape[1]):
            jobs.append((va, k, mu[k], sd[k], tr))
    outs = Parallel(n_jobs=n_jobs or -1, prefer="threads")(
        delayed(_fit_predict)(x[tr], (y[tr, k] - mu) / sd, x[va], c, gamma)
        for va, k, mu, sd, tr in jobs)
    pred = np.empty_like(y)
    for (va, k, mu, sd, _), p in zip(jobs, outs, strict=True):
        pred[va, k] = p * sd + mu
    return pred


def _cross_fit_approx(x: Array, y: Array, keep: NDArray[np.bool_],
                      folds: list[tuple[NDArray[np.intp], NDArray[np.intp]]], c: float,
                      gamma: float, seed: int) -> Array:
    from policies.svr import fit_approx

    pred = np.empty_like(y)
    n_out = y.shape[1]
    for tr, va in folds:
        tr = _training_rows(tr, keep)
        sc = Scaler.fit(y[tr])
        model = fit_approx(x[tr], sc.transform(y[tr]), np.full(n_out, c), np.full(n_out, gamma),
                           0.1, CROSS_FIT_LANDMARKS, 40, seed)
        pred[va] = sc.inverse(model.predict(x[va]))
    return pred


def sparse_states(x: Array, z_max: float, k: int = 5) -> Array:
    """Eq. (3)'s state-outlier clause without a fixed ν: > 0 for a state whose k-th nearest
    other state (standardised) is no further than ``z_max`` robust σ above the typical such
    distance (on a log scale), < 0 for one too far from the others to be judged by them.
    Measured on uniformly spread states it marks ~0.3 %, where g_S with ν_S marks ν_S."""
    from sklearn.neighbors import NearestNeighbors

    kk = min(k, len(x) - 1)
    if kk < 1:
        return np.ones(len(x))
    dist, _ = NearestNeighbors(n_neighbors=kk + 1).fit(x).kneighbors(x)
    ld = np.log(np.maximum(dist[:, -1], 1e-12))
    med = float(np.median(ld))
    mad = max(1.4826 * float(np.median(np.abs(ld - med))), 1e-3)
    return np.asarray(z_max - (ld - med) / mad)


def residual_filter(states: Array, actions: Array, opt: FilterOptions,
                    state_model: OneClassModel | None = None,
                    n_jobs: int | None = None) -> FilterResult:
    """The cross-fitted residual test (module doc)."""
    s, _ = canonical_states(states)
    a = canonical_actions(s, actions)
    rel = relative_actions(s, a)
    n = len(s)
    x = Scaler.fit_robust(s).transform(s)
    gamma = opt.residual_gamma_factor / s.shape[1]
    keep = np.ones(n, dtype=bool)
    rounds: list[int] = []
    score = np.zeros(n)
    z = np.zeros((n, len(RESIDUAL_COMPONENTS)))
    scale = np.ones(len(RESIDUAL_COMPONENTS))
    for _ in range(opt.iterations):
        pred = cross_fit(x, rel, keep, opt.n_folds, opt.seed, opt.residual_c, gamma, n_jobs)
        comp = residual_components(s, rel, pred)
        # the yardstick of the kept rows; of all when the last round rejected every one (its
        # refit is then the first round's again, and the loop ends on the same verdict)
        ref = comp[keep] if keep.any() else comp
        med = np.median(ref, axis=0)
        scale = np.maximum(1.4826 * np.median(np.abs(ref - med), axis=0), _SCALE_FLOOR)
        z = (comp - med) / scale
        score = np.sqrt(np.mean(z * z, axis=1))
        new = score <= opt.cutoff
        rounds.append(int(np.sum(~new)))
        if np.array_equal(new, keep):
            break
        keep = new
    ms = state_model or fit_one_class(s, opt.nu_s, opt.gamma_factors, opt.n_folds, opt.seed)
    g_s = sparse_states(x, opt.state_outlier_z)
    d_out = score > opt.cutoff
    keep = ~d_out | (g_s < 0)
    reasons = []
    for i in range(n):
        if not d_out[i]:
            reasons.append(KEPT_INLIER)
        elif g_s[i] < 0:
            reasons.append(KEPT_STATE_OUTLIER)
        else:
            group, zz = max(((g, float(np.sqrt(np.sum(z[i, sl] ** 2)))) for g, sl in
                             _GROUPS.items()), key=lambda t: t[1])
            reasons.append(f"{REJECTED_RESIDUAL} ({group} {zz:.0f} robust σ off)")
    return FilterResult(keep, reasons, opt.cutoff - score, g_s, None, ms, "relative",
                        method="residual", scores=score, z=z, scale=scale,
                        cutoff=opt.cutoff, rounds=rounds)


def precision_recall(rejected: NDArray[np.bool_], inconsistent: NDArray[np.bool_]
                     ) -> tuple[float, float]:
    """Of the rejected, the share truly inconsistent; of the inconsistent, the share rejected."""
    tp = int(np.sum(rejected & inconsistent))
    p = tp / max(1, int(rejected.sum()))
    r = tp / max(1, int(inconsistent.sum()))
    return p, r
