"""Observability indices of an open-loop pose set (how well a set of poses determines the
identifiable parameters).

The identification Jacobian of a pose set stacks, pose by pose, the whitened Jacobian of
the pose-tracker residual (:func:`probcal.factors.pose_tracker.pose_residuals`: marker
position, plus orientation when measured, whitened by the position noise and the joint
noise propagated through the arm) with respect to the identifiable DH parameters, the
tracker frame (6, Pose3 tangent ``[omega, v]``) and the marker (3, a point; 6 with
orientation). Its columns are then *scaled*: each divided by a fixed scale, by default its
RMS norm per pose over a reference set (the candidate configurations), so a parameter is
measured in units of its own typical effect and lengths and angles compare. The scale must
be the same for every pose set being compared, or the indices compare nothing.

With ``s_1 >= ... >= s_L`` the singular values of the scaled Jacobian of ``m`` poses:

- O1, Borm and Menq (1991), "Determination of optimal measurement configurations for robot
  calibration based on observability measure", IJRR 10(1):51-63:
  ``(s_1 s_2 ... s_L)^(1/L) / sqrt(m)`` (the volume of the parameter confidence ellipsoid:
  D-optimality);
- O2, Driels and Pathre (1990), "Significance of observation strategy on the design of
  robot calibration experiments", J. Robotic Systems 7(2):197-223: ``s_L / s_1``, the
  inverse condition number;
- O3, Nahvi, Hollerbach and Hayward (1994), "Calibration of a parallel robot using multiple
  kinematic closed loops", ICRA: ``s_L``, the minimum singular value (E-optimality);
- O4, Nahvi and Hollerbach (1996), "The noise amplification index for optimal pose
  selection in robot calibration", ICRA: ``s_L^2 / s_1``;
- O5, Sun and Hollerbach (2008), "Observability index selection for robot calibration",
  ICRA: the A-optimality index ``1 / (1/s_1^2 + ... + 1/s_L^2) = 1 / trace((J^T J)^-1)``,
  the inverse of the summed parameter variances (in scaled units, unit noise). Some later
  papers write the sum over ``1/s_i`` instead; we keep the A-optimal form the index is
  motivated by.

Larger is better for every index. A rank-deficient set has O2..O5 = 0 and O1 = 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from probcal.dataset import Sensors, default_sensors
from probcal.factors.pose_tracker import PoseBatch, pose_residuals
from probcal.identifiability import find_identifiable
from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.simulate.truth import last_axis

INDICES = ("O1", "O2", "O3", "O4", "O5")
IDENTIFIABILITY_POSES = 200     # poses used to find the identifiable parameters
#: a DH column this small relative to the largest column is round-off, not observed
UNOBSERVED = 1e-13


@dataclass
class PoseJacobians:
    """Whitened identification Jacobian of each pose (unscaled).

    ``blocks`` (N, k, L): pose i's k residual rows (3, or 6 with orientation) against the
    L estimated columns named in ``names``: the free DH parameters (``arm.param_names``
    order), ``tracker.wx..wz, tracker.vx..vz`` and ``marker.x, marker.y, marker.z`` (or the
    marker's 6 tangent entries). ``free`` (4n,) is the DH mask used.
    """

    blocks: np.ndarray
    names: list
    free: np.ndarray

    @property
    def n_poses(self) -> int:
        return self.blocks.shape[0]

    def column_scale(self) -> np.ndarray:
        """(L,) RMS column norm per pose over these poses: the default scale."""
        s = np.sqrt(np.einsum("nkl,nkl->l", self.blocks, self.blocks) / self.n_poses)
        return np.where(s > 0, s, 1.0)

    def scaled(self, scale: np.ndarray | None = None) -> np.ndarray:
        """(N, k, L) blocks with every column divided by ``scale`` (default: own scale)."""
        scale = self.column_scale() if scale is None else np.asarray(scale, dtype=float)
        return self.blocks / scale


def default_marker(arm: Arm) -> np.ndarray:
    """A marker position in the last link frame (m): 0.1 m along the last joint's axis
    from its point nearest the frame-n origin and 0.05 m off it (a marker on that axis
    would not show the last joint's rotation). A prismatic last joint: (0.05, 0, 0.1)."""
    axis = last_axis(arm)
    if axis is None:
        return np.array([0.05, 0.0, 0.1])
    point, u = axis
    point = point - (point @ u) * u
    e = np.eye(3)[int(np.argmin(np.abs(u)))]
    w = np.cross(u, e)
    return point + 0.1 * u + 0.05 * w / np.linalg.norm(w)


def marker_transform(marker2last, arm: Arm) -> np.ndarray:
    """``marker2last`` as a 4x4: given as 4x4, as a 3-vector (identity rotation), or None
    (:func:`default_marker`)."""
    M = np.eye(4)
    if marker2last is None:
        M[:3, 3] = default_marker(arm)
    elif np.shape(marker2last) == (4, 4):
        M = np.asarray(marker2last, dtype=float).copy()
    else:
        M[:3, 3] = np.asarray(marker2last, dtype=float).reshape(3)
    return M


def pose_jacobians(arm: Arm, q, marker2last=None, base2tracker=None,
                   sensors: Sensors | None = None, free=None, orientation: bool = False,
                   tol: float = 1e-7) -> PoseJacobians:
    """The identification Jacobian blocks of configurations ``q`` (N, n) of ``arm``.

    ``marker2last`` (4x4 or a 3-vector, SI; default :func:`default_marker`) is the marker
    in the last link frame; ``base2tracker`` (default identity: with isotropic noise the tracker's
    pose changes no singular value); ``sensors`` supplies ``poses.position_sigma``,
    ``poses.orientation_sigma`` and the joint sigmas (default
    :func:`probcal.dataset.default_sensors`). ``free`` (4n,) bool: the DH parameters to
    keep; by default those :func:`probcal.identifiability.find_identifiable` finds
    identifiable from the first 200 of these configurations (tracker and marker columns
    first; random configurations are generic, so more change nothing).
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    sensors = default_sensors() if sensors is None else sensors
    M = marker_transform(marker2last, arm)
    T = np.eye(4) if base2tracker is None else np.asarray(base2tracker, dtype=float)
    R = None
    if orientation:
        R = T[:3, :3] @ kin.forward(arm, q)[:, :3, :3] @ M[:3, :3]
    xyz = (T @ kin.forward(arm, q) @ M)[:, :3, 3]
    batch = PoseBatch(q=q, xyz=xyz, quat_R=R,
                      position_sigma=sensors.poses["position_sigma"],
                      orientation_sigma=sensors.poses["orientation_sigma"],
                      joint_sigma=sensors.joint_sigmas(arm))
    _, (J_par, J_trk, J_mk) = pose_residuals(arm, batch, T, M)
    N, k = q.shape[0], batch.dim // q.shape[0]
    nuisance = np.concatenate([J_trk, J_mk], axis=1)
    if free is None:
        # generic configurations: a few hundred settle which parameters are identifiable
        rows = min(N, IDENTIFIABILITY_POSES) * k
        free = find_identifiable(nuisance[:rows], J_par[:rows], tol=tol).free
        # a DH column of round-off only (a marker on the last joints' axes: 1e-12 against
        # 2e4) passes that test once scaled to unit length: it observes nothing
        norms = np.linalg.norm(J_par[:rows], axis=0)
        free &= norms > UNOBSERVED * max(norms.max(initial=0.0),
                                         np.linalg.norm(nuisance[:rows], axis=0).max(initial=0.0))
    free = np.asarray(free, dtype=bool)
    if free.shape != (arm.n_params,):
        raise ValueError(f"free must be ({arm.n_params},) for arm {arm.name!r}, got {free.shape}")
    mk = [f"marker.{c}" for c in ("wx", "wy", "wz", "vx", "vy", "vz")] if orientation \
        else ["marker.x", "marker.y", "marker.z"]
    names = [n for n, f in zip(arm.param_names, free) if f] + \
        [f"tracker.{c}" for c in ("wx", "wy", "wz", "vx", "vy", "vz")] + mk
    A = np.concatenate([J_par[:, free], nuisance], axis=1)
    return PoseJacobians(blocks=A.reshape(N, k, -1), names=names, free=free)


def indices_from_singular_values(s, m: int) -> dict[str, float]:
    """O1..O5 (module docstring) from the singular values ``s`` of the scaled Jacobian of
    ``m`` poses (a non-positive value counts as zero)."""
    s = np.sort(np.asarray(s, dtype=float))[::-1]
    if s.size == 0 or s[-1] <= 0.0 or not np.all(np.isfinite(s)):
        o1 = float(np.exp(np.mean(np.log(s)))) / np.sqrt(m) if s.size and s[-1] > 0 else 0.0
        return {"O1": o1, "O2": 0.0, "O3": 0.0, "O4": 0.0, "O5": 0.0}
    return {"O1": float(np.exp(np.mean(np.log(s))) / np.sqrt(m)),
            "O2": float(s[-1] / s[0]),
            "O3": float(s[-1]),
            "O4": float(s[-1] ** 2 / s[0]),
            "O5": float(1.0 / np.sum(1.0 / s ** 2))}


def singular_values(blocks: np.ndarray) -> np.ndarray:
    """Singular values (descending) of the stacked (N*k, L) matrix of (N, k, L) blocks."""
    A = np.asarray(blocks, dtype=float)
    return np.linalg.svd(A.reshape(-1, A.shape[-1]), compute_uv=False)


def observability_indices(blocks: np.ndarray) -> dict[str, float]:
    """O1..O5 of the pose set whose scaled Jacobian blocks are ``blocks`` (N, k, L)."""
    return indices_from_singular_values(singular_values(blocks), len(blocks))


def index_from_eigenvalues(name: str, lam: np.ndarray, m: int) -> np.ndarray:
    """Index ``name`` from eigenvalues ``lam`` (..., L) of ``J^T J`` (``s_i^2``), vectorized
    over leading axes; the information-matrix form used by pose selection."""
    if name not in INDICES:
        raise ValueError(f"unknown observability index {name!r} (use {', '.join(INDICES)})")
    lam = np.sort(np.asarray(lam, dtype=float), axis=-1)
    lmin, lmax = lam[..., 0], lam[..., -1]
    ok = lmin > 0.0
    safe = np.where(lam > 0.0, lam, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        if name == "O1":
            v = np.exp(0.5 * np.mean(np.log(safe), axis=-1)) / np.sqrt(m)
        elif name == "O2":
            v = np.sqrt(np.where(ok, lmin, 0.0) / lmax)
        elif name == "O3":
            v = np.sqrt(np.where(ok, lmin, 0.0))
        elif name == "O4":
            v = np.where(ok, lmin, 0.0) / np.sqrt(lmax)
        else:
            v = 1.0 / np.sum(1.0 / safe, axis=-1)
    return np.where(ok, v, 0.0)
