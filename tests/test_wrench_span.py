"""The JMM wrench-span factor (the seed's 5-DOF model): exact on its model, honest noise,
the GTSAM factor without ``c``, and what it buys against the classic pseudoinverse."""
import gtsam
import numpy as np
import pytest

from probcal.arms import builtin_arm
from probcal.factors.common import ParamLayout
from probcal.factors.wrench import (WrenchBatch, make_wrench_factor, span_batches,
                                    wrench_residuals)
from probcal.model import kinematics as kin
from probcal.simulate.jmm import trial_torques

SIG = (0.05, 0.5, 0.05)       # torque, force, moment sigmas (N m, N, N m)


def clamp(seed=0):
    arm = builtin_arm("sarcos5")
    rng = np.random.default_rng(seed)
    q0 = np.radians([20.0, -30.0, 40.0, 60.0, 10.0])
    S = kin.forward(arm, q0)[0]
    J = kin.geometric_jacobian(arm, q0[None], S)[0]                  # (6, 5)
    dtau = trial_torques(np.full(arm.n, 30.0), arm.n, repeats=5)
    w = dtau @ np.linalg.pinv(J.T).T                                  # in range(J_F)
    return arm, rng, q0, S, J, dtau, w


def batch(dtau, w, rng, noise=True):
    s6 = np.r_[np.full(3, SIG[1]), np.full(3, SIG[2])]
    wn = w + (rng.normal(size=w.shape) * s6 if noise else 0.0)
    tn = dtau + (rng.normal(size=dtau.shape) * SIG[0] if noise else 0.0)
    return WrenchBatch(tn, wn, *SIG)


def test_span_residual_vanishes_on_the_model_and_not_off_it():
    arm, rng, q0, S, J, dtau, w = clamp()
    sb = span_batches(arm, batch(dtau, w, rng, noise=False), q0, S)
    assert len(sb) == 1 and sb[0].wrench.shape == (1, 6)
    zero = np.zeros(arm.n)
    np.testing.assert_allclose(wrench_residuals(arm, sb[0], q0, S, zero, False), 0.0, atol=1e-8)
    moved = arm.with_params(arm.params + 1e-3)
    assert np.abs(wrench_residuals(moved, sb[0], q0, S, zero, False)).max() > 1.0
    # 6 joints or more: no span factor (every wrench direction moves a joint)
    six = builtin_arm("puma560")
    assert span_batches(six, WrenchBatch(np.zeros((8, 6)), rng.normal(size=(8, 6)), *SIG),
                        np.zeros(6), np.eye(4)) == []


def test_span_whitening_is_honest():
    """At the true arm, the whitened span residual has unit variance over noise draws."""
    arm, _, q0, S, J, dtau, w = clamp()
    rng = np.random.default_rng(5)
    r = np.array([wrench_residuals(arm, sb, q0, S, np.zeros(arm.n), False)
                  for _ in range(400) for sb in span_batches(arm, batch(dtau, w, rng), q0, S)])
    var = np.sum(r ** 2, axis=1).mean() / arm.n
    assert 0.8 < var < 1.25, var


def test_factor_without_c_matches_the_residual_function():
    arm, rng, q0, S, J, dtau, w = clamp()
    sb = span_batches(arm, batch(dtau, w, rng), q0, S)[0]
    layout = ParamLayout(arm, np.ones(arm.n_params, dtype=bool))
    keys = [gtsam.symbol("d", j) for j in range(arm.n)]
    sk, qk = gtsam.symbol("f", 0), gtsam.symbol("k", 0)
    f = make_wrench_factor(layout, sb, keys, sk, None, qk)
    v = gtsam.Values()
    for j in range(arm.n):
        v.insert(keys[j], arm.params[layout.free_columns(j)])
    v.insert(sk, gtsam.Pose3(S))
    v.insert(qk, q0)
    r, (Jp, Js, Jc, Jq) = wrench_residuals(arm, sb, q0, S, np.zeros(arm.n))
    np.testing.assert_allclose(f.unwhitenedError(v), r, atol=1e-12)
    jf = f.linearize(v)                     # keep it alive while reading its matrix
    A = np.array(jf.getA())
    cols = np.concatenate([layout.free_columns(j) for j in range(arm.n - 1)])
    np.testing.assert_allclose(A, np.hstack([Jp[:, cols], Js, Jq]), atol=1e-9)


