"""The residual test's parts, each against a reference written apart from it: the scaler against
scikit-learn's StandardScaler, the cross-fit against scikit-learn's own cross-validated ε-SVR of
a standardised target, the approximate cross-fit against the exact one, the rotation repair
against a proper rotation's definition, and precision and recall at one rejected or one planted
demonstration (where a ``max(1, n)`` guard and a ``max(2, n)`` one part)."""

from __future__ import annotations

import threading

import joblib
import numpy as np
import pytest
from scipy.spatial.distance import cdist
from scipy.stats import median_abs_deviation
from sklearn.compose import TransformedTargetRegressor
from sklearn.model_selection import KFold
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVR, OneClassSVM

import policies.consistency as pc
from policies.consistency import (
    CROSS_FIT_EXACT_MAX,
    KEPT_INLIER,
    KEPT_STATE_OUTLIER,
    REJECTED,
    REJECTED_RESIDUAL,
    FilterOptions,
    FilterResult,
    OneClassModel,
    Scaler,
    _cross_fit_approx,
    _fit_predict,
    _rotations,
    choose_gamma,
    consistency_filter,
    cross_fit,
    fit_one_class,
    precision_recall,
    residual_filter,
    sparse_states,
)
from policies.representation import canonical_states
from policies.synthetic import make_demos

# ----------------------------------------------------------------------------- the scaler


def test_the_scaler_standardises_as_scikit_learn_does() -> None:
    rng = np.random.default_rng(0)
    # spreads from 0.5 (below 1: a threshold near 1 would show) to 80, means far from 0
    x = rng.normal([3.0, -40.0, 250.0, 0.0], [0.5, 2.0, 80.0, 1.0], (60, 4))
    x[:, 3] = 7.0  # a constant column: unit scale, as StandardScaler gives it
    ours, ref = Scaler.fit(x), StandardScaler().fit(x)
    np.testing.assert_allclose(ours.mean, ref.mean_, rtol=1e-12)
    np.testing.assert_allclose(ours.scale, ref.scale_, rtol=1e-12)
    np.testing.assert_allclose(ours.transform(x), ref.transform(x), atol=1e-12)


def test_the_scaler_inverts_its_transform() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal([3.0, -40.0, 250.0], [0.5, 2.0, 80.0], (30, 3))
    sc = Scaler.fit(x)
    z = sc.transform(x)
    np.testing.assert_allclose(sc.inverse(z), x, rtol=1e-12)
    np.testing.assert_allclose(sc.inverse(z.tolist()), x, rtol=1e-12)  # lists, as JSON gives


def test_a_column_constant_but_for_float_rounding_is_not_blown_up() -> None:
    """1e6 mm stored with last-bit noise (its spacing is 1.2e-10): not a spread to divide by,
    or rounding becomes ±1 σ. The floor scales with the column's size."""
    ulp = float(np.spacing(1e6))
    x = np.column_stack([1e6 + ulp * np.array([0, 1, 0, 1, 1, 0]),
                         np.arange(6, dtype=float)])
    sc = Scaler.fit(x)
    assert sc.scale[0] == 1.0
    assert np.max(np.abs(sc.transform(x)[:, 0])) < 1e-9


def test_the_robust_scaler_is_the_median_and_the_normal_mad() -> None:
    """fit_robust against scipy's median_abs_deviation(scale="normal") (1.4826·MAD, σ for
    normal data): the states' outliers do not inflate the scale they are judged in."""
    rng = np.random.default_rng(2)
    x = rng.normal([3.0, -40.0, 250.0], [0.5, 2.0, 80.0], (50, 3))
    x[:4, 1] = 1e4  # outliers: σ balloons, the MAD does not
    sc = Scaler.fit_robust(x)
    np.testing.assert_allclose(sc.mean, np.median(x, axis=0), rtol=1e-12)
    # scipy's normal constant is 1/Φ⁻¹(3/4) = 1.482602…, the module's 1.4826
    np.testing.assert_allclose(sc.scale, median_abs_deviation(x, axis=0, scale="normal"),
                               rtol=1e-5)


def test_the_robust_scaler_falls_back_to_sigma_then_to_one() -> None:
    """A column with no spread around its median (MAD 0) but a few other values is scaled by
    its own σ; a constant one, or one constant but for float rounding at 1e6, by 1."""
    ulp = float(np.spacing(1e6))
    x = np.column_stack([
        [0.0] * 7 + [1.0, 5.0],  # MAD 0, σ > 0
        np.full(9, 7.0),  # constant
        1e6 + ulp * np.array([0, 1, 0, 1, 1, 0, 1, 0, 1]),  # constant but for rounding
        np.arange(9.0),  # an ordinary column beside them, σ far from the others'
    ])
    sc = Scaler.fit_robust(x)
    assert sc.scale[0] == pytest.approx(float(np.std(x[:, 0])), rel=1e-12)
    assert sc.scale[1] == 1.0 and sc.scale[2] == 1.0
    assert sc.scale[3] == pytest.approx(median_abs_deviation(x[:, 3], scale="normal"),
                                        rel=1e-5)


