"""Model selection (probcal.selection), re-identification at the estimate
(probcal.calibration) and predicted position uncertainty (probcal.analysis.prediction)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
import yaml

from probcal import selection as sel
from probcal.analysis import prediction as pr
from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.cli import main
from probcal.dataset import write
from probcal.model.arm import Arm, Joint
from probcal.model.kinematics import forward, point_jacobian
from probcal.simulate import simulate
from probcal.summary import summary_text
from random_arms import marker_positions

DEG = np.pi / 180


def puma(poses, sigma, seed):
    return simulate(builtin_arm("puma560"), ["open-loop"], seed=seed, poses=poses,
                    sigmas={"poses": {"position_sigma": sigma}})


# --- the ladder --------------------------------------------------------------------------
def test_offset_mask_and_rung_holds():
    arm = Arm("t", (Joint("lift", "prismatic", alpha=0.0), Joint("j1", a=0.1, alpha=np.pi / 2),
                    Joint("j2", a=0.3, beta=0.0)))
    off = sel.offset_mask(arm)
    assert [n for n, f in zip(arm.param_names, off) if f] == ["lift.d", "j1.theta_offset",
                                                              "j2.theta_offset"]
    assert sel.rung_hold(arm, "frames").all()
    assert (sel.rung_hold(arm, "offsets") == ~off).all()
    assert sel.rung_hold(arm, "full") is None and sel.rung_hold(arm, "prior") is None
    with pytest.raises(Exception, match="unknown model"):
        sel.rung_hold(arm, "bogus")
    labels = [c.label(arm.units) for c in sel.candidates(tolerances=[(1e-3, 0.5 * DEG)])]
    assert labels == ["frames", "offsets", "flange", "full", "prior 0.001 m / 0.008727 rad"]


def test_pose_folds_deterministic_and_whole_poses():
    poses = pd.DataFrame({"pose": [5, 5, 3, 3, 9, 9, 1, 1, 7, 7, 2, 2], "marker": ["a", "b"] * 6})
    f = sel.pose_folds(poses, 3)
    assert (f == sel.pose_folds(poses.sample(frac=1, random_state=1).sort_index(), 3)).all()
    for pid, g in poses.groupby("pose"):
        assert len(set(f[g.index])) == 1                 # all markers of a pose together
    # sorted ids 1, 2, 3, 5, 7, 9 -> folds 0, 1, 2, 0, 1, 2
    assert dict(zip(poses["pose"], f)) == {1: 0, 2: 1, 3: 2, 5: 0, 7: 1, 9: 2}


def test_cv_picks_a_smaller_model_with_few_poses():
    """Few poses: cross-validation prefers registration or joint offsets to the full DH
    model (which the folds cannot even support); many poses: the full model."""
    for seed in (0, 1, 2):
        few = sel.select_model(puma(10, 5e-4, seed), rungs=("frames", "offsets", "full"))
        many = sel.select_model(puma(120, 5e-4, seed), rungs=("frames", "offsets", "full"))
        assert few.chosen.rung in ("frames", "offsets"), few.table
        assert many.chosen.rung == "full", many.table
        assert np.isfinite(many.table["score_rmse"]).all()
        assert many.table.loc[many.table.chosen, "score_rmse"].item() < 1.2e-3


def test_validation_selection_and_fit_yaml(tmp_path):
    # the same truth and frames (seed 4); validation: the poses after the first 60
    train, valid = puma(60, 3e-4, 4), puma(100, 3e-4, 4)
    assert np.allclose(train.truth_arm.params, valid.truth_arm.params)
    valid = replace(valid, poses=valid.poses[valid.poses["pose"] >= 60].reset_index(drop=True))
    write(train, tmp_path / "train")
    write(valid, tmp_path / "valid")
    assert main(["calibrate", str(tmp_path / "train"), "--out", str(tmp_path / "r"),
                 "--model", "auto", "--validation", str(tmp_path / "valid"),
                 "--prior", "0.0005,0.1", "--quiet"]) == 0
    fit = yaml.safe_load((tmp_path / "r" / "fit.yaml").read_text())
    ms = fit["model_selection"]
    assert ms["criterion"] == "validation" and ms["validation"].endswith("valid")
    assert [c["model"] for c in ms["candidates"]] == ["frames", "offsets", "flange", "full",
                                                      "prior 0.0005 m / 0.1 deg"]
    assert sum(c["chosen"] for c in ms["candidates"]) == 1
    chosen = next(c for c in ms["candidates"] if c["chosen"])
    assert chosen["score_rmse"] == min(c["score_rmse"] for c in ms["candidates"])
    assert fit["model"]["label"] == ms["chosen"]


def test_cli_model_rungs_and_folds(tmp_path, capsys):
    write(puma(30, 3e-4, 5), tmp_path / "d")
    assert main(["calibrate", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--model",
                 "auto", "--folds", "3"]) == 0
    cap = capsys.readouterr()
    out = cap.out
    assert "model selection: 3-fold cross-validation over poses" in out
    assert "<- chosen" in out and "CV RMSE" in out
    # progress of the search on stderr, one line as it starts
    assert cap.err == "probcal calibrate: choosing the model by 3-fold cross-validation ...\n"
    fit = yaml.safe_load((tmp_path / "r" / "fit.yaml").read_text())
    assert fit["model_selection"]["folds"] == 3
    assert main(["calibrate", str(tmp_path / "d"), "--out", str(tmp_path / "q"), "--model",
                 "auto", "--folds", "3", "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["calibrate", str(tmp_path / "d"), "--out", str(tmp_path / "f"), "--model",
                 "frames", "--quiet"]) == 0
    p = pd.read_csv(tmp_path / "f" / "parameters.csv")
    dh = p[~p["name"].str.startswith(("tracker.", "marker."))]
    assert not dh["identifiable"].any()
    assert np.allclose(dh["estimate"], dh["nominal"])
    assert main(["calibrate", str(tmp_path / "d"), "--out", str(tmp_path / "x"), "--folds",
                 "1", "--model", "auto"]) == 2
    assert "--folds must be between 2" in capsys.readouterr().err


def test_prior_rung_scales_the_tolerance_by_the_variance_factor():
    d = puma(40, 3e-4, 6)
    d = replace(d, sensors=replace(d.sensors, poses={**d.sensors.poses,
                                                     "position_sigma": 3e-5}))  # 10x too small
    full = sel.fit_candidate(d, sel.Candidate("full"))
    s0 = sel.variance_factor(full)
    assert 5 < s0 < 20
    res, _ = sel.calibrate_model(d, "prior", tolerance=(1e-3, 0.2 * DEG))
    assert res.fit["model"]["variance_factor"] == pytest.approx(s0)
    # the prior in the graph is tolerance / s0: a parameter only the prior determines
    # (the first joint's offset, absorbed by the tracker) has that std
    p = res.parameters.set_index("name")
    assert p.loc["j1.theta_offset", "std"] == pytest.approx(0.2 * DEG / s0, rel=1e-3)


# --- identifiability judged again at the estimate -------------------------------------
def lift_arm():
    """A prismatic lift followed by a parallel revolute axis (TIAGo's torso and arm_1)."""
    return Arm("lift", (
        Joint("lift", "prismatic", alpha=0.0, limits=(0.0, 0.4)),
        Joint("j1", a=0.12, alpha=np.pi / 2, limits=(-2.5, 2.5)),
        Joint("j2", d=0.02, alpha=-np.pi / 2, theta_offset=-np.pi / 2, limits=(-2, 2)),
        Joint("j3", d=0.3, alpha=np.pi / 2, limits=(-2.5, 2.5)),
        Joint("j4", a=0.02, alpha=-np.pi / 2, limits=(-2, 2)),
        Joint("j5", d=0.3, alpha=0.0, limits=(-2.5, 2.5))))


def test_reidentify_frees_the_tilt_direction_of_a_parallel_pair():
    """The nominal lift is exactly parallel to j1; the real one is tilted 15 mrad in a
    direction 1 rad away from the nominal DH x axis. At the nominal j1.theta_offset (the
    tilt's direction, with the tracker's yaw) is not determined; at the estimate it is."""
    nominal = lift_arm()
    p = nominal.params
    p[nominal.param_names.index("lift.alpha")] = 0.015
    p[nominal.param_names.index("j1.theta_offset")] = 1.0
    d = simulate(nominal.with_params(p), ["open-loop"], seed=3, poses=80,
                 sigmas={"poses": {"position_sigma": 1e-4}})
    d = replace(d, arm=nominal)
    once = calibrate(d, reidentify=False)
    twice = calibrate(d)
    assert "j1.theta_offset" in once.fit["held"]
    assert twice.fit["reidentified"] == ["j1.theta_offset"]
    assert "j1.theta_offset" not in twice.fit["held"]
    assert "re-identified solve" in summary_text(twice)      # its time is accounted for
    noise = np.sqrt(3) * 1e-4                               # RMS norm of the noise
    assert twice.fit["position_rms_after"]["open-loop"] < 1.05 * noise
    assert once.fit["position_rms_after"]["open-loop"] > 3 * noise
    assert 0.5 < twice.fit["chi2"] / twice.fit["dof"] < 1.5
    assert twice.fit["chi2_measurements_before"] == once.fit["chi2_measurements_before"]
    assert abs(abs(twice.arm.joints[0].alpha) - abs(d.truth_arm.joints[0].alpha)) < 2e-4


def test_reidentify_leaves_near_parallel_revolute_d_held():
    d = puma(150, 2e-4, 1)            # j2 and j3 parallel: j3.d stays held at the estimate
    r = calibrate(d)
    assert "reidentified" not in r.fit
    assert "j3.d" in r.fit["held"]


# --- predicted uncertainty ---------------------------------------------------------------
def truth_positions(d, q, marker="m1"):
    T = d.truth_frames.trackers[next(iter(d.truth_frames.trackers))] @ forward(d.truth_arm, q)
    return (T @ d.truth_frames.markers[marker])[:, :3, 3]


def test_parameter_jacobian_matches_the_analytic_point_jacobian():
    d = puma(40, 3e-4, 7)
    r = calibrate(d)
    tracker, marker = next(iter(r.trackers)), next(iter(r.markers))
    q = d.poses[d.arm.joint_names].to_numpy()[:6]
    p, J = pr.parameter_jacobian(r, q, tracker, marker)
    p0, Jdh = point_jacobian(r.arm, q, r.markers[marker][:3, 3])
    R = r.trackers[tracker][:3, :3]
    assert np.allclose(p, p0 @ R.T + r.trackers[tracker][:3, 3])
    names = list(r.covariance_all.index)
    assert set(r.covariance.index) <= set(names)
    for i, n in enumerate(r.arm.param_names):
        if n in names:
            assert np.allclose(J[:, :, names.index(n)], Jdh[:, :, i] @ R.T, atol=1e-6)
    mk = [names.index(f"marker.{marker}.{f}") for f in "xyz"]
    R0n = forward(r.arm, q)[:, :3, :3]
    assert np.allclose(J[:, :, mk], R @ R0n, atol=1e-6)


def test_noise_covariance_propagates_joint_noise():
    d = puma(30, 3e-4, 8)
    r = calibrate(d)
    tracker, marker = next(iter(r.trackers)), next(iter(r.markers))
    q = d.poses[d.arm.joint_names].to_numpy()[:4]
    sq = np.linspace(1e-3, 3e-3, 6)
    C = pr.noise_covariance(r, q, tracker, marker, 2e-4, sq)
    h = 1e-6
    Jq = np.stack([(marker_positions(r.arm, r.trackers[tracker], r.markers[marker], q + h * e)
                    - marker_positions(r.arm, r.trackers[tracker], r.markers[marker], q - h * e))
                   / (2 * h) for e in np.eye(6)], axis=2)
    ref = np.einsum("nik,k,njk->nij", Jq, sq ** 2, Jq) + (2e-4) ** 2 * np.eye(3)
    assert np.allclose(C, ref, rtol=1e-5, atol=1e-14)


def test_prediction_covariance_against_monte_carlo():
    """Re-calibrating under fresh noise: the spread of the predicted positions at new
    configurations and their errors against the truth match J Sigma J^T."""
    base = puma(40, 3e-4, 9)
    poses = base.poses
    q = poses[base.arm.joint_names].to_numpy()
    clean = truth_positions(base, q)
    rng = np.random.default_rng(123)
    q_new = np.column_stack([rng.uniform(lo, hi, 5) for lo, hi in base.arm.limits()])
    truth_new = truth_positions(base, q_new)
    new = pd.DataFrame(q_new, columns=base.arm.joint_names).assign(
        pose=np.arange(5), x=truth_new[:, 0], y=truth_new[:, 1], z=truth_new[:, 2],
        tracker=poses["tracker"].iloc[0], marker=poses["marker"].iloc[0])
    preds, covs = [], []
    for t in range(40):
        noisy = poses.copy()
        noisy[["x", "y", "z"]] = clean + rng.normal(scale=3e-4, size=clean.shape)
        r = calibrate(replace(base, poses=noisy))
        tab = pr.predict_positions(r, new)                      # parameter part only
        preds.append(tab[["x", "y", "z"]].to_numpy())
        covs.append(tab[[f"c{i}{j}" for i in range(3) for j in range(3)]].to_numpy()
                    .reshape(-1, 3, 3))
    preds, covs = np.array(preds), np.array(covs)               # (T, 5, 3), (T, 5, 3, 3)
    err = preds - truth_new
    nees = np.einsum("tni,tni->tn", err, np.linalg.solve(covs, err[..., None])[..., 0])
    assert 0.7 < nees.mean() / 3 < 1.4, nees.mean()
    spread = np.array([np.trace(np.cov(preds[:, k].T)) for k in range(5)])
    predicted = np.trace(covs.mean(axis=0), axis1=1, axis2=2)
    assert np.all((spread / predicted > 0.55) & (spread / predicted < 1.6)), spread / predicted
    # with the measurement noise added, held-out measurements are covered as chi-square(3)
    meas = new.copy()
    meas[["x", "y", "z"]] = truth_new + rng.normal(scale=3e-4, size=truth_new.shape)
    cov = pr.coverage(pr.predict_positions(r, meas, sensors=base.sensors))
    assert cov["n"] == 5 and set(cov["mahalanobis"]) == {1, 2, 3}


def test_coverage_of_exact_gaussian_errors():
    rng = np.random.default_rng(0)
    C = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.5], [0.0, 0.5, 1.0]]) * 1e-6
    e = rng.multivariate_normal(np.zeros(3), C, size=20000)
    t = pd.DataFrame({"ex": e[:, 0], "ey": e[:, 1], "ez": e[:, 2]})
    for i in range(3):
        for j in range(3):
            t[f"c{i}{j}"] = C[i, j]
    t["mahalanobis2"] = np.einsum("ni,ij,nj->n", e, np.linalg.inv(C), e)
    c = pr.coverage(t)
    for k in (1, 2, 3):
        assert abs(c["mahalanobis"][k] - pr.GAUSS_SHARE[k]) < 0.01
        for a in "xyz":
            assert abs(c["per_axis"][a][k] - pr.GAUSS_SHARE[k]) < 0.01
    assert pr.CHI2_3[1] == pytest.approx(3.5267, abs=1e-3)


