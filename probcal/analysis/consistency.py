"""Is the reported uncertainty right? Scoring calibrations against a known truth.

One calibration of a synthetic dataset (SI throughout, m and rad):

- the error of each identifiable DH parameter, ``e_i = estimate_i - true_i`` (angles
  wrapped to (-pi, pi]); "identifiable" is the ``identifiable`` column of the result's
  parameters table, so held parameters (and those that absorb a held one, which carry no
  standard deviation) are left out;
- the NEES (normalized estimation error squared) ``e^T C^-1 e``, where ``C`` is the
  result's covariance restricted to those parameters (their marginal block). For a
  consistent estimator (unbiased, covariance right) the NEES is chi-square distributed
  with ``dof = len(e)`` degrees of freedom, and the sum over independent trials is
  chi-square with the summed dof;
- per parameter, whether ``|e_i| <= k std_i`` for k = 1, 2 (a consistent Gaussian
  estimator covers 68.3 % and 95.4 %).

Over many trials (one Monte Carlo row each, the layout of ``probcal batch`` summaries):
:func:`consistency_table` per method set, :func:`parameter_coverage` per parameter.
The rows these take are mappings or a DataFrame with the columns named below; a row's
per-parameter columns are ``err.<name>`` and ``std.<name>`` (SI).
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import pandas as pd
from scipy.special import chdtr, chdtri

from probcal.model.arm import Arm

#: probability that a Gaussian error lies within k standard deviations
SIGMA_PROBABILITY = {k: float(chdtr(1, k * k)) for k in (1, 2)}

_TRUE = {"true", "1", "yes"}


def _identifiable(column: pd.Series) -> np.ndarray:
    if column.dtype == bool:
        return column.to_numpy()
    return column.astype(str).str.strip().str.lower().isin(_TRUE).to_numpy()


def wrap_angle(x):
    """Angles wrapped to (-pi, pi]."""
    return -((-np.asarray(x, dtype=float) + np.pi) % (2 * np.pi) - np.pi)


def dh_errors(parameters: pd.DataFrame, covariance: pd.DataFrame | None,
              truth_arm: Arm) -> pd.DataFrame:
    """Errors of the identifiable DH parameters of one result, SI.

    ``parameters``: name, estimate, identifiable (a Result's table, SI); rows that are
    not parameters of ``truth_arm`` (frames) are ignored. ``covariance``: square,
    indexed by name, SI; a parameter missing from it is left out (without a covariance
    the ``std`` column of ``parameters`` is used). Returns name, kind (length|angle),
    truth, estimate, error (estimate - truth, angles wrapped), std (sqrt of the
    covariance diagonal), in ``truth_arm``'s parameter order.
    """
    return _errors(parameters, covariance, truth_arm)[0]


def _errors(parameters, covariance, truth_arm):
    """dh_errors' table and the covariance block of its parameters (or None)."""
    if not {"name", "estimate", "identifiable"} <= set(parameters.columns):
        raise ValueError("parameters need the columns name, estimate, identifiable")
    names = parameters["name"].astype(str).to_numpy()
    ident = _identifiable(parameters["identifiable"])
    row = {}
    for i in np.flatnonzero(ident):
        row.setdefault(names[i], i)
    cov_pos = ({str(n): k for k, n in enumerate(covariance.index)}
               if covariance is not None else None)
    idx = [i for i, n in enumerate(truth_arm.param_names)
           if n in row and (cov_pos is None or n in cov_pos)]
    idx = np.array(idx, dtype=int)
    sel = [truth_arm.param_names[i] for i in idx]
    kinds = np.array(truth_arm.param_kinds, dtype=object)[idx].astype(str)
    truth = truth_arm.params[idx]
    rows = np.array([row[n] for n in sel], dtype=int)
    est = parameters["estimate"].to_numpy(dtype=float)[rows]
    err = est - truth
    ang = kinds == "angle"
    err[ang] = wrap_angle(err[ang])
    C = None
    if cov_pos is not None:
        pos = np.array([cov_pos[n] for n in sel], dtype=int)
        C = covariance.to_numpy(dtype=float)[np.ix_(pos, pos)]
        std = np.sqrt(np.clip(np.diag(C), 0.0, None))
    elif "std" in parameters.columns:
        std = parameters["std"].to_numpy(dtype=float)[rows]
    else:
        std = np.full(len(sel), np.nan)
    table = pd.DataFrame({"name": sel, "kind": kinds, "truth": truth, "estimate": est,
                          "error": err, "std": std})
    return table, C


def _nees(err: pd.DataFrame, C) -> tuple[float, int]:
    if len(err) == 0:
        return float("nan"), 0
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        raise ValueError("the covariance of the identifiable DH parameters is not "
                         "positive definite") from None
    z = np.linalg.solve(L, err["error"].to_numpy())
    return float(z @ z), len(err)


def nees(result_parameters: pd.DataFrame, result_covariance: pd.DataFrame,
         truth_arm: Arm) -> tuple[float, int]:
    """``(e^T C^-1 e, dof)`` over the identifiable DH parameters (SI; see module doc).

    ``(nan, 0)`` when no DH parameter is identifiable. Raises ValueError when that
    block of the covariance is not positive definite.
    """
    return _nees(*_errors(result_parameters, result_covariance, truth_arm))


def nees_interval(total_dof_list: Sequence[int] | int, level: float = 0.99) -> tuple[float, float]:
    """Two-sided ``level`` interval of the SUMMED NEES of independent trials.

    ``total_dof_list``: each trial's dof (or their sum). The sum of the NEES is
    chi-square with ``D = sum(dof)`` degrees of freedom under consistency; divide the
    bounds by ``D`` for an interval of the mean NEES per dof.
    """
    D = int(np.sum(total_dof_list))
    if D <= 0:
        return float("nan"), float("nan")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    a = (1.0 - level) / 2.0
    return float(chdtri(D, 1.0 - a)), float(chdtri(D, a))


def sigma_coverage(errors, stds, k: float = 1.0) -> np.ndarray:
    """Boolean array: ``|error| <= k std`` elementwise (False where std is NaN)."""
    e = np.abs(np.asarray(errors, dtype=float))
    s = np.asarray(stds, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.isfinite(s) & (e <= k * s)


def comparable_truth(dataset, deflection=None) -> Arm | None:
    """The dataset's truth arm in the parametrization of an estimate with the joint
    ``deflection`` (probcal.model.deflection): the estimate's joint offsets are relative
    to its reference (the fitted poses' mean deflection), the truth's to none, so the
    truth's offsets are moved to the estimate's reference. ``truth_arm`` itself without
    a deflection on either side."""
    truth, td = dataset.truth_arm, getattr(dataset, "truth_deflection", None)
    if truth is None or td is None or deflection is None:
        return truth
    from probcal.model.deflection import arm_in_reference
    return arm_in_reference(truth, td, deflection)


def trial_scores(result_parameters: pd.DataFrame, result_covariance: pd.DataFrame,
                 truth_arm: Arm, estimated_arm: Arm | None = None) -> dict:
    """One trial's scores (a flat dict, the summary-row layout):

    nees, nees_dof, within_1sigma, within_2sigma (counts of identifiable DH parameters),
    psi_l (mm), psi_a (deg) (RMS errors, :mod:`probcal.analysis.metrics`, over the
    identifiable parameters; needs ``estimated_arm``), and ``err.<name>`` /
    ``std.<name>`` (SI) of every DH parameter of ``truth_arm`` (NaN when not identifiable).
    """
    err, C = _errors(result_parameters, result_covariance, truth_arm)
    value, dof = _nees(err, C)
    out = {"nees": value, "nees_dof": dof,
           "within_1sigma": int(sigma_coverage(err["error"], err["std"], 1).sum()),
           "within_2sigma": int(sigma_coverage(err["error"], err["std"], 2).sum())}
    if estimated_arm is not None:
        from probcal.analysis.metrics import psi_a, psi_l
        determined = err["name"].tolist()        # the identifiable DH parameters
        out["psi_l"] = psi_l(truth_arm, estimated_arm, determined)
        out["psi_a"] = psi_a(truth_arm, estimated_arm, determined)
    found = {n: k for k, n in enumerate(err["name"])}
    e, s = err["error"].to_numpy(), err["std"].to_numpy()
    for n in truth_arm.param_names:
        k = found.get(n)
        out[f"err.{n}"] = float(e[k]) if k is not None else float("nan")
    for n in truth_arm.param_names:
        k = found.get(n)
        out[f"std.{n}"] = float(s[k]) if k is not None else float("nan")
    return out


def _frame(rows) -> pd.DataFrame:
    df = rows.copy() if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))
    if "status" in df.columns:
        df = df[df["status"].astype(str) == "ok"]
    return df


