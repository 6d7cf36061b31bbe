"""Joint deflection (compliance and backlash under the tool's weight): the moment arms
against an independent computation, the factors' Jacobians against central differences,
recovery of a simulated truth, the result folder round trip, and the command line."""
from __future__ import annotations

import gtsam
import numpy as np
import pandas as pd
import pytest
import yaml

from probcal.arms import resolve_arm
from probcal.calibration import calibrate
from probcal.cli import main
from probcal.dataset import Dataset, Frames, default_sensors
from probcal.errors import CalibrationError
from probcal.factors.common import ParamLayout
from probcal.factors.pose_tracker import (PointGroupBatch, PoseBatch, make_group_factor,
                                          make_pose_factor)
from probcal.model.deflection import (Deflection, from_dict, moment_arms, to_dict,
                                      undetermined_terms)
from probcal.spatial import make_transform, so3_exp
from probcal.units import Units


# --- an independent model: plain DH products, one pose at a time -------------------------
def dh(theta, d, a, alpha):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                     [0, sa, ca, d], [0, 0, 0, 1.0]])


def chain(arm, q):
    """Frames 0..n of a plain-DH arm at one reading vector (revolute joints)."""
    T = [np.eye(4)]
    for jt, qj in zip(arm.joints, q):
        T.append(T[-1] @ dh(jt.theta_offset + qj, jt.d, jt.a, jt.alpha))
    return T


def true_link_angles(arm, q, joints, c, b, load, g, s=0.01):
    """q + c m + b tanh(m / s) with m = z_{j-1} . ((p - o_{j-1}) x g), one pose."""
    T = chain(arm, q)
    p = T[-1][:3, :3] @ load + T[-1][:3, 3]
    out = np.array(q, float)
    for j, cj, bj in zip(joints, c, b):
        z, o = T[j][:3, 2], T[j][:3, 3]
        m = z @ np.cross(p - o, g)
        out[j] += cj * m + bj * np.tanh(m / s)
    return out


PUMA = resolve_arm("puma560")
LOAD = np.array([0.02, -0.01, 0.12])
DOWN = np.array([0.0, 0.0, -1.0])


def test_moment_arms_match_an_independent_computation():
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.5, 1.5, size=(7, PUMA.n))
    g = np.array([0.3, -0.2, -1.0])
    g /= np.linalg.norm(g)
    m = moment_arms(PUMA, q, LOAD, g)
    for i in range(len(q)):
        T = chain(PUMA, q[i])
        p = T[-1][:3, :3] @ LOAD + T[-1][:3, 3]
        for j in range(PUMA.n):
            z, o = T[j][:3, 2], T[j][:3, 3]
            assert m[i, j] == pytest.approx(z @ np.cross(p - o, g), abs=1e-12)
    # the joint angles the model gives equal the independent ones
    model = Deflection(joints=(1, 2), load_point=LOAD, gravity=g,
                       values=[0.02, 0.003, -0.01, 0.002])
    mine = model.link_angles(PUMA, q)
    for i in range(len(q)):
        ref = true_link_angles(PUMA, q[i], (1, 2), (0.02, -0.01), (0.003, 0.002), LOAD, g)
        np.testing.assert_allclose(mine[i], ref, atol=1e-12)


def test_a_prismatic_joint_has_no_moment():
    from probcal.model.arm import Arm, Joint
    arm = Arm("rp", [Joint("lift", type="prismatic", a=0.1, alpha=0.3),
                     Joint("j2", a=0.3, alpha=0.2), Joint("j3", a=0.2)])
    m = moment_arms(arm, np.random.default_rng(0).normal(size=(5, 3)), LOAD, DOWN)
    assert np.all(m[:, 0] == 0) and np.any(m[:, 1] != 0)


def _values(layout, keys, tracker, Ttb, markers, e):
    v = gtsam.Values()
    for j in range(layout.arm.n):
        v.insert(keys[j], layout.arm.params[layout.free_columns(j)])
    v.insert(tracker, gtsam.Pose3(Ttb))
    for k, p in markers.items():
        v.insert(k, p)
    v.insert(gtsam.symbol("e", 0), e)
    return v


