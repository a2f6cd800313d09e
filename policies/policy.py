"""The learned grasp policy: load an artifact, regress actions (eq. 5 fused), build a grasp.

Orientation: the regressed d1, d2, d3 are not orthonormal;
:func:`cellctl.core.geometry.rotation_from_d` gives the nearest proper rotation (Procrustes on [d2
d3 d1]). Two-fold ambiguity: the hand turned 180° about d1 (d2, d3 → −d2, −d3) is the same grasp
with thumb and fingers swapped; the policy is trained on the canonical one
(``policies.representation``: d2 · (−sinθ, cosθ, 0) ≥ 0) and :meth:`Policy.act` returns that one,
flipping the rebuilt rotation if the regression landed on the other side.

Pressures: each spt_k is clipped to [SPT_FLOOR, ceiling]; the floor keeps a threshold above the
sensors' zero offset and noise (a threshold at ~0 counts would stop at the first touch or never
trigger on a negative offset), the ceiling is the cell's hard per-finger limit (default: sensor
saturation, 127 counts).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.core.errors import PolicyError
from cellctl.core.geometry import rotation_from_d
from cellctl.core.limits import TACTILE_SATURATION, THRESHOLD_FLOOR
from policies.artifact import read_model
from policies.columns import (
    ACTION_COLUMNS,
    N_ACTION,
    N_STATE,
    STATE_COLUMNS,
    STATE_GEOMETRIES,
    STATE_GEOMETRY,
)
from policies.consistency import OneClassModel, Scaler
from policies.representation import ROOT_CUE, canonical_states, minor_axis
from policies.svr import FittedSVR

Array = NDArray[np.float64]

SPT_FLOOR = THRESHOLD_FLOOR  # raw counts; above the TakkTile zero offset/noise
SPT_SATURATION = TACTILE_SATURATION  # raw counts; the sensors saturate here


@dataclass(frozen=True)
class GraspAction:
    position: Array  # (3,) TCP at the grasp, mm, robot base frame
    rotation: Array  # (3, 3) columns [d2 d3 d1], proper and orthonormal
    f: float  # finger flex before closing, rad
    pre: float  # preshape of fingers 1 and 2, rad
    spt: Array  # (3,) significant-pressure thresholds, raw counts, clipped
    vector: Array  # (17,) the action with the rebuilt orientation and clipped spt

    @property
    def d1(self) -> Array:
        return self.rotation[:, 2]

    @property
    def d2(self) -> Array:
        return self.rotation[:, 0]


class Policy:
    """A trained policy. Build with :meth:`load` (or from arrays in ``policies.train``)."""

    def __init__(self, arrays: dict[str, NDArray[Any]], meta: dict[str, Any],
                 report: dict[str, Any], checksum: str) -> None:
        try:
            self.state_scaler = Scaler(np.asarray(arrays["state_mean"], float),
                                       np.asarray(arrays["state_scale"], float))
            self.action_scaler = Scaler(np.asarray(arrays["action_mean"], float),
                                        np.asarray(arrays["action_scale"], float))
            self.svr = FittedSVR(
                np.asarray(arrays["sv"], float), np.asarray(arrays["dual_coef"], float),
                np.asarray(arrays["intercept"], float), np.asarray(arrays["gamma"], float),
                np.asarray(arrays["C"], float), float(meta.get("epsilon", 0.1)))
            self.state_model = OneClassModel(
                Scaler(np.asarray(arrays["oc_mean"], float), np.asarray(arrays["oc_scale"], float)),
                float(arrays["oc_gamma"]), float(arrays["oc_nu"]),
                np.asarray(arrays["oc_sv"], float), np.asarray(arrays["oc_coef"], float),
                float(arrays["oc_intercept"]))
        except (KeyError, ValueError, TypeError) as err:
            raise PolicyError(f"model arrays are incomplete ({err}); retrain the model") from None
        shapes_ok = (
            self.state_scaler.mean.shape == (N_STATE,)
            and self.state_scaler.scale.shape == (N_STATE,)
            and self.action_scaler.mean.shape == (N_ACTION,)
            and self.action_scaler.scale.shape == (N_ACTION,)
            and self.svr.support_vectors.shape[1:] == (N_STATE,)
            and self.svr.dual_coef.shape == (len(self.svr.support_vectors), N_ACTION)
            and self.svr.intercept.shape == (N_ACTION,) and self.svr.gamma.shape == (N_ACTION,)
            and self.state_model.support_vectors.shape[1:] == (N_STATE,)
            and self.state_model.dual_coef.shape == (len(self.state_model.support_vectors),)
        )
        if not shapes_ok:
            raise PolicyError("model arrays have incompatible shapes (a model for other state/"
                              "action columns?); retrain with this cellctl version")
        if (tuple(meta.get("state_columns", ())) != STATE_COLUMNS
                or tuple(meta.get("action_columns", ())) != ACTION_COLUMNS):
            raise PolicyError("model was trained on other state/action columns; retrain it")
        # Models from before the geometry was versioned saw version 1.
        geometry = meta.get("state_geometry", 1)
        if geometry != STATE_GEOMETRY:
            was = STATE_GEOMETRIES.get(geometry, "unknown") if isinstance(geometry, int) else (
                "unknown")
            raise PolicyError(
                f"model was trained on states of geometry version {geometry!r} ({was}); this "
                f"cellctl computes version {STATE_GEOMETRY} ({STATE_GEOMETRIES[STATE_GEOMETRY]})"
                ". Its predictions would be for other objects: retrain it with `cellctl train` "
                "on demonstrations recorded with this version", state_geometry=geometry)
        self.meta = meta
        self.report = report
        self.checksum = checksum
        # Models trained since the root-cue rule see every state with b at the root end;
        # older ones saw states as given (the features' taller-end rule).
        self.root_cue = meta.get("state_direction") == ROOT_CUE

    @classmethod
    def load(cls, model_dir: str | os.PathLike[str]) -> Policy:
        arrays, meta, report, checksum = read_model(model_dir)
        return cls(arrays, meta, report, checksum)

    # --- inference -------------------------------------------------------------------------

    def _states(self, states: Array) -> tuple[Array, bool]:
        s = np.asarray(states, dtype=float)
        single = s.ndim == 1
        s2 = np.atleast_2d(s)
        if s2.ndim != 2 or s2.shape[1] != N_STATE:
            raise PolicyError(f"a state has {N_STATE} values ({', '.join(STATE_COLUMNS)}), "
                              f"got shape {s.shape}")
        if not np.all(np.isfinite(s2)):
            raise PolicyError("state contains NaN/inf; re-capture the scene")
        if self.root_cue:
            s2 = canonical_states(s2)[0]
        return s2, single

    def predict(self, states: Array) -> Array:
        """Raw regressed actions, (n, 17) for (n, 12) or (17,) for (12,): eq. (5), fused."""
        s, single = self._states(states)
        a = self.action_scaler.inverse(self.svr.predict(self.state_scaler.transform(s)))
        return a[0] if single else a

    def act(self, state: Array, ceiling: float | None = None) -> GraspAction:
        """The grasp to execute for one state (orientation rebuilt, pressures clipped)."""
        s, _ = self._states(state)
        if len(s) != 1:
            raise PolicyError("act() takes one state; use predict() for a batch")
        top = SPT_SATURATION if ceiling is None else float(ceiling)
        if not np.isfinite(top) or top <= SPT_FLOOR:
            raise PolicyError(f"pressure ceiling {ceiling!r} must be a number above the floor "
                              f"{SPT_FLOOR} counts; fix the config")
        a = self.predict(s)[0]
        try:
            r = rotation_from_d(a[3:6], a[6:9], a[9:12])
        except ValueError as err:
            raise PolicyError(f"regressed orientation is degenerate ({err})") from None
        if float(r[:, 0] @ minor_axis(s)[0]) < 0.0:
            r = r.copy()
            r[:, 0:2] *= -1.0  # the canonical one of the two 180°-equivalent grasps
        spt = np.clip(a[14:17], SPT_FLOOR, top)
        vec = np.concatenate([a[0:3], r[:, 2], r[:, 0], r[:, 1], a[12:14], spt])
        return GraspAction(a[0:3].copy(), r, float(a[12]), float(a[13]), spt, vec)

    def state_score(self, state: Array) -> float | Array:
        """State-space one-class SVM decision value; < 0 = outside the demonstrated states."""
        s, single = self._states(state)
        d = self.state_model.decision(s)
        return float(d[0]) if single else d