@pytest.mark.parametrize(("half", "want"), [
    (1e-12, 1.0),  # a spread of exactly 1e-12: rounding, not signal
    (1.5e-12, 1.5e-12),  # above the floor (and below twice it): divided by
])
def test_the_scalers_floor_is_1e_12_of_a_column_no_larger_than_1(half: float, want: float
                                                                 ) -> None:
    x = np.array([[-half], [half]])
    assert float(np.std(x)) == half and float(np.mean(x)) == 0.0  # numpy by hand: the case
    assert Scaler.fit(x).scale[0] == want


@pytest.mark.parametrize(("column", "want"), [
    # a normal MAD (1.4826 · the median distance) of exactly 1e-12, σ below it: unit scale
    ([-6.744907594765952e-13, 0.0, 6.744907594765952e-13], 1.0),
    # a normal MAD of 1.5e-12, above the floor and below twice it: the MAD
    ([-1.011736139214893e-12, 0.0, 1.011736139214893e-12], 1.5e-12),
    # MAD 0 and a σ of exactly 1e-12: unit scale
    ([0.0, 0.0, 0.0, 1.5811388300841897e-12, -1.5811388300841897e-12], 1.0),
])
def test_the_robust_scalers_floor_is_1e_12_of_a_column_no_larger_than_1(
        column: list[float], want: float) -> None:
    x = np.array(column)[:, None]
    med = float(np.median(x))
    mad, sd = 1.4826 * float(np.median(np.abs(x - med))), float(np.std(x))
    assert med == 0.0 and ((mad in (1e-12, 1.5e-12) and sd < 1e-12)  # numpy by hand: the case
                           or (mad == 0.0 and sd == 1e-12))
    assert Scaler.fit_robust(x).scale[0] == want


# ------------------------------------------------------------------------------ the cross-fit


def _planted(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, (n, 3))
    y = np.column_stack([np.sin(x[:, 0]) * 30 + 200,  # mm-like, far from 0 and unit spread
                         x[:, 1] * 0.2 - 5,
                         np.full(n, 4.0)])  # a constant output: predicted as itself
    return x, y


def _reference(x: np.ndarray, y: np.ndarray, keep: np.ndarray, n_folds: int, seed: int,
               c: float, gamma: float) -> np.ndarray:
    """Out-of-fold predictions by scikit-learn alone: its ε-SVR on a target its StandardScaler
    standardises, fitted on the kept rows of the other folds."""
    pred = np.empty_like(y)
    for tr, va in KFold(n_splits=min(n_folds, len(x)), shuffle=True,
                        random_state=seed).split(x):
        tr = tr[keep[tr]]
        for k in range(y.shape[1]):
            if np.ptp(y[tr, k]) == 0:  # StandardScaler leaves it at 0; SVR then predicts 0
                pred[va, k] = y[tr[0], k]
                continue
            m = TransformedTargetRegressor(SVR(kernel="rbf", C=c, gamma=gamma, epsilon=0.1),
                                           transformer=StandardScaler())
            pred[va, k] = m.fit(x[tr], y[tr, k]).predict(x[va])
    return pred


def _assert_close(got: np.ndarray, want: np.ndarray, y: np.ndarray) -> None:
    """Within 0.2 % of each output's spread: libsvm stops at a gradient tolerance (1e-3), so
    the same problem standardised by another's arithmetic lands a hair apart."""
    tol = 2e-3 * np.maximum(y.std(axis=0), 1e-9)
    assert np.all(np.abs(got - want) <= tol), (np.max(np.abs(got - want), axis=0), tol)


@pytest.mark.parametrize(("n", "n_folds", "seed", "dropped"), [
    (40, 5, 0, ()),
    (40, 3, 2, (1, 5, 9)),  # the dropped rows are predicted, never trained on
    (4, 5, 1, ()),  # fewer demonstrations than folds: one per fold
])
def test_cross_fit_matches_scikit_learns_cross_validated_svr(
        n: int, n_folds: int, seed: int, dropped: tuple[int, ...]) -> None:
    x, y = _planted(n, seed)
    keep = np.ones(n, dtype=bool)
    if dropped:
        y[list(dropped), 0] += 500.0  # wild: a model that trained on them would show it
        keep[list(dropped)] = False
    got = cross_fit(x, y, keep, n_folds, seed, c=3.0, gamma=0.2, n_jobs=1)
    want = _reference(x, y, keep, n_folds, seed, c=3.0, gamma=0.2)
    _assert_close(got, want, y[keep])


def test_cross_fit_draws_its_folds_from_the_seed() -> None:
    x, y = _planted(40, 0)
    keep = np.ones(40, dtype=bool)
    a = cross_fit(x, y, keep, 5, 3, c=3.0, gamma=0.2, n_jobs=1)
    b = cross_fit(x, y, keep, 5, 3, c=3.0, gamma=0.2, n_jobs=1)
    other = cross_fit(x, y, keep, 5, 4, c=3.0, gamma=0.2, n_jobs=1)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, other)