def test_span_residual_jacobians_against_central_differences():
    """The constrained-wrench residual (w_i = w0 + J_F lam_i): every analytic block."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from test_factors import close, num_params, num_pose, num_vec, random_arm, random_pose
    from probcal.factors.wrench import span_residuals
    rng = np.random.default_rng(31)
    arm = random_arm(rng, 5)
    q0, S, c = rng.normal(size=arm.n), random_pose(rng), rng.normal(size=arm.n)
    K = 3
    w0, lam = rng.normal(size=6), rng.normal(size=(K, arm.n))
    b = WrenchBatch(rng.normal(size=(K, arm.n)), rng.normal(size=(K, 6)), 0.1, 0.5, 0.05)
    r, (Jp, Js, Jc, Jq, Jw0, Jl) = span_residuals(arm, b, q0, S, c, w0, lam)
    assert r.shape == (K * (arm.n + 6),)
    f = lambda a=arm, q=q0, T=S, cc=c, w=w0, l=lam: span_residuals(a, b, q, T, cc, w, l, False)  # noqa: E731
    close(Jp, num_params(lambda a: f(a=a), arm))
    close(Js, num_pose(lambda T: f(T=T), S))
    close(Jc, num_vec(lambda x: f(cc=x), c))
    close(Jq, num_vec(lambda x: f(q=x), q0))
    close(Jw0, num_vec(lambda x: f(w=x), w0))
    close(Jl, num_vec(lambda x: f(l=x.reshape(K, -1)), lam.reshape(-1)))
    # on the model, with exact readings, the residual vanishes
    JF = kin.geometric_jacobian(arm, q0[None], S)[0]
    w = w0 + lam @ JF.T
    exact = WrenchBatch(w @ JF + c, w, 0.1, 0.5, 0.05)
    np.testing.assert_allclose(span_residuals(arm, exact, q0, S, c, w0, lam, False), 0.0,
                               atol=1e-10)


def test_jmm_dof_counts_the_trials_own_latent_wrench():
    """5 DOF: each trial has n + 6 rows and n latent dims of its own; the per-method dof
    (what the summary's sqrt(chi2/dof) and the fused reweighting divide by) says so (JMM
    alone: the fit's dof, its parameters off too), and on ideal data chi2 / dof is about 1
    for JMM."""
    from probcal.calibration import calibrate
    from probcal.simulate import simulate
    ds = simulate(builtin_arm("sarcos5"), ["jmm"], "ideal", 2, jmm_repeats=10)
    r = calibrate(ds)
    K, n = len(ds.wrenches), ds.arm.n
    assert r.fit["rows_per_method"]["jmm"] == K * (n + 6)
    assert r.fit["dof_per_method"]["jmm"] == r.fit["dof"] < K * 6
    ratio = r.fit["chi2_measurements_after"]["jmm"] / r.fit["dof_per_method"]["jmm"]
    assert 0.8 < ratio < 1.2, ratio


def test_cli_can_turn_the_wrench_model_off(tmp_path):
    """--no-wrench-span: each trial's n torque rows and its 6 measured-wrench rows, the
    true wrench a variable (6 dims), instead of the seed's n + 6 rows with lam (n dims):
    both run, with their own degrees of freedom."""
    import yaml
    from probcal.cli import main
    from probcal.dataset import write
    from probcal.simulate import simulate
    ds = simulate(builtin_arm("sarcos5"), ["jmm"], "ideal", 3, jmm_repeats=4)
    write(ds, tmp_path / "D")
    assert main(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "a")]) == 0
    assert main(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "b"),
                 "--no-wrench-span"]) == 0
    fits = [yaml.safe_load((tmp_path / r / "fit.yaml").read_text()) for r in ("a", "b")]
    K = len(ds.wrenches)
    assert [f["rows_per_method"]["jmm"] for f in fits] == [K * 11, K * 11]
    assert [f["dof_per_method"]["jmm"] for f in fits] == [f["dof"] for f in fits]
    assert fits[0]["dof"] > fits[1]["dof"]                 # lam: n = 5 dims; a wrench: 6


def test_wrenches_with_parts_that_reach_no_joint_are_not_forced_into_the_range(tmp_path,
                                                                              capsys):
    """FORMAT.md's JMM rows only say tau = J_F^T w + c: a wrench may carry a part in
    null(J_F^T) (a preload varying between trials, a compliant clamp). Such data are not
    the seed's 5-DOF model: the closed form then solves J on every wrench direction above
    the noise and the graph does not assume the span (fit.yaml wrench_span says so); the
    estimate stays consistent and on the truth. The seed's own data keep the seed's model."""
    from dataclasses import replace

    from probcal.calibration import calibrate
    from probcal.simulate import simulate
    from scipy.linalg import null_space
    ds = simulate(builtin_arm("sarcos5"), ["jmm"], "ideal", 4, jmm_repeats=10)
    names = [j.name for j in ds.arm.joints]
    q0 = ds.wrenches[names].to_numpy(float)[0]
    JF = kin.geometric_jacobian(ds.truth_arm, q0[None], ds.truth_frames.ft_sensor)[0]
    N = null_space(JF.T)                                                # (6, 1)
    rng = np.random.default_rng(11)
    cols = ["fx", "fy", "fz", "mx", "my", "mz"]
    wrenches = ds.wrenches.copy()
    wrenches[cols] += (N @ rng.normal(0.0, 20.0, (N.shape[1], len(wrenches)))).T
    beyond = replace(ds, wrenches=wrenches)
    np.testing.assert_allclose(wrenches[cols].to_numpy() @ JF,
                               ds.wrenches[cols].to_numpy() @ JF, atol=1e-9)  # same torques
    seed_model = calibrate(ds)
    assert "wrench_span" not in seed_model.fit
    res = calibrate(beyond)
    assert "span 6 directions above their noise" in res.fit["wrench_span"]
    assert 0.001 < res.fit["p_value"] < 0.999, res.fit["p_value"]
    p = res.parameters.set_index("name")
    truth = dict(zip(ds.arm.param_names, ds.truth_arm.params))
    dh = [n for n in truth if n in p.index and p.loc[n, "identifiable"]]
    z = np.array([(p.loc[n, "estimate"] - truth[n]) / p.loc[n, "std"] for n in dh])
    assert len(dh) > 10 and np.abs(z).max() < 4.5, z
    # the summary and the report say so
    from probcal.cli import main
    from probcal.dataset import write
    write(beyond, tmp_path / "D")
    assert main(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "R")]) == 0
    assert "JMM wrench span not assumed: the trial wrenches span 6" in capsys.readouterr().out
    assert main(["report", str(tmp_path / "R"), "--out", str(tmp_path / "r.html"),
                 "--quiet"]) == 0
    assert "JMM wrench span not assumed" in (tmp_path / "r.html").read_text(encoding="utf-8")


def test_a_sensor_frame_guess_that_fits_the_torques_worse_is_not_the_start():
    """frames.yaml's ft_sensor is a candidate start (probcal.problem): taken only when it
    fits tau = J_F^T w + c better than the closed form's registration of the axes."""
    from dataclasses import replace

    from probcal.dataset import Frames
    from probcal.problem import initial_values, measurements
    from probcal.simulate import simulate
    ds = simulate(builtin_arm("sarcos5"), ["jmm"], "ideal", 2, jmm_repeats=4)
    meas = measurements(ds, None)
    plain = initial_values(replace(ds, frames=Frames()), meas).sensor2base
    poor = initial_values(replace(ds, frames=Frames(ft_sensor=np.eye(4))), meas).sensor2base
    np.testing.assert_allclose(poor, plain)
    truth = replace(ds, arm=ds.truth_arm, frames=Frames(ft_sensor=ds.truth_frames.ft_sensor))
    start = initial_values(truth, measurements(truth, None)).sensor2base
    np.testing.assert_allclose(start, ds.truth_frames.ft_sensor, atol=1e-3)


def test_five_dof_covariance_comes_from_gtsam_marginals(monkeypatch):
    """The preload's gauge prior keeps the 5-DOF JMM graph determinate for GTSAM's
    Marginals, so probcal.solve never takes its dense fallback there (which grew as K^3
    in time and K^2 in memory with the trials)."""
    import probcal.solve as solve_module
    from probcal.calibration import calibrate
    from probcal.simulate import simulate
    real, failures = solve_module.gtsam.Marginals, []

    def counted(*args):
        try:
            return real(*args)
        except RuntimeError:
            failures.append(1)
            raise

    monkeypatch.setattr(solve_module.gtsam, "Marginals", counted)
    for repeats in (4, 16):
        res = calibrate(simulate(builtin_arm("sarcos5"), ["jmm"], "ideal", 0,
                                 jmm_repeats=repeats))
        assert 0.001 < res.fit["p_value"] < 0.999
    assert failures == []


def test_profiled_lam_has_the_exact_gradient_and_the_schur_complement():
    """Variable projection of the trials' lam: the projected Jacobian's J^T r is the
    gradient of the profiled cost (central differences), and J^T J is the Schur
    complement of the lam block of the full Gauss-Newton matrix (lam as variables)."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from test_factors import num_params, num_vec, random_arm, random_pose
    from probcal.factors.wrench import span_profile_residuals, span_residuals
    rng = np.random.default_rng(32)
    arm = random_arm(rng, 5)
    q0, S, c = rng.normal(size=arm.n), random_pose(rng), rng.normal(size=arm.n)
    K, w0 = 4, rng.normal(size=6)
    b = WrenchBatch(rng.normal(size=(K, arm.n)), rng.normal(size=(K, 6)), 0.1, 0.5, 0.05)
    r, (Jp, Js, Jc, Jq, Jw0) = span_profile_residuals(arm, b, q0, S, c, w0)

    def cost(a=arm, cc=c, w=w0):
        return 0.5 * np.sum(span_profile_residuals(a, b, q0, S, cc, w, False) ** 2)
    np.testing.assert_allclose(Jp.T @ r, num_params(lambda a: np.atleast_1d(cost(a=a)),
                                                    arm)[0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(Jc.T @ r, num_vec(lambda x: np.atleast_1d(cost(cc=x)), c)[0],
                               rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(Jw0.T @ r, num_vec(lambda x: np.atleast_1d(cost(w=x)), w0)[0],
                               rtol=1e-6, atol=1e-7)
    # the full factor at the optimal lam: same residual, and the Schur complement
    A = np.hstack([Jp, Jc, Jw0])
    lam = np.linalg.lstsq(
        np.asarray(span_residuals(arm, b, q0, S, c, w0, np.zeros((K, arm.n)))[1][5]),
        -span_residuals(arm, b, q0, S, c, w0, np.zeros((K, arm.n)), False), rcond=None)[0]
    r_full, blocks = span_residuals(arm, b, q0, S, c, w0, lam.reshape(K, -1))
    np.testing.assert_allclose(r_full, r, atol=1e-10)
    B, L = np.hstack([blocks[0], blocks[2], blocks[4]]), blocks[5]
    schur = B.T @ B - B.T @ L @ np.linalg.solve(L.T @ L, L.T @ B)
    np.testing.assert_allclose(A.T @ A, schur, rtol=1e-8, atol=1e-8 * np.abs(schur).max())


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_robust_profile_has_the_exact_gradient(kind):
    """With a robust kernel each trial's latent is found by an inner Newton solve: the
    profiled residual's J^T r is the gradient of the profiled cost (central differences)
    for both JMM models (true wrenches for 6 joints, lam for 5)."""
    import sys
    from dataclasses import replace
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from test_factors import num_params, num_vec, random_arm, random_pose
    from probcal.factors.wrench import span_profile_residuals, wrench_profile_residuals
    rng = np.random.default_rng(33)
    for n in (5, 6):
        arm = random_arm(rng, n)
        q0, S, c = rng.normal(size=n), random_pose(rng), rng.normal(size=n)
        K, w0 = 5, rng.normal(size=6)
        b = WrenchBatch(rng.normal(size=(K, n)), rng.normal(size=(K, 6)), 0.1, 0.5, 0.05,
                        robust=kind, robust_k=1.0)
        if n == 5:
            f = lambda a, cc: span_profile_residuals(a, b, q0, S, cc, w0, False)  # noqa: E731
            r, (Jp, _, Jc, _, _) = span_profile_residuals(arm, b, q0, S, c, w0)
        else:
            b = replace(b, whitener=np.eye(n) / b.torque_sigma)
            f = lambda a, cc: wrench_profile_residuals(a, b, q0, S, cc, False)  # noqa: E731
            r, (Jp, _, Jc, _) = wrench_profile_residuals(arm, b, q0, S, c)
        cost = lambda a=arm, cc=c: np.atleast_1d(0.5 * np.sum(f(a, cc) ** 2))  # noqa: E731
        plain = replace(b, robust=None)
        assert not np.allclose(cost(), 0.5 * np.sum((span_profile_residuals(
            arm, plain, q0, S, c, w0, False) if n == 5 else wrench_profile_residuals(
            arm, plain, q0, S, c, False)) ** 2))                 # the kernel acts
        # Huber's second derivative jumps at k: central differences are good to O(h) there
        tol = dict(rtol=1e-5, atol=1e-6) if kind == "cauchy" else dict(rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(Jp.T @ r, num_params(lambda a: cost(a=a), arm)[0], **tol)
        np.testing.assert_allclose(Jc.T @ r, num_vec(lambda x: cost(cc=x), c)[0], **tol)


@pytest.mark.parametrize("name", ["sarcos5", "puma560"])
def test_jmm_is_one_factor_and_the_same_fit_as_latent_variables(name, monkeypatch):
    """All trials in one factor, their lam (5 joints) or true wrenches (6) profiled out:
    the graph no longer grows by a factor and a variable per 8 trials (whose Python
    callbacks each copied every value: K^2), and the fit has the estimates, standard
    deviations, chi-square and dof of the reference graph with the latents as variables
    (graph.PROFILE_JMM False), without a kernel and with either robust kernel (the
    realistic profile's errors make them act)."""
    from probcal import graph
    from probcal.calibration import calibrate
    from probcal.graph import build
    from probcal.problem import initial_values, measurements
    from probcal.simulate import simulate
    sizes = []
    for repeats in (4, 16):
        ds = simulate(builtin_arm(name), ["jmm"], "ideal", 4, jmm_repeats=repeats)
        meas = measurements(ds)
        sizes.append(build(meas, initial_values(ds, meas),
                           np.ones(ds.arm.n_params, dtype=bool)).graph.size())
    assert sizes[0] == sizes[1]
    rough = simulate(builtin_arm(name), ["jmm"], "sarcos1993", 4, jmm_repeats=8)
    for data, robust in ((ds, None), (rough, "huber"), (rough, "cauchy")):
        k = None if robust is None else 1.0            # narrow: many trials beyond it
        profiled = calibrate(data, robust=robust, robust_k=k)
        monkeypatch.setattr(graph, "PROFILE_JMM", False)
        variables = calibrate(data, robust=robust, robust_k=k)
        monkeypatch.setattr(graph, "PROFILE_JMM", True)
        if robust is not None:
            assert profiled.fit["chi2"] < 0.99 * calibrate(data).fit["chi2"]   # it acts
        a = profiled.parameters.set_index("name")
        b = variables.parameters.set_index("name")
        est = b["std"].notna()
        # both to LM's stopping tolerance: with a narrow kernel the cost is flat along some
        # directions (the chi-squares agree to 1e-10, the estimates to 2e-4 std)
        tol = 1e-5 if robust is None else 1e-3
        assert (((a.estimate - b.estimate)[est] / b["std"][est]).abs() < tol).all(), robust
        np.testing.assert_allclose(a["std"][est], b["std"][est],
                                   rtol=1e-6 if robust is None else 1e-4)
        assert profiled.fit["dof"] == variables.fit["dof"]
        assert profiled.fit["chi2"] == pytest.approx(variables.fit["chi2"], rel=1e-7)