def consistency_table(rows: Iterable[dict] | pd.DataFrame, level: float = 0.99) -> pd.DataFrame:
    """Consistency per method set over Monte Carlo rows (status ``ok`` rows only).

    Needs columns methods, nees, nees_dof; uses within_1sigma, within_2sigma, chi2,
    dof when present. One row per ``methods`` value:

    - trials: rows with a finite NEES; dof: their summed ``nees_dof``;
    - nees_per_dof: sum NEES / dof (1 when consistent); nees_lo, nees_hi: the ``level``
      chi-square interval of that mean under consistency (:func:`nees_interval` / dof);
      consistent: nees_per_dof within it;
    - coverage_1sigma, coverage_2sigma: fraction of parameter-trials with
      ``|error| <= k std`` (expected :data:`SIGMA_PROBABILITY`; parameters of one trial
      are correlated, so no binomial interval is given);
    - chi2_per_dof: the fits' summed chi-square over their summed dof (the
      measurement-noise check, 1 when sensors.yaml is right).
    """
    df = _frame(rows)
    columns = ["methods", "trials", "dof", "nees_per_dof", "nees_lo", "nees_hi", "consistent",
               "coverage_1sigma", "coverage_2sigma", "chi2_per_dof"]
    if df.empty:
        return pd.DataFrame(columns=columns)
    for c in ("methods", "nees", "nees_dof"):
        if c not in df.columns:
            raise ValueError(f"rows need a {c!r} column")
    out = []
    for methods, g in df.groupby(df["methods"].astype(str), sort=True):
        v = pd.to_numeric(g["nees"], errors="coerce").to_numpy(dtype=float)
        d = pd.to_numeric(g["nees_dof"], errors="coerce").to_numpy(dtype=float)
        ok = np.isfinite(v) & np.isfinite(d) & (d > 0)
        D = float(d[ok].sum())
        row = {"methods": methods, "trials": int(ok.sum()), "dof": int(D)}
        if D > 0:
            lo, hi = nees_interval(d[ok].astype(int), level)
            mean = float(v[ok].sum() / D)
            row.update(nees_per_dof=mean, nees_lo=lo / D, nees_hi=hi / D,
                       consistent=bool(lo / D <= mean <= hi / D))
            for k in (1, 2):
                c = f"within_{k}sigma"
                row[f"coverage_{k}sigma"] = (float(pd.to_numeric(g[c], errors="coerce")
                                                   .to_numpy(dtype=float)[ok].sum() / D)
                                             if c in g.columns else float("nan"))
        else:
            row.update(nees_per_dof=float("nan"), nees_lo=float("nan"), nees_hi=float("nan"),
                       consistent=False, coverage_1sigma=float("nan"),
                       coverage_2sigma=float("nan"))
        if {"chi2", "dof"} <= set(g.columns):
            c2 = pd.to_numeric(g["chi2"], errors="coerce").to_numpy(dtype=float)
            fd = pd.to_numeric(g["dof"], errors="coerce").to_numpy(dtype=float)
            m = np.isfinite(c2) & np.isfinite(fd) & (fd > 0)
            row["chi2_per_dof"] = float(c2[m].sum() / fd[m].sum()) if m.any() else float("nan")
        else:
            row["chi2_per_dof"] = float("nan")
        out.append(row)
    return pd.DataFrame(out, columns=columns)