@pytest.mark.parametrize("kind", ["group", "single", "orientation"])
def test_factor_jacobian_wrt_deflection_matches_central_differences(kind):
    """The deflection block of the pose and group factors (exact joint readings, so the
    whitening is constant) against central differences of the factor's error."""
    rng = np.random.default_rng(11)
    arm = PUMA
    N = 5
    q = rng.uniform(-1, 1, size=(N, arm.n))
    layout = ParamLayout(arm, np.ones(arm.n_params, dtype=bool))
    keys = [gtsam.symbol("d", j) for j in range(arm.n)]
    tk, ek = gtsam.symbol("t", 0), gtsam.symbol("e", 0)
    Ttb = make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    model = Deflection(joints=(1, 2, 4), load_point=LOAD)
    D = model.regressor(arm, q)
    e0 = np.array([0.03, 0.004, -0.02, 0.001, 0.05, -0.003])
    if kind == "group":
        mks = [gtsam.symbol("m", k) for k in range(3)]
        pts = {k: 0.1 * rng.normal(size=3) for k in mks}
        batch = PointGroupBatch(q, rng.normal(size=(N, 3, 3)), 1e-3, np.zeros(arm.n))
        f = make_group_factor(layout, batch, keys, tk, mks, deflection=(D, ek))
        markers = pts
    else:
        mk = gtsam.symbol("m", 0)
        ori = kind == "orientation"
        R = np.stack([so3_exp(rng.normal(size=3)) for _ in range(N)]) if ori else None
        batch = PoseBatch(q, rng.normal(size=(N, 3)), R, 1e-3, 1e-3, np.zeros(arm.n))
        f = make_pose_factor(layout, batch, keys, tk, mk, deflection=(D, ek))
        markers = {mk: gtsam.Pose3(make_transform(so3_exp(rng.normal(size=3)),
                                                  0.1 * rng.normal(size=3)))
                   if ori else 0.1 * rng.normal(size=3)}
    linear = f.linearize(_values(layout, keys, tk, Ttb, markers, e0))   # keep: A is a view
    block = np.array(linear.getA()[:, -model.size:])
    num = np.empty_like(block)
    for k in range(model.size):
        d = np.zeros(model.size)
        d[k] = 1e-6
        hi = f.unwhitenedError(_values(layout, keys, tk, Ttb, markers, e0 + d))
        lo = f.unwhitenedError(_values(layout, keys, tk, Ttb, markers, e0 - d))
        num[:, k] = (np.asarray(hi) - np.asarray(lo)) / 2e-6
    np.testing.assert_allclose(block, num, atol=1e-5 * max(1.0, np.abs(num).max()))


def simulated(rng, n_poses, c, b, sigma=5e-5, joints=(1, 2),
              low=(-150, -100, -120, -200, -90, -200), high=(150, 100, 120, 200, 90, 200)):
    """Three point markers on the puma560 read at random poses (uniform in ``low`` ..
    ``high``, deg) by a tracker; the link angles are the readings deflected by (c, b) (the
    independent model above)."""
    q = rng.uniform(np.radians(low), np.radians(high), size=(n_poses, PUMA.n))
    Ttb = make_transform(so3_exp([0.1, -0.2, 0.3]), [1.5, -0.4, 0.2])
    pts = [np.array([0.05, 0.0, 0.1]), np.array([-0.04, 0.03, 0.13]),
           np.array([0.01, -0.06, 0.11])]
    load = np.mean(pts, axis=0)
    rows = []
    for i in range(n_poses):
        ql = true_link_angles(PUMA, q[i], joints, c, b, load, DOWN)
        Tn = chain(PUMA, ql)[-1]
        for k, p in enumerate(pts):
            x = (Ttb @ Tn @ np.r_[p, 1.0])[:3] + sigma * rng.normal(size=3)
            rows.append({"pose": i, "tracker": "lt", "marker": f"m{k}",
                         **dict(zip(PUMA.joint_names, q[i])), "x": x[0], "y": x[1],
                         "z": x[2]})
    sensors = default_sensors()
    sensors.poses["position_sigma"] = sigma
    sensors.joints["sigma"] = 1e-7
    return Dataset(PUMA, Frames(), sensors, poses=pd.DataFrame(rows))


