"""probcal evaluate: prediction errors of a result on held-out poses, and their coverage."""
import numpy as np
import pandas as pd
import pytest

from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.cli import main
from probcal.dataset import load, write
from probcal.evaluation import evaluate
from probcal.results import write_result
from probcal.simulate import simulate

N = 80          # calibration poses; as many again are held out


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """Ideal sarcos5 open loop, two point markers: calibrate on the first N poses, hold out
    the next N (same truth, same devices)."""
    root = tmp_path_factory.mktemp("evaluate")
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 4, poses=2 * N, markers=2)
    full = ds.poses
    held = full["pose"].to_numpy() >= N
    train, test = root / "train", root / "test"
    ds.poses = full.loc[~held].reset_index(drop=True)
    write(ds, train)
    ds.poses = full.loc[held].reset_index(drop=True)
    write(ds, test)
    result = root / "result"
    write_result(calibrate(load(train)), result)
    return root, train, test, result


def test_held_out_errors_and_honest_coverage_on_ideal_data(folders):
    root, train, test, result = folders
    ev = evaluate(result, load(test), uncertainty="stated")
    assert len(ev.errors) == 2 * N and set(ev.summary) == {"all", "m1", "m2"}
    # the truth's own prediction error is the tracker noise: 0.1 mm per axis
    rmse = ev.summary["all"]["position_rmse"]
    assert 0.1e-3 * np.sqrt(3) * 0.8 < rmse < 0.1e-3 * np.sqrt(3) * 1.3
    share = ev.coverage["mahalanobis"]
    assert 0.55 < share[1] < 0.82 and share[2] > 0.88 and share[3] > 0.97
    # one row per held-out row, in order; a sigma for each
    assert list(ev.errors["pose"]) == list(load(test).poses["pose"])
    assert np.all(np.isfinite(ev.errors[["ex", "ey", "ez"]].to_numpy()))
    assert np.all(ev.errors["sigma"] > 0)


