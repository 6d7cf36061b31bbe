"""What every batched factor shares: the DH-parameter layout, Jacobian shape checks,
per-measurement whitening and robust weights.

Conventions:
- A Pose3 variable is perturbed on the right, ``T * Exp(xi)`` with ``xi = [omega, v]``
  (rotation first, GTSAM's Pose3 tangent order).
- DH variables: one vector key per joint holding only that joint's *free* parameters
  (those not held by the identifiability analysis), in the joint's parameter order.
- Factors hand GTSAM residuals that are already whitened (their noise model is Unit), so
  one factor can hold a batch of measurements with a different covariance each.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from probcal.model.arm import Arm


class JacobianShapeError(ValueError):
    """A Jacobian block whose shape GTSAM would not check (it would crash instead)."""


def set_jacobians(H, blocks, m: int, dims) -> None:
    """Check each block's shape (m, dim_i) and hand it to GTSAM in key order.

    GTSAM's CustomFactor segfaults on a wrong shape and silently accepts too many columns,
    so every factor goes through here.
    """
    if len(blocks) != len(dims):
        raise JacobianShapeError(f"{len(blocks)} Jacobian blocks for {len(dims)} keys")
    for i, (block, dim) in enumerate(zip(blocks, dims)):
        block = np.asarray(block, dtype=float)
        if block.shape != (m, dim):
            raise JacobianShapeError(f"Jacobian block {i} has shape {block.shape}, "
                                     f"expected {(m, dim)}")
        H[i] = np.ascontiguousarray(block)


@dataclass(frozen=True)
class ParamLayout:
    """Which DH parameters are free, and how free vectors map to the full vector.

    ``free`` is a boolean mask over ``arm.params`` (length 4n). Joint ``j``'s key holds
    ``arm.params[4j:4j+4][free[4j:4j+4]]``.
    """

    arm: Arm
    free: np.ndarray

    @property
    def joint_dims(self) -> list[int]:
        return [int(self.free[4 * j:4 * j + 4].sum()) for j in range(self.arm.n)]

    def full_params(self, free_values: list[np.ndarray], upto: int | None = None) -> np.ndarray:
        """Full parameter vector from the free values of joints 0..upto-1 (others nominal)."""
        p = self.arm.params.copy()
        upto = self.arm.n if upto is None else upto
        for j in range(upto):
            m = self.free[4 * j:4 * j + 4]
            if m.any():
                p[4 * j:4 * j + 4][m] = free_values[j]
        return p

    def arm_at(self, values, dh_keys, joints) -> Arm:
        """The arm with joints ``joints``' free parameters read from GTSAM ``values``."""
        free = [None] * self.arm.n
        for j in joints:
            free[j] = values.atVector(dh_keys[j])
        return self.arm.with_params(self.full_params(free))

    def free_columns(self, j: int) -> np.ndarray:
        """Indices into the full parameter vector of joint j's free parameters."""
        idx = np.arange(4 * j, 4 * j + 4)
        return idx[self.free[4 * j:4 * j + 4]]


def pose3_matrix(values: gtsam.Values, key: int) -> np.ndarray:
    return values.atPose3(key).matrix()


# --- robust kernels, per measurement ---------------------------------------------------
def kernel_slopes(kind: str, e: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """``psi(e) = rho'(e)`` and ``psi'(e) = rho''(e)`` of the kernel (e > 0)."""
    if kind == "huber":
        return np.minimum(e, k), (e <= k).astype(float)
    if kind == "cauchy":
        u = (e / k) ** 2
        return e / (1.0 + u), (1.0 - u) / (1.0 + u) ** 2
    raise ValueError(f"unknown robust kernel {kind!r} (use huber or cauchy)")


def _rho2_psi(kind: str, e: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """``2 rho(e)`` and ``psi(e) = rho'(e)`` of the kernel (e > 0)."""
    psi = kernel_slopes(kind, e, k)[0]
    if kind == "huber":
        return np.where(e <= k, e * e, 2.0 * k * e - k * k), psi
    return k * k * np.log1p((e / k) ** 2), psi


def robust_scale(kind: str | None, e: np.ndarray, k: float) -> np.ndarray:
    """Scale s(e) for whitened measurement norms ``e`` so that ``(s e)^2 = 2 rho(e)``
    (:class:`RobustRows` on one-component rows)."""
    return RobustRows(kind, np.asarray(e, dtype=float)[:, None], k).s


class RobustRows:
    """A robust kernel on N measurements' whitened residual rows ``rw`` (N, m).

    ``residual``: ``s(e) rw`` with ``e = |rw|`` and ``(s e)^2 = 2 rho(e)``; ``apply(J)``:
    its exact Jacobian ``(s I + (s'(e) / e) rw rw^T) J`` from the whitened Jacobian rows
    ``J`` (N, m, p). With the derivative of ``s`` kept, Levenberg-Marquardt stops where
    the robust cost is stationary, ``sum_i psi(e_i) / e_i J_i^T rw_i = 0``; scaling ``J`` by
    ``s`` alone stops where ``sum s_i^2 J_i^T rw_i = 0``, which weights outliers up to
    twice (Huber) or many times (Cauchy) what the cost does.
    """

    def __init__(self, kind: str | None, rw: np.ndarray, k: float):
        self.rw = rw
        self.s = np.ones(len(rw))
        self.c = None
        if kind is not None:
            e = np.maximum(np.linalg.norm(rw, axis=1), 1e-12)
            rho2, psi = _rho2_psi(kind, e, k)
            g = np.sqrt(rho2)
            self.s = g / e
            self.c = (psi / g - self.s) / (e * e)       # s'(e) / e; 0 where rho is quadratic

    @property
    def residual(self) -> np.ndarray:
        return self.rw * self.s[:, None]

    def apply(self, J: np.ndarray) -> np.ndarray:
        """Whitened Jacobian rows (N, m, p) -> the robust residual's (N, m, p)."""
        if self.c is None:
            return J
        rJ = np.einsum("nm,nmp->np", self.rw, J)                  # rw^T J per measurement
        correction = (self.c[:, None] * self.rw)[:, :, None] * rJ[:, None, :]
        return self.s[:, None, None] * J + correction


class LastEvaluation:
    """GTSAM asks a factor for the same values more than once (LM: the error of a new
    estimate, then its linearization there; solve: the residual table, the error,
    Marginals). Keeps the last values' residual and Jacobian blocks, keyed by a stamp of
    those values (bytes of everything the factor reads)."""

    def __init__(self):
        self.stamp = None
        self.r = None
        self.blocks = None

    def answer(self, stamp, H, residual, linearized, m: int, dims) -> np.ndarray:
        """The residual at ``stamp``, with the Jacobians into ``H`` when GTSAM asks:
        ``residual()`` gives the residual alone, ``linearized()`` (residual, blocks)."""
        if stamp != self.stamp:
            self.stamp, self.r, self.blocks = stamp, None, None
        if H is None:
            if self.r is None:
                self.r = residual()
            return self.r
        if self.blocks is None:
            self.r, self.blocks = linearized()
        set_jacobians(H, self.blocks, m, dims)
        return self.r


def batch_whitener(cov: np.ndarray) -> np.ndarray:
    """Whitening matrices W_i with W_i cov_i W_i^T = I, for (N, m, m) covariances."""
    L = np.linalg.cholesky(cov)
    return np.linalg.inv(L)
