"""The model directory: round trip, checksums, no pickle, atomic replacement."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cellctl.core.errors import PolicyError
from policies import artifact
from policies.augment import AugmentOptions
from policies.policy import Policy
from policies.svr import GridOptions
from policies.synthetic import make_demos
from policies.train import TrainOptions, train

FAST = TrainOptions(grid=GridOptions(c_grid=(1.0, 10.0), gamma_grid=(0.01, 0.1), n_folds=3),
                    augment=AugmentOptions(copies=1))


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    d, _ = make_demos(60, 0.1, seed=3)
    out = tmp_path_factory.mktemp("m") / "model"
    train(d, out, FAST)
    return out


def _copy(model: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(model, dst)
    return dst


def test_round_trip(model: Path) -> None:
    p = Policy.load(model)
    assert sorted(x.name for x in model.iterdir()) == sorted([*artifact.FILES, artifact.CHECKSUMS])
    assert len(p.checksum) == 64
    assert p.report["n_demos"] == 60
    assert Policy.load(model).checksum == p.checksum  # stable


@pytest.mark.parametrize("damage", ["flip_byte_npz", "truncate_npz", "edit_report",
                                    "delete_json", "delete_checksums", "garbage_checksums"])
def test_damaged_artifact_is_refused(model: Path, tmp_path: Path, damage: str) -> None:
    d = _copy(model, tmp_path)
    if damage == "flip_byte_npz":
        b = bytearray((d / "model.npz").read_bytes())
        b[len(b) // 2] ^= 0xFF
        (d / "model.npz").write_bytes(bytes(b))
    elif damage == "truncate_npz":
        b = (d / "model.npz").read_bytes()
        (d / "model.npz").write_bytes(b[: len(b) // 3])
    elif damage == "edit_report":
        r = json.loads((d / "report.json").read_text())
        r["n_kept"] += 1
        (d / "report.json").write_text(json.dumps(r))
    elif damage == "delete_json":
        (d / "model.json").unlink()
    elif damage == "delete_checksums":
        (d / artifact.CHECKSUMS).unlink()
    else:
        (d / artifact.CHECKSUMS).write_text("{not json")
    with pytest.raises(PolicyError) as ei:
        Policy.load(d)
    assert "retrain" in ei.value.message and "re-copy" in ei.value.message


def _edit_npz_value(d: Path) -> None:
    """One coefficient changed, the file rewritten whole: a valid zip (its CRCs match), valid
    arrays of the right shapes and dtypes. Only the checksum can tell."""
    with np.load(d / "model.npz", allow_pickle=False) as z:
        arrays = {k: z[k].copy() for k in z.files}
    name = next(k for k, v in arrays.items() if v.dtype.kind == "f" and v.size > 1)
    arrays[name].flat[0] += 1.0
    np.savez(d / "model.npz", **arrays)


def _edit_meta(d: Path) -> None:
    meta = json.loads((d / "model.json").read_text())
    meta["trained_at"] = "2020-01-01T00:00:00Z"  # valid JSON, a plausible value
    (d / "model.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("edit", [_edit_npz_value, _edit_meta])
def test_a_change_only_the_checksum_can_see_is_refused(model: Path, tmp_path: Path,
                                                       edit) -> None:  # type: ignore[no-untyped-def]
    d = _copy(model, tmp_path)
    edit(d)
    with pytest.raises(PolicyError, match="does not match its checksum"):
        Policy.load(d)
    # the control: the same edit with its checksums rewritten loads, so nothing but the
    # checksum refused it
    _rewrite_checksums(d)
    assert Policy.load(d).checksum != Policy.load(model).checksum


def _rewrite_checksums(d: Path) -> None:
    digests = {n: artifact._sha256(d / n) for n in artifact.FILES}
    (d / artifact.CHECKSUMS).write_text(json.dumps({"algorithm": "sha256", "files": digests}))


def test_pickled_arrays_and_wrong_format_are_refused(model: Path, tmp_path: Path) -> None:
    d = _copy(model, tmp_path)
    with np.load(d / "model.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["sv"] = np.array([{"evil": 1}], dtype=object)  # would need pickle to load
    with open(d / "model.npz", "wb") as fh:
        np.savez(fh, **arrays)
    _rewrite_checksums(d)  # checksums fine: the no-pickle rule must catch it
    with pytest.raises(PolicyError, match="cannot be read"):
        Policy.load(d)
    d2 = _copy(model, tmp_path / "b")
    meta = json.loads((d2 / "model.json").read_text())
    meta["format_version"] = 99
    (d2 / "model.json").write_text(json.dumps(meta))
    _rewrite_checksums(d2)
    with pytest.raises(PolicyError, match="retrain with this version"):
        Policy.load(d2)
    d3 = _copy(model, tmp_path / "c")
    meta = json.loads((d3 / "model.json").read_text())
    meta["state_columns"] = meta["state_columns"][::-1]
    (d3 / "model.json").write_text(json.dumps(meta))
    _rewrite_checksums(d3)
    with pytest.raises(PolicyError, match="columns"):
        Policy.load(d3)
    with pytest.raises(PolicyError, match="does not exist"):
        Policy.load(tmp_path / "nothing")


def test_failed_write_keeps_previous_model(model: Path, tmp_path: Path, monkeypatch) -> None:
    d = _copy(model, tmp_path)
    before = Policy.load(d).checksum
    arrays, meta, report, _ = artifact.read_model(d)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(artifact.json, "dump", boom)  # fails after model.npz was written
    with pytest.raises(OSError, match="disk full"):
        artifact.write_model(d, arrays, meta, report)
    monkeypatch.undo()
    assert Policy.load(d).checksum == before
    assert [p.name for p in tmp_path.iterdir()] == ["copy"]  # no temp dirs left behind
    # a successful rewrite replaces it completely
    report["n_kept"] = -5
    new = artifact.write_model(d, {**arrays, "C": arrays["C"] * 2.0}, meta, report)
    assert Policy.load(d).checksum == new != before
    assert artifact.read_model(d)[2]["n_kept"] == -5
    assert [p.name for p in tmp_path.iterdir()] == ["copy"]


def test_failed_training_leaves_no_model(tmp_path: Path) -> None:
    d, _ = make_demos(60, 0.0, seed=3)
    bad = TrainOptions(grid=GridOptions(c_grid=(1.0,), gamma_grid=(0.1,), n_folds=40))
    with pytest.raises(Exception, match="folds"):
        train(d, tmp_path / "m", bad)
    assert list(tmp_path.iterdir()) == []


def test_refuses_to_replace_a_foreign_directory(model: Path, tmp_path: Path) -> None:
    arrays, meta, report, _ = artifact.read_model(model)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "thesis.txt").write_text("precious")
    with pytest.raises(PolicyError, match="not a cellctl model"):
        artifact.write_model(tmp_path / "docs", arrays, meta, report)
    assert (tmp_path / "docs" / "thesis.txt").read_text() == "precious"


def test_missing_model_names_a_set_aside_previous_one(model: Path, tmp_path: Path) -> None:
    shutil.copytree(model, tmp_path / ".model.old-abc123")
    with pytest.raises(PolicyError, match=r"previous model at .*\.model\.old-abc123"):
        Policy.load(tmp_path / "model")
