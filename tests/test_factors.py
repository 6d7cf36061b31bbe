"""Every factor's analytic Jacobian against central differences, and the shape guard."""
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from probcal.factors.circle import AxisTie, SweepPoints, axis_residuals, circle_residuals
from probcal.factors.common import JacobianShapeError, ParamLayout, robust_scale, set_jacobians
from probcal.factors.pose_tracker import PoseBatch, make_pose_factor, pose_residuals
from probcal.factors.wrench import WrenchBatch, wrench_residuals
from probcal.model import kinematics as kin
from probcal.model.arm import Arm, Joint
from probcal.spatial import make_transform, so3_exp

EPS = 1e-6


def random_arm(rng, n=6):
    """Mixed arm: a prismatic joint (index 2) and a Hayati link (index 3)."""
    joints = []
    for i in range(n):
        hay = i == 3
        joints.append(Joint(f"j{i}", type="prismatic" if i == 2 else "revolute",
                            a=rng.normal(), d=0.0 if hay else rng.normal(), alpha=rng.normal(),
                            theta_offset=rng.normal(), beta=rng.normal() if hay else None))
    return Arm("random", joints)


def random_pose(rng, scale=1.0):
    return make_transform(so3_exp(rng.normal(size=3)), scale * rng.normal(size=3))


def num_params(f, arm):
    cols = []
    for k in range(arm.n_params):
        d = np.zeros(arm.n_params)
        d[k] = EPS
        cols.append((f(arm.with_params(arm.params + d)) - f(arm.with_params(arm.params - d))) / (2 * EPS))
    return np.stack(cols, axis=1)


def num_pose(f, T):
    P = gtsam.Pose3(T)
    cols = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = EPS
        cols.append((f(P.retract(d).matrix()) - f(P.retract(-d).matrix())) / (2 * EPS))
    return np.stack(cols, axis=1)


def num_vec(f, x):
    cols = []
    for k in range(len(x)):
        d = np.zeros(len(x))
        d[k] = EPS
        cols.append((f(x + d) - f(x - d)) / (2 * EPS))
    return np.stack(cols, axis=1)


def close(A, B):
    scale = max(1.0, np.abs(B).max())
    np.testing.assert_allclose(A, B, atol=1e-6 * scale, rtol=0)


@pytest.mark.parametrize("orientation", [False, True])
def test_pose_tracker_jacobians(orientation):
    rng = np.random.default_rng(1)
    arm = random_arm(rng)
    q = rng.normal(size=(5, arm.n))
    Ttb, Tm = random_pose(rng), random_pose(rng, 0.1)
    R = so3_exp(rng.normal(size=(5, 3))) if orientation else None
    # joint_sigma 0: the whitening is then constant, so the Jacobian is exact
    b = PoseBatch(q, rng.normal(size=(5, 3)), R, 0.01, 0.02, np.zeros(arm.n))
    r, (Jp, Jt, Jm) = pose_residuals(arm, b, Ttb, Tm)
    close(Jp, num_params(lambda a: pose_residuals(a, b, Ttb, Tm, False), arm))
    close(Jt, num_pose(lambda T: pose_residuals(arm, b, T, Tm, False), Ttb))
    if orientation:
        close(Jm, num_pose(lambda T: pose_residuals(arm, b, Ttb, T, False), Tm))
    else:
        def at_point(p):
            T = Tm.copy()
            T[:3, 3] = p
            return pose_residuals(arm, b, Ttb, T, False)
        close(Jm, num_vec(at_point, Tm[:3, 3]))


def test_pose_tracker_whitening_includes_joint_noise():
    """Sigma_i = sigma_p^2 I + J_q S_q J_q^T: whitened residuals have unit covariance."""
    rng = np.random.default_rng(5)
    arm = random_arm(rng, 4)
    q0 = rng.normal(size=arm.n)
    Ttb, Tm = random_pose(rng), random_pose(rng, 0.1)
    jsig = np.full(arm.n, 1e-3)
    K = 4000
    q_true = np.tile(q0, (K, 1))
    p_true = (Ttb @ kin.forward(arm, q_true) @ Tm)[:, :3, 3]
    reading = q_true + rng.normal(0, 1e-3, q_true.shape)
    xyz = p_true + rng.normal(0, 1e-3, p_true.shape)
    b = PoseBatch(reading, xyz, None, 1e-3, 0.0, jsig)
    r = pose_residuals(arm, b, Ttb, Tm, False).reshape(-1, 3)
    np.testing.assert_allclose(np.cov(r.T), np.eye(3), atol=0.1)


