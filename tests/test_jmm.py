"""Jacobian measurement closed form: J from torques and wrenches, screw axes, DH pipeline."""
import numpy as np
import pandas as pd
import pytest

from probcal.classic.jmm import (jacobian_from_velocities, jacobian_from_wrenches,
                                 jacobian_to_axes, jmm_calibrate, wrench_directions)
from probcal.dataset import Dataset, Frames, default_sensors
from probcal.errors import CalibrationError
from probcal.model import kinematics as kin
from probcal.model.arm import Arm, Joint
from probcal.spatial import invert_transform, pose_to_transform
from random_arms import random_arm

ARMS = {  # name: (n, Hayati joint index or None, prismatic joint index or None)
    "5dof": (5, None, None), "6dof": (6, None, None), "7dof": (7, None, None),
    "hayati": (6, 2, None), "prismatic": (6, None, 2)}
SCALE = np.array([20.0, 20.0, 20.0, 2.0, 2.0, 2.0])   # typical applied wrench, N and N m


def setup(name, seed):
    rng = np.random.default_rng(seed)
    n, hay, pri = ARMS[name]
    arm = random_arm(n, rng, hay, pri)
    q = rng.uniform(-1, 1, n)
    F2base = pose_to_transform(rng.uniform(-0.5, 0.5, 3), rng.uniform(-1, 1, 3))
    J = kin.geometric_jacobian(arm, q, F2base)[0]
    return rng, arm, q, F2base, J


def trials(J, k, rng, c=None):
    """Wrenches W (6, k) and torques T (n, k) = J^T W + c.

    For n < 6 the applied wrenches lie in the span of J's columns (where eq. 12 is
    exact) plus a constant preload."""
    n = J.shape[1]
    c = rng.normal(size=n) * 3 if c is None else c
    if n < 6:
        W = J @ rng.normal(size=(n, k)) * 10 + (rng.normal(size=6) * SCALE)[:, None]
    else:
        W = rng.normal(size=(6, k)) * SCALE[:, None]
    return W, J.T @ W + c[:, None], c


def axes_in_F(arm, q, F2base):
    d, p = kin.joint_axes(arm, q)
    base2F = invert_transform(F2base)
    return d @ base2F[:3, :3].T, p @ base2F[:3, :3].T + base2F[:3, 3]


# --- screw axes from Jacobian columns -----------------------------------------------------
@pytest.mark.parametrize("name", sorted(ARMS))
def test_screw_axes_from_geometric_jacobian(name):
    rng, arm, q, F2base, J = setup(name, 1)
    ax = jacobian_to_axes(J, [j.type for j in arm.joints])
    dirs, pts = axes_in_F(arm, q, F2base)
    assert np.allclose(ax.directions, dirs, atol=1e-12, rtol=0)
    assert np.allclose(ax.norms, 1.0, atol=1e-12)
    for i, j in enumerate(arm.joints):
        if j.is_prismatic:
            assert np.isnan(ax.pitches[i]) and np.all(ax.points[i] == 0)
            continue
        assert abs(ax.pitches[i]) < 1e-12
        # the point is on the true axis and is the axis point nearest F's origin
        assert np.linalg.norm(np.cross(ax.points[i] - pts[i], dirs[i])) < 1e-12
        assert abs(ax.points[i] @ dirs[i]) < 1e-12


# --- J from torques and wrenches ----------------------------------------------------------
@pytest.mark.parametrize("name", sorted(ARMS))
@pytest.mark.parametrize("method", ["lsq", "pairs", "bias"])
def test_jacobian_noise_free(name, method):
    rng, arm, q, F2base, J = setup(name, 2)
    W, T, c = trials(J, 14, rng)
    fit = jacobian_from_wrenches(T, W, method=method)
    assert np.allclose(fit.J, J, atol=1e-9, rtol=0)
    assert np.allclose(fit.c, c, atol=1e-9, rtol=0)
    assert np.max(np.abs(fit.residuals)) < 1e-9


