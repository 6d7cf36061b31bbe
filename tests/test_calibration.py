"""The factor graph against known truth: each method alone and fused, consistency of the
reported covariance, agreement with the plain least-squares fit, robustness, bad input."""
import numpy as np
import pytest
from scipy import stats

from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.classic.open_loop import OpenLoopLSQ
from probcal.cli import main
from probcal.dataset import load, write
from probcal.errors import CalibrationError
from probcal.model import kinematics as kin
from probcal.results import load_result
from probcal.simulate.experiment import simulate
from probcal.units import Units


def dh_errors(ds, result):
    """Errors (SI) and covariance of the identifiable DH parameters against truth."""
    p = result.parameters
    truth = dict(zip(ds.truth_arm.param_names, ds.truth_arm.params))
    dh = p[p["name"].isin(truth) & p["identifiable"]]
    names = list(dh["name"])
    e = (dh["estimate"] - dh["name"].map(truth)).to_numpy()
    return names, e, result.covariance.loc[names, names].to_numpy()


def nees(ds, result):
    names, e, C = dh_errors(ds, result)
    return float(e @ np.linalg.solve(C, e)), len(e)


@pytest.mark.parametrize("arm,methods", [
    ("sarcos5", ["open-loop"]), ("sarcos5", ["cpa"]), ("sarcos5", ["jmm"]),
    ("puma560", ["jmm"]), ("iiwa14", ["jmm"]), ("iiwa14", ["cpa"]),
    ("ur5", ["open-loop", "cpa", "jmm"]),
])
def test_covariance_is_consistent_with_truth(arm, methods):
    """Summed NEES over seeds lies below chi-square's 99.9% point (and above its 0.1%)."""
    total, dof = 0.0, 0
    for seed in range(4):
        ds = simulate(builtin_arm(arm), methods, "ideal", seed, poses=120, cpa_points=20)
        value, k = nees(ds, calibrate(ds))
        total += value
        dof += k
    lo, hi = stats.chi2.ppf([0.001, 0.999], dof)
    assert lo < total < hi, (total, dof)


def test_held_parameters_are_the_papers_na():
    ds = simulate(builtin_arm("sarcos5"), ["open-loop", "cpa", "jmm"], "ideal", 1, poses=80,
                  cpa_points=15)
    r = calibrate(ds)
    held = set(r.parameters.loc[~r.parameters["identifiable"], "name"])
    assert held == {"j1.theta_offset", "j1.d", "j5.theta_offset", "j5.d", "j5.a", "j5.alpha"}
    # never a made-up standard deviation
    assert r.parameters.loc[~r.parameters["identifiable"], "std"].isna().all()
    assert r.parameters.loc[r.parameters["identifiable"], "std"].gt(0).all()
    assert not held & set(r.covariance.index)


def test_parallel_axes_in_standard_dh_are_reported_as_a_combination():
    """Puma 560's axes 2 and 3 are parallel: only d2 + d3 is determined."""
    ds = simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 0, poses=100)
    r = calibrate(ds)
    p = r.parameters.set_index("name")
    assert not p.loc["j2.d", "identifiable"] and not p.loc["j3.d", "identifiable"]
    assert np.isnan(p.loc["j2.d", "std"])
    d_sum = p.loc["j2.d", "estimate"] + p.loc["j3.d", "estimate"]
    true = ds.truth_arm.joints[1].d + ds.truth_arm.joints[2].d
    assert abs(d_sum - true) < 1e-4
    assert "combination" in r.fit["held"]["j2.d"]


def test_fused_is_at_least_as_good_as_each_method():
    ds = simulate(builtin_arm("sarcos5"), ["open-loop", "cpa", "jmm"], "ideal", 2, poses=100,
                  cpa_points=20)
    fused = calibrate(ds)
    names = [n for n in fused.covariance.index if n.startswith("j")]
    for m in ("open-loop", "cpa", "jmm"):
        single = calibrate(ds, [m])
        common = [n for n in names if n in single.covariance.index]
        Cf = fused.covariance.loc[common, common].to_numpy()
        Cs = single.covariance.loc[common, common].to_numpy()
        # Cs - Cf is positive semi-definite: fusing never loses information
        assert np.linalg.eigvalsh(Cs - Cf).min() > -1e-9 * np.abs(Cs).max()


def heldout_rms(arm, tracker, marker, q, xyz):
    p = (tracker @ kin.forward(arm, q) @ marker)[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum((p - xyz) ** 2, axis=1))))