@pytest.mark.parametrize("line", [False, True])
def test_circle_jacobians(line):
    rng = np.random.default_rng(2)
    C = random_pose(rng)
    b = SweepPoints(rng.normal(size=(6, 3)), 0.01, line=line)
    r, blocks = circle_residuals(b, C, 0.7)
    close(blocks[0], num_pose(lambda T: circle_residuals(b, T, 0.7, False), C))
    if not line:
        close(blocks[1], num_vec(lambda x: circle_residuals(b, C, x[0], False), np.array([0.7])))


@pytest.mark.parametrize("joint", [0, 1, 2, 3, 5])
def test_axis_jacobians(joint):
    rng = np.random.default_rng(3)
    arm = random_arm(rng)
    Ttb, C = random_pose(rng), random_pose(rng)
    qh = rng.normal(size=arm.n)
    tie = AxisTie(joint, arm.joints[joint].is_prismatic, 1e-3, 2e-3)
    r, (Jp, Jt, Jc, Jq) = axis_residuals(arm, tie, qh, Ttb, C)
    close(Jp, num_params(lambda a: axis_residuals(a, tie, qh, Ttb, C, False), arm))
    close(Jt, num_pose(lambda T: axis_residuals(arm, tie, qh, T, C, False), Ttb))
    close(Jc, num_pose(lambda T: axis_residuals(arm, tie, qh, Ttb, T, False), C))
    close(Jq, num_vec(lambda x: axis_residuals(arm, tie, x, Ttb, C, False), qh))


def test_axis_residual_ignores_where_the_origin_sits_on_the_line():
    """Sliding o along the predicted axis (a change of d of the previous frame) is invisible."""
    rng = np.random.default_rng(4)
    arm = random_arm(rng)
    Ttb, C = random_pose(rng), random_pose(rng)
    qh = rng.normal(size=arm.n)
    tie = AxisTie(1, False, 1e-3, 1e-3)
    p = arm.params.copy()
    p[1] += 0.3                           # j0.d slides frame 0's successor along z_0
    # joint 1's axis is z_0 (not moved by link 0's d? it is: frame 0 is fixed) -> use joint 2
    tie2 = AxisTie(2, False, 1e-3, 1e-3)
    moved = arm.with_params(p)
    r0 = axis_residuals(arm, tie2, qh, Ttb, C, False)
    # the axis of joint 2 moves with d_1 unless it is along z_0; compare with the exact
    # invariance: translate the whole predicted line along itself instead
    dirs, pts = kin.joint_axes(arm, qh)
    assert np.isfinite(r0).all()
    shift = make_transform(np.eye(3), 0.5 * (Ttb[:3, :3] @ dirs[2]))
    r_shift = axis_residuals(arm, tie2, qh, shift @ Ttb, C, False)
    np.testing.assert_allclose(r_shift[:2], r0[:2], atol=1e-9)
    np.testing.assert_allclose(r_shift[2:], r0[2:], atol=1e-6)
    del tie, moved


def test_wrench_jacobians():
    rng = np.random.default_rng(3)
    arm = random_arm(rng)
    q0 = rng.normal(size=arm.n)
    S, c = random_pose(rng), rng.normal(size=arm.n)
    w = rng.normal(size=(4, 6))
    JF = kin.geometric_jacobian(arm, q0[None], S)[0]
    tau = w @ JF + c
    exact = WrenchBatch(tau, w, 0.1, 0.0, 0.0)
    np.testing.assert_allclose(wrench_residuals(arm, exact, q0, S, c, False), 0.0, atol=1e-12)
    b = WrenchBatch(tau + 0.01 * rng.normal(size=tau.shape), w, 0.1, 0.0, 0.0)
    r, (Jp, Js, Jc, Jq) = wrench_residuals(arm, b, q0, S, c)
    close(Jp, num_params(lambda a: wrench_residuals(a, b, q0, S, c, False), arm))
    close(Js, num_pose(lambda T: wrench_residuals(arm, b, q0, T, c, False), S))
    close(Jc, num_vec(lambda x: wrench_residuals(arm, b, q0, S, x, False), c))
    close(Jq, num_vec(lambda x: wrench_residuals(arm, b, x, S, c, False), q0))


