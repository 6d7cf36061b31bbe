"""probcal report: the numbers behind the page, the page itself, PNGs and errors."""
from __future__ import annotations

import base64
import re
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from probcal.cli import main
from probcal.dataset import load, read_yaml, write_yaml_atomic
from probcal.report import collect
from probcal.report import figures as F


def _simulate_and_calibrate(root, *args):
    data, result = root / "D", root / "R"
    assert main(["simulate", *args, "--out", str(data)]) == 0
    assert main(["calibrate", str(data), "--out", str(result), "--quiet"]) == 0
    return data, result


@pytest.fixture(scope="module")
def sarcos(tmp_path_factory):
    """sarcos5, all three methods, metres and degrees, with truth."""
    return _simulate_and_calibrate(
        tmp_path_factory.mktemp("sarcos"), "--arm", "sarcos5", "--methods",
        "open-loop,cpa,jmm", "--profile", "ideal", "--seed", "3", "--poses", "40",
        "--cpa-points", "12")


@pytest.fixture(scope="module")
def puma_mm(tmp_path_factory):
    """puma560 open loop in mm and degrees (parallel axes: held and combined parameters)."""
    return _simulate_and_calibrate(
        tmp_path_factory.mktemp("puma"), "--arm", "puma560", "--methods", "open-loop",
        "--profile", "ideal", "--seed", "5", "--poses", "40", "--units", "mm,deg")


@pytest.fixture(scope="module")
def puma_flange(tmp_path_factory):
    """puma560 open loop, two markers, fitted as the TIAGo user path's kind of fit: the
    flange rung (warm-started from the full model) with another joint sigma than
    sensors.yaml's (both once made the report's 'before' disagree with fit.yaml's)."""
    root = tmp_path_factory.mktemp("flange")
    data, result = root / "D", root / "R"
    assert main(["simulate", "--arm", "puma560", "--methods", "open-loop", "--seed", "6",
                 "--poses", "40", "--markers", "2", "--out", str(data)]) == 0
    assert main(["calibrate", str(data), "--out", str(result), "--quiet", "--model",
                 "flange", "--joint-sigma", "0.5mrad"]) == 0
    return data, result


@pytest.fixture(scope="module")
def sarcos_no_span(tmp_path_factory):
    """sarcos5 JMM calibrated with --no-wrench-span (the report rebuilt the seed's span
    model: a mismatch note, and with --robust an error)."""
    root = tmp_path_factory.mktemp("nospan")
    data, result = root / "D", root / "R"
    assert main(["simulate", "--arm", "sarcos5", "--methods", "jmm", "--seed", "1",
                 "--jmm-repeats", "4", "--out", str(data)]) == 0
    assert main(["calibrate", str(data), "--out", str(result), "--quiet",
                 "--no-wrench-span"]) == 0
    return data, result


@pytest.mark.parametrize("case", ["sarcos", "puma_mm", "puma_flange", "sarcos_no_span"])
def test_before_and_after_reproduce_fit_yaml(case, request):
    D, R = request.getfixturevalue(case)
    data = collect(R, D)
    fit = read_yaml(R / "fit.yaml")
    assert data.notes == []
    r = data.residuals
    for method in fit["methods"]:
        sel = r[r["method"] == method]
        np.testing.assert_allclose((sel["before"] ** 2).sum(),
                                   fit["chi2_measurements_before"][method], rtol=1e-8)
        np.testing.assert_allclose((sel["after"] ** 2).sum(),
                                   fit["chi2_measurements_after"][method], rtol=1e-8)
    # position errors and fit.yaml's RMS, both in the result's length unit
    pos = data.position_errors
    if "open-loop" not in fit["methods"]:
        assert pos is None
        return
    np.testing.assert_allclose(np.sqrt(np.mean(pos["before"] ** 2)),
                               fit["position_rms_before"]["open-loop"], rtol=1e-8)
    np.testing.assert_allclose(np.sqrt(np.mean(pos["after"] ** 2)),
                               fit["position_rms_after"]["open-loop"], rtol=1e-8)
    assert len(pos) == len(load(D).poses)