def test_six_dof_equals_the_paper_inverse_and_the_augmented_least_squares():
    rng, arm, q, F2base, J = setup("6dof", 3)
    # eq. 8 with a bias trial: 7 trials, 6 differences, J^T = dT dW^-1
    W, T, c = trials(J, 7, rng)
    dT, dW = T[:, 1:] - T[:, [0]], W[:, 1:] - W[:, [0]]
    fit = jacobian_from_wrenches(T, W, method="bias", bias_trial=0)
    assert np.allclose(fit.J.T, dT @ np.linalg.inv(dW), atol=1e-12, rtol=1e-12)
    # the default: [J^T c] = T Wa^T (Wa Wa^T)^-1 with Wa = [W; 1^T]
    W, T, c = trials(J, 11, rng)
    T_noisy = T + rng.normal(scale=0.05, size=T.shape)
    Wa = np.vstack([W, np.ones(W.shape[1])])
    X = T_noisy @ Wa.T @ np.linalg.inv(Wa @ Wa.T)
    fit = jacobian_from_wrenches(T_noisy, W)
    assert np.allclose(fit.J.T, X[:, :6], atol=1e-10) and np.allclose(fit.c, X[:, 6], atol=1e-10)


def test_five_dof_equals_the_paper_equation_12():
    rng, arm, q, F2base, J = setup("5dof", 4)
    W, T, c = trials(J, 6, rng)
    dT, dW = T[:, 1:] - T[:, [0]], W[:, 1:] - W[:, [0]]          # m = n = 5
    eq12 = dW @ np.linalg.inv(dW.T @ dW) @ dT.T
    fit = jacobian_from_wrenches(T, W, method="bias")
    assert np.allclose(fit.J, eq12, atol=1e-12, rtol=1e-10)
    assert np.allclose(fit.J, J, atol=1e-9, rtol=0)
    assert fit.excess_rank < 1e-12


def test_five_dof_wrenches_beyond_the_range_are_solved_on_every_direction():
    """n < 6 with wrenches that also vary in null(J^T) (not the seed's model): with the
    wrench noise given, the directions above it are solved on (here all 6, plain least
    squares) and J is recovered; eq. 12's rank-n truncation would not recover it."""
    rng, arm, q, F2base, J = setup("5dof", 4)
    W, T, c = trials(J, 30, rng)
    N = np.linalg.svd(J.T)[2][-1]                                  # null(J^T), unit
    W = W + N[:, None] * rng.normal(scale=30.0, size=(1, W.shape[1]))
    sig = np.array([0.1] * 3 + [0.005] * 3)
    Wn = W + rng.normal(size=W.shape) * sig[:, None]
    Tn = T + rng.normal(scale=0.05, size=T.shape)
    fit = jacobian_from_wrenches(Tn, Wn, wrench_sigma=sig)
    assert fit.rank == 6 and wrench_directions(Wn, sig) == 6
    assert np.max(np.abs(fit.J - J)) < 0.02, np.max(np.abs(fit.J - J))
    seed = jacobian_from_wrenches(Tn, Wn)
    assert seed.rank == 5 and np.max(np.abs(seed.J - J)) > 0.1
    # the seed's own data (wrenches in range(J) plus a preload) keep the seed's rank
    Wr, Tr, _ = trials(J, 30, rng)
    Wr = Wr + rng.normal(size=Wr.shape) * sig[:, None]
    assert jacobian_from_wrenches(Tr, Wr, wrench_sigma=sig).rank == 5


def test_seven_dof_dependent_joint_torque():
    """The servoed joint's read torque is one of the seven rows; W (6, k) has rank 6."""
    rng, arm, q, F2base, J = setup("7dof", 5)
    W, T, c = trials(J, 9, rng)
    # seven torques of an arm clamped at one point are dependent: T lies in range(J^T)
    assert np.linalg.matrix_rank(T - T.mean(axis=1, keepdims=True), tol=1e-9) == 6
    fit = jacobian_from_wrenches(T, W)
    assert fit.J.shape == (6, 7) and np.allclose(fit.J, J, atol=1e-9, rtol=0)


