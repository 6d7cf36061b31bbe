"""A calibration report: one self-contained HTML page (and, optionally, PNG files).

    data = collect(result_dir, dataset_dir=None)        # everything the page shows
    write_report(result_dir, "report.html", dataset_dir=None, png_dir=None)

What it shows (sections of the page):
- the chi-square test of the fit (fit.yaml), per method before and after;
- the parameter table: nominal, estimate, change, standard deviation, identifiable,
  prior-dominated (when fit.yaml has it) and, for synthetic data, truth and error;
- whitened residuals per method after calibration (residuals.csv) and, with the dataset,
  before: recomputed at the solver's starting point (see :func:`collect`);
- the identifiability summary (held parameters and why; singular values if fit.yaml has
  them), the correlation matrix of the estimates (covariance.csv);
- for synthetic data (the dataset has truth/): estimate - truth with +-2 sigma bars.

Units: tables are in the result's file units (its arm.yaml ``units``); figures show
lengths in mm and angles in degrees, labelled. Nothing here imports matplotlib until a
figure is drawn, and figures never touch pyplot's global state.
"""
from __future__ import annotations

import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
from scipy import stats

from probcal.errors import DatasetError
from probcal.model.arm import joints_differ
from probcal.results import load_result
from probcal.summary import iteration_caveat
from probcal.units import Units

__all__ = ["ReportData", "collect", "write_report", "FRAME_PREFIXES"]

FRAME_PREFIXES = ("tracker.", "marker.", "ft_sensor.")
Progress = Callable[[str], None] | None


#: |correlation| from which the report lists a pair of estimates as trading with each other
STRONG_CORRELATION = 0.99


@dataclass
class ReportData:
    """What the report shows; lengths and angles in ``units`` (the result's file units).

    ``parameters``: name, group ('dh' | 'frame'), kind ('length' | 'angle'), unit, nominal,
    estimate, change (= estimate - nominal, angles wrapped), std (NaN unless identifiable),
    identifiable, status ('estimated'; 'held': at nominal, the data cannot see it;
    'combined': estimated only together with a held parameter whose effect it absorbs,
    so not identifiable on its own and without std); plus prior_dominated when fit.yaml has it and truth, error
    (= estimate - truth), z (= error / std) for DH parameters of synthetic data.
    ``residuals``: method, batch, kind, measurement, component, after (whitened, from
    residuals.csv) and, with the dataset, before (same rows, at the starting point).
    ``position_errors``: open loop, a row per poses.csv row: batch, pose, before, after
    (marker position error norm, length unit).
    """

    result_path: Path
    arm_name: str
    units: Units
    methods: list
    fit: dict
    parameters: pd.DataFrame
    covariance: pd.DataFrame | None = None
    correlation: pd.DataFrame | None = None
    residuals: pd.DataFrame | None = None
    position_errors: pd.DataFrame | None = None
    dataset_path: Path | None = None
    truth: dict | None = None            # nees, dof, p_value, n, within_2sigma
    notes: list = field(default_factory=list)
    prismatic_joints: tuple = ()         # names (their ranges are lengths)

    def strong_pairs(self, threshold: float = STRONG_CORRELATION) -> pd.DataFrame:
        """Pairs of estimated parameters with ``|r| >= threshold`` (columns parameter,
        other, r), strongest first: the data fix their combination far better than each,
        so a large change of one (a joint offset trading with a tracker's yaw) is a trade
        within the pair, not a correction of the arm."""
        rows = []
        if self.correlation is not None:
            c = self.correlation.to_numpy(float)
            names = list(self.correlation.index)
            for i, j in zip(*np.triu_indices(len(names), 1)):
                if np.isfinite(c[i, j]) and abs(c[i, j]) >= threshold:
                    rows.append({"parameter": names[i], "other": names[j], "r": float(c[i, j])})
        out = pd.DataFrame(rows, columns=["parameter", "other", "r"])
        return out.reindex(out["r"].abs().sort_values(ascending=False).index).reset_index(
            drop=True)

    @property
    def has_before(self) -> bool:
        return self.residuals is not None and "before" in self.residuals

    @property
    def singular_values(self) -> np.ndarray | None:
        sv = self.fit.get("singular_values")
        if isinstance(sv, dict):
            sv = sv.get("values")
        if sv is None:
            return None
        try:
            arr = np.asarray(sv, dtype=float).ravel()
        except (TypeError, ValueError):
            return None
        return arr if arr.size else None


