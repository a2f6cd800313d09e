"""The consistency filters on planted inconsistencies: eq. (3) as the paper states it (fixed ν)
and the residual test, judged on a demonstration generator written apart from the project
(``tests/policies/messy_demos.py``) in either b/c order; representation comparison, reasons."""

from __future__ import annotations

import numpy as np
import pytest

from policies.consistency import (
    KEPT_INLIER,
    KEPT_STATE_OUTLIER,
    REJECTED,
    REJECTED_RESIDUAL,
    RESIDUAL_COMPONENTS,
    FilterOptions,
    choose_gamma,
    consistency_filter,
    precision_recall,
    residual_components,
)
from policies.representation import canonical_states
from policies.synthetic import CONSISTENT, make_demos
from tests.policies.messy_demos import MISTAKES, OK, messy_set


@pytest.fixture(scope="module")
def planted():
    return make_demos(400, inconsistent_share=0.08, seed=11)


def test_relative_representation_separates_better(planted) -> None:
    demos, labels = planted
    bad = labels != CONSISTENT
    scores = {}
    for rep in ("raw", "relative"):
        res = consistency_filter(demos.states, demos.actions,
                                 FilterOptions(method="eq3", nu_d=0.1, representation=rep))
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
    res = consistency_filter(s, a, FilterOptions(method="eq3", nu_d=0.1))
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


@pytest.mark.parametrize(("field", "value"), [
    ("nu_d", 0.0), ("nu_s", 1.0), ("representation", "polar"), ("n_folds", 1),
    ("method", "median"), ("cutoff", 0.0), ("cutoff", float("nan")), ("iterations", 0),
    ("residual_c", 0.0)])
