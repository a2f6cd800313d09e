"""`cellctl train` / `cellctl predict` through cellctl.cli.main, and Table I on clean targets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cellctl.cli import main
from policies.columns import ACTION_COLUMNS, ACTION_GROUPS, STATE_COLUMNS
from policies.consistency import consistency_filter
from policies.representation import canonical_actions
from policies.synthetic import CONSISTENT, intended_actions, make_demos, sample_states
from policies.train import TrainOptions, fit_policy, r2_table


@pytest.fixture(scope="module")
def demo_csv(tmp_path_factory) -> tuple[Path, np.ndarray]:
    d, labels = make_demos(100, 0.1, seed=21)
    p = tmp_path_factory.mktemp("csv") / "demos.csv"
    d.to_csv(p)
    return p, labels


@pytest.fixture(scope="module")
def trained(demo_csv, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("out") / "model"
    assert main(["train", str(demo_csv[0]), "--out", str(out), "--seed", "3"]) == 0
    return out


def test_train_writes_report(trained: Path, demo_csv) -> None:
    _, labels = demo_csv
    r = json.loads((trained / "report.json").read_text())
    assert r["n_demos"] == 100
    assert r["n_kept"] == 100 - len(r["rejected"])
    assert all(0 <= i < 100 for i in r["rejected"])
    assert len(r["reasons"]) == 100
    assert [i for i, why in enumerate(r["reasons"]) if why.startswith("rejected")] == r["rejected"]
    # the rejected rows are mostly the planted ones, and most planted ones are rejected (a
    # precision bound alone passes a filter that rejects one planted row and nothing else)
    bad = labels != CONSISTENT
    rejected = np.zeros(len(labels), bool)
    rejected[r["rejected"]] = True
    precision = float(np.mean(bad[rejected])) if rejected.any() else 0.0
    recall = float(np.mean(rejected[bad]))
    print(f"train CLI filter: precision {precision:.2f} recall {recall:.2f} "
          f"({int(rejected.sum())} rejected, {int(bad.sum())} planted)")
    assert precision >= 0.6 and recall >= 0.7, (precision, recall)
    assert set(r["hyperparameters"]["per_output"]) == set(ACTION_COLUMNS)
    for model in ("consistent_only", "including_inconsistent"):
        groups = r["table_i"][model]["groups"]
        assert set(groups) == set(ACTION_GROUPS)
        for g in ("position", "pressure"):
            assert 0.5 < groups[g]["r2_mean"] <= 1.0 and groups[g]["r2_std"] >= 0
    assert {"filter_s", "grid_search_s", "total_s"} <= set(r["timings"])
    assert r["options"]["seed"] == 3


def test_predict_cli(trained: Path, tmp_path: Path, capsys) -> None:
    s = sample_states(7, np.random.default_rng(0))
    sp = tmp_path / "states.csv"
    np.savetxt(sp, s, delimiter=",", header=",".join(STATE_COLUMNS), comments="")
    out = tmp_path / "actions.csv"
    assert main(["predict", "--model", str(trained), str(sp), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(ACTION_COLUMNS) and len(lines) == 8
    a = np.loadtxt(out, delimiter=",", skiprows=1)
    want = intended_actions(s, jitter=False)
    # same order as the input: each row's TCP is near its own lettuce
    assert np.all(np.linalg.norm(a[:, :2] - want[:, :2], axis=1) < 40.0)


@pytest.mark.parametrize(("case", "words"), [
    ("nan", "not finite"), ("missing_col", "missing column"), ("few_rows", "at least"),
    ("metres", "metres"), ("bad_nu", "nu_d"), ("bad_method", "method"),
])
def test_train_bad_input(case: str, words: str, demo_csv, tmp_path: Path, capsys) -> None:
    src = demo_csv[0].read_text().splitlines()
    args: list[str] = []
    if case == "nan":
        args = ["--strict"]
        row = src[5].split(",")
        row[2] = "nan"
        src[5] = ",".join(row)
    elif case == "missing_col":
        src = [",".join(line.split(",")[:-1]) for line in src]
    elif case == "few_rows":
        src = src[:10]
    elif case == "metres":
        hdr = src[0].split(",")
        out_lines = [src[0]]
        for line in src[1:]:
            v = [float(x) for x in line.split(",")]
            for c in ("x_a", "y_a", "p_x", "p_y"):
                v[hdr.index(c)] /= 1000.0
            out_lines.append(",".join(map(repr, v)))
        src = out_lines
    elif case == "bad_nu":
        args = ["--nu-d", "1.5"]
    elif case == "bad_method":
        args = ["--filter", "median"]
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(src) + "\n")
    out = tmp_path / "model"
    assert main(["train", str(p), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and words in err, err
    assert not out.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.csv"]


def test_states_in_either_bc_order_get_the_same_grasp(trained: Path) -> None:
    from policies.policy import Policy

    pol = Policy.load(trained)
    s = sample_states(6, np.random.default_rng(4))
    swapped = s.copy()
    swapped[:, 6:8] *= -1.0
    swapped[:, [8, 9, 10, 11]] = s[:, [10, 11, 8, 9]]
    np.testing.assert_allclose(pol.predict(swapped), pol.predict(s), atol=1e-9)
    for a, b in zip(s, swapped, strict=True):
        ga, gb = pol.act(a), pol.act(b)
        np.testing.assert_allclose(ga.vector, gb.vector, atol=1e-9)
    assert pol.meta["state_direction"].startswith("root cue")


def test_bad_rows_are_set_aside_and_training_goes_on(demo_csv, tmp_path: Path,
                                                    capsys) -> None:
    src = demo_csv[0].read_text().splitlines()
    hdr = src[0].split(",")
    nan_row = src[6].split(",")
    nan_row[hdr.index("h_b")] = "nan"
    src[6] = ",".join(nan_row)  # data row 5, line 7
    hot = src[11].split(",")
    hot[hdr.index("spt_3")] = "180"  # above saturation: no threshold there
    src[11] = ",".join(hot)  # data row 10, line 12
    src[20] = src[20] + ",1.0"  # data row 19, line 21: one field too many
    p = tmp_path / "messy.csv"
    p.write_text("\n".join(src) + "\n")
    out = tmp_path / "m"
    assert main(["train", str(p), "--out", str(out), "--no-augment"]) == 0
    cap = capsys.readouterr()
    assert "3 unusable row(s) set aside" in cap.out
    assert "set aside line 7" in cap.err
    r = json.loads((out / "report.json").read_text())
    assert r["n_quarantined"] == 3 and r["n_demos"] == 97
    assert [(q["line"], q["row"]) for q in r["quarantined"]] == [(7, 5), (12, 10), (21, 19)]
    assert "h_b" in r["quarantined"][0]["reason"] and "spt_3" in r["quarantined"][1]["reason"]
    assert "fields" in r["quarantined"][2]["reason"]
    assert len(r["reasons"]) == 97
    assert not {5, 10, 19} & set(r["rejected"])  # rows are named by their CSV data row
    # --strict refuses the same file and writes nothing
    out2 = tmp_path / "m2"
    assert main(["train", str(p), "--out", str(out2), "--strict"]) == 2
    err = capsys.readouterr().err
    assert "data row 5" in err and "h_b" in err and not out2.exists()


def test_predict_bad_input(trained: Path, tmp_path: Path, capsys) -> None:
    sp = tmp_path / "states.csv"
    sp.write_text(",".join(STATE_COLUMNS[:-1]) + "\n" + ",".join(["1"] * 11) + "\n")
    out = tmp_path / "a.csv"
    assert main(["predict", "--model", str(trained), str(sp), "--out", str(out)]) == 2
    assert "w_c" in capsys.readouterr().err and not out.exists()
    assert main(["predict", "--model", str(tmp_path / "none"), str(sp), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err and not out.exists()


def test_no_filter_keeps_everything(demo_csv, tmp_path: Path) -> None:
    out = tmp_path / "m"
    assert main(["train", str(demo_csv[0]), "--out", str(out), "--no-filter", "--no-augment"]) == 0
    r = json.loads((out / "report.json").read_text())
    assert r["n_kept"] == 100 and r["rejected"] == []
    assert r["n_train_augmented"] == r["n_train"]


def test_consistent_only_at_least_as_good_on_clean_targets() -> None:
    """Table I on truly clean targets: π*(s) without jitter on fresh states."""
    d, labels = make_demos(240, 0.2, seed=31)
    s, a = d.states, canonical_actions(d.states, d.actions)
    keep = consistency_filter(s, a).keep
    opt = TrainOptions()
    sv = sample_states(150, np.random.default_rng(99))
    av = canonical_actions(sv, intended_actions(sv, jitter=False))
    cons = fit_policy(s[keep], a[keep], d.rows[keep], opt, np.random.default_rng(0))
    incl = fit_policy(s, a, d.rows, opt, np.random.default_rng(0),
                      hyper=(cons.svr.c, cons.svr.gamma))
    tc = r2_table(av, cons.predict(sv))["groups"]
    ti = r2_table(av, incl.predict(sv))["groups"]
    print({g: (round(tc[g]["r2_mean"], 3), round(ti[g]["r2_mean"], 3)) for g in tc
           if tc[g]["r2_mean"] is not None})
    for g in ("position", "orientation", "gripper", "pressure"):
        if tc[g]["r2_mean"] is not None:
            assert tc[g]["r2_mean"] >= ti[g]["r2_mean"] - 0.005, g
    assert np.mean(labels[~keep] != CONSISTENT) > 0.6


def test_constant_action_column_trains_and_predicts_the_constant(tmp_path: Path) -> None:
    d, _ = make_demos(60, 0.0, seed=41)
    d.actions[:, ACTION_COLUMNS.index("pre")] = 0.35  # a teacher who never changes the preshape
    p = tmp_path / "const.csv"
    d.to_csv(p)
    out = tmp_path / "m"
    assert main(["train", str(p), "--out", str(out)]) == 0
    from policies.policy import Policy

    pol = Policy.load(out)
    a = pol.predict(sample_states(5, np.random.default_rng(1)))
    np.testing.assert_allclose(a[:, ACTION_COLUMNS.index("pre")], 0.35, rtol=0, atol=1e-12)
    r = json.loads((out / "report.json").read_text())
    assert r["table_i"]["consistent_only"]["columns"]["pre"] is None  # R² undefined, not NaN
    assert r["grid_search"]["per_output"]["pre"]["constant"] is True


def test_progress_display_only_on_a_terminal(monkeypatch) -> None:
    """A bar drawn on a terminal; plain lines when piped (issue 12: logs and systemd)."""
    import io
    import sys

    from policies import cli as pcli

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    for var in ("JOURNAL_STREAM", "INVOCATION_ID", "CELLCTL_PROGRESS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("TERM", "xterm")
    for stream, drawn in ((Tty(), True), (io.StringIO(), False)):
        monkeypatch.setattr(sys, "stderr", stream)
        prog = pcli._Progress()
        prog("grid search", 3, 25)
        prog.close()
        text = stream.getvalue()
        assert "grid search" in text and "3/25" in text
        assert ("\x1b" in text) is drawn  # escape codes on a terminal only
