"""The real TIAGo + Qualisys data through the command line path a user takes (from-urdf,
import, calibrate), scored by an independent numpy forward kinematics of the result
folder's arm.yaml and frames.yaml (scripts/tiago_benchmark.py) on point 1 (BL).

FIGAROH's published norm RMSE of BL (datasets/tiago/README.md), training / validation /
confirmation 14:03 / confirmation 15:04, mm: registration only 3.37 / 4.87 / 4.58 / 4.22,
joint offsets 2.88 / 4.23 / 4.09 / 3.83, full parameters 1.64 / 3.07 / 2.83 / 2.44.
probcal's registration and joint-offset rungs reproduce the first two rows; its rigid
models do not reach the third on the 15:04 confirmation (docs/tiago.md); with the joint
deflection model (``--deflection auto``, docs/deflection.md) every held-out session is
below it.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from probcal.cli import main

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("tiago_benchmark",
                                              ROOT / "scripts" / "tiago_benchmark.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

REGISTRATION = (3.37, 4.87, 4.58, 4.22)
JOINT_OFFSET = (2.88, 4.23, 4.09, 3.83)
FULL = (1.64, 3.07, 2.83, 2.44)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    w = tmp_path_factory.mktemp("tiago")
    run = lambda *a: main([str(x) for x in a])          # noqa: E731
    assert run("model", "from-urdf", bench.DATA / "tiago.urdf", "--base", "base_footprint",
               "--tip", "wrist_ft_tool_link", "--out", w / "arm.yaml", "--units", "mm,deg",
               "--frames-out", w / "frames.yaml", "--tracker", "qualisys", "--markers",
               "p1", "p2", "p3", "p4") == 0
    for name, (csv, _) in bench.SESSIONS.items():
        assert run("import", "wide", bench.DATA / csv, "--arm", w / "arm.yaml", "--frames",
                   w / "frames.yaml", "--out", w / name, "--tracker", "qualisys",
                   "--position-sigma", "0.2mm") == 0
    csv = bench.DATA / bench.SESSIONS["train"][0]
    assert run("import", "wide", csv, "--arm", w / "arm.yaml", "--frames", w / "frames.yaml",
               "--out", w / "train-p1", "--tracker", "qualisys", "--markers", "p1=x1,y1,z1",
               "--position-sigma", "0.2mm") == 0
    return w


def calibrate(work, dataset, out, *args):
    assert main(["calibrate", str(work / dataset), "--out", str(work / out), "--quiet",
                 *map(str, args)]) == 0
    return work / out


def test_independent_fk_agrees_with_probcal(work):
    from probcal.analysis.metrics import heldout_errors
    from probcal.dataset import load
    from probcal.results import load_result
    res = calibrate(work, "train", "full")
    mine = bench.independent_p1(res, bench.DATA / bench.SESSIONS["validation"][0])
    r = load_result(res)
    p = load(work / "validation").poses
    theirs = heldout_errors(r["arm"], r["frames"], p[p.marker == "p1"])
    assert np.allclose(mine, theirs[["ex", "ey", "ez"]].to_numpy(), atol=1e-9)


def test_registration_and_joint_offsets_reproduce_figaroh(work):
    """Point 1 only, as FIGAROH: the frames and offsets rungs give its numbers to the
    printed precision, and the offsets its joint offsets (arm_5 -49.82 mrad)."""
    reg = bench.score(calibrate(work, "train-p1", "reg", "--model", "frames"))
    off_dir = calibrate(work, "train-p1", "off", "--model", "offsets")
    off = bench.score(off_dir)
    assert np.allclose(reg, REGISTRATION, atol=0.006), reg
    assert np.allclose(off, JOINT_OFFSET, atol=0.006), off
    p = pd.read_csv(off_dir / "parameters.csv").set_index("name")
    d = (p["estimate"] - p["nominal"]) * np.pi / 180 * 1e3           # deg -> mrad
    figaroh = {"arm_2_joint": -2.35, "arm_3_joint": 1.00, "arm_4_joint": -3.74,
               "arm_5_joint": -49.82, "arm_6_joint": 2.88}
    for joint, v in figaroh.items():
        assert d[f"{joint}.theta_offset"] == pytest.approx(v, abs=0.05)


def test_full_model_fits_the_tilted_torso(work):
    """The torso lift and arm_1 are nominally parallel (a DH singularity); identifiability
    judged again at the estimate frees arm_1's offset (the tilt's direction): the full
    model then fits training as FIGAROH's full_params (1.64 mm) or better."""
    res = calibrate(work, "train-p1", "full-p1")
    fit = yaml.safe_load((res / "fit.yaml").read_text())
    assert fit["reidentified"] == ["arm_1_joint.theta_offset"]
    train = bench.score(res)[0]
    assert train <= FULL[0], train
    # (its solve time, against FIGAROH's ~1 s, is printed by scripts/tiago_benchmark.py:
    # no test asserts an absolute time on a shared machine)


