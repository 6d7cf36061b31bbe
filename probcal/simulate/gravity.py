"""A point-mass gravity model: the joint torques that hold the arm still.

Each link k (k = 1..n) is a point mass ``m_k`` at the origin of its DH frame k; gravity
acts along -z of frame 0 with ``G = 9.81 m/s^2``. The holding torque of joint j is the
projection of the weights beyond it: ``tau_j = sum_{k >= j} (z_{j-1} x (o_k - o_{j-1})) .
(m_k G e_z)`` for a revolute joint and ``z_{j-1} . (sum_{k >= j} m_k G e_z)`` for a
prismatic one (N m, N). This is docs/format.md's ``c`` (before sensor offsets) in
``tau = J_F^T w + c``.
"""
from __future__ import annotations

import numpy as np

from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.spatial import cross

G = 9.81


def gravity_torques(arm: Arm, q, masses) -> np.ndarray:
    """Holding torques (N, n) at configurations ``q`` (N, n) for link ``masses`` (n,) in kg."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    m = np.broadcast_to(np.asarray(masses, dtype=float), (arm.n,))
    F = kin.frames(arm, q)
    o = F[:, 1:, :3, 3]                                   # (N, n, 3) mass positions
    # masses and first moments beyond joint j (links j..n), by reverse cumulative sums
    M = np.cumsum(m[::-1])[::-1]                          # (n,)
    S = np.cumsum((m[:, None] * o)[:, ::-1], axis=1)[:, ::-1]   # (N, n, 3)
    o_prev = F[:, :-1, :3, 3]
    z_prev = F[:, :-1, :3, 2]
    up = np.array([0.0, 0.0, G])
    moment = cross(S - M[:, None] * o_prev, np.broadcast_to(up, S.shape))   # about o_{j-1}
    rev = np.sum(z_prev * moment, axis=-1)
    pri = z_prev[..., 2] * G * M
    return np.where(arm.revolute_mask, rev, pri)
