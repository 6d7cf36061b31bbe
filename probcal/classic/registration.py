"""Closed-form rigid registration and the open-loop initial frames.

Conventions: ``A2B`` is the 4x4 pose of frame A in frame B (maps A coordinates to B
coordinates); SI units. ``base2tracker`` is the arm's frame 0 in a tracker's frame,
the marker offset is the marker's position in the last link frame n, so a measured
marker position is ``m = base2tracker @ T_0n(q) @ [p_n; 1]``.
"""
from __future__ import annotations

import numpy as np

from probcal.errors import CalibrationError
from probcal.model.arm import Arm
from probcal.model.kinematics import forward
from probcal.spatial import make_transform

#: relative singular-value tolerance below which a point set counts as collinear
COLLINEAR_TOL = 1e-9


def _check_points(name: str, P) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise CalibrationError(None, f"registration: {name} has non-finite coordinates")
    return P


def kabsch(A_points, B_points, weights=None) -> np.ndarray:
    """Least-squares rigid transform ``A2B`` with ``B_i ~ R A_i + t`` (no scale).

    Minimizes ``sum_i w_i |R A_i + t - B_i|^2`` over proper rotations (det R = +1)
    and translations (Kabsch / Umeyama without scale). ``A_points``, ``B_points``
    are (N, 3); ``weights`` (N,) non-negative (default all 1). Returns a 4x4.
    Raises CalibrationError when fewer than 3 weighted points are given or either
    point set is collinear (the rotation about the line is then undetermined).
    """
    A = _check_points("A_points", A_points)
    B = _check_points("B_points", B_points)
    if A.shape != B.shape:
        raise ValueError(f"A_points {A.shape} and B_points {B.shape} differ in shape")
    w = np.ones(len(A)) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (len(A),) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be (N,) finite and non-negative")
    if np.count_nonzero(w) < 3:
        raise CalibrationError(None, f"registration needs at least 3 points (poses) with "
                               f"positive weight, got {np.count_nonzero(w)}")
    w = w / w.sum()
    ca, cb = w @ A, w @ B
    Ac, Bc = A - ca, B - cb
    sw = np.sqrt(w)[:, None]
    for name, X in (("the model's points", Ac), ("the measured points", Bc)):
        s = np.linalg.svd(sw * X, compute_uv=False)
        if s[0] == 0.0 or s[1] <= COLLINEAR_TOL * s[0]:
            raise CalibrationError(None, f"registration: {name} are collinear (or coincident); "
                                         f"need at least 3 non-collinear points (poses that "
                                         f"move the marker in more than one direction)")
    H = (w[:, None] * Ac).T @ Bc                  # sum w a b^T
    U, S, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return make_transform(R, cb - R @ ca)


def marker_offset_given_tracker(T_0n: np.ndarray, base2tracker: np.ndarray,
                                measured_xyz_tracker: np.ndarray) -> np.ndarray:
    """Linear least-squares marker offset p_n (3,) given the tracker frame(s).

    ``T_0n`` (N, 4, 4); ``base2tracker`` (4, 4), or (N, 4, 4) for each row's tracker.
    ``m_i = R_bt R_i p + R_bt t_i + t_bt`` is linear in ``p`` with orthogonal
    coefficient matrices, so the solution is the mean of ``T_0n_i^-1 base2tracker^-1 m_i``.
    """
    Tb = np.broadcast_to(base2tracker, T_0n.shape)
    m0 = np.einsum("nji,nj->ni", Tb[:, :3, :3], measured_xyz_tracker - Tb[:, :3, 3])  # frame 0
    local = np.einsum("nji,nj->ni", T_0n[:, :3, :3], m0 - T_0n[:, :3, 3])             # frame n
    return local.mean(axis=0)


def initial_open_loop_frames(arm: Arm, q, measured_xyz_tracker, marker_guess=None,
                             max_iterations: int = 200, tol: float = 1e-12
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Initial ``base2tracker`` (4x4) and marker offset ``p_n`` (3,) from one marker's data.

    ``q`` (N, n) joint readings, ``measured_xyz_tracker`` (N, 3) that marker's measured
    positions in one tracker frame, ``marker_guess`` (3,) a starting offset in frame n
    (default zero: no user guess needed). The arm model is taken as given (nominal).
    Alternates (a) Kabsch of the predicted positions ``T_0n(q_i) p_n`` (frame 0) onto
    the measurements -> ``base2tracker`` and (b) the linear least-squares offset given
    ``base2tracker``. Each step cannot increase the squared error, so the error decreases
    monotonically; on noise-free data of the model it converges to the exact frames from
    a zero guess (tested). Stops when the RMS error changes by less than ``tol`` (m) or
    after ``max_iterations`` alternations.
    """
    T = forward(arm, q)
    m = _check_points("measured_xyz_tracker", measured_xyz_tracker)
    if len(m) != len(T):
        raise ValueError(f"q has {len(T)} rows but measured_xyz_tracker has {len(m)}")
    p = np.zeros(3) if marker_guess is None else np.asarray(marker_guess, dtype=float)
    if p.shape != (3,):
        raise ValueError(f"marker_guess must be a 3-vector, got {p.shape}")
    prev = np.inf
    base2tracker = np.eye(4)
    for _ in range(max_iterations):
        pred0 = T[:, :3, :3] @ p + T[:, :3, 3]
        base2tracker = kabsch(pred0, m)
        p = marker_offset_given_tracker(T, base2tracker, m)
        pred = (T[:, :3, :3] @ p + T[:, :3, 3]) @ base2tracker[:3, :3].T + base2tracker[:3, 3]
        rms = float(np.sqrt(np.mean(np.sum((pred - m) ** 2, axis=1))))
        if abs(prev - rms) < tol:
            break
        prev = rms
    return base2tracker, p


def marker_rotation_given_tracker(R_0n: np.ndarray, base2tracker: np.ndarray,
                                  R_measured: np.ndarray) -> np.ndarray:
    """Chordal least-squares marker rotation ``R_mn`` (3, 3) with ``R_meas ~ R_bt R_0n R_mn``.

    ``R_0n``, ``R_measured`` (N, 3, 3); ``base2tracker`` (4, 4) or (N, 4, 4).
    """
    Rb = np.broadcast_to(np.asarray(base2tracker, float)[..., :3, :3], R_0n.shape)
    M = np.einsum("nji,nkj,nkl->il", R_0n, Rb, R_measured)   # sum R_0n^T R_bt^T R_meas
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt

