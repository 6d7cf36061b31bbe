"""Jacobian measurement: the endpoint clamped to a wrist F/T sensor, +/- joint torques.

One clamped configuration ``q0``, the best-conditioned of random candidates (the seed's
search by simulation) by the length-scaled Jacobian at the clamp. Frame F (the sensor)
sits at ``sensor2base = T_0n(q0) @ ft2last``. Trial k applies ``+T_j`` or ``-T_j`` on one
driven joint j (the others add nothing) on top of the gravity torques ``c`` (see
:mod:`probcal.simulate.gravity`), and every row satisfies docs/format.md's
``tau = J_F(q0)^T w + c``:
- n <= 6: all joints are driven; ``w = pinv(J_F^T) (tau - c)`` (J_F^T has full row rank, so
  any tau is reachable) plus, for n < 6, an optional constant fixture preload in
  ``null(J_F^T)`` (it loads the sensor without any joint torque);
- n > 6: joints 1-6 are driven, ``w`` solves the 6x6 system of their rows, and the
  remaining joints (servoed still) hold whatever ``J_F^T w + c`` asks; their torque is read.
The joint readings are one draw for the clamped configuration, repeated on every row.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from probcal.errors import CalibrationError
from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.simulate.configurations import length_scale, well_conditioned
from probcal.simulate.gravity import gravity_torques

WRENCH_COLUMNS = ("fx", "fy", "fz", "mx", "my", "mz")


def trial_torques(magnitudes, driven: int, repeats: int = 1) -> np.ndarray:
    """Torque increments (2 * driven * repeats, n): per repeat, +T_j then -T_j per joint."""
    T = np.asarray(magnitudes, dtype=float)
    one = np.zeros((2 * driven, len(T)))
    j = np.repeat(np.arange(driven), 2)
    one[np.arange(2 * driven), j] = np.tile([1.0, -1.0], driven) * T[j]
    return np.tile(one, (repeats, 1))


def preload_wrench(J: np.ndarray, magnitude: float, rng: np.random.Generator,
                   length: float) -> np.ndarray:
    """A random wrench in ``null(J^T)`` (J is 6 x n, n < 6) with ``|[f; m / length]| =
    magnitude`` (N); zeros when n >= 6 or magnitude is 0."""
    n = J.shape[1]
    if n >= 6 or magnitude == 0.0:
        return np.zeros(6)
    U = np.linalg.svd(J)[0]
    w = U[:, n:] @ rng.normal(size=6 - n)
    scaled = np.concatenate([w[:3], w[3:] / length])
    return w * (magnitude / np.linalg.norm(scaled))


def simulate_jmm(arm: Arm, nominal: Arm, ft2last, torques, ft, joints,
                 rng: np.random.Generator, magnitudes, masses, repeats: int = 1,
                 preload: float = 0.0, candidates: int = 2000):
    """The ``wrenches.csv`` table (SI) and the true ``sensor2base`` (4x4).

    ``arm`` is the true arm, ``nominal`` the model used to choose ``q0`` (as the
    experimenter would); ``ft2last`` the clamp (pose of F in frame n); ``magnitudes`` (n,)
    the trial torques (N m, N for prismatic joints); ``masses`` (n,) the gravity model.
    """
    n = arm.n
    driven = min(n, 6)
    q0, cond = well_conditioned(nominal, ft2last[:3, 3], rng, candidates,
                                columns=driven if n > 6 else None)
    if not np.isfinite(cond):
        raise CalibrationError(None, f"jmm: no non-singular clamped configuration found "
                                     f"for arm {arm.name!r} in {candidates} candidates")
    sensor2base = kin.forward(arm, q0)[0] @ ft2last
    J = kin.geometric_jacobian(arm, q0, sensor2base)[0]                  # (6, n)
    c = gravity_torques(arm, q0, masses)[0]
    dtau = trial_torques(magnitudes, driven, repeats)                     # (M, n)
    if n <= 6:
        w = dtau @ np.linalg.pinv(J.T).T
        w = w + preload_wrench(J, preload, rng, length_scale(arm))
    else:
        w = np.linalg.solve(J[:, :6].T, dtau[:, :6].T).T
    tau = w @ J + c                                                       # J^T w + c per row
    tau_read = torques.measure(tau, rng)
    w_read = ft.measure(w, rng)
    reading = joints.measure(q0[None], rng)[0]
    M = len(tau)
    cols = {"trial": np.arange(M)}
    for j, name in enumerate(arm.joint_names):
        cols[name] = np.full(M, reading[j])
    for j, name in enumerate(arm.joint_names):
        cols[f"tau_{name}"] = tau_read[:, j]
    for k, name in enumerate(WRENCH_COLUMNS):
        cols[name] = w_read[:, k]
    return pd.DataFrame(cols), sensor2base
