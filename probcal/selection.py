"""Model selection for small datasets: a ladder of models, chosen on poses not fitted.

A real arm measured at a few dozen poses cannot support every DH parameter: the full
model fits the training poses best and may predict new ones worse. The ladder, from
smallest to largest (each a set of DH parameters estimated; the tracker and marker
frames are always estimated):

============  ================================================================
rung          DH parameters estimated
============  ================================================================
``frames``    none: registration only (trackers and markers), the nominal arm
``offsets``   joint offsets: ``theta_offset`` of revolute joints, ``d`` of
              prismatic ones (those the data determine)
``flange``    those that move the origin of the last link frame n (the flange)
              with the tracker frame free, judged at the nominal over the
              training poses; those seen only through the markers' offsets from
              the flange are held (for TIAGo the tilt and offset of the last axis,
              ``arm_6_joint.alpha`` and ``.a``). This is FIGAROH's ``full_params``
              rule (its parameters are chosen on the tool frame's origin, and the
              marker point is added afterwards). It depends on where frame n's
              origin is: ``probcal model from-urdf`` puts it on the ``--tip`` link
              where it can.
``full``      every DH parameter the data determine
``prior``     every DH parameter, with a tolerance prior centred at the nominal
              (``sigma_length``, ``sigma_angle``), a ridge toward the nominal
============  ================================================================

Choice. ``select_model`` scores every candidate by the RMS position error of the marker
points it did not fit: either on a separate validation dataset (fit on all training
poses, predict the validation poses), or by K-fold cross-validation over the training
poses (default, K = 5). Folds are deterministic: the distinct pose ids, sorted, go to fold
``rank mod K``; all markers of a pose (rows with the same ``pose``) stay in one fold.
Each fold's fit starts from the full-data fit of the same candidate (a warm start) and
estimates the same DH parameters. The candidate with the smallest score is
chosen; on a tie the smaller model (earlier in the ladder) wins.

Tolerance priors and the variance factor. A prior's weight against the data is the ratio
of the data's sigma to the prior's. When the stated sensor noise is far below the
residuals (a tracker steady to 0.2 mm on an arm with 2 mm of backlash), a 1 mm prior would
weigh almost nothing. So the prior rung scales the stated noise by the variance factor
``s0 = sqrt(chi2 / dof)`` of the unregularised full fit (at least 1): the prior sigmas in
the graph are ``tolerance / s0``, which is the same as stating the data noise ``s0`` times
larger. The tolerance grid (default 0.1, 0.3, 1, 3 mm with 0.05, 0.15, 0.5, 1.5 deg) is scored
like the other rungs.

Joint-reading noise. The pose factor whitens the marker positions of a pose with
``sigma_p^2 I + J_q diag(sigma_q^2) J_q^T`` (errors in variables; point markers of one
pose jointly). An arm with backlash has
joint errors far above its encoders' resolution; :func:`select_joint_sigma` scores a grid
of revolute joint sigmas (default: as stated, 0.25, 0.5, 1, 2, 5 mrad) the same way, with one
rung (default ``full``), and the ladder is then chosen with the best one.

Predictive variance by cross-validation. The covariance of a prediction (parameters
plus a new measurement's noise, scaled by the fit's ``s0``) is honest where the model is;
away from the training poses, error the model does not contain (backlash, compliance,
extrapolation) adds to it. :func:`predictive_variance_factor` measures that on the
training data: the same K folds, each fold's fit predicting its held-out poses with their
covariance (scaled by that fit's own ``s0``); ``factor = sqrt(mean(d^2) / 3)`` over the
held-out positions' squared Mahalanobis distances ``d^2`` (1 for an honest prediction).
Predictions at new poses then use ``s0 * factor`` (``probcal evaluate --uncertainty cv``).

Everything is SI inside; tables for printing and fit.yaml are in the dataset's units.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from probcal.calibration import calibrate
from probcal.dataset import Dataset, as_dataset
from probcal.errors import CalibrationError, ProbcalError
from probcal.model.arm import joints_differ
from probcal.solve import Result
from probcal.units import ANGLE_TO_SI, Units, shown_length

RUNGS = ("frames", "offsets", "flange", "full", "prior")
MODELS = ("auto",) + RUNGS
DEFAULT_TOLERANCES = tuple((length * 1e-3, np.deg2rad(length / 2.0))
                           for length in (0.1, 0.3, 1.0, 3.0))
DEFAULT_JOINT_SIGMAS = (None, 0.25e-3, 0.5e-3, 1e-3, 2e-3, 5e-3)   # rad; None: as stated


def offset_mask(arm) -> np.ndarray:
    """(4n,) bool: each joint's offset, ``theta_offset`` (revolute) or ``d`` (prismatic)."""
    mask = np.zeros(arm.n_params, dtype=bool)
    for j, joint in enumerate(arm.joints):
        mask[4 * j + (joint.fields.index("d") if joint.is_prismatic else 0)] = True
    return mask