def _fits_off_the_calling_thread(monkeypatch, at_once: int = 0) -> list[bool]:
    """Per ε-SVR fit of the cross-fit, whether it ran in another thread of this process (a
    fit in another process is not recorded: the spy cannot be sent there); the first
    ``at_once`` fits wait for each other, so that many must run at the same time."""
    calls: list[bool] = []
    lock = threading.Lock()
    together = threading.Barrier(at_once, timeout=20) if at_once else None
    real = pc._fit_predict

    def spy(*args):  # type: ignore[no-untyped-def]
        with lock:
            calls.append(threading.current_thread() is not threading.main_thread())
            first = len(calls) <= at_once
        if together is not None and first:
            together.wait()
        return real(*args)

    monkeypatch.setattr(pc, "_fit_predict", spy)
    return calls


def test_the_cross_fit_fits_on_every_core_in_threads_by_default(monkeypatch) -> None:
    """No n_jobs: every core (as joblib counts them), in threads of this process (libsvm
    releases the GIL; nothing is copied to worker processes); the same predictions as one
    job."""
    cores = joblib.cpu_count()
    if cores < 2:
        pytest.skip("one core: every core is the calling thread")
    x, y = _planted(40, 0)
    keep = np.ones(40, dtype=bool)
    one_job = cross_fit(x, y, keep, 5, 3, c=3.0, gamma=0.2, n_jobs=1)
    n_fits = 5 * y.shape[1]
    calls = _fits_off_the_calling_thread(monkeypatch, at_once=min(cores, n_fits))
    got = cross_fit(x, y, keep, 5, 3, c=3.0, gamma=0.2)
    assert calls == [True] * n_fits
    np.testing.assert_array_equal(got, one_job)


@pytest.mark.parametrize("caller", ["cross_fit", "residual_filter"])
def test_one_job_fits_in_the_calling_thread(monkeypatch, caller: str) -> None:
    """n_jobs=1 (a cell PC that must keep a core for the cell) is honoured by the cross-fit and
    by the residual filter that calls it."""
    calls = _fits_off_the_calling_thread(monkeypatch)
    if caller == "cross_fit":
        x, y = _planted(20, 1)
        cross_fit(x, y, np.ones(20, dtype=bool), 4, 1, c=3.0, gamma=0.2, n_jobs=1)
    else:
        d, _ = make_demos(12, 0.0, 0)
        residual_filter(d.states, d.actions, FilterOptions(iterations=1), n_jobs=1)
    assert calls and not any(calls)


@pytest.mark.parametrize(("y", "want"), [
    ([5.0, 5.0, 5.0], 5.0),  # a constant target is its own prediction, not 0
    ([-2.0], -2.0),  # one training row (a fold left with one kept demonstration)
    ([0.0, 1e-12], 0.0),  # a spread of exactly 1e-12: float noise, still a constant
])
def test_a_constant_target_predicts_itself(y: list[float], want: float) -> None:
    x = np.arange(len(y), dtype=float)[:, None]
    got = _fit_predict(x, np.array(y), np.array([[0.5], [9.0]]), c=3.0, gamma=0.5)
    np.testing.assert_array_equal(got, [want, want])


def test_a_target_with_a_small_spread_is_fitted_not_flattened() -> None:
    """A spread of 0.5 (standardised targets have about 2) is signal: an ε-SVR fits it."""
    x = np.linspace(-1, 1, 20)[:, None]
    y = 0.25 * np.sign(x[:, 0])  # ptp 0.5
    got = _fit_predict(x, y, x, c=10.0, gamma=2.0)
    want = SVR(kernel="rbf", C=10.0, gamma=2.0, epsilon=0.1).fit(x, y).predict(x)
    np.testing.assert_allclose(got, want)
    assert np.ptp(got) > 0.2


def test_the_approximate_cross_fit_matches_the_exact_one_when_every_row_is_a_landmark() -> None:
    """Under CROSS_FIT_LANDMARKS training rows every row is a landmark: the approximate ε-SVR
    solves the exact one's problem (in the policy's standardised units: within a few % of a
    spread)."""
    n = 60
    x, y = _planted(n, 5)
    keep = np.ones(n, dtype=bool)
    keep[[2, 7]] = False
    y[[2, 7], 0] += 500.0
    folds = list(KFold(n_splits=5, shuffle=True, random_state=5).split(x))
    got = _cross_fit_approx(x, y, keep, folds, 3.0, 0.2, seed=5)
    want = _reference(x, y, keep, 5, 5, c=3.0, gamma=0.2)
    spread = y[keep].std(axis=0)
    err = np.max(np.abs(got - want), axis=0)
    assert np.all(err[:2] < 0.05 * spread[:2]), (err, spread)
    np.testing.assert_allclose(got[:, 2], 4.0)