def test_noisy_jacobian_is_sensible():
    rng, arm, q, F2base, J = setup("6dof", 6)
    W, T, c = trials(J, 60, rng)
    Tn = T + rng.normal(scale=0.05, size=T.shape)
    Wn = W + rng.normal(scale=1.0, size=W.shape) * np.array([0.1] * 3 + [0.005] * 3)[:, None]
    fit = jacobian_from_wrenches(Tn, Wn, wrench_sigma=[0.1] * 3 + [0.005] * 3)
    assert np.max(np.abs(fit.J - J)) < 0.05
    # torque residual: torque noise plus the wrench noise through J^T, less the fitted dof
    expect = np.sqrt(0.05 ** 2 + (J[:3] ** 2).sum(0) * 0.1 ** 2 + (J[3:] ** 2).sum(0) * 0.005 ** 2)
    assert np.all(np.abs(fit.rms / (expect * np.sqrt(53 / 60)) - 1) < 0.3)
    ax = jacobian_to_axes(fit.J, [j.type for j in arm.joints])
    dirs, _ = axes_in_F(arm, q, F2base)
    assert np.all(np.arccos(np.clip(np.sum(ax.directions * dirs, axis=1), -1, 1)) < 0.05)
    assert np.all(np.abs(ax.norms - 1) < 0.05)


# --- singular and degenerate cases ----------------------------------------------------------
def check(e, *words):
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("wrenches.csv: ")
    for w in words:
        assert w in msg, msg


def test_singular_cases_raise_clear_errors():
    rng, arm, q, F2base, J = setup("6dof", 7)
    kw = dict(file="wrenches.csv")
    W, T, c = trials(J, 10, rng)
    # dependent trials: every wrench in a 5-dimensional subspace
    W5 = rng.normal(size=(6, 5)) @ rng.normal(size=(5, 10))
    with pytest.raises(CalibrationError) as e:
        jacobian_from_wrenches(J.T @ W5, W5, **kw)
    check(e, "condition number", "singular")
    # too few trials
    with pytest.raises(CalibrationError) as e:
        jacobian_from_wrenches(T[:, :6], W[:, :6], **kw)
    check(e, "6 trials give 5 independent", "needs at least 6")
    with pytest.raises(CalibrationError) as e:
        jacobian_from_wrenches(T[:, :9], W[:, :9], method="pairs", **kw)
    check(e, "odd count")
    with pytest.raises(CalibrationError) as e:
        jacobian_from_wrenches(T, W, method="gravity", **kw)
    check(e, "unknown gravity elimination")
    # noisy near-singular wrenches: the weak direction is buried in the noise
    sig = np.array([0.1] * 3 + [0.005] * 3)
    Wn = W5 * 10 + rng.normal(size=W5.shape) * sig[:, None]
    with pytest.raises(CalibrationError) as e:
        jacobian_from_wrenches(J.T @ Wn, Wn, wrench_sigma=sig, **kw)
    check(e, "noise floor", "condition number")


def test_singular_arm_configuration():
    """A wrist singularity (joints 4 and 6 aligned): the wrenches the arm can exert
    span only five directions, and the measured J is singular."""
    arm = Arm("puma-like", (
        Joint("j1", alpha=np.pi / 2), Joint("j2", a=0.43), Joint("j3", a=0.02, alpha=-np.pi / 2),
        Joint("j4", d=0.43, alpha=np.pi / 2), Joint("j5", alpha=-np.pi / 2), Joint("j6")))
    q = np.array([0.3, -0.5, 0.8, 0.4, 0.0, -0.2])                 # q5 = 0: singular wrist
    J = kin.geometric_jacobian(arm, q)[0]
    assert np.linalg.matrix_rank(J, tol=1e-9) == 5
    rng = np.random.default_rng(8)
    K = np.diag([2e4, 2e4, 2e4, 50.0, 50.0, 50.0])               # clamp stiffness
    W = K @ J @ rng.normal(size=(6, 10)) * 1e-3                  # w = K J dq
    with pytest.raises(CalibrationError) as e:
        jacobian_from_wrenches(J.T @ W, W, file="wrenches.csv")
    check(e, "condition number")
    # arbitrary wrenches fix a singular J exactly; the J check still flags it
    W = rng.normal(size=(6, 10)) * SCALE[:, None]
    with pytest.raises(CalibrationError) as e:
        jacobian_from_wrenches(J.T @ W, W, file="wrenches.csv")
    check(e, "measured Jacobian is singular", "condition number")


