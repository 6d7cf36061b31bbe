"""Pose-tracker factor (open loop): a tracker measures markers on the last link.

Measurement model, for pose i of one (tracker, marker) batch:
``p_i = base2tracker * T_0n(q_i) * marker2last * 0`` (the marker's origin, tracker frame),
and when orientations are measured ``R_i = R(base2tracker) R_0n(q_i) R(marker2last)``.
Residual per pose: ``[p_pred - p_meas (3); log(R_meas^T R_pred) (3, optional)]``, whitened by
``Sigma_i = diag(sigma_p^2 I, sigma_o^2 I) + J_q diag(sigma_q^2) J_q^T`` (joint-reading noise
propagated through the arm's joint Jacobian at the current estimate: errors in variables).
Keys: one per joint with free DH parameters, the tracker (Pose3), the marker (Point3, or
Pose3 when orientations are measured).

:class:`PointGroupBatch` / :func:`make_group_factor`: M point markers of one tracker at the
same poses, whitened jointly per pose (3M x 3M) because they share the joint errors.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np

from probcal.factors.common import LastEvaluation, ParamLayout, RobustRows, batch_whitener
from probcal.model import kinematics as kin
from probcal.spatial import skew, so3_log, so3_right_jacobian_inv


@dataclass
class PoseBatch:
    """One tracker's measurements of one marker (SI)."""

    q: np.ndarray                  # (N, n) joint readings
    xyz: np.ndarray                # (N, 3) marker positions in the tracker frame
    quat_R: np.ndarray | None      # (N, 3, 3) measured marker orientations, or None
    position_sigma: float
    orientation_sigma: float
    joint_sigma: np.ndarray        # (n,) joint-reading sigmas (rad or m)
    robust: str | None = None
    robust_k: float = 1.0

    @property
    def has_orientation(self) -> bool:
        return self.quat_R is not None

    @property
    def dim(self) -> int:
        return (6 if self.has_orientation else 3) * len(self.q)


