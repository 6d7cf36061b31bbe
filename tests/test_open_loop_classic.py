"""Open-loop least squares (scipy baseline) and closed-form registration."""
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from probcal.analysis.metrics import error_summary, heldout_errors
from probcal.classic.open_loop import (OpenLoopLSQ, _Problem, _rpy_rate_from_body,
                                       fit_open_loop, pose_data, so3_right_jacobian,
                                       so3_right_jacobian_inv)
from probcal.classic.registration import initial_open_loop_frames, kabsch
from probcal.errors import CalibrationError
from probcal.model.arm import Arm, Joint
from probcal.model.kinematics import forward
from probcal.spatial import (make_transform, matrix_to_quat, matrix_to_rpy, quat_to_matrix,
                             so3_exp, so3_log)

D = np.pi / 180
SENS = {"poses": {"position_sigma": 1e-4, "orientation_sigma": 1e-3}}


# --- test arms -------------------------------------------------------------------------
def generic6():
    """6R with no parallel or intersecting special structure."""
    return Arm("gen6", (Joint("j1", a=0.05, d=0.3, alpha=80 * D),
                        Joint("j2", a=0.4, d=0.05, alpha=20 * D),
                        Joint("j3", a=0.03, d=0.12, alpha=-85 * D),
                        Joint("j4", a=0.01, d=0.4, alpha=95 * D),
                        Joint("j5", a=0.02, d=0.01, alpha=-80 * D),
                        Joint("j6", a=0.01, d=0.06, alpha=10 * D)))


def puma(hayati=False):
    """PUMA 560 geometry; joints 2 and 3 are parallel (alpha_2 = 0)."""
    j2 = (Joint("j2", a=0.4318, alpha=0.0, beta=0.0) if hayati
          else Joint("j2", a=0.4318, d=0.0, alpha=0.0))
    return Arm("puma", (Joint("j1", alpha=90 * D), j2,
                        Joint("j3", a=0.0203, d=0.15, alpha=-90 * D),
                        Joint("j4", d=0.4318, alpha=90 * D),
                        Joint("j5", alpha=-90 * D),
                        Joint("j6", d=0.0563)))


def prismatic3():
    """generic6 with joint 3 prismatic (RRPRRR)."""
    js = list(generic6().joints)
    js[2] = replace(js[2], type="prismatic", limits=(0.1, 0.5))
    return Arm("rrprrr", tuple(js))


LAST4 = ["j6.theta_offset", "j6.d", "j6.a", "j6.alpha"]
BASE2 = ["j1.theta_offset", "j1.d"]


def perturb(arm, rng, length=1e-3, angle=1e-3, keep=()):
    p = arm.params.copy()
    for i, (name, kind) in enumerate(zip(arm.param_names, arm.param_kinds)):
        if name not in keep:
            p[i] += rng.normal() * (length if kind == "length" else angle)
    return arm.with_params(p)


def random_frames(rng, trackers, markers):
    tr = {t: make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 2.0)
          for t in trackers}
    mk = {m: make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 0.1)
          for m in markers}
    return tr, mk


def simulate(arm, rng, frames, n_poses=100, markers=None, sp=0.0, so=0.0, q=None):
    """poses DataFrame (SI). ``markers``: name -> has orientation; trackers alternate."""
    trackers, mk = frames
    markers = markers or {m: False for m in mk}
    lim = arm.limits()
    if q is None:
        q = rng.uniform(lim[:, 0], lim[:, 1], size=(n_poses, arm.n))
    n_poses = len(q)
    T0n = forward(arm, q)
    tnames = list(trackers)
    parts = []
    for m, ori in markers.items():
        tsel = np.arange(n_poses) % len(tnames)
        Tt = np.array([trackers[t] for t in tnames])[tsel]
        T = Tt @ T0n @ mk[m]
        df = pd.DataFrame(q, columns=arm.joint_names)
        df.insert(0, "pose", np.arange(n_poses))
        xyz = T[:, :3, 3] + rng.normal(size=(n_poses, 3)) * sp
        df["x"], df["y"], df["z"] = xyz.T
        quat = np.full((n_poses, 4), np.nan)
        if ori:
            quat = matrix_to_quat(T[:, :3, :3] @ so3_exp(rng.normal(size=(n_poses, 3)) * so))
        df["qw"], df["qx"], df["qy"], df["qz"] = quat.T
        df["tracker"] = np.array(tnames)[tsel]
        df["marker"] = m
        parts.append(df)
    out = pd.concat(parts, ignore_index=True)
    if not any(markers.values()):
        out = out.drop(columns=["qw", "qx", "qy", "qz"])
    return out