# --- the velocity variant -------------------------------------------------------------------
def test_jacobian_from_velocities():
    rng, arm, q, F2base, J = setup("7dof", 9)
    qdot = rng.normal(size=(12, 7))
    X = J @ qdot.T
    assert np.allclose(jacobian_from_velocities(qdot, X), J, atol=1e-12)
    noisy = jacobian_from_velocities(qdot, X + rng.normal(scale=1e-4, size=X.shape))
    assert np.max(np.abs(noisy - J)) < 1e-3
    dependent = np.outer(rng.normal(size=12), rng.normal(size=7))
    with pytest.raises(CalibrationError, match="^wrenches.csv: the joint rates are not "
                                               "independent \\(condition number"):
        jacobian_from_velocities(dependent, J @ dependent.T, file="wrenches.csv")
    with pytest.raises(CalibrationError, match="needs at least 7"):
        jacobian_from_velocities(qdot[:5], X[:, :5])


# --- the pipeline ---------------------------------------------------------------------------
def wrench_table(arm, q, T, W):
    rows = []
    for k in range(W.shape[1]):
        rows.append({"trial": k + 1, **dict(zip(arm.joint_names, q)),
                     **{f"tau_{n}": T[i, k] for i, n in enumerate(arm.joint_names)},
                     **dict(zip(("fx", "fy", "fz", "mx", "my", "mz"), W[:, k]))})
    return pd.DataFrame(rows)


def dataset_for(arm, df):
    return Dataset(arm=arm, frames=Frames(), sensors=default_sensors(), wrenches=df)


@pytest.mark.parametrize("name", sorted(ARMS))
def test_jmm_calibrate_noise_free(name):
    lines = pytest.importorskip("probcal.model.lines")
    rng, arm, q, F2base, J = setup(name, 10)
    W, T, c = trials(J, 12, rng)
    df = wrench_table(arm, q, T, W)
    nominal = arm.with_params(arm.params + rng.uniform(-0.02, 0.02, arm.n_params))
    res = jmm_calibrate(dataset_for(nominal, df))
    assert np.allclose(res.q, q, atol=1e-12)
    assert np.allclose(res.J, J, atol=1e-9, rtol=0)
    # every parameter the lines fix (behind the prismatic joint 3 of "prismatic", link 3's
    # d and a and link 4's d followed the template but were not listed undetermined)
    undetermined = set(lines.undetermined_by_lines(arm))
    assert set(res.conversion.undetermined) == undetermined
    for k, pname in enumerate(arm.param_names):
        if pname not in undetermined:
            assert abs(res.arm.params[k] - arm.params[k]) < 1e-9, pname
    # the calibrated arm and sensor frame reproduce the measured Jacobian
    J_hat = kin.geometric_jacobian(res.arm, q, res.sensor2base)[0]
    assert np.allclose(J_hat, J, atol=1e-9, rtol=0)
    T_0n = kin.forward(res.arm, q)[0]
    assert np.allclose(T_0n @ res.sensor2last, res.sensor2base, atol=1e-12)
    # with the true arm as the template everything comes out true, the sensor frame too
    exact = jmm_calibrate(dataset_for(nominal, df), template_arm=arm)
    assert np.allclose(exact.arm.params, arm.params, atol=1e-9, rtol=0)
    assert np.allclose(exact.sensor2base, F2base, atol=1e-9, rtol=0)
    assert np.allclose(exact.sensor2last, invert_transform(kin.forward(arm, q)[0]) @ F2base,
                       atol=1e-9, rtol=0)


def test_jmm_calibrate_rejects_bad_tables():
    rng, arm, q, F2base, J = setup("6dof", 11)
    W, T, c = trials(J, 12, rng)
    df = wrench_table(arm, q, T, W)
    moved = df.copy()
    moved.loc[3, "j2"] += 0.01
    with pytest.raises(CalibrationError, match="^wrenches.csv: joint j2 changes by 0.01 "
                                               "between trials"):
        jmm_calibrate(dataset_for(arm, moved))
    with pytest.raises(CalibrationError, match="missing columns tau_j3"):
        jmm_calibrate(dataset_for(arm, df.drop(columns="tau_j3")))
    with pytest.raises(CalibrationError, match="no trial 99 among the 12 trials"):
        jmm_calibrate(dataset_for(arm, df), method="bias", bias_trial=99)
    with pytest.raises(CalibrationError, match="^wrenches.csv: no wrench measurements"):
        jmm_calibrate(Dataset(arm=arm, frames=Frames(), sensors=default_sensors()))
    # a dependent set of trials in a dataset
    W5 = rng.normal(size=(6, 5)) @ rng.normal(size=(5, 12)) * 10
    with pytest.raises(CalibrationError, match="^wrenches.csv: .*condition number"):
        jmm_calibrate(dataset_for(arm, wrench_table(arm, q, J.T @ W5, W5)))