C_TRUE, B_TRUE = (0.02, -0.012), (0.002, 0.0015)


def test_simulated_compliance_and_backlash_are_recovered():
    """Truth from the independent model: the estimates are within 4 sigma of it and the
    fit is consistent with the stated noise; without the deflection model it is not."""
    ds = simulated(np.random.default_rng(5), 60, C_TRUE, B_TRUE)
    r = calibrate(ds, deflection=["j2", "j3"])
    p = r.parameters.set_index("name")
    truth = {"deflection.j2.compliance": C_TRUE[0], "deflection.j2.backlash": B_TRUE[0],
             "deflection.j3.compliance": C_TRUE[1], "deflection.j3.backlash": B_TRUE[1]}
    for name, v in truth.items():
        assert p.loc[name, "identifiable"]
        assert abs(p.loc[name, "estimate"] - v) < 4 * p.loc[name, "std"], name
        assert p.loc[name, "std"] < 0.1 * abs(v), name
    assert 1e-3 < r.fit["p_value"] < 0.999, r.fit["p_value"]
    assert r.deflection.joints == (1, 2)
    rigid = calibrate(ds)
    assert rigid.fit["p_value"] < 1e-6
    assert rigid.fit["position_rms_after"]["open-loop"] > \
        5 * r.fit["position_rms_after"]["open-loop"]


def test_result_folder_round_trip_and_evaluate(tmp_path):
    """deflection.yaml and the parameters.csv rows are written in the result's units, read
    back to the same model, and evaluate applies it: its errors on held-out poses of the
    same truth are at the noise, and its predicted uncertainty counts the deflection."""
    from probcal.dataset import write as write_dataset
    from probcal.evaluation import evaluate
    from probcal.results import load_result, write_result
    rng = np.random.default_rng(8)
    ds = simulated(rng, 50, C_TRUE, B_TRUE)
    r = calibrate(ds, deflection=["j2", "j3"])
    write_result(r, tmp_path / "R")
    loaded = load_result(tmp_path / "R")
    d = loaded["deflection"]
    assert d.joints == r.deflection.joints
    np.testing.assert_allclose(d.values, r.deflection.values, rtol=1e-12)
    np.testing.assert_allclose(d.load_point, r.deflection.load_point, rtol=1e-12)
    p = loaded["parameters"].set_index("name")
    # compliance in the file's units (puma560: m, deg): deg per m
    assert p.loc["deflection.j2.compliance", "estimate"] == pytest.approx(
        np.degrees(r.deflection.values[0]), rel=1e-12)
    held = simulated(np.random.default_rng(9), 30, C_TRUE, B_TRUE)
    write_dataset(held, tmp_path / "D")
    ev = evaluate(tmp_path / "R", _load(tmp_path / "D"), uncertainty="stated")
    assert ev.summary["all"]["position_rmse"] < 2.5 * 5e-5 * np.sqrt(3)
    assert 0.55 < ev.coverage["mahalanobis"][1] < 0.85
    # the rigid part alone is the arm at the fitted poses' mean deflection: on held-out
    # poses of the same truth nearly as good as a rigid fit, and better than the arm at
    # no deflection (the rigid part without a reference, as earlier versions wrote it)
    from probcal.analysis.metrics import heldout_errors
    from probcal.model.deflection import arm_in_reference
    rigid = calibrate(ds)
    none = Deflection(joints=r.deflection.joints, load_point=LOAD)      # no reference
    rms = {label: np.sqrt(np.mean(heldout_errors(arm, fr, held.poses)["position_error"] ** 2))
           for label, arm, fr in (
               ("fit", rigid.arm, rigid), ("part", r.arm, r),
               ("no reference", arm_in_reference(r.arm, r.deflection, none), r))}
    assert rms["part"] < 1.5 * rms["fit"] and rms["part"] < 0.95 * rms["no reference"], rms
    # evaluate --without-deflection scores that rigid part from the folder alone, with the
    # marginal covariance of the rigid parameters
    alone = evaluate(tmp_path / "R", _load(tmp_path / "D"), uncertainty="stated",
                     without_deflection=True)
    assert alone.summary["all"]["position_rmse"] == pytest.approx(rms["part"], rel=1e-9)
    assert alone.summary["all"]["position_rmse"] > 2 * ev.summary["all"]["position_rmse"]
    assert any("deflection.yaml ignored" in n for n in alone.notes)
    cov = load_result(tmp_path / "R", without_deflection=True)["covariance"]
    full = loaded["covariance"]
    assert not any(n.startswith("deflection.") for n in cov.index)
    np.testing.assert_array_equal(cov.to_numpy(), full.loc[cov.index, cov.index].to_numpy())
    write_result(rigid, tmp_path / "R-rigid")
    with pytest.raises(CalibrationError, match="needs a result with a deflection model"):
        evaluate(tmp_path / "R-rigid", _load(tmp_path / "D"), without_deflection=True)
    # without deflection.yaml the folder is a rigid model and much worse
    (tmp_path / "R" / "deflection.yaml").unlink()
    with pytest.raises(Exception, match="deflection"):
        load_result(tmp_path / "R")