def test_above_the_exact_limit_the_cross_fit_goes_approximate(monkeypatch) -> None:
    """The switch itself, at a limit lowered so that a test can cross it: below it the exact
    libsvm path (scikit-learn's reference), above it the approximate one with the same folds."""
    n = 50
    x, y = _planted(n, 6)
    keep = np.ones(n, dtype=bool)
    folds = list(KFold(n_splits=5, shuffle=True, random_state=6).split(x))
    assert CROSS_FIT_EXACT_MAX > 40
    monkeypatch.setattr(pc, "CROSS_FIT_EXACT_MAX", 40)  # 40 training rows per fold: exact
    _assert_close(cross_fit(x, y, keep, 5, 6, c=3.0, gamma=0.2, n_jobs=1),
                  _reference(x, y, keep, 5, 6, c=3.0, gamma=0.2), y)
    monkeypatch.setattr(pc, "CROSS_FIT_EXACT_MAX", 39)
    keep[3] = False  # and the mask reaches the approximate path
    np.testing.assert_array_equal(cross_fit(x, y, keep, 5, 6, c=3.0, gamma=0.2, n_jobs=1),
                                  _cross_fit_approx(x, y, keep, folds, 3.0, 0.2, seed=6))


def test_a_fold_whose_training_rows_were_all_rejected_is_fitted_on_all_of_them() -> None:
    """Only the rows of one fold kept: that fold has no kept training row (np.ptp of an empty
    target raised here). It is fitted on all its training rows, still out-of-fold; the other
    folds on their kept rows, as scikit-learn's reference does."""
    n, n_folds, seed = 20, 4, 3
    x, y = _planted(n, seed)
    folds = list(KFold(n_splits=n_folds, shuffle=True, random_state=seed).split(x))
    va0 = folds[0][1]
    keep = np.zeros(n, dtype=bool)
    keep[va0] = True
    got = cross_fit(x, y, keep, n_folds, seed, c=3.0, gamma=0.2, n_jobs=1)
    want = _reference(x, y, np.ones(n, dtype=bool), n_folds, seed, c=3.0, gamma=0.2)
    rest = np.setdiff1d(np.arange(n), va0)  # every other fold trains on the kept rows: va0
    for k in range(2):  # output 2 is constant: itself either way
        m = TransformedTargetRegressor(SVR(kernel="rbf", C=3.0, gamma=0.2, epsilon=0.1),
                                       transformer=StandardScaler())
        want[rest, k] = m.fit(x[va0], y[va0, k]).predict(x[rest])
    _assert_close(got, want, y)
    # and the approximate path (every row a landmark) falls back the same way
    approx = _cross_fit_approx(x, y, keep, folds, 3.0, 0.2, seed=seed)
    assert np.all(np.isfinite(approx))
    err = np.max(np.abs(approx - want), axis=0)
    assert np.all(err[:2] < 0.05 * y.std(axis=0)[:2]), err


@pytest.mark.parametrize(("n", "share", "seed"), [(3, 0.5, 1), (4, 1.0, 0), (5, 0.7, 4)])
def test_a_handful_of_demonstrations_each_off_its_own_way_is_judged(
        n: int, share: float, seed: int) -> None:
    """3 to 5 demonstrations, most of them mistakes: a round rejects all of a fold's training
    rows (the filter raised there). Now every one is scored and the verdict is the scores'."""
    d, _ = make_demos(n, share, seed)
    res = consistency_filter(d.states, d.actions)
    assert res.scores is not None and res.cutoff is not None
    assert np.all(np.isfinite(res.scores)) and np.all(np.isfinite(res.g_s))
    np.testing.assert_array_equal(res.keep, (res.scores <= res.cutoff) | (res.g_s < 0))


def test_a_round_that_rejects_every_demonstration_keeps_the_yardstick_of_all(
        monkeypatch) -> None:
    """Three rows, each far off in its own components: the first round rejects all three. The
    next one measures against all rows again (the kept ones are none: a median of nothing is
    NaN, and NaN > cutoff is False: all three were then reported kept), so the verdict stays
    the first round's: against scipy's normal MAD of every row, all rejected."""
    d, _ = make_demos(3, 0.0, 0)
    comp = np.zeros((3, 11))
    for i in range(3):
        comp[i, i::3] = 100.0 * (i + 1)  # row i off in components i, i+3, i+6, i+9
    monkeypatch.setattr(pc, "residual_components", lambda s, rel, pred: comp.copy())
    res = consistency_filter(d.states, d.actions)
    med = np.median(comp, axis=0)
    scale = np.maximum(median_abs_deviation(comp, axis=0, scale="normal"), pc._SCALE_FLOOR)
    want = np.sqrt(np.mean(((comp - med) / scale) ** 2, axis=1))
    assert np.all(want > 3.0)  # the case itself: every row off
    assert res.scores is not None
    np.testing.assert_allclose(res.scores, want, rtol=1e-4)
    assert res.rounds == [3, 3]
    assert not np.any(res.keep & (res.g_s >= 0))  # none kept but as a state outlier


