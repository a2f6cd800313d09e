"""The embedded default end to end: sim world + three driver nodes + supervisor on loopback
zenoh in one process, with a small policy trained here from directly generated demonstrations
(``cellctl.teach.direct.direct_demos``: the sim teacher's intended grasps on the teaching batch).

The quick test runs a few cycles through ``cellctl.run.run_embedded`` and checks successes,
the MCAP recording (indexed reader, Foxglove schema names, the pressure ceiling read back from
it independently) and the printed summary. The slow
soak (``-m slow``; CI skips it) runs the paper's unseen test batch, 14 heads × 5 grasps, and
checks the supervisor's verify against the world's truth on every cycle.
"""

from __future__ import annotations

import asyncio
import collections
from pathlib import Path
from typing import Any

import pytest

from cellctl.core import aio
from cellctl.core.clock import FakeClock
from cellctl.run import EmbeddedOptions, embedded_config, run_embedded, summary_lines
from cellctl.teach.direct import direct_demos
from drivers.sim.teacher import SimTeacher
from drivers.sim.world import World
from tests.cellctl.ceiling_check import check_recordings

FOXGLOVE_SCHEMAS = {"foxglove.RawImage", "foxglove.CompressedImage", "foxglove.FrameTransforms",
                    "foxglove.PoseInFrame", "foxglove.SceneUpdate", "foxglove.Log"}
# sim time / wall time: the hand bridge's 40 Hz loop keeps up on a 2-core machine (the default)
RATE = EmbeddedOptions().rate


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from policies.train import TrainOptions, train

    out = tmp_path_factory.mktemp("model") / "m"
    world = World.from_options({"seed": 3}, FakeClock())
    gen = direct_demos(world, SimTeacher(seed=4, inconsistent_share=0.06), 80)
    assert len(gen.demos) == 80 and sum(lb != "consistent" for lb in gen.labels) < 20
    train(gen.demos, out, TrainOptions(seed=0))
    return out


def test_direct_demos_are_the_teachers_plans_on_the_teaching_batch() -> None:
    world = World.from_options({"seed": 5}, FakeClock())
    gen = direct_demos(world, SimTeacher(seed=1, inconsistent_share=0.0), 6)
    assert gen.demos.states.shape == (6, 12) and gen.demos.actions.shape == (6, 17)
    assert world.batch_name == "teach" and set(gen.labels) == {"consistent"}
    # the state's centroid is the head's, the action's grasp lies on it (mm)
    assert abs(gen.demos.states[:, :2] - gen.demos.actions[:, :2]).max() < 120
    with pytest.raises(ValueError, match="n must be"):
        direct_demos(world, SimTeacher(), 0)


def _schemas(path: str) -> tuple[set[str], int]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None, "the recording has no summary section (index)"
    assert summary.statistics is not None
    return {s.name for s in summary.schemas.values()}, summary.statistics.message_count


@pytest.mark.timeout(90)
async def test_embedded_run_completes_cycles_and_records(model_dir: Path, tmp_path: Path
                                                         ) -> None:
    opts = EmbeddedOptions(cycles=6, rate=RATE, model=model_dir, data_dir=tmp_path)
    result = await run_embedded(opts, echo=lambda _msg: None)
    st = result["status"]
    assert st["cycle_count"] == 6 and st["state"] == "idle", st.get("last_fault")
    assert st["successes"] >= 2, st
    assert result["recordings"], "no MCAP recording written"
    names, count = _schemas(result["recordings"][0])
    assert names >= FOXGLOVE_SCHEMAS and {"cellctl.State", "cellctl.Action"} <= names
    assert count > 100
    summ = result["summaries"][0]
    assert sum(summ["outcomes"].values()) == 6
    # the pressure promise, checked from the recording alone (tests/cellctl/ceiling_check.py)
    report = check_recordings(result["recordings"])
    assert len(report.closes) == 6 and report.problems == [], report.problems
    assert summ["pressure"]["over_ceiling"] == [] and summ["pressure"]["closes"] == 6
    lines = summary_lines(result)
    assert lines[0].startswith("cycles 6, successes ")
    assert any(line.startswith("recording: ") for line in lines)


