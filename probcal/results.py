"""Write and read a calibration result folder (docs/format.md), in the dataset's units.

| file              | contents |
|-------------------|----------|
| arm.yaml          | calibrated model (same schema and units as the input; usable as a nominal) |
| frames.yaml       | estimated trackers, markers and ft_sensor |
| parameters.csv    | name, nominal, estimate, std, identifiable (std empty when not identifiable) |
| covariance.csv    | covariance of the estimated parameters (header: empty cell, then names) |
| prediction_covariance.csv | probcal extension, only when fit.yaml ``combined`` is not empty:
|                   | covariance.csv's layout over those parameters too (estimated only in
|                   | combination with held ones), for propagating to predictions |
| residuals.csv     | probcal extension: whitened residual of every measurement component |
| deflection.yaml   | probcal extension, only with ``calibrate --deflection``: the joint
|                   | deflection model and its estimates (probcal.model.deflection), which
|                   | arm.yaml cannot hold; its parameters are rows of parameters.csv too |
| fit.yaml          | probcal extension: chi-square test, per-method chi-square, held parameters
|                   | and why, iterations, timings, methods, robust kernel; model selection and
|                   | predictive_variance when asked for (docs/format.md) |

The folder is written atomically: a failing run leaves an earlier result untouched.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from probcal import result_files as rf
from probcal.analysis.ranges import ranges_in_units
from probcal.dataset import (NOT_A_RESULT, RESULT_OWN, Frames, atomic_folder, load_arm,
                             present, read_yaml, write_csv_atomic, write_yaml_atomic)
from probcal.errors import DatasetError
from probcal.model.deflection import from_dict as deflection_from_dict
from probcal.model.deflection import to_dict as deflection_dict
from probcal.solve import Result
from probcal.units import Units


PREDICTION_COVARIANCE = "prediction_covariance.csv"
DEFLECTION = "deflection.yaml"


def _unit_scale(kinds, units: Units) -> np.ndarray:
    return np.array([units.scale(k) for k in kinds])


def parameters_in_units(result: Result, units: Units) -> pd.DataFrame:
    """parameters.csv's table (name, nominal, estimate, std, identifiable) in ``units``."""
    p = result.parameters
    s = _unit_scale(p["kind"], units)
    return pd.DataFrame({"name": p["name"], "nominal": p["nominal"] / s,
                         "estimate": p["estimate"] / s, "std": p["std"] / s,
                         "identifiable": p["identifiable"].astype(bool)})


def covariance_in_units(result: Result, units: Units, covariance=None) -> pd.DataFrame:
    """``covariance`` (default: the result's, identifiable parameters) in ``units``."""
    cov = result.covariance if covariance is None else covariance
    kinds = result.parameters.set_index("name").loc[cov.index, "kind"]
    s = _unit_scale(kinds, units)
    return cov / np.outer(s, s)


def result_frames(result: Result) -> Frames:
    point = {name for name, is_pose in result.marker_is_pose.items() if not is_pose}
    return Frames(trackers=dict(result.trackers), markers=dict(result.markers),
                  ft_sensor=result.sensor2base, point_markers=point)


def fit_summary(result: Result, units: Units) -> dict:
    fit = dict(result.fit)
    for key in ("position_rms_before", "position_rms_after"):
        fit[key] = {m: v / units.length_scale for m, v in fit.get(key, {}).items()}
    if fit.get("joint_ranges"):
        fit["joint_ranges"] = ranges_in_units(fit["joint_ranges"], result.arm, units)
    if fit.get("joint_noise"):
        noise = fit["joint_noise"]
        fit["joint_noise"] = {"revolute": noise["revolute"] / units.angle_scale,
                              "prismatic": noise["prismatic"] / units.length_scale}
    fit["methods"] = list(result.methods)
    fit["units"] = units.to_dict()
    if result.torque_offset is not None:
        fit["torque_offset"] = {n: float(v) for n, v in
                                zip(result.arm.joint_names, result.torque_offset)}
    if result.prior_dominated:
        fit["prior_dominated"] = dict(result.prior_dominated)
    return fit


