"""How well a calibration result predicts measurements it was not fitted to.

:func:`evaluate` takes a result folder (``probcal calibrate``'s arm.yaml, frames.yaml,
covariance.csv and fit.yaml) and a dataset with tracker poses (``poses.csv``), and returns
every row's prediction error (predicted minus measured, in the tracker's frame; SI inside),
the RMSE / max / mean per marker and overall, and, when the result has a covariance that
can be propagated, the predicted uncertainty of every position against its actual error
(:mod:`probcal.analysis.prediction`): the shares within 1, 2 and 3 sigma, against 68.3 /
95.4 / 99.7 % for an honest prediction. The noise of a new measurement is the dataset's
sensors.yaml (tracker position sigma, joint-reading sigma through the joint Jacobian),
with the revolute joint sigma the fit was made with when it replaced the stated one
(fit.yaml ``joint_sigma``, from ``calibrate --joint-sigma``); ``scaled`` multiplies the
whole covariance by the fit's variance factor ``s0^2 = chi2 / dof``; ``cv`` by
``(s0 k)^2`` with ``k`` the cross-validated factor of ``calibrate --predictive-cv``
(fit.yaml ``predictive_variance.factor``, :func:`probcal.selection.predictive_variance_factor`),
meant for poses the calibration did not visit.

Poses beyond the calibrated joint ranges (fit.yaml ``joint_ranges``,
:mod:`probcal.analysis.ranges`) are extrapolation: each row's ``outside_range`` names the
joints beyond them, and the summary compares the poses inside and outside.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from probcal.analysis import prediction
from probcal.analysis.ranges import count_outside, outside_ranges, ranges_in_units
from probcal.analysis.metrics import error_summary, heldout_errors
from probcal.dataset import as_dataset
from probcal.errors import ArgumentError, CalibrationError, DatasetError, ProbcalError
from probcal.model.arm import joints_differ
from probcal.results import DEFLECTION, checked_joint_ranges, load_result
from probcal.units import Units

UNCERTAINTY = ("stated", "scaled", "cv", "none")


@dataclass
class Evaluation:
    """Prediction errors of a result on a dataset (SI)."""

    result: Path
    dataset: Path | None
    errors: pd.DataFrame                 # heldout_errors rows (+ sigma, mahalanobis2)
    summary: dict                        # "all" and each marker -> error_summary
    coverage: dict | None = None         # prediction.coverage, or None
    uncertainty: str = "none"            # what the coverage used
    variance_factor: float = float("nan")
    predictive_factor: float = float("nan")   # fit.yaml predictive_variance.factor (cv)
    ranges: dict | None = None           # fit.yaml joint_ranges (SI), or None
    notes: list = field(default_factory=list)

    def errors_in_units(self, units: Units) -> pd.DataFrame:
        """The per-row table in ``units`` (lengths; angles of orientation_error)."""
        out = self.errors.copy()
        for c in ("ex", "ey", "ez", "position_error", "sigma"):
            if c in out:
                out[c] = out[c] / units.length_scale
        if "orientation_error" in out:
            out["orientation_error"] = out["orientation_error"] / units.angle_scale
        return out

    def text(self, units: Units) -> str:
        """The summary as aligned lines (lengths in ``units.shown``: mm for an arm in m)."""
        lu, au, L = units.shown.length, units.angle, units.shown.length_scale
        lines = [f"evaluation of {self.result} on {self.dataset}: {len(self.errors)} rows"]

        def length(v):                            # value and unit, right-aligned together
            return f"{f'{v / L:.4g} {lu}':>12}"

        head = f"  {'marker':<16} {'n':>5} {'RMSE':>12} {'max':>12} {'mean':>12}"
        lines.append(head + (f" {'orient. RMSE':>13}" if any(
            "orientation_rmse" in s for s in self.summary.values()) else ""))
        for name, s in self.summary.items():
            row = (f"  {name:<16} {s.get('n_position', 0):>5} {length(s['position_rmse'])} "
                   f"{length(s['position_max'])} {length(s['position_mean'])}")
            if "orientation_rmse" in s:
                orient = s["orientation_rmse"] / units.angle_scale
                row += f" {f'{orient:.4g} {au}':>13}"
            lines.append(row)
        if self.coverage is not None:
            c = self.coverage
            m, t = c["mahalanobis"], c["target"]
            lines.append(f"predicted uncertainty ({self.uncertainty_label()}), {c['n']} "
                         f"positions:")
            lines.append("  within 1 / 2 / 3 sigma (3-D): " + " / ".join(
                f"{100 * m[k]:.0f} %" for k in (1, 2, 3)) + "   (right covariance: " + " / ".join(
                f"{100 * t[k]:.1f} %" for k in (1, 2, 3)) + ")")
            lines.append("  per axis within 1 sigma: " + ", ".join(
                f"{a} {100 * c['per_axis'][a][1]:.0f} %" for a in "xyz"))
        lines.extend(self._range_lines(units))
        lines.extend(f"note: {n}" for n in self.notes)
        return "\n".join(lines)

    def plot(self, path, title: str = "") -> Path:
        """PNG of the predicted uncertainty against the actual errors
        (:func:`probcal.analysis.prediction.plot_coverage`), the poses inside and outside
        the calibrated joint ranges apart when fit.yaml has them."""
        if "mahalanobis2" not in self.errors:
            raise CalibrationError(None, "no predicted uncertainty to plot ("
                                         + ("; ".join(self.notes) or f"uncertainty "
                                            f"{self.uncertainty!r}") + ")")
        e = self.errors
        if "outside_range" in e and (e["outside_range"] != "").any():
            tables = {"inside the calibrated ranges": e[e["outside_range"] == ""],
                      "outside them": e[e["outside_range"] != ""]}
        else:
            # the dataset's name: it may be held out or the one fitted on
            tables = {f"positions of {Path(self.dataset).name}" if self.dataset is not None
                      else "positions": e}
        return prediction.plot_coverage(tables, path, title=f"{title}\n{self.uncertainty_label()}"
                                        if title else self.uncertainty_label())

    def uncertainty_label(self) -> str:
        """Which predicted covariance the coverage uses, in words."""
        if self.uncertainty == "stated":
            return "stated noise"
        if self.uncertainty == "cv":
            return (f"scaled by s0 = {self.variance_factor:.3g} times the cross-validated "
                    f"factor {self.predictive_factor:.3g}")
        return f"scaled by the fit's variance factor s0 = {self.variance_factor:.3g}"

    def range_summary(self) -> dict | None:
        """Poses inside and outside the calibrated joint ranges: ``poses_outside``,
        ``poses``, ``joints`` (joint -> poses outside on it) and per group (``inside``,
        ``outside``) its ``n_position``, ``position_rmse`` (m) and, with an uncertainty,
        the share within 1, 2, 3 sigma (3-D)."""
        if self.ranges is None:
            return None
        e = self.errors
        per_pose = e.groupby("pose", sort=False)["outside_range"].first()
        out = {"poses": int(len(per_pose)), "poses_outside": int((per_pose != "").sum()),
               "joints": count_outside(per_pose)}
        for label, rows in (("inside", e["outside_range"] == ""),
                            ("outside", e["outside_range"] != "")):
            g = e[rows]
            entry = {"n_position": int(len(g)), "position_rmse":
                     float(np.sqrt(np.mean(g["position_error"] ** 2))) if len(g) else np.nan}
            if "mahalanobis2" in g and len(g):
                d2 = g["mahalanobis2"].to_numpy(float)
                entry["within"] = {k: float(np.mean(d2 <= prediction.CHI2_3[k]))
                                   for k in prediction.SIGMA_LEVELS}
            out[label] = entry
        return out

    def _range_lines(self, units: Units) -> list[str]:
        r = self.range_summary()
        if r is None:
            return []
        joints = ", ".join(f"{n} {c}" for n, c in r["joints"].items())
        lines = [f"calibrated joint ranges (fit.yaml): {r['poses_outside']} of {r['poses']} "
                 f"poses outside them" + (f" ({joints})" if joints else "")]
        if r["poses_outside"]:
            for label in ("inside", "outside"):
                g = r[label]
                row = (f"  {label:<8} {g['n_position']:>5} positions, RMSE "
                       f"{g['position_rmse'] / units.shown.length_scale:.4g} "
                       f"{units.shown.length}")
                if "within" in g:
                    row += ", within 1 / 2 / 3 sigma " + " / ".join(
                        f"{100 * g['within'][k]:.0f} %" for k in (1, 2, 3))
                lines.append(row)
        return lines


#: median |error| / predicted sigma beyond which the held-out poses are of another setup
FAR_BEYOND_SIGMA = 20.0


def evaluate(result_path, dataset, uncertainty: str = "scaled", *,
             without_deflection: bool = False) -> Evaluation:
    """Errors of the result folder ``result_path`` on ``dataset`` (a loaded
    :class:`probcal.dataset.Dataset` with poses). ``uncertainty``: 'stated', 'scaled' (by
    the fit's variance factor), 'cv' (scaled, times the cross-validated factor) or
    'none'. ``without_deflection``: the folder's arm.yaml and frames.yaml alone, its
    deflection.yaml ignored (what a tool reading only docs/format.md's files predicts)."""
    if uncertainty not in UNCERTAINTY:
        raise ArgumentError(None, f"uncertainty must be one of {', '.join(UNCERTAINTY)}, got "
                                  f"{uncertainty!r}")
    if not isinstance(result_path, (str, Path)):
        raise ProbcalError(None, f"evaluate reads a result folder: give its path, not a "
                                 f"{type(result_path).__name__}")
    dataset = as_dataset(dataset)
    result_path = Path(result_path)
    if without_deflection and not (result_path / DEFLECTION).is_file():
        raise CalibrationError(result_path / DEFLECTION, "missing: --without-deflection "
                                                         "needs a result with a deflection "
                                                         "model")
    res = load_result(result_path, without_deflection=without_deflection)
    arm = res["arm"]
    ds_path = None if dataset.path is None else Path(dataset.path)
    poses_file = None if ds_path is None else ds_path / "poses.csv"
    if dataset.poses is None or len(dataset.poses) == 0:
        raise DatasetError(poses_file, "no tracker poses to evaluate on")
    differ = joints_differ(arm, dataset.arm)
    if differ:
        raise DatasetError(None if ds_path is None else ds_path / "arm.yaml",
                           f"not the result's arm: {differ}")
    frames = res["frames"]
    missing = [f"tracker {t!r}" for t in sorted(set(dataset.poses["tracker"])
                                                 - set(frames.trackers))] + \
        [f"marker {m!r}" for m in sorted(set(dataset.poses["marker"]) - set(frames.markers))]
    if missing:
        methods = (res.get("fit") or {}).get("methods") or []
        has = (f"it has trackers {', '.join(frames.trackers) or 'none'} and markers "
               f"{', '.join(frames.markers) or 'none'}"
               + (f", calibrated with {', '.join(methods)}" if methods else ""))
        raise CalibrationError(poses_file, f"the result {result_path} has no frame for "
                                           f"{', '.join(missing)} ({has})")
    errors = heldout_errors(arm, frames, dataset.poses, deflection=res.get("deflection"))
    summary = {"all": error_summary(errors)}
    if errors["marker"].nunique() > 1:
        for marker, g in errors.groupby("marker", sort=True):
            summary[str(marker)] = error_summary(g)
    out = Evaluation(result=result_path, dataset=ds_path, errors=errors, summary=summary)
    if without_deflection:
        out.notes.append("deflection.yaml ignored: arm.yaml and frames.yaml alone (the rigid "
                         "part, the arm at the fitted poses' mean deflection); the predicted "
                         "uncertainty leaves out the deflection the rigid part cannot follow")
    ranges = (res.get("fit") or {}).get("joint_ranges")
    if ranges:
        out.ranges = ranges_in_units(checked_joint_ranges(ranges, arm, result_path / "fit.yaml"),
                                     arm, arm.units, to_si=True)
        names = list(arm.joint_names)
        out.errors["outside_range"] = outside_ranges(out.ranges, names,
                                                     dataset.poses[names].to_numpy(float))
    if uncertainty == "none":
        return out
    try:
        model = prediction.load_result_model(result_path, loaded=res)
    except CalibrationError as e:
        out.notes.append(f"no predicted uncertainty: {e.message}")
        return out
    s0 = model.variance_factor
    if uncertainty in ("scaled", "cv") and not np.isfinite(s0):
        out.notes.append("no predicted uncertainty: fit.yaml gives no chi2 / dof to scale by")
        return out
    if uncertainty in ("scaled", "cv") and model.fit.get("robust"):
        out.notes.append(f"the fit was robust ({model.fit['robust']}): s0 = sqrt(2 x robust "
                         f"cost / dof), a rough scale of the kernel-shrunk residuals, not "
                         f"an estimate of the noise (docs/conventions.md)")
    k = 1.0
    if uncertainty == "cv":
        info = model.fit.get("predictive_variance") or {}
        if "factor" not in info:
            raise CalibrationError(result_path / "fit.yaml",
                                   "no predictive_variance: calibrate with --predictive-cv "
                                   "for --uncertainty cv")
        k = float(info["factor"])
        out.predictive_factor = k
    from probcal.selection import with_fit_joint_sigma
    sensors = with_fit_joint_sigma(dataset, model.fit).sensors   # the fit's joint noise
    table = prediction.predict_positions(model, dataset.poses, sensors=sensors,
                                         variance_factor=1.0 if uncertainty == "stated"
                                         else s0 * k)
    out.errors["sigma"] = table["sigma"].to_numpy()
    out.errors["mahalanobis2"] = table["mahalanobis2"].to_numpy()
    out.coverage = prediction.coverage(table)
    out.uncertainty, out.variance_factor = uncertainty, s0
    ratio = float(np.median(out.errors["position_error"] / out.errors["sigma"]))
    if uncertainty != "stated" and ratio > FAR_BEYOND_SIGMA:
        out.notes.append(f"the errors are {ratio:.3g} times their predicted sigma (median): "
                         f"not the arm's uncertainty but another setup. Was the tracker "
                         f"moved since the calibration (another session or seed)? Its frame "
                         f"must then be registered again on these poses: calibrate them with "
                         f"--model frames and the result's arm.yaml as the nominal")
    return out