def flange_mask(arm, q) -> np.ndarray:
    """(4n,) bool: DH parameters that move the origin of frame n over the configurations
    ``q`` (N, n) with a rigid tracker frame free (greedy identifiability, nominal arm)."""
    from probcal.identifiability import find_identifiable
    from probcal.model.kinematics import point_jacobian
    from probcal.spatial import skew

    q = np.asarray(q, dtype=float)
    p0, J = point_jacobian(arm, q, np.zeros(3))                # (N, 3), (N, 3, 4n)
    # a tracker motion [omega, v] of frame 0 moves p0 by omega x p0 + v
    A_tr = np.concatenate([-skew(p0), np.broadcast_to(np.eye(3), p0.shape + (3,))], axis=2)
    return find_identifiable(A_tr.reshape(-1, 6), J.reshape(-1, arm.n_params)).free


def rung_hold(arm, rung: str, q=None) -> np.ndarray | None:
    """(4n,) bool mask of DH parameters a rung keeps at nominal (None: none held).
    ``flange`` needs the training configurations ``q`` (N, n)."""
    if rung == "frames":
        return np.ones(arm.n_params, dtype=bool)
    if rung == "offsets":
        return ~offset_mask(arm)
    if rung == "flange":
        if q is None:
            raise ProbcalError(None, "the flange model needs the training configurations")
        return ~flange_mask(arm, q)
    if rung in ("full", "prior"):
        return None
    raise ProbcalError(None, f"unknown model {rung!r} (use {', '.join(MODELS)})")


@dataclass(frozen=True)
class Candidate:
    """One model to try: a rung and, for ``prior``, the tolerance (m, rad)."""

    rung: str
    tolerance: tuple[float, float] | None = None

    def label(self, units: Units) -> str:
        """'full', or 'prior 0.1 mm / 0.05 deg' in ``units`` (fit.yaml's: the arm's; the
        terminal's: :attr:`Units.shown`)."""
        if self.tolerance is None:
            return self.rung
        length, angle = self.tolerance
        return (f"prior {length / units.length_scale:.4g} {units.length} / "
                f"{angle / units.angle_scale:.4g} {units.angle}")

    def fit_entry(self, units: Units, variance_factor: float) -> dict:
        """fit.yaml's ``model`` mapping of a fit with this candidate (its prior scaled by
        ``variance_factor``), lengths and angles in ``units``."""
        info = {"name": self.rung, "label": self.label(units)}
        if self.tolerance is not None:
            info["tolerance"] = {"length": self.tolerance[0] / units.length_scale,
                                 "angle": self.tolerance[1] / units.angle_scale}
            info["variance_factor"] = variance_factor
        return info


def check_fold_count(dataset, folds: int) -> None:
    """A CalibrationError naming the dataset unless 2 <= ``folds`` <= its number of poses
    (a dataset without poses is left to the caller)."""
    if dataset.poses is None:
        return
    n_poses = dataset.poses["pose"].nunique()
    if not 2 <= folds <= n_poses:
        raise CalibrationError(None if dataset.path is None else str(dataset.path),
                               f"--folds must be between 2 and the number of poses "
                               f"({n_poses}), got {folds}")


def candidates(rungs=RUNGS, tolerances=DEFAULT_TOLERANCES) -> list[Candidate]:
    """The ladder in order; ``prior`` expands to one candidate per tolerance."""
    out = []
    for rung in rungs:
        if rung not in RUNGS:
            raise ProbcalError(None, f"unknown model {rung!r} (use {', '.join(MODELS)})")
        if rung == "prior":
            out.extend(Candidate("prior", (float(l), float(a))) for l, a in tolerances)
        else:
            out.append(Candidate(rung))
    return out