def test_set_jacobians_rejects_wrong_shapes():
    H = [None, None]
    with pytest.raises(JacobianShapeError):
        set_jacobians(H, [np.zeros((3, 2)), np.zeros((3, 4))], 3, [2, 3])
    with pytest.raises(JacobianShapeError):
        set_jacobians(H, [np.zeros((3, 2))], 3, [2, 3])
    set_jacobians(H, [np.zeros((3, 2)), np.zeros((3, 3))], 3, [2, 3])
    assert H[1].shape == (3, 3)


def test_custom_factor_matches_numeric_linearization():
    """The GTSAM factor hands GTSAM the same Jacobian as the pure function."""
    rng = np.random.default_rng(7)
    arm = random_arm(rng, 4)
    free = np.ones(arm.n_params, dtype=bool)
    free[[1, 5]] = False
    layout = ParamLayout(arm, free)
    keys = [gtsam.symbol("d", j) for j in range(arm.n)]
    q = rng.normal(size=(3, arm.n))
    b = PoseBatch(q, rng.normal(size=(3, 3)), None, 0.01, 0.0, np.zeros(arm.n))
    f = make_pose_factor(layout, b, keys, gtsam.symbol("t", 0), gtsam.symbol("m", 0))
    v = gtsam.Values()
    for j in range(arm.n):
        v.insert(keys[j], arm.params[layout.free_columns(j)])
    Ttb = random_pose(rng)
    v.insert(gtsam.symbol("t", 0), gtsam.Pose3(Ttb))
    v.insert(gtsam.symbol("m", 0), np.array([0.1, 0.0, 0.05]))
    jf = f.linearize(v)
    A = jf.getA()
    full = pose_residuals(arm, b, Ttb, make_transform(np.eye(3), [0.1, 0.0, 0.05]))[1][0]
    cols = np.concatenate([layout.free_columns(j) for j in range(arm.n)])
    np.testing.assert_allclose(A[:, :len(cols)], full[:, cols], atol=1e-12)


def test_robust_scale_gives_the_robust_cost():
    e = np.array([0.5, 1.0, 3.0, 10.0])
    s = robust_scale("huber", e, 1.345)
    rho2 = np.where(e <= 1.345, e ** 2, 2 * 1.345 * e - 1.345 ** 2)
    np.testing.assert_allclose((s * e) ** 2, rho2)
    s = robust_scale("cauchy", e, 2.0)
    np.testing.assert_allclose((s * e) ** 2, 4.0 * np.log1p((e / 2.0) ** 2))
    np.testing.assert_allclose(robust_scale(None, e, 1.0), 1.0)


def test_pose_factor_cache_returns_each_values_own_answer():
    """The factor keeps its last evaluation; asking at A, B, A gives fresh answers each time."""
    rng = np.random.default_rng(11)
    arm = random_arm(rng, 4)
    layout = ParamLayout(arm, np.ones(arm.n_params, dtype=bool))
    keys = [gtsam.symbol("d", j) for j in range(arm.n)]
    b = PoseBatch(rng.normal(size=(4, arm.n)), rng.normal(size=(4, 3)), None, 0.01, 0.0,
                  np.full(arm.n, 1e-3))
    tk, mk = gtsam.symbol("t", 0), gtsam.symbol("m", 0)

    def values(shift):
        v = gtsam.Values()
        for j in range(arm.n):
            v.insert(keys[j], arm.params[4 * j:4 * j + 4] + shift)
        v.insert(tk, gtsam.Pose3(random_pose(np.random.default_rng(1))))
        v.insert(mk, np.array([0.1, 0.0, 0.05]))
        return v

    A, B = values(0.0), values(0.01)
    cached = make_pose_factor(layout, b, keys, tk, mk)
    for v in (A, B, A, A, B):
        fresh = make_pose_factor(layout, b, keys, tk, mk)
        np.testing.assert_allclose(cached.unwhitenedError(v), fresh.unwhitenedError(v),
                                   rtol=1e-12, atol=1e-12)
        jc, jf = cached.linearize(v), fresh.linearize(v)    # keep both alive while reading A
        np.testing.assert_allclose(jc.getA(), jf.getA(), rtol=1e-12, atol=1e-12)