def test_the_yardstick_is_the_kept_demonstrations_residuals(monkeypatch) -> None:
    """Ten demonstrations, two of them 100 off in every component: the first round, judged by
    all ten, rejects the two; the next measures against the eight kept only (the outliers
    must not widen the yardstick they are judged by), and settles. The scale reported is
    scipy's normal MAD of the eight, floored."""
    d, _ = make_demos(10, 0.0, 0)
    rng = np.random.default_rng(3)
    comp = rng.normal(0.0, 2.0, (10, 11))
    comp[[2, 7]] = 100.0
    monkeypatch.setattr(pc, "residual_components", lambda s, rel, pred: comp.copy())
    res = consistency_filter(d.states, d.actions)
    inliers = np.setdiff1d(np.arange(10), [2, 7])
    want = np.maximum(median_abs_deviation(comp[inliers], axis=0, scale="normal"),
                      pc._SCALE_FLOOR)
    every = np.maximum(median_abs_deviation(comp, axis=0, scale="normal"), pc._SCALE_FLOOR)
    assert np.all(np.abs(every - want) > 0.05 * want)  # the case itself: the two widen it
    assert res.scale is not None and res.rounds[0] == 2
    np.testing.assert_allclose(res.scale, want, rtol=1e-4)


def test_each_component_is_measured_from_its_own_median(monkeypatch) -> None:
    """z is each residual component's distance from that component's median, in its normal
    MAD (floored), as the module doc defines it: with medians far apart (an offset per
    component, where the cross-fit leaves them near 0) against scipy's, not a pooled median and
    not a distance from 0."""
    d, _ = make_demos(20, 0.0, 0)
    rng = np.random.default_rng(4)
    comp = rng.normal(np.linspace(-40.0, 40.0, 11), 2.0, (20, 11))
    monkeypatch.setattr(pc, "residual_components", lambda s, rel, pred: comp.copy())
    res = consistency_filter(d.states, d.actions)
    med = np.median(comp, axis=0)
    scale = np.maximum(median_abs_deviation(comp, axis=0, scale="normal"), pc._SCALE_FLOOR)
    want = np.sqrt(np.mean(((comp - med) / scale) ** 2, axis=1))
    assert np.all(want < 3.0)  # the case itself: every row kept, so the yardstick is all rows'
    assert res.scores is not None and res.scale is not None
    np.testing.assert_allclose(res.scale, scale, rtol=1e-4)
    np.testing.assert_allclose(res.scores, want, rtol=1e-4)


def test_the_residual_test_at_exactly_its_cutoff_and_at_a_sparse_state_score_of_zero(
        monkeypatch) -> None:
    """Ten demonstrations: seven exact, one exactly 2 robust σ off in every component (its score
    is exactly the cutoff, 2: kept, rejection is above it), two 4 σ off — one whose state's
    sparse score is exactly 0 (not sparse: rejected), one below 0 (kept as a state outlier)."""
    d, _ = make_demos(10, 0.0, 0)
    comp = np.zeros((10, 11))
    comp[3] = 2.0 * pc._SCALE_FLOOR  # MAD 0 (seven rows exact): the floor is the scale
    comp[[5, 7]] = 4.0 * pc._SCALE_FLOOR
    g_s = np.ones(10)
    g_s[5], g_s[7] = 0.0, -1.0
    monkeypatch.setattr(pc, "residual_components", lambda s, rel, pred: comp.copy())
    monkeypatch.setattr(pc, "sparse_states", lambda x, z_max: g_s.copy())
    res = consistency_filter(d.states, d.actions, FilterOptions(cutoff=2.0))
    assert res.scores is not None and res.scores[3] == 2.0  # the case itself, exactly
    assert res.rounds == [2, 2]  # 5 and 7 rejected in each round, 3 never
    assert list(res.keep) == [i != 5 for i in range(10)]
    assert res.reasons[3] == KEPT_INLIER and res.reasons[7] == KEPT_STATE_OUTLIER
    assert res.reasons[5].startswith(REJECTED_RESIDUAL)


# --------------------------------------------------------------------- the rotation repair


def test_a_reflected_frame_is_repaired_to_a_proper_rotation() -> None:
    """A left-handed frame (one axis flipped, as a noisy teacher's can come out) becomes the
    nearest proper rotation: orthonormal with determinant +1, never a reflection."""
    right = np.array([0, 0, -1, 1, 0, 0, 0, -1, 0], dtype=float)  # d1, d2, d3: top-down
    left = right.copy()
    left[0:3] *= -1  # d1 flipped
    pad = np.zeros(3), np.zeros(5)  # the grasp frame is columns 3:12 of a relative action
    r = _rotations(np.vstack([np.concatenate([pad[0], f, pad[1]]) for f in (right, left)]))
    for m in r:
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(m) == pytest.approx(1.0)
    # the proper one is itself: columns [d2 d3 d1]
    np.testing.assert_allclose(r[0], np.stack([right[3:6], right[6:9], right[0:3]], axis=1),
                               atol=1e-12)


# ---------------------------------------------------------------------- the sparse states


def _sparse_reference(x: np.ndarray, z_max: float) -> np.ndarray:
    """The clause as the module doc states it, from a full distance matrix: the 5th nearest
    other state (fewer when there are fewer), its log distance's robust z above the median."""
    n = len(x)
    k = min(5, n - 1)
    if k < 1:
        return np.ones(n)
    d = np.sort(cdist(x, x), axis=1)[:, k]  # column 0 is the state itself
    ld = np.log(np.maximum(d, 1e-12))
    mad = max(1.4826 * np.median(np.abs(ld - np.median(ld))), 1e-3)
    return z_max - (ld - np.median(ld)) / mad