def _load(path):
    from probcal.dataset import load
    return load(path)


def test_the_reference_is_a_reparametrization_of_the_independent_model():
    """A model with a reference (mbar, tbar) and an arm whose deflecting joints' offsets
    are larger by the mean deflection predicts the same link geometry as the independent
    model without one; the arm alone is then the arm at the mean deflection."""
    from dataclasses import replace
    from probcal.model.deflection import arm_in_reference
    rng = np.random.default_rng(4)
    q = rng.uniform(-2, 2, size=(20, PUMA.n))
    c, b = (0.02, -0.012), (0.002, 0.0015)
    plain = Deflection(joints=(1, 2), load_point=LOAD, values=[c[0], b[0], c[1], b[1]])
    centred = plain.centred(PUMA, q)
    arm = arm_in_reference(PUMA, plain, centred)          # offsets + the mean deflection
    D = centred.regressor(arm, q)
    assert np.abs(D.mean(axis=0)).max() < 1e-12          # its columns have mean 0 over q
    dbar = centred.mean_deflection(PUMA.n)
    np.testing.assert_allclose([arm.joints[j].theta_offset - PUMA.joints[j].theta_offset
                                for j in range(PUMA.n)], dbar, atol=1e-15)
    assert abs(dbar[1]) > 1e-3 and abs(dbar[2]) > 1e-4
    ql = centred.link_angles(arm, q, D)
    for i in range(len(q)):
        want = chain(PUMA, true_link_angles(PUMA, q[i], (1, 2), c, b, LOAD, DOWN))
        got = chain(arm, ql[i])
        np.testing.assert_allclose(got[-1], want[-1], atol=1e-12)
    # and back: the plain model is the centred one in no reference
    zero = replace(centred, reference=np.zeros(4))
    back = arm_in_reference(arm, centred, zero)
    np.testing.assert_allclose(back.params, PUMA.params, atol=1e-15)


def test_deflection_yaml_round_trip_in_other_units_and_its_errors():
    model = Deflection(joints=(1, 2), load_point=LOAD, values=[0.02, 0.003, -0.01, 0.002],
                       reference=[-0.2, -0.6, 0.03, 0.1])
    for units in (Units("mm", "deg"), Units("m", "rad")):
        back = from_dict(to_dict(model, PUMA, units), PUMA)
        np.testing.assert_allclose(back.values, model.values, rtol=1e-12)
        np.testing.assert_allclose(back.reference, model.reference, rtol=1e-12)
        np.testing.assert_allclose(back.load_point, model.load_point, rtol=1e-12)
        assert back.smoothing == pytest.approx(model.smoothing)
    good = to_dict(model, PUMA, Units("mm", "deg"))
    assert good["joints"]["j2"]["mean_moment"] == pytest.approx(-200.0)     # mm
    older = {**good, "joints": {"j2": {"compliance": 0.1, "backlash": 0.2}}}   # no means
    assert not from_dict(older, PUMA).reference.any()
    bad_cases = [({"joints": {"j9": {"compliance": 0, "backlash": 0}}}, "j9"),
                 ({"gravity": [0, 0, 0]}, "gravity"),
                 ({"smoothing": -1}, "smoothing"),
                 ({"load_point": [1, 2]}, "load_point"),
                 ({"joints": {"j2": {"compliance": "x", "backlash": 0}}}, "must be a number"),
                 ({"joints": {"j2": {"compliance": 0.1, "backlash": True}}}, "must be a number"),
                 ({"smoothing": True}, "smoothing must be a number"),
                 ({"gravity": [0, 0, True]}, "gravity"),
                 ({"units": {}}, "units must give exactly"),
                 ({"units": {"length": "mm"}}, "units must give exactly"),
                 ({"units": {"lenght": "mm", "angle": "deg"}}, "units must give exactly"),
                 ({"extra": 1}, "unknown keys"),
                 ({"joints": {"j2": {"compliance": 0.1, "backlash": 0, "mean_tanh": 1.5}}},
                  "mean_tanh must be within"),
                 ({"joints": {"j2": {"compliance": 0.1, "backlash": 0, "mean_moment": None}}},
                  "mean_moment must be a number"),
                 ({"joints": {"j2": {"compliance": 0.1, "backlash": 0, "offset": 1}}},
                  "nothing else")]
    from probcal.errors import DatasetError
    for change, word in bad_cases:
        with pytest.raises(DatasetError, match=word):
            from_dict({**good, **change}, PUMA, "deflection.yaml")