def xyz_of(df):
    return df[["x", "y", "z"]].to_numpy()


# --- registration ------------------------------------------------------------------------
def test_kabsch_recovers_a_rigid_transform_and_is_proper():
    rng = np.random.default_rng(0)
    T = make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    A = rng.normal(size=(10, 3))
    B = A @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(kabsch(A, B), T, atol=1e-12)
    # a mirror image has no proper rotation that fits: the result is still a rotation
    Rm = kabsch(A, A * [1, 1, -1])[:3, :3]
    assert np.isclose(np.linalg.det(Rm), 1.0)
    np.testing.assert_allclose(Rm.T @ Rm, np.eye(3), atol=1e-12)


def test_kabsch_weights_equal_repeated_points():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 3))
    B = A + rng.normal(size=(6, 3)) * 0.1
    w = np.array([1, 2, 3, 1, 1, 2])
    np.testing.assert_allclose(kabsch(A, B, w), kabsch(np.repeat(A, w, 0), np.repeat(B, w, 0)),
                               atol=1e-12)


@pytest.mark.parametrize("A", [np.eye(3)[:2],                                  # 2 points
                               np.outer(np.arange(5.0), [1.0, 2.0, 3.0])])     # collinear
def test_kabsch_degenerate_point_sets_raise(A):
    with pytest.raises(CalibrationError, match="at least 3|collinear"):
        kabsch(A, A + 1.0)


def test_kabsch_collinear_targets_raise():
    A = np.random.default_rng(2).normal(size=(5, 3))
    with pytest.raises(CalibrationError, match="the measured points are collinear"):
        kabsch(A, np.outer(np.arange(5.0), [0, 0, 1.0]))


@pytest.mark.parametrize("make", [generic6, puma, prismatic3])
def test_initial_frames_converge_from_a_zero_marker_guess(make):
    rng = np.random.default_rng(3)
    arm = make()
    tr, mk = random_frames(rng, ["t"], ["m"])
    df = simulate(arm, rng, (tr, mk), n_poses=40)
    T, p = initial_open_loop_frames(arm, df[arm.joint_names].to_numpy(), xyz_of(df))
    np.testing.assert_allclose(T, tr["t"], atol=1e-10)
    np.testing.assert_allclose(p, mk["m"][:3, 3], atol=1e-10)


# --- Jacobians ---------------------------------------------------------------------------
def test_so3_right_jacobians():
    rng = np.random.default_rng(4)
    for w in (rng.normal(size=3), rng.normal(size=3) * 1e-8):
        dw = rng.normal(size=3) * 1e-7
        lhs = so3_log(so3_exp(w).T @ so3_exp(w + dw))
        np.testing.assert_allclose(lhs, so3_right_jacobian(w) @ dw, atol=1e-12)
        d = rng.normal(size=3) * 1e-7
        np.testing.assert_allclose(so3_log(so3_exp(w) @ so3_exp(d)) - w,
                                   so3_right_jacobian_inv(w) @ d, atol=1e-12)
        np.testing.assert_allclose(so3_right_jacobian(w) @ so3_right_jacobian_inv(w), np.eye(3),
                                   atol=1e-12)


@pytest.mark.parametrize("make", [generic6, lambda: puma(True), prismatic3])
def test_residual_jacobian_matches_central_differences(make):
    rng = np.random.default_rng(5)
    nom = make()
    frames = random_frames(rng, ["a", "b"], ["pt", "pose"])
    df = simulate(perturb(nom, rng), rng, frames, n_poses=15, markers={"pt": False, "pose": True},
                  sp=1e-3, so=1e-2)
    data = pose_data(nom, df)
    prob = _Problem(nom, data, np.array([frames[0][t] for t in data.trackers]),
                    np.array([frames[1][m] for m in data.markers]), 1e-3, 1e-2)
    z = prob.z0 + rng.normal(size=prob.P) * 0.05      # away from the chart origin
    _, J = prob.evaluate(z, jac=True)
    h = 1e-6
    Jn = np.column_stack([(prob.evaluate(z + h * e, False)[0] - prob.evaluate(z - h * e, False)[0])
                          / (2 * h) for e in np.eye(prob.P)])
    assert J.shape == (prob.n_res, prob.P)
    np.testing.assert_allclose(J, Jn, atol=1e-6 * np.abs(Jn).max())