@pytest.mark.parametrize("n", [40, 6, 4, 2])
def test_sparse_states_are_judged_by_the_fifth_neighbour(n: int) -> None:
    rng = np.random.default_rng(n)
    x = rng.normal(0, 1, (n, 3))
    x[0] = [6.0, 6.0, 6.0]  # far from the others
    got = sparse_states(x, 3.0)
    np.testing.assert_allclose(got, _sparse_reference(x, 3.0), rtol=1e-9, atol=1e-9)
    if n == 40:
        assert got[0] < 0 < float(np.median(got))


def test_a_single_state_is_never_sparse() -> None:
    np.testing.assert_array_equal(sparse_states(np.zeros((1, 3)), 3.0), [1.0])


# ------------------------------------------------------------------- precision and recall


@pytest.mark.parametrize(("rejected", "bad", "expected"), [
    ([1, 0, 0, 0], [1, 1, 0, 0], (1.0, 0.5)),  # one rejected, and it is bad
    ([1, 1, 0, 0], [1, 0, 0, 0], (0.5, 1.0)),  # one bad, and it is rejected
    ([1, 1, 1, 0], [1, 1, 1, 1], (1.0, 0.75)),
])
def test_precision_and_recall_at_one(rejected: list[int], bad: list[int],
                                     expected: tuple[float, float]) -> None:
    got = precision_recall(np.array(rejected, bool), np.array(bad, bool))
    assert got == pytest.approx(expected)


# ---------------------------------------------------------------------- the residual rounds


@pytest.fixture(scope="module")
def small() -> tuple[np.ndarray, np.ndarray]:
    d, _ = make_demos(60, 0.1, seed=4)
    return d.states, d.actions


def test_the_residual_rounds_count_the_rejected_and_stop_once_settled(small) -> None:
    """rejected_per_round (the training report) is the number rejected after each refit; the
    rounds stop when a refit rejects the same demonstrations, not at the cap."""
    res = consistency_filter(*small, FilterOptions(iterations=6))
    assert res.scores is not None and res.cutoff is not None
    assert all(type(k) is int for k in res.rounds)
    assert res.rounds[-1] == int(np.sum(res.scores > res.cutoff)) > 0
    assert 2 <= len(res.rounds) < 6  # settles in a few rounds on this set
    assert res.rounds[-1] == res.rounds[-2]  # the last refit changed nothing: it stopped


def test_the_residual_filters_state_model_is_drawn_from_the_seed(small) -> None:
    """g_S's γ search (in the report) is as reproducible as the rest: one seed, one search."""
    a, b = (consistency_filter(*small, FilterOptions(seed=5)) for _ in range(2))
    assert a.model_s.search == b.model_s.search and a.model_s.gamma == b.model_s.gamma
    # and the seed is the option's: g_S fitted on the canonical states with seed 5, not 0
    s, _ = canonical_states(small[0])
    assert a.model_s.search == fit_one_class(s, 0.05, seed=5).search
    assert a.model_s.search != fit_one_class(s, 0.05, seed=0).search  # the seed shows here


def test_a_state_model_passed_in_is_the_one_the_filter_uses(small) -> None:
    """``state_model`` reuses an already fitted g_S (the residual filter's and eq. 3's): the
    result carries that very model, and eq. 3 judges the state clause with its decisions."""
    s, _ = canonical_states(small[0])
    ms = fit_one_class(s, 0.3, seed=2)  # ν 0.3: not the one the filter would fit (0.05)
    for method in ("residual", "eq3"):
        res = consistency_filter(*small, FilterOptions(method=method), state_model=ms)
        assert res.model_s is ms, method
    np.testing.assert_array_equal(res.g_s, ms.decision(np.asarray(small[0], float)))


def test_eq3_draws_both_svms_from_the_seed(small) -> None:
    """eq. 3's g_D and g_S searches come from the option's seed (5 here), not a default."""
    from policies.representation import demo_space

    opt = FilterOptions(method="eq3", seed=5)
    res = consistency_filter(*small, opt)
    d = demo_space(np.asarray(small[0], float), small[1], opt.representation)
    assert res.model_d is not None
    assert res.model_d.search == fit_one_class(d, opt.nu_d, seed=5).search
    assert res.model_d.search != fit_one_class(d, opt.nu_d, seed=0).search
    s = np.asarray(small[0], float)
    assert res.model_s.search == fit_one_class(s, opt.nu_s, seed=5).search
    assert res.model_s.search != fit_one_class(s, opt.nu_s, seed=0).search