def fit_candidate(dataset: Dataset, cand: Candidate, methods=None, *,
                  variance_factor: float = 1.0, start: Result | None = None,
                  reidentify: bool = True, same_parameters: bool = False,
                  **kwargs) -> Result:
    """Calibrate ``dataset`` with one candidate model (see the module docstring).

    ``start``: a result to start from (warm start); ``same_parameters``: estimate only
    the DH parameters ``start`` estimated (cross-validation folds)."""
    prior = None
    if cand.rung == "prior":
        if cand.tolerance is None:
            raise ProbcalError(None, "the prior model needs a tolerance (length, angle)")
        prior = np.asarray(cand.tolerance, dtype=float) / max(float(variance_factor), 1.0)
    if cand.rung == "flange":
        # The rule is structural (judged at the nominal). Parameters that the data leave
        # undetermined at the nominal but determine at the estimate (a DH singularity,
        # see probcal.calibration) are left to the data: the fit starts from the full
        # model's estimate (or ``start``) and judges identifiability there.
        if dataset.poses is None:
            raise CalibrationError(dataset.path, "the flange model needs poses.csv")
        names = dataset.arm.param_names
        if start is not None and "flange_held" in start.fit:
            hold = np.isin(names, start.fit["flange_held"])
        else:
            if start is None:
                start = fit_candidate(dataset, Candidate("full"), methods, **kwargs)
            q = dataset.poses.drop_duplicates("pose")[dataset.arm.joint_names].to_numpy(float)
            hold = ~flange_mask(dataset.arm, q) & ~np.isin(names,
                                                           start.fit.get("reidentified", []))
        reidentify = False
    else:
        hold = rung_hold(dataset.arm, cand.rung)
    if start is not None and same_parameters:
        # the same parameters as the fit started from (its identifiability was judged on
        # more data; judging again at its estimate could free near-dependent ones)
        held = ~start.identifiability.free
        hold = held if hold is None else (hold | held)
    result = calibrate(dataset, methods, dh_prior_sigma=prior, hold=hold, start=start,
                       reidentify=reidentify, **kwargs)
    if cand.rung == "flange":
        # it started from another fit's estimate: 'before' is where that fit started
        # (the nominal arm, for the user's fit), not the warm start
        for key in ("chi2_measurements_before", "position_rms_before"):
            if key in start.fit:
                result.fit[key] = start.fit[key]
    if hold is not None:
        names = dataset.arm.param_names
        for i in np.flatnonzero(hold & ~result.identifiability.free):
            result.fit["held"][names[i]] = f"held at nominal by the model '{cand.rung}'"
        if cand.rung == "flange":
            result.fit["flange_held"] = [names[i] for i in np.flatnonzero(hold)]
    return result


def variance_factor(result: Result) -> float:
    """``sqrt(chi2 / dof)`` of a fit (NaN without degrees of freedom)."""
    dof = result.fit.get("dof", 0)
    return float(np.sqrt(result.fit["chi2"] / dof)) if dof > 0 else float("nan")


def pose_folds(poses: pd.DataFrame, k: int) -> np.ndarray:
    """Fold index (0..k-1) of every row: distinct pose ids sorted, fold = rank mod k."""
    ids = poses["pose"].to_numpy()
    uniq = np.array(sorted(set(ids.tolist()), key=lambda v: (str(type(v)), v)), dtype=object)
    rank = {v: i for i, v in enumerate(uniq.tolist())}
    return np.array([rank[v] % k for v in ids.tolist()], dtype=int)


def position_errors(result: Result, poses: pd.DataFrame, where: str = "poses") -> np.ndarray:
    """(N, 3) predicted minus measured marker positions (m) of a poses table."""
    from probcal.analysis.metrics import heldout_errors
    try:
        e = heldout_errors(result.arm, {"trackers": result.trackers, "markers": result.markers},
                           poses, deflection=result.deflection)
    except CalibrationError as err:
        raise CalibrationError(where, err.message) from None
    return e[["ex", "ey", "ez"]].to_numpy(float)


def _rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) if len(e) else float("nan")


@dataclass
class Selection:
    """The outcome of :func:`select_model` (SI inside)."""

    criterion: str                    # "cross-validation" or "validation"
    table: pd.DataFrame               # one row per candidate (SI; see to_dict for units)
    chosen: Candidate
    folds: int | None = None
    validation: str | None = None
    variance_factor: float = 1.0
    fits: dict = field(default_factory=dict, repr=False)   # Candidate -> full-data Result
    failed: dict = field(default_factory=dict)             # Candidate -> why it has no fit
    deflection: tuple = ()            # joints deflected in every candidate (rounds of choices)

    def _why_not_fitted(self, units: Units) -> dict:
        """Table label -> why that candidate has no fit."""
        return {c.label(units): m for c, m in self.failed.items()}

    def to_dict(self, units: Units) -> dict:
        """fit.yaml's ``model_selection`` mapping, lengths in ``units``."""
        L = units.length_scale
        rows = []
        why = self._why_not_fitted(units)
        for _, r in self.table.iterrows():
            row = {"model": str(r["model"]), "rung": str(r["rung"]),
                   "dh_estimated": None if not np.isfinite(r["dh_estimated"])
                   else int(r["dh_estimated"]),
                   "train_rmse": _num(r["train_rmse"] / L),
                   "score_rmse": _num(r["score_rmse"] / L),
                   "chosen": bool(r["chosen"])}
            if str(r["model"]) in why:
                row["failed"] = why[str(r["model"])]
            rows.append(row)
        return {"criterion": self.criterion, "folds": self.folds,
                "validation": self.validation, "score": "RMS marker position error of "
                "poses not fitted", "length_unit": units.length,
                "variance_factor": _num(self.variance_factor),
                **({"deflection": list(self.deflection)} if self.deflection else {}),
                "chosen": self.chosen.label(units), "candidates": rows}

    def text(self, units: Units) -> str:
        """The table as aligned lines (lengths in ``units``)."""
        L = units.length_scale
        what = (f"{self.folds}-fold cross-validation over poses" if self.criterion ==
                "cross-validation" else f"validation on {self.validation}")
        head = "CV RMSE" if self.criterion == "cross-validation" else "valid. RMSE"
        # a prior's tolerance as the terminal shows lengths (mm for an arm in m)
        shown = [Candidate(r["rung"], None if not np.isfinite(r["tolerance_length"]) else
                           (r["tolerance_length"], r["tolerance_angle"])).label(units.shown)
                 for _, r in self.table.iterrows()]
        width = max(len(m) for m in shown)
        with_ = f", deflecting {', '.join(self.deflection)}" if self.deflection else ""
        lines = [f"model selection: {what} (variance factor {self.variance_factor:.3g}"
                 f"{with_})",
                 f"  {'model':<{width}}  {'DH est.':>7}  {'train RMSE':>10}  {head:>11}"]
        why = self._why_not_fitted(units)
        for (_, r), label in zip(self.table.iterrows(), shown):
            mark = "  <- chosen" if r["chosen"] else ""
            if str(r["model"]) in why:
                lines.append(f"  {label:<{width}}  not fitted: {why[str(r['model'])]}")
                continue
            lines.append(f"  {label:<{width}}  {int(r['dh_estimated']):>7}  "
                         f"{_length(r['train_rmse'] / L, units.length, 7)}  "
                         f"{_length(r['score_rmse'] / L, units.length, 8)}{mark}")
        return "\n".join(lines)


