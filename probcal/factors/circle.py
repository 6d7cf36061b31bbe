"""Circle point analysis factors.

Point-on-circle: a swept marker point ``p`` (tracker frame) against its circle, a Pose3
``circle2tracker`` (origin at the centre, z along the axis) and a radius ``r``. With
``c = circle2tracker^-1 p`` the residual is ``[c_z, sqrt(c_x^2 + c_y^2) - r] / sigma``
(out of plane, radial). It does not use the swept joint's readings, as in classical CPA.

Axis: ties circle j's axis to joint j's axis predicted by the DH variables, the tracker
frame and the sweep's home configuration: joint j moves about z_{j-1} through o_{j-1}
(frame 0), mapped to the tracker frame as ``u``, ``o``. Residual (4):
``[x_c . u, y_c . u] / sigma_dir`` and ``[x_c . e, y_c . e] / sigma_pos`` with
``e = (I - u u^T)(o - c)`` the perpendicular from the centre ``c`` to the predicted line and
``x_c, y_c`` the circle frame's axes. Keys: free DH of joints
before j, the tracker (Pose3), the circle (Pose3), the sweep's joint readings (vector).
A prismatic joint's sweep is a line: only its direction is tied (2 residuals).
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from probcal.factors.common import ParamLayout, RobustRows, set_jacobians
from probcal.model import kinematics as kin
from probcal.spatial import cross, skew


@dataclass
class SweepPoints:
    xyz: np.ndarray          # (N, 3) tracker frame
    sigma: float             # position sigma (m)
    readings: np.ndarray | None = None   # (N,) the swept joint's readings (initial fit only)
    line: bool = False       # a prismatic joint's sweep: points on a line along z
    robust: str | None = None
    robust_k: float = 1.0


def circle_residuals(batch: SweepPoints, circle2tracker, radius, jacobians=True):
    """Whitened (2N,) residual; Jacobians (2N, 6) for the circle pose, (2N, 1) for r.

    For a line (``batch.line``) the residual is the point's offset ``[c_x, c_y]`` from the
    frame's z axis and ``radius`` is unused (its Jacobian is omitted).
    """
    R, t = circle2tracker[:3, :3], circle2tracker[:3, 3]
    c = (batch.xyz - t) @ R                                   # (N, 3) in circle frame
    rho = np.hypot(c[:, 0], c[:, 1])
    if batch.line:
        r = c[:, :2] / batch.sigma
    else:
        r = np.stack([c[:, 2], rho - radius], axis=1) / batch.sigma
    robust = RobustRows(batch.robust, r, batch.robust_k)
    if not jacobians:
        return robust.residual.reshape(-1)
    # c' = c - omega x c - v  ->  dc/domega = [c]x, dc/dv = -I
    dc = np.concatenate([skew(c), -np.broadcast_to(np.eye(3), c.shape + (3,))], axis=2)
    if batch.line:
        J = robust.apply(dc[:, :2] / batch.sigma)
        return robust.residual.reshape(-1), [J.reshape(-1, 6)]
    rho_s = np.maximum(rho, 1e-12)
    drad = (c[:, 0, None] * dc[:, 0] + c[:, 1, None] * dc[:, 1]) / rho_s[:, None]
    J = robust.apply(np.stack([dc[:, 2], drad], axis=1) / batch.sigma)
    Jr = np.zeros((len(c), 2, 1))
    Jr[:, 1, 0] = -1.0 / batch.sigma
    return robust.residual.reshape(-1), [J.reshape(-1, 6), robust.apply(Jr).reshape(-1, 1)]


def make_circle_factor(batch: SweepPoints, circle_key: int, radius_key: int | None):
    """Point-on-circle factor (keys: circle, radius), or point-on-line (key: line)."""
    m = 2 * len(batch.xyz)
    keys = [circle_key] if batch.line else [circle_key, radius_key]
    dims = [6] if batch.line else [6, 1]

    def error(this, values, H):
        C = values.atPose3(circle_key).matrix()
        rad = 0.0 if batch.line else float(values.atVector(radius_key)[0])
        if H is None:
            return circle_residuals(batch, C, rad, jacobians=False)
        r, blocks = circle_residuals(batch, C, rad)
        set_jacobians(H, blocks, m, dims)
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)


@dataclass
class AxisTie:
    joint: int               # 0-based index of the swept joint
    prismatic: bool
    sigma_direction: float   # rad
    sigma_position: float    # m

    @property
    def dim(self) -> int:
        return 2 if self.prismatic else 4


def axis_residuals(arm, tie: AxisTie, q_home, base2tracker, circle2tracker, jacobians=True):
    """Whitened residual (2 or 4,); Jacobians: (m, 4n) params, (m, 6) tracker, (m, 6) circle,
    (m, n) joint readings.

    The position part uses the perpendicular from the centre to the predicted line,
    ``P (o - c)`` with ``P = I - u u^T``, so it does not change when ``o`` slides along it.
    """
    j = tie.joint
    F = kin.frames(arm, np.asarray(q_home, dtype=float)[None, :])
    z0, o0 = F[0, j, :3, 2], F[0, j, :3, 3]                     # axis of joint j in frame 0
    Rtb, ttb = base2tracker[:3, :3], base2tracker[:3, 3]
    Rc, c = circle2tracker[:3, :3], circle2tracker[:3, 3]
    u, o = Rtb @ z0, Rtb @ o0 + ttb
    X = Rc[:, :2]                                               # circle x, y axes (3, 2)
    d = o - c
    s = float(u @ d)
    perp = d - u * s
    w = np.r_[np.full(2, 1.0 / tie.sigma_direction), np.full(2, 1.0 / tie.sigma_position)]
    r = np.r_[X.T @ u, X.T @ perp] * w
    m = tie.dim
    if not jacobians:
        return r[:m]

    def line_motion(du, do):
        """Residual rows (K, 4) for motions du, do (K, 3) of the predicted line."""
        ds = du @ d + do @ u
        dperp = do - du * s - ds[:, None] * u[None, :]
        return np.concatenate([du @ X, dperp @ X], axis=1) * w

    def axis_motion(om, v0):
        """Residual rows for spatial twists (K, 3) moving frame j-1 (frame 0 coordinates)."""
        du = cross(om, z0[None, :]) @ Rtb.T
        do = (cross(om, o0[None, :]) + v0) @ Rtb.T
        return line_motion(du, do)

    om, v0 = kin.param_twists(arm, q_home, F)
    J_par = np.zeros((4, om.shape[1]))
    n_before = 4 * j                                            # only links before joint j
    J_par[:, :n_before] = axis_motion(om[0, :n_before], v0[0, :n_before]).T
    omq, v0q = kin.joint_twists(arm, q_home, F)
    J_q = np.zeros((4, arm.n))
    J_q[:, :j] = axis_motion(omq[0, :j], v0q[0, :j]).T
    # tracker T Exp([w, v]): du = Rtb (w x z0), do = Rtb (w x o0 + v)
    eye = np.eye(3)
    du_w = -(Rtb @ skew(z0)).T                                  # rows: du for unit w_k
    do_w = -(Rtb @ skew(o0)).T
    J_trk = np.zeros((4, 6))
    J_trk[:, :3] = line_motion(du_w, do_w).T
    J_trk[:, 3:] = line_motion(np.zeros((3, 3)), Rtb.T).T
    # circle C Exp([w, v]): x_k' = Rc Exp(w) e_k, c' = c + Rc v
    J_cir = np.zeros((4, 6))
    P = eye - np.outer(u, u)
    for k in range(2):
        J_cir[k, :3] = np.cross(eye[k], Rc.T @ u)
        J_cir[2 + k, :3] = np.cross(eye[k], Rc.T @ perp)
        J_cir[2 + k, 3:] = -(Rc.T @ P @ X[:, k])
    J_cir *= w[:, None]
    return r[:m], [J_par[:m], J_trk[:m], J_cir[:m], J_q[:m]]


def make_axis_factor(layout: ParamLayout, tie: AxisTie, dh_keys, tracker_key, circle_key,
                     q_key, q_const=None):
    """``q_key`` None: the joint readings ``q_const`` are exact constants."""
    arm = layout.arm
    joints = [i for i in range(tie.joint) if dh_keys[i] is not None]
    cols = [layout.free_columns(i) for i in joints]
    keys = [dh_keys[i] for i in joints] + [tracker_key, circle_key]
    dims = [len(c) for c in cols] + [6, 6]
    if q_key is not None:
        keys.append(q_key)
        dims.append(arm.n)
    m = tie.dim

    def error(this, values, H):
        cur = layout.arm_at(values, dh_keys, joints)
        T = values.atPose3(tracker_key).matrix()
        C = values.atPose3(circle_key).matrix()
        qh = q_const if q_key is None else values.atVector(q_key)
        if H is None:
            return axis_residuals(cur, tie, qh, T, C, jacobians=False)
        r, (J_par, J_trk, J_cir, J_q) = axis_residuals(cur, tie, qh, T, C)
        blocks = [J_par[:, c] for c in cols] + [J_trk, J_cir]
        if q_key is not None:
            blocks.append(J_q)
        set_jacobians(H, blocks, m, dims)
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)
