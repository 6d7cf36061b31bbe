"""The report's figures, drawn with matplotlib's object API on an Agg canvas.

No pyplot: nothing here changes matplotlib's global state (backend, rcParams), and
matplotlib is imported only when a figure is drawn. Each ``fig_*`` takes a
:class:`probcal.report.ReportData` and returns a ``matplotlib.figure.Figure`` or None
when the data for it are absent. Lengths are shown in mm, angles in degrees.
"""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

BEFORE = "#9a9a9a"
AFTER = "#1f6fb4"
BAD = "#c0392b"
DPI = 100
TIE_KINDS = ("axis",)    # near-constraints (a CPA circle's axis on the model's joint axis)


@dataclass
class FigureImage:
    name: str          # file stem: <name>.png
    title: str
    caption: str
    png: bytes
    width: int         # pixels
    height: int


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> tuple[bytes, int, int]:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    w, h = fig.canvas.get_width_height()
    return buf.getvalue(), int(w), int(h)


def _display_scale(data, kind: str) -> tuple[float, str]:
    """Factor from the file unit of ``kind`` to the display unit (mm or deg), and its name."""
    if kind == "length":
        return data.units.length_scale * 1e3, "mm"
    if kind == "compliance":                     # a deflection's angle per metre of moment
        return data.units.angle_scale / data.units.length_scale * 180.0 / np.pi, "deg/m"
    return data.units.angle_scale * 180.0 / np.pi, "deg"


def _groups(res: pd.DataFrame):
    """(method, kind) groups in order of appearance, ties left out."""
    return [g for g in dict.fromkeys(zip(res["method"], res["kind"])) if g[1] not in TIE_KINDS]


def _legend_above(fig, ax) -> None:
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncol=len(labels), fontsize=8,
               frameon=False)


def _per_measurement(res: pd.DataFrame, column: str) -> pd.DataFrame:
    """Norm of the whitened residual of each measurement (over its components)."""
    block = (res["component"] == 0).cumsum()           # rows of one measurement are adjacent
    g = res.assign(_sq=res[column].to_numpy(float) ** 2, _block=block)
    out = g.groupby("_block", sort=False).agg(method=("method", "first"), batch=("batch", "first"),
                                              kind=("kind", "first"), k=("component", "size"),
                                              sq=("_sq", "sum"))
    out["norm"] = np.sqrt(out["sq"])
    return out.reset_index(drop=True)


def fig_residual_histograms(data):
    res = data.residuals
    if res is None or res.empty:
        return None
    groups = _groups(res)
    cols = 2 if data.has_before else 1
    fig = _figure(4.6 * cols + 0.4, 2.3 * len(groups) + 0.3)
    axes = np.atleast_2d(fig.subplots(len(groups), cols, squeeze=False))
    z = np.linspace(-4.5, 4.5, 200)
    for i, (method, kind) in enumerate(groups):
        sel = res[(res["method"] == method) & (res["kind"] == kind)]
        panels = [("before", BEFORE), ("after", AFTER)] if data.has_before else [("after", AFTER)]
        for j, (col, color) in enumerate(panels):
            ax = axes[i, j]
            v = sel[col].to_numpy(float)
            rms = float(np.sqrt(np.mean(v ** 2))) if v.size else float("nan")
            edges = np.histogram_bin_edges(v, bins="auto")
            if len(edges) > 61:
                edges = np.linspace(v.min(), v.max(), 61)
            ax.hist(v, bins=edges, color=color, alpha=0.85)
            if col == "after" and v.size:
                width = edges[1] - edges[0] if len(edges) > 1 else 1.0
                zz = z[(z >= min(edges[0], -3)) & (z <= max(edges[-1], 3))]
                sd = _honest_rms(data.fit, method)
                label = "N(0, 1)" if sd == 1.0 else f"N(0, {sd:.2f}²): dof / rows"
                if data.fit.get("robust"):          # kernel-scaled: large ones shrunk
                    label += f" ({data.fit['robust']}-scaled residuals)"
                ax.plot(zz, stats.norm.pdf(zz, scale=sd) * v.size * width, color="black",
                        lw=1.2, label=label)
                ax.legend(loc="upper right", fontsize=8, frameon=False)
            ax.set_title(f"{method} {kind}, {col}: RMS {rms:.3g} (n = {v.size})", fontsize=9)
            ax.set_xlabel("whitened residual", fontsize=8)
            ax.set_ylabel("count", fontsize=8)
            ax.tick_params(labelsize=7)
    return fig