def test_posture_groups():
    train = np.array([[0.0, 0.0], [1.0, 1.0]])
    q = np.array([[0.005, 0.0], [0.5, 0.5], [1.04, 0.0], [1.2, 0.5]])
    assert pr.posture_groups(train, q).tolist() == ["repeated", "new", "new", "out of range"]


def test_repeat_differences_recover_a_session_shift():
    rng = np.random.default_rng(3)
    train_q = rng.uniform(-1, 1, (6, 3))
    train_y = rng.normal(size=(6, 3))
    shift = np.array([1e-3, -2e-3, 0.5e-3])
    order = [4, 1, 5]                              # repeated postures, in another order
    q = np.vstack([train_q[order] + 0.004, [[3.0, 3.0, 3.0]]])    # + one new posture
    y = np.vstack([train_y[order] + shift, [[9.0, 9.0, 9.0]]])
    r = pr.repeat_differences(train_q, train_y, q, y)
    assert r["rows"].tolist() == [0, 1, 2] and r["train_rows"].tolist() == order
    assert np.allclose(r["shift"], shift)
    assert r["rms"] == pytest.approx(np.linalg.norm(shift))
    # the same matching rule as posture_groups
    assert (pr.posture_groups(train_q, q) == "repeated").nonzero()[0].tolist() == [0, 1, 2]
    none = pr.repeat_differences(train_q, train_y, q[3:], y[3:])
    assert len(none["rows"]) == 0 and np.isnan(none["rms"]) and np.isnan(none["shift"]).all()
    # a poses table's rows (several markers per posture) are refused, not scored as one
    with pytest.raises(ValueError, match="one marker's rows"):
        pr.repeat_differences(np.repeat(train_q, 2, axis=0), np.repeat(train_y, 2, axis=0),
                              q, y)
    with pytest.raises(ValueError, match=r"expected \(4, 3\)"):
        pr.repeat_differences(train_q, train_y, q, y[:3])
    # ... but a session that revisits a posture exactly (commanded postures) is scored
    again = pr.repeat_differences(np.vstack([train_q, train_q[:1]]),
                                  np.vstack([train_y, train_y[:1]]), q, y)
    assert again["rows"].tolist() == [0, 1, 2]