def pose_residuals(arm, batch: PoseBatch, base2tracker, marker2last, jacobians=True, F=None,
                   joint_jacobian=False):
    """Whitened residual (m,) and, if asked, Jacobians (m, 4n), (m, 6), (m, 3 or 6), and
    with ``joint_jacobian`` a fourth, (N, k, n): the whitened residual of each pose w.r.t.
    its joint angles (for a model that moves them, probcal.model.deflection).

    The marker Jacobian is w.r.t. the marker point (3 columns) for a position-only batch
    and w.r.t. the marker Pose3 tangent ``[omega, v]`` (6 columns) otherwise. ``F``:
    ``kin.frames(arm, batch.q)`` when the caller has it.
    """
    q = batch.q
    N = q.shape[0]
    if F is None:
        F = kin.frames(arm, q)
    T = F[:, -1]
    R0n, t0n = T[:, :3, :3], T[:, :3, 3]
    Rtb, ttb = base2tracker[:3, :3], base2tracker[:3, 3]
    Rm, pm = marker2last[:3, :3], marker2last[:3, 3]
    p0 = R0n @ pm + t0n
    res_p = p0 @ Rtb.T + ttb - batch.xyz
    S = skew(p0)                                  # rows: w x p0 = w @ S, (N, K, 3) @ (N, 3, 3)
    eiv = bool(np.any(batch.joint_sigma > 0))
    need_q = eiv or (jacobians and joint_jacobian)
    if need_q:
        om_q, v0_q = kin.joint_twists(arm, q, F)
        dq_p = (om_q @ S + v0_q) @ Rtb.T                            # (N, n, 3)
    ori = batch.has_orientation
    k = 6 if ori else 3
    if ori:
        R_pred = Rtb @ R0n @ Rm
        res_o = so3_log(np.swapaxes(batch.quat_R, 1, 2) @ R_pred)
        Jri = so3_right_jacobian_inv(res_o)
        # body rate of R_pred for a spatial angular velocity w (frame 0): R_pred^T Rtb w
        B = np.swapaxes(R_pred, 1, 2) @ Rtb                          # (N, 3, 3)
        r = np.concatenate([res_p, res_o], axis=1)
        if need_q:
            dq_o = np.einsum("nij,nkj->nki", Jri @ B, om_q)          # (N, n, 3)
            Jq = np.concatenate([dq_p, dq_o], axis=2)                # (N, n, 6)
        base_var = np.r_[np.full(3, batch.position_sigma ** 2),
                         np.full(3, batch.orientation_sigma ** 2)]
    else:
        r = res_p
        if need_q:
            Jq = dq_p
        base_var = np.full(3, batch.position_sigma ** 2)
    if eiv:
        cov = np.swapaxes(Jq * batch.joint_sigma[:, None] ** 2, 1, 2) @ Jq + np.diag(base_var)
        W = batch_whitener(cov)                                      # (N, k, k)
        rw = np.einsum("nij,nj->ni", W, r)
    else:                                                            # exact joint readings
        w_diag = 1.0 / np.sqrt(base_var)
        rw = r * w_diag
    robust = RobustRows(batch.robust, rw, batch.robust_k)
    if not jacobians:
        return robust.residual.reshape(-1)
    om, v0 = kin.param_twists(arm, q, F)
    P = om.shape[1]
    J_par = np.empty((N, k, P))
    J_par[:, :3] = np.swapaxes((om @ S + v0) @ Rtb.T, 1, 2)
    J_trk = np.zeros((N, k, 6))
    J_trk[:, :3, :3] = -Rtb @ S
    J_trk[:, :3, 3:] = Rtb
    if ori:
        J_par[:, 3:] = np.einsum("nij,nkj->nik", Jri @ B, om)
        # tracker rotation: R_pred = Rtb Exp(w) R0n Rm -> body rate (R0n Rm)^T w
        J_trk[:, 3:, :3] = Jri @ np.swapaxes(R0n @ Rm, 1, 2)
        J_mk = np.zeros((N, 6, 6))
        J_mk[:, :3, 3:] = Rtb @ R0n @ Rm
        J_mk[:, 3:, :3] = Jri
    else:
        J_mk = Rtb @ R0n                                             # (N, 3, 3)
    if eiv:
        out = [W @ J_par, W @ J_trk, W @ J_mk]
        J_q = W @ np.swapaxes(Jq, 1, 2) if joint_jacobian else None
    else:
        out = [J_par * w_diag[:, None], J_trk * w_diag[:, None], J_mk * w_diag[:, None]]
        J_q = np.swapaxes(Jq, 1, 2) * w_diag[:, None] if joint_jacobian else None
    blocks = [robust.apply(b).reshape(N * k, -1) for b in out]
    if joint_jacobian:
        blocks.append(robust.apply(J_q))
    return robust.residual.reshape(-1), blocks