def _honest_rms(fit: dict, method: str) -> float:
    """The RMS whitened residual of honest noise after the fit: sqrt(dof / rows) of the
    method (fit.yaml redundancy_per_method, or dof_per_method, over rows_per_method; below 1
    by the estimated dimensions, :func:`probcal.solve.redundancy_per_method`), else 1."""
    rows = (fit.get("rows_per_method") or {}).get(method)
    dof = (fit.get("redundancy_per_method") or fit.get("dof_per_method") or {}).get(method)
    if not rows or dof is None or not 0 < dof < rows:
        return 1.0
    return float(np.sqrt(dof / rows))


def fig_residuals_per_measurement(data):
    res = data.residuals
    if res is None or res.empty:
        return None
    after = _per_measurement(res, "after")
    before = _per_measurement(res, "before") if data.has_before else None
    keep = ~after["kind"].isin(TIE_KINDS).to_numpy()
    methods = list(dict.fromkeys(after.loc[keep, "method"]))
    if not methods:
        return None
    fig = _figure(9.5, 2.5 * len(methods) + 0.6)
    axes = fig.subplots(len(methods), 1, squeeze=False)[:, 0]
    for ax, method in zip(axes, methods):
        sel = keep & (after["method"] == method).to_numpy()
        a = after[sel].reset_index(drop=True)
        x = np.arange(len(a))
        if before is not None:
            b = before[sel].reset_index(drop=True)
            ax.plot(x, b["norm"], ".", ms=3.5, color=BEFORE, label="before")
        ax.plot(x, a["norm"], ".", ms=3.5, color=AFTER, label="after")
        k = a["k"].to_numpy()
        ax.plot(x, np.sqrt(k) * _honest_rms(data.fit, method), "--", color="black", lw=0.8,
                label="typical size: √k (√(k dof / rows) with latents)")
        if before is not None:
            ax.set_yscale("log")
        _batch_labels(ax, a["batch"].to_numpy())
        ax.set_xlim(-1, len(a))
        ax.set_ylabel("|whitened residual|", fontsize=8)
        ax.set_xlabel(f"{method}: measurement (in file order within each batch)", fontsize=8)
        ax.tick_params(labelsize=7)
        if before is not None:
            _log_ticks(ax)
    _legend_above(fig, axes[0])
    return fig


def _batch_labels(ax, batches) -> None:
    """Thin lines between consecutive runs of equal ``batches`` (x = their index) and each
    run's name above the axes; nothing for a single run."""
    batches = np.asarray(batches)
    starts = np.flatnonzero(np.r_[True, batches[1:] != batches[:-1]])
    if len(starts) < 2:
        return
    for s in starts[1:]:
        ax.axvline(s - 0.5, color="#cccccc", lw=0.8)
    for s, e in zip(starts, np.r_[starts[1:], len(batches)]):
        ax.text((s + e - 1) / 2, 1.01, str(batches[s]), transform=ax.get_xaxis_transform(),
                ha="center", va="bottom", fontsize=7, color="#555555")


def _log_ticks(ax) -> None:
    """A log y axis labelled in one style: decades only when it spans more than two,
    else 2 and 5 of each decade too, as plain numbers at the major labels' size."""
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter
    lo, hi = ax.get_ylim()
    if lo > 0 and hi / lo > 100.0:
        ax.yaxis.set_minor_formatter(NullFormatter())
    else:                                        # 2 and 5 of each decade, labelled
        ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
        ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))   # 1, not 10^0, beside 2
    ax.tick_params(axis="y", which="both", labelsize=7)


