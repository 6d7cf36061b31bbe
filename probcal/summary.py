"""A short terminal summary of a calibration result."""
from __future__ import annotations

import numpy as np

from probcal.solve import Result
from probcal.units import Units


def tested_noise(fit: dict) -> str:
    """What the fit's chi-square tests: the stated noise, or it scaled when fusing rescaled
    a method's noise (fit.yaml ``noise_scale``, probcal.reweight)."""
    return "the scaled noise" if fit.get("noise_scale") else "the stated noise"


def robust_caveat(fit: dict) -> str | None:
    """With a robust kernel, why fit.yaml's ``chi2`` (twice the robust cost) is no test of
    the noise; None without one."""
    if not fit.get("robust"):
        return None
    return (f"no chi-square test (the {fit['robust']} kernel shrinks the large residuals; "
            f"fit without --robust to test the noise)")


def iteration_caveat(fit: dict) -> str | None:
    """fit.yaml ``iteration_limit``: why the estimate may not be the minimum; else None."""
    if not fit.get("iteration_limit"):
        return None
    return ("the last solve stopped at the iteration limit, so the estimate may not be the "
            "minimum (raise --max-iterations)")


def held_by_the_model(reasons: dict, names) -> int:
    """How many of the held parameters ``names`` the chosen model held (fit.yaml ``held``
    reasons 'held at nominal by the model ...'), not the data."""
    return sum(1 for n in names
               if str(reasons.get(n, "")).startswith("held at nominal by the model"))


def _fmt_len(v_m: float, units: Units) -> str:
    """A length (m) as the terminal shows it (:attr:`Units.shown`: mm for an arm in m)."""
    return f"{v_m / units.shown.length_scale:.4g} {units.shown.length}"


def summary_text(result: Result, units: Units | None = None) -> str:
    """Method, measurements, parameters estimated and held, RMS before and after,
    the chi-square test, iterations and time, as a few aligned lines."""
    units = units or result.nominal_arm.units
    fit = result.fit
    rows = fit.get("rows_per_method", {})
    # each method's redundancy (its share of the fit's dof); older fits: rows less latents
    dof = fit.get("redundancy_per_method") or fit.get("dof_per_method", rows)
    # a fused fit that rescaled a method's noise: 'before' whitened as 'after' is
    before = fit.get("chi2_measurements_before_scaled") or fit["chi2_measurements_before"]
    after = fit["chi2_measurements_after"]
    lines = [f"probcal calibrate: {' + '.join(result.methods)}"
             f"{' (robust ' + fit['robust'] + ')' if fit.get('robust') else ''}"]
    width = max(len(m) for m in result.methods) if result.methods else 8
    # per method sqrt(chi2 / its redundancy): its s0, 1 for noise as stated (not the RMS of
    # its whitened residuals, which divides by rows and reads below 1 for a small method)
    rms = "robust sqrt(chi2/dof) before" if fit.get("robust") else "sqrt(chi2/dof) before"
    w = len(rms)
    lines.append(f"  {'method':<{width}}  {'residual rows':>13}  {rms:>{w}}  {'after':>7}")
    for m in result.methods:
        n = max(dof.get(m, rows.get(m, 0)), 1)
        lines.append(f"  {m:<{width}}  {rows.get(m, 0):>13}  "
                     f"{np.sqrt(before.get(m, 0) / n):>{w}.3g}  "
                     f"{np.sqrt(after.get(m, 0) / n):>7.3g}")
    if fit.get("position_rms_after"):
        b = fit["position_rms_before"]["open-loop"]
        a = fit["position_rms_after"]["open-loop"]
        lines.append(f"  open-loop marker position RMS: {_fmt_len(b, units)} -> {_fmt_len(a, units)}")
    p = result.parameters
    dh = p[~p["name"].str.startswith(("tracker.", "marker.", "ft_sensor.", "deflection."))]
    defl = p[p["name"].str.startswith("deflection.")]
    combined = set(fit.get("combined") or [])
    held = [n for n in dh.loc[~dh["identifiable"], "name"] if n not in combined]
    joint = [n for n in dh["name"] if n in combined]
    reasons = fit.get("held") or {}
    by_model = held_by_the_model(reasons, held)
    why = "not identifiable from this data" if not by_model else (
        f"{by_model} by the model, {len(held) - by_model} not identifiable from this data")
    lines.append(f"  parameters: {int(dh['identifiable'].sum())} DH estimated, {len(held)} held"
                 f" ({why}), "
                 + (f"{len(joint)} estimated only in combination with held ones (no std of "
                    f"their own), " if joint else "")
                 + f"{len(p) - len(dh) - len(defl)} frame parameters"
                 + (f", {len(defl)} joint deflection" if len(defl) else ""))
    if held:
        lines.append(f"  held: {', '.join(held)}")
    if joint:
        lines.append(f"  combined: {', '.join(joint)}")
    for _, r in defl.iterrows():
        name = r["name"][len("deflection."):]
        scale = units.scale(r["kind"])
        if r["name"] in combined:
            lines.append(f"  deflection {name}: {r['estimate'] / scale:.4g} "
                         f"{units.name(r['kind'])}, estimated only in combination with held "
                         f"DH parameters: no standard deviation of its own")
            continue
        if not r["identifiable"]:
            lines.append(f"  deflection {name}: held at 0 (not determined by these poses)")
            continue
        lines.append(f"  deflection {name}: {r['estimate'] / scale:.4g} +/- "
                     f"{r['std'] / scale:.2g} {units.name(r['kind'])}")
    if fit.get("wrench_span"):
        lines.append(f"  JMM wrench span {fit['wrench_span']}")
    if fit.get("noise_scale"):
        scaled = ", ".join(f"{m} x{k:.3g}" for m, k in fit["noise_scale"].items())
        why = ("its share of the robust cost was too large for it (a guide, not a test)"
               if fit.get("robust") else "the residuals were inconsistent with it")
        lines.append(f"  stated noise scaled where {why}: {scaled}")
    noise = tested_noise(fit)
    if not fit["dof"] > 0:
        verdict = ("not testable: no degrees of freedom left (as many parameters as "
                   "measurements; add poses)")
    elif robust_caveat(fit):
        verdict = robust_caveat(fit)
    elif 0.001 < fit["p_value"] < 0.999:
        verdict = f"consistent with {noise}"
    else:
        verdict = f"INCONSISTENT with {noise} (check sensors.yaml or outliers)"
    if robust_caveat(fit):
        lines.append(f"  2 x robust cost {fit['chi2']:.1f} on {fit['dof']} dof: {verdict}")
    else:
        lines.append(f"  chi-square {fit['chi2']:.1f} on {fit['dof']} dof "
                     f"(p = {fit['p_value']:.3g}): {verdict}")
    secs = fit["seconds"]
    phases = f"optimize {secs['optimize']:.2f} s, covariance {secs['covariance']:.2f} s"
    later = [f"{label} {secs[key]:.2f} s" for key, label in (
        ("first_solve", "first solve"), ("reidentify", "re-identified solve"),
        ("deflection_at_estimate", "again at the estimate"),
        ("reweighting", f"{fit.get('reweight_rounds')} reweighting rounds")) if key in secs]
    if later:
        phases = "; ".join(later) + "; the last solve: " + phases
    if iteration_caveat(fit):
        lines.append(f"  WARNING: {iteration_caveat(fit)}")
    n_it = int(fit["iterations"])
    lines.append(f"  {n_it} iteration{'' if n_it == 1 else 's'}, {secs['total']:.2f} s "
                 f"({phases})")
    return "\n".join(lines)
