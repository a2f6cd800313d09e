"""Demonstrations generated directly from the sim teacher's intentions, without teleoperation.

For each new scene the sim camera's frame becomes a state (``policies.features``, the same
extraction the supervisor runs) and the teacher's plan for the scene's ground truth becomes the
action: the grasp the teacher *means* to demonstrate, jitter and the configured share of
labelled inconsistent demonstrations included (paper §IV-A). This is what a teleoperated
demonstration records when the teacher executes the intention exactly; it takes milliseconds
per demonstration instead of a teleoperated cycle, so tests and benchmarks can train a small
policy in seconds. The teleoperated path (``cellctl.sim_teacher``) is what ``cellctl run``
uses for its first-use policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.sim.teacher import SimTeacher
from drivers.sim.world import World
from policies.dataset import Demonstrations


@dataclass
class DirectDemos:
    demos: Demonstrations
    labels: list[str] = field(default_factory=list)  # the teacher's label per row
    lettuces: list[int] = field(default_factory=list)  # index of the head in its batch
    skipped: dict[str, int] = field(default_factory=dict)  # feature refusals by reason


def direct_demos(world: World, teacher: SimTeacher, n: int, batch: str = "teach",
                 max_tries: int | None = None) -> DirectDemos:
    """``n`` demonstrations on ``world``'s ``batch`` (new scenes at the world's clock time).

    A scene whose frame the features refuse (e.g. a head cut by the image edge) is skipped and
    counted in ``skipped``, as a teacher would not demonstrate on it; after ``max_tries``
    scenes (default 3 n) fewer than ``n`` rows are returned rather than looping for ever."""
    from policies.features import FeatureError, extract_state

    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    world.use_batch(batch)
    ref = world.reference().depth
    states: list[NDArray[np.float64]] = []
    actions: list[NDArray[np.float64]] = []
    out = DirectDemos(Demonstrations(np.zeros((0, 12)), np.zeros((0, 17)),
                                     np.zeros(0, np.int64)))
    tries = 0
    limit = 3 * n if max_tries is None else max_tries
    while len(states) < n and tries < limit:
        tries += 1
        truth = world.new_scene()
        frame = world.capture(color=False)
        try:
            state = extract_state(frame.depth, ref, world.camera).state
        except FeatureError as err:
            reason = str(getattr(err, "reason", "feature_error"))
            out.skipped[reason] = out.skipped.get(reason, 0) + 1
            continue
        plan = teacher.plan(truth)
        states.append(np.asarray(state, float))
        actions.append(plan.action())
        out.labels.append(plan.label)
        out.lettuces.append(int(truth.lettuce_index))
    k = len(states)
    out.demos = Demonstrations(np.array(states).reshape(k, 12), np.array(actions).reshape(k, 17),
                               np.arange(k, dtype=np.int64))
    return out


__all__ = ["DirectDemos", "direct_demos"]