def test_filter_options_validate(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        FilterOptions(**{field: value})


# ----------------------------------------------------------------------------- residual test

def _judge(states, actions, kinds, options: FilterOptions) -> tuple[float, float, float]:
    res = consistency_filter(states, actions, options)
    p, r = precision_recall(~res.keep, kinds != OK)
    return p, r, float(np.mean(~res.keep))


# (planted share, share of rows whose b is the root end, demonstrations): 2 % on 1000 so that
# one miss is not a tenth of the planted ones
RESIDUAL_CASES = [(0.02, 1.0, 1000), (0.02, 0.5, 1000), (0.10, 0.5, 525), (0.30, 1.0, 525),
                  (0.30, 0.5, 525)]


@pytest.mark.parametrize(("share", "b_root", "n"), RESIDUAL_CASES)
def test_residual_filter_holds_at_any_contamination_and_bc_order(share: float, b_root: float,
                                                                 n: int) -> None:
    s, a, kinds = messy_set(n, share, seed=int(share * 100) + int(b_root * 10), b_root_share=b_root)
    p, r, removed = _judge(s, a, kinds, FilterOptions())
    # the baseline beside it: eq. (3) as the paper states it
    pb, rb, removed_b = _judge(s, a, kinds, FilterOptions(method="eq3",
                                                          representation="published"))
    per_kind = {k: int(np.sum(kinds == k)) for k in MISTAKES}
    print(f"planted {share:.0%} (b root {b_root:.0%}, {per_kind}): residual P {p:.2f} R {r:.2f} "
          f"removed {removed:.1%} | eq. 3 as published P {pb:.2f} R {rb:.2f} removed "
          f"{removed_b:.1%}")
    assert p >= 0.9 and r >= 0.9, (p, r)
    assert abs(removed - share) < 0.03  # the share removed follows the data ...
    assert 0.05 < removed_b < 0.2  # ... where a fixed ν removes about ν whatever they hold


def test_residual_filter_is_blind_to_which_end_the_file_calls_b() -> None:
    s, a, kinds = messy_set(400, 0.1, seed=5, b_root_share=1.0)
    swapped = s.copy()
    swapped[:, 6:8] *= -1.0
    swapped[:, [8, 9, 10, 11]] = s[:, [10, 11, 8, 9]]
    turned, which = canonical_states(swapped)
    assert which.all()
    np.testing.assert_allclose(turned, s, atol=1e-12)
    mixed = np.where((np.arange(len(s)) % 2 == 0)[:, None], s, swapped)
    r1 = consistency_filter(s, a)
    r2 = consistency_filter(mixed, a)
    np.testing.assert_array_equal(r1.keep, r2.keep)
    # the wrong-end grasps in particular are seen in the mixed file
    we = kinds == "wrong_end"
    assert np.mean(~r2.keep[we]) >= 0.9


def test_residual_reasons_name_the_group_that_is_off() -> None:
    s, a, kinds = messy_set(300, 0.12, seed=8, b_root_share=0.5)
    res = consistency_filter(s, a)
    assert res.method == "residual" and res.scores is not None and res.z is not None
    want = {"along_axis": "orientation", "pressure_off": "pressure",
            "missed_centre": "position", "wrong_end": "position"}
    hits = 0
    for i in np.flatnonzero(~res.keep):
        why = res.reasons[i]
        assert why.startswith(REJECTED_RESIDUAL), why
        if kinds[i] in want:
            hits += want[kinds[i]] in why
    assert hits >= 0.9 * np.sum(~res.keep & (kinds != OK))
    np.testing.assert_array_equal(res.keep, (res.g_d > 0) | (res.g_s < 0))
    summary = res.summary()
    assert summary["method"] == "residual"
    assert summary["estimated_contamination"] == pytest.approx(np.mean(~res.keep))
    assert set(summary["robust_scale"]) == set(RESIDUAL_COMPONENTS)


def test_residual_filter_keeps_a_lone_extreme_state() -> None:
    s, a, _ = messy_set(300, 0.0, seed=9, b_root_share=1.0)
    s[0, [0, 1, 3, 4, 5]] = [1500.0, 900.0, 400.0, 600.0, 450.0]  # far off, huge
    a[0, 14:17] = 100.0  # and an odd action: nobody else tells what was intended there
    res = consistency_filter(s, a)
    assert res.g_s[0] < 0 and res.keep[0] and res.reasons[0] == KEPT_STATE_OUTLIER
    assert np.mean(res.g_s < 0) < 0.02  # uniformly spread states: hardly any is "sparse"


def test_a_jitter_free_teacher_is_not_divided_by_zero() -> None:
    s, a, _ = messy_set(120, 0.0, seed=2, b_root_share=1.0, jitter=0.0)
    res = consistency_filter(s, a)
    assert np.all(np.isfinite(res.scores))
    assert res.keep.mean() > 0.95


@pytest.mark.parametrize("method", ["eq3", "residual"])
def test_the_summary_reports_what_the_filter_did(planted, method: str) -> None:
    """The training report's filter section (report.json, `cellctl train`'s output) states the
    filter's own outcome: every figure read back from the result, counted here on its own."""
    demos, _ = planted
    opts = FilterOptions(method=method, nu_d=0.1, nu_s=0.05, representation="relative")
    res = consistency_filter(demos.states, demos.actions, opts)
    s = res.summary()
    n = len(demos.states)
    rejected = sum(1 for why in res.reasons if why not in (KEPT_INLIER, KEPT_STATE_OUTLIER))
    assert (s["method"], s["representation"]) == (method, "relative")
    assert (s["n_kept"], s["n_rejected"]) == (n - rejected, rejected) and 0 < rejected < n
    assert s["estimated_contamination"] == pytest.approx(rejected / n)
    assert s["n_state_outliers"] == sum(1 for g in res.g_s if g < 0)
    assert s["n_d_outliers"] == sum(1 for g in res.g_d if g <= 0)
    assert s["nu_s"] == 0.05 and s["gamma_s"] == res.model_s.gamma > 0
    assert s["gamma_search_s"] == res.model_s.search
    if method == "eq3":
        assert res.model_d is not None
        assert (s["nu_d"], s["gamma_d"], s["gamma_search_d"]) == (
            0.1, res.model_d.gamma, res.model_d.search)
        assert "cutoff" not in s and "robust_scale" not in s
    else:
        assert "nu_d" not in s
        assert s["cutoff"] == 3.0 and s["rejected_per_round"] == res.rounds
        assert list(s["robust_scale"]) == list(RESIDUAL_COMPONENTS)
        assert res.scale is not None
        assert s["robust_scale"] == {k: round(float(v), 5)
                                     for k, v in zip(RESIDUAL_COMPONENTS, res.scale, strict=True)}


@pytest.mark.parametrize(("rejected", "bad", "expected"), [
    ([1, 1, 0, 0, 0], [1, 0, 1, 0, 0], (0.5, 0.5)),
    ([1, 1, 1, 0, 0], [1, 1, 0, 0, 0], (2 / 3, 1.0)),
    ([0, 0, 0, 0, 0], [1, 0, 0, 0, 0], (0.0, 0.0)),  # nothing rejected: no division by zero
    ([1, 0, 0, 0, 0], [0, 0, 0, 0, 0], (0.0, 0.0)),  # nothing to find
])
def test_precision_and_recall_by_hand(rejected: list[int], bad: list[int],
                                      expected: tuple[float, float]) -> None:
    got = precision_recall(np.array(rejected, bool), np.array(bad, bool))
    assert got == pytest.approx(expected)


@pytest.mark.parametrize(("length", "width", "along", "across"), [
    (200.0, 100.0, 20.0, 10.0),
    (1.5, 1.25, 0.15, 0.125),  # a tiny object (under 2 mm) still in its own size
    (0.5, 0.0, 0.1, 0.1),  # under 1 mm (a zero width): per mm, never a zero
])
def test_position_residuals_go_back_to_mm_along_length_and_width(
        length: float, width: float, along: float, across: float) -> None:
    """The relative position error is in fractions of the object's length (x) and width (y):
    0.1 of a 200 mm long, 100 mm wide object is 20 mm along and 10 mm across; the length and
    width are floored at 1 mm, as relative_actions divides by them."""
    s = np.zeros((1, 12))
    s[0, 4], s[0, 5] = length, width  # l, w (canonical state columns)
    rel = np.zeros((1, 17))
    rel[0, 3:12] = [0, 0, -1, 1, 0, 0, 0, -1, 0]  # a proper top-down frame
    pred = rel.copy()
    rel[0, 0:3] = [0.1, 0.1, 5.0]
    rel[0, 12:17] = [0.5, 0.25, 2.0, 3.0, 4.0]
    r = residual_components(s, rel, pred)
    np.testing.assert_allclose(r[0], [along, across, 5.0, 0, 0, 0, 0.5, 0.25, 2.0, 3.0, 4.0],
                               atol=1e-9)


def test_the_filter_is_deterministic_for_a_seed(planted) -> None:
    demos, _ = planted
    a = consistency_filter(demos.states, demos.actions, FilterOptions(seed=3))
    b = consistency_filter(demos.states, demos.actions, FilterOptions(seed=3))
    np.testing.assert_array_equal(a.keep, b.keep)
    np.testing.assert_array_equal(a.g_d, b.g_d)
