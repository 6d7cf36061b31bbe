"""Open-loop calibration by plain nonlinear least squares (the scipy baseline).

Measurement model (SI units; ``A2B`` maps A coordinates to B coordinates): a marker
fixed to the last link at ``marker2last`` is seen by tracker ``t`` at

    position    m = base2tracker_t @ T_0n(q) @ marker2last[:3, 3]
    orientation R = R(base2tracker_t) R_0n(q) R(marker2last)      (optional, quaternions)

Residuals are whitened by the sensor sigmas: ``(pred - m) / position_sigma`` and
``log(R_meas^T R_pred) / orientation_sigma`` (rad, an SO(3) tangent vector). Joint
readings are taken as exact (a plain least-squares fit; the factor graph also models
their noise, so its standard deviations come out slightly larger).

Unknowns: the DH parameters (absolute values, :attr:`Arm.param_names` order), each
tracker frame and each marker. A frame ``T = (R, t)`` is updated by a local
perturbation ``xi = [omega, v]`` (rotation first, as GTSAM's Pose3 tangent):
``R = R0 Exp(omega)``, ``t = t0 + R0 v``, which agrees with ``T0 * Exp(xi)`` to first
order; the covariance is evaluated at the solution with ``xi = 0``, so it is the
covariance of ``xi`` in ``T_hat * Exp(xi)``. A marker without orientation measurements
is a point: its offset ``p_n`` (frame n) is updated additively and its rotation is
kept as given. Parameter names: DH ``j2.a``; tracker ``tracker.<name>.wx|wy|wz|vx|vy|vz``;
point marker ``marker.<name>.x|y|z``; pose marker ``marker.<name>.wx..vz``.

Identifiability: the same rule as the factor graph (:mod:`probcal.identifiability`):
at the initial point the whitened Jacobian is column-normalized, the frame columns are
taken first and then the DH columns base to tip; a DH column with (almost) nothing left
after projecting out the columns kept before it is held at its nominal value and
reported (the seed paper's n/a). So the tracker frame absorbs joint 1's
``theta_offset`` and ``d``, the marker the last link's four parameters, and of two
dependent DH parameters the one nearer the tip is held (tests/test_open_loop_classic.py
lists what is held for 6R, parallel-axis and prismatic arms).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import scipy.linalg

from probcal.classic.registration import (initial_open_loop_frames, marker_offset_given_tracker,
                                          marker_rotation_given_tracker)
from probcal.errors import CalibrationError
from probcal.identifiability import Identifiability, find_identifiable
from probcal.model.arm import Arm
from probcal.model.kinematics import frames as dh_frames, param_twists, point_velocity
from probcal.spatial import (make_transform, matrix_to_rpy, quat_to_matrix, rot_x, rot_y,
                             skew, so3_exp, so3_log, so3_right_jacobian,
                             so3_right_jacobian_inv)

TANGENT = ("wx", "wy", "wz", "vx", "vy", "vz")
POINT = ("x", "y", "z")
QUAT = ("qw", "qx", "qy", "qz")
DEFAULT_NAME = "poses"          # tracker / marker name when poses.csv has no such column
ROBUST_LOSSES = ("huber", "soft_l1", "cauchy", "arctan")


# --- data ------------------------------------------------------------------------------
@dataclass
class PoseData:
    """poses.csv as arrays (SI): rows are measurements, several markers of a pose are rows."""

    q: np.ndarray                 # (N, n)
    xyz: np.ndarray               # (N, 3) measured positions, tracker frame
    tracker: np.ndarray           # (N,) tracker index into ``trackers``
    marker: np.ndarray            # (N,) marker index into ``markers``
    trackers: list[str]
    markers: list[str]
    ori_rows: np.ndarray          # (No,) rows with an orientation measurement
    R_meas: np.ndarray            # (No, 3, 3)
    pose: np.ndarray              # (N,) the pose column (or row numbers)

    @property
    def marker_has_orientation(self) -> np.ndarray:
        out = np.zeros(len(self.markers), dtype=bool)
        out[np.unique(self.marker[self.ori_rows])] = True
        return out


def pose_data(arm: Arm, poses: pd.DataFrame, where: str = "poses") -> PoseData:
    """Arrays of a poses DataFrame (columns pose, joints, x, y, z, [qw..qz], tracker, marker)."""
    if poses is None or len(poses) == 0:
        raise CalibrationError(where, "no pose measurements")
    missing = [c for c in (*arm.joint_names, "x", "y", "z") if c not in poses.columns]
    if missing:
        raise CalibrationError(where, f"missing columns {', '.join(missing)}")
    q = poses[arm.joint_names].to_numpy(dtype=float)
    xyz = poses[["x", "y", "z"]].to_numpy(dtype=float)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(xyz))):
        raise CalibrationError(where, "joint readings and x, y, z must be finite numbers")
    tr = (poses["tracker"].astype(str).to_numpy() if "tracker" in poses.columns
          else np.full(len(poses), DEFAULT_NAME))
    mk = (poses["marker"].astype(str).to_numpy() if "marker" in poses.columns
          else np.full(len(poses), DEFAULT_NAME))
    trackers = list(pd.unique(tr))
    markers = list(pd.unique(mk))
    ti = pd.Index(trackers).get_indexer(tr)
    mi = pd.Index(markers).get_indexer(mk)
    have_q = [c for c in QUAT if c in poses.columns]
    if have_q and len(have_q) != 4:
        raise CalibrationError(where, "orientation needs all of qw, qx, qy, qz")
    if have_q:
        quat = poses[list(QUAT)].to_numpy(dtype=float)
        ok = np.all(np.isfinite(quat), axis=1)
        norms = np.linalg.norm(quat[ok], axis=1)
        if np.any(norms < 1e-6):
            raise CalibrationError(where, "a quaternion has (near) zero norm")
        ori_rows = np.flatnonzero(ok)
        R_meas = quat_to_matrix(quat[ok])
    else:
        ori_rows, R_meas = np.zeros(0, dtype=int), np.zeros((0, 3, 3))
    pose = poses["pose"].to_numpy() if "pose" in poses.columns else np.arange(len(poses))
    return PoseData(q, xyz, ti, mi, trackers, markers, ori_rows, R_meas, pose)


def predict_poses(arm: Arm, base2tracker: dict, marker2last: dict, poses: pd.DataFrame
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Predicted marker positions (N, 3) and rotations (N, 3, 3) in each row's tracker frame."""
    data = pose_data(arm, poses)
    for kind, names, given in (("tracker", data.trackers, base2tracker),
                               ("marker", data.markers, marker2last)):
        absent = [n for n in names if n not in given]
        if absent:
            raise CalibrationError(None, f"no {kind} frame for {', '.join(absent)}")
    Tt = np.array([base2tracker[n] for n in data.trackers], dtype=float)[data.tracker]
    Tm = np.array([marker2last[n] for n in data.markers], dtype=float)[data.marker]
    T = Tt @ dh_frames(arm, data.q)[:, -1] @ Tm
    return T[:, :3, 3].copy(), T[:, :3, :3].copy()