def test_rpy_rate_matrix_matches_differences():
    rng = np.random.default_rng(6)
    R = so3_exp(rng.normal(size=3))
    w = rng.normal(size=3) * 1e-7
    drpy = matrix_to_rpy(R @ so3_exp(w)) - matrix_to_rpy(R @ so3_exp(-w))
    np.testing.assert_allclose(drpy / 2, _rpy_rate_from_body(matrix_to_rpy(R)) @ w, atol=1e-13)


# --- identifiability -----------------------------------------------------------------------
@pytest.mark.parametrize("make, held", [
    # tracker frame absorbs joint 1's theta_offset and d (not a, alpha); the marker the last link
    (generic6, BASE2 + LAST4),
    # standard DH, parallel axes 2 and 3: only d_2 + d_3 matters, d_3 is held
    (puma, BASE2 + ["j3.d"] + LAST4),
    # the same arm with a Hayati link 2: nothing more is held
    (lambda: puma(True), BASE2 + LAST4),
    # a prismatic joint's axis can be moved freely: its a and the next joint's d are held
    (prismatic3, BASE2 + ["j3.a", "j4.d"] + LAST4),
])
@pytest.mark.parametrize("orientation", [False, True])
def test_unidentifiable_parameters_are_found_and_held(make, held, orientation):
    rng = np.random.default_rng(7)
    nom = make()
    frames = random_frames(rng, ["t"], ["m"])
    df = simulate(perturb(nom, rng), rng, frames, n_poses=60, markers={"m": orientation})
    est = OpenLoopLSQ().fit(nom, df, SENS)
    assert est.held_ == held
    assert set(est.estimated_) & set(nom.param_names) == set(nom.param_names) - set(held)
    for name in held:                                      # held at nominal
        i = nom.param_names.index(name)
        assert est.arm_.params[i] == nom.params[i]


# --- recovery --------------------------------------------------------------------------------
@pytest.mark.parametrize("make, keep, absorbing", [
    (generic6, (), []),
    (lambda: puma(True), (), []),
    (puma, ("j2.alpha",), ["j2.d"]),                        # exactly parallel truth: d_2 takes d_3
    (prismatic3, (), ["j2.d", "j2.a", "j3.d"]),             # these take the prismatic axis shift
])
def test_noise_free_exact_recovery(make, keep, absorbing):
    rng = np.random.default_rng(8)
    nom = make()
    true = perturb(nom, rng, keep=keep)
    frames = random_frames(rng, ["a", "b"], ["pt", "pose"])
    markers = {"pt": False, "pose": True}
    df = simulate(true, rng, frames, n_poses=80, markers=markers)
    est = OpenLoopLSQ().fit(nom, df, SENS)
    new = simulate(true, rng, frames, n_poses=50, markers=markers)
    xyz, R = est.predict(new)
    np.testing.assert_allclose(xyz, xyz_of(new), atol=1e-9)
    o = new["qw"].notna().to_numpy()
    Rm = quat_to_matrix(new.loc[o, ["qw", "qx", "qy", "qz"]].to_numpy())
    assert np.abs(so3_log(np.swapaxes(Rm, 1, 2) @ R[o])).max() < 1e-9
    exact = [n for n in nom.param_names if n not in est.held_ and n not in absorbing]
    idx = [nom.param_names.index(n) for n in exact]
    np.testing.assert_allclose(est.arm_.params[idx], true.params[idx], atol=1e-9)
    assert est.rms_position_ < 1e-10 and est.result_.converged