@pytest.mark.parametrize("method", ["lsq", "pairs", "bias"])
def test_jmm_calibrate_with_noise_is_sensible(method):
    rng, arm, q, F2base, J = setup("6dof", 12)
    W, T, c = trials(J, 40, rng)
    sensors = default_sensors()
    fs, ms, ts = sensors.wrenches["force_sigma"], sensors.wrenches["moment_sigma"], \
        sensors.wrenches["torque_sigma"]
    Wn = W + rng.normal(size=W.shape) * np.array([fs] * 3 + [ms] * 3)[:, None]
    Tn = T + rng.normal(scale=ts, size=T.shape)
    df = wrench_table(arm, q, Tn, Wn)
    df["trial"] = [f"t{k}" for k in range(len(df))]
    pairs = [(f"t{k}", f"t{k + 1}") for k in range(0, len(df), 2)] if method == "pairs" else None
    nominal = arm.with_params(arm.params + rng.uniform(-0.02, 0.02, arm.n_params))
    res = jmm_calibrate(dataset_for(nominal, df), method=method, pairs=pairs,
                        bias_trial="t0" if method == "bias" else None)
    assert res.fit.method == method
    dirs, pts = axes_in_F(arm, q, F2base)
    for i, line in enumerate(res.lines):
        assert np.arccos(min(1.0, line.direction @ dirs[i])) < 0.04
        assert line.distance_to(pts[i]) < 0.02
    assert np.all(np.abs(res.axes.norms - 1) < 0.05)
    assert np.max(np.abs(res.fit.c - c)) < 0.1


def test_jmm_through_the_file_format(tmp_path):
    from probcal import dataset as ds
    from probcal.units import Units
    pytest.importorskip("probcal.model.lines")
    rng, arm, q, F2base, J = setup("prismatic", 13)
    arm = arm.with_units(Units("mm", "deg"))
    W, T, c = trials(J, 10, rng)
    ds.write(dataset_for(arm, wrench_table(arm, q, T, W)), tmp_path / "set")
    loaded = ds.load(tmp_path / "set")
    res = jmm_calibrate(loaded)
    assert np.allclose(res.J, J, atol=1e-9, rtol=0)
    loaded.wrenches = loaded.wrenches.iloc[:6]
    with pytest.raises(CalibrationError, match=r"set/wrenches.csv: 6 trials give 5"):
        jmm_calibrate(loaded)


def test_jmm_chi_square_counts_the_measured_wrenches_of_a_six_joint_arm():
    """6 and 7 joints: each trial's true wrench is a variable with a prior at the measured
    one. Those prior rows are measurements: the method's chi-square holds them (whitened)
    and, the only method, its dof is the fit's (the trial's n + 6 rows less the 6
    true-wrench dims, less the parameters), so consistent data read about 1 per dof (it read
    0.28 with the rows left out, 0.39 with them unwhitened)."""
    from probcal.arms import builtin_arm
    from probcal.calibration import calibrate
    from probcal.simulate import simulate
    ratios = []
    for seed in range(3):
        ds = simulate(builtin_arm("puma560"), ["jmm"], "ideal", seed, jmm_repeats=10)
        fit = calibrate(ds).fit
        K, n = len(ds.wrenches), 6
        assert fit["rows_per_method"]["jmm"] == K * (n + 6)
        assert fit["dof_per_method"]["jmm"] == fit["dof"] < K * n
        # the method's rows are all the graph's measurements: with the clamp reading's
        # prior at zero cost (the offsets take it up), they make the whole chi-square
        assert fit["chi2_measurements_after"]["jmm"] == pytest.approx(fit["chi2"], rel=1e-6)
        ratios.append(fit["chi2_measurements_after"]["jmm"] / fit["dof_per_method"]["jmm"])
    assert 0.85 < np.mean(ratios) < 1.15, ratios