def test_plot_coverage_writes_a_png(tmp_path):
    d = puma(30, 3e-4, 10)
    r = calibrate(d)
    t = pr.predict_positions(r, d.poses, sensors=d.sensors)
    path = pr.plot_coverage({"train": t}, tmp_path / "c.png", title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_result_folder_model_matches_the_in_memory_result(tmp_path):
    from probcal.results import write_result
    d = simulate(builtin_arm("iiwa14"), ["open-loop"], seed=11, poses=40,
                 sigmas={"poses": {"position_sigma": 3e-4}})
    r = calibrate(d)
    assert not r.fit["combined"]
    write_result(r, tmp_path / "r")
    m = pr.load_result_model(tmp_path / "r")
    a = pr.predict_positions(r, d.poses, sensors=d.sensors)
    b = pr.predict_positions(m, d.poses, sensors=d.sensors)
    assert np.allclose(a[["x", "y", "z"]], b[["x", "y", "z"]], atol=1e-9)
    assert np.allclose(a["sigma"], b["sigma"], rtol=1e-6)
    assert m.variance_factor == pytest.approx(np.sqrt(r.fit["chi2"] / r.fit["dof"]))


def test_result_folder_with_combined_parameters_predicts_with_them(tmp_path):
    """j2.d absorbs the held j3.d: covariance.csv leaves it out, prediction_covariance.csv
    keeps it, and the folder's model has the in-memory Result's full covariance; without
    that file the folder is refused, not predicted wrongly."""
    from probcal.errors import CalibrationError
    from probcal.results import PREDICTION_COVARIANCE, write_result
    r = calibrate(puma(30, 3e-4, 12))
    assert r.fit["combined"]
    write_result(r, tmp_path / "r")
    model = pr.load_result_model(tmp_path / "r")
    full = r.covariance_all
    assert list(model.covariance.index) == list(full.index) and "j2.d" in full.index
    np.testing.assert_allclose(model.covariance.to_numpy(), full.to_numpy(), rtol=1e-9,
                               atol=1e-30)
    (tmp_path / "r" / PREDICTION_COVARIANCE).unlink()
    with pytest.raises(CalibrationError, match="leaves out j2.d"):
        pr.load_result_model(tmp_path / "r")


# --- predictive variance by cross-validation -----------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_predictive_variance_factor_is_one_when_the_model_is_right(seed):
    """Simulated data with exactly the stated noise: the covariance of a prediction at a
    held-out pose is right, so the cross-validated factor is 1 (to its sampling error,
    about 0.05 for 80 positions)."""
    d = puma(80, 3e-4, seed)
    r = calibrate(d)
    info = sel.predictive_variance_factor(d, r, folds=5)
    assert info["method"] == "cross-validation" and info["folds"] == 5
    assert info["positions"] == 80
    assert 0.85 < info["factor"] < 1.18
    assert info["factor"] == pytest.approx(np.sqrt(info["mean_mahalanobis2"] / 3))
    assert 0.5 < info["within_1_2_3_sigma"][0] < 0.85


def test_predictive_variance_factor_is_what_s0_leaves():
    """The factor measures what the fit's own variance factor does not: stating every
    sigma ten times larger changes s0 tenfold and leaves the factor as it was."""
    d = puma(40, 3e-4, 3)
    loud = replace(d, sensors=replace(
        d.sensors, poses={k: 10 * v for k, v in d.sensors.poses.items()},
        joints={k: 10 * v for k, v in d.sensors.joints.items()}))
    r, r10 = calibrate(d), calibrate(loud)
    assert sel.variance_factor(r) == pytest.approx(10 * sel.variance_factor(r10), rel=1e-5)
    a = sel.predictive_variance_factor(d, r, folds=4)
    b = sel.predictive_variance_factor(loud, r10, folds=4)
    assert b["factor"] == pytest.approx(a["factor"], rel=1e-5)
    assert b["within_1_2_3_sigma"] == a["within_1_2_3_sigma"]
    with pytest.raises(Exception, match="between 2 and the number of poses"):
        sel.predictive_variance_factor(d, r, folds=41)


def test_predictive_variance_needs_the_tracker_poses_in_the_fit():
    d = simulate(builtin_arm("puma560"), ["open-loop", "cpa"], seed=4, poses=12, cpa_points=8)
    r = calibrate(d, ["cpa"])
    with pytest.raises(Exception, match="used cpa only"):
        sel.predictive_variance_factor(d, r)


def test_prior_tolerance_takes_units_or_the_arms():
    from probcal.choices import parse_prior as _tolerance
    from probcal.errors import ProbcalError
    from probcal.units import Units
    mm_deg = Units("mm", "deg")
    assert _tolerance("0.5,0.2", mm_deg) == pytest.approx((5e-4, np.radians(0.2)))
    assert _tolerance("0.5mm,3.5mrad", Units("m", "rad")) == pytest.approx((5e-4, 3.5e-3))
    for bad, why in (("0.5", "LENGTH,ANGLE"), ("0.5deg,0.2", "is not a length"),
                     ("-1,0.2", "positive")):
        with pytest.raises(ProbcalError, match=why):
            _tolerance(bad, mm_deg)


def test_choice_texts_that_are_no_noise_or_joint_list_are_refused():
    from probcal.choices import parse_deflection, parse_joint_sigma, parse_prior
    from probcal.errors import ProbcalError
    from probcal.units import Units
    u = Units("mm", "deg")
    for bad, why in (("1e300", "no joint-reading noise"), ("0", "positive")):
        with pytest.raises(ProbcalError, match=why):
            parse_joint_sigma(bad, u)
    assert parse_joint_sigma("0.5mrad", u) == pytest.approx(5e-4)
    with pytest.raises(ProbcalError, match="no manufacturing tolerance"):
        parse_prior("1e300,1", u)
    for bad, why in (("j4,,j2", "empty joint name"), ("auto,j4", "not both"),
                     ("j4,j4", "twice"), (" , ", "names no joint")):
        with pytest.raises(ProbcalError, match=why):
            parse_deflection(bad)
    assert parse_deflection(" j4, j2 ") == ("j4", "j2") and parse_deflection("auto") == "auto"


def test_model_selection_without_open_loop_says_so():
    from pathlib import Path

    from probcal.dataset import load
    from probcal.errors import ProbcalError
    ds = load(Path(__file__).resolve().parents[1] / "datasets" / "sarcos1993")
    with pytest.raises(ProbcalError, match="--methods must include open-loop"):
        sel.select_model(ds, ["jmm"])


def test_a_candidate_that_cannot_be_fitted_is_listed_not_chosen(monkeypatch):
    """A rung whose fit fails (the optimizer cannot improve on its start: seen with the
    prior rung on deflected open loop + CPA) no longer aborts the selection: the table
    says why, fit.yaml's row has `failed`, and another rung is chosen."""
    from probcal.errors import CalibrationError
    from probcal.units import Units
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 1, poses=30)
    real = sel.fit_candidate

    def failing(dataset, cand, *a, **k):
        if cand.rung == "prior":
            raise CalibrationError(None, "the optimizer could not improve (a test)")
        return real(dataset, cand, *a, **k)

    monkeypatch.setattr(sel, "fit_candidate", failing)
    s = sel.select_model(ds, folds=3)
    assert s.chosen.rung != "prior" and all(c.rung == "prior" for c in s.failed)
    text = s.text(Units("m", "deg"))
    assert "not fitted: the optimizer could not improve (a test)" in text
    rows = s.to_dict(Units("m", "deg"))["candidates"]
    failed = [r for r in rows if "failed" in r]
    assert len(failed) == len(sel.DEFAULT_TOLERANCES)
    assert all(r["score_rmse"] is None and not r["chosen"] for r in failed)