def test_noisy_fit_is_consistent_with_its_covariance():
    rng = np.random.default_rng(9)
    nom = generic6()
    true = perturb(nom, rng)
    frames = random_frames(rng, ["t"], ["m"])
    sp = 1e-4
    df = simulate(true, rng, frames, n_poses=300, sp=sp)
    res = fit_open_loop(nom, df, {"poses": {"position_sigma": sp}})
    # held-out error of the prediction (noise-free truth at new configurations)
    new = simulate(true, rng, frames, n_poses=200)
    summary = error_summary(heldout_errors(res.arm, res, new))
    assert summary["position_rmse"] < 0.5 * sp
    assert res.rms_position == pytest.approx(np.sqrt(3) * sp, rel=0.15)
    dof = res.n_residuals - len(res.estimated)
    lo, hi = stats.chi2.ppf([0.001, 0.999], dof) / dof
    assert lo < res.residual_variance_factor < hi
    # the DH error is a plausible draw from the a-priori covariance (chi^2 test)
    dh = [i for i, n in enumerate(res.estimated) if n in nom.param_names]
    names = [res.estimated[i] for i in dh]
    err = np.array([res.arm.params[nom.param_names.index(n)] - true.params[nom.param_names.index(n)]
                    for n in names])
    C = res.covariance[np.ix_(dh, dh)]
    m2 = err @ np.linalg.solve(C, err)
    assert m2 < stats.chi2.ppf(0.999, len(dh))
    assert np.all(np.abs(err) < 6 * np.sqrt(np.diag(C)))


def test_orientation_measurements_and_two_trackers():
    rng = np.random.default_rng(10)
    nom = puma(True)
    true = perturb(nom, rng)
    frames = random_frames(rng, ["a", "b"], ["m"])
    sp, so = 1e-4, 1e-3
    df = simulate(true, rng, frames, n_poses=300, markers={"m": True}, sp=sp, so=so)
    est = OpenLoopLSQ().fit(nom, df, {"poses": {"position_sigma": sp, "orientation_sigma": so}})
    assert est.rms_orientation_ == pytest.approx(np.sqrt(3) * so, rel=0.15)
    assert est.residual_variance_factor_ == pytest.approx(1.0, abs=0.1)
    assert any(n.startswith("marker.m.wx") for n in est.estimated_)
    new = simulate(true, rng, frames, n_poses=100, markers={"m": True})
    s = error_summary(heldout_errors(est.arm_, est.result_, new))
    assert s["position_rmse"] < sp and s["orientation_rmse"] < so


def test_robust_loss_resists_outliers():
    rng = np.random.default_rng(11)
    nom = generic6()
    true = perturb(nom, rng)
    frames = random_frames(rng, ["t"], ["m"])
    sp = 1e-4
    df = simulate(true, rng, frames, n_poses=200, sp=sp)
    bad = rng.choice(len(df), 10, replace=False)
    df.loc[bad, "x"] += 0.02                                  # 200 sigma outliers
    new = simulate(true, rng, frames, n_poses=100)
    errs = {}
    for robust in (None, "soft_l1"):
        est = OpenLoopLSQ(robust=robust).fit(nom, df, {"poses": {"position_sigma": sp}})
        errs[robust] = error_summary(heldout_errors(est.arm_, est.result_, new))["position_rmse"]
    assert errs["soft_l1"] < sp < errs[None]


def test_init_modes_and_given_frames():
    rng = np.random.default_rng(12)
    nom = generic6()
    true = perturb(nom, rng)
    frames = random_frames(rng, ["t"], ["m"])
    df = simulate(true, rng, frames, n_poses=60)
    ref = OpenLoopLSQ().fit(nom, df, SENS)
    # the dataset loader gives identity for frames not in frames.yaml: 'auto' registers them
    ident = {"trackers": {"t": np.eye(4)}, "markers": {"m": np.eye(4)}}
    auto = OpenLoopLSQ().fit(nom, df, SENS, ident)
    np.testing.assert_allclose(auto.arm_.params, ref.arm_.params, atol=1e-10)
    near = {"trackers": {"t": frames[0]["t"]}, "markers": {"m": frames[1]["m"]}}
    given = OpenLoopLSQ(init="frames").fit(nom, df, SENS, near)
    np.testing.assert_allclose(given.arm_.params, ref.arm_.params, atol=1e-9)
    np.testing.assert_allclose(given.result_.initial_base2tracker["t"], frames[0]["t"])
    with pytest.raises(ValueError, match="init"):
        OpenLoopLSQ(init="guess").fit(nom, df, SENS)