def make_pose_factor(layout: ParamLayout, batch: PoseBatch, dh_keys: list[int | None],
                     tracker_key: int, marker_key: int, deflection=None) -> gtsam.CustomFactor:
    """A CustomFactor holding the whole batch. ``dh_keys[j]`` is None for a fully held joint.
    ``deflection``: optional ``(D, key)``, the joint angles are ``q + D e`` with ``e`` the
    vector variable ``key`` and ``D`` (N, n, k) its regressor (probcal.model.deflection)."""
    arm = layout.arm
    joints = [j for j, key in enumerate(dh_keys) if key is not None]
    keys = [dh_keys[j] for j in joints] + [tracker_key, marker_key]
    cols = [layout.free_columns(j) for j in joints]
    m = batch.dim
    marker_dim = 6 if batch.has_orientation else 3
    dims = [len(c) for c in cols] + [6, marker_dim]
    D = None
    if deflection is not None:
        D, e_key = deflection
        keys.append(e_key)
        dims.append(D.shape[2])

    # the last values' frames (they depend on the DH parameters and deflection only) and
    # their residual and Jacobians (LastEvaluation)
    last = {"params": None, "F": None, "batch": batch}
    cache = LastEvaluation()

    def error(this, values, H):
        free = [None] * arm.n
        for j, key in zip(joints, keys):
            free[j] = values.atVector(key)
        params = layout.full_params(free)
        Ttb = values.atPose3(tracker_key).matrix()
        if batch.has_orientation:
            Tm = values.atPose3(marker_key).matrix()
        else:
            Tm = np.eye(4)
            Tm[:3, 3] = values.atPoint3(marker_key)
        e = values.atVector(keys[-1]) if D is not None else np.zeros(0)
        geometry = params.tobytes() + e.tobytes()
        if geometry != last["params"]:
            cur = arm.with_params(params)
            b = batch if D is None else replace(batch, q=batch.q + D @ e)
            last.update(params=geometry, F=kin.frames(cur, b.q), batch=b, arm=cur)

        def linearized():
            r, (J_par, J_trk, J_mk, *J_q) = pose_residuals(last["arm"], last["batch"], Ttb, Tm,
                                                           F=last["F"],
                                                           joint_jacobian=D is not None)
            blocks = [J_par[:, c] for c in cols] + [J_trk, J_mk]
            if D is not None:
                blocks.append((J_q[0] @ D).reshape(m, -1))
            return r, blocks

        return cache.answer((geometry, Ttb.tobytes(), Tm.tobytes()), H,
                            lambda: pose_residuals(last["arm"], last["batch"], Ttb, Tm,
                                                   jacobians=False, F=last["F"]),
                            linearized, m, dims)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)


# --------------------------------------------------------------------------------------
# Several point markers of one tracker at the same poses: one rigid group.

@dataclass
class PointGroupBatch:
    """M point markers of one tracker read at the same N poses (SI).

    All markers sit on the last link, so a pose's joint-reading errors move them together:
    the 3M positions of pose i are whitened jointly by
    ``sigma_p^2 I + J_q diag(sigma_q^2) J_q^T`` with ``J_q`` (3M x n) stacked over the
    markers (errors in variables shared by the group; per-marker blocks would count each
    joint error M times over).
    """

    q: np.ndarray                  # (N, n) joint readings, shared by the markers
    xyz: np.ndarray                # (N, M, 3) marker positions in the tracker frame
    position_sigma: float
    joint_sigma: np.ndarray        # (n,)
    robust: str | None = None
    robust_k: float = 1.0

    @property
    def markers(self) -> int:
        return self.xyz.shape[1]

    @property
    def dim(self) -> int:
        return 3 * self.xyz.shape[0] * self.xyz.shape[1]