def _length(v, unit: str, width: int) -> str:
    """A table cell: a length given in ``unit``, printed in mm to the micrometre with its
    unit (:func:`probcal.units.shown_length`)."""
    v, name = shown_length(float("nan") if v is None else float(v), unit)
    return f"{v:>{width}.3f} {name:<2}"


def _num(v) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None


def select_model(dataset: Dataset, methods=None, *, validation: Dataset | None = None,
                 folds: int = 5, rungs=RUNGS, tolerances=DEFAULT_TOLERANCES,
                 flange_start: Result | None = None, **kwargs) -> Selection:
    """Fit every candidate on ``dataset`` and score it on poses it did not fit.

    ``validation``: a dataset of the same arm, trackers and markers (scored with the fits
    on all of ``dataset``); without it, ``folds``-fold cross-validation over the poses of
    ``dataset``. Other keyword arguments go to :func:`probcal.calibration.calibrate`.
    Needs poses.csv (the open-loop method): only marker positions are scored.
    ``flange_start``: a flange fit of this dataset to start the flange rung from (its
    held parameters; else the full fit is made first).
    """
    dataset = as_dataset(dataset)
    validation = None if validation is None else as_dataset(validation, "validation")
    file = None if dataset.path is None else str(dataset.path)
    if dataset.poses is None:
        raise CalibrationError(file, "model selection scores marker positions: it needs "
                                     "poses.csv")
    if methods is not None and "open-loop" not in methods:
        raise CalibrationError(file, "model selection scores the open-loop marker positions: "
                                     "--methods must include open-loop")
    cands = candidates(rungs, tolerances)
    if validation is None:
        check_fold_count(dataset, folds)
    if validation is not None:
        vfile = None if validation.path is None else str(validation.path)
        if validation.poses is None:
            raise CalibrationError(vfile, "the validation dataset has no poses.csv")
        differ = joints_differ(dataset.arm, validation.arm)
        if differ:
            raise CalibrationError(vfile, f"the validation arm is not the training arm: "
                                          f"{differ}")

    fits: dict[Candidate, Result] = {}
    failed: dict[Candidate, str] = {}     # a candidate that cannot be fitted is not chosen

    def fit(cand, **kw):
        try:
            fits[cand] = fit_candidate(dataset, cand, methods, **kw, **kwargs)
        except ProbcalError as e:
            failed[cand] = e.message

    vf = 1.0
    order = sorted(cands, key=lambda c: c.rung in ("prior", "flange"))   # the full fit first
    full = Candidate("full")
    for cand in order:
        needs_full = cand.rung == "prior" or (cand.rung == "flange" and flange_start is None)
        if needs_full and full not in fits and full not in failed:
            fit(full)
        if needs_full and full in failed:
            failed.setdefault(cand, "it starts from the full model, which was not fitted")
            continue
        if cand.rung == "prior" and vf == 1.0:
            s0 = variance_factor(fits[full])
            vf = s0 if np.isfinite(s0) and s0 > 1.0 else 1.0
        if cand in fits or cand in failed:
            continue
        start = (flange_start or fits[full]) if cand.rung == "flange" else None
        fit(cand, variance_factor=vf, start=start)
        if cand in failed:
            continue
        if start is not None:               # "before" means the nominal arm, registered
            for key in ("chi2_measurements_before", "position_rms_before"):
                fits[cand].fit[key] = start.fit[key]

    scores = {c: float("nan") for c in failed}
    if validation is not None:
        where = f"{vfile or 'validation'}/poses.csv"
        for cand in cands:
            if cand in fits:
                scores[cand] = _rmse(position_errors(fits[cand], validation.poses, where))
    else:
        fold = pose_folds(dataset.poses, folds)
        errs: dict[Candidate, list] = {c: ([] if c in fits else None) for c in cands}
        for k in range(folds):
            train = replace(dataset, poses=dataset.poses[fold != k].reset_index(drop=True))
            test = dataset.poses[fold == k].reset_index(drop=True)
            for cand in cands:
                if errs[cand] is None:
                    continue
                try:
                    res = fit_candidate(train, cand, methods, variance_factor=vf,
                                        start=fits[cand], reidentify=False,
                                        same_parameters=True, **kwargs)
                except ProbcalError:
                    errs[cand] = None                 # this fold cannot support the model
                    continue
                errs[cand].append(position_errors(res, test))
        for cand in cands:
            scores[cand] = _rmse(np.concatenate(errs[cand])) if errs[cand] else float("nan")

    finite = [c for c in cands if np.isfinite(scores[c])]
    if not finite:
        why = "; ".join(f"{c.label(dataset.arm.units)}: {m}" for c, m in failed.items())
        raise CalibrationError(file, "no candidate model could be scored"
                               + (f" ({why})" if why else ""))
    best = min(finite, key=lambda c: (round(scores[c], 12), cands.index(c)))
    units = dataset.arm.units
    table = pd.DataFrame({
        "model": [c.label(units) for c in cands],
        "rung": [c.rung for c in cands],
        "tolerance_length": [np.nan if c.tolerance is None else c.tolerance[0] for c in cands],
        "tolerance_angle": [np.nan if c.tolerance is None else c.tolerance[1] for c in cands],
        "dh_estimated": [float(fits[c].identifiability.free.sum()) if c in fits else np.nan
                         for c in cands],
        "train_rmse": [fits[c].fit["position_rms_after"].get("open-loop", np.nan)
                       if c in fits else np.nan for c in cands],
        "score_rmse": [scores[c] for c in cands],
        "chosen": [c == best for c in cands],
    })
    return Selection(criterion="validation" if validation is not None else "cross-validation",
                     table=table, chosen=best, folds=None if validation is not None else folds,
                     validation=None if validation is None else (vfile or "validation"),
                     variance_factor=vf, fits=fits, failed=failed)