@pytest.mark.parametrize("case", ["sarcos", "puma_mm"])
def test_parameter_table_and_truth(case, request):
    D, R = request.getfixturevalue(case)
    data = collect(R, D)
    p = data.parameters
    raw = pd.read_csv(R / "parameters.csv")
    assert list(p["name"]) == list(raw["name"])
    np.testing.assert_array_equal(p["estimate"], raw["estimate"])
    ang = p["kind"] == "angle"
    np.testing.assert_allclose(p.loc[~ang, "change"], (raw["estimate"] - raw["nominal"])[~ang])
    held = p["status"] == "held"
    assert held.any()
    assert (p.loc[held, "estimate"] == p.loc[held, "nominal"]).all()
    assert p.loc[p["status"] != "estimated", "std"].isna().all()
    assert p.loc[p["status"] == "estimated", "std"].gt(0).all()
    # truth, independently: the dataset's truth arm in the result's units
    ds = load(D)
    u = data.units
    truth = {n: v / u.scale(k) for n, v, k in
             zip(ds.truth_arm.param_names, ds.truth_arm.params, ds.truth_arm.param_kinds)}
    dh = p[p["group"] == "dh"]
    np.testing.assert_allclose(dh["truth"], [truth[n] for n in dh["name"]], rtol=1e-12)
    est = dh[dh["status"] == "estimated"]
    np.testing.assert_allclose(est["error"], est["estimate"] - est["truth"], atol=1e-12)
    np.testing.assert_allclose(est["z"], est["error"] / est["std"])
    cov = pd.read_csv(R / "covariance.csv", index_col=0)
    C = cov.loc[est["name"], est["name"]].to_numpy()
    e = est["error"].to_numpy()
    assert data.truth["nees"] == pytest.approx(float(e @ np.linalg.solve(C, e)), rel=1e-6)
    assert data.truth["dof"] == len(est)
    assert data.truth["within_2sigma"] == int((est["z"].abs() <= 2).sum())


def test_combined_parameters_are_marked(puma_mm):
    """puma560's parallel axes: a d estimated only together with a held d."""
    D, R = puma_mm
    p = collect(R).parameters
    fit = read_yaml(R / "fit.yaml")
    combined = p[p["status"] == "combined"]
    assert len(combined)
    for name in combined["name"]:
        assert "in combination" in fit["held"][name]


def test_correlation_from_covariance(sarcos):
    D, R = sarcos
    data = collect(R)
    cov = pd.read_csv(R / "covariance.csv", index_col=0).to_numpy()
    sd = np.sqrt(np.diag(cov))
    c = data.correlation.to_numpy()
    np.testing.assert_allclose(c, cov / np.outer(sd, sd), atol=1e-12)
    np.testing.assert_allclose(np.diag(c), 1.0)
    np.testing.assert_allclose(c, c.T, atol=1e-12)


def test_strongly_correlated_pairs_are_named(sarcos):
    """A pair with |r| >= 0.99 (on TIAGo a joint offset against the tracker's yaw, r =
    -0.99996, whose 'significant' change is a trade between the two) is listed, strongest
    first, in the data and on the page; none below the threshold."""
    from probcal.report.html import _identifiability_section
    D, R = sarcos
    data = collect(R)
    assert data.strong_pairs().empty              # this fit has no such pair
    names = list(data.correlation.index)[:3]
    c = pd.DataFrame(np.eye(3), index=names, columns=names)
    c.iloc[0, 2] = c.iloc[2, 0] = -0.9995
    c.iloc[0, 1] = c.iloc[1, 0] = 0.995
    data.correlation = c
    pairs = data.strong_pairs()
    assert list(zip(pairs["parameter"], pairs["other"])) == [(names[0], names[2]),
                                                              (names[0], names[1])]
    assert data.strong_pairs(0.999)["r"].tolist() == [-0.9995]
    html = _identifiability_section(data, [])
    assert "Strongly correlated estimates" in html and "-0.9995" in html


