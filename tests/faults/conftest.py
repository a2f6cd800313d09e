"""The model the fault scenarios' cell runs: the sim teacher's direct demonstrations on the
teaching batch, trained once per test session (a small one: the faults are under test)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def faults_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cellctl.core.clock import FakeClock
    from cellctl.teach.direct import direct_demos
    from drivers.sim.teacher import SimTeacher
    from drivers.sim.world import World
    from policies.train import TrainOptions, train

    out = tmp_path_factory.mktemp("faults-model") / "m"
    gen = direct_demos(World.from_options({"seed": 3}, FakeClock()),
                       SimTeacher(seed=4, inconsistent_share=0.06), 80)
    train(gen.demos, out, TrainOptions(seed=0))
    return out