def group_residuals(arm, batch: PointGroupBatch, base2tracker, points, jacobians=True, F=None,
                    joint_jacobian=False):
    """Whitened residual (N 3M,) (pose-major, then marker, then xyz) and, if asked, the
    Jacobians (N 3M, 4n) params, (N 3M, 6) tracker and, per marker, (N 3M, 3) its point;
    with ``joint_jacobian`` last (N, 3M, n), w.r.t. each pose's joint angles.
    ``points`` (M, 3): the markers' positions in the last frame."""
    q = batch.q
    N, M = batch.xyz.shape[:2]
    if F is None:
        F = kin.frames(arm, q)
    T = F[:, -1]
    R0n, t0n = T[:, :3, :3], T[:, :3, 3]
    Rtb, ttb = base2tracker[:3, :3], base2tracker[:3, 3]
    p0 = np.einsum("nij,mj->nmi", R0n, np.asarray(points, dtype=float)) + t0n[:, None, :]
    r = (p0 @ Rtb.T + ttb - batch.xyz).reshape(N, 3 * M)
    S = skew(p0.reshape(-1, 3)).reshape(N, M, 3, 3)                  # w x p0 = w @ S
    var = np.full(3 * M, batch.position_sigma ** 2)
    eiv = bool(np.any(batch.joint_sigma > 0))
    if eiv or (jacobians and joint_jacobian):
        om_q, v0_q = kin.joint_twists(arm, q, F)                      # (N, n, 3)
        Jq = (np.einsum("nks,nmsi->nkmi", om_q, S) + v0_q[:, :, None, :]) @ Rtb.T
        Jq = Jq.reshape(N, arm.n, 3 * M)
    if eiv:
        cov = np.swapaxes(Jq * batch.joint_sigma[:, None] ** 2, 1, 2) @ Jq + np.diag(var)
        W = batch_whitener(cov)                                       # (N, 3M, 3M)
    else:
        W = np.broadcast_to(np.diag(1.0 / np.sqrt(var)), (N, 3 * M, 3 * M))
    robust = RobustRows(batch.robust, np.einsum("nij,nj->ni", W, r), batch.robust_k)
    if not jacobians:
        return robust.residual.reshape(-1)
    om, v0 = kin.param_twists(arm, q, F)                              # (N, P, 3)
    J_par = (np.einsum("nps,nmsi->nmip", om, S) + np.swapaxes(v0, 1, 2)[:, None])
    J_par = np.einsum("ij,nmjp->nmip", Rtb, J_par).reshape(N, 3 * M, -1)
    J_trk = np.concatenate([-Rtb @ S, np.broadcast_to(Rtb, (N, M, 3, 3))], axis=3)
    J_trk = J_trk.reshape(N, 3 * M, 6)
    out = [W @ J_par, W @ J_trk]
    RtR = Rtb @ R0n                                                   # (N, 3, 3)
    for m in range(M):
        J_m = np.zeros((N, 3 * M, 3))
        J_m[:, 3 * m:3 * m + 3] = RtR
        out.append(W @ J_m)
    blocks = [robust.apply(b).reshape(N * 3 * M, -1) for b in out]
    if joint_jacobian:
        blocks.append(robust.apply(W @ np.swapaxes(Jq, 1, 2)))
    return robust.residual.reshape(-1), blocks


def make_group_factor(layout: ParamLayout, batch: PointGroupBatch, dh_keys: list[int | None],
                      tracker_key: int, marker_keys: list[int], deflection=None
                      ) -> gtsam.CustomFactor:
    """A CustomFactor over a :class:`PointGroupBatch` (marker keys are Point3).
    ``deflection``: optional ``(D, key)`` as in :func:`make_pose_factor`."""
    arm = layout.arm
    joints = [j for j, key in enumerate(dh_keys) if key is not None]
    keys = [dh_keys[j] for j in joints] + [tracker_key, *marker_keys]
    cols = [layout.free_columns(j) for j in joints]
    m = batch.dim
    dims = [len(c) for c in cols] + [6] + [3] * len(marker_keys)
    D = None
    if deflection is not None:
        D, e_key = deflection
        keys.append(e_key)
        dims.append(D.shape[2])
    last = {"params": None, "F": None, "batch": batch}
    cache = LastEvaluation()

    def error(this, values, H):
        free = [None] * arm.n
        for j, key in zip(joints, keys):
            free[j] = values.atVector(key)
        params = layout.full_params(free)
        e = values.atVector(keys[-1]) if D is not None else np.zeros(0)
        geometry = params.tobytes() + e.tobytes()
        if geometry != last["params"]:
            cur = arm.with_params(params)
            b = batch if D is None else replace(batch, q=batch.q + D @ e)
            last.update(params=geometry, F=kin.frames(cur, b.q), batch=b, arm=cur)
        Ttb = values.atPose3(tracker_key).matrix()
        pts = np.array([values.atPoint3(k) for k in marker_keys])

        def linearized():
            r, blocks = group_residuals(last["arm"], last["batch"], Ttb, pts, F=last["F"],
                                        joint_jacobian=D is not None)
            J_par, J_trk, *J_mk = blocks[:2 + len(marker_keys)]
            out = [J_par[:, c] for c in cols] + [J_trk, *J_mk]
            if D is not None:
                out.append((blocks[-1] @ D).reshape(m, -1))
            return r, out

        return cache.answer((geometry, Ttb.tobytes(), pts.tobytes()), H,
                            lambda: group_residuals(last["arm"], last["batch"], Ttb, pts,
                                                    jacobians=False, F=last["F"]),
                            linearized, m, dims)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)
