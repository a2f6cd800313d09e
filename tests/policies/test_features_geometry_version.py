"""The state's geometry is versioned (``policies.columns.STATE_GEOMETRY``): a model trained on
states of another geometry is refused by name, never applied to numbers that mean other
lengths and other points b, c.

``data/model-trained-before-extents`` is a model written by cellctl before length and width
became the footprint's extents (moment-equivalent ellipse axes, b and c at a ± l/4): its
model.json has no ``state_geometry``, which means version 1.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl.core.errors import PolicyError
from policies.artifact import read_model, write_model
from policies.augment import AugmentOptions
from policies.columns import STATE_GEOMETRIES, STATE_GEOMETRY
from policies.policy import Policy
from policies.svr import GridOptions
from policies.synthetic import make_demos, sample_states
from policies.train import TrainOptions, train

OLD = Path(__file__).parent / "data" / "model-trained-before-extents"


def test_a_model_trained_before_the_extents_is_refused_naming_its_version() -> None:
    assert "state_geometry" not in read_model(OLD)[1]
    with pytest.raises(PolicyError) as ei:
        Policy.load(OLD)
    msg = str(ei.value)
    assert "geometry version 1" in msg and STATE_GEOMETRIES[1] in msg
    assert f"version {STATE_GEOMETRY}" in msg and "retrain" in msg


def _rewrite(tmp_path: Path, geometry: Any) -> Path:
    arrays, meta, report, _ = read_model(OLD)
    meta = dict(meta, state_geometry=geometry)
    out = tmp_path / f"m-{geometry}"
    write_model(out, arrays, meta, report)
    return out


@pytest.mark.parametrize("geometry, loads, says", [
    (STATE_GEOMETRY, True, ""),
    (1, False, STATE_GEOMETRIES[1]),
    (99, False, "version 99 (unknown)"),
    ("2", False, "version '2' (unknown)"),
])
def test_only_the_current_geometry_loads(tmp_path: Path, geometry: Any, loads: bool,
                                         says: str) -> None:
    """The same arrays load once the model says it was trained on this geometry: the version
    is what refuses the old file, nothing else in it."""
    d = _rewrite(tmp_path, geometry)
    if loads:
        p = Policy.load(d)
        assert p.predict(sample_states(3, np.random.default_rng(0))).shape == (3, 17)
    else:
        with pytest.raises(PolicyError, match="retrain") as ei:
            Policy.load(d)
        assert says in str(ei.value)


def test_training_records_the_geometry(tmp_path: Path) -> None:
    d, _ = make_demos(40, 0.0, seed=3)
    fast = TrainOptions(grid=GridOptions(c_grid=(1.0,), gamma_grid=(0.1,), n_folds=2),
                        augment=AugmentOptions(copies=0))
    train(d, tmp_path / "m", fast)
    assert read_model(tmp_path / "m")[1]["state_geometry"] == STATE_GEOMETRY
    Policy.load(tmp_path / "m")
