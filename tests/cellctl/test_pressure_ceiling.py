"""No sensor above the ceiling, and every threshold crossing stopped in its sample — checked
from the recordings alone (tests/cellctl/ceiling_check.py: the ``mcap`` library's own reader,
significant pressure recomputed by hand), over hundreds of closes through the real stack:

- the default rate (5), a higher rate (20), the host loaded by a busy-loop process beside the
  cell, and a hand that obeys every command 40–130 ms late and decelerates (the real ReFlex
  hand node); 330 closes in all, ~2 min on the 2-core machine (+ the 6 full cycles of
  tests/cellctl/test_embedded.py, checked the same way);
- ``-m slow``: 400 closes per condition (the figure in the README):
  ``.venv/bin/python -m pytest -q -m slow tests/cellctl/test_pressure_ceiling.py -s``.

The first tests show the check can fail: a recording with a sensor over the ceiling, a
crossing the bridge did not stop, a lost sample, is caught; ``cellctl logs summary`` reports
the same peaks and the same violation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl.core import config as cfgmod
from cellctl.mcap_io import summarize, summary_text
from cellctl.recorder import Recorder, config_metadata
from cellctl.settings import RecorderSettings
from drivers.messages import TactileSample
from tests.cellctl.ceiling_check import (
    DEFAULT,
    FAST,
    LATE,
    LATE_LEAD,
    LOADED,
    Condition,
    check_recording,
    check_recordings,
    run_closes,
)

CEILING = 100.0
PATTERN = np.array([0.35, 0.6, 0.9, 1.0, 0.8, 0.3, 0.5, 0.7, 0.4])


def _recording(tmp: Path, closes: list[list[tuple[float, bool]]], drop: int = -1) -> Path:
    """A supervisor-format recording: per close, samples (finger 1's peak, closing flag);
    threshold 50 on every finger. ``drop`` leaves that sample out (a lost sample)."""
    cfg = cfgmod.from_dict({"cell": {"cell_id": "t"}, "supervisor": {
        "pressure_ceiling": CEILING}}, source="<test>")
    rec = Recorder(tmp / "rec", RecorderSettings(images=False), cell_id="t",
                   metadata={"config": config_metadata(cfg)})
    rec.open()
    seq = 0
    for c, samples in enumerate(closes, start=1):
        rec.action(c, np.concatenate([np.zeros(14), [50.0, 50.0, 50.0]]))
        rec.transition("approached", "approach", "close_until_threshold", c)
        for peak, closing in [*samples, (samples[-1][0], False), (samples[-1][0], False)]:
            p = np.zeros((3, 9))
            p[0] = peak * PATTERN
            s = TactileSample(stamp=seq * 0.025, seq=seq, pressure=p.astype(np.float32),
                              contact=p > 4, flex=np.full(3, 1.0, np.float32),
                              closing=closing)
            if seq != drop:
                rec.tactile(s, [0.0, 0.0, 0.0])
            seq += 1
        rec.transition("closed", "close_until_threshold", "lift", c)
        rec.end_cycle()
    rec.close()
    return rec.files[0]


def test_the_check_passes_a_clean_recording_and_the_summary_agrees(tmp_path: Path) -> None:
    # close 1 stops in the sample whose spt (51) crosses 50; close 2 on a predicted ceiling
    ok = [(10.0, True), (40.0, True), (60.0, False)]
    path = _recording(tmp_path, [ok, [(20.0, True), (90.0, False)]])
    rep = check_recording(path)
    assert rep.problems == [] and len(rep.closes) == 2 and rep.peak == 90.0
    assert rep.closes[0].stop_crossed and rep.closes[0].stop_seq == 2
    s = summarize(path)["pressure"]
    assert s["ceiling"] == CEILING and s["closes"] == 2
    assert s["peak_in_closes"][0] == 90.0 and s["over_ceiling"] == []
    assert "none passed the ceiling" in summary_text(summarize(path))


@pytest.mark.parametrize(("closes", "drop", "expect"), [
    ([[(10.0, True), (101.0, False)]], -1, "> ceiling 100"),
    ([[(10.0, True), (80.0, True), (80.0, False)]], -1, "still reported closing"),
    ([[(10.0, True), (20.0, True), (30.0, False)]], 1, "missing from the recording"),
])
def test_the_check_catches_what_breaks_the_promise(tmp_path: Path, closes: Any, drop: int,
                                                   expect: str) -> None:
    rep = check_recording(_recording(tmp_path, closes, drop))
    assert any(expect in p for p in rep.problems), rep.problems


def test_a_close_stopped_in_its_first_sample_is_no_problem(tmp_path: Path) -> None:
    # a threshold already met when the close began: the bridge never reported closing
    rep = check_recording(_recording(tmp_path, [[(70.0, False), (70.0, False)]]))
    assert rep.problems == [] and rep.closes[0].immediate
    over = check_recording(_recording(tmp_path / "b", [[(105.0, False)]]))
    assert any("> ceiling" in p for p in over.problems)  # the ceiling still counts


def test_logs_summary_lists_every_close_over_the_ceiling(tmp_path: Path) -> None:
    path = _recording(tmp_path, [[(10.0, True), (40.0, False)],
                                 [(10.0, True), (108.0, False)],
                                 [(10.0, True), (104.0, False)]])
    s = summarize(path)
    over = s["pressure"]["over_ceiling"]
    assert [(o["cycle"], o["finger"], o["value"]) for o in over] == [(2, 0, 108.0),
                                                                    (3, 0, 104.0)]
    text = summary_text(s)
    assert "2 PASSED THE CEILING" in text and "cycle 2: finger 1 sensor 4 read 108" in text
    assert s["pressure"]["peak_in_closes"] == [108.0, 0.0, 0.0]


# ------------------------------------------------------------------ the real stack

CONDITIONS = [
    pytest.param(DEFAULT, 80, id="default-rate-5"),
    pytest.param(FAST, 120, id="rate-20"),
    pytest.param(LOADED, 50, id="loaded-host"),
    pytest.param(LATE, 80, id="hand-40-130ms-late"),
    pytest.param(LATE_LEAD, 40, id="hand-40-130ms-late-leading"),
]


def _assert_promise(cond: Condition, n: int, rep: Any, res: Any) -> None:
    over = np.asarray(res.overshoot)
    print(f"\n{cond.name}: {rep.line()}; stops {res.reasons}; {res.wall_s:.0f} s wall, "
          f"sim ran at {res.sim_s / max(res.wall_s, 1e-9):.1f}×; past the threshold after a "
          f"threshold stop: median {np.median(over) if over.size else float('nan'):.1f}, "
          f"max {over.max() if over.size else float('nan'):.1f} counts")
    assert len(rep.closes) == n, (len(rep.closes), n)
    assert rep.problems == [], rep.problems[:10]
    # both rules were exercised: the paper's threshold stop and the predictive ceiling
    assert res.reasons.get("threshold", 0) >= max(1, int(n * cond.threshold_share))
    assert res.reasons.get("ceiling", 0) >= n // 6
    assert rep.peak > 0.6 * rep.ceiling  # the fingers really pressed toward the ceiling


@pytest.mark.timeout(240)
@pytest.mark.parametrize(("cond", "n"), CONDITIONS)
async def test_no_sensor_passes_the_ceiling(cond: Condition, n: int, tmp_path: Path) -> None:
    res = await run_closes(cond, n, tmp_path)
    _assert_promise(cond, n, check_recordings(res.recordings), res)


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("cond", [DEFAULT, FAST, LOADED, LATE, LATE_LEAD], ids=lambda c: c.name)
async def test_no_sensor_passes_the_ceiling_soak(cond: Condition, tmp_path: Path) -> None:
    res = await run_closes(cond, 400, tmp_path, seed=7)
    _assert_promise(cond, 400, check_recordings(res.recordings), res)