def calibrate_model(dataset: Dataset, model: str = "full", methods=None, *,
                    tolerance=None, validation: Dataset | None = None, folds: int = 5,
                    tolerances=DEFAULT_TOLERANCES, **kwargs) -> tuple[Result, Selection | None]:
    """Calibrate with one rung of the ladder, or choose it (``model="auto"``).

    ``prior`` with ``tolerance`` (m, rad) fits that tolerance; without one it chooses the
    tolerance among ``tolerances`` like ``auto`` does. Returns the result (its ``fit``
    records ``model`` and, when chosen, ``model_selection``) and the Selection or None.
    """
    if model not in MODELS:
        raise ProbcalError(None, f"unknown model {model!r} (use {', '.join(MODELS)})")
    dataset = as_dataset(dataset)
    validation = None if validation is None else as_dataset(validation, "validation")
    t0 = time.perf_counter()
    units = dataset.arm.units
    selection = None
    if model == "auto" or (model == "prior" and tolerance is None):
        rungs = RUNGS if model == "auto" else ("prior",)
        selection = select_model(dataset, methods, validation=validation, folds=folds,
                                 rungs=rungs, tolerances=tolerances, **kwargs)
        chosen = selection.chosen
        result = selection.fits[chosen]
        vf = selection.variance_factor
    else:
        chosen = Candidate(model, None if model != "prior" else
                           (float(tolerance[0]), float(tolerance[1])))
        vf = 1.0
        if model == "prior":
            full = fit_candidate(dataset, Candidate("full"), methods, **kwargs)
            s0 = variance_factor(full)
            vf = s0 if np.isfinite(s0) and s0 > 1.0 else 1.0
        result = fit_candidate(dataset, chosen, methods, variance_factor=vf, **kwargs)
    result.fit["model"] = chosen.fit_entry(units, vf)
    if selection is not None:
        result.fit["model_selection"] = selection.to_dict(units)
    # "total": the chosen model's own calibration; "with_selection": everything above
    result.fit["seconds"]["with_selection"] = time.perf_counter() - t0
    return result, selection


def validation_score(result: Result, validation: Dataset) -> dict:
    """fit.yaml's ``validation`` entry: RMS marker position error on a dataset's poses."""
    units = result.nominal_arm.units
    where = f"{validation.path or 'validation'}/poses.csv"
    if validation.poses is None:
        raise CalibrationError(validation.path, "the validation dataset has no poses.csv")
    differ = joints_differ(result.nominal_arm, validation.arm)
    if differ:
        raise CalibrationError(validation.path, f"the validation arm is not the training "
                                                f"arm: {differ}")
    e = position_errors(result, validation.poses, where)
    return {"dataset": str(validation.path or "validation"), "rows": int(len(e)),
            "position_rmse": _rmse(e) / units.length_scale, "length_unit": units.length}


