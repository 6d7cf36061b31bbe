"""Accuracy metrics: parameter errors (psi_l, psi_a) and held-out endpoint errors.

psi_l and psi_a are probcal's definitions (the seed paper's equations 16-17 were not
available to us, see docs/seed_paper.md): over the parameters a method determines
(its ``n/a`` entries excluded),

    psi_l = sqrt( sum over determined lengths (a_i, d_i) of (estimate - true)^2 / count )
    psi_a = sqrt( sum over determined angles (alpha_i, theta_offset_i, beta_i)
                  of wrap(estimate - true)^2 / count )

with angle differences wrapped to (-pi, pi]. Inside probcal everything is SI; these two
functions return mm and deg by default (the paper's table units), set ``unit`` for
others. Held-out errors compare a calibrated model's predictions to measurements it was
not fitted to, in SI (m, rad).

:func:`endpoint_psi` is the measure a real-arm comparison can make, and our reading of
what the seed's Table 5 reports (a real arm has no truth to compare parameters with): how
well a method's DH parameters predict tracker-measured endpoint poses once the tracker
and marker frames are registered to them by least squares (DH held): the RMS position
error (mm) and the RMS orientation error angle (deg).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from probcal.classic.open_loop import (QUAT, OpenLoopLSQ, frame_dicts, pose_data,
                                       predict_poses)
from probcal.model.arm import Arm
from probcal.spatial import quat_to_matrix, so3_log
from probcal.units import ANGLE_TO_SI, LENGTH_TO_SI


def _determined_names(arm: Arm, determined) -> list[str]:
    """Names of the determined parameters: None (all), names, or a parameters table."""
    if determined is None:
        return list(arm.param_names)
    if isinstance(determined, pd.DataFrame):
        if not {"name", "identifiable"} <= set(determined.columns):
            raise ValueError("a parameters table needs 'name' and 'identifiable' columns")
        ok = determined["identifiable"].astype(str).str.lower().isin(["true", "1", "yes"])
        names = determined.loc[ok, "name"].astype(str).tolist()
        return [n for n in names if n in set(arm.param_names)]
    if isinstance(determined, str):
        determined = [determined]
    joints = set(arm.joint_names)
    # frame names (tracker.*, marker.*, ft_sensor.*) are not arm parameters: skip them
    names = [str(n) for n in determined if str(n).split(".")[0] in joints]
    unknown = sorted(set(names) - set(arm.param_names))
    if unknown:
        raise ValueError(f"unknown parameters {unknown} (arm {arm.name!r} has e.g. "
                         f"{arm.param_names[:3]})")
    return names


def parameter_errors(true_arm: Arm, estimated_arm: Arm, determined=None) -> pd.DataFrame:
    """Per-parameter errors (SI): name, kind ('length'|'angle'), true, estimate, error.

    ``determined``: the parameters a method estimates (None: all; an iterable of names
    like ``j2.a``, where names of frames such as ``tracker.t.x`` are skipped; or a
    docs/format.md parameters table, whose ``identifiable`` rows are used).
    Angle errors are wrapped to (-pi, pi].
    """
    if true_arm.param_names != estimated_arm.param_names:
        raise ValueError(f"arms {true_arm.name!r} and {estimated_arm.name!r} have different "
                         f"parameters")
    names = set(_determined_names(true_arm, determined))
    sel = np.array([n in names for n in true_arm.param_names], dtype=bool)
    kinds = np.array(true_arm.param_kinds)
    t, e = true_arm.params, estimated_arm.params
    err = e - t
    ang = kinds == "angle"
    err[ang] = -((-err[ang] + np.pi) % (2 * np.pi) - np.pi)       # wrap to (-pi, pi]
    return pd.DataFrame({"name": np.array(true_arm.param_names)[sel], "kind": kinds[sel],
                         "true": t[sel], "estimate": e[sel], "error": err[sel]})


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x ** 2))) if len(x) else float("nan")


def psi_l(true_arm: Arm, estimated_arm: Arm, determined=None, unit: str = "mm") -> float:
    """RMS error of the determined length parameters (a, d), in ``unit`` (m or mm).

    NaN when no length parameter is determined.
    """
    pe = parameter_errors(true_arm, estimated_arm, determined)
    return _rms(pe.loc[pe.kind == "length", "error"].to_numpy()) / LENGTH_TO_SI[unit]


def psi_a(true_arm: Arm, estimated_arm: Arm, determined=None, unit: str = "deg") -> float:
    """RMS error of the determined angle parameters (alpha, theta_offset, beta), in ``unit``.

    NaN when no angle parameter is determined.
    """
    pe = parameter_errors(true_arm, estimated_arm, determined)
    return _rms(pe.loc[pe.kind == "angle", "error"].to_numpy()) / ANGLE_TO_SI[unit]


def endpoint_psi(arm: Arm, poses: pd.DataFrame, sensors=None, length_unit: str = "mm",
                 angle_unit: str = "deg") -> tuple[float, float]:
    """(psi_l, psi_a) of ``arm`` on measured poses: RMS position and orientation errors
    after a frames-only registration (:class:`~probcal.classic.open_loop.OpenLoopLSQ`
    with ``estimate_dh=False``; the tracker and marker frames absorb the parameters that
    only place the base and the markers). psi_a is NaN when the poses have no
    orientations. ``sensors`` weights positions against orientations (sensors.yaml)."""
    fit = OpenLoopLSQ(estimate_dh=False).fit(arm, poses, sensors).result_
    psi_o = float("nan") if fit.rms_orientation is None else fit.rms_orientation
    return (fit.rms_position / LENGTH_TO_SI[length_unit], psi_o / ANGLE_TO_SI[angle_unit])


def heldout_errors(arm: Arm, frames, poses: pd.DataFrame, deflection=None) -> pd.DataFrame:
    """Prediction errors of a model on measurements (SI), one row per poses row.

    ``frames``: a dataset.Frames, an OpenLoopResult, or a mapping with ``trackers``
    (name -> base2tracker) and ``markers`` (name -> marker2last). Columns: pose, tracker,
    marker, ex, ey, ez (predicted - measured, m, tracker frame), position_error (m), and
    when poses has quaternions orientation_error (rad, angle of ``R_meas^T R_pred``; NaN
    on rows without one). Summarize with :func:`error_summary`. ``deflection``: a joint
    deflection model (probcal.model.deflection) applied to the readings first.
    """
    from probcal.model.deflection import corrected_poses
    poses = corrected_poses(deflection, arm, poses)
    trackers, markers = frame_dicts(frames)
    data = pose_data(arm, poses)
    xyz, R = predict_poses(arm, trackers, markers, poses)
    e = xyz - data.xyz
    out = pd.DataFrame({"pose": data.pose, "tracker": np.array(data.trackers)[data.tracker],
                        "marker": np.array(data.markers)[data.marker],
                        "ex": e[:, 0], "ey": e[:, 1], "ez": e[:, 2],
                        "position_error": np.linalg.norm(e, axis=1)})
    if all(c in poses.columns for c in QUAT):
        ang = np.full(len(out), np.nan)
        o = data.ori_rows
        if len(o):
            Rm = quat_to_matrix(poses[list(QUAT)].to_numpy(dtype=float)[o])
            ang[o] = np.linalg.norm(so3_log(np.swapaxes(Rm, 1, 2) @ R[o]), axis=1)
        out["orientation_error"] = ang
    return out


def error_summary(errors: pd.DataFrame) -> dict[str, float]:
    """RMSE, max and mean of the position (m) and orientation (rad) errors of
    :func:`heldout_errors`, and the counts ``n_position``, ``n_orientation``."""
    out: dict[str, float] = {}
    for col, key in (("position_error", "position"), ("orientation_error", "orientation")):
        if col not in errors.columns:
            continue
        v = errors[col].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        out[f"n_{key}"] = int(len(v))
        if len(v):
            out[f"{key}_rmse"] = float(np.sqrt(np.mean(v ** 2)))
            out[f"{key}_max"] = float(v.max())
            out[f"{key}_mean"] = float(v.mean())
    return out
