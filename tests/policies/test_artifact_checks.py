"""The model file's writer and reader at their edges: durability order, permissions, every
required array, JSON of numpy values, the reader's refusals naming what to do."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl.core.errors import PolicyError
from policies import artifact
from policies.synthetic import make_demos
from policies.train import train
from tests.policies.test_artifact import FAST, _copy, _rewrite_checksums


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:  # type: ignore[no-untyped-def]
    d, _ = make_demos(60, 0.1, seed=3)
    out = tmp_path_factory.mktemp("m") / "model"
    train(d, out, FAST)
    return out


def _parts(d: Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    arrays, meta, report, _ = artifact.read_model(d)
    return arrays, meta, report


def test_every_file_is_on_disk_before_the_model_is_renamed_into_place(
        model: Path, tmp_path: Path, monkeypatch) -> None:
    arrays, meta, report = _parts(model)
    out = tmp_path / "m"
    log: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        log.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(a: Any, b: Any) -> None:
        log.append(("replace", str(b)))
        real_replace(a, b)

    monkeypatch.setattr(artifact.os, "fsync", fsync)
    monkeypatch.setattr(artifact.os, "replace", replace)
    artifact.write_model(out, arrays, meta, report)
    monkeypatch.undo()
    synced = [Path(p).name for kind, p in log if kind == "fsync"]
    i_replace = log.index(("replace", str(out)))
    before = {Path(p).name for kind, p in log[:i_replace] if kind == "fsync"}
    # the four files and their directory, then the rename, then the parent directory
    assert {*artifact.FILES, artifact.CHECKSUMS} <= before
    assert any(n.startswith(".m.tmp-") for n in before)
    assert log[i_replace + 1:] == [("fsync", str(tmp_path))]
    assert len(synced) == 6


def test_the_model_directory_is_readable_by_the_service_user(model: Path,
                                                             tmp_path: Path) -> None:
    out = tmp_path / "m"
    artifact.write_model(out, *_parts(model))
    assert stat.S_IMODE(out.stat().st_mode) == 0o755


def test_a_file_where_the_model_should_go_is_refused(model: Path,
                                                     tmp_path: Path) -> None:
    out = tmp_path / "m"
    out.write_text("not a model")
    with pytest.raises(PolicyError, match="is not a directory; choose another --out") as err:
        artifact.write_model(out, *_parts(model))
    assert err.value.context.get("path") == str(out)
    assert out.read_text() == "not a model"


def test_an_empty_directory_is_used(model: Path, tmp_path: Path) -> None:
    out = tmp_path / "m"
    out.mkdir()
    artifact.write_model(out, *_parts(model))
    assert artifact.read_model(out)[3]


@pytest.mark.parametrize("name", sorted(artifact.REQUIRED_ARRAYS))
def test_the_writer_refuses_a_model_without_each_array(model: Path, tmp_path: Path,
                                                      name: str) -> None:
    arrays, meta, report = _parts(model)
    del arrays[name]
    with pytest.raises(PolicyError, match=f"missing \\['{name}'\\]"):
        artifact.write_model(tmp_path / "m", arrays, meta, report)
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("name", sorted(artifact.REQUIRED_ARRAYS))
def test_the_reader_refuses_a_model_without_each_array(model: Path, tmp_path: Path,
                                                      name: str) -> None:
    d = _copy(model, tmp_path)
    arrays, _, _ = _parts(d)
    del arrays[name]
    np.savez(d / "model.npz", **arrays)
    _rewrite_checksums(d)
    with pytest.raises(PolicyError, match=f"lacks array '{name}'; retrain"):
        artifact.read_model(d)


@pytest.mark.parametrize(("name", "bad"), [
    ("sv", np.zeros(3)),  # 1-D where 2-D is required
    ("oc_nu", np.zeros(2)),  # an array where a scalar is required
    ("gamma", np.array(["a", "b"])),  # text where numbers are required
])
def test_the_reader_refuses_an_array_of_the_wrong_shape_or_kind(
        model: Path, tmp_path: Path, name: str, bad: np.ndarray) -> None:
    d = _copy(model, tmp_path)
    arrays, _, _ = _parts(d)
    arrays[name] = bad
    np.savez(d / "model.npz", **arrays)
    _rewrite_checksums(d)
    with pytest.raises(PolicyError, match=f"array '{name}' has shape .* expected "
                                          f"{artifact.REQUIRED_ARRAYS[name]}-D numbers"):
        artifact.read_model(d)


def test_integer_arrays_are_numbers_too(model: Path, tmp_path: Path) -> None:
    d = _copy(model, tmp_path)
    arrays, _, _ = _parts(d)
    arrays["C"] = np.round(arrays["C"]).astype(np.int64)
    np.savez(d / "model.npz", **arrays)
    _rewrite_checksums(d)
    assert artifact.read_model(d)[0]["C"].dtype.kind == "i"


def test_numpy_values_in_the_report_are_written_as_plain_json(model: Path,
                                                               tmp_path: Path) -> None:
    arrays, meta, report = _parts(model)
    report = {**report, "i": np.int32(7), "f": np.float32(0.5), "a": np.arange(3),
              "b": np.bool_(True)}
    artifact.write_model(tmp_path / "m", arrays, meta, report)
    back = json.loads((tmp_path / "m" / "report.json").read_text())
    assert (back["i"], back["f"], back["a"], back["b"]) == (7, 0.5, [0, 1, 2], True)
    assert type(back["i"]) is int and type(back["b"]) is bool
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        artifact.write_model(tmp_path / "n", arrays, meta, {**report, "x": object()})
    assert not (tmp_path / "n").exists()


def test_the_combined_checksum_names_the_model(model: Path, tmp_path: Path) -> None:
    arrays, meta, report = _parts(model)
    a = artifact.write_model(tmp_path / "a", arrays, meta, report)
    b = artifact.write_model(tmp_path / "b", arrays, meta, report)
    c = artifact.write_model(tmp_path / "c", arrays, meta, {**report, "n_kept": -1})
    assert a == b != c
    assert artifact.read_model(tmp_path / "a")[3] == a
    # one checksum over the per-file ones, each file's SHA-256 in checksums.json
    sums = json.loads((tmp_path / "a" / artifact.CHECKSUMS).read_text())
    assert sums["algorithm"] == "sha256" and set(sums["files"]) == set(artifact.FILES)
    assert artifact.combined_checksum(sums["files"]) == a
    swapped = dict(zip(sums["files"], reversed(list(sums["files"].values())), strict=True))
    assert artifact.combined_checksum(swapped) != a  # which file has which digest counts


def test_a_checksum_file_naming_too_few_files_is_damaged(model: Path,
                                                         tmp_path: Path) -> None:
    d = _copy(model, tmp_path)
    sums = json.loads((d / artifact.CHECKSUMS).read_text())
    del sums["files"]["report.json"]
    (d / artifact.CHECKSUMS).write_text(json.dumps(sums))
    with pytest.raises(PolicyError, match=r"is damaged .*retrain"):
        artifact.read_model(d)


def test_a_missing_file_is_named(model: Path, tmp_path: Path) -> None:
    d = _copy(model, tmp_path)
    (d / "report.json").unlink()
    with pytest.raises(PolicyError, match=r"report\.json is missing; retrain") as err:
        artifact.read_model(d)
    assert err.value.context.get("path") == str(d / "report.json")