def _sigmas(sensors) -> tuple[float, float | None]:
    if sensors is None:
        from probcal.dataset import default_sensors   # documented defaults
        sensors = default_sensors()
    if isinstance(sensors, dict):
        cfg = sensors.get("poses", sensors)
    else:
        cfg = getattr(sensors, "poses", None)
    if not isinstance(cfg, dict) or "position_sigma" not in cfg:
        raise CalibrationError("sensors.yaml", "poses needs a position_sigma")
    sp = float(cfg["position_sigma"])
    so = cfg.get("orientation_sigma")
    so = None if so is None else float(so)
    if not sp > 0:
        raise CalibrationError("sensors.yaml", "poses position_sigma must be positive")
    return sp, so


def frame_dicts(frames) -> tuple[dict, dict]:
    """(trackers, markers) name -> 4x4 of a dataset.Frames, an OpenLoopResult, a mapping
    with ``trackers`` / ``markers``, or None (both empty)."""
    if frames is None:
        return {}, {}
    if isinstance(frames, dict):
        return dict(frames.get("trackers") or {}), dict(frames.get("markers") or {})
    return (dict(getattr(frames, "trackers", None) or {}),
            dict(getattr(frames, "markers", None) or {}))


# --- the problem ---------------------------------------------------------------------
class _Problem:
    """Residual and Jacobian over the full candidate vector z = [DH (4n), trackers, markers].

    z holds absolute DH values and chart coordinates of the frames (0 at T0).
    """

    def __init__(self, arm, data: PoseData, T0_tr, T0_mk, sigma_p, sigma_o):
        self.arm, self.d = arm, data
        self.T0_tr, self.T0_mk = np.asarray(T0_tr, float), np.asarray(T0_mk, float)
        self.sp, self.so = sigma_p, sigma_o
        self.K, self.L = len(data.trackers), len(data.markers)
        self.pose_mk = data.marker_has_orientation
        self.mk_dim = np.where(self.pose_mk, 6, 3)
        self.n_dh = arm.n_params
        self.tr_off = self.n_dh
        self.mk_off = self.n_dh + 6 * self.K + np.concatenate([[0], np.cumsum(self.mk_dim)[:-1]])
        self.P = self.n_dh + 6 * self.K + int(self.mk_dim.sum())
        self.names = list(arm.param_names)
        self.names += [f"tracker.{t}.{c}" for t in data.trackers for c in TANGENT]
        for m, pose in zip(data.markers, self.pose_mk):
            self.names += [f"marker.{m}.{c}" for c in (TANGENT if pose else POINT)]
        self.z0 = np.concatenate([arm.params, np.zeros(self.P - self.n_dh)])
        self.n_res = 3 * len(data.xyz) + 3 * len(data.ori_rows)

    # unpack the frames of z
    def unpack(self, z):
        arm = self.arm.with_params(z[:self.n_dh])
        zt = z[self.tr_off:self.tr_off + 6 * self.K].reshape(self.K, 6)
        R0, t0 = self.T0_tr[:, :3, :3], self.T0_tr[:, :3, 3]
        R_tr = R0 @ so3_exp(zt[:, :3])
        t_tr = t0 + np.einsum("kij,kj->ki", R0, zt[:, 3:])
        w_mk = np.zeros((self.L, 3))
        R_mk = self.T0_mk[:, :3, :3].copy()
        p_mk = self.T0_mk[:, :3, 3].copy()
        for l in range(self.L):
            zl = z[self.mk_off[l]:self.mk_off[l] + self.mk_dim[l]]
            if self.pose_mk[l]:
                w_mk[l] = zl[:3]
                R_mk[l] = self.T0_mk[l, :3, :3] @ so3_exp(zl[:3])
                p_mk[l] = p_mk[l] + self.T0_mk[l, :3, :3] @ zl[3:]
            else:
                p_mk[l] = p_mk[l] + zl
        return arm, zt[:, :3], R_tr, t_tr, w_mk, R_mk, p_mk

    def frames_at(self, z):
        arm, _, R_tr, t_tr, _, R_mk, p_mk = self.unpack(z)
        return arm, make_transform(R_tr, t_tr), make_transform(R_mk, p_mk)

    def evaluate(self, z, jac: bool):
        """Whitened residual (M,) and, if ``jac``, its Jacobian (M, P) over z."""
        d = self.d
        arm, w_tr, R_tr, t_tr, w_mk, R_mk, p_mk = self.unpack(z)
        F = dh_frames(arm, d.q)
        R0n, t0n = F[:, -1, :3, :3], F[:, -1, :3, 3]
        Rt = R_tr[d.tracker]
        x0 = np.einsum("nij,nj->ni", R0n, p_mk[d.marker]) + t0n          # frame 0
        pred = np.einsum("nij,nj->ni", Rt, x0) + t_tr[d.tracker]
        r_pos = (pred - d.xyz) / self.sp
        o = d.ori_rows
        if len(o):
            B = R0n[o] @ R_mk[d.marker[o]]                                 # R_0n R_mn
            R_pred = Rt[o] @ B
            e = so3_log(np.swapaxes(d.R_meas, 1, 2) @ R_pred)
            r = np.concatenate([r_pos.ravel(), (e / self.so).ravel()])
        else:
            r = r_pos.ravel()
        if not jac:
            return r, None
        N = len(d.xyz)
        om, v0 = param_twists(arm, d.q, F)                                  # (N, 4n, 3)
        Jp = np.empty((N, 3, self.P))
        Jp[:, :, :self.n_dh] = Rt @ point_velocity(om, v0, x0)
        # trackers: d/dw = -Rt [x0]x Jr(w), d/dv = R0
        blk = np.zeros((N, 3, self.K, 6))
        rows = np.arange(N)
        blk[rows, :, d.tracker, :3] = -Rt @ skew(x0) @ so3_right_jacobian(w_tr)[d.tracker]
        blk[rows, :, d.tracker, 3:] = self.T0_tr[d.tracker, :3, :3]
        Jp[:, :, self.tr_off:self.tr_off + 6 * self.K] = blk.reshape(N, 3, 6 * self.K)
        # markers: point d/dp = Rt R0n; pose d/dv = Rt R0n R0_mk, d/dw = 0
        Jp[:, :, self.n_dh + 6 * self.K:] = 0.0
        RtR = Rt @ R0n
        for l in range(self.L):
            sel = d.marker == l
            c = self.mk_off[l]
            if self.pose_mk[l]:
                Jp[sel, :, c + 3:c + 6] = RtR[sel] @ self.T0_mk[l, :3, :3]
            else:
                Jp[sel, :, c:c + 3] = RtR[sel]
        Jp /= self.sp
        if not len(o):
            return r, Jp.reshape(3 * N, self.P)
        No = len(o)
        Ji = so3_right_jacobian_inv(e)                                      # (No, 3, 3)
        JiBt = Ji @ np.swapaxes(B, 1, 2)
        Jo = np.zeros((No, 3, self.P))
        Jo[:, :, :self.n_dh] = JiBt @ np.swapaxes(om[o], 1, 2)
        blk = np.zeros((No, 3, self.K, 6))
        blk[np.arange(No), :, d.tracker[o], :3] = JiBt @ so3_right_jacobian(w_tr)[d.tracker[o]]
        Jo[:, :, self.tr_off:self.tr_off + 6 * self.K] = blk.reshape(No, 3, 6 * self.K)
        mo = d.marker[o]
        Jr_mk = so3_right_jacobian(w_mk)
        for l in np.flatnonzero(self.pose_mk):
            sel = mo == l
            c = self.mk_off[l]
            Jo[sel, :, c:c + 3] = Ji[sel] @ Jr_mk[l]
        Jo /= self.so
        return r, np.concatenate([Jp.reshape(3 * N, self.P), Jo.reshape(3 * No, self.P)])