def test_dataset_objects_and_parameter_table():
    from probcal.dataset import Frames, default_sensors
    rng = np.random.default_rng(13)
    nom = puma(True)
    frames = random_frames(rng, ["t"], ["pt", "pose"])
    df = simulate(perturb(nom, rng), rng, frames, n_poses=80, markers={"pt": False, "pose": True},
                  sp=5e-5, so=1.745e-4)
    est = OpenLoopLSQ().fit(nom, df, default_sensors(), Frames())
    params, cov = est.result_.parameter_table()
    assert list(params.columns) == ["name", "nominal", "estimate", "std", "identifiable"]
    pose6 = ("x", "y", "z", "roll", "pitch", "yaw")
    expected = (nom.param_names + [f"tracker.t.{c}" for c in pose6]
                + [f"marker.pt.{c}" for c in "xyz"] + [f"marker.pose.{c}" for c in pose6])
    assert params["name"].tolist() == expected
    held = params.set_index("name").loc[est.held_]
    assert not held["identifiable"].any() and held["std"].isna().all()
    assert params.loc[~params.name.isin(est.held_), "std"].gt(0).all()
    assert list(cov.index) == params.loc[params.identifiable, "name"].tolist()
    # frame covariance: translation of T Exp(xi) moves by R v
    i = est.estimated_.index("tracker.t.vx")
    R = est.base2tracker_["t"][:3, :3]
    np.testing.assert_allclose(cov.loc[["tracker.t.x", "tracker.t.y", "tracker.t.z"],
                                       ["tracker.t.x", "tracker.t.y", "tracker.t.z"]].to_numpy(),
                               R @ est.covariance_[i:i + 3, i:i + 3] @ R.T, rtol=1e-10)
    # point marker coordinates are additive in frame n: same covariance
    j = est.estimated_.index("marker.pt.x")
    np.testing.assert_allclose(cov.loc["marker.pt.x", "marker.pt.x"], est.covariance_[j, j])


def test_bad_input_raises_one_line_errors():
    rng = np.random.default_rng(14)
    nom = generic6()
    df = simulate(nom, rng, random_frames(rng, ["t"], ["m"]), n_poses=20)
    with pytest.raises(CalibrationError, match="missing columns j3"):
        OpenLoopLSQ().fit(nom, df.drop(columns=["j3"]), SENS)
    with pytest.raises(CalibrationError, match="position_sigma"):
        OpenLoopLSQ().fit(nom, df, {"poses": {}})
    with pytest.raises(CalibrationError, match="orientation_sigma"):
        dfo = df.assign(qw=1.0, qx=0.0, qy=0.0, qz=0.0)
        OpenLoopLSQ().fit(nom, dfo, {"poses": {"position_sigma": 1e-4}})
    with pytest.raises(ValueError, match="robust"):
        OpenLoopLSQ(robust="l3").fit(nom, df, SENS)
    with pytest.raises(CalibrationError, match="at least 3"):     # registration needs 3
        OpenLoopLSQ().fit(nom, df.iloc[:2], SENS)
    # only joint 1 moves: the marker traces a circle; tracker rotation about its axis and
    # the marker's angle trade off, so the frames are not determined
    q = np.full((20, nom.n), 0.3)
    q[:, 0] = np.linspace(-2, 2, 20)
    one = simulate(nom, rng, random_frames(rng, ["t"], ["m"]), q=q)
    with pytest.raises(CalibrationError, match="do not determine the tracker and marker"):
        OpenLoopLSQ(init="frames").fit(nom, one, SENS)


def test_twenty_thousand_poses_vectorized():
    rng = np.random.default_rng(15)
    nom = puma(True)
    true = perturb(nom, rng)
    frames = random_frames(rng, ["t"], ["m"])
    df = simulate(true, rng, frames, n_poses=20000, sp=1e-4)
    est = OpenLoopLSQ(max_iterations=20).fit(nom, df, SENS)
    assert est.rms_position_ == pytest.approx(np.sqrt(3) * 1e-4, rel=0.05)
    assert est.n_iter_ <= 10
