"""``cellctl run`` serving the no-learning centroid rule instead of the trained model: the
supervisor bench/bench_faults.py starts (through the fault harness's child runner) for its
baseline soak. The rule's one threshold (raw counts) comes from ``CELLCTL_BENCH_CENTROID_SPT``
(the teaching demonstrations' median, cellctl.experiment.baselines.median_threshold). Bench
only: ``[policy] model`` is still named in the config (the supervisor requires one) and is not
read."""

from __future__ import annotations

import os
import sys
from typing import Any

ENV = "CELLCTL_BENCH_CENTROID_SPT"


def main(args: list[str]) -> int:
    from cellctl import cli
    from cellctl.experiment.baselines import CentroidRule
    from policies.policy import Policy

    raw = os.environ.get(ENV, "")
    try:
        spt = float(raw)
    except ValueError:
        sys.exit(f"{ENV} must be the centroid rule's threshold in raw counts, got {raw!r}")

    def load(cls: Any, model_dir: Any) -> Any:  # the rule in place of the model named
        return CentroidRule(spt)

    Policy.load = classmethod(load)  # type: ignore[method-assign, assignment]
    return int(cli.main(args) or 0)