def test_wrench_jacobian_wrt_true_wrenches():
    """Errors in variables: the trials' true wrenches are variables of the JMM factor."""
    rng = np.random.default_rng(12)
    arm = random_arm(rng)
    q0 = rng.normal(size=arm.n)
    S, c = random_pose(rng), rng.normal(size=arm.n)
    w = rng.normal(size=(3, 6))
    b = WrenchBatch(rng.normal(size=(3, arm.n)), w + 0.1, 0.1, 0.5, 0.05,
                    whitener=np.eye(arm.n) / 0.1)
    r, blocks = wrench_residuals(arm, b, q0, S, c, wrench=w)
    assert len(blocks) == 5
    # without a fixed whitener S moves with the values, which the Jacobians do not follow
    with pytest.raises(ValueError, match="whitener"):
        wrench_residuals(arm, replace(b, whitener=None), q0, S, c, wrench=w)
    close(blocks[4], num_vec(lambda x: wrench_residuals(arm, b, q0, S, c, False, wrench=x),
                             w.reshape(-1)))
    close(blocks[0], num_params(lambda a: wrench_residuals(a, b, q0, S, c, False, wrench=w), arm))


def test_point_group_jacobians_and_shared_joint_noise():
    """Several point markers at the same poses: exact Jacobians (joint sigma 0, constant
    whitening); without joint noise the group is the per-marker batches stacked; with it,
    the cost is r^T C^-1 r for the stacked 3M x 3M covariance of the shared joint errors."""
    from probcal.factors.pose_tracker import PointGroupBatch, group_residuals
    rng = np.random.default_rng(21)
    arm = random_arm(rng)
    N, M = 4, 3
    q = rng.normal(size=(N, arm.n))
    Ttb = random_pose(rng)
    pts = 0.1 * rng.normal(size=(M, 3))
    xyz = rng.normal(size=(N, M, 3))
    g = PointGroupBatch(q, xyz, 0.01, np.zeros(arm.n))
    r, (Jp, Jt, *Jm) = group_residuals(arm, g, Ttb, pts)
    assert len(Jm) == M and r.shape == (N * 3 * M,)
    close(Jp, num_params(lambda a: group_residuals(a, g, Ttb, pts, False), arm))
    close(Jt, num_pose(lambda T: group_residuals(arm, g, T, pts, False), Ttb))
    for m in range(M):
        def moved(x, m=m):
            p = pts.copy()
            p[m] = x
            return group_residuals(arm, g, Ttb, p, False)
        close(Jm[m], num_vec(moved, pts[m]))
    # joint sigma 0: the per-marker batches, stacked pose-major
    per = [pose_residuals(arm, PoseBatch(q, xyz[:, m], None, 0.01, 0.0, np.zeros(arm.n)), Ttb,
                          make_transform(np.eye(3), pts[m]), False).reshape(N, 3)
           for m in range(M)]
    np.testing.assert_allclose(r.reshape(N, M, 3), np.stack(per, axis=1), atol=1e-12)
    # shared joint noise: the cost against an explicit dense covariance
    sq = np.abs(rng.normal(size=arm.n)) * 0.01
    g2 = PointGroupBatch(q, xyz, 0.01, sq)
    r2 = group_residuals(arm, g2, Ttb, pts, False).reshape(N, 3 * M)
    raw = r.reshape(N, 3 * M) * 0.01
    for i in range(N):
        def pos(qi):
            T = kin.forward(arm, qi[None])[0]
            return np.concatenate([(Ttb @ T @ np.r_[p, 1.0])[:3] for p in pts])
        Jq = num_vec(pos, q[i])                                        # (3M, n)
        C = 1e-4 * np.eye(3 * M) + Jq @ np.diag(sq ** 2) @ Jq.T
        np.testing.assert_allclose(r2[i] @ r2[i], raw[i] @ np.linalg.solve(C, raw[i]),
                                   rtol=1e-6)


