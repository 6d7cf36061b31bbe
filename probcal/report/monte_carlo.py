"""The Monte Carlo figure of a ``batch simulate`` summary: is the reported uncertainty right?

Three panels over the trials with status ``ok`` (columns of :mod:`probcal.batch`):

1. the normalized errors ``z = err.p / std.p`` of every identifiable DH parameter of every
   trial, as a histogram against the standard normal density (consistent: they match);
2. per parameter, the standard deviation of its ``z`` over the trials, with its 95 %
   interval under consistency: the ratio of the empirical to the reported standard
   deviation (1 when the covariance is right; above 1 it is optimistic);
3. each trial's NEES over its dof, against the chi-square density of the most common dof.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from probcal.analysis.consistency import normalized_errors, parameter_coverage
from probcal.errors import ProbcalError

__all__ = ["monte_carlo_figure", "normalized_errors"]


def monte_carlo_figure(summary: pd.DataFrame, title: str = ""):
    """The figure of the module docstring (a matplotlib Figure); a ProbcalError when the
    summary has fewer than 2 scored trials."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    z = normalized_errors(summary)
    counts = z.notna().sum()
    z = z.loc[:, counts >= 2]
    if z.empty:
        raise ProbcalError(None, "the Monte Carlo figure needs at least 2 trials with "
                                 "status ok and identifiable parameters")
    fig = Figure(figsize=(11.0, 3.6), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.6, 1.0]})

    values = z.to_numpy(float).ravel()
    values = values[np.isfinite(values)]
    lim = max(4.0, float(np.ceil(np.percentile(np.abs(values), 99.5))))
    ax1.hist(np.clip(values, -lim, lim), bins=np.linspace(-lim, lim, 41), density=True,
             color="tab:blue", alpha=0.6, label=f"{len(values)} parameter-trials")
    x = np.linspace(-lim, lim, 200)
    ax1.plot(x, stats.norm.pdf(x), color="black", lw=1.2, label="N(0, 1)")
    ax1.set_xlabel("error / reported std", fontsize=8)
    ax1.set_ylabel("density", fontsize=8)
    ax1.set_title("normalized errors", fontsize=9)
    ax1.legend(fontsize=7, loc="upper left", frameon=False)

    per = parameter_coverage(summary).set_index("name").loc[list(z.columns)]
    n = per["trials"].to_numpy(float)
    ratio = np.sqrt(per["mean_z2"].to_numpy(float))                 # RMS z: bias counts
    lo = np.sqrt(stats.chi2.ppf(0.025, n) / n)
    hi = np.sqrt(stats.chi2.ppf(0.975, n) / n)
    pos = np.arange(len(z.columns))
    ax2.fill_between(pos, lo, hi, step="mid", color="0.85", label="95 % if consistent")
    out = (ratio < lo) | (ratio > hi)
    ax2.scatter(pos[~out], ratio[~out], color="tab:blue", s=14, zorder=3, label="inside")
    ax2.scatter(pos[out], ratio[out], color="tab:red", s=14, zorder=3, label="outside")
    ax2.axhline(1.0, color="black", lw=0.8)
    ax2.set_xticks(pos)
    ax2.set_xticklabels(z.columns, rotation=90, fontsize=6)
    ax2.set_ylabel("RMS of error / std", fontsize=8)
    ax2.set_title("RMS of error / reported std, per parameter (1 if the std is right)",
                  fontsize=9)
    top = float(np.nanmax(np.r_[hi, ratio, 1.0]))
    ax2.set_ylim(0.0, 1.3 * top)                      # room above the points for the legend
    ax2.legend(fontsize=7, loc="upper center", ncol=3, frameon=False)

    ok = summary[summary["status"].astype(str) == "ok"]
    nees = pd.to_numeric(ok.get("nees"), errors="coerce").to_numpy(float)
    dof = pd.to_numeric(ok.get("nees_dof"), errors="coerce").to_numpy(float)
    good = np.isfinite(nees) & np.isfinite(dof) & (dof > 0)
    if good.any():
        d = int(pd.Series(dof[good]).mode().iloc[0])
        same = good & (dof == d)
        bins = int(np.clip(np.sqrt(same.sum()), 5, 40))     # ~sqrt(n): 16 trials, 5 bins
        ax3.hist(nees[same], bins=bins, density=True, color="tab:blue", alpha=0.6,
                 label=f"{int(same.sum())} trials with {d} dof")
        xs = np.linspace(0, max(float(nees[same].max()), stats.chi2.ppf(0.999, d)), 200)
        ax3.plot(xs, stats.chi2.pdf(xs, d), color="black", lw=1.2, label=f"χ²({d})")
        ax3.legend(fontsize=7)
    ax3.set_xlabel("NEES of the identifiable DH parameters", fontsize=8)
    ax3.set_ylabel("density", fontsize=8)
    ax3.set_title("NEES per trial", fontsize=9)
    for ax in (ax1, ax2, ax3):
        ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