def test_a_term_the_poses_cannot_determine_is_refused():
    """j1's axis is vertical: the weight never has a moment about it."""
    ds = simulated(np.random.default_rng(2), 20, C_TRUE, B_TRUE)
    q = ds.poses.drop_duplicates("pose")[PUMA.joint_names].to_numpy(float)
    model = Deflection(joints=(0,), load_point=LOAD)
    assert len(undetermined_terms(model, PUMA, model.regressor(PUMA, q))) == 2
    with pytest.raises(CalibrationError, match="j1 compliance: not determined"):
        calibrate(ds, deflection=["j1"])


def test_command_line(tmp_path, capsys):
    from probcal.dataset import write as write_dataset
    ds = simulated(np.random.default_rng(4), 40, C_TRUE, B_TRUE)
    write_dataset(ds, tmp_path / "D")
    out = tmp_path / "R"
    assert main(["calibrate", str(tmp_path / "D"), "--out", str(out),
                 "--deflection", "j2,j3"]) == 0
    text = capsys.readouterr().out
    assert "deflection j2.compliance:" in text and "4 joint deflection" in text
    d = yaml.safe_load((out / "deflection.yaml").read_text())
    assert set(d["joints"]) == {"j2", "j3"}
    for args, msg in [(["--deflection", "j9"], "'j9', not a joint"),
                      (["--deflection", "j1"], "j1 compliance: not determined"),
                      (["--deflection", "j2", "--gravity", "0,0,0"], "--gravity must be"),
                      (["--gravity", "0,0,-1"], "--gravity has no effect"),
                      (["--deflection", " , "], "names no joint"),
                      (["--deflection", "j2", "--gravity", "0,0,1e-320"], "--gravity must be"),
                      (["--deflection", "auto", "--methods", "cpa"], "cpa")]:
        assert main(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "X"),
                     *args]) != 0
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, err
        assert not (tmp_path / "X").exists()


def test_a_tiny_gravity_vector_is_normalised_without_underflow():
    model = Deflection(joints=(1,), load_point=LOAD, gravity=[0, 0, -1e-320])
    np.testing.assert_allclose(model.gravity, DOWN)
    with pytest.raises(ValueError, match="gravity"):
        Deflection(joints=(1,), load_point=LOAD, gravity=[0, 0, 0])


def test_auto_with_a_prior_rung_records_the_variance_factor_its_fit_used(tmp_path):
    """--deflection auto refits the prior rung with the deflection: fit.yaml's model entry
    (which --predictive-cv and evaluate --uncertainty cv read) is that fit's, not the rigid
    one's. On honest data the deflected fit's s0 is about 1, the rigid one's far above."""
    from probcal.dataset import write as write_dataset
    write_dataset(simulated(np.random.default_rng(14), 40, C_TRUE, B_TRUE), tmp_path / "D")
    write_dataset(simulated(np.random.default_rng(15), 30, C_TRUE, B_TRUE), tmp_path / "V")
    out = tmp_path / "R"
    assert main(["calibrate", str(tmp_path / "D"), "--out", str(out), "--quiet",
                 "--model", "prior", "--prior", "1mm,0.5deg", "--validation",
                 str(tmp_path / "V"), "--deflection", "auto", "--predictive-cv"]) == 0
    fit = yaml.safe_load((out / "fit.yaml").read_text())
    assert set(fit["deflection_selection"]["chosen"]) >= {"j2", "j3"}
    assert fit["model"]["name"] == "prior"
    assert fit["model"]["variance_factor"] < 1.5
    assert 0.6 < fit["predictive_variance"]["factor"] < 1.6