@pytest.mark.parametrize("arm,orientation,units", [
    ("iiwa14", False, None), ("ur5", True, Units("mm", "deg")),
])
def test_open_loop_matches_plain_least_squares(tmp_path, arm, orientation, units):
    """Held-out marker error of the graph within 15% of scipy's fit of the same data."""
    ds = simulate(builtin_arm(arm), ["open-loop"], "ideal", 4, poses=150,
                  orientation=orientation, units=units, nominal_frames="none")
    write(ds, tmp_path / "d")
    ds = load(tmp_path / "d")
    test = simulate(builtin_arm(arm), ["open-loop"], "ideal", 4, poses=300)
    r = calibrate(ds)
    lsq = OpenLoopLSQ().fit(ds.arm, ds.poses, ds.sensors)
    q = test.poses[ds.arm.joint_names].to_numpy()
    xyz = test.poses[["x", "y", "z"]].to_numpy()
    (tname,) = r.trackers
    (mname,) = r.markers
    ours = heldout_rms(r.arm, r.trackers[tname], r.markers[mname], q, xyz)
    theirs = heldout_rms(lsq.arm_, lsq.base2tracker_[tname], lsq.marker2last_[mname], q, xyz)
    assert ours <= 1.15 * theirs, (ours, theirs)


def test_robust_kernel_resists_gross_outliers():
    ds = simulate(builtin_arm("iiwa14"), ["open-loop"], "ideal", 5, poses=200)
    rng = np.random.default_rng(0)
    bad = rng.choice(len(ds.poses), size=10, replace=False)       # 5% gross outliers
    poses = ds.poses.copy()
    poses.loc[bad, ["x", "y", "z"]] += rng.normal(0, 0.02, (10, 3))
    ds.poses = poses
    plain = calibrate(ds)
    huber = calibrate(ds, robust="huber")
    cauchy = calibrate(ds, robust="cauchy")
    e_plain = np.abs(dh_errors(ds, plain)[1]).max()
    e_huber = np.abs(dh_errors(ds, huber)[1]).max()
    e_cauchy = np.abs(dh_errors(ds, cauchy)[1]).max()
    assert e_cauchy < 0.2 * e_plain and e_huber < 0.5 * e_plain, (e_plain, e_huber, e_cauchy)