def _imgs(html: str) -> dict:
    return {m.group(1): base64.b64decode(m.group(2)) for m in re.finditer(
        r'<figure id="fig-([a-z_]+)"><img src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)}


def test_cli_report_with_dataset(sarcos, tmp_path, capsys):
    D, R = sarcos
    out, png = tmp_path / "sub" / "report.html", tmp_path / "png"
    assert main(["report", str(R), "--dataset", str(D), "--out", str(out), "--png", str(png)]) == 0
    cap = capsys.readouterr()
    assert "probcal report: drawing figures" in cap.err          # progress on stderr
    assert f"wrote {out}" in cap.out
    html = out.read_text(encoding="utf-8")
    imgs = _imgs(html)
    assert html.count("<img ") == len(imgs)
    assert set(imgs) == {"chi_square", "parameter_changes", "residual_histograms",
                         "residuals_per_measurement", "position_errors", "correlation",
                         "truth_errors", "singular_values"}
    files = sorted(png.glob("*.png"))
    assert sorted(f.stem for f in files) == sorted(imgs)
    import matplotlib.image as mpimg
    for f in files:
        assert f.read_bytes() == imgs[f.stem]                      # the same figure
        a = mpimg.imread(f)
        w, h = re.search(rf'id="fig-{f.stem}"><img [^>]*width="(\d+)" height="(\d+)"',
                         html).groups()
        assert a.shape[:2] == (int(h), int(w))
        assert a[..., :3].std() > 0.02                             # not blank
    # self-contained: no external resources
    assert not re.search(r"(src|href)=\"(https?:|//)", html)
    assert "<link" not in html and "@import" not in html and "url(" not in html
    # content
    fit = read_yaml(R / "fit.yaml")
    assert f"{fit['chi2']:.2f} on {fit['dof']} degrees of freedom" in html
    for name in fit["held"]:
        assert name in html
    assert "Errors against truth" in html and "recomputed from the dataset" in html
    assert 'id="truth"' in html


def test_cli_report_without_dataset(sarcos, tmp_path, capsys):
    D, R = sarcos
    out = tmp_path / "report.html"
    assert main(["report", str(R), "--out", str(out), "--quiet"]) == 0
    html = out.read_text(encoding="utf-8")
    imgs = _imgs(html)
    assert "truth_errors" not in imgs and "position_errors" not in imgs
    assert {"residual_histograms", "correlation", "chi_square"} <= set(imgs)
    assert "--dataset" in html and 'id="truth"' not in html
    import shutil
    shutil.copytree(R, tmp_path / "R")          # a report inside: said, not refused
    assert main(["report", str(tmp_path / "R"), "--out", str(tmp_path / "R" / "r.html")]) == 0
    assert "is inside the probcal folder" in capsys.readouterr().err


def test_singular_values_when_fit_yaml_has_them(sarcos, tmp_path):
    D, R = sarcos
    R2 = tmp_path / "R"
    shutil.copytree(R, R2)
    fit = read_yaml(R2 / "fit.yaml")
    fit["singular_values"] = [3.0, 1.0, 0.5, 1e-3]
    write_yaml_atomic(R2 / "fit.yaml", fit)
    data = collect(R2)
    np.testing.assert_allclose(data.singular_values, [3.0, 1.0, 0.5, 1e-3])
    assert F.fig_singular_values(data) is not None
    fit.pop("singular_values")
    write_yaml_atomic(R2 / "fit.yaml", fit)
    assert F.fig_singular_values(collect(R2)) is None


def test_errors_are_one_line(sarcos, tmp_path, capsys):
    D, R = sarcos
    assert main(["report", str(tmp_path / "nope"), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("probcal: error: ") and "\n" not in err and "nope" in err
    # a dataset that is not the one calibrated
    D2 = tmp_path / "D2"
    shutil.copytree(D, D2)
    text = (D2 / "arm.yaml").read_text().replace("d: 0.43", "d: 0.44")
    (D2 / "arm.yaml").write_text(text)
    assert main(["report", str(R), "--dataset", str(D2), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("probcal: error: ") and "not the dataset that was calibrated" in err[-1]
    assert all(line.startswith("probcal report: ") for line in err[:-1])   # progress only
    assert not (tmp_path / "r.html").exists()


def test_no_matplotlib_at_import_and_no_global_state(sarcos):
    D, R = sarcos
    code = f"""
import sys
import probcal.cli, probcal.report, probcal.report.figures, probcal.report.html
import probcal.commands.report_cmd
assert 'matplotlib' not in sys.modules, 'matplotlib imported at import time'
import matplotlib
raw = lambda: dict(dict.items(matplotlib.rcParams))   # get_backend() would import pyplot
rc = raw()
from probcal.report import collect
from probcal.report import figures as F
data = collect({str(R)!r})
for fn in (F.fig_correlation, F.fig_residual_histograms):   # every figure uses F._figure
    png, w, h = F._png(fn(data))
    assert png.startswith(b'\\x89PNG') and w > 100 and h > 100
assert 'matplotlib.pyplot' not in sys.modules
assert raw() == rc
print('ok')
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_predictive_variance_is_reported_when_fit_yaml_has_it(puma_mm, tmp_path):
    D, _ = puma_mm
    R = tmp_path / "R"
    assert main(["calibrate", str(D), "--out", str(R), "--quiet", "--predictive-cv"]) == 0
    fit = read_yaml(R / "fit.yaml")
    k = fit["predictive_variance"]["factor"]
    assert main(["report", str(R), "--out", str(tmp_path / "r.html")]) == 0
    html = (tmp_path / "r.html").read_text(encoding="utf-8")
    assert "Predicting new poses" in html and f"k = {k:.3g}" in html
    assert "5-fold cross-validation over the poses (40 held-out positions)" in html
    # the calibrated joint ranges, in the file's units (the puma's poses.csv, as written)
    raw = pd.read_csv(D / "poses.csv")
    j = read_yaml(D / "arm.yaml")["joints"][2]["name"]
    assert "Calibrated joint ranges" in html
    assert f"<td>{raw[j].min():.4g}</td><td>{raw[j].max():.4g}</td>" in html


def test_a_robust_fit_is_not_called_consistent(sarcos, tmp_path, capsys):
    """With --robust, fit.yaml's chi2 is twice the robust cost: the summary and the report
    say it is no test of the noise, instead of a chi-square verdict."""
    D, _ = sarcos
    R = tmp_path / "R"
    assert main(["calibrate", str(D), "--out", str(R), "--robust", "cauchy"]) == 0
    text = capsys.readouterr().out
    assert "2 x robust cost" in text and "no chi-square test (the cauchy kernel" in text
    assert "consistent with" not in text and "INCONSISTENT" not in text
    out = tmp_path / "report.html"
    assert main(["report", str(R), "--dataset", str(D), "--out", str(out)]) == 0
    html = out.read_text(encoding="utf-8")
    assert "Twice the robust cost" in html and "no chi-square test" in html
    assert "consistent with the stated noise" not in html


def test_a_reweighted_fit_reproduces_its_before(tmp_path):
    """The shipped dataset's fused fit rescales CPA's and the open loop's noise; fit.yaml's
    'before' is at the stated noise, which the report's check now uses too (it compared
    the scaled one and said the result might come from other data)."""
    from pathlib import Path
    D = Path(__file__).parents[1] / "datasets" / "sarcos1993"
    R = tmp_path / "R"
    assert main(["calibrate", str(D), "--out", str(R), "--quiet"]) == 0
    fit = read_yaml(R / "fit.yaml")
    assert fit["noise_scale"]["cpa"] > 5
    data = collect(R, D)
    assert not [n for n in data.notes if "differs from fit.yaml" in n], data.notes
    # the residuals before are whitened as after, by the scaled noise: about the stated
    # chi-square over the scale squared (the joint-reading priors are not scaled)
    cpa = data.residuals[data.residuals["method"] == "cpa"]
    ratio = (cpa["before"] ** 2).sum() * fit["noise_scale"]["cpa"] ** 2 / \
        fit["chi2_measurements_before"]["cpa"]
    assert 0.8 < ratio < 1.25, ratio
    # ... and exactly the 'before' that the table and the CLI summary show (fit.yaml
    # chi2_measurements_before_scaled): figures, table and summary compare like with like
    scaled = fit["chi2_measurements_before_scaled"]
    for m, g in data.residuals.groupby("method"):
        assert (g["before"] ** 2).sum() == pytest.approx(scaled[m], rel=1e-6), m
    assert scaled["cpa"] < fit["chi2_measurements_before"]["cpa"] / 25
    out = tmp_path / "r.html"
    assert main(["report", str(R), "--dataset", str(D), "--out", str(out), "--quiet"]) == 0
    assert f"{scaled['cpa']:.4g}" in out.read_text(encoding="utf-8")


def test_one_large_change_does_not_flatten_the_others(puma_mm):
    """A bar 30 times a panel's typical one (a trade-off parameter) is written at the
    panel's edge, and the scale is that of the others; otherwise every bar is drawn."""
    D, R = puma_mm
    data = collect(R, D)
    fig = F.fig_parameter_changes(data)
    assert not any("off the scale" in ax.get_xlabel() for ax in fig.axes)
    p = data.parameters
    lengths = p.index[(p["group"] == "dh") & p["identifiable"] & (p["kind"] == "length")]
    others = (p.loc[lengths, "change"].abs() + 2 * p.loc[lengths, "std"]).max()
    p.loc[lengths[0], "change"] = 1e3 * others
    fig = F.fig_parameter_changes(data)
    ax = [a for a in fig.axes if "off the scale" in a.get_xlabel()]
    assert len(ax) == 1
    s, _ = F._display_scale(data, "length")
    lo, hi = ax[0].get_xlim()
    assert hi <= 1.2 * others * s and lo >= -1.2 * others * s     # the others' scale
    texts = [t.get_text() for t in ax[0].texts]
    assert texts == [f"{1e3 * others * s:.3g} ± {2 * p.loc[lengths[0], 'std'] * s:.2g}"]


def test_the_model_choice_is_in_the_report(tmp_path, puma_mm):
    """A fit whose model, joint sigma and deflection calibrate chose on held-out data shows
    what won and on what (the CLI's tables, and the validation error on a card); a plain
    fit has no such section."""
    data, valid, R = tmp_path / "D", tmp_path / "D-holdout", tmp_path / "R"
    assert main(["simulate", "--arm", "puma560", "--methods", "open-loop", "--seed", "7",
                 "--poses", "30", "--markers", "2", "--holdout", "20", "--out", str(data),
                 "--tool-deflection", "j2=0.02,0.002"]) == 0
    assert main(["calibrate", str(data), "--out", str(R), "--quiet", "--model", "auto",
                 "--validation", str(valid), "--joint-sigma", "auto", "--deflection",
                 "auto"]) == 0
    fit = read_yaml(R / "fit.yaml")
    out = tmp_path / "r.html"
    assert main(["report", str(R), "--out", str(out), "--quiet"]) == 0
    page = out.read_text(encoding="utf-8")
    assert '<section id="choices">' in page and 'href="#choices"' in page
    for heading in ("Joint-reading sigma", "Model ladder", "Joint deflection"):
        assert heading in page
    rmse = fit["validation"]["position_rmse"]
    assert f"{rmse:.4g}" in page and fit["model"]["label"] in page
    assert "chosen" in page and "added" in page
    plain = tmp_path / "plain.html"
    assert main(["report", str(puma_mm[1]), "--out", str(plain), "--quiet"]) == 0
    assert 'id="choices"' not in plain.read_text(encoding="utf-8")
    # the model alone chosen on validation (no fit.yaml validation entry): the card still
    # gives the chosen candidate's held-out error, not "cross-validation"
    R2 = tmp_path / "R2"
    assert main(["calibrate", str(data), "--out", str(R2), "--quiet", "--model", "auto",
                 "--validation", str(valid)]) == 0
    sel = read_yaml(R2 / "fit.yaml")["model_selection"]
    won = next(c for c in sel["candidates"] if c["chosen"])
    assert main(["report", str(R2), "--out", str(out), "--quiet"]) == 0
    page = out.read_text(encoding="utf-8")
    assert f"RMSE on the validation dataset {won['score_rmse']:.4g}" in page
    assert "cross-validation" not in page.split('id="choices"')[0]


def test_jmm_residuals_are_drawn_against_their_own_honest_spread(sarcos):
    """JMM's trial wrenches are latent: after the fit its honest whitened residuals have
    RMS sqrt(dof / rows), not 1, and the histogram's reference curve says so."""
    D, R = sarcos
    data = collect(R, D)
    fit = data.fit
    sd = F._honest_rms(fit, "jmm")
    assert sd == pytest.approx(np.sqrt(fit["redundancy_per_method"]["jmm"] /
                                       fit["rows_per_method"]["jmm"]))
    # fused, every method's residuals are shrunk by its share of the shared parameters
    # (its redundancy): the open loop's too, which has no latents of its own
    assert sd < 0.9 and F._honest_rms(fit, "open-loop") == pytest.approx(np.sqrt(
        fit["redundancy_per_method"]["open-loop"] / fit["rows_per_method"]["open-loop"]))
    assert F._honest_rms(fit, "open-loop") < 1.0
    fig = F.fig_residual_histograms(data)
    labels = [t.get_text() for ax in fig.axes if ax.get_legend() for t in
              ax.get_legend().get_texts()]
    assert f"N(0, {sd:.2f}²): dof / rows" in labels


def test_a_rejected_noise_scales_the_bars_and_the_model_held_are_counted(tmp_path, sarcos):
    """Stated noise five times too small: the chi-square rejects it, so the page's bars and
    a 'std × s0' column use the fit's s0, as evaluate, predict and compare do; the
    parameters the flange model held are not called undetermined by the data. A consistent
    fit's page is unscaled."""
    data, R = tmp_path / "D", tmp_path / "R"
    assert main(["simulate", "--arm", "puma560", "--methods", "open-loop", "--seed", "6",
                 "--poses", "40", "--markers", "2", "--profile", "ideal",
                 "--out", str(data)]) == 0
    sensors = read_yaml(data / "sensors.yaml")
    sensors["poses"]["position_sigma"] /= 5.0
    write_yaml_atomic(data / "sensors.yaml", sensors)
    assert main(["calibrate", str(data), "--out", str(R), "--quiet", "--model",
                 "flange"]) == 0
    d = collect(R, data)
    s0 = np.sqrt(d.fit["chi2"] / d.fit["dof"])
    assert d.fit["p_value"] < 1e-3 and F.std_factor(d.fit) == pytest.approx(s0) and s0 > 3
    fig = F.fig_parameter_changes(d)
    assert all(f"σ × s0 ({s0:.3g})" in ax.get_xlabel() for ax in fig.axes)
    out = tmp_path / "r.html"
    assert main(["report", str(R), "--out", str(out), "--quiet"]) == 0
    page = out.read_text(encoding="utf-8")
    assert '<th class="">std × s0</th>' in page and f"s0 = √(χ²/dof) = {s0:.3g}" in page
    row = d.parameters[d.parameters["status"] == "estimated"].iloc[0]
    assert f"<td>{s0 * row['std']:.3g}</td>" in page
    held = d.fit["held"]
    by_model = sum(1 for n in d.parameters.loc[d.parameters["status"] == "held", "name"]
                   if str(held.get(n, "")).startswith("held at nominal by the model"))
    assert by_model and f"{by_model} are held at nominal by the model chosen" in page
    # the ideal, consistent sarcos fit: nothing scaled
    fit = collect(sarcos[1], sarcos[0]).fit
    assert fit["p_value"] > 1e-3 and F.std_factor(fit) == 1.0


def test_page_numbers_read_right():
    """A rounded zero has no sign, a correlation that rounds to +-1 keeps the digits that
    say it is not, and a p-value that underflowed is 'below 1e-300', not 0."""
    from probcal.report import html as H
    assert H._num(-1e-9, ".3g") == "-1e-09" and H._num(-0.0) == "0"
    assert H._num(-0.0001, ".2f") == "0.00"
    assert H._correlation(-0.99996) == "-0.99996" and H._correlation(0.5) == "+0.500"
    assert H._correlation(1.0) == "+1.000" and H._correlation(float("nan")) == ""
    assert H._p(0.0) == "p &lt; 1e-300" and H._p(0.204) == "p = 0.204"
    assert H._pairs(1) == "1 pair"