def fig_position_errors(data):
    pos = data.position_errors
    if pos is None or pos.empty:
        return None
    s, unit = _display_scale(data, "length")
    fig = _figure(9.5, 3.3)
    ax = fig.subplots()
    x = np.arange(len(pos))
    b, a = pos["before"].to_numpy() * s, pos["after"].to_numpy() * s
    rb, ra = np.sqrt(np.mean(b ** 2)), np.sqrt(np.mean(a ** 2))
    ax.plot(x, b, ".", ms=4, color=BEFORE, label=f"before (nominal arm), RMS {rb:.3g} {unit}")
    ax.plot(x, a, ".", ms=4, color=AFTER, label=f"after (calibrated), RMS {ra:.3g} {unit}")
    ax.set_yscale("log")
    _log_ticks(ax)
    _batch_labels(ax, pos["batch"].to_numpy())
    ax.set_xlabel("open-loop measurement (poses.csv row, grouped by tracker/marker)", fontsize=8)
    ax.set_ylabel(f"marker position error ({unit})", fontsize=8)
    ax.tick_params(labelsize=7)
    _legend_above(fig, ax)
    return fig


#: a bar reaching this many times a panel's typical (median) one is off its scale: drawn
#: as an arrow at the edge with its value written, so that one large change (a parameter
#: trading with another) does not flatten the others into the axis
OFF_SCALE = 30.0


def std_factor(fit: dict) -> float:
    """What the report multiplies the standard deviations by: the fit's s0 =
    sqrt(chi2 / dof) when its chi-square rejects the stated noise as too small (p < 0.001,
    no robust kernel); else 1, so a consistent fit's page shows parameters.csv's own
    (evaluate, predict and compare scale by s0 always)."""
    chi2, dof, p = fit.get("chi2"), fit.get("dof"), fit.get("p_value")
    if fit.get("robust") or not dof or dof <= 0 or chi2 is None or p is None:
        return 1.0
    if not (p < 1e-3 and chi2 > dof):
        return 1.0
    return float(np.sqrt(chi2 / dof))


def _errorbar_panels(data, rows: pd.DataFrame, value: str, title: str):
    """Horizontal error bars of ``value`` +- 2 std (times :func:`std_factor`), a panel for
    lengths and one for angles (bars that dwarf the others written at the edge,
    :data:`OFF_SCALE`)."""
    k = std_factor(data.fit)
    kinds = [k for k in ("length", "angle", "compliance") if (rows["kind"] == k).any()]
    if not kinds:
        return None
    n = max((rows["kind"] == k).sum() for k in kinds)
    fig = _figure(4.8 * len(kinds) + 0.6, 0.26 * n + 1.3)
    axes = fig.subplots(1, len(kinds), squeeze=False)[0]
    for ax, kind in zip(axes, kinds):
        r = rows[rows["kind"] == kind]
        s, unit = _display_scale(data, kind)
        v = r[value].to_numpy(float) * s
        e = 2.0 * k * r["std"].to_numpy(float) * s
        y = np.arange(len(r))[::-1]
        outside = np.abs(v) > e
        reach = np.abs(v) + np.nan_to_num(e)
        typical = float(np.median(reach[reach > 0])) if (reach > 0).any() else 0.0
        off = reach > OFF_SCALE * typical          # never all: the median is not off
        for mask, color in ((~outside & ~off, AFTER), (outside & ~off, BAD)):
            if mask.any():
                ax.errorbar(v[mask], y[mask], xerr=e[mask], fmt="o", ms=4, color=color,
                            ecolor=color, elinewidth=1.2, capsize=2.5)
        ax.axvline(0.0, color="black", lw=0.8)
        ax.set_yticks(y, r["name"].tolist(), fontsize=7)
        ax.set_ylim(-0.7, len(r) - 0.3)
        note = ""
        if off.any():
            lim = 1.15 * float(reach[~off].max())
            ax.set_xlim(-lim, lim)
            for vi, ei, yi in zip(v[off], e[off], y[off]):
                edge = lim if vi > 0 else -lim
                ax.plot(edge, yi, marker=">" if vi > 0 else "<", ms=7, color=BAD,
                        clip_on=False)
                ax.annotate(f"{vi:.3g} ± {ei:.2g}", (edge, yi), fontsize=6.5, color=BAD,
                            va="center", ha="right" if vi > 0 else "left",
                            xytext=(-8 if vi > 0 else 8, 0), textcoords="offset points")
            note = "; arrows: off the scale"
        sigma = "σ" if k == 1.0 else f"σ × s0 ({k:.3g})"
        ax.set_xlabel(f"{title} ({unit}), bars ±2{sigma}{note}", fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="x", color="#eeeeee")
    return fig