class _LateInbox:
    """The supervisor's tactile inbox, its samples handed over ``late`` s (wall) late once
    per close: what a loaded host does to zenoh's delivery threads while the event loop, the
    bridge with it, runs on (measured beside 3 busy threads: the supervisor's receipt 0.3-1.6 s
    behind the publish, the world running on meanwhile)."""

    def __init__(self, inner: Any, decode: Any, late: float) -> None:
        self.inner, self.decode, self.late = inner, decode, late
        self.closing = False
        self.delayed = 0

    async def get(self) -> Any:
        raw = await self.inner.get()
        closing = bool(self.decode(raw).closing)
        if closing and not self.closing:
            self.delayed += 1
            await asyncio.sleep(self.late)  # wall time: the loop (and the sim) run on
        self.closing = closing
        return raw

    def undeclare(self) -> None:
        self.inner.undeclare()


@pytest.mark.timeout(90)
async def test_a_late_tactile_delivery_does_not_fault_the_embedded_cell(
        model_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """150 ms of wall time is well under the 0.5 s watchdog on a real cell; at rate 5 the sim
    world would run 0.75 s on while the supervisor sees nothing: the embedded clock holds the
    world to what the supervisor has taken (drivers.sim.clock.ViewLeash)."""
    from drivers.clients import HandClient

    inboxes: list[_LateInbox] = []
    real = HandClient.tactile

    def tactile(self: HandClient, maxsize: int = 512) -> Any:
        inboxes.append(_LateInbox(real(self, maxsize), self.decode, 0.15))
        return inboxes[-1]

    monkeypatch.setattr(HandClient, "tactile", tactile)
    opts = EmbeddedOptions(cycles=2, rate=RATE, model=model_dir, data_dir=tmp_path)
    result = await run_embedded(opts, echo=lambda _msg: None)
    st = result["status"]
    assert sum(i.delayed for i in inboxes) >= 2, "no close was delayed: the test tests nothing"
    assert st["cycle_count"] == 2 and st["state"] == "idle", st.get("last_fault")


@pytest.mark.slow
@pytest.mark.timeout(1200)
async def test_soak_unseen_batch_verify_matches_truth(model_dir: Path, tmp_path: Path) -> None:
    """14 unseen heads × 5 grasps (paper Fig. 7: 75 %), a fresh scene per cycle; verify must
    agree with the world on where the head went on every cycle."""
    rows = await soak(model_dir, tmp_path, cycles=70, rate=RATE)
    kinds = collections.Counter(r["truth"] for r in rows)
    placed_ok = sum((r["verdict"] == "success") == (r["state"] == "placed") for r in rows)
    print(f"unseen batch: {dict(kinds)}; verify agreed with the world {placed_ok}/{len(rows)}")
    assert len(rows) == 70 and placed_ok == 70, rows
    assert kinds["success"] >= 0.6 * 70, kinds


async def soak(model_dir: Path, data_dir: Path, cycles: int, rate: float,
               seed: int = 0) -> list[dict[str, Any]]:
    """The embedded cell, in process, a scheduled head per cycle; one row per cycle with the
    supervisor's verdict next to the world's truth (for the soak and for measurements)."""
    from cellctl.core.bus import BusConfig, open_session
    from cellctl.supervisor import build
    from drivers.simcell import sim_cell
    from policies.policy import Policy

    opts = EmbeddedOptions(cycles=cycles, rate=rate, seed=seed, model=model_dir,
                           data_dir=data_dir)
    cfg = embedded_config(opts)
    rows: list[dict[str, Any]] = []
    async with sim_cell(cfg, rate=rate, seed=seed) as cell:
        with open_session(BusConfig(connect=list(cell.bus.listen))) as session:
            world = cell.world
            world.use_batch("test")
            world.new_scene(0)
            policy: Any = Policy.load(model_dir)
            sup = build(cfg, session, policy, clock=cell.clock)
            sup.machine.max_consecutive_failures = cycles + 1  # measure, do not stop
            n_heads = len(world.batch)

            async def fresh(n: int) -> None:
                world.new_scene((n - 1) % n_heads)

            def record(ev: dict[str, Any]) -> None:
                if ev.get("kind") == "cycle":
                    t = world.truth
                    rows.append({"cycle": ev["cycle"], "verdict": ev["outcome"],
                                 "truth": t.outcome, "state": t.state,
                                 "lettuce": t.lettuce_index, "fault": ev.get("fault", "")})

            sup.before_cycle.append(fresh)
            sup.event_hooks.append(record)
            async with sup:
                await sup.wait_devices(15.0)
                await aio.wait_for(sup.run_cycles(cycles), timeout=cycles * 60.0)
    return rows