def test_auto_model_chosen_on_validation(work):
    """probcal calibrate --model auto --validation: the chosen model predicts the
    validation and both confirmation sessions better than FIGAROH's joint offsets (the
    confirmation sessions are never given to probcal)."""
    res = calibrate(work, "train", "auto", "--model", "auto", "--validation",
                    work / "validation")
    fit = yaml.safe_load((res / "fit.yaml").read_text())
    ms = fit["model_selection"]
    assert ms["criterion"] == "validation"
    assert fit["model"]["name"] in ("flange", "full")
    rmse = bench.score(res)
    assert all(v < j for v, j in zip(rmse[1:], JOINT_OFFSET[1:])), rmse
    assert rmse[1] <= 3.7 and rmse[2] <= 3.4 and rmse[3] <= 2.9, rmse


def test_the_documented_user_path_with_the_joint_sigma_chosen_on_validation(work):
    """The held-out benchmark's user path (docs/real-robot.md): --model auto --validation
    --joint-sigma auto chooses 0.5 mrad and the flange rung on the validation session;
    point 1 is then at or below FIGAROH's full model on validation and the 14:03
    confirmation (3.07, 2.83 mm) and 0.12 mm above it on 15:04 (docs/tiago.md says why).
    fit.yaml's with_selection counts both searches."""
    res = calibrate(work, "train", "user", "--model", "auto", "--validation",
                    work / "validation", "--joint-sigma", "auto")
    fit = yaml.safe_load((res / "fit.yaml").read_text())
    sel = fit["joint_sigma_selection"]
    assert sel["criterion"] == "validation" and sel["rung"] == "full"
    assert sel["chosen"] == pytest.approx(np.degrees(5e-4))          # deg: arm.yaml units
    assert fit["model"]["name"] == "flange"
    assert fit["seconds"]["with_selection"] > sel["seconds"] > fit["seconds"]["total"]
    rmse = bench.score(res)
    assert rmse[1] <= FULL[1] and rmse[2] <= FULL[2], rmse
    assert rmse[3] < 2.6, rmse


def test_the_user_path_with_joint_deflection_beats_figaroh_on_every_held_out_session(work):
    """--deflection auto (docs/deflection.md) with the user path's other choices: the first
    round (joint sigma and model chosen without deflection) adds arm_6 to the flange rung;
    chosen again with the joints in the model, the sigma drops to 0.25 mrad and the rung
    becomes full, with arm_3 too; the best round on the validation session is the third.
    Point 1 scored by the independent FK with the folder's deflection.yaml applied is then
    well below FIGAROH's full model on validation and both confirmation sessions (3.07 /
    2.83 / 2.44 mm), which probcal never saw."""
    res = calibrate(work, "train", "user-deflection", "--model", "auto", "--validation",
                    work / "validation", "--joint-sigma", "auto", "--deflection", "auto")
    fit = yaml.safe_load((res / "fit.yaml").read_text())
    rounds = fit["choice_rounds"]
    assert [(r["model"], r["deflection"]) for r in rounds] == [
        ("flange", ["arm_6_joint"]), ("flange", ["arm_6_joint", "arm_3_joint"]),
        ("full", ["arm_6_joint", "arm_3_joint"])]
    assert [r["chosen"] for r in rounds] == [False, False, True]
    scores = [r["score_rmse"] for r in rounds]
    assert scores[2] == min(scores) and scores[0] == pytest.approx(2.983, abs=1e-3)
    assert rounds[2]["joint_sigma"] == pytest.approx(np.degrees(2.5e-4))
    sel = fit["deflection_selection"]
    assert sel["criterion"] == "validation" and sel["rung"] == "full"
    # its table is the chosen round's: it says its joint sigma, as the rounds table does
    assert sel["joint_sigma"] == pytest.approx(rounds[2]["joint_sigma"])
    from probcal.selection import deflection_text
    assert deflection_text(sel).splitlines()[0].startswith(
        "joint deflection: validation, model full, joint sigma 0.01432 deg")
    assert sel["chosen"] == ["arm_6_joint", "arm_3_joint"]
    assert "arm_1_joint" not in sel["candidates"]         # a vertical axis: no moment
    assert fit["model"]["name"] == "full"
    d = yaml.safe_load((res / "deflection.yaml").read_text())
    assert sorted(d["joints"]) == ["arm_3_joint", "arm_6_joint"]
    # the benchmark's own FK with deflection.yaml equals probcal's prediction
    from probcal.analysis.metrics import heldout_errors
    from probcal.dataset import load
    from probcal.results import load_result
    r = load_result(res)
    p = load(work / "validation").poses
    theirs = heldout_errors(r["arm"], r["frames"], p[p.marker == "p1"],
                            deflection=r["deflection"])
    mine = bench.independent_p1(res, bench.DATA / bench.SESSIONS["validation"][0])
    assert np.allclose(mine, theirs[["ex", "ey", "ez"]].to_numpy(), atol=1e-9)
    rmse = bench.score(res)
    assert all(v < f - 0.3 for v, f in zip(rmse[1:], FULL[1:])), rmse
    # the rigid part alone is the arm at the training poses' mean deflection: a sensible
    # rigid model (better than the joint offsets' 4.11 mm), without what the deflection adds
    alone = bench.score(res, rigid=True)[1]
    assert rmse[1] + 0.5 < alone < 3.8, (alone, rmse)
    assert fit["seconds"]["with_selection"] > sel["seconds"] + \
        fit["joint_sigma_selection"]["seconds"]


