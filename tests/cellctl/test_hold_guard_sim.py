"""The grip guard end to end on the simulated cell: the real supervisor, the sim world and its
driver nodes on loopback zenoh, the teacher's intended grasp as the policy (the guard, not the
grasp, is the subject).

A finger is made to creep into the held head as the carry begins (test-only injection
through the world's own hand command: one finger told to close further, as a hand whose
position loop drifts would). An independent subscriber on ``hand/tactile`` (its own zenoh
session, not the supervisor's monitor) measures how long the grip stays over the ceiling while
the head is held. Without the guard (main before it) the grip stays over the ceiling from the
creep until the release opens the hand — the whole carry; with it the supervisor eases the
finger and the grip is back under within a fraction of a second.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl.core.bus import BusConfig, Inbox, open_session
from cellctl.experiment.baselines import TeacherOracle
from cellctl.run import EmbeddedOptions, embedded_config
from cellctl.supervisor import build
from drivers.clients import HandClient
from drivers.simcell import sim_cell

RATE = EmbeddedOptions().rate
CREEP = 0.3  # rad finger 1 is told to close past where the close stopped it
CREEP_SPEED = 0.3  # rad/s: a slow drift, not a close (the sim's position moves go at 2)


@pytest.mark.timeout(120)
async def test_a_finger_creeping_into_a_held_head_is_eased_back_under_the_ceiling(
        tmp_path: Path) -> None:
    # the hand obeys at once here: the subject is the guard, not the command lag (with a lag
    # the drifting finger runs on past the sample the ease was computed from, and the sim world
    # lets go of a head whose finger opens more than 0.05 rad in one command)
    cfg = embedded_config(EmbeddedOptions(cycles=1, rate=RATE, seed=0, data_dir=tmp_path,
                                          overrides={"hand": {"command_lag_min": 0.0,
                                                              "command_lag_max": 0.0}}))
    ceiling = 100.0  # [supervisor] pressure_ceiling, the default
    marks: dict[str, float] = {}
    async with sim_cell(cfg, rate=RATE, seed=0) as cell:
        world = cell.world
        world.use_batch("test")
        world.new_scene(0)
        with open_session(BusConfig(connect=list(cell.bus.listen))) as session:
            tactile = Inbox(session, f"cell/{cfg.cell.cell_id}/hand/tactile", maxsize=8192)
            sup = build(cfg, session, TeacherOracle(world), clock=cell.clock)
            opened = sup.hand.open

            async def stamped_open() -> None:
                if "creep" in marks:  # the release (the first open is the homing's)
                    marks.setdefault("open", cell.clock.now())
                await opened()
            sup.hand.open = stamped_open  # type: ignore[method-assign]

            def creep(ev: dict[str, Any]) -> None:
                if ev.get("kind") != "transition" or ev["target"] != "place" or "creep" in marks:
                    return
                marks["creep"] = cell.clock.now()
                last = sup.tactile.last
                flex = np.asarray(last.flex, float) + np.array([CREEP, 0.0, 0.0])
                world.hand_position(flex, float(last.preshape), t=cell.clock.now(),
                                    speed=CREEP_SPEED)
            sup.event_hooks.append(creep)
            async with sup:
                await sup.wait_devices(timeout=15.0)
                status = await sup.run_cycles(1, timeout=90.0)
            samples = [HandClient.decode(tactile.queue.get_nowait())
                       for _ in range(tactile.queue.qsize())]
            tactile.undeclare()
    assert "creep" in marks and "open" in marks, (marks, status)
    held = [s for s in samples if marks["creep"] <= s.stamp <= marks["open"]]
    peaks = np.array([float(np.max(s.pressure)) for s in held])
    stamps = np.array([s.stamp for s in held])
    over = stamps[peaks >= ceiling]
    print(f"\nheld {len(held)} samples after the creep, {marks['open'] - marks['creep']:.2f} s; "
          f"peak {peaks.max():.0f}; {len(over)} over the ceiling "
          f"({(over.max() - over.min()) if over.size else 0:.2f} s); reliefs "
          f"{status.get('hold_reliefs')}; outcome {status['successes']} ok {status['state']} "
          f"{status['last_fault']}; true peak {world.truth.peak_pressure:.0f}")
    assert peaks.max() >= ceiling, "the creep did not squeeze past the ceiling"
    # main before the guard: 153 samples over, 3.8 s, peak 124 (until the release opened);
    # with it 3–28 samples over, 1–3 reliefs, peak 103–122 (9 runs)
    # eased back under: at most the guard's whole budget of samples over (5 steps of 6
    # settling samples + the debounce ≈ 40), where main's grip stayed over 4 times longer;
    # and under the ceiling for the last second before the release opens the hand
    assert len(over) <= 50, len(over)
    assert np.all(peaks[-40:] < ceiling), peaks[-40:].max()
    assert status["hold_reliefs"] >= 1 and status["state"] == "idle", status