def write_result(result: Result, path: str | Path, units: Units | None = None) -> Path:
    """Write the result folder atomically in ``units`` (default: the nominal arm's)."""
    if not isinstance(result, Result):
        raise DatasetError(path, f"write_result needs a probcal.solve.Result, got "
                                 f"{type(result).__name__}")
    if units is not None and not isinstance(units, Units):
        raise DatasetError(path, f"units must be a probcal.units.Units (e.g. Units('mm', "
                                 f"'deg')), got {units!r}")
    units = units or result.nominal_arm.units
    path = Path(path)
    with atomic_folder(path, foreign=NOT_A_RESULT, own=RESULT_OWN) as tmp:
        write_yaml_atomic(tmp / "arm.yaml", result.arm.with_units(units).to_dict(units))
        write_yaml_atomic(tmp / "frames.yaml", result_frames(result).to_dict(units))
        write_csv_atomic(tmp / "parameters.csv", parameters_in_units(result, units))
        cov = covariance_in_units(result, units)
        cov.index.name = ""
        write_csv_atomic(tmp / "covariance.csv", cov, index=True)
        full = result.covariance_all
        if full is not None and len(full.index) > len(cov.index):
            # the parameters estimated only in combination with held ones are left out of
            # covariance.csv (no std of their own) but move predictions: keep them apart
            full = covariance_in_units(result, units, full)
            full.index.name = ""
            write_csv_atomic(tmp / PREDICTION_COVARIANCE, full, index=True)
        write_csv_atomic(tmp / "residuals.csv", result.residuals)
        if result.deflection is not None:
            write_yaml_atomic(tmp / DEFLECTION, deflection_dict(result.deflection,
                                                                result.arm, units))
        write_yaml_atomic(tmp / "fit.yaml", fit_summary(result, units))
    return path


def checked_joint_ranges(ranges, arm, file) -> dict:
    """fit.yaml's ``joint_ranges``, or a one-line error naming what is wrong."""
    if not isinstance(ranges, dict):
        raise DatasetError(file, "joint_ranges must map each joint to [min, max]")
    out = {}
    for name, pair in ranges.items():
        if name not in arm.joint_names:
            raise DatasetError(file, f"joint_ranges names {name!r}, not a joint of the "
                                         f"result's arm ({', '.join(arm.joint_names)})")
        try:
            lo, hi = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise DatasetError(file, f"joint_ranges.{name} must be [min, max], got "
                                         f"{pair!r}") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise DatasetError(file, f"joint_ranges.{name} must be two finite numbers "
                                         f"with min <= max, got {pair!r}")
        out[name] = (lo, hi)
    return out


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-9 * max(abs(a), abs(b)) + 1e-300


def _check_agreement(out: dict, path: Path) -> None:
    """The files of one result agree (a DatasetError naming the file otherwise): fit.yaml's
    units are arm.yaml's; arm.yaml's DH values and deflection.yaml's terms are
    parameters.csv's estimates; a deflection term's nominal is 0; parameters.csv's std is
    the root of covariance.csv's diagonal. (Files of two results mixed, or one edited.)"""
    arm, u = out["arm"], out["arm"].units
    p = out["parameters"].set_index("name")
    units = (out.get("fit") or {}).get("units")
    if units and (units.get("length"), units.get("angle")) != (u.length, u.angle):
        raise DatasetError(path / "fit.yaml", f"units {units.get('length')}/"
                                              f"{units.get('angle')} differ from arm.yaml's "
                                              f"{u.length}/{u.angle}: not the same result")
    written = dict(zip(arm.param_names, zip(arm.params, arm.param_kinds)))
    deflection = out.get("deflection")
    if deflection is not None:
        names = deflection.names(arm)
        written.update(zip(names, zip(deflection.values, deflection.kinds() * len(
            deflection.joints))))
        nonzero = [n for n in names if n in p.index and p.at[n, "nominal"] != 0]
        if nonzero:
            raise DatasetError(path / "parameters.csv", f"{nonzero[0]} has nominal "
                                                        f"{p.at[nonzero[0], 'nominal']:.6g}; "
                                                        f"a deflection term's nominal is 0")
    for name, (value, kind) in written.items():
        if name not in p.index:
            continue
        est = float(p.at[name, "estimate"])
        if not _close(est * u.scale(kind), value):
            where = "deflection.yaml" if name.startswith("deflection.") else "arm.yaml"
            raise DatasetError(path / "parameters.csv",
                               f"{name}: estimate {est:.10g} {u.name(kind)} but {where} "
                               f"holds {value / u.scale(kind):.10g} {u.name(kind)}: the files "
                               f"are not of one result")
    cov = out.get("covariance")
    if cov is not None:
        std = p.loc[cov.index, "std"].to_numpy(float)
        root = np.sqrt(np.clip(np.diag(cov.to_numpy(float)), 0, None))
        bad = ~np.isclose(std, root, rtol=1e-6, atol=0)
        if bad.any():
            k = int(np.argmax(bad))
            raise DatasetError(path / "parameters.csv",
                               f"{cov.index[k]}: std {std[k]:.6g} but covariance.csv's "
                               f"variance gives {root[k]:.6g}: the files are not of one "
                               f"result")


