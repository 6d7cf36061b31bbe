"""Fused methods: a method whose stated noise is too small is scaled to its residuals
(probcal.reweight), consistent ones never; the summary and the report say so."""
import pandas as pd
import pytest
from scipy import stats

from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.cli import main
from probcal.dataset import load, write, write_yaml_atomic, read_yaml
from probcal.reweight import noise_scales
from probcal.simulate import simulate


def test_noise_scales_only_for_chi_square_too_large():
    n = 400
    ok = stats.chi2.ppf(0.5, n)
    assert noise_scales({"cpa": ok, "open-loop": 0.2 * n}, {"cpa": n, "open-loop": n}) == {}
    out = noise_scales({"cpa": 25.0 * n, "open-loop": ok}, {"cpa": n, "open-loop": n})
    assert out == {"cpa": pytest.approx(5.0)}


@pytest.fixture(scope="module")
def understated(tmp_path_factory):
    """Ideal open loop + CPA on the puma, with circles.csv's noise stated 5 times too small."""
    root = tmp_path_factory.mktemp("reweight")
    ds = simulate(builtin_arm("puma560"), ["open-loop", "cpa"], "ideal", 2, poses=60,
                  cpa_points=20)
    write(ds, root / "D")
    s = read_yaml(root / "D" / "sensors.yaml")
    s["circles"]["position_sigma"] /= 5.0
    write_yaml_atomic(root / "D" / "sensors.yaml", s)
    return root


def test_understated_method_is_scaled_and_the_fit_is_consistent_again(understated):
    res = calibrate(load(understated / "D"))
    scale = res.fit["noise_scale"]
    # the honest open loop may keep a factor within its sampling spread (1 / sqrt(2 r) ~
    # 0.06 at its redundancy of ~160): flagged in the first round by CPA's pull, it ends at
    # chi2 / r = 1 (x1.02 on this seed)
    assert set(scale) <= {"cpa", "open-loop"} and 4.0 < scale["cpa"] < 6.0, scale
    assert scale.get("open-loop", 1.0) < 1.05, scale
    assert 0.001 < res.fit["p_value"] < 0.999
    plain = calibrate(load(understated / "D"), reweight=False)
    assert "noise_scale" not in plain.fit and plain.fit["p_value"] < 1e-3
    # consistent data are never reweighted
    clean = simulate(builtin_arm("puma560"), ["open-loop", "cpa"], "ideal", 2, poses=60,
                     cpa_points=20)
    assert "noise_scale" not in calibrate(clean).fit


def test_summary_and_report_name_the_scaled_noise(understated, capsys):
    R = understated / "R"
    assert main(["calibrate", str(understated / "D"), "--out", str(R)]) == 0
    out = capsys.readouterr().out
    assert "stated noise scaled where the residuals were inconsistent with it: cpa x" in out
    assert "consistent with the scaled noise" in out
    assert main(["report", str(R), "--out", str(understated / "r.html"), "--quiet"]) == 0
    html = (understated / "r.html").read_text(encoding="utf-8")
    assert "scaled the stated noise of each method" in html and "cpa ×" in html
    assert "consistent with the scaled noise" in html
    assert main(["calibrate", str(understated / "D"), "--out", str(understated / "R2"),
                 "--no-reweight"]) == 0
    out = capsys.readouterr().out
    assert "INCONSISTENT with the stated noise" in out and "noise scaled" not in out


def test_understated_joint_noise_settles_the_open_loop_factor(tmp_path):
    """Open loop whose joint readings dominate its whitening, their sigma stated 4x too
    small: the factor scales the joint part too, so it settles (before, scaling only the
    tracker's sigma left the chi-square unchanged and the factor grew every round)."""
    ds = simulate(builtin_arm("puma560"), ["open-loop", "jmm"], "ideal", 3, poses=80,
                  jmm_repeats=4, sigmas={"poses": {"position_sigma": 2e-6},
                                         "joints": {"sigma": 1e-3}})
    write(ds, tmp_path / "D")
    s = read_yaml(tmp_path / "D" / "sensors.yaml")
    s["joints"]["sigma"] /= 4.0
    write_yaml_atomic(tmp_path / "D" / "sensors.yaml", s)
    res = calibrate(load(tmp_path / "D"))
    assert 3.0 < res.fit["noise_scale"]["open-loop"] < 5.0, res.fit["noise_scale"]
    assert res.fit["reweight_rounds"] < 8 and 0.001 < res.fit["p_value"] < 0.999


def test_a_round_started_from_the_last_solution_reaches_the_cold_solution(understated):
    """The rounds start LM from the previous round's solution (probcal.solve start_values):
    the same estimate and covariance as a solve of the scaled graph from the initial
    values, in fewer iterations."""
    from probcal.problem import initial_values, measurements
    from probcal.reweight import scale_noise
    from probcal.solve import solve

    ds = load(understated / "D")
    meas = measurements(ds, None)
    init = initial_values(ds, meas)
    first = solve(meas, init)
    scaled = scale_noise(meas, {"cpa": 5.0})
    cold = solve(scaled, init)
    warm = solve(scaled, init, start_values=first.values)
    a, b = cold.parameters, warm.parameters
    assert (a["name"] == b["name"]).all()
    est = a["identifiable"].to_numpy(bool)
    diff = (a["estimate"] - b["estimate"]).abs()[est] / a["std"][est]
    assert diff.max() < 1e-3, diff.max()
    assert ((b["std"] / a["std"])[est] - 1).abs().max() < 1e-4
    assert warm.fit["iterations"] < cold.fit["iterations"]
    assert warm.fit["chi2_measurements_before"] == cold.fit["chi2_measurements_before"]


