"""Augmentation keeps state and action consistent; it does not hurt the orientation outputs."""

from __future__ import annotations

import numpy as np
import pytest

from policies.augment import AugmentOptions, augment, flip, translate
from policies.representation import canonical_actions, minor_axis, relative_actions
from policies.svr import GridOptions
from policies.synthetic import intended_actions, make_demos, sample_states
from policies.train import TrainOptions, fit_policy, r2_table


@pytest.fixture(scope="module")
def demos():
    d, _ = make_demos(60, 0.0, seed=2)
    return d.states, canonical_actions(d.states, d.actions)


def test_transforms_preserve_the_grasp_relative_to_the_lettuce(demos) -> None:
    s, a = demos
    rel = relative_actions(s, a)
    s1, a1 = translate(s, a, np.array([37.0, -81.0]))
    np.testing.assert_allclose(relative_actions(s1, a1), rel, atol=1e-9)
    s2, a2 = flip(s, a)
    np.testing.assert_allclose(relative_actions(s2, a2), rel, atol=1e-9)
    # the flipped copy is still the canonical grasp (closing axis left of the root direction)
    assert np.all(np.sum(a2[:, 6:9] * minor_axis(s2), axis=1) >= 0)
    np.testing.assert_allclose(canonical_actions(s2, a2), a2)
    # TCP stays, the lettuce turns about it, flipping twice is the identity
    np.testing.assert_array_equal(a2[:, 0:3], a[:, 0:3])
    s3, a3 = flip(s2, a2)
    np.testing.assert_allclose(s3, s, atol=1e-9)
    np.testing.assert_allclose(a3, a, atol=1e-12)


def test_augment_shapes_ids_and_noise(demos) -> None:
    s, a = demos
    ids = np.arange(len(s)) + 100
    opt = AugmentOptions(copies=3, translate_mm=0.0, flip_probability=0.0, noise_mm=25.0)
    s4, a4, i4 = augment(s, a, ids, opt, np.random.default_rng(0))
    assert s4.shape == (4 * len(s), 12) and a4.shape == (4 * len(s), 17)
    np.testing.assert_array_equal(i4, np.tile(ids, 4))
    np.testing.assert_array_equal(a4, np.tile(a, (4, 1)))  # noise touches the state only
    noise = s4[len(s):] - np.tile(s, (3, 1))
    assert np.all(noise[:, 3:] == 0)
    assert 20 < np.std(noise[:, 0:3]) < 30
    off = augment(s, a, ids, AugmentOptions(enabled=False), np.random.default_rng(0))
    assert len(off[0]) == len(s)


def _orientation_r2(opt: TrainOptions, s, a, sv, av, flip_naively: bool = False) -> float:
    rng = np.random.default_rng(0)
    if flip_naively:
        # the trap: the hand flipped, the scene not — one state, two opposite targets
        a = a.copy()
        s = np.vstack([s, s])
        a = np.vstack([a, a * np.r_[np.ones(6), -np.ones(6), np.ones(5)]])
        ids = np.tile(np.arange(len(a) // 2), 2)
        fp = fit_policy(s, a, ids, TrainOptions(augment=AugmentOptions(enabled=False),
                                                grid=opt.grid), rng)
    else:
        fp = fit_policy(s, a, np.arange(len(s)), opt, rng)
    cols = r2_table(av, fp.predict(sv))["columns"]
    return float(np.mean([cols[c] for c in ("d2_x", "d2_y", "d3_x", "d3_y")]))


def test_augmentation_does_not_lower_orientation_accuracy(demos) -> None:
    s, a = demos
    rng = np.random.default_rng(9)
    sv = sample_states(80, rng)
    av = canonical_actions(sv, intended_actions(sv, jitter=False))
    grid = GridOptions(c_grid=(1.0, 10.0), gamma_grid=(0.01, 0.1), n_folds=3)
    with_aug = _orientation_r2(TrainOptions(grid=grid), s, a, sv, av)
    without = _orientation_r2(TrainOptions(grid=grid, augment=AugmentOptions(enabled=False)),
                              s, a, sv, av)
    naive = _orientation_r2(TrainOptions(grid=grid), s, a, sv, av, flip_naively=True)
    print(f"orientation (d2, d3) R²: augmented {with_aug:.3f}, none {without:.3f}, "
          f"naive hand-only flip {naive:.3f}")
    assert with_aug >= without - 0.01
    assert naive < with_aug - 0.3  # the trap is real, and this test would see it


@pytest.mark.parametrize(("field", "value"), [("copies", -1), ("translate_mm", -1.0),
                                              ("flip_probability", 1.5), ("noise_mm", -2.0)])
def test_augment_options_validate(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        AugmentOptions(**{field: value})