def test_last_evaluation_answers_repeated_values_from_its_cache():
    """A factor asked again at the same values (LM's error, then its linearization there)
    computes the residual once and the Jacobians once; new values compute both afresh."""
    from probcal.factors.common import LastEvaluation
    calls = []

    def residual(v):
        return lambda: calls.append(("r", v)) or np.full(2, v)

    def linearized(v):
        return lambda: calls.append(("J", v)) or (np.full(2, v), [np.eye(2) * v])

    cache, H = LastEvaluation(), [None]
    assert (cache.answer(b"1", None, residual(1.0), linearized(1.0), 2, [2]) == 1.0).all()
    assert (cache.answer(b"1", None, residual(1.0), linearized(1.0), 2, [2]) == 1.0).all()
    assert (cache.answer(b"1", H, residual(1.0), linearized(1.0), 2, [2]) == 1.0).all()
    assert (cache.answer(b"1", H, residual(1.0), linearized(1.0), 2, [2]) == 1.0).all()
    assert calls == [("r", 1.0), ("J", 1.0)]
    assert (cache.answer(b"2", H, residual(2.0), linearized(2.0), 2, [2]) == 2.0).all()
    assert (H[0] == 2.0 * np.eye(2)).all() and calls[-1] == ("J", 2.0)
    assert (cache.answer(b"1", None, residual(1.0), linearized(1.0), 2, [2]) == 1.0).all()
    assert calls[-1] == ("r", 1.0) and len(calls) == 4


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_robust_jacobians_are_the_robust_residuals_own(kernel):
    """With a robust kernel every factor's Jacobian is that of its scaled residual
    s(e) r (central differences), the derivative of s included: scaling the Jacobian by s
    alone made LM stop off the robust cost's minimum. The kernel's k is the median
    whitened norm, so measurements sit on both sides of it."""
    from dataclasses import replace as with_
    from probcal.factors.pose_tracker import PointGroupBatch, group_residuals
    from probcal.factors.wrench import span_residuals
    rng = np.random.default_rng(41)
    arm = random_arm(rng)
    q = rng.normal(size=(6, arm.n))
    Ttb, Tm = random_pose(rng), random_pose(rng, 0.1)

    def median_k(values, rows):
        return float(np.median(np.linalg.norm(values.reshape(rows, -1), axis=1)))

    # pose factor, with orientations
    b = PoseBatch(q, rng.normal(size=(6, 3)), so3_exp(rng.normal(size=(6, 3))), 0.5, 0.5,
                  np.zeros(arm.n))
    b = with_(b, robust=kernel, robust_k=median_k(pose_residuals(arm, b, Ttb, Tm, False), 6))
    r, (Jp, Jt, Jm) = pose_residuals(arm, b, Ttb, Tm)
    close(Jp, num_params(lambda a: pose_residuals(a, b, Ttb, Tm, False), arm))
    close(Jt, num_pose(lambda T: pose_residuals(arm, b, T, Tm, False), Ttb))
    close(Jm, num_pose(lambda T: pose_residuals(arm, b, Ttb, T, False), Tm))
    # point group
    pts = 0.1 * rng.normal(size=(2, 3))
    g = PointGroupBatch(q, rng.normal(size=(6, 2, 3)), 0.5, np.zeros(arm.n))
    g = with_(g, robust=kernel, robust_k=median_k(group_residuals(arm, g, Ttb, pts, False), 6))
    r, (Jp, Jt, J0, J1) = group_residuals(arm, g, Ttb, pts)
    close(Jp, num_params(lambda a: group_residuals(a, g, Ttb, pts, False), arm))
    close(Jt, num_pose(lambda T: group_residuals(arm, g, T, pts, False), Ttb))
    close(J1, num_vec(lambda x: group_residuals(arm, g, Ttb, np.stack([pts[0], x]), False),
                      pts[1]))
    # circle and line
    C = random_pose(rng)
    for line in (False, True):
        c = SweepPoints(rng.normal(size=(8, 3)), 0.3, line=line)
        c = with_(c, robust=kernel, robust_k=median_k(circle_residuals(c, C, 0.7, False), 8))
        r, blocks = circle_residuals(c, C, 0.7)
        close(blocks[0], num_pose(lambda T: circle_residuals(c, T, 0.7, False), C))
        if not line:
            close(blocks[1], num_vec(lambda x: circle_residuals(c, C, x[0], False),
                                     np.array([0.7])))
    # wrench factor, with the trials' wrenches as variables
    q0, S, cc = rng.normal(size=arm.n), random_pose(rng), rng.normal(size=arm.n)
    w = rng.normal(size=(5, 6))
    wb = WrenchBatch(rng.normal(size=(5, arm.n)), w + 0.1, 0.5, 0.5, 0.05,
                     whitener=np.eye(arm.n) / 0.5)
    wb = with_(wb, robust=kernel,
               robust_k=median_k(wrench_residuals(arm, wb, q0, S, cc, False, wrench=w), 5))
    r, (Jp, Js, Jc, Jq, Jw) = wrench_residuals(arm, wb, q0, S, cc, wrench=w)
    close(Jp, num_params(lambda a: wrench_residuals(a, wb, q0, S, cc, False, wrench=w), arm))
    close(Js, num_pose(lambda T: wrench_residuals(arm, wb, q0, T, cc, False, wrench=w), S))
    close(Jc, num_vec(lambda x: wrench_residuals(arm, wb, q0, S, x, False, wrench=w), cc))
    close(Jw, num_vec(lambda x: wrench_residuals(arm, wb, q0, S, cc, False, wrench=x),
                      w.reshape(-1)))
    # the 5-DOF span factor
    arm5 = random_arm(rng, 5)
    q5, K = rng.normal(size=5), 3
    w0, lam = rng.normal(size=6), rng.normal(size=(K, 5))
    sb = WrenchBatch(rng.normal(size=(K, 5)), rng.normal(size=(K, 6)), 0.3, 0.5, 0.05)
    sb = with_(sb, robust=kernel, robust_k=median_k(
        span_residuals(arm5, sb, q5, S, cc[:5], w0, lam, False), K))
    r, (Jp, Js, Jc, Jq, Jw0, Jl) = span_residuals(arm5, sb, q5, S, cc[:5], w0, lam)
    close(Jp, num_params(lambda a: span_residuals(a, sb, q5, S, cc[:5], w0, lam, False), arm5))
    close(Jw0, num_vec(lambda x: span_residuals(arm5, sb, q5, S, cc[:5], x, lam, False), w0))
    close(Jl, num_vec(lambda x: span_residuals(arm5, sb, q5, S, cc[:5], w0, x.reshape(K, -1),
                                               False), lam.reshape(-1)))