def _candidate_of(result: Result) -> tuple[Candidate, float]:
    """The ladder rung a result was fitted with (fit.yaml ``model``; default ``full``) and
    the variance factor its prior was scaled by."""
    info = result.fit.get("model") or {"name": "full"}
    tol = info.get("tolerance")
    if tol is not None:
        u = result.nominal_arm.units
        tol = (tol["length"] * u.length_scale, tol["angle"] * u.angle_scale)
    return Candidate(info["name"], tol), float(info.get("variance_factor", 1.0))


def predictive_variance_factor(dataset: Dataset, result: Result, methods=None, *,
                               folds: int = 5, **kwargs) -> dict:
    """How much the scaled covariance underestimates the errors at poses not fitted (the
    module docstring): K-fold cross-validation over the poses of ``dataset`` with the
    model of ``result`` (its rung, warm-started from it, the same DH parameters).

    Returns fit.yaml's ``predictive_variance`` entry: ``method`` ('cross-validation'),
    ``folds``, ``positions`` (held-out marker positions scored), ``factor``
    (``sqrt(mean d^2 / 3)``), ``mean_mahalanobis2``, ``within_1_2_3_sigma`` (the shares
    of the held-out positions within 1, 2, 3 sigma before the factor) and ``seconds``."""
    from probcal.analysis import prediction
    dataset = as_dataset(dataset)

    file = None if dataset.path is None else str(Path(dataset.path) / "poses.csv")
    if dataset.poses is None or len(dataset.poses) == 0:
        raise CalibrationError(file, "the predictive variance is cross-validated on marker "
                                     "positions: it needs poses.csv")
    if "open-loop" not in result.methods:
        raise CalibrationError(file, f"the predictive variance is cross-validated on the "
                                     f"tracker poses, but the calibration used "
                                     f"{', '.join(result.methods)} only (add open-loop)")
    differ = joints_differ(result.nominal_arm, dataset.arm)
    if differ:
        raise CalibrationError(file, f"not the result's arm: {differ}")
    check_fold_count(dataset, folds)
    t0 = time.perf_counter()
    if result.deflection is not None and not kwargs.get("deflection"):
        # the result's own deflecting joints (not given: the folds would fit them rigid)
        kwargs["deflection"] = [result.nominal_arm.joints[j].name
                                for j in result.deflection.joints]
        kwargs.setdefault("gravity", tuple(result.deflection.gravity))
    cand, vf = _candidate_of(result)
    fold = pose_folds(dataset.poses, folds)
    d2 = []
    for k in range(folds):
        train = replace(dataset, poses=dataset.poses[fold != k].reset_index(drop=True))
        test = dataset.poses[fold == k].reset_index(drop=True)
        try:
            res = fit_candidate(train, cand, methods, variance_factor=vf, start=result,
                                reidentify=False, same_parameters=True, **kwargs)
        except ProbcalError as e:
            raise CalibrationError(file, f"cross-validation fold {k + 1} of {folds} cannot "
                                         f"be fitted: {e.message}") from None
        s0 = variance_factor(res)
        if not np.isfinite(s0):
            raise CalibrationError(file, f"cross-validation fold {k + 1} of {folds} leaves "
                                         f"its fit no degrees of freedom (too few poses for "
                                         f"this model): the predictive variance cannot be "
                                         f"cross-validated")
        table = prediction.predict_positions(res, test, sensors=train.sensors,
                                             variance_factor=s0)
        d2.append(table["mahalanobis2"].to_numpy(float))
    d2 = np.concatenate(d2)
    return {"method": "cross-validation", "folds": int(folds), "positions": int(len(d2)),
            "factor": float(np.sqrt(np.mean(d2) / 3.0)),
            "mean_mahalanobis2": float(np.mean(d2)),
            "within_1_2_3_sigma": [float(np.mean(d2 <= prediction.CHI2_3[k]))
                                   for k in prediction.SIGMA_LEVELS],
            "seconds": time.perf_counter() - t0}


def predictive_line(info: dict) -> str:
    """One line for fit.yaml's ``predictive_variance`` entry."""
    within = " / ".join(f"{100 * v:.0f} %" for v in info["within_1_2_3_sigma"])
    return (f"  predictive variance ({info['folds']}-fold cross-validation, "
            f"{info['positions']} positions): factor {info['factor']:.3g} on the scaled "
            f"covariance (before it, {within} within 1 / 2 / 3 sigma; a right covariance "
            f"gives 68 / 95 / 99.7 %)")