def _say(progress: Progress, message: str) -> None:
    if progress is not None:
        progress(message)


def _wrap(d, kinds, units: Units):
    """Angle differences wrapped to (-half turn, half turn] in ``units``."""
    d = np.asarray(d, dtype=float).copy()
    half = np.pi / units.angle_scale
    ang = np.asarray(kinds) == "angle"
    d[ang] = (d[ang] + half) % (2 * half) - half
    return d


def _parameter_table(res: dict, fit: dict) -> pd.DataFrame:
    arm, units = res["arm"], res["arm"].units
    p = res["parameters"].copy()
    dh_kind = dict(zip(arm.param_names, arm.param_kinds))
    kinds, groups = [], []
    for name in p["name"]:
        if name in dh_kind:
            kinds.append(dh_kind[name])
            groups.append("dh")
        elif name.startswith("deflection."):        # probcal.model.deflection
            kinds.append("compliance" if name.endswith(".compliance") else "angle")
            groups.append("deflection")
        else:
            kinds.append("length" if name.rsplit(".", 1)[-1] in ("x", "y", "z") else "angle")
            groups.append("frame")
    p.insert(1, "group", groups)
    p.insert(2, "kind", kinds)
    p.insert(3, "unit", [units.name(k) for k in kinds])
    p["identifiable"] = p["identifiable"].astype(str).str.lower().isin(("true", "1"))
    p["change"] = _wrap(p["estimate"] - p["nominal"], kinds, units)
    combined = set(fit.get("combined", []) or [])
    p["status"] = np.where(p["identifiable"], "estimated",
                           np.where(p["name"].isin(combined), "combined", "held"))
    cols = ["name", "group", "kind", "unit", "nominal", "estimate", "change", "std",
            "identifiable", "status"]
    if isinstance(fit.get("prior_dominated"), dict):
        pd_map = fit["prior_dominated"]
        p["prior_dominated"] = [pd_map.get(n) for n in p["name"]]
        cols.append("prior_dominated")
    return p[cols].reset_index(drop=True)