def test_cli_prints_and_writes_errors_in_dataset_units(folders, capsys, tmp_path):
    root, train, test, result = folders
    out = tmp_path / "errors.csv"
    assert main(["evaluate", str(result), str(test), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "within 1 / 2 / 3 sigma" in text and "m1" in text and "m2" in text
    df = pd.read_csv(out)
    assert {"pose", "tracker", "marker", "ex", "ey", "ez", "position_error", "sigma",
            "mahalanobis2"} <= set(df.columns)
    ev = evaluate(result, load(test))
    # sarcos5 is in m: the terminal gives its RMSE in mm, the CSV in m
    row = next(line.split() for line in text.splitlines() if line.startswith("  all "))
    assert row[3] == "mm" and float(row[2]) == pytest.approx(
        ev.summary["all"]["position_rmse"] * 1e3, rel=1e-3)
    scale = load(test).arm.units.length_scale
    np.testing.assert_allclose(df["position_error"] * scale, ev.errors["position_error"],
                               rtol=1e-9)
    # --uncertainty none: errors only
    assert main(["evaluate", str(result), str(test), "--uncertainty", "none"]) == 0
    assert "sigma" not in capsys.readouterr().out


def test_bad_input_is_one_line_error(folders, capsys, tmp_path):
    root, train, test, result = folders
    other = tmp_path / "puma"
    write(simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 0, poses=10), other)
    assert main(["evaluate", str(result), str(other)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "arm.yaml" in err and "not the result's" in err
    # the same joint names, one of another type
    import shutil
    import yaml
    shutil.copytree(test, tmp_path / "typed")
    shutil.rmtree(tmp_path / "typed" / "truth")
    arm = yaml.safe_load((tmp_path / "typed" / "arm.yaml").read_text())
    arm["joints"][1]["type"] = "prismatic"
    (tmp_path / "typed" / "arm.yaml").write_text(yaml.safe_dump(arm))
    assert main(["evaluate", str(result), str(tmp_path / "typed")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"joint '{arm['joints'][1]['name']}' is prismatic, not " \
        "revolute" in err, err
    assert main(["calibrate", str(train), "--out", str(tmp_path / "r"), "--model", "auto",
                 "--validation", str(tmp_path / "typed")]) == 2
    assert "the validation arm is not the training arm" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "nothing"), str(test)]) == 2
    err = capsys.readouterr().err.strip()
    assert "result folder does not exist" in err and "Traceback" not in err


# --- calibrated joint ranges --------------------------------------------------------------
def test_fit_yaml_records_the_calibrated_joint_ranges_in_file_units(folders):
    import yaml
    root, train, test, result = folders
    fit = yaml.safe_load((result / "fit.yaml").read_text())
    raw = pd.read_csv(train / "poses.csv")              # the file's units, as arm.yaml
    names = load(train).arm.joint_names
    assert list(fit["joint_ranges"]) == list(names)
    for n in names:
        assert fit["joint_ranges"][n] == pytest.approx([raw[n].min(), raw[n].max()], rel=1e-9)


def test_ranges_units_margin_and_counts():
    from types import SimpleNamespace
    from probcal.analysis import ranges as rg
    from probcal.units import Units
    arm = SimpleNamespace(joints=[SimpleNamespace(name="lift", is_prismatic=True),
                                  SimpleNamespace(name="j1", is_prismatic=False)])
    si = {"lift": (0.0, 0.3), "j1": (-1.0, 1.0)}
    mm_deg = rg.ranges_in_units(si, arm, Units("mm", "deg"))
    assert mm_deg["lift"] == pytest.approx([0, 300]) and mm_deg["j1"] == pytest.approx(
        [-np.degrees(1), np.degrees(1)])
    back = rg.ranges_in_units(mm_deg, arm, Units("mm", "deg"), to_si=True)
    assert back["lift"] == pytest.approx([0, 0.3]) and back["j1"] == pytest.approx([-1, 1])
    # margins: 5 % of the width (15 mm, 0.1 rad); a joint that did not move: 1e-3
    q = np.array([[0.31, 0.0], [0.32, 0.0], [0.1, 1.09], [0.1, -1.11], [0.4, 2.0]])
    out = rg.outside_ranges(si, ["lift", "j1"], q)
    assert out == ["", "lift", "", "j1", "lift;j1"]
    assert rg.count_outside(pd.Series(out)) == {"lift": 2, "j1": 2}
    assert rg.outside_ranges({"j1": (0.5, 0.5)}, ["lift", "j1"], [[9, 0.5009], [9, 0.502]]) \
        == ["", "j1"]


def test_evaluate_flags_the_poses_beyond_the_calibrated_ranges(tmp_path, capsys):
    """Calibrate on the poses with joint j2 in the lower part of its sampled range; every
    held-out pose beyond it (by the margin) is named, independently of the library."""
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 7, poses=160)
    j = ds.arm.joint_names[1]
    q = ds.poses[j].to_numpy()
    cut = np.quantile(q, 0.7)
    full = ds.poses
    ds.poses = full[q <= cut].reset_index(drop=True)
    write(ds, tmp_path / "train")
    ds.poses = full[(q > cut) | (full["pose"] % 5 == 0)].reset_index(drop=True)
    write(ds, tmp_path / "test")
    write_result(calibrate(load(tmp_path / "train")), tmp_path / "r")
    ev = evaluate(tmp_path / "r", load(tmp_path / "test"))
    tq = load(tmp_path / "train").poses[ds.arm.joint_names].to_numpy()
    hq = load(tmp_path / "test").poses[ds.arm.joint_names].to_numpy()
    lo, hi = tq.min(0), tq.max(0)
    m = np.maximum(0.05 * (hi - lo), 1e-3)
    beyond = (hq < lo - m) | (hq > hi + m)
    expected = [";".join(np.array(ds.arm.joint_names)[b]) for b in beyond]
    assert list(ev.errors["outside_range"]) == expected
    assert beyond[:, 1].sum() > 10                       # the test does test something
    r = ev.range_summary()
    assert r["poses_outside"] == int(beyond.any(1).sum()) and r["joints"][j] == beyond[:, 1].sum()
    assert r["inside"]["n_position"] + r["outside"]["n_position"] == len(hq)
    assert main(["evaluate", str(tmp_path / "r"), str(tmp_path / "test"),
                 "--out", str(tmp_path / "e.csv")]) == 0
    text = capsys.readouterr().out
    assert f"{r['poses_outside']} of {len(hq)} poses outside them ({j} " in text
    assert list(pd.read_csv(tmp_path / "e.csv", keep_default_na=False)["outside_range"]) \
        == expected


def test_bad_joint_ranges_in_fit_yaml_is_one_line_error(folders, capsys, tmp_path):
    import shutil
    import yaml
    root, train, test, result = folders
    for bad, why in (({"nope": [0, 1]}, "not a joint"), ({"j1": [1, 0]}, "min <= max"),
                     ({"j1": "wide"}, "must be [min, max]")):
        r = tmp_path / f"r{len(why)}"
        shutil.copytree(result, r)
        fit = yaml.safe_load((r / "fit.yaml").read_text())
        names = load(train).arm.joint_names
        fit["joint_ranges"] = {(names[0] if k == "j1" else k): v for k, v in bad.items()}
        (r / "fit.yaml").write_text(yaml.safe_dump(fit))
        assert main(["evaluate", str(r), str(test)]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "fit.yaml" in err and why in err, err
    # a result written before joint_ranges existed: no range line, no column
    r = tmp_path / "old"
    shutil.copytree(result, r)
    fit = yaml.safe_load((r / "fit.yaml").read_text())
    del fit["joint_ranges"]
    (r / "fit.yaml").write_text(yaml.safe_dump(fit))
    ev = evaluate(r, load(test))
    assert "outside_range" not in ev.errors and ev.range_summary() is None
    assert "calibrated joint ranges" not in ev.text(load(test).arm.units)


def test_cli_plot_is_a_png_and_needs_an_uncertainty(folders, tmp_path, capsys):
    root, train, test, result = folders
    png = tmp_path / "coverage.png"
    assert main(["evaluate", str(result), str(test), "--plot", str(png)]) == 0
    assert png.read_bytes().startswith(b"\x89PNG") and png.stat().st_size > 10_000
    assert f"wrote {png}" in capsys.readouterr().out
    assert main(["evaluate", str(result), str(test), "--plot", str(tmp_path / "n.png"),
                 "--uncertainty", "none"]) == 2
    assert "--plot draws the predicted uncertainty" in capsys.readouterr().err
    assert not (tmp_path / "n.png").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["coverage.png"]      # no temporary left


def test_a_marker_the_result_has_no_frame_for_is_named(folders, tmp_path, capsys):
    import shutil
    root, train, test, result = folders
    shutil.copytree(test, tmp_path / "other")
    poses = pd.read_csv(tmp_path / "other" / "poses.csv")
    poses["marker"] = poses["marker"].replace({"m2": "zz"})
    poses.to_csv(tmp_path / "other" / "poses.csv", index=False)
    assert main(["evaluate", str(result), str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "has no frame for marker 'zz'" in err
    assert "markers m1, m2, calibrated with open-loop" in err, err


def test_a_result_with_combined_parameters_predicts_from_its_folder(tmp_path):
    """puma560 open loop: j2 and j3 are parallel, so j2.d is estimated only in
    combination with held parameters (fit.yaml combined) and covariance.csv leaves it out.
    The result folder's prediction_covariance.csv keeps it, so evaluate's predicted
    uncertainty from the folder equals the in-memory Result's (before it had none)."""
    from probcal.analysis.prediction import predict_positions
    from probcal.results import PREDICTION_COVARIANCE
    from probcal.simulate import simulate_holdout
    ds, held_out = simulate_holdout(builtin_arm("puma560"), ["open-loop"], "ideal", 3,
                                    holdout=60, poses=120)
    res = calibrate(ds)
    assert res.fit["combined"], res.fit.get("combined")
    write_result(res, tmp_path / "R")
    assert (tmp_path / "R" / PREDICTION_COVARIANCE).is_file()
    ev = evaluate(tmp_path / "R", held_out, "stated")
    assert not ev.notes, ev.notes
    direct = predict_positions(res, held_out.poses, sensors=held_out.sensors)
    np.testing.assert_allclose(ev.errors["sigma"].to_numpy(), direct["sigma"].to_numpy(),
                               rtol=1e-6)
    # without the file (a folder written before it existed) it says why, as before
    (tmp_path / "R" / PREDICTION_COVARIANCE).unlink()
    assert "no prediction_covariance.csv" in evaluate(tmp_path / "R", held_out).notes[0]


def test_a_robust_fits_variance_factor_is_called_what_it_is(folders, tmp_path):
    """After --robust, s0 comes from the robust cost: evaluate says so rather than present
    it as the noise's scale; a plain fit has no such note."""
    root, train, test, result = folders
    write_result(calibrate(load(train), robust="huber"), tmp_path / "robust")
    robust = evaluate(tmp_path / "robust", load(test))
    plain = evaluate(result, load(test))
    assert any("the fit was robust (huber)" in n for n in robust.notes)
    assert "not an estimate of the noise" in robust.text(load(test).arm.units)
    assert not any("robust" in n for n in plain.notes)
    assert not any("robust" in n for n in evaluate(tmp_path / "robust", load(test),
                                                    uncertainty="stated").notes)


def test_the_library_prediction_uses_the_fits_joint_sigma_as_evaluate_does(folders, tmp_path):
    """predict_positions given a dataset's own sensors predicts with the joint noise the fit
    was made with (--joint-sigma), as probcal evaluate does; not with the file's."""
    from probcal.analysis import prediction as pr
    root, train, test, result = folders
    R = tmp_path / "R"
    assert main(["calibrate", str(train), "--out", str(R), "--joint-sigma", "0.05deg",
                 "--quiet"]) == 0
    model, held = pr.load_result_model(R), load(test)
    table = pr.predict_positions(model, held.poses, sensors=held.sensors,
                                 variance_factor=model.variance_factor)
    ev = evaluate(R, held)
    np.testing.assert_allclose(table["sigma"], ev.errors["sigma"], rtol=1e-12)
    stated = pr.predict_positions(model, held.poses, sensors=held.sensors,
                                  variance_factor=model.variance_factor, fit_joint_sigma=False)
    assert (stated["sigma"] < table["sigma"]).all()    # the stated joint sigma is smaller


def test_held_out_poses_of_another_setup_get_a_note(tmp_path, capsys):
    """Poses of another seed (the tracker elsewhere) printed RMSE 1104 mm, 0 % within
    3 sigma and nothing more; a note now says the errors are thousands of sigmas, not
    the arm's uncertainty, and how to register the tracker again. Poses of the same
    setup get no such note."""
    for seed, out in ((1, "A"), (2, "B")):
        assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses",
                     "60", "--seed", str(seed), "--holdout", "30",
                     "--out", str(tmp_path / out)]) == 0
    assert main(["calibrate", str(tmp_path / "A"), "--out", str(tmp_path / "R"),
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "R"), str(tmp_path / "B")]) == 0
    assert "times their predicted sigma" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "R"), str(tmp_path / "A-holdout")]) == 0
    assert "times their predicted sigma" not in capsys.readouterr().out