def test_the_gamma_search_counts_held_out_outliers_as_scikit_learn_predicts_them() -> None:
    """choose_gamma's held-out outlier counts against scikit-learn's own OneClassSVM.predict
    (-1 = outside) on the same shuffled folds, and its choice by the module doc's rule: the
    share closest to ν, ties to the larger γ (the data here has such a tie at the best)."""
    rng = np.random.default_rng(7)
    z = rng.normal(0.0, 1.0, (40, 3))
    nu, factors = 0.1, (0.05, 0.2, 0.5, 1.0, 2.0, 5.0, 20.0)
    gamma, rows = choose_gamma(z, nu, factors, 5, seed=3)
    folds = list(KFold(n_splits=5, shuffle=True, random_state=3).split(z))
    want = []
    for fac in factors:
        g = fac / 3
        out = sum(int(np.sum(OneClassSVM(gamma=g, nu=nu).fit(z[tr]).predict(z[va]) == -1))
                  for tr, va in folds)
        want.append((g, out))
    assert [(r["gamma"], r["heldout_outliers"]) for r in rows] == want
    gap = [abs(out / 40 - nu) for _, out in want]
    best = [g for (g, _), d in zip(want, gap, strict=True) if d == min(gap)]
    assert len(best) > 1  # the case itself: a tie at the best share
    assert gamma == max(best)


# ------------------------------------------------------------------------- the report summary


def _result(g_d: list[float], g_s: list[float]) -> FilterResult:
    keep = (np.array(g_d) > 0) | (np.array(g_s) < 0)  # eq. (3): as consistency_filter decides
    model = OneClassModel(Scaler(np.zeros(2), np.ones(2)), 0.5, 0.05, np.zeros((0, 2)),
                          np.zeros(0), 0.0)
    reasons = [KEPT_INLIER if k else REJECTED for k in keep]
    return FilterResult(keep, reasons, np.array(g_d), np.array(g_s), model, model, "relative")


def test_the_summary_counts_a_decision_of_exactly_zero_as_the_filter_does() -> None:
    """g_D = 0 is outside (kept only above 0), g_S = 0 is not a state outlier (below 0): the
    report counts what the filter did at the boundary too."""
    res = _result([0.0, 0.0, 0.4, -0.2], [0.0, 0.3, -0.1, 0.0])
    s = res.summary()
    assert list(res.keep) == [False, False, True, False]
    assert s["n_d_outliers"] == 3
    assert s["n_state_outliers"] == 1
    assert (s["n_kept"], s["n_rejected"]) == (1, 3)
    assert s["estimated_contamination"] == 0.75


def test_a_summary_whose_scale_does_not_match_the_components_refuses() -> None:
    """The report pairs each robust scale with its component's name: a scale of another length
    (a result put together by hand) is an error, not a silently shortened table."""
    res = _result([0.4], [0.3])
    res.scale, res.cutoff = np.ones(10), 3.0
    with pytest.raises(ValueError):
        res.summary()
    res.scale = np.ones(11)
    assert list(res.summary()["robust_scale"].values()) == [1.0] * 11


def _constant(dim: int, value: float) -> OneClassModel:
    """A one-class model whose decision is exactly ``value`` everywhere (no support vectors)."""
    return OneClassModel(Scaler(np.zeros(dim), np.ones(dim)), 1.0, 0.5, np.zeros((0, dim)),
                         np.zeros(0), value)


@pytest.mark.parametrize(("g_d", "g_s", "reason"), [
    (0.0, 0.0, REJECTED),  # on g_D's boundary in a populated state region: not kept
    (1.0, 0.0, KEPT_INLIER),  # inside g_D (a decision of 1, above 0)
    (0.0, -1.0, KEPT_STATE_OUTLIER),
    (1.0, -1.0, KEPT_INLIER),
])
def test_eq3_keeps_above_g_d_zero_or_below_g_s_zero(monkeypatch, g_d: float, g_s: float,
                                                    reason: str) -> None:
    """Eq. (3) at decisions of exactly 0: keep iff g_D > 0 or g_S < 0 (g_D a stand-in fitted
    to nothing, g_S passed in)."""
    d, _ = make_demos(12, 0.0, 0)
    monkeypatch.setattr(pc, "fit_one_class", lambda x, *args: _constant(x.shape[1], g_d))
    res = consistency_filter(d.states, d.actions, FilterOptions(method="eq3"),
                             state_model=_constant(d.states.shape[1], g_s))
    np.testing.assert_array_equal(res.g_d, g_d)
    assert res.reasons == [reason] * 12
    assert list(res.keep) == [reason != REJECTED] * 12


def test_float32_states_are_judged_as_their_float64_values() -> None:
    """Eq. 3 judges the states in float64: a float32 array (4-byte floats, as an image
    pipeline may hand them) gets the decisions of its float64 copy, bit for bit (kept float32,
    the robust scaler's median and MAD round to float32 and g_S moves by ~1e-7)."""
    d, _ = make_demos(40, 0.1, 2)
    s32 = d.states.astype(np.float32)
    opt = FilterOptions(method="eq3")
    got = consistency_filter(s32, d.actions, opt)
    want = consistency_filter(s32.astype(np.float64), d.actions, opt)
    np.testing.assert_array_equal(got.g_s, want.g_s)
    np.testing.assert_array_equal(got.g_d, want.g_d)


def test_the_summary_of_no_demonstrations_estimates_no_contamination() -> None:
    s = _result([], []).summary()
    assert (s["n_kept"], s["n_rejected"], s["estimated_contamination"]) == (0, 0, 0.0)