def test_robust_fit_stops_at_the_robust_costs_minimum():
    """A tracker registered from points with outliers under Huber and Cauchy kernels:
    GTSAM's LM over the factor ends where the robust cost sum rho(e_i) is smallest
    (scipy's minimize of that cost from there finds nothing lower, and the gradient
    sum psi(e)/e J^T r vanishes)."""
    from scipy.optimize import minimize
    from probcal.solve import ROBUST_LAMBDA_MAX
    rng = np.random.default_rng(8)
    arm = Arm("one", (Joint("j1", a=0.3, alpha=0.0),))
    q = rng.uniform(-3, 3, size=(40, 1))
    Ttb, Tm = random_pose(rng), make_transform(np.eye(3), [0.05, 0.02, 0.0])
    p = (Ttb @ kin.forward(arm, q) @ Tm)[:, :3, 3] + rng.normal(0, 1e-3, (40, 3))
    p[:4] += 0.05 * rng.normal(size=(4, 3))                         # 4 outliers of ~50 sigma
    point = np.array([0.05, 0.02, 0.0])
    layout = ParamLayout(arm, np.zeros(arm.n_params, dtype=bool))
    for kernel, k in (("huber", 1.345), ("cauchy", 2.0)):
        b = PoseBatch(q, p, None, 1e-3, 0.0, np.zeros(1), robust=kernel, robust_k=k)
        f = make_pose_factor(layout, b, [None], gtsam.symbol("t", 0), gtsam.symbol("m", 0))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(f)
        v = gtsam.Values()
        v.insert(gtsam.symbol("t", 0), gtsam.Pose3(Ttb).retract(0.01 * rng.normal(size=6)))
        v.insert(gtsam.symbol("m", 0), point)
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-14)
        params.setAbsoluteErrorTol(1e-14)
        params.setMaxIterations(200)
        params.setlambdaUpperBound(ROBUST_LAMBDA_MAX)           # as probcal.solve does
        est = gtsam.LevenbergMarquardtOptimizer(graph, v, params).optimize()
        T0, m0 = est.atPose3(gtsam.symbol("t", 0)), est.atPoint3(gtsam.symbol("m", 0))

        def cost(x):
            T = T0.retract(x[:6]).matrix()
            Tmk = make_transform(np.eye(3), m0 + x[6:])
            return 0.5 * np.sum(pose_residuals(arm, b, T, Tmk, False) ** 2)

        assert cost(np.zeros(9)) == pytest.approx(graph.error(est), rel=1e-12)
        better = minimize(cost, np.zeros(9), method="BFGS", options={"gtol": 1e-10})
        assert better.fun >= cost(np.zeros(9)) - 1e-9 * cost(np.zeros(9)), kernel
        assert np.abs(better.x[:3]).max() < 1e-5 and np.abs(better.x[3:]).max() < 1e-7, kernel
