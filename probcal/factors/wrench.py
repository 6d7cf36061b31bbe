"""Static-wrench factor (Jacobian measurement method).

At one clamped configuration q0, trial i satisfies ``tau_i = J_F(q0)^T w_i + c``
(docs/format.md): ``w_i = [f; m]`` is the wrench the endpoint exerts on the sensor, resolved in
sensor frame F about F's origin; ``c`` the constant gravity/bias torques. Computed in
frame 0: with the spatial joint twists ``xi_j = (omega_j, v0_j)`` and the wrench moved to
frame 0's origin, ``f0 = R_F f``, ``m0 = R_F m + o_F x f0``, the j-th torque is
``v0_j . f0 + omega_j . m0``.

Residual per trial: ``tau_i - c - J_F^T w_i`` (n), whitened by
``S = sigma_tau^2 I + J_F^T diag(sigma_f^2 I, sigma_m^2 I) J_F`` (both sides are measured).
S is evaluated once, at the initial values, and then held fixed (``WrenchBatch.whitener``):
a whitening that moved with the variables would make the cost differ from what its
Jacobian describes, and Levenberg-Marquardt would stop short of the minimum.
Keys: free DH of joints 1..n-1 (joint j's axis depends on the links before it), the sensor
frame ``sensor2base`` (Pose3), ``c`` (vector n), the clamped readings q0 (vector n).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np

from probcal.factors.common import ParamLayout, RobustRows, kernel_slopes, set_jacobians
from probcal.model import kinematics as kin
from probcal.spatial import cross, skew


@dataclass
class WrenchBatch:
    tau: np.ndarray          # (K, n) measured joint torques
    wrench: np.ndarray       # (K, 6) measured [f; m] in F about F's origin
    torque_sigma: float
    force_sigma: float
    moment_sigma: float
    robust: str | None = None
    robust_k: float = 1.0
    whitener: np.ndarray | None = None   # (n, n) fixed W with W S W^T = I; None: S at the
    #                                      values (residuals only: the Jacobians need it fixed)

    @property
    def dim(self) -> int:
        return self.tau.size

    @property
    def wrench_sigma(self) -> np.ndarray:
        """(6,) noise of the measured wrench components [f; m]."""
        return np.r_[np.full(3, self.force_sigma), np.full(3, self.moment_sigma)]


def wrench_whitener(arm, batch: WrenchBatch, q0, sensor2base) -> np.ndarray:
    """W (n, n) with W S W^T = I for ``S = sigma_tau^2 I + J_F^T S_w J_F`` at these values."""
    JF = kin.geometric_jacobian(arm, np.asarray(q0, dtype=float)[None, :], sensor2base)[0]
    Sw = batch.wrench_sigma ** 2
    S = batch.torque_sigma ** 2 * np.eye(arm.n) + JF.T @ (Sw[:, None] * JF)
    return np.linalg.inv(np.linalg.cholesky(S))


def _bracket(om_a, v_a, om_b, v_b):
    """Lie bracket [xi_a, xi_b] of spatial twists: (omega_a x omega_b, omega_a x v_b + v_a x omega_b)."""
    return cross(om_a, om_b), cross(om_a, v_b) + cross(v_a, om_b)


def wrench_residuals(arm, batch: WrenchBatch, q0, sensor2base, c, jacobians=True,
                     wrench=None, wrench_jacobian=True):
    """Whitened residual (K n,); Jacobians (K n, 4n) params, (K n, 6) sensor, (K n, n) c,
    (K n, n) q0, and with ``wrench`` (the trials' true wrenches (K, 6), variables) and
    ``wrench_jacobian`` (block diagonal: memory K^2) also
    (K n, 6 K) for them."""
    q0 = np.asarray(q0, dtype=float)
    w_used = batch.wrench if wrench is None else np.asarray(wrench, dtype=float).reshape(-1, 6)
    n = arm.n
    F = kin.frames(arm, q0[None, :])
    om, v0 = kin.joint_twists(arm, q0[None, :], F)
    om, v0 = om[0], v0[0]                                       # (n, 3)
    RF, oF = sensor2base[:3, :3], sensor2base[:3, 3]
    f0 = w_used[:, :3] @ RF.T                                   # (K, 3)
    m0 = w_used[:, 3:] @ RF.T + cross(oF[None, :], f0)
    Jw = f0 @ v0.T + m0 @ om.T                                  # (K, n) = (J_F^T w_i)^T
    r = batch.tau - c[None, :] - Jw
    if batch.whitener is None and jacobians and np.any(batch.wrench_sigma > 0):
        raise ValueError("WrenchBatch.whitener is None, so S would move with the variables "
                         "while these Jacobians hold it fixed: set whitener="
                         "wrench_whitener(...) at the linearization point (probcal.graph "
                         "does)")
    W = batch.whitener if batch.whitener is not None else \
        wrench_whitener(arm, batch, q0, sensor2base)           # (n, n)
    robust = RobustRows(batch.robust, r @ W.T, batch.robust_k)
    if not jacobians:
        return robust.residual.reshape(-1)
    K = len(r)

    def chain_derivative(om_k, v_k, first_link):
        """d(J^T w) (K, n, P) for twists (P, 3) of parameters moving links first_link[p].."""
        dom, dv = _bracket(om_k[:, None, :], v_k[:, None, :], om[None], v0[None])  # (P, n, 3)
        affected = np.arange(n)[None, :] > first_link[:, None]                   # (P, n)
        dom *= affected[..., None]
        dv *= affected[..., None]
        return np.einsum("pjs,ts->tjp", dv, f0) + np.einsum("pjs,ts->tjp", dom, m0)

    omp, v0p = kin.param_twists(arm, q0[None, :], F)
    link_of_param = np.repeat(np.arange(n), 4)
    d_par = -chain_derivative(omp[0], v0p[0], link_of_param)
    d_q = -chain_derivative(om, v0, np.arange(n))
    # sensor F Exp([w, v]): df0 = -R_F [f]x w ; dm0 = -R_F [m]x w - [f0]x R_F v + o_F x df0
    f, m = w_used[:, :3], w_used[:, 3:]
    df0_dw = -RF[None] @ skew(f)                                # (K, 3, 3)
    dm0_dw = -RF[None] @ skew(m) + skew(oF)[None] @ df0_dw
    dm0_dv = -skew(f0) @ RF[None]
    d_sen = np.zeros((K, n, 6))
    d_sen[:, :, :3] = -(np.einsum("js,tsk->tjk", v0, df0_dw) + np.einsum("js,tsk->tjk", om, dm0_dw))
    d_sen[:, :, 3:] = -np.einsum("js,tsk->tjk", om, dm0_dv)
    d_c = -np.broadcast_to(np.eye(n), (K, n, n))
    out = [robust.apply(W[None] @ d).reshape(K * n, -1) for d in (d_par, d_sen, d_c, d_q)]
    if wrench is not None and wrench_jacobian:
        JF = kin.geometric_jacobian(arm, q0[None, :], sensor2base)[0]     # (6, n)
        blocks = robust.apply(np.broadcast_to(-W @ JF.T, (K, n, 6)))      # (K, n, 6)
        J_w = np.zeros((K * n, 6 * K))
        for i in range(K):                                                # block diagonal
            J_w[i * n:(i + 1) * n, 6 * i:6 * i + 6] = blocks[i]
        out.append(J_w)
    return robust.residual.reshape(-1), out


def span_batches(arm, batch: WrenchBatch, q0, sensor2base) -> list[WrenchBatch]:
    """The seed's 5-DOF model (eq. 12) as a measurement: for n < 6 the trials' wrenches
    span the range of J_F, so ``J_F^T y = 0`` for each direction y (unit, SI) orthogonal to
    the span of the measured wrench differences, one batch (one row) per direction. Empty
    when n >= 6 or the trials span fewer than n directions.

    The directions y are the 6 - n smallest left singular vectors of the centred measured
    wrenches (6, K). Their error from the wrench noise (first order): along the k-th
    leading singular vector u_k, N(0, y^T S_w y / s_k^2); so each pseudo-measurement
    ``0 = J_F^T y`` is whitened by ``J_F^T (sum_k u_k u_k^T y^T S_w y / s_k^2) J_F`` (with
    J_F at these values, then held fixed like every whitener of this module). What this
    adds is what the classic pseudoinverse assumes: that the trial wrenches carry no
    component in null(J_F^T) beyond a constant preload. Real clamps whose compliance
    decides that component break it (``Measurements.wrench_span=False``)."""
    n = arm.n
    if n >= 6 or len(batch.wrench) < n + 1:
        return []
    Wc = (batch.wrench - batch.wrench.mean(axis=0)).T               # (6, K)
    U, s, _ = np.linalg.svd(Wc, full_matrices=Wc.shape[1] < 6)     # U 6 x 6, no K x K
    if s[n - 1] <= 0 or s[n - 1] < 1e6 * np.finfo(float).eps * s[0]:
        return []
    Sw = batch.wrench_sigma ** 2
    JF = kin.geometric_jacobian(arm, np.asarray(q0, dtype=float)[None, :], sensor2base)[0]
    Y = U[:, n:].T                                                   # (6 - n, 6)
    Uk = U[:, :n]
    out = []
    for y in Y:
        var = (y * Sw) @ y / s[:n] ** 2                              # along u_1 .. u_n
        S = JF.T @ ((Uk * var) @ Uk.T) @ JF
        S += 1e-12 * np.trace(S) / n * np.eye(n)
        out.append(WrenchBatch(tau=np.zeros((1, n)), wrench=y[None, :], torque_sigma=0.0,
                               force_sigma=batch.force_sigma, moment_sigma=batch.moment_sigma,
                               whitener=np.linalg.inv(np.linalg.cholesky(S))))
    return out


def make_wrench_factor(layout: ParamLayout, batch: WrenchBatch, dh_keys, sensor_key, c_key,
                       q_key, q_const=None, wrench_key=None):
    """``q_key`` None: the joint readings ``q_const`` are exact constants. ``wrench_key``: a
    vector variable (6 K) of the trials' true wrenches (errors in variables: it carries a
    prior at the measured wrenches; then only the torque noise whitens this factor).
    ``c_key`` None: ``c = 0`` (the span factors of :func:`span_batches`)."""
    arm = layout.arm
    joints = [j for j in range(arm.n - 1) if dh_keys[j] is not None]
    cols = [layout.free_columns(j) for j in joints]
    keys = [dh_keys[j] for j in joints] + [sensor_key]
    dims = [len(cc) for cc in cols] + [6]
    if c_key is not None:
        keys.append(c_key)
        dims.append(arm.n)
    if q_key is not None:
        keys.append(q_key)
        dims.append(arm.n)
    if wrench_key is not None:
        keys.append(wrench_key)
        dims.append(batch.wrench.size)
    m = batch.dim

    def error(this, values, H):
        cur = layout.arm_at(values, dh_keys, joints)
        S = values.atPose3(sensor_key).matrix()
        c = np.zeros(arm.n) if c_key is None else values.atVector(c_key)
        q0 = q_const if q_key is None else values.atVector(q_key)
        w = None if wrench_key is None else values.atVector(wrench_key)
        if H is None:
            return wrench_residuals(cur, batch, q0, S, c, jacobians=False, wrench=w)
        r, (J_par, J_sen, J_c, J_q, *J_w) = wrench_residuals(cur, batch, q0, S, c, wrench=w)
        blocks = [J_par[:, cc] for cc in cols] + [J_sen] + ([J_c] if c_key is not None else [])
        if q_key is not None:
            blocks.append(J_q)
        blocks.extend(J_w)
        set_jacobians(H, blocks, m, dims)
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)


# --------------------------------------------------------------------------------------
# Variable projection: each trial's own latent variables (its true wrench; for n < 6 its
# lam) enter its residual linearly, r_i = b_i + A x_i with one A for every trial (one
# clamped configuration). The factor solves for x_i itself: the residual is P b_i with
# P = I - A A^+, the Jacobians P times those at fixed x_i. Their gradient is the cost's
# exactly and the Gauss-Newton matrix the Schur complement of the x block, so optimum and
# marginals are those with x as graph variables, without K variables and factors.

def _projector(A: np.ndarray) -> np.ndarray:
    """``I - A A^+`` for a full-column-rank A."""
    Q, _ = np.linalg.qr(A)
    return np.eye(A.shape[0]) - Q @ Q.T


#: the inner solve of a robust profile: at most this many Newton steps; a trial stops when
#: its Newton decrement is below PROFILE_TOL times its cost (or no step lowers its cost)
PROFILE_ITERATIONS = 50
PROFILE_TOL = 1e-12       # Newton converges quadratically: the next step would be ~1e-24


class _Profile:
    """Per trial i the latent x_i that minimizes ``|E_i|^2``, with ``E_i`` the residual
    ``r_i = b_i + A x_i`` (K, m) under a robust kernel on its first ``rows`` components
    (one measurement; RobustRows) and plain on the rest. Without a kernel the minimum is
    linear, ``x_i = -A^+ b_i``, and one projector serves all trials; with one, each trial's
    is found by Newton's method from there (the kernel's exact Hessian; Gauss-Newton where
    it is not positive definite; a step that raises a trial's cost is halved) and has its
    own projector. ``residual``: E at the minimum; ``project(X)``: raw Jacobian rows X
    (K, m, P) of r at fixed x -> those of the profiled residual (kernel applied, then
    ``I - A_e A_e^+`` with ``A_e`` = dE/dx), whose gradient is exact and whose
    Gauss-Newton matrix is the Schur complement of the x block."""

    def __init__(self, b: np.ndarray, A: np.ndarray, kind: str | None, k: float, rows: int):
        self.kind, self.k, self.rows, self.A = kind, k, rows, A
        self.x = -np.linalg.lstsq(A, b.T, rcond=None)[0].T                # (K, p)
        if kind is None:
            self.P = _projector(A)
            self.residual = b @ self.P                                    # P symmetric
            return
        self.b = b
        K = len(b)
        E, robust = self._at(self.x)
        cost = np.sum(E * E, axis=1)
        active = np.ones(K, dtype=bool)          # trials still moving
        for _ in range(PROFILE_ITERATIONS):
            g, H = self._newton(self.x)
            dx = -np.linalg.solve(H, g[..., None])[..., 0]
            active &= -np.sum(g * dx, axis=1) > PROFILE_TOL * np.maximum(cost, 1.0)
            if not active.any():
                break
            step = active.astype(float)
            for _ in range(40):
                x_new = self.x + step[:, None] * dx
                E_new, _ = self._at(x_new)
                worse = np.sum(E_new * E_new, axis=1) > cost
                if not worse.any():
                    break
                step[worse] *= 0.5
            active &= ~worse                      # no step lowers its cost: at its floor
            self.x[~worse] = x_new[~worse]
            E, robust = self._at(self.x)
            cost = np.sum(E * E, axis=1)
        self.robust = robust
        self.residual = E
        self.Q = np.linalg.qr(self._latent_jacobian(robust))[0]           # (K, m, p)

    def _newton(self, x):
        """Gradient (K, p) and Hessian (K, p, p) of half the cost in x: the kernel rows'
        Hessian in r is ``(psi / e) I + (psi' - psi / e) u u^T`` (u = r / e), the others'
        I; the Gauss-Newton matrix where that is not positive definite."""
        r = self.b + x @ self.A.T
        rk = r[:, :self.rows]
        e = np.maximum(np.linalg.norm(rk, axis=1), 1e-300)
        psi, dpsi = kernel_slopes(self.kind, e, self.k)
        u = rk / e[:, None]
        K, m = r.shape
        Hr = np.broadcast_to(np.eye(m), (K, m, m)).copy()
        Hr[:, :self.rows, :self.rows] = (psi / e)[:, None, None] * np.eye(self.rows) + \
            (dpsi - psi / e)[:, None, None] * u[:, :, None] * u[:, None, :]
        gr = r.copy()
        gr[:, :self.rows] = psi[:, None] * u
        g = gr @ self.A
        H = self.A.T @ (Hr @ self.A)                                        # (K, p, p)
        definite = np.all(np.linalg.eigvalsh(H) > 0, axis=1)
        if not definite.all():
            Ae = self._latent_jacobian(self._at(x)[1])
            H[~definite] = (np.swapaxes(Ae, 1, 2) @ Ae)[~definite]
        return g, H

    def _latent_jacobian(self, robust) -> np.ndarray:
        """dE/dx per trial (K, m, p): A with the kernel applied to its rows."""
        return self._apply(robust, np.broadcast_to(self.A, (len(self.b),) + self.A.shape))

    def _at(self, x):
        r = self.b + x @ self.A.T
        robust = RobustRows(self.kind, r[:, :self.rows], self.k)
        return np.concatenate([robust.residual, r[:, self.rows:]], axis=1), robust

    def _apply(self, robust, X):
        return np.concatenate([robust.apply(X[:, :self.rows]), X[:, self.rows:]], axis=1)

    def project(self, X: np.ndarray) -> np.ndarray:
        """(K, m, P) -> (K m, P)."""
        K, m = X.shape[:2]
        if self.kind is None:
            return (self.P @ X).reshape(K * m, -1)
        Y = self._apply(self.robust, X)
        return (Y - self.Q @ (np.swapaxes(self.Q, 1, 2) @ Y)).reshape(K * m, -1)


def wrench_profile_residuals(arm, batch: WrenchBatch, q0, sensor2base, c, jacobians=True):
    """Errors in variables with the trials' true wrenches profiled out: per trial
    ``[(tau_i - c - J_F^T w_i) / sigma_tau (n); (w_i - w_meas_i) / sigma_w (6)]`` at the
    best ``w_i`` (:class:`_Profile`; a robust kernel of the batch on the n torque rows),
    K (n + 6) in all. Blocks: params, sensor, c, q0."""
    q0 = np.asarray(q0, dtype=float)
    n, K = arm.n, len(batch.tau)
    J = kin.geometric_jacobian(arm, q0[None, :], sensor2base)[0]            # (6, n)
    sw = batch.wrench_sigma
    A = np.concatenate([-J.T / batch.torque_sigma, np.diag(1.0 / sw)], axis=0)
    b = np.concatenate([(batch.tau - c[None, :]) / batch.torque_sigma, -batch.wrench / sw],
                       axis=1)                                             # (K, n + 6)
    profile = _Profile(b, A, batch.robust, batch.robust_k, n)
    r = profile.residual.reshape(-1)
    if not jacobians:
        return r
    w = profile.x                                                           # (K, 6)
    torques = replace(batch, whitener=np.eye(n) / batch.torque_sigma, robust=None)
    _, blocks = wrench_residuals(arm, torques, q0, sensor2base, c, wrench=w,
                                 wrench_jacobian=False)
    # torque rows (K n, p); the measured wrenches' rows do not depend on them
    return r, [profile.project(np.concatenate([B.reshape(K, n, -1),
                                               np.zeros((K, 6, B.shape[1]))], axis=1))
               for B in blocks]


def make_wrench_profile_factor(layout: ParamLayout, batch: WrenchBatch, dh_keys, sensor_key,
                               c_key, q_key, q_const=None):
    """A CustomFactor over :func:`wrench_profile_residuals`, all trials in one."""
    return _jmm_factor(layout, batch, dh_keys, sensor_key, c_key, q_key, [], q_const,
                       lambda cur, q0, S, c, _, jac: wrench_profile_residuals(
                           cur, batch, q0, S, c, jacobians=jac))


def _jmm_factor(layout: ParamLayout, batch: WrenchBatch, dh_keys, sensor_key, c_key, q_key,
                extra, q_const, residuals):
    """A CustomFactor of K (n + 6) rows over a JMM residual ``residuals(arm, q0, S, c, xs,
    jacobians)`` with blocks params, sensor, c, q0, then one per ``extra`` (key, dim)
    variable (``xs``: their values). ``q_key`` None: exact readings ``q_const``."""
    arm = layout.arm
    joints = [j for j in range(arm.n - 1) if dh_keys[j] is not None]   # the last link moves
    cols = [layout.free_columns(j) for j in joints]                     # no axis
    keys = [dh_keys[j] for j in joints] + [sensor_key, c_key]
    dims = [len(cc) for cc in cols] + [6, arm.n]
    if q_key is not None:
        keys.append(q_key)
        dims.append(arm.n)
    keys += [k for k, _ in extra]
    dims += [d for _, d in extra]
    m = len(batch.tau) * (arm.n + 6)

    def error(this, values, H):
        cur = layout.arm_at(values, dh_keys, joints)
        S = values.atPose3(sensor_key).matrix()
        c = values.atVector(c_key)
        q0 = q_const if q_key is None else values.atVector(q_key)
        xs = [values.atVector(k) for k, _ in extra]
        if H is None:
            return residuals(cur, q0, S, c, xs, False)
        r, (J_par, J_sen, J_c, J_q, *J_x) = residuals(cur, q0, S, c, xs, True)
        blocks = [J_par[:, cc] for cc in cols] + [J_sen, J_c]
        if q_key is not None:
            blocks.append(J_q)
        set_jacobians(H, blocks + J_x, m, dims)
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)


# --------------------------------------------------------------------------------------
# n < 6: the trials' true wrenches constrained to the seed's model, w_i = w0 + J_F lam_i.

def span_residuals(arm, batch: WrenchBatch, q0, sensor2base, c, w0, lam, jacobians=True,
                   lam_jacobian=True):
    """The 5-DOF JMM model with the trials' true wrenches ``w_i = w0 + J_F lam_i`` (a
    constant preload w0 (6,) and a wrench in the range of J_F per trial, lam (K, n)):
    residual per trial ``[(tau_i - c - J_F^T w_i) / sigma_tau (n); (w_meas_i - w_i) /
    sigma_w (6)]``, K (n + 6) in all. Jacobians: params (., 4n), sensor (., 6), c (., n),
    q0 (., n), w0 (., 6) and, unless ``lam_jacobian`` is false, lam (., n K) (block
    diagonal: its memory grows as K^2)."""
    q0 = np.asarray(q0, dtype=float)
    lam = np.asarray(lam, dtype=float).reshape(-1, arm.n)
    n, K = arm.n, len(batch.tau)
    F = kin.frames(arm, q0[None, :])
    om, v0 = (x[0] for x in kin.joint_twists(arm, q0[None, :], F))   # (n, 3)
    J = kin.twists_in_frame(om, v0, sensor2base).T                    # (6, n) = J_F
    JL = lam @ J.T                                                    # (K, 6): J_F lam_i
    w = w0[None, :] + JL                                              # (K, 6) true wrenches
    sw = batch.wrench_sigma
    r_t = (batch.tau - c[None, :] - w @ J) / batch.torque_sigma       # (K, n)
    r_w = (batch.wrench - w) / sw                                     # (K, 6)
    r = np.concatenate([r_t, r_w], axis=1)                            # (K, n + 6)
    robust = RobustRows(batch.robust, r, batch.robust_k)
    if not jacobians:
        return robust.residual.reshape(-1)
    # d(J^T w)/d(.) at fixed w: the static-wrench factor's derivatives (unit whitener)
    raw = WrenchBatch(np.zeros((K, n)), w, 1.0, 0.0, 0.0, whitener=np.eye(n))
    _, (A_par, A_sen, _, A_q) = wrench_residuals(arm, raw, q0, sensor2base, np.zeros(n))
    # A_* = -d(J^T w)/d(.), (K n, .); d(J lam_i)/d(.) by brackets of the twists
    omp, v0p = (x[0] for x in kin.param_twists(arm, q0[None, :], F))  # (4n, 3)

    def d_J_lam(om_k, v_k, first_link):
        """d(J lam_i) (K, 6, P) for twists (P, 3) moving links first_link[p] + 1 .."""
        affected = (np.arange(n)[None, :] > first_link[:, None]).astype(float)   # (P, n)
        lw = lam[:, None, :] * affected[None]                                     # (K, P, n)
        S_om, S_v = lw @ om, lw @ v0                                              # (K, P, 3)
        d_om, d_v = _bracket(om_k[None], v_k[None], S_om, S_v)
        return np.swapaxes(kin.twists_in_frame(d_om, d_v, sensor2base), 1, 2)   # (K, 6, P)

    D_par = d_J_lam(omp, v0p, np.repeat(np.arange(n), 4))
    D_q = d_J_lam(om, v0, np.arange(n))
    # sensor F Exp([phi, rho]): d(R^T x)/dphi = [R^T x]x, d v_F/drho = [omega_F]x
    D_sen = np.zeros((K, 6, 6))
    D_sen[:, :3, :3] = skew(JL[:, :3])
    D_sen[:, 3:, :3] = skew(JL[:, 3:])
    D_sen[:, :3, 3:] = skew(JL[:, 3:])

    def rows(A, D):
        """Stack torque rows (-d(J^T w) - J^T D) / sigma_tau and wrench rows -D / sigma_w."""
        top = (A.reshape(K, n, -1) - np.einsum("in,kip->knp", J, D)) / batch.torque_sigma
        return robust.apply(np.concatenate([top, -D / sw[None, :, None]], axis=1))

    blocks = [rows(A_par, D_par), rows(A_sen, D_sen), rows(A_q, D_q)]
    d_c = np.zeros((K, n + 6, n))
    d_c[:, :n] = -np.eye(n) / batch.torque_sigma
    d_w0 = np.concatenate([np.broadcast_to(-J.T / batch.torque_sigma, (K, n, 6)),
                           np.broadcast_to(-np.diag(1.0 / sw), (K, 6, 6))], axis=1)
    out = [b.reshape(K * (n + 6), -1) for b in
           (blocks[0], blocks[1], robust.apply(d_c), blocks[2], robust.apply(d_w0))]
    if lam_jacobian:
        d_lam = np.zeros((K, n + 6, n * K))
        for i in range(K):
            d_lam[i, :, n * i:n * i + n] = span_lam_matrix(J, batch)
        out.append(robust.apply(d_lam).reshape(K * (n + 6), -1))
    return robust.residual.reshape(-1), out


def span_lam_matrix(J: np.ndarray, batch: WrenchBatch) -> np.ndarray:
    """``A = d r_i / d lam_i`` ((n + 6) x n) of :func:`span_residuals` (without a robust
    kernel), the same for every trial: ``[-J_F^T J_F / sigma_tau; -J_F / sigma_w]``."""
    return np.concatenate([-(J.T @ J) / batch.torque_sigma, -J / batch.wrench_sigma[:, None]],
                          axis=0)


def span_profile_residuals(arm, batch: WrenchBatch, q0, sensor2base, c, w0, jacobians=True):
    """:func:`span_residuals` with the trials' ``lam_i`` profiled out (variable projection,
    :class:`_Profile`; A: :func:`span_lam_matrix`; a robust kernel of the batch on each
    trial's n + 6 rows). Blocks: params, sensor, c, q0, w0."""
    n, K = arm.n, len(batch.tau)
    J = kin.geometric_jacobian(arm, np.asarray(q0, dtype=float)[None, :], sensor2base)[0]
    plain = replace(batch, robust=None)
    b = span_residuals(arm, plain, q0, sensor2base, c, w0, np.zeros((K, n)),
                       jacobians=False).reshape(K, n + 6)
    profile = _Profile(b, span_lam_matrix(J, batch), batch.robust, batch.robust_k, n + 6)
    r = profile.residual.reshape(-1)
    if not jacobians:
        return r
    _, blocks = span_residuals(arm, plain, q0, sensor2base, c, w0, profile.x,
                               lam_jacobian=False)
    return r, [profile.project(B.reshape(K, n + 6, -1)) for B in blocks]


def make_span_factor(layout: ParamLayout, batch: WrenchBatch, dh_keys, sensor_key, c_key,
                     q_key, w0_key, lam_key, q_const=None):
    """A CustomFactor over :func:`span_residuals` (``q_key`` None: exact readings)."""
    extra = [(w0_key, 6), (lam_key, layout.arm.n * len(batch.tau))]
    return _jmm_factor(layout, batch, dh_keys, sensor_key, c_key, q_key, extra, q_const,
                       lambda cur, q0, S, c, xs, jac: span_residuals(
                           cur, batch, q0, S, c, xs[0], xs[1], jacobians=jac))


def make_span_profile_factor(layout: ParamLayout, batch: WrenchBatch, dh_keys, sensor_key,
                             c_key, q_key, w0_key, q_const=None):
    """A CustomFactor over :func:`span_profile_residuals`: all trials in one factor, no
    lam variables (``q_key`` None: exact readings)."""
    return _jmm_factor(layout, batch, dh_keys, sensor_key, c_key, q_key, [(w0_key, 6)],
                       q_const, lambda cur, q0, S, c, xs, jac: span_profile_residuals(
                           cur, batch, q0, S, c, xs[0], jacobians=jac))