def test_deflection_needs_the_open_loop_method(tmp_path, capsys):
    assert main(["simulate", "--arm", "puma560", "--methods", "open-loop,cpa", "--seed", "1",
                 "--out", str(tmp_path / "D")]) == 0
    capsys.readouterr()
    for d in ("auto", "j2"):
        assert main(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "X"),
                     "--methods", "cpa", "--deflection", d]) == 2
        err = capsys.readouterr().err
        assert "needs the open-loop method (--methods leaves it out)" in err, err
        assert "Traceback" not in err and not (tmp_path / "X").exists()


def test_simulate_tool_deflection_matches_the_independent_model_and_is_recovered(tmp_path):
    """probcal simulate --tool-deflection: the written marker positions equal the
    independent model (plain DH of truth/arm.yaml at the deflected angles, truth frames)
    to the noise; calibrate --deflection recovers truth/deflection.yaml within 4 sigma."""
    from probcal.dataset import load
    assert main(["simulate", "--arm", "puma560", "--methods", "open-loop", "--markers", "3",
                 "--seed", "2", "--poses", "120", "--out", str(tmp_path / "D"),
                 "--tool-deflection", "j2=0.02,0.002", "j3=-0.012,0.0015"]) == 0
    ds = load(tmp_path / "D")
    td, arm, fr = ds.truth_deflection, ds.truth_arm, ds.truth_frames
    assert td.joints == (1, 2)
    np.testing.assert_allclose(td.values, [0.02, 0.002, -0.012, 0.0015], rtol=1e-12)
    tracker = next(iter(fr.trackers.values()))
    load_point = np.mean([fr.markers[m][:3, 3] for m in fr.markers], axis=0)
    np.testing.assert_allclose(td.load_point, load_point, atol=1e-12)
    err = []
    for _, row in ds.poses.iterrows():
        q = row[arm.joint_names].to_numpy(float)
        ql = true_link_angles(arm, q, (1, 2), (0.02, -0.012), (0.002, 0.0015), load_point,
                              DOWN)
        p = (tracker @ chain(arm, ql)[-1] @ fr.markers[row["marker"]])[:3, 3]
        err.append(p - row[["x", "y", "z"]].to_numpy(float))
    sigma = ds.sensors.poses["position_sigma"]
    assert np.sqrt(np.mean(np.square(err))) < 1.5 * np.hypot(sigma, 1e-5)   # joint noise too
    assert main(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "R"), "--quiet",
                 "--deflection", "j2,j3"]) == 0
    p = pd.read_csv(tmp_path / "R" / "parameters.csv").set_index("name")
    scale = {"compliance": np.pi / 180, "backlash": np.pi / 180}      # deg/m and deg
    for (name, term), v in zip([("j2", "compliance"), ("j2", "backlash"),
                                ("j3", "compliance"), ("j3", "backlash")], td.values):
        row = p.loc[f"deflection.{name}.{term}"]
        assert abs(row["estimate"] * scale[term] - v) < 4 * row["std"] * scale[term], name
    for bad, msg in [("j2=0.1", "JOINT=COMPLIANCE,BACKLASH"), ("j9=0.1,0", "'j9', not a joint")]:
        assert main(["simulate", "--arm", "puma560", "--out", str(tmp_path / "X"),
                     "--tool-deflection", bad]) == 2
        assert not (tmp_path / "X").exists()


