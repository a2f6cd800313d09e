"""Policy: predict / act / state_score on a trained artifact."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.core.errors import PolicyError
from policies.augment import AugmentOptions
from policies.policy import Policy
from policies.representation import minor_axis
from policies.svr import GridOptions
from policies.synthetic import intended_actions, make_demos, sample_states
from policies.train import TrainOptions, train

FAST = TrainOptions(grid=GridOptions(c_grid=(1.0, 10.0), gamma_grid=(0.01, 0.1), n_folds=3),
                    augment=AugmentOptions(copies=1))


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Policy:
    d, _ = make_demos(90, 0.05, seed=8)
    out = tmp_path_factory.mktemp("p") / "model"
    train(d, out, FAST)
    return Policy.load(out)


def test_predict_shapes_and_accuracy(policy: Policy) -> None:
    s = sample_states(30, np.random.default_rng(4))
    a = policy.predict(s)
    assert a.shape == (30, 17)
    assert policy.predict(s[0]).shape == (17,)
    np.testing.assert_allclose(policy.predict(s[0]), a[0], atol=1e-9)
    want = intended_actions(s, jitter=False)
    assert np.median(np.linalg.norm(a[:, :2] - want[:, :2], axis=1)) < 15.0  # mm


def test_act_builds_a_canonical_rotation(policy: Policy) -> None:
    rng = np.random.default_rng(5)
    for s in sample_states(20, rng):
        g = policy.act(s, ceiling=60.0)
        r = g.rotation
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0)
        assert g.d2 @ minor_axis(s)[0] >= 0  # the stated one of the two equivalent grasps
        assert g.d1[2] < -0.9  # top-down
        assert np.all((g.spt >= 5.0) & (g.spt <= 60.0))
        np.testing.assert_allclose(g.vector[3:6], r[:, 2])
        np.testing.assert_allclose(g.vector[6:9], r[:, 0])
        np.testing.assert_allclose(g.vector[14:], g.spt)
        assert g.vector.shape == (17,)


def test_pressure_ceiling_and_floor(policy: Policy) -> None:
    s = sample_states(1, np.random.default_rng(6))[0]
    raw = policy.predict(s)[14:17]
    low = float(raw.min()) - 1.0
    g = policy.act(s, ceiling=max(low, 5.5))
    assert np.all(g.spt <= max(low, 5.5))
    with pytest.raises(PolicyError, match="ceiling"):
        policy.act(s, ceiling=1.0)


# The shipped figures, written out rather than read off the code (a test that compared the
# clipped pressures with the code's own SPT_FLOOR moved with it and could not fail): 5 raw
# counts is the lowest threshold a close may get (TakkTile sensors rest within about ±3 counts
# of zero, cellctl/core/limits.py), 127 counts the top of the scale the cell relies on.
@pytest.mark.parametrize(("raw", "ceiling", "want"), [
    ((-3.0, 2.0, 40.0), None, (5.0, 5.0, 40.0)),      # below the floor: raised to 5 counts
    ((4.99, 5.0, 5.01), None, (5.0, 5.0, 5.01)),      # at the floor itself
    ((130.0, 126.9, 200.0), None, (127.0, 126.9, 127.0)),  # no ceiling given: saturation
    ((30.0, 61.0, 2.0), 60.0, (30.0, 60.0, 5.0)),     # an operator's ceiling and the floor
])
def test_act_clips_pressures_to_the_shipped_floor_and_scale(
        policy: Policy, monkeypatch: pytest.MonkeyPatch, raw: tuple[float, float, float],
        ceiling: float | None, want: tuple[float, float, float]) -> None:
    s = sample_states(1, np.random.default_rng(6))[0]
    a = policy.predict(s).copy()
    a[14:17] = raw
    monkeypatch.setattr(policy, "predict", lambda _s: a[None, :])
    g = policy.act(s, ceiling=ceiling)
    np.testing.assert_array_equal(g.spt, want)
    np.testing.assert_array_equal(g.vector[14:], want)


@pytest.mark.parametrize(("ceiling", "ok"), [(5.0, False), (5.01, True), (float("nan"), False),
                                             (float("inf"), False)])
def test_a_ceiling_must_lie_above_the_shipped_floor(policy: Policy, ceiling: float,
                                                    ok: bool) -> None:
    s = sample_states(1, np.random.default_rng(6))[0]
    if ok:
        assert np.all(policy.act(s, ceiling=ceiling).spt <= ceiling)
    else:
        with pytest.raises(PolicyError, match="ceiling"):
            policy.act(s, ceiling=ceiling)


def test_state_score_flags_out_of_distribution(policy: Policy) -> None:
    s = sample_states(10, np.random.default_rng(7))
    inside = np.asarray(policy.state_score(s))
    far = s[0].copy()
    far[[0, 1, 3, 4]] = [1800.0, 1500.0, 700.0, 900.0]
    assert policy.state_score(far) < 0
    assert np.mean(inside > 0) >= 0.7
    assert isinstance(policy.state_score(s[0]), float)


@pytest.mark.parametrize(("state", "words"), [(np.zeros(11), "12 values"),
                                              (np.full(12, np.nan), "NaN")])
def test_bad_states_are_refused(policy: Policy, state, words: str) -> None:
    with pytest.raises(PolicyError, match=words):
        policy.predict(state)