def _correlation(cov: pd.DataFrame) -> pd.DataFrame:
    sd = np.sqrt(np.clip(np.diag(cov.to_numpy(float)), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        c = cov.to_numpy(float) / np.outer(sd, sd)
    c = np.where(np.outer(sd, sd) > 0, c, np.nan)
    np.fill_diagonal(c, np.where(sd > 0, 1.0, np.nan))
    return pd.DataFrame(np.clip(c, -1.0, 1.0), index=cov.index, columns=cov.columns)


def _check_dataset(dataset, res: dict, params: pd.DataFrame, methods: list) -> None:
    arm = res["arm"]
    file = dataset.path / "arm.yaml"
    differ = joints_differ(arm, dataset.arm)
    if differ:
        raise DatasetError(file, f"does not match the result's arm ({differ}): not the "
                                 f"dataset that was calibrated")
    units = arm.units
    nominal = dataset.arm.params / np.array([units.scale(k) for k in dataset.arm.param_kinds])
    table = params.set_index("name")["nominal"]
    for name, v in zip(dataset.arm.param_names, nominal):
        if name in table.index and not np.isclose(table[name], v, rtol=1e-9, atol=1e-9):
            raise DatasetError(file, f"nominal {name} is {v:.9g} but the result's"
                                     f" parameters.csv says "
                                     f"{table[name]:.9g}: not the dataset that was calibrated")
    missing = [m for m in methods if m not in dataset.methods]
    if missing:
        raise DatasetError(dataset.path, f"has no data for method(s) {', '.join(missing)} "
                                         f"that the result used")
    frames = res["frames"]              # the open-loop errors need every tracker and marker
    open_loop = not methods or "open-loop" in methods
    if open_loop and dataset.poses is not None and len(dataset.poses):
        absent = sorted(set(map(str, dataset.poses["tracker"])) - set(frames.trackers)) + \
            sorted(set(map(str, dataset.poses["marker"])) - set(frames.markers))
        if absent:
            raise DatasetError(res["path"] / "frames.yaml",
                               f"has no frame for {', '.join(absent)}, which "
                               f"{dataset.path / 'poses.csv'} uses: not the result of "
                               f"this dataset")


def _before(dataset, res: dict, params: pd.DataFrame, fit: dict, methods: list):
    """At the solver's starting point: the chi-square per method at the stated noise (as
    fit.yaml's ``chi2_measurements_before``), the whitened residuals (whitened as the
    final fit's, with a fused fit's noise scale) and the open-loop position errors."""
    from probcal.graph import build
    from probcal.model.kinematics import forward
    from probcal.problem import initial_values, measurements
    from probcal.solve import residual_table

    arm = res["arm"]
    from probcal.selection import with_fit_joint_sigma
    dataset = with_fit_joint_sigma(dataset, fit)   # the joint noise the fit was made with
    meas = measurements(dataset, methods or None)
    if fit.get("wrench_span"):                   # the fit did not assume the seed's model
        meas.wrench_span = False
    init = initial_values(dataset, meas)
    status = params.set_index("name")["status"]
    free = np.array([status.get(n, "held") != "held" for n in arm.param_names])
    problem = build(meas, init, free, robust=fit.get("robust"), robust_k=fit.get("robust_k"))
    # fit.yaml's chi2_measurements_before is at the stated noise (the first solve's start)
    chi2, table = residual_table(problem, problem.values)
    if fit.get("noise_scale"):                  # the fused solve rescaled a method's noise:
        from probcal.reweight import scale_noise   # shown whitened as 'after' is
        scaled = build(scale_noise(meas, fit["noise_scale"]), init, free,
                       robust=fit.get("robust"), robust_k=fit.get("robust_k"))
        table = residual_table(scaled, scaled.values)[1]

    rows = []
    frames = res["frames"]
    deflection = res.get("deflection")
    for tracker, marker, batch, ids in meas.pose_batches:
        T0 = init.trackers[tracker] @ forward(meas.arm, batch.q) @ init.markers[marker]
        q = batch.q if deflection is None else deflection.link_angles(arm, batch.q)
        T1 = frames.trackers[tracker] @ forward(arm, q) @ frames.markers[marker]
        rows.append(pd.DataFrame({
            "batch": f"{tracker}/{marker}", "pose": ids,
            "before": np.linalg.norm(T0[:, :3, 3] - batch.xyz, axis=1) / arm.units.length_scale,
            "after": np.linalg.norm(T1[:, :3, 3] - batch.xyz, axis=1) / arm.units.length_scale}))
    pos = pd.concat(rows, ignore_index=True) if rows else None
    return chi2, table, pos


def _truth(dataset, params: pd.DataFrame, cov: pd.DataFrame | None, units: Units,
           deflection=None):
    """Add truth, error, z to the DH rows (and deflection rows, with truth/deflection.yaml;
    the truth's joint offsets in the reference of the result's ``deflection``); NEES of
    those estimated."""
    from probcal.analysis.consistency import comparable_truth
    truth_arm = comparable_truth(dataset, deflection)
    scale = np.array([units.scale(k) for k in truth_arm.param_kinds])
    truth = dict(zip(truth_arm.param_names, truth_arm.params / scale))
    td = getattr(dataset, "truth_deflection", None)
    if td is not None:                              # truth/deflection.yaml (simulated)
        kinds = td.kinds() * len(td.joints)
        truth.update({n: v / units.scale(k)
                      for n, k, v in zip(td.names(truth_arm), kinds, td.values)})
    params["truth"] = [truth.get(n, np.nan) for n in params["name"]]
    params["error"] = _wrap(params["estimate"] - params["truth"], params["kind"], units)
    with np.errstate(invalid="ignore", divide="ignore"):
        params["z"] = np.where(params["identifiable"], params["error"] / params["std"], np.nan)
    est = params[params["group"].isin(("dh", "deflection")) & params["identifiable"]
                 & params["truth"].notna()]
    out = {"n": int(len(est)),
           "within_2sigma": int((est["z"].abs() <= 2.0).sum()),
           "what": "DH and joint deflection parameters" if (est["group"] == "deflection").any()
           else "DH parameters"}
    if cov is not None and len(est) and set(est["name"]) <= set(cov.index):
        C = cov.loc[est["name"], est["name"]].to_numpy(float)
        e = est["error"].to_numpy(float)
        nees = float(e @ np.linalg.lstsq(C, e, rcond=None)[0])
        out.update(nees=nees, dof=int(len(e)), p_value=float(stats.chi2.sf(nees, len(e))))
    return out


def collect(result_dir, dataset_dir=None, progress: Progress = None) -> ReportData:
    """Read a result folder (and optionally the dataset it was calibrated from).

    With the dataset, 'before' residuals are recomputed exactly where the solver started:
    the nominal arm with the nuisance frames registered to it (the classical closed
    forms), the same graph (held parameters, robust kernel) as the calibration; their
    sum of squares per method reproduces fit.yaml's ``chi2_measurements_before``. The
    dataset must be the one calibrated (same joints, nominal values and methods).
    """
    # frames.yaml is needed only to recompute the open-loop errors with the dataset
    res = load_result(result_dir, frames_required=dataset_dir is not None)
    arm = res["arm"]
    fit = dict(res.get("fit") or {})
    units = arm.units
    methods = list(fit.get("methods") or [])
    if not methods and "residuals" in res:
        methods = list(pd.unique(res["residuals"]["method"]))
    params = _parameter_table(res, fit)
    cov = res.get("covariance")
    data = ReportData(result_path=Path(result_dir), arm_name=arm.name, units=units,
                      methods=methods, fit=fit, parameters=params, covariance=cov,
                      correlation=None if cov is None or cov.empty else _correlation(cov),
                      prismatic_joints=tuple(j.name for j in arm.joints if j.is_prismatic))
    if "residuals" in res:
        r = res["residuals"].rename(columns={"whitened": "after"})
        data.residuals = r
    caveat = iteration_caveat(fit)
    if caveat:
        data.notes.append(f"{caveat[0].upper()}{caveat[1:]} (fit.yaml iteration_limit).")
    if dataset_dir is None:
        data.notes.append("No dataset given (--dataset): residuals are shown after "
                          "calibration only, and there is no comparison with truth.")
        return data

    from probcal.dataset import load
    _say(progress, f"loading dataset {dataset_dir}")
    dataset = load(dataset_dir)
    data.dataset_path = Path(dataset_dir)
    _check_dataset(dataset, res, params, methods)
    _say(progress, "recomputing residuals at the nominal model (the solver's starting point)")
    chi2, before, pos = _before(dataset, res, params, fit, methods)
    data.position_errors = pos
    if data.residuals is not None:
        same = (len(before) == len(data.residuals) and all(
            (before[c].astype(str).to_numpy() == data.residuals[c].astype(str).to_numpy()).all()
            for c in ("method", "batch", "kind", "component")))
        if not same:
            raise DatasetError(data.result_path / "residuals.csv",
                               f"its rows do not match the measurements of {dataset_dir}: "
                               f"not the dataset that was calibrated")
        data.residuals = data.residuals.assign(before=before["whitened"].to_numpy(float))
    want = fit.get("chi2_measurements_before") or {}
    off = [m for m in chi2 if m in want and not np.isclose(chi2[m], want[m], rtol=1e-6)]
    if off:
        data.notes.append("The recomputed chi-square before calibration differs from "
                          "fit.yaml's for " + ", ".join(
                              f"{m} ({chi2[m]:.6g} vs {want[m]:.6g})" for m in off)
                          + "; the result may have been made with other data or "
                            "settings than these.")
    if dataset.truth_arm is not None:
        data.truth = _truth(dataset, params, cov, units, res.get("deflection"))
    return data


def _write_atomic(path: Path, payload: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:12]}")
    try:
        tmp.write_bytes(payload)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise DatasetError(path, f"cannot write: {e.strerror or e}") from None


@dataclass
class ReportFiles:
    """What :func:`write_report` wrote."""

    html: Path
    pngs: list            # paths of the PNG files (empty without png_dir)
    figures: list         # figure names, in page order
    data: ReportData


def write_report(result_dir, out, dataset_dir=None, png_dir=None,
                 progress: Progress = None) -> ReportFiles:
    """Write the report page ``out`` (and each figure as ``png_dir/<name>.png``); never
    over a dataset's or result's own files (a DatasetError)."""
    from probcal.dataset import check_output_file
    from probcal.report.figures import draw_all
    from probcal.report.html import render

    check_output_file(out, "the report")

    data = collect(result_dir, dataset_dir, progress=progress)
    figures = draw_all(data, progress=progress)
    out = Path(out)
    _say(progress, f"writing {out}")
    _write_atomic(out, render(data, figures).encode("utf-8"))
    pngs = []
    if png_dir is not None:
        for fig in figures:
            p = Path(png_dir) / f"{fig.name}.png"
            _write_atomic(p, fig.png)
            pngs.append(p)
    return ReportFiles(html=out, pngs=pngs, figures=[f.name for f in figures], data=data)