def test_a_term_the_poses_cannot_determine_is_held_at_zero_and_reported(tmp_path, capsys):
    """j2 kept between -90 and -50 deg: the weight's moment about it never changes sign, so
    its backlash is only a constant offset (absorbed by j2's theta_offset). It is held at 0,
    reported not identifiable with the reason, and the compliance is still recovered."""
    from probcal.dataset import write as write_dataset
    from probcal.results import load_result, write_result
    ds = simulated(np.random.default_rng(6), 60, (0.02,), (0.002,), joints=(1,),
                   low=(-150, -90, -20, -200, -90, -200), high=(150, -50, 20, 200, 90, 200))
    r = calibrate(ds, deflection=["j2"])
    p = r.parameters.set_index("name")
    assert not p.loc["deflection.j2.backlash", "identifiable"]
    assert np.isnan(p.loc["deflection.j2.backlash", "std"])
    assert p.loc["deflection.j2.backlash", "estimate"] == 0.0
    assert "hardly changes sign" in r.fit["held"]["deflection.j2.backlash"]
    c = p.loc["deflection.j2.compliance"]
    assert c["identifiable"] and abs(c["estimate"] - 0.02) < 4 * c["std"]
    assert 1e-3 < r.fit["p_value"] < 0.999
    names = list(r.parameters["name"])
    assert names.index("deflection.j2.backlash") == names.index("deflection.j2.compliance") + 1
    write_result(r, tmp_path / "R")
    back = load_result(tmp_path / "R")
    assert "deflection.j2.backlash" not in back["covariance"].index
    write_dataset(ds, tmp_path / "D")
    assert main(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "R2"),
                 "--deflection", "j2"]) == 0
    assert "deflection j2.backlash: held at 0 (not determined" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "R2"), str(tmp_path / "D")]) == 0


def test_auto_deflection_with_auto_model_chooses_them_again_together():
    """A tool deflection at j2 makes the deflection-free fits' error large, so the first
    round of choices takes the flange rung (every rung scores alike under that error); the
    model chosen again with j2 in it is the prior rung, which is consistent with the
    stated noise and the truth; fit.yaml lists both rounds and which won."""
    from probcal.analysis.consistency import comparable_truth, trial_scores
    from probcal.arms import builtin_arm
    from probcal.choices import Choices, calibrate_with
    from probcal.simulate import simulate
    ds = simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 2, poses=60, markers=3,
                  tool_deflection=(("j2", 0.02, 0.002),))
    result = calibrate_with(ds, Choices(model="auto", deflection="auto", folds=3)).result
    rounds = result.fit["choice_rounds"]
    assert rounds[0]["model"] == "flange" and rounds[0]["chosen"] is False
    best = [r for r in rounds if r["chosen"]]
    assert len(best) == 1 and best[0]["model"].startswith("prior")
    assert best[0]["deflection"] == ["j2"] and best[0]["score_rmse"] < 0.5 * rounds[0]["score_rmse"]
    assert result.fit["model"]["name"] == "prior"
    assert [result.arm.joints[j].name for j in result.deflection.joints] == ["j2"]
    assert result.fit["p_value"] > 1e-3
    # the terminal's table prints the prior's tolerance in mm (fit.yaml: the arm's m)
    from probcal.choices import rounds_text
    tol = best[0]["tolerance"]
    assert best[0]["model"] == f"prior {tol['length']:.4g} m / {tol['angle']:.4g} deg"
    shown = f"prior {tol['length'] * 1000:.4g} mm / {tol['angle']:.4g} deg"
    assert shown in rounds_text(rounds, ds.arm.units)
    scores = trial_scores(result.parameters, result.covariance,
                          comparable_truth(ds, result.deflection), result.arm)
    assert scores["nees"] < 3 * scores["nees_dof"], scores


def test_the_reference_is_left_out_where_it_would_move_the_nominal():
    """A deflecting joint whose offset is held at nominal, or pulled to it by a tolerance
    prior, keeps no reference: there 'nominal' stays the arm at no deflection (CAD, a
    simulator's truth), as in earlier versions; a free offset gets one."""
    ds = simulated(np.random.default_rng(5), 40, C_TRUE, B_TRUE)
    free = calibrate(ds, deflection=["j2", "j3"]).deflection.reference
    assert np.all(free != 0)
    hold = np.zeros(PUMA.n_params, dtype=bool)
    hold[PUMA.param_names.index("j2.theta_offset")] = True
    held = calibrate(ds, deflection=["j2", "j3"], hold=hold).deflection.reference
    assert np.all(held[:2] == 0) and np.all(held[2:] != 0)
    prior = calibrate(ds, deflection=["j2", "j3"], dh_prior_sigma=(1e-3, 1e-3))
    assert not prior.deflection.reference.any()