def fig_parameter_changes(data):
    p = data.parameters
    rows = p[p["group"].isin(("dh", "deflection")) & p["identifiable"]]
    return _errorbar_panels(data, rows, "change", "estimate − nominal") if len(rows) else None


def fig_truth_errors(data):
    if data.truth is None or "error" not in data.parameters:
        return None
    p = data.parameters
    rows = p[(p["group"] == "dh") & p["identifiable"] & p["truth"].notna()]
    return _errorbar_panels(data, rows, "error", "estimate − truth") if len(rows) else None


def fig_correlation(data):
    c = data.correlation
    if c is None or c.empty:
        return None
    n = len(c)
    size = float(np.clip(0.2 * n + 2.0, 4.5, 14.0))
    fig = _figure(size + 1.2, size)
    ax = fig.subplots()
    im = ax.imshow(c.to_numpy(float), cmap="RdBu_r", vmin=-1.0, vmax=1.0, interpolation="nearest")
    fs = float(np.clip(260.0 / max(n, 1), 4.0, 8.0))
    ax.set_xticks(np.arange(n), list(c.columns), rotation=90, fontsize=fs)
    ax.set_yticks(np.arange(n), list(c.index), fontsize=fs)
    names = [str(name) for name in c.index]
    # lines between the blocks: DH | deflection terms | frame parameters
    for prefixes in (("deflection.",), ("tracker.", "marker.", "ft_sensor.")):
        first = next((i for i, name in enumerate(names) if name.startswith(prefixes)), None)
        if first:                                    # neither absent nor the first row
            ax.axhline(first - 0.5, color="black", lw=0.8)
            ax.axvline(first - 0.5, color="black", lw=0.8)
    fig.colorbar(im, ax=ax, shrink=0.8, label="correlation")
    return fig


def fig_chi_square(data):
    fit = data.fit
    dof, chi2 = fit.get("dof"), fit.get("chi2")
    if not dof or chi2 is None or dof <= 0:
        return None
    dist = stats.chi2(dof)
    lo = dist.ppf(1e-4)
    hi = max(dist.ppf(1 - 1e-4), chi2 * 1.05)
    lo = min(lo, chi2 * 0.95)
    x = np.linspace(max(lo, 0.0), hi, 400)
    fig = _figure(7.5, 3.0)
    ax = fig.subplots()
    ax.plot(x, dist.pdf(x), color="black", lw=1.2, label=f"χ² density, {dof} dof")
    a, b = dist.ppf(0.0005), dist.ppf(0.9995)
    m = (x >= a) & (x <= b)
    if not fit.get("robust"):                       # a robust cost passes no such band
        ax.fill_between(x[m], dist.pdf(x[m]), color=AFTER, alpha=0.15,
                        label="consistent: 0.001 < p < 0.999")
    p = fit.get("p_value")
    if p is None:                                   # fit.yaml may leave it out or null
        p = float(dist.sf(chi2))
    if fit.get("robust"):                           # twice the robust cost: no test
        ax.axvline(chi2, color="gray", lw=2,
                   label=f"2 x robust cost {chi2:.1f} (not a χ² test)")
    else:
        ax.axvline(chi2, color=BAD if not (0.001 < p < 0.999) else AFTER, lw=2,
                   label=f"observed {chi2:.1f} (p = {p:.3g})")
    ax.set_xlabel("χ² of the fit", fontsize=8)
    ax.set_yticks([])
    ax.tick_params(labelsize=7)
    _legend_above(fig, ax)
    return fig


