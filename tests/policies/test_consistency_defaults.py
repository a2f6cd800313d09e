"""The consistency filter as it ships: no option passed, only the defaults.

The other filter tests pass ν and the method explicitly, so they cannot notice a change to the
defaults the product uses (issue 15: the two ν defaults swapped took eq. (3)'s recall on planted
inconsistencies from 0.94 to 0.53 with every test green). Judged on the project's generator and
on the independent one (``tests/policies/messy_demos.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from policies.consistency import FilterOptions, consistency_filter, precision_recall
from policies.synthetic import CONSISTENT, make_demos
from tests.policies.messy_demos import OK, messy_set


@pytest.fixture(scope="module")
def synthetic() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d, labels = make_demos(400, inconsistent_share=0.08, seed=11)
    return d.states, d.actions, labels != CONSISTENT


@pytest.fixture(scope="module")
def independent() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s, a, kinds = messy_set(525, 0.1, seed=4, b_root_share=1.0)
    return s, a, kinds != OK


def _score(s: np.ndarray, a: np.ndarray, bad: np.ndarray, options: FilterOptions | None
           ) -> tuple[float, float]:
    res = consistency_filter(s, a, options)
    p, r = precision_recall(~res.keep, bad)
    print(f"precision {p:.2f} recall {r:.2f} ({int((~res.keep).sum())} rejected, "
          f"{int(bad.sum())} planted)")
    return p, r


def test_the_shipped_filter_finds_the_planted_demonstrations(independent) -> None:
    # what `cellctl train` runs when no filter option is given (measured 0.98 / 0.98)
    p, r = _score(*independent, None)
    assert p >= 0.9 and r >= 0.9


@pytest.mark.parametrize(("data", "min_precision", "min_recall"), [
    # measured with the shipped ν: 0.75 / 0.94 (synthetic), 0.63 / 0.71 (independent); with
    # the two ν swapped: recall 0.53 and 0.31
    ("synthetic", 0.65, 0.85),
    ("independent", 0.55, 0.6),
])
def test_eq3_with_its_shipped_nu_finds_the_planted_demonstrations(
        data: str, min_precision: float, min_recall: float, request) -> None:  # type: ignore[no-untyped-def]
    s, a, bad = request.getfixturevalue(data)
    p, r = _score(s, a, bad, FilterOptions(method="eq3"))
    assert p >= min_precision and r >= min_recall, (p, r)
