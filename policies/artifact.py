"""The model artifact: a directory of arrays (``.npz``, no pickle) and JSON, with checksums.

Layout of ``MODEL_DIR``::

    model.npz       arrays: scalers, SVR support vectors / dual coefficients / intercepts / γ / C,
                    the state-space one-class SVM (support vectors, coefficients, intercept = −ρ,
                    γ, ν, scaler)
    model.json      format version, column names, ε, filter/orientation conventions, versions
    report.json     the training report (``cellctl train``)
    checksums.json  SHA-256 of each of the three files above

The model's checksum (what logs, cycle records and ``[policy] checksum`` quote) covers the policy
itself, ``model.npz`` and ``model.json``: two trainings of the same demonstrations give the same
policy but reports that differ in their wall-clock timings, and the checksum must name the policy.
``report.json`` is still verified against ``checksums.json`` on every load.

Loading verifies every checksum before anything is parsed, and ``np.load(allow_pickle=False)``
refuses object arrays, so a model directory can never execute code. Writing is atomic: everything
goes into a temporary sibling directory which is renamed into place only when complete; an
existing model is moved aside first (``.NAME.old-*``) and deleted only after the new one is in
place. Only a kill between those two renames can leave no model at the path; loading then names
the set-aside previous model.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.core.errors import PolicyError

FORMAT = "cellctl-svr-policy"
FORMAT_VERSION = 1
FILES = ("model.npz", "model.json", "report.json")
POLICY_FILES = ("model.npz", "model.json")  # what the model's checksum names: not the report
CHECKSUMS = "checksums.json"

REQUIRED_ARRAYS: dict[str, int] = {  # name -> ndim
    "state_mean": 1, "state_scale": 1, "action_mean": 1, "action_scale": 1,
    "sv": 2, "dual_coef": 2, "intercept": 1, "gamma": 1, "C": 1,
    "oc_sv": 2, "oc_coef": 1, "oc_intercept": 0, "oc_gamma": 0, "oc_nu": 0,
    "oc_mean": 1, "oc_scale": 1,
}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def combined_checksum(digests: dict[str, str]) -> str:
    """One checksum naming the policy (what logs and cycle records quote): over the digests of
    ``POLICY_FILES`` only, so a report's timings do not change the name of the same policy."""
    h = hashlib.sha256()
    for name in POLICY_FILES:
        h.update(f"{name}:{digests[name]}\n".encode())
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_model(out_dir: str | os.PathLike[str], arrays: dict[str, NDArray[Any]],
                meta: dict[str, Any], report: dict[str, Any]) -> str:
    """Write the artifact atomically; returns its combined checksum."""
    out = Path(out_dir)
    parent = out.parent if str(out.parent) else Path(".")
    if out.exists() and not out.is_dir():
        raise PolicyError(f"{out} exists and is not a directory; choose another --out",
                          path=str(out))
    if out.is_dir() and any(out.iterdir()) and not (out / CHECKSUMS).exists():
        raise PolicyError(
            f"{out} is a non-empty directory that is not a cellctl model; refusing to replace it "
            "(choose another --out or empty it)", path=str(out))
    missing = [k for k in REQUIRED_ARRAYS if k not in arrays]
    if missing:
        raise PolicyError(f"internal: model arrays missing {missing}")
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private; a model is read by the cell service user
    old: Path | None = None
    try:
        with open(tmp / "model.npz", "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]
            fh.flush()
            os.fsync(fh.fileno())
        for name, obj in (("model.json", meta), ("report.json", report)):
            with open(tmp / name, "w", encoding="utf-8") as fh:
                json.dump(obj, fh, indent=2, sort_keys=True, default=_json_default)
                fh.write("\n")
                fh.flush()
                os.fsync(fh.fileno())
        digests = {name: _sha256(tmp / name) for name in FILES}
        with open(tmp / CHECKSUMS, "w", encoding="utf-8") as fh:
            json.dump({"algorithm": "sha256", "files": digests}, fh, indent=2, sort_keys=True)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        _fsync_dir(tmp)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
            os.rmdir(old)
            os.replace(out, old)
        os.replace(tmp, out)
        _fsync_dir(parent)
    except BaseException:
        if old is not None and not out.exists():
            os.replace(old, out)  # put the previous model back
            old = None
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return combined_checksum(digests)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_model(model_dir: str | os.PathLike[str]
               ) -> tuple[dict[str, NDArray[Any]], dict[str, Any], dict[str, Any], str]:
    """Verify and read an artifact: (arrays, meta, report, combined checksum)."""
    d = Path(model_dir)
    retrain = "retrain with `cellctl train` or re-copy the model directory"
    if not d.is_dir():
        # A kill in the microseconds between moving the old model aside and moving the new one
        # in leaves the previous model here; say so rather than just "missing".
        aside = sorted(d.parent.glob(f".{d.name}.old-*")) if d.parent.is_dir() else []
        if aside:
            raise PolicyError(
                f"model directory {d} does not exist, but an interrupted training left the "
                f"previous model at {aside[-1]}; rename it to {d} or retrain", path=str(d))
        raise PolicyError(f"model directory {d} does not exist; {retrain}", path=str(d))
    try:
        sums = json.loads((d / CHECKSUMS).read_text(encoding="utf-8"))
        expected = {name: str(sums["files"][name]) for name in FILES}
    except FileNotFoundError:
        raise PolicyError(f"{d} has no {CHECKSUMS}: not a complete cellctl model; {retrain}",
                          path=str(d)) from None
    except (ValueError, KeyError, TypeError) as err:
        raise PolicyError(f"{d / CHECKSUMS} is damaged ({err}); {retrain}", path=str(d)) from None
    for name in FILES:
        p = d / name
        if not p.is_file():
            raise PolicyError(f"{p} is missing; {retrain}", path=str(p))
        if _sha256(p) != expected[name]:
            raise PolicyError(
                f"{p} does not match its checksum (tampered or truncated); {retrain}",
                path=str(p))
    try:
        meta = json.loads((d / "model.json").read_text(encoding="utf-8"))
        report = json.loads((d / "report.json").read_text(encoding="utf-8"))
        with np.load(d / "model.npz", allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise PolicyError(f"{d} cannot be read ({err}); {retrain}", path=str(d)) from None
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise PolicyError(
            f"{d} is format {meta.get('format')!r} v{meta.get('format_version')!r}; this cellctl "
            f"reads {FORMAT!r} v{FORMAT_VERSION}; retrain with this version", path=str(d))
    for k, ndim in REQUIRED_ARRAYS.items():
        if k not in arrays:
            raise PolicyError(f"{d}/model.npz lacks array {k!r}; {retrain}", path=str(d))
        if arrays[k].ndim != ndim or arrays[k].dtype.kind not in "fi":
            raise PolicyError(f"{d}/model.npz array {k!r} has shape {arrays[k].shape} / "
                              f"dtype {arrays[k].dtype}, expected {ndim}-D numbers; {retrain}",
                              path=str(d))
    return arrays, meta, report, combined_checksum(expected)