# --- identifiability -------------------------------------------------------------------
def r_factor(J: np.ndarray) -> np.ndarray:
    """Upper-triangular R (P, P) of ``J = Q R`` for a tall J (M, P): same Gram matrix as J."""
    R = scipy.linalg.qr(np.array(J, dtype=float, order="F"), mode="r", overwrite_a=True,
                        check_finite=False)[0]
    return R[:J.shape[1]]


# --- result and estimator --------------------------------------------------------------
@dataclass
class OpenLoopResult:
    """Outcome of :class:`OpenLoopLSQ` (SI units, rad).

    ``covariance`` is the a-priori covariance of the estimated parameters,
    ``(J^T W J)^-1`` with W from the sensor sigmas, in :attr:`estimated` order (frames in
    the tangent coordinates of the module docstring). Multiply by
    ``residual_variance_factor`` (chi^2 / dof of the whitened residuals) for the
    a-posteriori version (:attr:`covariance_posterior`).
    """

    arm: Arm
    nominal_arm: Arm
    base2tracker: dict[str, np.ndarray]
    marker2last: dict[str, np.ndarray]
    marker_is_pose: dict[str, bool]     # True: orientation measured, marker rotation estimated
    initial_base2tracker: dict[str, np.ndarray]   # the starting frames (registration or given)
    initial_marker2last: dict[str, np.ndarray]
    estimated: list[str]
    held: list[str]
    covariance: np.ndarray
    residual_variance_factor: float
    rms_position: float                 # m, RMS of the 3-D position error
    rms_orientation: float | None       # rad, RMS of the rotation angle error
    cost: float                         # 0.5 * sum of (robust) squared whitened residuals
    iterations: int
    nfev: int
    status: int
    message: str
    n_residuals: int
    condition_number: float             # of the column-scaled Jacobian of the estimated set
    identifiability: Identifiability | None = None   # DH selection at the initial point

    @property
    def converged(self) -> bool:
        """scipy stopped on a tolerance (status > 0), not on ``max_iterations``."""
        return self.status > 0

    @property
    def covariance_posterior(self) -> np.ndarray:
        return self.covariance * self.residual_variance_factor

    @property
    def std(self) -> dict[str, float]:
        """A-priori standard deviation of each estimated parameter."""
        return dict(zip(self.estimated, np.sqrt(np.diag(self.covariance))))

    # duck-types as dataset.Frames
    @property
    def trackers(self) -> dict[str, np.ndarray]:
        return self.base2tracker

    @property
    def markers(self) -> dict[str, np.ndarray]:
        return self.marker2last

    ft_sensor = None

    def parameter_table(self, posterior: bool = False) -> tuple[pd.DataFrame, pd.DataFrame]:
        """docs/format.md ``parameters`` and ``covariance`` tables (SI, rad), frames as xyz + rpy.

        Rows: every DH parameter, then ``tracker.<t>.x|y|z|roll|pitch|yaw`` and
        ``marker.<m>.x|y|z`` (plus roll|pitch|yaw for a pose marker). The frames'
        covariance is propagated linearly from the tangent coordinates; held
        parameters get ``std`` NaN and ``identifiable`` False. ``nominal`` of a frame is
        its starting value (registration or given).
        """
        cov = self.covariance_posterior if posterior else self.covariance
        names, nominal, estimate, G_rows = [], [], [], []
        est_index = {n: i for i, n in enumerate(self.estimated)}
        p = len(self.estimated)
        ident = []

        def unit_row(name):
            g = np.zeros(p)
            if name in est_index:
                g[est_index[name]] = 1.0
            return g

        for name, v0, v in zip(self.nominal_arm.param_names, self.nominal_arm.params,
                               self.arm.params):
            names.append(name), nominal.append(v0), estimate.append(v)
            G_rows.append(unit_row(name)), ident.append(name in est_index)
        for kind, est, ini in (("tracker", self.base2tracker, self.initial_base2tracker),
                               ("marker", self.marker2last, self.initial_marker2last)):
            for fname, T in est.items():
                T0 = ini[fname]
                tangent = [f"{kind}.{fname}.{c}" for c in TANGENT]
                is_pose = kind == "tracker" or self.marker_is_pose[fname]
                xyz, rpy = T[:3, 3], matrix_to_rpy(T[:3, :3])
                xyz0, rpy0 = T0[:3, 3], matrix_to_rpy(T0[:3, :3])
                if is_pose:
                    gv = np.array([unit_row(t) for t in tangent[3:]])     # (3, p)
                    gw = np.array([unit_row(t) for t in tangent[:3]])
                    Gx = T[:3, :3] @ gv                                    # dt = R v
                    Gr = _rpy_rate_from_body(rpy) @ gw                     # drpy = E^-1 w
                    rows = list(Gx) + list(Gr)
                    labels = [*POINT, "roll", "pitch", "yaw"]
                    vals0, vals = [*xyz0, *rpy0], [*xyz, *rpy]
                    idf = [all(t in est_index for t in tangent[3:])] * 3 + \
                          [all(t in est_index for t in tangent[:3])] * 3
                else:
                    pts = [f"{kind}.{fname}.{c}" for c in POINT]
                    rows = [unit_row(t) for t in pts]
                    labels, vals0, vals = list(POINT), list(xyz0), list(xyz)
                    idf = [t in est_index for t in pts]
                for lab, a0, a, g, ok in zip(labels, vals0, vals, rows, idf):
                    names.append(f"{kind}.{fname}.{lab}"), nominal.append(a0)
                    estimate.append(a), G_rows.append(g), ident.append(ok)
        G = np.array(G_rows)
        C = G @ cov @ G.T
        ident = np.array(ident)
        std = np.where(ident, np.sqrt(np.clip(np.diag(C), 0, None)), np.nan)
        params = pd.DataFrame({"name": names, "nominal": nominal, "estimate": estimate,
                               "std": std, "identifiable": ident})
        keep = np.flatnonzero(ident)
        covdf = pd.DataFrame(C[np.ix_(keep, keep)], index=[names[i] for i in keep],
                             columns=[names[i] for i in keep])
        return params, covdf


