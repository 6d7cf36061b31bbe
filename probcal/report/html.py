"""The report page: one self-contained HTML file.

Figures are embedded as base64 PNG ``data:`` URIs, the style sheet is inline, and the only
script is a few inline lines that, on load, count the images that decoded with a non-zero
size and write the counts to ``<body data-images-total data-images-ok data-images-checked>``
(used by the browser test). Nothing is fetched from the network.
"""
from __future__ import annotations

import base64
import html
import math
from datetime import datetime, timezone

import numpy as np

from probcal.report.figures import figure_by_name, std_factor
from probcal.summary import held_by_the_model, robust_caveat, tested_noise

CSS = """
:root { --ink: #1d2430; --muted: #5d6778; --line: #dde2ea; --accent: #1f6fb4;
        --bad: #c0392b; --good: #1e8449; --bg: #f6f8fb; }
* { box-sizing: border-box; }
body { margin: 0; font: 15px/1.5 system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans",
       sans-serif; color: var(--ink); background: var(--bg); }
main { max-width: 1100px; margin: 0 auto; padding: 24px 28px 60px; background: #fff;
       min-height: 100vh; box-shadow: 0 0 0 1px var(--line); }
h1 { font-size: 26px; margin: 0 0 4px; }
h2 { font-size: 20px; margin: 36px 0 10px; padding-bottom: 4px; border-bottom: 2px solid var(--line); }
h3 { font-size: 16px; margin: 22px 0 6px; }
p { margin: 6px 0 10px; }
.meta { color: var(--muted); font-size: 13px; }
.meta code { font-size: 12px; }
nav { margin: 14px 0 6px; font-size: 14px; }
nav a { color: var(--accent); text-decoration: none; margin-right: 14px; }
nav a:hover { text-decoration: underline; }
.cards { display: grid; grid-template-columns: repeat(auto-fit, minmax(220px, 1fr)); gap: 12px;
         margin: 16px 0; }
.card { border: 1px solid var(--line); border-radius: 8px; padding: 10px 14px; background: #fbfcfe; }
.card .label { color: var(--muted); font-size: 12px; text-transform: uppercase; letter-spacing: .04em; }
.card .value { font-size: 20px; font-weight: 600; margin-top: 2px; }
.card .sub { color: var(--muted); font-size: 13px; }
.good { color: var(--good); } .bad { color: var(--bad); }
.notes { border-left: 4px solid var(--accent); background: #eef5fc; padding: 8px 14px;
         margin: 14px 0; font-size: 14px; }
.notes p { margin: 4px 0; }
table { border-collapse: collapse; font-size: 13px; margin: 8px 0 14px; }
th, td { padding: 3px 9px; border-bottom: 1px solid var(--line); text-align: right;
         white-space: nowrap; }
th { background: #f0f3f7; font-weight: 600; position: sticky; top: 0; }
td.name, th.name, td.text, th.text { text-align: left; }
td.text { white-space: normal; }
tr.held td { color: var(--muted); font-style: italic; }
tr.group td { background: #fafbfc; font-weight: 600; text-align: left; }
td.flag { color: var(--bad); font-weight: 600; }
.scroll { overflow-x: auto; max-width: 100%; }
figure { margin: 14px 0 22px; }
figure img { max-width: 100%; height: auto; border: 1px solid var(--line); border-radius: 4px; }
figcaption { color: var(--muted); font-size: 13px; margin-top: 4px; }
footer { margin-top: 40px; color: var(--muted); font-size: 12px; }
"""

SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0 && imgs[i].naturalHeight > 0) ok++;
  }
  document.body.dataset.imagesTotal = String(imgs.length);
  document.body.dataset.imagesOk = String(ok);
  document.body.dataset.imagesChecked = 'true';
});
"""

STATUS = {"estimated": "yes", "held": "no, held", "combined": "no, combined"}
SECTIONS = (("fit", "Fit"), ("choices", "Model choice"), ("parameters", "Parameters"),
            ("residuals", "Residuals"), ("identifiability", "Identifiability"),
            ("correlation", "Correlation"), ("truth", "Truth"))
#: fit.yaml entries that calibrate's choices write (the "Model choice" section's sources)
CHOICE_KEYS = ("model_selection", "joint_sigma_selection", "deflection_selection",
               "choice_rounds", "validation")


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _num(v, fmt: str = ".6g") -> str:
    if v is None:
        return ""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return _e(v)
    if math.isnan(f):
        return ""
    out = format(f, fmt)
    if out.startswith("-") and float(out) == 0.0:     # -0, -0.000: a rounded zero
        out = out[1:]
    return out


def _verdict(p, noise: str = "the stated noise") -> tuple[str, str]:
    if p is None or not np.isfinite(p):
        return "not testable", ""
    if 0.001 < p < 0.999:
        return f"consistent with {noise}", "good"
    if p <= 0.001:
        return f"residuals too large for {noise} (model error, outliers, or noise " \
               "underestimated)", "bad"
    return f"residuals too small for {noise} (noise overestimated)", "bad"


def _nees_verdict(p) -> tuple[str, str]:
    """What a NEES test against the truth says: the estimation errors against the
    reported covariance (not the residuals against the noise, as :func:`_verdict`)."""
    if p is None or not np.isfinite(p):
        return "not testable", "meta"
    if 0.001 < p < 0.999:
        return "errors consistent with the reported covariance", "good"
    if p <= 0.001:
        return "errors too large for the reported covariance (it is too small, or biased)", \
            "bad"
    return "errors too small for the reported covariance (it is too large)", "bad"


def _noise_scale_text(fit) -> str:
    scale = fit.get("noise_scale")
    if not isinstance(scale, dict) or not scale:
        return ""
    parts = ", ".join(f"{_e(m)} ×{_num(k, '.3g')}" for m, k in scale.items())
    if fit.get("robust"):
        return ("<p>Fusing several methods, probcal scaled the stated noise of each method "
                f"whose share of the robust cost was too large for it ({parts}; fit.yaml "
                "<code>noise_scale</code>; <code>calibrate --no-reweight</code> keeps the "
                "stated noise). With the kernel this is a guide, not a test: the kernel "
                "shrinks the large residuals, so the factors come out smaller than without "
                "it.</p>")
    return ("<p>Fusing several methods, probcal scaled the stated noise of each method whose "
            f"residuals were inconsistent with it ({parts}; fit.yaml <code>noise_scale</code>; "
            "<code>calibrate --no-reweight</code> keeps the stated noise), so the test below "
            "is against the scaled noise. A large factor says that method's sensors.yaml "
            "understates its errors.</p>")


def _figure(fig) -> str:
    if fig is None:
        return ""
    b64 = base64.b64encode(fig.png).decode("ascii")
    return (f'<figure id="fig-{_e(fig.name)}"><img src="data:image/png;base64,{b64}" '
            f'width="{fig.width}" height="{fig.height}" alt="{_e(fig.title)}">'
            f'<figcaption><b>{_e(fig.title)}.</b> {_e(fig.caption)}</figcaption></figure>')


def _table(header, rows, classes=None, row_classes=None) -> str:
    """An HTML table. ``rows``: lists of cell HTML, a cell may be ``(html, class)``; a row
    that is a plain string is a group heading spanning the table."""
    classes = classes or [""] * len(header)
    out = ['<div class="scroll"><table><thead><tr>']
    out += [f'<th class="{c}">{_e(h)}</th>' for h, c in zip(header, classes)]
    out.append("</tr></thead><tbody>")
    for i, row in enumerate(rows):
        if isinstance(row, str):
            out.append(f'<tr class="group"><td colspan="{len(header)}">{row}</td></tr>')
            continue
        rc = row_classes[i] if row_classes else ""
        out.append(f'<tr class="{rc}">' if rc else "<tr>")
        for cell, c in zip(row, classes):
            if isinstance(cell, tuple):
                cell, c = cell[0], f"{c} {cell[1]}".strip()
            out.append(f'<td class="{c}">{cell}</td>' if c else f"<td>{cell}</td>")
        out.append("</tr>")
    out.append("</tbody></table></div>")
    return "".join(out)


def _cards(data) -> str:
    fit = data.fit
    cards = []
    if "chi2" in fit and "dof" in fit:
        caveat = robust_caveat(fit)
        if caveat:
            cards.append(("2 × robust cost", f"{_num(fit['chi2'], '.1f')} / {fit['dof']} dof",
                          _e(caveat)))
        else:
            text, cls = _verdict(fit.get("p_value"), tested_noise(fit))
            cards.append(("χ² test", f"{_num(fit['chi2'], '.1f')} / {fit['dof']} dof",
                          f'{_p(fit.get("p_value"))}: '
                          f'<span class="{cls}">{_e(text)}</span>'))
    b = (fit.get("position_rms_before") or {}).get("open-loop")
    a = (fit.get("position_rms_after") or {}).get("open-loop")
    if a is not None and b is not None:
        mm = data.units.length_scale * 1e3          # fit.yaml lengths are in the result's unit
        cards.append(("open-loop position RMS", f"{b * mm:.3g} → {a * mm:.3g} mm",
                      "nominal arm → calibrated arm"))
    if any(fit.get(k) for k in CHOICE_KEYS):
        label, joints, score = _chosen(data)
        cards.append(("model", _e(label + (" + deflection" if joints else "")),
                      (_e(f"{score['what']} {score['rmse']:.4g} {score['unit']}") if score
                       else "") + ' (<a href="#choices">choices</a>)'))
    p = data.parameters
    dh = p[p["group"] == "dh"]
    n = dh["status"].value_counts()
    sub = f"{int(n.get('held', 0))} held at nominal"
    if n.get("combined", 0):
        sub += f", {int(n['combined'])} only in combination"
    cards.append(("parameters", f"{int(n.get('estimated', 0))} of {len(dh)} DH identified",
                  f"{sub}; {int((p['group'] == 'frame').sum())} frame parameters"))
    if "iterations" in fit:
        secs = (fit.get("seconds") or {}).get("total")
        sub = f"{_num(secs, '.2f')} s" if secs is not None else ""
        if fit.get("robust"):
            sub += f", robust {_e(fit['robust'])}"
        n_it = int(fit["iterations"])
        cards.append(("optimizer", f"{n_it} iteration{'' if n_it == 1 else 's'}", sub))
    if data.truth is not None and "nees" in data.truth:
        t = data.truth
        _, cls = _verdict(t["p_value"])
        cards.append(("against truth", f"{t['within_2sigma']}/{t['n']} within 2σ",
                      f'<span class="{cls}">NEES {t["nees"]:.1f} on {t["dof"]} '
                      f'({_p(t["p_value"])})</span>'))
    return '<div class="cards">' + "".join(
        f'<div class="card"><div class="label">{_e(l)}</div><div class="value">{v}</div>'
        f'<div class="sub">{s}</div></div>' for l, v, s in cards) + "</div>"


def _how_chosen(entry: dict) -> str:
    if entry.get("criterion") == "cross-validation":
        return f"Scored by {entry.get('folds')}-fold cross-validation over the training poses"
    return "Scored on the validation dataset"


def _chosen(data) -> tuple[str, list, dict | None]:
    """(model label, deflecting joints, the chosen fit's held-out score or None) from
    fit.yaml: its ``validation`` entry, else the chosen candidate of the selections."""
    fit = data.fit
    label = (fit.get("model") or {}).get("label", "full")
    names = data.parameters.loc[data.parameters["group"] == "deflection", "name"]
    joints = list(dict.fromkeys(str(n)[len("deflection."):].rsplit(".", 1)[0]
                                for n in names))          # deflection.<joint>.<term>
    val = fit.get("validation")
    if val:
        return label, joints, {"what": "RMSE on the validation dataset", "dataset":
                               val.get("dataset"), "rmse": float(val["position_rmse"]),
                               "unit": val.get("length_unit", "")}
    for key, rows in (("model_selection", "candidates"), ("joint_sigma_selection",
                                                          "candidates")):
        entry = fit.get(key) or {}
        won = [c for c in entry.get(rows, []) if c.get("chosen") and
               c.get("score_rmse") is not None]
        if won:
            cv = entry.get("criterion") == "cross-validation"
            return label, joints, {
                "what": f"{entry.get('folds')}-fold cross-validation RMSE" if cv else
                "RMSE on the validation dataset", "dataset": None if cv else
                entry.get("validation"), "rmse": float(won[0]["score_rmse"]),
                "unit": entry.get("length_unit", "")}
    return label, joints, None


def _choices_section(data) -> str:
    """What calibrate chose and on what (fit.yaml model_selection, joint_sigma_selection,
    deflection_selection, choice_rounds, validation): the tables the CLI prints."""
    fit = data.fit
    if not any(fit.get(k) for k in CHOICE_KEYS):
        return ""
    out = ['<section id="choices"><h2>Model choice</h2>']
    label, joints, score = _chosen(data)
    sentence = f"The fitted model is <b>{_e(label)}</b>"
    if joints:
        sentence += f" with the deflection of {_e(', '.join(joints))}"
    if score:
        where = (f" <code>{_e(score['dataset'])}</code>" if score.get("dataset") else "")
        sentence += (f"; its {_e(score['what'])}{where} is <b>{score['rmse']:.4g} "
                     f"{_e(score['unit'])}</b>")
    out.append(f"<p>{sentence}. Each choice below was scored on poses the fit did not see; "
               f"the smallest error wins.</p>")
    js = fit.get("joint_sigma_selection")
    if js:
        au = js.get("angle_unit", "")
        rows = [[f"{_num(c['joint_sigma'], '.4g')} {_e(au)}" + (" (stated)" if c.get("stated")
                                                                  else ""),
                 _num(c.get("score_rmse"), ".4g"), "chosen" if c.get("chosen") else ""]
                for c in js.get("candidates", [])]
        out.append(f"<h3>Joint-reading sigma</h3><p>{_e(_how_chosen(js))}, with the "
                   f"{_e(js.get('rung', ''))} model.</p>")
        out.append(_table(["joint sigma", f"RMSE ({js.get('length_unit', '')})", ""], rows,
                          ["", "", ""]))
    ms = fit.get("model_selection")
    if ms:
        rows = [[_e(c["model"]), str(c.get("dh_estimated", "")),
                 _num(c.get("train_rmse"), ".4g"),
                 _num(c.get("score_rmse"), ".4g") if "failed" not in c else
                 _e(f"failed: {c['failed']}"), "chosen" if c.get("chosen") else ""]
                for c in ms.get("candidates", [])]
        lu = ms.get("length_unit", "")
        out.append(f"<h3>Model ladder</h3><p>{_e(_how_chosen(ms))}.</p>")
        out.append(_table(["model", "DH estimated", f"train RMSE ({lu})",
                           f"held-out RMSE ({lu})", ""], rows, ["name", "", "", "", ""]))
    ds = fit.get("deflection_selection")
    if ds:
        lu = ds.get("length_unit", "")
        rows = [[_e(", ".join(st["joints"]) or "none"), _num(st.get("score_rmse"), ".4g"),
                 "added" if st.get("added") and st["joints"] else ""]
                for st in ds.get("steps", [])]
        out.append(f"<h3>Joint deflection</h3><p>Forward selection, "
                   f"{_e(_how_chosen(ds).lower())}, with the {_e(ds.get('rung', ''))} model: "
                   f"a joint is added when the error drops by more than "
                   f"{100 * float(ds.get('min_gain', 0)):g} %.</p>")
        out.append(_table(["deflecting joints", f"RMSE ({lu})", ""], rows, ["name", "", ""]))
    rounds = fit.get("choice_rounds")
    if rounds:
        au = (js or ds or {}).get("angle_unit", data.units.angle)
        rows = [[str(k), f"{_num(r['joint_sigma'], '.4g')} {_e(au)}", _e(r["model"]),
                 _e(", ".join(r.get("deflection") or []) or "none"),
                 _num(r.get("score_rmse"), ".4g"), "chosen" if r.get("chosen") else ""]
                for k, r in enumerate(rounds, start=1)]
        out.append("<h3>Rounds of choices</h3><p>The joint sigma and the model chosen again "
                   "with the deflecting joints in the model; the tables above are the "
                   "chosen round's.</p>")
        out.append(_table(["round", "joint sigma", "model", "deflecting joints",
                           "RMSE", ""], rows, ["", "", "name", "name", "", ""]))
    out.append("</section>")
    return "".join(out)


def _fit_section(data, figures) -> str:
    fit = data.fit
    out = ['<section id="fit"><h2>' + ("Robust cost of the fit (no chi-square test)"
                                        if fit.get("robust") else "Chi-square test of the fit")
           + '</h2>']
    if fit.get("chi2") is None:
        out.append("<p>The result folder has no fit.yaml: no test available.</p></section>"
                   if not fit else "<p>fit.yaml gives no χ²: no test available.</p></section>")
        return "".join(out)
    text, cls = _verdict(fit.get("p_value"), tested_noise(fit))
    out.append(_noise_scale_text(fit))
    if isinstance(fit.get("wrench_span"), str):
        out.append(f"<p>JMM wrench span {_e(fit['wrench_span'])} (fit.yaml "
                   f"<code>wrench_span</code>).</p>")
    if robust_caveat(fit):
        out.append(f"<p>Twice the robust cost = {_num(fit['chi2'], '.2f')} on "
                   f"{fit.get('dof')} degrees of freedom: <b>{_e(robust_caveat(fit))}</b>. "
                   "It sums every kernel-scaled residual squared; the kernel makes it "
                   "smaller than the χ² of the same residuals, so it does not follow a χ² "
                   "distribution and its p-value in fit.yaml means nothing.</p>")
    else:
        out.append(f"<p>χ² = {_num(fit['chi2'], '.2f')} on {fit.get('dof')} degrees of "
                   f"freedom, {_p(fit.get('p_value'))}: "
                   f"<b class=\"{cls}\">{_e(text)}</b>. The χ² sums every whitened residual "
                   "squared (measurements, joint-reading priors and any DH prior); under the "
                   "stated sensor noise it follows a χ² distribution with the degrees of "
                   "freedom shown.</p>")
    # whitened as 'after' is (a fused fit's noise scale), as the figures are
    before = fit.get("chi2_measurements_before_scaled") or \
        fit.get("chi2_measurements_before") or {}
    after = fit.get("chi2_measurements_after") or {}
    rows_pm = fit.get("rows_per_method") or {}
    dof_pm = fit.get("redundancy_per_method") or fit.get("dof_per_method") or rows_pm
    rows = []
    for m in data.methods or list(after):
        n = rows_pm.get(m)
        d = dof_pm.get(m, n)
        rb = math.sqrt(before[m] / d) if d and d > 0 and m in before else None
        ra = math.sqrt(after[m] / d) if d and d > 0 and m in after else None
        rows.append([_e(m), str(int(n)) if n is not None else "", _num(before.get(m), ".4g"),
                     _num(after.get(m), ".4g"), _num(rb, ".3g"), _num(ra, ".3g")])
    out.append("<h3>Per method</h3>")
    out.append(_table(["method", "residual rows", "χ² before", "χ² after",
                       "√(χ²/dof) before", "√(χ²/dof) after"], rows,
                      ["name", "", "", "", "", ""]))
    out.append("<p class=\"meta\">dof (fit.yaml <code>redundancy_per_method</code>): a "
               "single method's is the fit's (its rows less every estimated dimension); "
               "fused, each method's redundancy: its rows less the dimensions of its "
               "measurements' own latent variables (JMM's trial wrenches) and less its share "
               "of the estimated parameters (the trace of the posterior covariance times the "
               "information its rows give them), so that the methods' shares add up to the "
               "fit's. So √(χ²/dof) is 1 for honest noise; the histograms' RMS divides by "
               "the rows.</p>")
    b = fit.get("position_rms_before") or {}
    a = fit.get("position_rms_after") or {}
    if "open-loop" in a:
        mm = data.units.length_scale * 1e3
        out.append(f"<p>Open-loop marker position RMS: {b.get('open-loop', float('nan')) * mm:.4g} mm "
                   f"before, {a['open-loop'] * mm:.4g} mm after calibration.</p>")
    pv = fit.get("predictive_variance")
    if pv and "factor" in pv:
        s0 = math.sqrt(fit["chi2"] / fit["dof"]) if (fit.get("dof") or 0) > 0 \
            else float("nan")
        within = " / ".join(f"{100 * v:.0f} %" for v in pv.get("within_1_2_3_sigma", []))
        out.append("<h3>Predicting new poses</h3>")
        out.append(f"<p>Variance factor s0 = √(χ²/dof) = {_num(s0, '.3g')}. "
                   f"{_e(pv.get('folds'))}-fold cross-validation over the poses "
                   f"({_e(pv.get('positions'))} held-out positions): with the covariance "
                   f"scaled by s0, {_e(within)} of them fell within 1 / 2 / 3 σ (honest: 68 / "
                   f"95 / 99.7 %); the factor k = {_num(pv['factor'], '.3g')} on top of s0 "
                   "makes them honest on average. <code>probcal evaluate --uncertainty cv"
                   "</code> predicts new poses with (s0 k)².</p>")
    out.append(_ranges_table(data))
    out.append(_figure(figure_by_name(figures, "chi_square")))
    out.append("</section>")
    return "".join(out)


def _ranges_table(data) -> str:
    """fit.yaml's calibrated joint ranges (probcal.analysis.ranges), in the file's units."""
    ranges = data.fit.get("joint_ranges") or {}
    if not isinstance(ranges, dict) or not ranges:
        return ""
    rows = []
    for name, pair in ranges.items():
        unit = data.units.length if name in data.prismatic_joints else data.units.angle
        lo, hi = (pair if isinstance(pair, (list, tuple)) and len(pair) == 2 else (None, None))
        rows.append([_e(name), _num(lo, ".4g"), _num(hi, ".4g"), _e(unit)])
    return ("<h3>Calibrated joint ranges</h3><p>The readings of each joint over the "
            "measurements fitted. Outside them the model extrapolates; <code>probcal "
            "evaluate</code> names the poses beyond them.</p>"
            + _table(["joint", "min", "max", "unit"], rows, ["name", "", "", ""]))


def _parameters_section(data, figures) -> str:
    p = data.parameters
    has_pd = "prior_dominated" in p
    has_truth = "truth" in p
    k = std_factor(data.fit)
    header = ["parameter", "unit", "nominal", "estimate", "change", "std"] + \
        (["std × s0"] if k != 1.0 else []) + ["identifiable"]
    classes = ["name", "name", "", "", "", ""] + ([""] if k != 1.0 else []) + ["name"]
    if has_pd:
        header.append("prior-dominated")
        classes.append("name")
    if has_truth:
        header += ["truth", "estimate − truth", "error / std"]
        classes += ["", "", ""]
    rows, rcls = [], []
    group = None
    for _, r in p.iterrows():
        if r["group"] != group:
            group = r["group"]
            rows.append({"dh": "Denavit-Hartenberg parameters",
                         "deflection": "Joint deflection under the tool's weight "
                                       "(deflection.yaml)"}.get(
                group, "Nuisance frames (trackers, markers, force/torque sensor)"))
            rcls.append("")
        row = [_e(r["name"]), _e(r["unit"]), _num(r["nominal"]), _num(r["estimate"]),
               _num(r["change"], ".4g"), _num(r["std"], ".3g")] + \
            ([_num(k * r["std"], ".3g")] if k != 1.0 else []) + [STATUS[r["status"]]]
        if has_pd:
            v = r["prior_dominated"]
            row.append("" if v is None or (isinstance(v, float) and math.isnan(v))
                       else ("yes" if bool(v) else "no"))
        if has_truth:
            z = r["z"]
            zcell = _num(z, "+.2f")
            row += [_num(r["truth"]), _num(r["error"], ".3g"),
                    (zcell, "flag") if np.isfinite(z) and abs(z) > 2 else zcell]
        rows.append(row)
        rcls.append("" if r["status"] == "estimated" else "held")
    body = _table(header, rows, classes, rcls)
    out = ['<section id="parameters"><h2>Parameters</h2>',
           f"<p>In the result's units ({_e(data.units.length)}, {_e(data.units.angle)}). "
           "Change is estimate − nominal; std is the standard deviation from the marginal "
           "covariance (parameters.csv). A parameter the data cannot determine is held at "
           "its nominal value and has no standard deviation (see Identifiability)."
           + (f" The fit's chi-square rejects the stated noise (s0 = √(χ²/dof) = {k:.3g}), so "
              "std × s0 is the uncertainty the residuals support; the figure's bars use it "
              "(evaluate, predict and compare scale by s0 always)." if k != 1.0 else "")
           + "</p>", body,
           _figure(figure_by_name(figures, "parameter_changes"))
           or "<p>No DH parameter was estimated (the model holds them all), so there is "
              "no figure of changes.</p>", "</section>"]
    return "".join(out)


def _residuals_section(data, figures) -> str:
    out = ['<section id="residuals"><h2>Residuals before and after calibration</h2>']
    if data.residuals is None:
        out.append("<p>The result folder has no residuals.csv.</p></section>")
        return "".join(out)
    if data.has_before:
        out.append(
            "<p><b>Before</b> is the solver's starting point, recomputed from the dataset: "
            "the nominal arm with the nuisance frames (trackers, markers, circles, force "
            "sensor, torque offsets) registered to it by the classical closed forms, in "
            "the same factor graph as the calibration (same held parameters and robust "
            "kernel); its χ² per method is the table's 'χ² before'"
            + (", both whitened with the fit's rescaled noise (noise_scale), as 'after' is"
               if data.fit.get("noise_scale") else "")
            + ". <b>After</b> is residuals.csv, at the estimate.</p>")
    else:
        out.append("<p>After calibration only (residuals.csv); give the dataset "
                   "(<code>--dataset</code>) to see residuals before calibration.</p>")
    if data.fit.get("robust"):
        out.append(f"<p>With the {_e(data.fit['robust'])} kernel the residuals are the "
                   "kernel-scaled ones the solver minimised (their square is twice the "
                   "robust cost of the measurement): a large residual is shrunk, so outliers "
                   "look smaller here than they are. Fit without <code>--robust</code> to "
                   "see them at full size.</p>")
    if (data.residuals["method"] == "cpa").any():
        out.append("<p>CPA: the <i>circle</i> rows are each point's offset from its sweep's "
                   "fitted circle; a circle is fitted to every sweep already at the start, so "
                   "these change little. The model error is carried by the <i>axis</i> ties "
                   "below.</p>")
    out.append(_ties_table(data))
    for name in ("residual_histograms", "residuals_per_measurement", "position_errors"):
        out.append(_figure(figure_by_name(figures, name)))
    out.append("</section>")
    return "".join(out)


def _ties_table(data) -> str:
    """Per-batch ties (CPA: a circle's axis on the model's joint axis), before and after."""
    from probcal.report.figures import TIE_KINDS

    r = data.residuals
    ties = r[r["kind"].isin(TIE_KINDS)]
    if ties.empty:
        return ""
    cols = ["before", "after"] if data.has_before else ["after"]
    g = ties.assign(**{c: ties[c].to_numpy(float) ** 2 for c in cols}).groupby(
        ["method", "batch", "kind"], sort=False)[cols].sum() ** 0.5
    rows = [[_e(m), _e(b), _e(k)] + [_num(v[c], ".3g") for c in cols]
            for (m, b, k), v in g.iterrows()]
    return ("<p>Axis ties, one per sweep: the whitened distance between the circle's axis "
            "and the model's joint axis. Their sigmas are tiny (a near-constraint), so after "
            "calibration they are close to zero rather than of size 1.</p>"
            + _table(["method", "sweep", "kind"] + [f"|whitened| {c}" for c in cols], rows,
                     ["name", "name", "name"] + [""] * len(cols)))


def _identifiability_section(data, figures) -> str:
    fit = data.fit
    held = fit.get("held") or {}
    out = ['<section id="identifiability"><h2>Identifiability</h2>']
    p = data.parameters
    dh = p[p["group"] == "dh"]
    n = dh["status"].value_counts()
    n_held = int(n.get("held", 0))
    by_model = held_by_the_model(held, dh.loc[dh["status"] == "held", "name"])
    text = (f"<p>{int(n.get('estimated', 0))} of {len(dh)} DH parameters are identified "
            f"(estimated, with a standard deviation)")
    if by_model:
        text += (f"; {by_model} {'is' if by_model == 1 else 'are'} held at nominal by the "
                 f"model chosen")
    if n_held - by_model or not by_model:
        text += (f"; {n_held - by_model} {'is' if n_held - by_model == 1 else 'are'} held at "
                 f"their nominal values because the data cannot tell them apart from the "
                 f"nuisance frames or from parameters already estimated")
    out.append(text)
    if n.get("combined", 0):
        out.append(f"; {int(n['combined'])} are estimated only in combination with a held "
                   "parameter whose effect they absorb (e.g. d between parallel axes), so "
                   "they are not identifiable on their own and have no standard deviation")
    out.append(".</p>")
    if held:
        out.append(_table(["parameter", "why"],
                          [[_e(k), _e(v)] for k, v in held.items()], ["name", "text"]))
    elif not dh["identifiable"].all():
        names = ", ".join(dh.loc[~dh["identifiable"], "name"])
        out.append(f"<p>Not identifiable: {_e(names)} (fit.yaml gives no reasons).</p>")
    else:
        out.append("<p>No parameter is held.</p>")
    pairs = data.strong_pairs()
    if len(pairs):
        out.append("<p>Strongly correlated estimates (|r| &ge; 0.99): the data fix each "
                   "pair's combination far better than either, so a large change of one of "
                   "them (in the parameter table or the figure of changes) is a trade within "
                   "the pair, not a correction of the arm on its own.</p>")
        out.append(_table(["parameter", "trades with", "r"],
                          [[_e(r.parameter), _e(r.other), _correlation(r.r)]
                           for r in pairs.itertuples()], ["name", "name", ""]))
    if "prior_dominated" in p:
        dom = p.loc[p["prior_dominated"].fillna(False).astype(bool), "name"].tolist()
        out.append("<p>Prior-dominated (the DH prior, not the data, sets more than half "
                   f"the variance): {_e(', '.join(dom)) if dom else 'none'}.</p>")
    fig = figure_by_name(figures, "singular_values")
    if fig is not None:
        out.append(_figure(fig))
    else:
        out.append("<p class=\"meta\">fit.yaml lists no singular values.</p>")
    out.append("</section>")
    return "".join(out)


def _correlation_section(data, figures) -> str:
    out = ['<section id="correlation"><h2>Correlation of the estimates</h2>']
    c = data.correlation
    if c is None:
        out.append("<p>The result folder has no covariance.csv.</p></section>")
        return "".join(out)
    vals = c.to_numpy(float)
    iu = np.triu_indices(len(c), 1)
    if len(iu[0]):
        off = np.abs(vals[iu])
        k = int(np.nanargmax(off))
        i, j = iu[0][k], iu[1][k]
        out.append(f"<p>Strongest correlation: {_e(c.index[i])} with {_e(c.columns[j])}, "
                   f"{_correlation(vals[i, j])}. {_pairs(int(np.sum(off > 0.9)))} "
                   f"{'exceeds' if int(np.sum(off > 0.9)) == 1 else 'exceed'} 0.9 in "
                   "magnitude.</p>")
    out.append(_figure(figure_by_name(figures, "correlation")))
    out.append("</section>")
    return "".join(out)


def _truth_section(data, figures) -> str:
    if data.truth is None:
        return ""
    t = data.truth
    out = ['<section id="truth"><h2>Errors against truth (synthetic data)</h2>']
    if "nees" in t:
        text, cls = _nees_verdict(t["p_value"])
        out.append(f"<p>{t['within_2sigma']} of {t['n']} estimated "
                   f"{t.get('what', 'DH parameters')} lie within "
                   f"2σ of the truth (about 95 % expected). Normalized estimation error "
                   f"squared eᵀC⁻¹e = {t['nees']:.2f} on {t['dof']} parameters, "
                   f"{_p(t['p_value'])}: <b class=\"{cls}\">{_e(text)}</b> (the "
                   "covariance is tested here, not just the fit).</p>")
    p = data.parameters
    held = p[(p["group"] == "dh") & (p["status"] == "held") & p["truth"].notna()]
    if len(held):
        out.append("<p>Held parameters (truth − nominal, invisible to this data): " + ", ".join(
            f"{_e(r['name'])} {(r['truth'] - r['nominal']):+.3g} {_e(r['unit'])}"
            for _, r in held.iterrows()) + ".</p>")
    out.append("<p>Only identified DH parameters are compared. Held parameters are fixed at "
               "nominal where the truth differs; the estimated frames, and the DH parameters "
               "marked 'combined' in the table, absorb that difference, so their estimate − "
               "truth is not noise and is not tested.</p>")
    out.append(_figure(figure_by_name(figures, "truth_errors")))
    out.append("</section>")
    return "".join(out)


def render(data, figures) -> str:
    """The whole page as a string."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        v = version("probcal")
    except PackageNotFoundError:
        v = "(not installed)"
    return _page(data, figures, v)


def _page(data, figures, version) -> str:
    now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    methods = " + ".join(data.methods) if data.methods else "unknown"
    meta = [f"result <code>{_e(data.result_path)}</code>"]
    if data.dataset_path is not None:
        meta.append(f"dataset <code>{_e(data.dataset_path)}</code>")
    meta += [f"methods {_e(methods)}", f"units {_e(data.units.length)}, {_e(data.units.angle)}"]
    nav = "".join(f'<a href="#{k}">{_e(v)}</a>' for k, v in SECTIONS
                  if (k != "truth" or data.truth is not None) and
                  (k != "choices" or any(data.fit.get(c) for c in CHOICE_KEYS)))
    notes = "".join(f"<p>{_e(n)}</p>" for n in data.notes)
    body = [
        f"<header><h1>Calibration report: {_e(data.arm_name)}</h1>",
        f'<div class="meta">{" · ".join(meta)}</div>',
        f"<nav>{nav}</nav></header>",
        _cards(data),
        f'<div class="notes">{notes}</div>' if notes else "",
        _fit_section(data, figures),
        _choices_section(data),
        _parameters_section(data, figures),
        _residuals_section(data, figures),
        _identifiability_section(data, figures),
        _correlation_section(data, figures),
        _truth_section(data, figures),
        f"<footer>probcal {_e(version)} · generated {now} · figures: lengths in mm, "
        "angles in degrees</footer>",
    ]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>probcal report: {_e(data.arm_name)}</title><style>{CSS}</style>"
            f"<script>{SCRIPT}</script></head>\n<body><main>\n" + "\n".join(body)
            + "\n</main></body></html>\n")


def _p(v) -> str:
    """'p = 0.204', or 'p < 1e-300' for a p-value that underflowed to 0."""
    if v is not None and not (isinstance(v, float) and math.isnan(v)) and float(v) == 0.0:
        return "p &lt; 1e-300"
    return f"p = {_num(v, '.3g')}"


def _correlation(r: float) -> str:
    """A correlation to 3 decimals, or to the digits that keep it off +-1 when it rounds
    there (-0.99996, not -1.000)."""
    if not np.isfinite(r):
        return ""
    for digits in range(3, 9):
        text = f"{r:+.{digits}f}"
        if abs(float(text)) < 1.0 or abs(r) == 1.0:
            return text
    return f"{r:+.8f}"


def _pairs(n: int) -> str:
    return "1 pair" if n == 1 else f"{n} pairs"