def test_cli_writes_result_atomically_and_keeps_it_on_failure(tmp_path, capsys):
    ds = simulate(builtin_arm("sarcos5"), ["open-loop", "jmm"], "ideal", 0, poses=60,
                  units=Units("mm", "deg"))
    write(ds, tmp_path / "d")
    assert main(["calibrate", str(tmp_path / "d"), "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "chi-square" in out and "held" in out
    res = load_result(tmp_path / "r")
    assert set(res["parameters"].columns) >= {"name", "nominal", "estimate", "std", "identifiable"}
    p = res["parameters"].set_index("name")
    # mm/deg in, mm/deg out
    assert abs(p.loc["j1.alpha", "nominal"] - 90.0) < 1e-9
    cov = res["covariance"]
    assert list(cov.index) == list(cov.columns)
    before = (tmp_path / "r" / "parameters.csv").read_text()
    # a failing run (bad CSV) leaves the earlier result untouched
    text = (tmp_path / "d" / "poses.csv").read_text().splitlines()
    text[3] = text[3].replace(text[3].split(",")[2], "nan", 1)
    (tmp_path / "d" / "poses.csv").write_text("\n".join(text) + "\n")
    assert main(["calibrate", str(tmp_path / "d"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "poses.csv" in err and "Traceback" not in err
    assert (tmp_path / "r" / "parameters.csv").read_text() == before


def test_singular_jmm_configuration_is_a_clear_error(tmp_path, capsys):
    ds = simulate(builtin_arm("puma560"), ["jmm"], "ideal", 0)
    w = ds.wrenches.copy()
    # every trial pushes the same way: the wrenches span one direction only
    base = w.loc[0, ["fx", "fy", "fz", "mx", "my", "mz"]].to_numpy(float)
    w[["fx", "fy", "fz", "mx", "my", "mz"]] = np.outer(np.arange(len(w)) + 1.0, base)
    ds.wrenches = w
    write(ds, tmp_path / "d")
    assert main(["calibrate", str(tmp_path / "d"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "wrenches.csv" in err and "\n" not in err
    assert not (tmp_path / "r").exists()


def test_cpa_sweep_moving_two_joints_is_a_clear_error(tmp_path, capsys):
    ds = simulate(builtin_arm("sarcos5"), ["cpa"], "ideal", 0, cpa_points=10)
    write(ds, tmp_path / "d")
    lines = (tmp_path / "d" / "circles.csv").read_text().splitlines()
    header = lines[0].split(",")
    row = lines[3].split(",")
    sweep = row[header.index("sweep")]
    other = next(j for j in ds.arm.joint_names if j != sweep)
    row[header.index(other)] = str(float(row[header.index(other)]) + 0.5)
    lines[3] = ",".join(row)
    (tmp_path / "d" / "circles.csv").write_text("\n".join(lines) + "\n")
    assert main(["calibrate", str(tmp_path / "d"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "circles.csv" in err and other in err and "\n" not in err


def test_asking_for_a_missing_method_is_a_clear_error():
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 0, poses=30)
    with pytest.raises(CalibrationError, match="wrenches.csv"):
        calibrate(ds, ["jmm"])


def test_residuals_and_chi_square_are_reported():
    ds = simulate(builtin_arm("sarcos5"), ["open-loop", "cpa"], "ideal", 3, poses=60,
                  cpa_points=15)
    r = calibrate(ds)
    res = r.residuals
    assert set(res["method"]) == {"open-loop", "cpa"}
    assert len(res[res["method"] == "open-loop"]) == 3 * len(ds.poses)
    assert 0.001 < r.fit["p_value"] < 0.999
    w = res.loc[res["kind"] != "axis", "whitened"]
    assert 0.8 < np.sqrt(np.mean(w ** 2)) < 1.2


def test_frames_yaml_guesses_start_the_fit_where_the_registration_cannot():
    """Open loop with only the wrist moving (puma560: the flange stays within a few
    centimetres): registering from a zero marker offset fails, and without frames.yaml
    that is a clear error; with frames.yaml's marker guess the start is registered from
    it and the calibration fits to the noise (FORMAT.md: frames.yaml holds nominal
    guesses). A guess worse than the registration is not taken."""
    from dataclasses import replace

    from probcal.dataset import Frames
    from probcal.problem import initial_values, measurements

    ds = simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 1, poses=40)
    names = [j.name for j in ds.arm.joints]
    rng = np.random.default_rng(3)
    q = np.tile(rng.uniform(-1, 1, 6), (40, 1))
    q[:, 3:] += rng.uniform(-1.5, 1.5, (40, 3))                 # wrist only
    T, M = ds.truth_frames.trackers["tracker"], ds.truth_frames.markers["m1"]
    F = kin.forward(ds.truth_arm, q)
    xyz = np.einsum("ij,nj->ni", T[:3, :3], F[:, :3, :3] @ M[:3, 3] + F[:, :3, 3]) + T[:3, 3]
    poses = ds.poses.copy()
    poses[names] = q
    sigma = ds.sensors.poses["position_sigma"]
    poses[["x", "y", "z"]] = xyz + rng.normal(0.0, sigma, xyz.shape)
    wrist = replace(ds, poses=poses, frames=Frames())
    with pytest.raises(CalibrationError, match="collinear"):
        calibrate(wrist)
    guessed = replace(wrist, frames=Frames(markers={"m1": ds.frames.markers["m1"]}))
    res = calibrate(guessed)
    assert res.fit["position_rms_after"]["open-loop"] < 2 * sigma
    assert 0.001 < res.fit["p_value"] < 0.999, res.fit["p_value"]
    # on data the registration handles, a poor tracker guess is not the start
    bad = replace(ds, frames=Frames(trackers={"tracker": np.eye(4)}))
    meas = measurements(bad, None)
    start = initial_values(bad, meas).trackers["tracker"]
    assert np.allclose(start, initial_values(replace(ds, frames=Frames()), meas)
                       .trackers["tracker"])
    assert not np.allclose(start, np.eye(4), atol=1e-2)


def test_starting_values_are_computed_once_per_input_and_handed_out_as_copies():
    """Model selection starts every candidate from one registration: the second call
    with the same measured values is a copy of the first (mutating it changes nothing),
    and other values are a new start."""
    from dataclasses import replace

    from probcal import problem
    from probcal.arms import builtin_arm
    from probcal.simulate import simulate
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 3, poses=20)
    meas = problem.measurements(ds)
    first = problem.initial_values(ds, meas)
    (tracker,) = first.trackers
    first.trackers[tracker][0, 3] += 1.0                     # the caller's copy only
    again = problem.initial_values(ds, problem.measurements(ds))
    assert again.trackers[tracker][0, 3] == pytest.approx(first.trackers[tracker][0, 3] - 1.0)
    fresh = problem._initial_values(ds, meas)
    assert np.array_equal(again.trackers[tracker], fresh.trackers[tracker])
    moved = replace(ds, poses=ds.poses.assign(x=ds.poses["x"] + 0.01))
    shifted = problem.initial_values(moved, problem.measurements(moved))
    assert shifted.trackers[tracker][0, 3] == pytest.approx(fresh.trackers[tracker][0, 3] + 0.01,
                                                           abs=1e-9)


def test_a_solve_stopped_at_the_iteration_limit_says_so(tmp_path, capsys):
    from probcal.cli import main
    from probcal.dataset import read_yaml
    from pathlib import Path
    D = Path(__file__).parents[1] / "datasets" / "sarcos1993"
    assert main(["calibrate", str(D), "--out", str(tmp_path / "R"), "--max-iterations",
                 "1", "--no-reweight"]) == 0
    assert "stopped at the iteration limit" in capsys.readouterr().out
    assert read_yaml(tmp_path / "R" / "fit.yaml")["iteration_limit"] is True
    from probcal.report import collect
    assert any("iteration limit" in n for n in collect(tmp_path / "R").notes)
    assert main(["calibrate", str(D), "--out", str(tmp_path / "S"), "--no-reweight"]) == 0
    assert "iteration limit" not in capsys.readouterr().out
    assert read_yaml(tmp_path / "S" / "fit.yaml")["iteration_limit"] is False


def test_estimated_angles_are_written_within_half_a_turn_of_nominal():
    """LM may move a weakly determined direction by whole turns (TIAGo's arm_1 offset read
    -437.6 deg); the result gives the same kinematics within half a turn of nominal."""
    from probcal.solve import _angles_near
    arm = builtin_arm("puma560")
    p = arm.params.copy()
    kinds = np.array(arm.param_kinds)
    p[0] += np.radians(-437.6)          # j1.theta_offset
    p[3] += np.radians(361.0)           # j1.alpha
    turned = arm.with_params(p)
    near = _angles_near(turned, arm)
    d = near.params - arm.params
    assert np.all(np.abs(d[kinds == "angle"]) <= np.pi)
    assert np.degrees(d[0]) == pytest.approx(-77.6) and np.degrees(d[3]) == pytest.approx(1.0)
    np.testing.assert_array_equal(near.params[kinds == "length"], p[kinds == "length"])
    q = np.random.default_rng(0).uniform(-2, 2, (10, arm.n))
    np.testing.assert_allclose(kin.forward(near, q), kin.forward(turned, q), atol=1e-12)


def test_the_summary_gives_small_lengths_of_a_metre_arm_in_mm():
    """An arm in metres: the marker position RMS (sub-millimetre after a fit) reads in mm,
    the value itself unchanged (fit.yaml keeps SI)."""
    from probcal.summary import summary_text
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 2, poses=30)
    assert ds.arm.units.length == "m"
    res = calibrate(ds)
    line = next(x for x in summary_text(res).splitlines() if "marker position RMS" in x)
    after = res.fit["position_rms_after"]["open-loop"]
    assert line.endswith(f"-> {after * 1e3:.4g} mm"), line
    mm = summary_text(res, Units("mm", "deg"))
    assert f"-> {after * 1e3:.4g} mm" in mm


@pytest.mark.parametrize("still, held", [
    (0, ("j1.theta_offset", "j1.d", "j1.a", "j1.alpha", "j2.theta_offset", "j2.d")),
    (2, ("j3.a", "j3.alpha", "j4.theta_offset", "j4.d"))])
def test_a_joint_that_never_moved_determines_nothing_by_its_reading_noise(still, held):
    """sarcos5 open loop with j1 (or j3) held at 17 deg: its readings vary by their noise
    alone (0.002 deg). Judged on them, j1.a and j1.alpha came out 'identifiable' with std
    0.58 m and 50 deg, the tracker frame with 0.6 m and 64 deg (j3: j2.a 0.9 m, j3.alpha
    79 deg, LM at its iteration limit), at made-up values. Now the joint counts as still:
    its link's parameters that only its motion shows are held, and every standard
    deviation left is small (the tracker's micrometres)."""
    rng = np.random.default_rng(8)
    q = rng.uniform(-1.2, 1.2, (60, 5))
    q[:, still] = np.radians(17.0)
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 8, configurations=q)
    r = calibrate(ds)
    p = r.parameters.set_index("name")
    for name in held:
        assert not p.loc[name, "identifiable"], name
    tracker = p[p.index.str.startswith("tracker.")]
    assert tracker["identifiable"].all()
    assert tracker["std"].max() < 1e-3                     # m and rad
    assert p.loc[p["identifiable"].astype(bool), "std"].max() < 0.01   # m and rad
    assert not r.fit.get("iteration_limit")
    assert r.fit["chi2"] / r.fit["dof"] < 1.5
