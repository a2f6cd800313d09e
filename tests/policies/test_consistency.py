"""Eq. (3) on planted inconsistencies: representation comparison, precision/recall, reasons."""

from __future__ import annotations

import numpy as np
import pytest

from policies.consistency import (
    KEPT_INLIER,
    KEPT_STATE_OUTLIER,
    REJECTED,
    FilterOptions,
    choose_gamma,
    consistency_filter,
    precision_recall,
)
from policies.synthetic import CONSISTENT, make_demos


@pytest.fixture(scope="module")
def planted():
    return make_demos(400, inconsistent_share=0.08, seed=11)


def test_relative_representation_separates_better(planted) -> None:
    demos, labels = planted
    bad = labels != CONSISTENT
    scores = {}
    for rep in ("raw", "relative"):
        res = consistency_filter(demos.states, demos.actions,
                                 FilterOptions(nu_d=0.1, representation=rep))
        p, r = precision_recall(~res.keep, bad)
        per_kind = {k: int(np.sum(~res.keep & (labels == k))) for k in sorted(set(labels))}
        print(f"{rep:>8}: precision {p:.2f} recall {r:.2f} rejected by kind {per_kind}")
        scores[rep] = (p, r)
    pl, rl = scores["relative"]
    f1 = {k: 2 * p * r / max(1e-9, p + r) for k, (p, r) in scores.items()}
    assert f1["relative"] > f1["raw"] + 0.2
    # "removes most of them" and does not throw away many good ones
    assert rl >= 0.8 and pl >= 0.65, scores


def test_reasons_and_state_outliers_are_kept(planted) -> None:
    demos, _ = planted
    s, a = demos.states.copy(), demos.actions.copy()
    # an extreme state (a huge lettuce far off) with an odd action: a state outlier, kept
    s[0, [0, 1, 3, 4, 5]] = [1500.0, 900.0, 400.0, 600.0, 450.0]
    a[0, 14:17] = 100.0
    res = consistency_filter(s, a, FilterOptions(nu_d=0.1))
    assert res.g_s[0] < 0 and res.keep[0]
    assert res.reasons[0] == KEPT_STATE_OUTLIER
    assert set(res.reasons) <= {KEPT_INLIER, KEPT_STATE_OUTLIER, REJECTED}
    for i, why in enumerate(res.reasons):
        assert (why == REJECTED) == (not res.keep[i])
        if why == REJECTED:
            assert res.g_d[i] <= 0 <= res.g_s[i]
    # eq. (3) exactly
    np.testing.assert_array_equal(res.keep, (res.g_d > 0) | (res.g_s < 0))


def test_gamma_search_criterion_is_meaningful() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(size=(300, 4))
    g, rows = choose_gamma(z, 0.1, (0.01, 0.1, 1.0, 10.0, 100.0), 5, 0)
    shares = {r["gamma"]: r["heldout_share"] for r in rows}
    # the extremes: a huge γ calls (nearly) every held-out point an outlier
    assert shares[100.0 / 4] > 0.9
    # the chosen γ's held-out share is the one closest to ν, and it is close
    assert abs(shares[g] - 0.1) == min(abs(v - 0.1) for v in shares.values())
    assert abs(shares[g] - 0.1) < 0.05


@pytest.mark.parametrize(("field", "value"), [("nu_d", 0.0), ("nu_s", 1.0),
                                              ("representation", "polar"), ("n_folds", 1)])
def test_filter_options_validate(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        FilterOptions(**{field: value})