def test_iterations_and_time_count_every_reweighting_round(understated, capsys):
    """fit.yaml iterations and the summary covered only the last round (an outside check
    saw '1 iterations, 11.8 s (optimize 0.28 s)'); now every round's iterations are
    counted and the rounds' time is its own phase."""
    res = calibrate(load(understated / "D"))
    rounds, secs = res.fit["reweight_rounds"], res.fit["seconds"]
    assert rounds >= 1 and 0 < secs["reweighting"] < secs["total"]
    plain = calibrate(load(understated / "D"), reweight=False)
    assert res.fit["iterations"] > plain.fit["iterations"]
    from probcal.summary import summary_text
    text = summary_text(res)
    assert f"{rounds} reweighting rounds" in text and "the last solve: optimize" in text
    assert "first solve" in text


def test_each_methods_redundancy_is_its_share_of_the_hat_matrix(monkeypatch):
    """Fused open loop + CPA + JMM (sarcos5, ideal, small): each method's redundancy
    (probcal.solve.redundancy_per_method: rows less its latents less trace(Sigma Lambda_m),
    latents eliminated by GTSAM) equals, to 1e-7, its rows less the hat matrix's diagonal
    over them from a dense QR of the whole whitened Jacobian (less the JMM latents profiled
    inside its factor); fused, it is below dof_per_method (which does not share out the
    parameters), and the reweighting divides by it."""
    import gtsam
    import numpy as np
    import probcal.solve as S
    seen = []
    table = S.residual_table

    def capture(problem, values):
        seen.append((problem, values))
        return table(problem, values)
    monkeypatch.setattr(S, "residual_table", capture)
    ds = simulate(builtin_arm("sarcos5"), ["open-loop", "cpa", "jmm"], "ideal", 4, poses=40,
                  cpa_points=10, jmm_repeats=4)
    fit = calibrate(ds).fit
    problem, values = seen[-1]
    red = S.redundancy_per_method(problem, values)
    assert red == pytest.approx(fit["redundancy_per_method"], abs=1e-9)
    lin = problem.graph.linearize(values)
    order = gtsam.Ordering()
    for k in problem.dims:
        order.push_back(k)
    A, _ = lin.jacobian(order)
    Q, _ = np.linalg.qr(A)
    hat = np.sum(Q * Q, axis=1)
    start, brute = 0, {}
    for i in range(lin.size()):
        n = lin.at(i).rows()
        info = next((f for f in problem.factors if f.index == i), None)
        if info is not None:
            brute[info.method] = brute.get(info.method, 0.0) + n - float(hat[start:start + n].sum()) \
                - (info.latent * len(info.ids) if info.profiled else 0)
        start += n
    assert red == pytest.approx(brute, abs=1e-7)
    for m in red:
        assert red[m] < fit["dof_per_method"][m]
    # the methods' shares are most of the fit's dof (the priors take the rest)
    assert 0.95 * fit["dof"] < sum(red.values()) <= fit["dof"] + 1e-6


def test_reweighting_rounds_keep_the_parameters_of_the_solve_they_start_from():
    """puma560, all three methods with the 1993 sensors, j2 deflecting: the scaled rounds
    estimate the first solve's parameters (identifiability judged again under the new
    weights freed another, whose start value did not fit: a ValueError traceback)."""
    ds = simulate(builtin_arm("puma560"), ["open-loop", "cpa", "jmm"], "sarcos1993", 1,
                  poses=60)
    res = calibrate(ds, deflection=["j2"])
    assert res.fit["noise_scale"] and res.fit["reweight_rounds"] >= 1
    first = calibrate(ds, deflection=["j2"], reweight=False)
    assert (res.identifiability.free == first.identifiability.free).all()


def test_reweighting_keeps_the_parameters_that_absorb_a_held_one():
    """puma560, open loop and CPA, seed 3: j3.d is held (j2 and j3 0.02 deg off parallel)
    and j2.d absorbs it. The reweighting rounds hold the first solve's held parameters by
    request, so their identifiability saw no held column to absorb: j2.d lost 'combined'
    and got a std of 0.042 mm for an estimate 0.33 mm off the truth (7.7 sigma, NEES 866
    on 17 dof: one seed of 100 made a Monte Carlo table inconsistent)."""
    ds = simulate(builtin_arm("puma560"), ["open-loop", "cpa"], "ideal", 3, poses=100)
    r = calibrate(ds)
    assert r.fit.get("noise_scale")                    # the rounds ran
    assert "j2.d" in r.fit["combined"] and "j3.d" in r.fit["held"]
    p = r.parameters.set_index("name")
    assert not p.loc["j2.d", "identifiable"] and pd.isna(p.loc["j2.d", "std"])
    assert "j2.d" not in r.covariance.index