def load_result(path: str | Path, *, frames_required: bool = True,
                without_deflection: bool = False) -> dict:
    """Read a result folder: arm (Arm, SI), frames (Frames, SI), parameters and covariance
    (DataFrames in the files' units), residuals and fit when present.

    arm.yaml, parameters.csv and (unless ``frames_required`` is false: then no frames)
    frames.yaml must be there; covariance.csv, residuals.csv and fit.yaml may be left
    out, but a file that is there is validated: anything malformed, non-numeric, NaN or
    inconsistent is a :class:`DatasetError` naming the file and what is wrong.
    ``without_deflection``: the rigid part alone, as a reader of docs/format.md's files only
    sees it: deflection.yaml is validated, then left out, and its parameters' rows with it
    (the covariance of the others is their marginal one).
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(path, "result folder does not exist")
    for f in ("arm.yaml", "parameters.csv"):
        if not (path / f).is_file():
            raise DatasetError(path / f, "missing: not a probcal result folder")
    arm = load_arm(path / "arm.yaml")
    out = {"arm": arm, "path": path}
    deflection = None
    if present(path / DEFLECTION):
        deflection = deflection_from_dict(read_yaml(path / DEFLECTION), arm, path / DEFLECTION)
        out["deflection"] = deflection
    out["parameters"] = rf.read_parameters(path / "parameters.csv", arm,
                                           extra=() if deflection is None
                                           else deflection.names(arm))
    if present(path / "covariance.csv"):
        out["covariance"] = rf.read_covariance(path / "covariance.csv", out["parameters"])
    if present(path / "residuals.csv"):
        out["residuals"] = rf.read_residuals(path / "residuals.csv")
    if present(path / "fit.yaml"):
        out["fit"] = rf.read_fit(path / "fit.yaml")
    if present(path / PREDICTION_COVARIANCE):
        if "fit" not in out:
            raise DatasetError(path / "fit.yaml", f"missing, though {PREDICTION_COVARIANCE} "
                                                  f"is there (its 'combined' list names the "
                                                  f"parameters that file adds)")
        combined = out["fit"].get("combined") or []
        out["prediction_covariance"] = rf.read_covariance(
            path / PREDICTION_COVARIANCE, out["parameters"], combined=combined)
    _check_agreement(out, path)
    ranges = (out.get("fit") or {}).get("joint_ranges")
    if ranges is not None:
        checked_joint_ranges(ranges, arm, path / "fit.yaml")
    if without_deflection and deflection is not None:
        drop = deflection.names(arm)
        del out["deflection"]
        out["parameters"] = out["parameters"][~out["parameters"]["name"].isin(drop)] \
            .reset_index(drop=True)
        for key in ("covariance", "prediction_covariance"):
            if key in out:
                keep = [n for n in out[key].index if n not in drop]
                out[key] = out[key].loc[keep, keep]
        if out.get("fit", {}).get("combined"):          # a term estimated in combination
            out["fit"] = {**out["fit"], "combined": [n for n in out["fit"]["combined"]
                                                     if n not in drop]}
    frames_file = path / "frames.yaml"
    if frames_file.is_file():
        out["frames"] = Frames.from_dict(read_yaml(frames_file), arm.units, frames_file)
        rf.check_frames(out["frames"], out["parameters"], frames_file)
    elif frames_required:
        raise DatasetError(frames_file, "missing from the result folder: it holds the "
                                        "estimated trackers and markers")
    else:
        out["frames"] = Frames()
    return out