def model_line(result: Result, units: Units) -> str:
    """One line naming the model of a result (and its validation error, if scored)."""
    info = result.fit.get("model") or {"label": "full"}
    label = info["label"]
    if info.get("tolerance"):                   # the prior's length as the terminal shows it
        t = info["tolerance"]
        label = Candidate(info["name"], (t["length"] * units.length_scale,
                                         t["angle"] * units.angle_scale)).label(units.shown)
    line = f"  model: {label}"
    tol = result.fit.get("dh_prior")
    if tol is not None:
        length, unit = shown_length(tol["length"], tol["length_unit"])
        line += (f", with a prior of {length:.6g} {unit} / "
                 f"{tol['angle']:.6g} {tol['angle_unit']} on every DH parameter")
    sel = result.fit.get("model_selection")
    if sel:
        how = (f"{sel['folds']}-fold cross-validation" if sel["criterion"] ==
               "cross-validation" else f"validation on {sel['validation']}")
        line += f" (chosen by {how})"
    if info.get("variance_factor") is not None:
        line += f"; prior relative to the noise scaled by {info['variance_factor']:.3g}"
    val = result.fit.get("validation")
    if val:
        line += (f"\n  validation {val['dataset']}: marker position RMSE "
                 f"{val['position_rmse']:.4g} {val['length_unit']} ({val['rows']} rows)")
    return line


def with_joint_sigma(dataset: Dataset, sigma: float | None) -> Dataset:
    """A copy with the revolute joint-reading sigma replaced (None: unchanged)."""
    if sigma is None:
        return dataset
    if not sigma > 0:
        raise ProbcalError(None, f"a joint sigma must be positive, got {sigma!r}")
    joints = dict(dataset.sensors.joints)
    joints["sigma"] = float(sigma)
    return replace(dataset, sensors=replace(dataset.sensors, joints=joints))


def with_fit_joint_sigma(dataset: Dataset, fit: dict) -> Dataset:
    """The dataset with the joint noise a fit was made with (fit.yaml ``joint_sigma``, in
    the dataset's angle unit; unchanged without it)."""
    sigma = fit.get("joint_sigma")
    return dataset if sigma is None else with_joint_sigma(
        dataset, float(sigma) * dataset.arm.units.angle_scale)


def select_joint_sigma(dataset: Dataset, methods=None, *, rung: str = "full",
                       validation: Dataset | None = None, folds: int = 5,
                       sigmas=DEFAULT_JOINT_SIGMAS, **kwargs) -> tuple[float, dict]:
    """The revolute joint-reading sigma (rad) of ``sigmas`` with the smallest error on
    poses not fitted (as :func:`select_model`, one rung); and fit.yaml's
    ``joint_sigma_selection`` mapping (angles in the dataset's units)."""
    dataset = as_dataset(dataset)
    validation = None if validation is None else as_dataset(validation, "validation")
    t0 = time.perf_counter()
    units = dataset.arm.units
    stated = float(dataset.sensors.joints["sigma"])
    rows, best, last_failure = [], None, ""
    for sigma in sigmas:
        value = stated if sigma is None else float(sigma)
        try:
            sel = select_model(with_joint_sigma(dataset, value), methods,
                               validation=validation, folds=folds, rungs=(rung,), **kwargs)
            score = float(sel.table["score_rmse"].iloc[0])
        except CalibrationError as e:                 # not fitted at this sigma
            score, last_failure = float("nan"), e.message
        rows.append({"joint_sigma": value / units.angle_scale, "stated": sigma is None,
                     "score_rmse": _num(score / units.length_scale)})
        if np.isfinite(score) and (best is None or score < best[1] - 1e-12):
            best = (value, score)
    if best is None:
        raise CalibrationError(dataset.path, f"no joint sigma could be scored ({last_failure})")
    for r in rows:
        r["chosen"] = bool(np.isclose(r["joint_sigma"] * units.angle_scale, best[0]))
    info = {"criterion": "validation" if validation is not None else "cross-validation",
            "folds": None if validation is not None else folds, "rung": rung,
            "angle_unit": units.angle, "length_unit": units.length,
            "chosen": best[0] / units.angle_scale, "candidates": rows,
            "seconds": time.perf_counter() - t0}
    return best[0], info


def joint_sigma_text(info: dict) -> str:
    """The joint-sigma table of :func:`select_joint_sigma` as aligned lines."""
    what = (f"{info['folds']}-fold cross-validation" if info["criterion"] ==
            "cross-validation" else "validation")
    with_ = f", deflecting {', '.join(info['deflection'])}" if info.get("deflection") else ""
    lines = [f"joint-reading sigma: {what}, model {info['rung']}{with_}",
             f"  {'joint sigma':>25}  {'RMSE':>10}"]
    to_mrad = 1e3 * ANGLE_TO_SI[info["angle_unit"]]
    for r in info["candidates"]:
        tag = " (stated)" if r["stated"] else ""
        mark = "  <- chosen" if r["chosen"] else ""
        mrad = f"{r['joint_sigma'] * to_mrad:.3g} mrad"
        lines.append(f"  {r['joint_sigma']:>10.4g} {info['angle_unit']:<3} {mrad:>11}  "
                     f"{_length(r['score_rmse'], info['length_unit'], 7)}"
                     f"{tag}{mark}")
    return "\n".join(lines)


#: --deflection auto adds a joint only when it lowers the score by more than this share
DEFLECTION_MIN_GAIN = 0.01


