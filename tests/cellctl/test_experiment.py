"""``cellctl experiment paper --quick``: the study end to end on small numbers — teaching,
three trainings, Table I against the teacher's intent, the Fig. 7 protocol through the full
supervisor for the learned policies, the baselines and the teacher, sweeps — and a report
whose numbers are the run's: recomputed here from the raw trials and labels in results.json."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from cellctl.experiment.baselines import CentroidRule
from cellctl.experiment.study import CONSTANT_ROW, StudyConfig, run_study
from cellctl.experiment.trials import CAUSES, Schedule, failure_cause
from drivers.sim.config import WorldConfig
from policies.consistency import precision_recall


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("study")
    # smaller than --quick (the default suite's budget): the structure is the same
    cfg = StudyConfig.quick(n_demos=60, test_heads=2, poses=1, eval_scenes=20,
                            sweep_contamination=(0.2,), sweep_demos=(),
                            sweep_filters=("residual", "none"), sweep_heads=1)
    lines: list[str] = []
    res = run_study(cfg, out, lines.append)
    assert any("Fig. 7 protocol" in line for line in lines)  # progress was reported
    return out, res


@pytest.mark.timeout(600)
def test_quick_study_writes_a_report_whose_numbers_come_from_the_run(study: tuple[Path, dict]
                                                                     ) -> None:
    out, _ = study
    for name in ("report.md", "results.json", "config.json", "fig7_per_lettuce.png",
                 "sweep_contamination.png"):
        assert (out / name).is_file(), name
    assert (out / "fig7_per_lettuce.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "results.json").read_text())
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["n_demos"] == 60 and cfg["seed"] == 0
    md = (out / "report.md").read_text()
    for heading in ("## Table I", "## Fig. 7", "## Sweeps", "## Verdict", "## Teaching"):
        assert heading in md
    # Fig. 7 rows: recomputed from the raw trials, found in the report's table
    for name, fig in res["fig7"].items():
        trials = fig["trials"]
        assert len(trials) == 2 and [t["lettuce"] for t in trials] == [0, 1]
        ok = sum(t["outcome"] == "success" for t in trials)
        bruised = sum(t["bruised"] for t in trials)
        assert fig["successes"] == ok and fig["bruised"] == bruised
        assert sum(fig["causes"].values()) == 2 and set(fig["causes"]) == set(CAUSES)
        assert f"| {name} | {ok}/2 ({round(100 * ok / 2)} %) | {bruised} |" in md, name
    # every policy saw the same heads and poses (the schedule), the baselines among them
    assert {"baseline: constant threshold", "baseline: centroid rule",
            "reference: teacher's intent", "learned (residual filter)"} <= set(res["fig7"])
    # the filter's precision/recall: recomputed from the planted labels and the rejected rows
    labels = res["teaching"]["labels"]
    f = res["filters"]["residual"]
    rej = np.zeros(len(labels), bool)
    rej[f["rejected_rows"]] = True
    p, r = precision_recall(rej, np.array([lb != "consistent" for lb in labels]))
    assert (p, r) == pytest.approx((f["precision"], f["recall"]))
    assert re.search(rf"\| residual \| {f['planted']} \| {f['rejected']} \| {f['caught']} \| "
                     rf"{p:.2f} \| {r:.2f} \|", md)
    # Table I rows exist for the three trainings and a sweep row per point and filter, the
    # constant-threshold baseline's beside them, the centroid rule once for every point
    assert {"residual", "eq3", "none"} <= set(res["table_i"])
    sw = res["sweeps"]
    assert [r["filter"] for r in sw["contamination"]] == ["residual", "none", CONSTANT_ROW]
    assert sw["demos"] == []
    for r in [*sw["contamination"], sw["centroid"]]:
        assert r["n_trials"] == 1 and r["successes"] in (0, 1)
        assert r["success_rate"] == r["successes"] / r["n_trials"]
    base = sw["contamination"][2]
    assert base["spt"] > 0 and "r2" not in base and base["pose_of"] == "residual"
    assert sw["centroid"]["spt"] == pytest.approx(res["baselines"]["constant_spt"])
    assert (f"| {base['share']:.0%} ({base['planted']}) | {CONSTANT_ROW} (residual's pose, "
            f"{base['spt']:.1f}) | — | — | — | — | — | {base['successes']}/1 ") in md
    assert (f"| every point | baseline: centroid rule ({sw['centroid']['spt']:.1f}; learns "
            f"nothing, run once) |") in md
    assert "minus the best no-learning baseline" in md


STATES = {"idle", "capture", "predict", "approach", "close_until_threshold", "lift", "place",
          "verify", "fault", "aborted", "paused", "stopped"}


def test_each_trial_records_where_its_peak_was(study: tuple[Path, dict]) -> None:
    out, _ = study
    res = json.loads((out / "results.json").read_text())
    md = (out / "report.md").read_text()
    assert "### Where each bruised cycle peaked" in md
    for name, fig in res["fig7"].items():
        for t in fig["trials"]:
            # the true peak: inside the cycle, in a supervisor state, on one of the 27 sensors
            assert 0.0 <= t["peak_t"] < 60.0, (name, t["peak_t"])
            assert t["peak_phase"] in STATES and t["peak_phase"] != "idle", t["peak_phase"]
            assert t["peak_world_state"] in {"on_table", "held", "placed", "dropped"}
            assert 0 <= t["peak_finger"] < 3 and 0 <= t["peak_sensor"] < 9
            # the reading the cell saw: the hand's raw samples, clipped at 127 counts
            assert t["reading_peak"] <= 127 and 0.0 <= t["reading_t"] < 60.0
            assert t["reading_phase"] in STATES
            if t["peak_pressure"] > 20:  # a real contact: the reading is near the truth
                assert abs(t["reading_peak"] - min(t["peak_pressure"], 127)) < 12
            if t["bruised"]:
                assert f"| {name} | {t['cycle']} | {t['lettuce']} |" in md
            # the grip guard's count and the highest reading it saw (it watches from the
            # close's end to the release: a head carried to the place point was seen)
            assert t["hold_reliefs"] >= 0 and 0.0 <= t["hold_peak"] <= 127.0
            if t["outcome"] == "success":
                assert t["hold_peak"] > 0.0, (name, t["cycle"])


def test_peak_lines_and_phase_at_explain_a_bruise() -> None:
    from cellctl.experiment.report import peak_lines
    from cellctl.experiment.trials import phase_at

    timeline = [(10.0, "capture"), (11.0, "approach"), (13.5, "close_until_threshold"),
                (15.0, "lift")]
    assert [phase_at(timeline, x) for x in (9.0, 10.0, 13.49, 13.5, 99.0)] == [
        "", "capture", "approach", "close_until_threshold", "lift"]
    row = {"cycle": 28, "lettuce": 6, "bruised": True, "damage_limit": 81.0,
           "peak_pressure": 680.4, "peak_t": 5.25, "peak_phase": "lift",
           "peak_world_state": "held", "peak_finger": 2, "peak_sensor": 5,
           "peak_closing": False, "reading_peak": 127.0, "reading_t": 5.25,
           "reading_phase": "lift", "reading_finger": 2, "reading_sensor": 5}
    lines = peak_lines({"fig7": {"learned, no filter": {"trials": [row, {**row, "bruised":
                                                                         False}]}}})
    assert len(lines) == 3  # header, rule, the one bruised row
    assert lines[2] == ("| learned, no filter | 28 | 6 | 81 | 680 at 5.25 s, lift, finger 3 "
                        "sensor 6 | held | no | 127 at 5.25 s, lift, finger 3 sensor 6 | — |")
    guarded = peak_lines({"fig7": {"x": {"trials": [{**row, "hold_reliefs": 2,
                                                      "hold_peak": 118.4}]}}})
    assert guarded[2].endswith("| 127 at 5.25 s, lift, finger 3 sensor 6 | 2, 118 |")
    assert peak_lines({"fig7": {"x": {"trials": [{**row, "bruised": False}]}}}) == [
        "No cycle bruised a head."]


def test_quick_stays_within_a_few_minutes_of_cycles() -> None:
    """``--quick`` is the CI size: count what it runs through the supervisor (each cycle ~2–4 s
    of wall time on the loaded 2-core machine, each run of the cell ~3 s to start)."""
    cfg = StudyConfig.quick()
    fig7 = len(cfg.fig7_policies) * cfg.test_heads * cfg.poses
    points = len(cfg.sweep_contamination) + len(cfg.sweep_demos)
    runs = points * (len(cfg.sweep_filters) + 1) + 1  # + the constant per point, the centroid
    sweep = runs * cfg.sweep_heads * cfg.sweep_poses
    assert cfg.sweep_heads > 0  # the sweeps' baselines run in --quick too
    assert fig7 + sweep <= 70 and len(cfg.fig7_policies) + runs <= 20


def test_schedule_is_the_same_for_every_policy_and_inside_the_pick_area() -> None:
    area = WorldConfig().pick_area
    a, b = Schedule.make(3, 2, area, seed=4), Schedule.make(3, 2, area, seed=4)
    assert a == b and len(a) == 6 and a != Schedule.make(3, 2, area, seed=5)
    assert all(area[0] < s.x < area[1] and area[2] < s.y < area[3] for s in a.items)


@pytest.mark.parametrize(("outcome", "verdict", "u", "v", "ang", "cause"), [
    ("success", "success", 30.0, 0.0, 2.0, "success"),
    ("bruised", "success", 30.0, 0.0, 2.0, "bruised"),
    ("slipped", "failed", -40.0, 0.0, 2.0, "wrong_end"),
    ("slipped", "failed", 30.0, 0.0, 60.0, "orientation"),
    ("slipped", "failed", 30.0, 90.0, 5.0, "position"),
    ("slipped", "failed", 30.0, 5.0, 5.0, "slip"),
    ("on_table", "failed", 30.0, 5.0, 5.0, "missed"),
    ("on_table", "fault", 30.0, 5.0, 5.0, "fault"),
    ("dropped", "failed", 30.0, 5.0, 5.0, "dropped"),
])
def test_failure_causes_follow_the_papers_terms(outcome: str, verdict: str, u: float, v: float,
                                                ang: float, cause: str) -> None:
    assert failure_cause(outcome, verdict, u, v, ang, half_width=60.0) == cause


def test_centroid_rule_grips_toward_the_root_across_the_major_axis() -> None:
    # a head along +x, root (b) at +x: x_a y_a z_a h_a l_a w_a cos sin h_b w_b h_c w_c
    state = np.array([550.0, 0.0, 60.0, 100.0, 250.0, 150.0, 1.0, 0.0, 110.0, 100.0, 70.0,
                      140.0])
    a = CentroidRule(spt=40.0).act(state, ceiling=100.0)
    assert a.position[0] == pytest.approx(550.0 + 0.18 * 250.0)
    assert abs(a.position[1]) < 1e-9 and abs(a.d2[0]) < 1e-9  # closes across the head
    assert np.all(a.spt == 40.0)
    # the same head with b and c swapped (θ + π) grips the same place
    flipped = state.copy()
    flipped[6], flipped[8:10], flipped[10:12] = -1.0, state[10:12], state[8:10]
    assert CentroidRule(spt=40.0).act(flipped, 100.0).position == pytest.approx(a.position)