# ------------------------------------------------------------------- the one-class subsamples


def test_the_one_class_svm_searches_and_fits_seeded_subsamples_at_scale(monkeypatch) -> None:
    """Above SEARCH_MAX_ROWS the γ search sees a seeded random subsample of that many rows,
    above FIT_MAX_ROWS the fit one of that many (limits lowered so a test can cross them)."""
    from sklearn.svm import OneClassSVM

    monkeypatch.setattr(pc, "SEARCH_MAX_ROWS", 40)
    monkeypatch.setattr(pc, "FIT_MAX_ROWS", 60)
    x = np.random.default_rng(7).normal(0, 1, (100, 3))
    m = fit_one_class(x, 0.1, seed=3)
    assert all(r["heldout_outliers"] == pytest.approx(r["heldout_share"] * 40)
               for r in m.search)
    assert any(r["heldout_outliers"] for r in m.search)
    z = m.scaler.transform(x)
    rng = np.random.default_rng(3)
    rng.choice(100, 40, False)  # the search's draw comes first
    ref = OneClassSVM(kernel="rbf", gamma=m.gamma, nu=0.1).fit(z[rng.choice(100, 60, False)])
    np.testing.assert_allclose(m.support_vectors, ref.support_vectors_)
    np.testing.assert_allclose(m.dual_coef, ref.dual_coef_[0])


def test_at_exactly_the_subsample_limits_every_row_is_used_in_its_order(monkeypatch) -> None:
    """At exactly SEARCH_MAX_ROWS and FIT_MAX_ROWS rows (lowered to 40) nothing is drawn: the
    search's held-out counts are scikit-learn's on the rows' own folds, and the fit is
    scikit-learn's on the rows as given (support vectors in their order)."""
    monkeypatch.setattr(pc, "SEARCH_MAX_ROWS", 40)
    monkeypatch.setattr(pc, "FIT_MAX_ROWS", 40)
    x = np.random.default_rng(8).normal(0, 1, (40, 3))
    factors = (0.5, 2.0, 8.0)
    m = fit_one_class(x, 0.1, factors, seed=3)
    z = m.scaler.transform(x)
    folds = list(KFold(n_splits=5, shuffle=True, random_state=3).split(z))
    want = [sum(int(np.sum(OneClassSVM(gamma=f / 3, nu=0.1).fit(z[tr]).predict(z[va]) == -1))
                for tr, va in folds) for f in factors]
    assert [r["heldout_outliers"] for r in m.search] == want
    ref = OneClassSVM(gamma=m.gamma, nu=0.1).fit(z)
    np.testing.assert_array_equal(m.support_vectors, ref.support_vectors_)
    np.testing.assert_array_equal(m.dual_coef, ref.dual_coef_[0])


@pytest.mark.parametrize(("options", "field", "names"), [
    ({"method": "median"}, "method", "one of ('residual', 'eq3'), got 'median'"),
    ({"cutoff": 0.0}, "cutoff", "positive number of robust σ"),
    ({"cutoff": float("inf")}, "cutoff", "positive number of robust σ"),
    ({"iterations": 0}, "iterations", ">= 1"),
    ({"residual_c": 0.0}, "residual_c", "residual_gamma_factor must be > 0"),
    ({"residual_gamma_factor": 0.0}, "residual_c", "residual_gamma_factor must be > 0"),
    ({"nu_d": 0.0}, "nu_d", "in (0, 1), got 0.0"),
    ({"nu_s": 1.0}, "nu_s", "in (0, 1), got 1.0"),
    ({"representation": "polar"}, "representation", "'raw', 'relative' or 'published'"),
    ({"n_folds": 1}, "n_folds", ">= 2"),
    ({"gamma_factors": ()}, "gamma_factors", "positive and non-empty"),
    ({"gamma_factors": (0.0, 1.0)}, "gamma_factors", "positive and non-empty"),
])
def test_a_bad_option_is_refused_naming_the_field_and_what_it_must_be(
        options: dict, field: str, names: str) -> None:
    with pytest.raises(ValueError) as err:
        FilterOptions(**options)
    message = str(err.value)
    assert message.startswith(f"FilterOptions.{field} ") and message.endswith(names), message


@pytest.mark.parametrize("options", [
    {"iterations": 1}, {"n_folds": 2}, {"residual_c": 0.5, "residual_gamma_factor": 0.5},
    {"nu_d": 0.5, "nu_s": 0.999}, {"representation": "raw"}, {"representation": "relative"},
    {"representation": "published"}, {"method": "eq3"}, {"gamma_factors": (0.5,)},
])
def test_the_smallest_and_every_named_option_is_accepted(options: dict) -> None:
    opt = FilterOptions(**options)
    assert all(getattr(opt, k) == v for k, v in options.items())


@pytest.mark.parametrize("cutoff", [0.5, 1.0, 1e-3])
def test_any_positive_cutoff_is_accepted(cutoff: float) -> None:
    """The cutoff is a positive number of robust σ; below 1 is strict, not invalid."""
    assert FilterOptions(cutoff=cutoff).cutoff == cutoff