def deflection_candidates(dataset: Dataset, methods=None, **kwargs) -> list[str]:
    """Revolute joints whose compliance or backlash the training poses determine
    (probcal.model.deflection.undetermined at the nominal, frames from a plain
    registration; a term they do not determine is held at 0 in the fits)."""
    from probcal.calibration import starting_deflection
    from probcal.model.deflection import undetermined
    from probcal.problem import initial_values, measurements

    meas = measurements(dataset, methods)
    init = initial_values(dataset, meas) if meas.pose_batches else None
    arm = dataset.arm
    revolute = tuple(j for j, joint in enumerate(arm.joints) if joint.type == "revolute")
    model, D = starting_deflection(dataset, meas, init, revolute, kwargs.get("gravity"))
    bad = undetermined(model, arm, D)                 # term index -> why
    return [arm.joints[j].name for i, j in enumerate(model.joints)
            if not (2 * i in bad and 2 * i + 1 in bad)]


def select_deflection(dataset: Dataset, rung: Candidate, methods=None, *,
                      validation: Dataset | None = None, folds: int = 5,
                      **kwargs) -> tuple[Result, dict]:
    """Forward selection of the deflecting joints (``calibrate --deflection auto``).

    From no deflection, each round fits ``rung`` with every determined joint not yet in
    the model added (its compliance and backlash) and scores it as :func:`select_model`
    does (validation, or K-fold cross-validation); the best joint is added when it lowers
    the score by more than :data:`DEFLECTION_MIN_GAIN`, else the selection stops. Returns
    the chosen fit (its fit.yaml ``model`` entry as :func:`calibrate_model` writes it,
    with the variance factor that fit's prior was scaled by) and fit.yaml's
    ``deflection_selection`` mapping (lengths in the dataset's units)."""
    t0 = time.perf_counter()
    units = dataset.arm.units
    kwargs.pop("deflection", None)
    pool = deflection_candidates(dataset, methods, **kwargs)

    base = {}

    def scored(joints):
        sel = select_model(dataset, methods, validation=validation, folds=folds,
                           rungs=(rung.rung,),
                           tolerances=(rung.tolerance,) if rung.tolerance else
                           DEFAULT_TOLERANCES[:1], flange_start=base.get("fit"),
                           deflection=list(joints) or None, **kwargs)
        fit = sel.fits[sel.chosen]
        fit.fit["model"] = rung.fit_entry(units, sel.variance_factor)
        return float(sel.table["score_rmse"].iloc[0]), fit

    chosen: list[str] = []
    best_score, best_fit = scored(chosen)
    if rung.rung == "flange":
        base["fit"] = best_fit          # the flange rung's held set, for the next fits
    rows = [{"joints": [], "score_rmse": _num(best_score / units.length_scale),
             "added": True}]
    while True:
        trial = {}
        for name in pool:
            if name in chosen:
                continue
            try:
                trial[name] = scored(chosen + [name])
            except ProbcalError:
                continue                      # this joint cannot be fitted: not a candidate
            rows.append({"joints": chosen + [name],
                         "score_rmse": _num(trial[name][0] / units.length_scale),
                         "added": False})
        finite = {n: v for n, v in trial.items() if np.isfinite(v[0])}
        if not finite:
            break
        name = min(finite, key=lambda n: finite[n][0])
        score, fit = finite[name]
        if not score < best_score * (1.0 - DEFLECTION_MIN_GAIN):
            break
        chosen.append(name)
        best_score, best_fit = score, fit
        for r in rows:
            if r["joints"] == chosen:
                r["added"] = True
    info = {"criterion": "validation" if validation is not None else "cross-validation",
            "folds": None if validation is not None else folds, "rung": rung.rung,
            "joint_sigma": _num(dataset.sensors.joints["sigma"] / units.angle_scale),
            "angle_unit": units.angle, "candidates": pool, "min_gain": DEFLECTION_MIN_GAIN,
            "length_unit": units.length, "chosen": chosen, "steps": rows,
            "seconds": time.perf_counter() - t0}
    return best_fit, info


def deflection_text(info: dict) -> str:
    """The forward selection of :func:`select_deflection` as aligned lines."""
    what = (f"{info['folds']}-fold cross-validation" if info["criterion"] ==
            "cross-validation" else "validation")
    sigma = (f", joint sigma {info['joint_sigma']:.4g} {info['angle_unit']}"
             if info.get("joint_sigma") is not None else "")   # older fit.yaml: not recorded
    lines = [f"joint deflection: {what}, model {info['rung']}{sigma}, a joint added when the "
             f"RMSE drops by more than {100 * info['min_gain']:g} %"]
    width = max(len(", ".join(r["joints"]) or "none") for r in info["steps"])
    for r in info["steps"]:
        mark = "  <- added" if r["added"] and r["joints"] else ""
        label = ", ".join(r["joints"]) or "none"
        lines.append(f"  {label:<{width}}  {_length(r['score_rmse'], info['length_unit'], 7)}"
                     f"{mark}")
    lines.append(f"  chosen: {', '.join(info['chosen']) or 'no deflection'}")
    return "\n".join(lines)
