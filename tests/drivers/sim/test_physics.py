"""Bruising from pressure and its duration, leaves relaxing in the carry, compliant tips."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.core.clock import FakeClock
from drivers.sim.config import WorldConfig
from drivers.sim.physics import dose_rate, relaxed_capacity
from drivers.sim.teacher import SimTeacher, execute_plan
from drivers.sim.world import World


@pytest.mark.parametrize(("peak", "rate"), [(50.0, 0.0), (85.0, 0.0), (90.0, 5.0)])
def test_dose_grows_only_above_the_share_of_the_limit(peak: float, rate: float) -> None:
    p = np.zeros((3, 9))
    p[1, 4] = peak
    assert dose_rate(p, 100.0, 0.85) == pytest.approx(rate)


def test_relaxed_capacity_falls_toward_the_share() -> None:
    assert relaxed_capacity(10.0, 0.0, 0.2, 1.5) == 10.0
    assert relaxed_capacity(10.0, 1.5, 0.2, 1.5) == pytest.approx(10 * (1 - 0.2 * (1 - np.e**-1)))
    assert relaxed_capacity(10.0, 100.0, 0.2, 1.5) == pytest.approx(8.0)


def _carry(tactile: dict[str, float]) -> tuple[str, list[str]]:
    w = World(WorldConfig(seed=11, tactile=tactile), FakeClock())  # type: ignore[arg-type]
    w.use_batch("test")
    tr = w.new_scene(3, t=0.0)
    ex = execute_plan(w, SimTeacher().intended(tr), t0=0.0)
    return ex.truth.outcome, [e[2] for e in ex.truth.events if e[1] in ("slipped", "bruised")]


def test_a_grip_that_relaxes_enough_slips_in_the_carry_not_at_lift() -> None:
    ok, _ = _carry({"relax_share": 0.0})
    assert ok == "success"
    out, why = _carry({"relax_share": 0.9, "relax_time": 0.2})
    assert out == "slipped" and any("in the carry" in m for m in why), why


def test_holding_near_the_limit_bruises_with_time_and_not_without() -> None:
    # the teacher's squeeze, held: bruises once the held share is below what it holds at
    assert _carry({"bruise_share": 1.0})[0] == "success"
    out, why = _carry({"bruise_share": 0.3, "bruise_dose": 5.0})
    assert out == "bruised" and any("dose" in m for m in why), why


@pytest.mark.parametrize(("shares", "visible"), [((0.0, 0.0), False), ((0.5, 0.5), True)])
def test_friction_and_bruise_limit_follow_what_the_camera_sees_by_their_share(
        shares: tuple[float, float], visible: bool) -> None:
    """The issue: per-head friction and bruising limit correlate with what the camera sees,
    not perfectly. Friction with how tall a head is for its footprint (height/width), the
    bruise limit with its size (volume); at share 0 each is the plain uniform draw it was
    (the same draws: every other property of every head is unchanged)."""
    from drivers.sim.config import LettuceRanges
    from drivers.sim.lettuce import make_batch

    fv, dv = shares
    heads = make_batch(400, 7, LettuceRanges(friction_visible=fv, damage_visible=dv))
    old = make_batch(400, 7, LettuceRanges(friction_visible=0.0, damage_visible=0.0))
    assert [(h.length, h.width, h.height, h.mass, h.root_stiffness) for h in heads] \
        == [(h.length, h.width, h.height, h.mass, h.root_stiffness) for h in old]
    tall = np.array([h.height / h.width for h in heads])
    fric = np.array([h.friction_scale for h in heads])
    vol = np.log([h.volume for h in heads])
    dmg = np.array([h.damage_limit for h in heads])
    r_f, r_d = np.corrcoef(tall, fric)[0, 1], np.corrcoef(vol, dmg)[0, 1]
    if visible:
        assert r_f < -0.3 and 0.4 < r_d < 0.95, (r_f, r_d)  # related, not determined
    else:
        assert abs(r_f) < 0.15 and abs(r_d) < 0.15, (r_f, r_d)
    assert fric.min() >= 0.8 and fric.max() <= 1.2 and dmg.min() >= 70.0 and dmg.max() <= 95.0


@pytest.mark.parametrize("field", ["friction_visible", "damage_visible"])
def test_a_visible_share_outside_0_to_1_is_refused_by_name(field: str) -> None:
    from cellctl.core.errors import ConfigError
    from drivers.sim.config import LettuceRanges

    with pytest.raises(ConfigError, match=field):
        LettuceRanges(**{field: 1.5})  # type: ignore[arg-type]