def test_a_deflection_yaml_that_parameters_csv_does_not_agree_with_is_refused(tmp_path):
    """deflection.yaml edited (a value, its units) or mixed in from another result is an
    error naming the file, not a silently wrong prediction; so is a deflection row whose
    nominal is not 0."""
    from probcal.errors import DatasetError
    from probcal.results import load_result, write_result
    import shutil
    r = calibrate(simulated(np.random.default_rng(8), 40, C_TRUE, B_TRUE), deflection=["j2"])
    write_result(r, tmp_path / "R")
    load_result(tmp_path / "R")                                   # as written: agrees
    text = (tmp_path / "R" / "deflection.yaml").read_text()
    data = yaml.safe_load(text)
    edits = {"value": lambda d: d["joints"]["j2"].update(compliance=50.0),
             "units": lambda d: d["units"].update(angle="rad")}
    for what, edit in edits.items():
        bad = shutil.copytree(tmp_path / "R", tmp_path / what)
        d = yaml.safe_load(text)
        edit(d)
        (bad / "deflection.yaml").write_text(yaml.safe_dump(d))
        with pytest.raises(DatasetError, match="deflection.j2.compliance.*deflection.yaml "
                                               "holds.*not of one result"):
            load_result(bad)
    bad = shutil.copytree(tmp_path / "R", tmp_path / "nominal")
    p = pd.read_csv(bad / "parameters.csv")
    p.loc[p["name"] == "deflection.j2.backlash", "nominal"] = 0.5
    p.to_csv(bad / "parameters.csv", index=False)
    with pytest.raises(DatasetError, match="deflection.j2.backlash has nominal 0.5"):
        load_result(bad)
    assert data["units"]["angle"] != "rad"      # the units edit changed something


def test_a_deflection_term_that_took_a_held_dh_parameters_place_has_no_std(tmp_path):
    """The deflection terms are judged before the DH columns; on poses too few to tell
    them apart, the DH parameters they stand in for are held, so the terms' values depend
    on those held nominals: reported as estimated in combination, with no std."""
    from probcal.identifiability import find_identifiable
    rng = np.random.default_rng(3)
    frames, dh = rng.normal(size=(30, 4)), rng.normal(size=(30, 3))
    term = dh[:, 1] + 0.5 * dh[:, 2]                  # a DH combination exactly
    ident = find_identifiable(np.column_stack([frames, term]), dh, model_columns=[4])
    assert not ident.free.all() and set(ident.model_aliases) == {4}
    alone = find_identifiable(np.column_stack([frames, rng.normal(size=30)]), dh,
                              model_columns=[4])
    assert ident.free.sum() == 2 and alone.free.all() and not alone.model_aliases
    # end to end: sarcos5, 3 poses of 3 markers, deflection of j2
    from probcal.simulate import simulate
    ds = simulate(resolve_arm("sarcos5"), ["open-loop"], "ideal", 1, poses=3, markers=3,
                  tool_deflection=(("j2", 0.02, 0.002),))
    r = calibrate(ds, deflection=["j2"])
    p = r.parameters.set_index("name")
    terms = [n for n in p.index if n.startswith("deflection.")]
    assert terms and not p.loc[terms, "identifiable"].any()
    assert p.loc[terms, "std"].isna().all() and not set(terms) & set(r.covariance.index)
    assert set(terms) <= set(r.fit["combined"])
    assert all("in combination with" in r.fit["held"][n] for n in terms)

    # its rigid part is scored with its uncertainty (the terms are not in that model)
    from probcal.dataset import write as write_dataset
    from probcal.evaluation import evaluate
    from probcal.results import write_result
    write_result(r, tmp_path / "R")
    write_dataset(ds, tmp_path / "D")
    alone = evaluate(tmp_path / "R", tmp_path / "D", without_deflection=True)
    assert alone.coverage is not None, alone.notes
