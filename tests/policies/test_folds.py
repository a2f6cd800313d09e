"""Cross-validation folds judged against a grouping the test builds itself.

The grid search must never validate on a copy of a demonstration it trained on
(docs/architecture.md, "Augmented copies and cross-validation folds"). The test keeps its own
record of which rows are copies of which demonstration, shuffles them the way augmented data
arrives, and checks the folds against that record, not against the code's own grouping."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from policies.svr import grouped_folds, grouped_subsample


def copies(n_demos: int, seed: int, max_copies: int = 4) -> tuple[np.ndarray, dict[int, set[int]]]:
    """Group labels of ``n_demos`` demonstrations with 1..max_copies rows each, rows shuffled;
    and, kept apart, the rows of each demonstration."""
    rng = np.random.default_rng(seed)
    ids = np.repeat(np.arange(n_demos) * 7 + 3, rng.integers(1, max_copies + 1, n_demos))
    rng.shuffle(ids)
    rows: dict[int, set[int]] = defaultdict(set)
    for i, g in enumerate(ids.tolist()):
        rows[g].add(i)
    return ids.astype(np.int64), dict(rows)


@pytest.mark.parametrize(("n_demos", "n_folds", "seed"), [(40, 5, 0), (23, 3, 1), (10, 10, 2),
                                                          (200, 5, 3)])
def test_no_demonstration_straddles_a_fold(n_demos: int, n_folds: int, seed: int) -> None:
    groups, rows = copies(n_demos, seed)
    folds = grouped_folds(groups, n_folds)
    assert len(folds) == n_folds
    n = len(groups)
    seen = np.zeros(n, int)
    for tr, va in folds:
        assert len(va) > 0 and len(tr) > 0
        assert not set(tr.tolist()) & set(va.tolist())
        assert sorted([*tr.tolist(), *va.tolist()]) == list(range(n))
        seen[va] += 1
        va_set = set(va.tolist())
        for demo, its_rows in rows.items():
            # a demonstration's copies are all in this validation fold or none of them
            assert its_rows <= va_set or not its_rows & va_set, (demo, sorted(its_rows))
    assert np.all(seen == 1)  # every row validated exactly once
    # the folds share the demonstrations out evenly (sizes within the largest demonstration)
    per_fold = [len({int(groups[i]) for i in va}) for _, va in folds]
    assert max(per_fold) - min(per_fold) <= max(len(r) for r in rows.values())


def test_too_few_demonstrations_for_the_folds_is_refused() -> None:
    groups, _ = copies(4, 0)
    with pytest.raises(ValueError, match="4 demonstrations cannot fill 5 folds"):
        grouped_folds(groups, 5)
    assert len(grouped_folds(groups, 4)) == 4


@pytest.mark.parametrize(("n_demos", "max_groups"), [(50, 20), (50, 50), (50, 80)])
def test_the_grouped_subsample_keeps_whole_demonstrations(n_demos: int,
                                                         max_groups: int) -> None:
    groups, rows = copies(n_demos, 5)
    pick = grouped_subsample(groups, max_groups, seed=1)
    assert np.all(np.diff(pick) > 0)  # original order, no repeats
    chosen = {int(groups[i]) for i in pick}
    assert len(chosen) == min(n_demos, max_groups)
    assert set(pick.tolist()) == set().union(*(rows[g] for g in chosen))
    # the same seed draws the same (a training run is reproducible); another seed draws other
    # demonstrations when there is a choice
    np.testing.assert_array_equal(grouped_subsample(groups, max_groups, seed=1), pick)
    other = {int(groups[i]) for i in grouped_subsample(groups, max_groups, seed=2)}
    assert (other != chosen) == (max_groups < n_demos)