def test_the_predictive_check_keeps_the_results_deflection_by_default():
    from probcal.choices import Choices, calibrate_with
    ds = simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 3, poses=40, markers=2,
                  tool_deflection=(("j2", 0.02, 0.002),))
    result = calibrate_with(ds, Choices(deflection=("j2",))).result
    a = sel.predictive_variance_factor(ds, result, folds=3)
    b = sel.predictive_variance_factor(ds, result, folds=3, deflection=["j2"])
    assert a["factor"] == pytest.approx(b["factor"], rel=1e-9)


def test_the_prior_rung_fits_deflected_open_loop_and_cpa(tmp_path):
    """Open loop + CPA of an arm whose tool deflects at j2: the rigid prior-rung fit has
    a large residual at its optimum, and its tight solve takes no step after the loose
    one (the axis-tie continuation). That is not a failure to improve on the initial
    values (it was reported as one); the fit is written, and its reweighted chi-square is
    consistent."""
    D, R = tmp_path / "D", tmp_path / "R"
    assert main(["simulate", "--arm", "puma560", "--methods", "open-loop,cpa", "--markers",
                 "3", "--poses", "60", "--seed", "4", "--out", str(D),
                 "--tool-deflection", "j2=0.02,0.002"]) == 0
    assert main(["calibrate", str(D), "--model", "prior", "--prior", "0.3mm,0.15deg",
                 "--out", str(R)]) == 0
    fit = yaml.safe_load((R / "fit.yaml").read_text())
    assert fit["model"]["name"] == "prior"
    assert fit["p_value"] > 1e-4