def _rpy_rate_from_body(rpy) -> np.ndarray:
    """Matrix mapping a body angular velocity to URDF rpy rates (singular at pitch +-90 deg)."""
    r, p, _ = rpy
    # body omega = Rx(r)^T Ry(p)^T e_z yaw' + Rx(r)^T e_y pitch' + e_x roll'
    ex, ey, ez = np.eye(3)
    E = np.column_stack([ex, rot_x(r).T @ ey, rot_x(r).T @ rot_y(p).T @ ez])
    return np.linalg.inv(E)


class OpenLoopLSQ:
    """Plain least-squares open-loop calibration (scipy ``least_squares``).

    Parameters
    ----------
    robust : None or one of 'huber', 'soft_l1', 'cauchy', 'arctan' (scipy losses, applied
        per residual component; forces method 'trf').
    robust_scale : the loss's soft threshold in sigmas of the whitened residuals.
    max_iterations : cap on residual evaluations (scipy ``max_nfev``).
    method : 'lm' (MINPACK Levenberg-Marquardt), 'trf', or 'auto' (lm unless robust).
    init : how the frames start. 'auto': from ``frames`` where given and not the
        identity, else by registration (:func:`initial_open_loop_frames`) against the
        nominal arm; 'registration': always from the data (given markers only seed it);
        'frames': exactly as given (identity for missing ones).
    rank_tol : tolerance of :func:`probcal.identifiability.find_identifiable` (on the
        unit-normalized columns; the factor graph's default).
    tol : ftol = xtol = gtol of scipy.
    estimate_dh : False: hold every DH parameter at the given arm's value and fit the
        tracker and marker frames only (registration of a model calibrated elsewhere).
    """

    def __init__(self, robust: str | None = None, robust_scale: float = 3.0,
                 max_iterations: int = 200, method: str = "auto", init: str = "auto",
                 rank_tol: float = 1e-7, tol: float = 1e-12, estimate_dh: bool = True):
        self.robust = robust
        self.robust_scale = robust_scale
        self.max_iterations = max_iterations
        self.method = method
        self.init = init
        self.rank_tol = rank_tol
        self.tol = tol
        self.estimate_dh = estimate_dh

    # -- initial frames ----------------------------------------------------------------
    def _initial_frames(self, arm, data: PoseData, frames):
        given_tr, given_mk = frame_dicts(frames)
        if self.init not in ("auto", "registration", "frames"):
            raise ValueError(f"init must be 'auto', 'registration' or 'frames', got {self.init!r}")

        def usable(T):
            return T is not None and (self.init == "frames" or
                                      (self.init == "auto" and not np.allclose(T, np.eye(4))))
        T_tr = [np.asarray(given_tr[t], float) if usable(given_tr.get(t)) else None
                for t in data.trackers]
        T_mk = [np.asarray(given_mk[m], float) if usable(given_mk.get(m)) else None
                for m in data.markers]
        if self.init == "frames":
            T_tr = [np.eye(4) if T is None else T for T in T_tr]
            T_mk = [np.eye(4) if T is None else T for T in T_mk]
        T0n = dh_frames(arm, data.q)[:, -1]
        for k, T in enumerate(T_tr):
            if T is not None:
                continue
            rows_k = data.tracker == k
            counts = np.bincount(data.marker[rows_k], minlength=len(data.markers))
            l = int(np.argmax(counts))
            sel = rows_k & (data.marker == l)
            guess = None
            if T_mk[l] is not None:
                guess = T_mk[l][:3, 3]
            elif given_mk.get(data.markers[l]) is not None:
                guess = np.asarray(given_mk[data.markers[l]], float)[:3, 3]
            T_tr[k], _ = initial_open_loop_frames(arm, data.q[sel], data.xyz[sel], guess)
        for l, T in enumerate(T_mk):
            if T is not None:
                continue
            sel = data.marker == l
            Tt = np.array(T_tr)[data.tracker[sel]]
            p = marker_offset_given_tracker(T0n[sel], Tt, data.xyz[sel])
            R = np.eye(3)
            o_sel = sel[data.ori_rows]
            if np.any(o_sel):
                rows = data.ori_rows[o_sel]
                R = marker_rotation_given_tracker(T0n[rows, :3, :3],
                                                  np.array(T_tr)[data.tracker[rows]],
                                                  data.R_meas[o_sel])
            T_mk[l] = make_transform(R, p)
        return np.array(T_tr), np.array(T_mk)

    # -- fit ----------------------------------------------------------------------------
    def fit(self, arm: Arm, poses: pd.DataFrame, sensors=None, frames=None) -> "OpenLoopLSQ":
        """Calibrate ``arm`` (nominal, SI) from a poses DataFrame; returns self.

        ``sensors``: a dataset.Sensors (or a mapping with ``poses``) giving
        position_sigma (m) and orientation_sigma (rad); ``frames``: a dataset.Frames (or
        mapping with ``trackers`` / ``markers``) of initial guesses, or None.
        """
        sp, so = _sigmas(sensors)
        data = pose_data(arm, poses)
        if len(data.ori_rows) and not (so is not None and so > 0):
            raise CalibrationError("sensors.yaml", "poses has orientations but no positive "
                                                   "orientation_sigma")
        T0_tr, T0_mk = self._initial_frames(arm, data, frames)
        prob = _Problem(arm, data, T0_tr, T0_mk, sp, so)
        z0 = prob.z0
        _, J0 = prob.evaluate(z0, jac=True)
        ident = find_identifiable(J0[:, prob.n_dh:], J0[:, :prob.n_dh], tol=self.rank_tol)
        if ident.nuisance_rank < ident.nuisance_dim:
            raise CalibrationError(None, f"open loop: the data do not determine the tracker "
                                         f"and marker frames (rank {ident.nuisance_rank} of "
                                         f"{ident.nuisance_dim}); use more, and more varied, "
                                         f"poses")
        free_dh = ident.free if self.estimate_dh else np.zeros(prob.n_dh, dtype=bool)
        keep = np.concatenate([free_dh, np.ones(prob.P - prob.n_dh, dtype=bool)])
        idx = np.flatnonzero(keep)
        if prob.n_res < len(idx):
            raise CalibrationError(None, f"open loop: {prob.n_res} residuals for {len(idx)} "
                                         f"parameters")

        def full(x):
            z = z0.copy()
            z[idx] = x
            return z

        method = self.method
        if method == "auto":
            method = "lm" if self.robust is None else "trf"
        if self.robust is not None and self.robust not in ROBUST_LOSSES:
            raise ValueError(f"robust must be None or one of {ROBUST_LOSSES}, got {self.robust!r}")
        if self.robust is not None and method == "lm":
            raise ValueError("method 'lm' does not support a robust loss; use 'trf'")
        from scipy.optimize import least_squares
        sol = least_squares(
            lambda x: prob.evaluate(full(x), False)[0],
            z0[idx], jac=lambda x: prob.evaluate(full(x), True)[1][:, idx],
            method=method, loss=self.robust or "linear", f_scale=self.robust_scale,
            x_scale="jac", ftol=self.tol, xtol=self.tol, gtol=self.tol,
            max_nfev=self.max_iterations)
        z = full(sol.x)
        arm_hat, T_tr, T_mk = prob.frames_at(z)
        # re-centre the frame charts at the solution: the covariance is that of xi at 0
        post = _Problem(arm_hat, data, T_tr, T_mk, sp, so)
        r, J = post.evaluate(post.z0, jac=True)
        J = J[:, idx]
        if self.robust is not None:
            zsq = (r / self.robust_scale) ** 2
            wts = {"huber": np.where(zsq <= 1, 1.0, 1.0 / np.sqrt(np.maximum(zsq, 1.0))),
                   "soft_l1": 1.0 / np.sqrt(1.0 + zsq), "cauchy": 1.0 / (1.0 + zsq),
                   "arctan": 1.0 / (1.0 + zsq ** 2)}[self.robust]
            J = J * np.sqrt(wts)[:, None]
            chi2 = float(np.sum(wts * r ** 2))
        else:
            chi2 = float(r @ r)
        Rq = r_factor(J)
        Rinv = scipy.linalg.solve_triangular(Rq, np.eye(len(idx)))
        cov = Rinv @ Rinv.T
        dof = max(prob.n_res - len(idx), 1)
        norms = np.linalg.norm(J, axis=0)
        s = np.linalg.svd(Rq / np.where(norms > 0, norms, 1.0), compute_uv=False)
        npos = len(data.xyz)
        e_pos = r[:3 * npos].reshape(npos, 3) * sp
        rms_o = None
        if len(data.ori_rows):
            e_o = r[3 * npos:].reshape(-1, 3) * so
            rms_o = float(np.sqrt(np.mean(np.sum(e_o ** 2, axis=1))))
        names = prob.names
        res = OpenLoopResult(
            arm=arm_hat, nominal_arm=arm,
            base2tracker=dict(zip(data.trackers, T_tr)), marker2last=dict(zip(data.markers, T_mk)),
            marker_is_pose=dict(zip(data.markers, map(bool, prob.pose_mk))),
            initial_base2tracker=dict(zip(data.trackers, T0_tr)),
            initial_marker2last=dict(zip(data.markers, T0_mk)),
            estimated=[names[i] for i in idx], held=[names[i] for i in np.flatnonzero(~keep)],
            covariance=cov, residual_variance_factor=chi2 / dof,
            rms_position=float(np.sqrt(np.mean(np.sum(e_pos ** 2, axis=1)))),
            rms_orientation=rms_o, cost=float(sol.cost),
            iterations=int(sol.njev if sol.njev is not None else sol.nfev), nfev=int(sol.nfev),
            status=int(sol.status), message=str(sol.message), n_residuals=prob.n_res,
            condition_number=float(s[0] / s[-1]),
            identifiability=ident)
        self.result_ = res
        self.arm_ = res.arm
        self.base2tracker_ = res.base2tracker
        self.marker2last_ = res.marker2last
        self.estimated_ = res.estimated
        self.held_ = res.held
        self.covariance_ = res.covariance
        self.residual_variance_factor_ = res.residual_variance_factor
        self.rms_position_ = res.rms_position
        self.rms_orientation_ = res.rms_orientation
        self.cost_ = res.cost
        self.n_iter_ = res.iterations
        return self

    def predict(self, poses: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        """Predicted marker positions (N, 3) and rotations (N, 3, 3) with the fitted model."""
        return predict_poses(self.arm_, self.base2tracker_, self.marker2last_, poses)


def fit_open_loop(arm: Arm, poses: pd.DataFrame, sensors=None, frames=None,
                  **options) -> OpenLoopResult:
    """Functional form: ``OpenLoopLSQ(**options).fit(...).result_``."""
    return OpenLoopLSQ(**options).fit(arm, poses, sensors, frames).result_
