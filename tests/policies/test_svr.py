"""SVR grid search (vs naive GridSearchCV), constant outputs, fused inference == scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import make_scorer
from sklearn.model_selection import GridSearchCV, GroupKFold
from sklearn.svm import SVR

from policies.augment import AugmentOptions, augment
from policies.consistency import Scaler
from policies.representation import canonical_actions
from policies.svr import GridOptions, eps_loss, fit, from_sklearn, grid_search
from policies.synthetic import make_demos


@pytest.fixture(scope="module")
def data():
    d, _ = make_demos(90, 0.0, seed=5)
    a = canonical_actions(d.states, d.actions)
    s, a, g = augment(d.states, a, d.rows, AugmentOptions(copies=1), np.random.default_rng(1))
    return Scaler.fit(s).transform(s), Scaler.fit(a).transform(a), g


GRID = GridOptions(c_grid=(0.1, 1.0, 10.0, 100.0), gamma_grid=(0.003, 0.03, 0.3), n_folds=4)


def test_grid_choice_matches_naive_gridsearchcv(data) -> None:
    x, y, groups = data
    outputs = [0, 4, 6, 13, 14]  # p_x, d1_y (noise), d2_x, pre, spt_1
    res = grid_search(x, y[:, outputs], groups, GRID)
    # scikit-learn's own grouped folds from the groups, not the code's: a fold bug in
    # grouped_folds then shows as a loss that differs from scikit-learn's
    folds = list(GroupKFold(n_splits=GRID.n_folds).split(x, groups=groups))
    scorer = make_scorer(lambda t, p: eps_loss(t, p, GRID.epsilon), greater_is_better=False)
    for j, _k in enumerate(outputs):
        gs = GridSearchCV(SVR(kernel="rbf", epsilon=GRID.epsilon),
                          {"C": list(GRID.c_grid), "gamma": list(GRID.gamma_grid)},
                          scoring=scorer, cv=folds, n_jobs=1).fit(x, y[:, outputs[j]])
        naive_best = -gs.best_score_
        # naive CV loss of the setting we chose
        mask = ((np.asarray(gs.cv_results_["param_C"], float) == res.best_c[j])
                & (np.asarray(gs.cv_results_["param_gamma"], float) == res.best_gamma[j]))
        ours = -float(gs.cv_results_["mean_test_score"][mask][0])
        same = (gs.best_params_["C"], gs.best_params_["gamma"]) == (res.best_c[j],
                                                                     res.best_gamma[j])
        assert same or ours <= naive_best * 1.01, (j, gs.best_params_, res.best_c[j],
                                                   res.best_gamma[j], ours, naive_best)
        # and our own loss of the chosen point is that of scikit-learn's fit
        assert res.best_loss[j] == pytest.approx(ours, rel=1e-3, abs=1e-6)
    assert res.n_fits < len(outputs) * len(GRID.c_grid) * len(GRID.gamma_grid) * GRID.n_folds


def test_pruning_off_is_exhaustive(data) -> None:
    x, y, groups = data
    opt = GridOptions(c_grid=(0.1, 10.0), gamma_grid=(0.03,), n_folds=3, prune_after_rises=0,
                      max_iter=None)
    res = grid_search(x, y[:, :2], groups, opt)
    assert not np.isnan(res.losses).any()


def test_fused_equals_sklearn_predict(data) -> None:
    x, y, _ = data
    rng = np.random.default_rng(3)
    models = [SVR(kernel="rbf", C=float(rng.choice([1.0, 10.0])),
                  gamma=float(rng.choice([0.01, 0.1])), epsilon=0.1).fit(x, y[:, k])
              for k in range(y.shape[1])]
    fused = from_sklearn(models, x.shape[1])
    assert len({g for g, _, _ in fused.groups}) <= 2  # one kernel per distinct γ
    q = x[:50] + rng.normal(0, 0.3, (50, x.shape[1]))
    want = np.column_stack([m.predict(q) for m in models])
    np.testing.assert_allclose(fused.predict(q), want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fused.predict(q[0]), want[:1], rtol=0, atol=1e-9)  # single state


def test_fit_with_shared_kernel_equals_rbf_fit(data) -> None:
    x, y, _ = data
    c = np.full(y.shape[1], 10.0)
    g = np.where(np.arange(y.shape[1]) % 2 == 0, 0.03, 0.3)
    # tight solver tolerance: both then land on the same optimum, not just within libsvm's 1e-3
    fused, _ = fit(x, y, c, g, 0.1, tol=1e-8)
    want = np.column_stack([SVR(C=10.0, gamma=float(g[k]), epsilon=0.1, tol=1e-8)
                            .fit(x, y[:, k]).predict(x) for k in range(y.shape[1])])
    np.testing.assert_allclose(fused.predict(x), want, atol=1e-5)


def test_constant_output_predicts_the_constant(data) -> None:
    x, y, groups = data
    y2 = y[:, :3].copy()
    y2[:, 1] = 0.0  # a standardised constant column
    res = grid_search(x, y2, groups, GridOptions(c_grid=(1.0,), gamma_grid=(0.1,), n_folds=3))
    assert res.constant.tolist() == [False, True, False]
    fused, _ = fit(x, y2, res.best_c, res.best_gamma, 0.1)
    np.testing.assert_array_equal(fused.predict(x[:7])[:, 1], 0.0)


@pytest.mark.parametrize(("field", "value"), [("c_grid", ()), ("gamma_grid", (-1.0,)),
                                              ("n_folds", 1), ("max_iter", 0), ("epsilon", -1.0)])
def test_grid_options_validate(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        GridOptions(**{field: value})


def test_fused_predict_in_chunks_equals_one_batch(data, monkeypatch) -> None:
    x, y, _ = data
    fused, _ = fit(x, y[:, :4], np.full(4, 10.0), np.full(4, 0.1), 0.1)
    whole = fused.predict(x)
    monkeypatch.setattr(type(fused), "CHUNK", 7)
    np.testing.assert_allclose(fused.predict(x), whole, atol=1e-12)