def _error_columns(df: pd.DataFrame) -> list[str]:
    """Parameter names with both ``err.<name>`` and ``std.<name>`` columns."""
    return [c[len("err."):] for c in df.columns
            if c.startswith("err.") and f"std.{c[len('err.'):]}" in df.columns]


def _error_and_std(df: pd.DataFrame, name: str):
    """(error, std, scored) arrays of one parameter over the rows; scored where both are
    finite and the std positive (not identifiable in that trial otherwise)."""
    e = pd.to_numeric(df[f"err.{name}"], errors="coerce").to_numpy(dtype=float)
    s = pd.to_numeric(df[f"std.{name}"], errors="coerce").to_numpy(dtype=float)
    return e, s, np.isfinite(e) & np.isfinite(s) & (s > 0)


def normalized_errors(rows: Iterable[dict] | pd.DataFrame) -> pd.DataFrame:
    """``z = err.p / std.p`` (trials x parameters) of the ``ok`` rows; NaN where a
    parameter was not identifiable in a trial. Parameters never scored are left out."""
    df = _frame(rows)
    z = {}
    for n in _error_columns(df):
        e, s, ok = _error_and_std(df, n)
        if ok.any():
            z[n] = np.where(ok, e / np.where(ok, s, 1.0), np.nan)
    return pd.DataFrame(z, index=df.index)


def parameter_coverage(rows: Iterable[dict] | pd.DataFrame) -> pd.DataFrame:
    """Per DH parameter over Monte Carlo rows with ``err.<name>``, ``std.<name>`` columns
    (status ``ok`` rows; trials where the parameter is not identifiable are skipped).

    Columns: name, trials, rms_error, mean_std (SI), mean_z2 (mean of (error/std)^2, 1
    when consistent), coverage_1sigma, coverage_2sigma.
    """
    df = _frame(rows)
    out = []
    for n in _error_columns(df):
        e, s, ok = _error_and_std(df, n)
        if not ok.any():
            out.append({"name": n, "trials": 0})
            continue
        e, s = e[ok], s[ok]
        out.append({"name": n, "trials": int(ok.sum()),
                    "rms_error": float(np.sqrt(np.mean(e ** 2))), "mean_std": float(s.mean()),
                    "mean_z2": float(np.mean((e / s) ** 2)),
                    "coverage_1sigma": float(sigma_coverage(e, s, 1).mean()),
                    "coverage_2sigma": float(sigma_coverage(e, s, 2).mean())})
    return pd.DataFrame(out, columns=["name", "trials", "rms_error", "mean_std", "mean_z2",
                                      "coverage_1sigma", "coverage_2sigma"])
