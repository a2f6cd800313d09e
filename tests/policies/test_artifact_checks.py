"""The model file's writer and reader at their edges: durability order, permissions, every
required array, JSON of numpy values, the reader's refusals naming what to do."""

from __future__ import annotations

import hashlib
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


def test_the_combined_checksum_names_the_policy_not_its_report(model: Path,
                                                               tmp_path: Path) -> None:
    arrays, meta, report = _parts(model)
    a = artifact.write_model(tmp_path / "a", arrays, meta, report)
    b = artifact.write_model(tmp_path / "b", arrays, meta, report)
    # the same policy with another report (a retraining's wall-clock timings) keeps its name
    c = artifact.write_model(tmp_path / "c", arrays, meta, {**report, "n_kept": -1})
    d = artifact.write_model(tmp_path / "d", arrays, {**meta, "epsilon": -1.0}, report)
    e = artifact.write_model(tmp_path / "e", {**arrays, "C": arrays["C"] * 2.0}, meta, report)
    assert a == b == c
    assert len({a, d, e}) == 3
    assert artifact.read_model(tmp_path / "c")[3] == a
    # the report is still verified on load, though its digest is not in the model's name
    (tmp_path / "c" / "report.json").write_text('{"n_kept": 1}\n')
    with pytest.raises(PolicyError, match=r"report.json does not match its checksum"):
        artifact.read_model(tmp_path / "c")
    # one checksum over the policy files' digests, each file's SHA-256 in checksums.json;
    # recomputed here with hashlib from the files' bytes
    sums = json.loads((tmp_path / "a" / artifact.CHECKSUMS).read_text())
    assert sums["algorithm"] == "sha256" and set(sums["files"]) == set(artifact.FILES)
    for name in artifact.FILES:
        on_disk = (tmp_path / "a" / name).read_bytes()
        assert sums["files"][name] == hashlib.sha256(on_disk).hexdigest()
    names = "".join(f"{n}:{sums['files'][n]}\n" for n in ("model.npz", "model.json"))
    want = hashlib.sha256(names.encode()).hexdigest()
    assert a == want
    swapped = {**sums["files"], "model.npz": sums["files"]["model.json"],
               "model.json": sums["files"]["model.npz"]}
    assert artifact.combined_checksum(swapped) != a  # which file has which digest counts


def test_two_trainings_of_the_same_demonstrations_have_one_checksum(tmp_path: Path) -> None:
    d, _ = make_demos(60, 0.1, seed=3)
    train(d, tmp_path / "one", FAST)
    train(d, tmp_path / "two", FAST)
    one, two = artifact.read_model(tmp_path / "one")[3], artifact.read_model(tmp_path / "two")[3]
    arrays_one = (tmp_path / "one" / "model.npz").read_bytes()
    assert arrays_one == (tmp_path / "two" / "model.npz").read_bytes()
    assert one == two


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


def test_the_previous_model_is_set_aside_where_the_reader_looks_for_it(
        model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """While a new model replaces an old one, the old one waits beside it as ``.<name>.old-*``
    in the same directory: the name the reader points to when a kill leaves it there (and on
    the same file system, so the moves are renames)."""
    arrays, meta, report = _parts(model)
    out = tmp_path / "m"
    artifact.write_model(out, arrays, meta, report)
    moves: list[tuple[Path, Path]] = []
    real = os.replace

    def replace(a: Any, b: Any) -> None:
        moves.append((Path(a), Path(b)))
        real(a, b)

    monkeypatch.setattr(artifact.os, "replace", replace)
    artifact.write_model(out, arrays, meta, report)
    (src, aside), (tmp, dst) = moves
    assert (src, dst) == (out, out) and tmp.parent == tmp_path
    assert aside.parent == tmp_path and aside.name.startswith(".m.old-")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # the aside copy is gone


def test_a_failed_final_rename_puts_the_previous_model_back(
        model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    arrays, meta, report = _parts(model)
    out = tmp_path / "m"
    before = artifact.write_model(out, arrays, meta, report)
    report = {**report, "n_kept": -1}
    real = os.replace

    def replace(a: Any, b: Any) -> None:
        if Path(a).name.startswith(".m.tmp-"):
            raise OSError("the disk went away")
        real(a, b)

    monkeypatch.setattr(artifact.os, "replace", replace)
    with pytest.raises(OSError, match="the disk went away"):
        artifact.write_model(out, arrays, meta, report)
    monkeypatch.undo()
    assert artifact.read_model(out)[3] == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # nothing left beside it


def test_an_interrupt_after_the_new_model_is_in_place_keeps_it(
        model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C after the rename: the interrupt reaches the caller as itself (not as a failure
    to clean up a temporary directory that has become the model) and the new model stands."""
    arrays, meta, report = _parts(model)
    out = tmp_path / "m"
    artifact.write_model(out, arrays, meta, report)
    report = {**report, "n_kept": -1}
    real = artifact._fsync_dir

    def fsync_dir(path: Path) -> None:
        real(path)
        if Path(path) == tmp_path:  # the parent, synced after the rename
            raise KeyboardInterrupt

    monkeypatch.setattr(artifact, "_fsync_dir", fsync_dir)
    with pytest.raises(KeyboardInterrupt):
        artifact.write_model(out, arrays, meta, report)
    monkeypatch.undo()
    assert artifact.read_model(out)[2]["n_kept"] == -1


def _damage_npz_missing_array(d: Path) -> None:
    with np.load(d / "model.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "gamma"}
    with open(d / "model.npz", "wb") as fh:
        np.savez(fh, **arrays)


def _damage_npz_shape(d: Path) -> None:
    with np.load(d / "model.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["gamma"] = arrays["gamma"].reshape(1, -1)
    with open(d / "model.npz", "wb") as fh:
        np.savez(fh, **arrays)


def _damage_format(d: Path) -> None:
    meta = json.loads((d / "model.json").read_text())
    meta["format"], meta["format_version"] = "someone-elses-model", 7
    (d / "model.json").write_text(json.dumps(meta))


def _damage_npz_bytes(d: Path) -> None:
    (d / "model.npz").write_bytes(b"not a zip file")


@pytest.mark.parametrize(("damage", "where", "words"), [
    (_damage_npz_missing_array, "", "lacks array 'gamma'"),
    (_damage_npz_shape, "", "array 'gamma' has shape (1, 17) / dtype float64, expected 1-D"),
    (_damage_format, "", "is format 'someone-elses-model' v7; this cellctl reads"),
    (_damage_npz_bytes, "", "cannot be read"),
    (None, "model.json", "does not match its checksum"),
])
def test_each_refusal_names_the_model_or_file_it_refuses(
        model: Path, tmp_path: Path, damage: Any, where: str, words: str) -> None:
    """What the reader refuses it names: the path in the error's context (what logs and the
    CLI show), the problem in its message."""
    d = _copy(model, tmp_path)
    if damage is None:
        (d / where).write_text((d / where).read_text() + " ")
    else:
        damage(d)
        _rewrite_checksums(d)  # checksums fine: the check under test must catch it
    with pytest.raises(PolicyError) as err:
        artifact.read_model(d)
    assert words in err.value.message
    assert err.value.context["path"] == str(d / where if where else d)