def fig_singular_values(data):
    sv = data.singular_values
    if sv is None:
        return None
    sv = np.sort(sv)[::-1]
    fig = _figure(6.5, 2.8)
    ax = fig.subplots()
    ax.semilogy(np.arange(1, len(sv) + 1), np.where(sv > 0, sv, np.nan), "o-", ms=3.5,
                color=AFTER)
    cond = sv[0] / sv[-1] if sv[-1] > 0 else float("inf")
    ax.set_title(f"condition number {cond:.3g}", fontsize=9)
    ax.set_xlabel("index", fontsize=8)
    ax.set_ylabel("singular value", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(color="#eeeeee")
    return fig


# name, title, caption, function; page order
FIGURES = (
    ("chi_square", "Chi-square test",
     "The χ² of the fit against its distribution if the noise the fit used were right "
     "(sensors.yaml's, or as rescaled for fused methods: fit.yaml noise_scale; with a "
     "robust kernel, twice the robust cost, shown for scale only: no test).",
     fig_chi_square),
    ("parameter_changes", "Change of each estimated DH parameter and deflection term",
     "Estimate − nominal with ±2σ bars, in mm and degrees (a joint deflection's nominal is 0: "
     "its backlash with the angles, its compliance in deg per metre of moment arm); red: the bar does not reach "
     "zero, a significant correction (unless the parameter trades with another: "
     "Identifiability, strongly correlated estimates); blue: within 2σ of zero. A change "
     "30 times the typical one is an arrow at the edge with its value written.",
     fig_parameter_changes),
    ("residual_histograms", "Whitened residuals",
     "Histograms of whitened residuals (residual / its standard deviation) per method and "
     "measurement kind (CPA axis ties are tabulated instead). After calibration they "
     "should follow N(0, 1), or N(0, dof / rows) where each measurement has latent "
     "variables of its own (JMM's trial wrenches take their share of the residual).",
     fig_residual_histograms),
    ("residuals_per_measurement", "Residuals per measurement",
     "Norm of each measurement's whitened residual; k is its number of components.",
     fig_residuals_per_measurement),
    ("position_errors", "Open-loop marker position errors",
     "Distance between measured and predicted marker positions, per pose.",
     fig_position_errors),
    ("singular_values", "Singular values",
     "Singular values of the column-scaled Jacobian of every estimated variable (the "
     "parameters and the nuisance variables: frames, circles, latent wrenches).",
     fig_singular_values),
    ("correlation", "Correlation of the estimates",
     "Correlation matrix from covariance.csv; lines separate the DH parameters, the joint "
     "deflection terms (when modelled) and the frame parameters.", fig_correlation),
    ("truth_errors", "Errors against truth",
     "Estimate − truth of each estimated DH parameter with ±2σ bars, in mm and degrees; "
     "red: the truth is outside 2σ (an error the reported σ does not cover), blue: "
     "within.",
     fig_truth_errors),
)


def draw_all(data, progress=None) -> list[FigureImage]:
    """Every figure the data support, rendered to PNG, in page order."""
    if progress is not None:
        progress("drawing figures")
    out = []
    for name, title, caption, fn in FIGURES:
        fig = fn(data)
        if fig is None:
            continue
        png, w, h = _png(fig)
        out.append(FigureImage(name=name, title=title, caption=caption, png=png, width=w,
                               height=h))
    return out


def figure_by_name(figures, name):
    return next((f for f in figures if f.name == name), None)