def test_auto_default_cross_validation(work, capsys):
    res = calibrate(work, "train", "auto-cv", "--model", "auto", "--folds", "5")
    fit = yaml.safe_load((res / "fit.yaml").read_text())
    ms = fit["model_selection"]
    assert ms["criterion"] == "cross-validation" and ms["folds"] == 5
    assert [c["rung"] for c in ms["candidates"]][:4] == ["frames", "offsets", "flange",
                                                         "full"]
    # 37 poses: cross-validation prefers the joint offsets (or a strong prior) to full DH
    assert fit["model"]["name"] in ("offsets", "prior")
    rmse = bench.score(res)
    assert all(v <= r for v, r in zip(rmse[1:], REGISTRATION[1:])), rmse


def test_session_repeatability_is_model_free_and_matches_the_groups():
    text = bench.session_repeatability()
    rows = {line.split()[0]: line.split()[1:] for line in text.splitlines()[2:5]}
    # the repeated postures of the upstream protocol (docs/tiago.md: 37, 37, 35)
    assert [int(rows[n][0]) for n in ("validation", "confirm-1403", "confirm-1504")] == \
        [37, 37, 35]
    for n, (_, *vals) in rows.items():
        sx, sy, sz, norm, rms = map(float, vals)
        assert norm == pytest.approx(np.linalg.norm([sx, sy, sz]), abs=0.01)
        assert 0 < norm <= rms < 3.0          # mm: a shift, and a floor under every model


def test_cross_validated_predictive_variance_is_honest_on_held_out_sessions(work):
    """On the real arm s0 alone leaves the held-out errors too large for their predicted
    covariance (backlash and extrapolation are not in the model); the cross-validated
    factor, measured on the training session only, brings the validation session's
    shares near 68 / 95 %."""
    from probcal.dataset import load
    from probcal.evaluation import evaluate
    res = calibrate(work, "train", "res-cv", "--model", "flange", "--joint-sigma", "0.0005rad",
                    "--predictive-cv")
    fit = yaml.safe_load((res / "fit.yaml").read_text())
    info = fit["predictive_variance"]
    assert info["method"] == "cross-validation" and info["folds"] == 5
    assert info["positions"] == 148 and info["factor"] > 1.3
    valid = load(work / "validation")
    scaled, cv = evaluate(res, valid, "scaled"), evaluate(res, valid, "cv")
    assert cv.predictive_factor == pytest.approx(info["factor"])
    assert scaled.coverage["mahalanobis"][2] < 0.8              # s0 alone: too small
    assert 0.6 < cv.coverage["mahalanobis"][1] < 0.8
    assert cv.coverage["mahalanobis"][2] > 0.9


def test_uncertainty_cv_needs_predictive_cv(work, capsys):
    res = calibrate(work, "train", "res-plain", "--model", "offsets")
    assert main(["evaluate", str(res), str(work / "validation"), "--uncertainty", "cv"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "calibrate with --predictive-cv" in err
    assert main(["calibrate", str(work / "train"), "--out", str(work / "res-bad"), "--prior",
                 "1,0.5", "--predictive-cv"]) == 2
    assert "--model prior" in capsys.readouterr().err
    assert not (work / "res-bad").exists()
