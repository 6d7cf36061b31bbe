"""Reading a result folder's files with checks: every file :func:`probcal.results.load_result`
reads is validated here, so a malformed, non-numeric, NaN or inconsistent one is a
one-line :class:`probcal.errors.DatasetError` naming the file (the layout: docs/format.md,
"A calibration result is a folder"). Values stay in the files' units.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from probcal.dataset import Frames, read_csv_checked, read_header, read_yaml
from probcal.errors import DatasetError
from probcal.model.arm import Arm

PARAMETER_COLUMNS = ["name", "nominal", "estimate", "std", "identifiable"]
RESIDUAL_COLUMNS = ["method", "batch", "kind", "measurement", "component", "whitened"]
_FRAME_PARAMETER = re.compile(r"(?:(?:tracker|marker)\..+|ft_sensor)\.(?:x|y|z|roll|pitch|yaw)")
_EMPTY = ("", "nan", "-nan", "+nan")


def check_frames(frames: Frames, parameters: pd.DataFrame, file: Path) -> None:
    """Every tracker, marker and force/torque sensor that parameters.csv estimates."""
    have = {"tracker": frames.trackers, "marker": frames.markers}
    for name in parameters["name"]:
        kind, _, rest = name.partition(".")
        label = rest.rpartition(".")[0]
        if kind in have and label not in have[kind]:
            raise DatasetError(file, f"has no {kind} {label!r}, which parameters.csv "
                                     f"estimates ({name})")
        if kind == "ft_sensor" and frames.ft_sensor is None:
            raise DatasetError(file, f"has no ft_sensor, which parameters.csv estimates "
                                     f"({name})")


# --- CSV files --------------------------------------------------------------------------
def _read_csv(file: Path, index_col=None) -> pd.DataFrame:
    """Every cell as text (stripped); one-line errors for an unreadable, empty, malformed
    file, a header with an empty or repeated name, or a header without data rows."""
    header = read_header(file)
    names = header[1:] if index_col is not None else header
    for i, c in enumerate(names):
        if not c:
            raise DatasetError(file, f"column {i + 1 + (index_col is not None)} of the header "
                                     f"has an empty name")
    dup = sorted({c for c in names if names.count(c) > 1})
    if dup:
        raise DatasetError(file, f"duplicate columns {', '.join(dup)}")
    df = read_csv_checked(file, header=0, names=header, index_col=index_col, dtype=str,
                          keep_default_na=False, encoding="utf-8-sig")
    df = df.apply(lambda s: s.str.strip())
    if index_col is not None:
        df.index = df.index.astype(str).str.strip()
    return df


def _require_columns(df: pd.DataFrame, columns, file: Path) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DatasetError(file, f"missing column{'s' if len(missing) > 1 else ''} "
                                 f"{', '.join(missing)} (it needs {', '.join(columns)})")


def _numbers(text: pd.Series, file: Path, where, what: str, *, empty_ok=False) -> np.ndarray:
    """Floats of a text column; ``where(i)`` names row i. Empty or 'nan' cells are NaN
    where ``empty_ok`` (a bool or a mask), otherwise an error; text and infinity always."""
    v = pd.to_numeric(text, errors="coerce").to_numpy(dtype=float, na_value=np.nan)
    empty = text.str.lower().isin(_EMPTY).to_numpy()
    bad = (np.isnan(v) & ~(empty & empty_ok)) | np.isinf(v)
    if bad.any():
        i = int(np.argmax(bad))
        cell = text.iloc[i]
        if empty[i]:
            kind = "an empty value" if cell == "" else "a NaN value"
        elif np.isinf(v[i]):
            kind = f"an infinite value {cell!r}"
        else:
            kind = f"a non-numeric value {cell!r}"
        raise DatasetError(file, f"{what} has {kind} at {where(i)}")
    return v


def _data_row(i: int) -> str:
    return f"data row {i + 1}"


def read_parameters(file: Path, arm: Arm, extra=()) -> pd.DataFrame:
    """parameters.csv, validated against ``arm`` (its DH parameters) and ``extra`` names
    (deflection.yaml's parameters)."""
    df = _read_csv(file)
    _require_columns(df, PARAMETER_COLUMNS, file)
    names = df["name"]
    empty = (names == "").to_numpy()
    if empty.any():
        raise DatasetError(file, f"column 'name' is empty at {_data_row(int(np.argmax(empty)))}")
    dup = names[names.duplicated()]
    if len(dup):
        raise DatasetError(file, f"parameter {dup.iloc[0]} appears more than once")
    dh = set(arm.param_names) | set(extra)
    unknown = [n for n in names if n not in dh and not _FRAME_PARAMETER.fullmatch(n)]
    if unknown and unknown[0].startswith("deflection."):
        raise DatasetError(file, f"parameter {unknown[0]!r} is a joint deflection, and the "
                                 f"folder's deflection.yaml does not model it")
    if unknown:
        raise DatasetError(file, f"unknown parameter {unknown[0]!r}: neither a DH parameter "
                                 f"of arm.yaml ({arm.name}) nor a frame parameter "
                                 f"(tracker.<name>.x ... yaw, marker.<name>.x ..., "
                                 f"ft_sensor.x ...)")
    lacking = [n for n in [*arm.param_names, *extra] if n not in set(names)]
    if lacking:
        where = "arm.yaml" if all(n in arm.param_names for n in lacking) else \
            "arm.yaml and deflection.yaml"
        raise DatasetError(file, f"has no row for {', '.join(lacking)} of {where}")
    flag = df["identifiable"].str.lower()
    bad = ~flag.isin(("true", "false", "1", "0")).to_numpy()
    if bad.any():
        i = int(np.argmax(bad))
        raise DatasetError(file, f"column 'identifiable' must be True or False, got "
                                 f"{df['identifiable'].iloc[i]!r} at {_data_row(i)}")
    identifiable = flag.isin(("true", "1")).to_numpy()

    def where(i):
        return f"{_data_row(i)} ({names.iloc[i]})"

    out = {"name": names.to_numpy(dtype=object)}
    for c in ("nominal", "estimate"):
        out[c] = _numbers(df[c], file, where, f"column {c!r}")
    std = _numbers(df["std"], file, where, "column 'std'", empty_ok=~identifiable)
    if (std < 0).any():
        i = int(np.argmax(std < 0))
        raise DatasetError(file, f"column 'std' is negative at {where(i)}")
    out["std"], out["identifiable"] = std, identifiable
    table = pd.DataFrame(out)
    table["name"] = table["name"].astype(str)
    for c in df.columns:                    # any further columns, as text
        if c not in table:
            table[c] = df[c].to_numpy()
    return table


def read_covariance(file: Path, parameters: pd.DataFrame, combined=()) -> pd.DataFrame:
    """covariance.csv (``combined`` empty: every identifiable parameter, no other), or
    prediction_covariance.csv (``combined``: fit.yaml's parameters estimated only in
    combination with held ones, which it also holds)."""
    df = _read_csv(file, index_col=0)
    rows, cols = list(df.index), list(df.columns)
    if len(rows) != len(cols):
        raise DatasetError(file, f"not square: {len(rows)} rows for {len(cols)} parameter "
                                 f"columns (the header is an empty cell and the parameter "
                                 f"names, each row a name and its covariances)")
    off = next((k for k, (r, c) in enumerate(zip(rows, cols)) if r != c), None)
    if off is not None:
        raise DatasetError(file, f"row {off + 1} is {rows[off]!r} but column {off + 1} is "
                                 f"{cols[off]!r}: rows and columns must name the same "
                                 f"parameters in the same order")
    estimated = parameters.loc[parameters["identifiable"], "name"].tolist() + \
        [n for n in combined if n in set(parameters["name"])]
    extra = [n for n in rows if n not in set(estimated)]
    if extra:
        raise DatasetError(file, f"names {', '.join(extra[:5])}"
                                 f"{' ...' if len(extra) > 5 else ''}, not an identifiable "
                                 f"parameter of parameters.csv: not this result's covariance")
    lacking = [n for n in estimated if n not in set(rows)]
    if lacking:
        raise DatasetError(file, f"has no row for {', '.join(lacking[:5])}"
                                 f"{' ...' if len(lacking) > 5 else ''}, identifiable in "
                                 f"parameters.csv: not this result's covariance")
    C = np.empty((len(rows), len(cols)))
    for k, c in enumerate(cols):
        C[:, k] = _numbers(df[c], file, lambda i: f"row {rows[i]!r}", f"column {c!r}")
    d = np.diag(C)
    scale = float(np.abs(C).max()) if C.size else 0.0
    if (d < -1e-9 * scale).any():                  # beyond round-off
        i = int(np.argmin(d))
        raise DatasetError(file, f"variance of {rows[i]} (the diagonal) is negative: {d[i]:.6g}")
    asym = np.abs(C - C.T)
    bound = 1e-6 * np.sqrt(np.abs(np.outer(d, d))) + 1e-12 * scale
    if (asym > bound).any():
        i, j = np.unravel_index(int(np.argmax(asym - bound)), C.shape)
        raise DatasetError(file, f"not symmetric: {rows[i]}, {cols[j]} is {C[i, j]:.6g} but "
                                 f"{rows[j]}, {cols[i]} is {C[j, i]:.6g}")
    _check_positive_semidefinite(C, rows, file)
    out = pd.DataFrame(C, index=pd.Index(rows, dtype=str), columns=pd.Index(cols, dtype=str))
    out.index.name = df.index.name or None          # the header's empty first cell
    return out


def _check_positive_semidefinite(C: np.ndarray, names, file) -> None:
    """A covariance has no negative variance in any direction: the correlation matrix's
    smallest eigenvalue may fall below 0 by round-off only (a covariance edited by hand
    or cut to few digits may not)."""
    d = np.sqrt(np.clip(np.diag(C), 0.0, None))
    live = d > 0
    dead = ~live & (np.abs(C).max(axis=1) > 0)
    if dead.any():
        i = int(np.argmax(dead))
        raise DatasetError(file, f"not a covariance: {names[i]} has zero variance but a "
                                 f"non-zero covariance with another parameter")
    if live.sum() < 2:
        return
    R = C[np.ix_(live, live)] / np.outer(d[live], d[live])
    w, V = np.linalg.eigh(0.5 * (R + R.T))
    if w[0] < -1e-6:
        worst = np.asarray(names)[live][np.argsort(-np.abs(V[:, 0]))[:2]]
        raise DatasetError(file, f"not a covariance: it gives a negative variance (the "
                                 f"correlation matrix's smallest eigenvalue is {w[0]:.3g}), "
                                 f"mostly along {' and '.join(worst)}")


def read_residuals(file: Path) -> pd.DataFrame:
    df = _read_csv(file)
    _require_columns(df, RESIDUAL_COLUMNS, file)
    for c in ("method", "batch", "kind"):
        empty = (df[c] == "").to_numpy()
        if empty.any():
            raise DatasetError(file, f"column {c!r} is empty at "
                                     f"{_data_row(int(np.argmax(empty)))}")
    comp = _numbers(df["component"], file, _data_row, "column 'component'")
    bad = (comp < 0) | (comp != np.round(comp))
    if bad.any():
        i = int(np.argmax(bad))
        raise DatasetError(file, f"column 'component' must be a whole number >= 0, got "
                                 f"{df['component'].iloc[i]!r} at {_data_row(i)}")
    out = df.copy()
    out["component"] = comp.astype("int64")
    out["whitened"] = _numbers(df["whitened"], file, _data_row, "column 'whitened'")
    return out


# --- fit.yaml ---------------------------------------------------------------------------
def _fit_number(v, file: Path, where: str, *, minimum=None, integer=False, nan_ok=False,
                positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise DatasetError(file, f"{where} must be a number, got {v!r}")
    f = float(v)
    if np.isnan(f) and nan_ok:
        return f
    if not np.isfinite(f):
        raise DatasetError(file, f"{where} must be a finite number, got {v!r}")
    if integer and not f.is_integer():
        raise DatasetError(file, f"{where} must be a whole number, got {v!r}")
    if minimum is not None and f < minimum:
        raise DatasetError(file, f"{where} must be >= {minimum:g}, got {v!r}")
    if positive and f <= 0:
        raise DatasetError(file, f"{where} must be positive, got {v!r}")
    return f


# key -> options of _fit_number (None: absent or null is fine)
_FIT_NUMBERS = {
    "chi2": dict(minimum=0), "dof": dict(integer=True, minimum=0),
    "iterations": dict(integer=True, minimum=0),
    "robust_k": dict(positive=True), "joint_sigma": dict(positive=True),
    "reweight_rounds": dict(integer=True, minimum=0),
}
# key -> options for each value of a {method or name: number} mapping
_FIT_MAPS = {
    "chi2_measurements_before": dict(minimum=0), "chi2_measurements_after": dict(minimum=0),
    "chi2_measurements_before_scaled": dict(minimum=0),
    "rows_per_method": dict(integer=True, minimum=0), "dof_per_method": dict(integer=True),
    "redundancy_per_method": dict(),
    "position_rms_before": dict(minimum=0), "position_rms_after": dict(minimum=0),
    "noise_scale": dict(positive=True), "seconds": dict(nan_ok=True),
    "joint_noise": dict(minimum=0),
}


def read_fit(file: Path) -> dict:
    """fit.yaml: a mapping whose values that probcal computes with are checked (the keys of
    docs/format.md; others are kept as they are)."""
    fit = read_yaml(file)
    if not isinstance(fit, dict):
        raise DatasetError(file, f"must be a mapping (chi2, dof, p_value, ...), not a "
                                 f"{_yaml_kind(fit)}")
    for key, opts in _FIT_NUMBERS.items():
        if fit.get(key) is not None:
            _fit_number(fit[key], file, key, **opts)
    if fit.get("p_value") is not None:
        p = _fit_number(fit["p_value"], file, "p_value", nan_ok=True)
        if not np.isnan(p) and not 0.0 <= p <= 1.0:
            raise DatasetError(file, f"p_value must be between 0 and 1, got {fit['p_value']!r}")
    for key, opts in _FIT_MAPS.items():
        m = fit.get(key)
        if m is None:
            continue
        if not isinstance(m, dict):
            raise DatasetError(file, f"{key} must be a mapping of name -> number, not a "
                                     f"{_yaml_kind(m)}")
        for name, v in m.items():
            _fit_number(v, file, f"{key}.{name}", **opts)
    for key in ("methods", "combined"):
        v = fit.get(key)
        if v is not None and not (isinstance(v, list) and all(isinstance(s, str) and s
                                                               for s in v)):
            raise DatasetError(file, f"{key} must be a list of names, got {v!r}")
    for key in ("held", "prior_dominated", "predictive_variance"):
        if fit.get(key) is not None and not isinstance(fit[key], dict):
            raise DatasetError(file, f"{key} must be a mapping, not a {_yaml_kind(fit[key])}")
    if fit.get("robust") is not None and not isinstance(fit["robust"], str):
        raise DatasetError(file, f"robust must be a kernel name, got {fit['robust']!r}")
    pv = fit.get("predictive_variance") or {}
    if pv.get("factor") is not None:
        _fit_number(pv["factor"], file, "predictive_variance.factor", positive=True)
    _number_list(pv.get("within_1_2_3_sigma"), file, "predictive_variance.within_1_2_3_sigma")
    sv = fit.get("singular_values")
    _number_list(sv.get("values") if isinstance(sv, dict) else sv, file, "singular_values")
    return fit


def _number_list(v, file: Path, where: str) -> None:
    """None, or a list of numbers >= 0."""
    if v is None:
        return
    if not isinstance(v, list):
        raise DatasetError(file, f"{where} must be a list of numbers, got a {_yaml_kind(v)}")
    for k, x in enumerate(v):
        _fit_number(x, file, f"{where}[{k}]", minimum=0)


def _yaml_kind(v) -> str:
    if isinstance(v, list):
        return "list"
    if isinstance(v, dict):
        return "mapping"
    return f"{type(v).__name__} ({v!r})" if not isinstance(v, str) else f"string ({v!r})"
