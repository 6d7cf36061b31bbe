"""Rotations and rigid transforms, batched where it matters.

Conventions (used everywhere in probcal):
- A transform ``A2B`` is a 4x4 homogeneous matrix mapping coordinates in frame A to
  coordinates in frame B (equivalently: the pose of A in B).
- Roll-pitch-yaw follows URDF: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; ``rpy`` arrays are
  ordered ``[roll, pitch, yaw]`` in radians.
- Quaternions are scalar first, ``[qw, qx, qy, qz]``, unit norm.
- Batched arrays carry the batch on the leading axis: ``(N, 3, 3)``, ``(N, 4, 4)``.
"""
from __future__ import annotations

import numpy as np


def rot_x(angle):
    """Rotation about x by ``angle`` (rad); scalar or (N,) gives (3, 3) or (N, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.moveaxis(np.array([[o, z, z], [z, c, -s], [z, s, c]]), (0, 1), (-2, -1))


def rot_y(angle):
    """Rotation about y by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.moveaxis(np.array([[c, z, s], [z, o, z], [-s, z, c]]), (0, 1), (-2, -1))


def rot_z(angle):
    """Rotation about z by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.moveaxis(np.array([[c, -s, z], [s, c, z], [z, z, o]]), (0, 1), (-2, -1))


def rpy_to_matrix(rpy):
    """URDF roll-pitch-yaw ``[r, p, y]`` (rad, shape (..., 3)) to R = Rz(y) Ry(p) Rx(r)."""
    rpy = np.asarray(rpy, dtype=float)
    return rot_z(rpy[..., 2]) @ rot_y(rpy[..., 1]) @ rot_x(rpy[..., 0])


def matrix_to_rpy(R):
    """Inverse of :func:`rpy_to_matrix`; pitch in [-pi/2, pi/2]. Shape (..., 3, 3) -> (..., 3).

    Pitch by atan2 (well conditioned near +-pi/2); at gimbal lock yaw is 0 and roll takes
    the whole rotation about the vertical.
    """
    R = np.asarray(R, dtype=float)
    pitch = np.arctan2(-R[..., 2, 0], np.hypot(R[..., 0, 0], R[..., 1, 0]))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    sy, cy = np.sin(yaw), np.cos(yaw)
    roll = np.arctan2(sy * R[..., 0, 2] - cy * R[..., 1, 2], cy * R[..., 1, 1] - sy * R[..., 0, 1])
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_to_matrix(q):
    """Scalar-first unit quaternion(s) ``[w, x, y, z]`` (..., 4) to rotation matrices."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return np.moveaxis(R, (0, 1), (-2, -1))


def matrix_to_quat(R):
    """Rotation matrices (..., 3, 3) to scalar-first unit quaternions with w >= 0."""
    R = np.asarray(R, dtype=float)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    # Shepperd's method: pick the largest of w, x, y, z for numerical stability.
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    q = np.empty((R.shape[0], 4))
    for case in range(4):
        m = k == case
        if not np.any(m):
            continue
        r = R[m]
        if case == 0:
            s = 2.0 * np.sqrt(1.0 + tr[m])
            q[m] = np.stack([0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s,
                             (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s], 1)
        elif case == 1:
            s = 2.0 * np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2])
            q[m] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s,
                             (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s], 1)
        elif case == 2:
            s = 2.0 * np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2])
            q[m] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                             0.25 * s, (r[:, 1, 2] + r[:, 2, 1]) / s], 1)
        else:
            s = 2.0 * np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1])
            q[m] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                             (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(batch + (4,))


def skew(v):
    """Cross-product matrices [v]x of vectors (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.moveaxis(np.array([[z, -w, y], [w, z, -x], [-y, x, z]]), (0, 1), (-2, -1))


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])
_SMALL = 4096          # elements: below, whole-array index arithmetic; above, in place


def cross(a, b):
    """Batched cross product of (..., 3) arrays, broadcasting (2-3 times faster than
    np.cross on the small batches of one factor, 1.5 times on large ones)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.size + b.size < _SMALL:
        return a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]
    a, b = np.broadcast_arrays(a, b)
    out = np.empty(a.shape)
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        np.multiply(a[..., j], b[..., k], out=out[..., i])
        out[..., i] -= a[..., k] * b[..., j]
    return out


def so3_exp(omega):
    """Rodrigues: rotation vectors (..., 3) (rad) to matrices (..., 3, 3)."""
    omega = np.asarray(omega, dtype=float)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = skew(omega)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    A = np.where(small, 1.0 - theta ** 2 / 6.0, np.sin(safe) / safe)
    B = np.where(small, 0.5 - theta ** 2 / 24.0, (1.0 - np.cos(safe)) / safe ** 2)
    return np.eye(3) + A * K + B * (K @ K)


def so3_log(R):
    """Rotation matrices (..., 3, 3) to rotation vectors (..., 3), angle in [0, pi].

    The angle is ``atan2(|vee(R - R^T)|/2, (tr R - 1)/2)``; past pi/2 the axis comes from
    the symmetric part, which stays accurate up to and at pi.
    """
    R = np.asarray(R, dtype=float)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = 0.5 * np.linalg.norm(w, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(s, c)
    small = s < 1e-8
    scale = np.where(small, 0.5 + theta ** 2 / 12.0, theta / (2.0 * np.where(small, 1.0, s)))
    out = w * scale[..., None]
    big = c < 0
    if np.any(big):
        Rp = R[big]
        S = (Rp + np.swapaxes(Rp, -1, -2)) / 2.0 - np.eye(3) * c[big][..., None, None]
        col = np.argmax(np.abs(np.diagonal(S, axis1=-2, axis2=-1)), axis=-1)
        axis = np.take_along_axis(S, col[..., None, None].repeat(3, -1), axis=-2)[..., 0, :]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.sign(np.sum(axis * w[big], axis=-1))
        sign = np.where(sign == 0, 1.0, sign)
        out[big] = axis * (sign * theta[big])[..., None]
    return out


def so3_right_jacobian(w) -> np.ndarray:
    """Right Jacobian Jr (..., 3, 3): ``Exp(w + dw) = Exp(w) Exp(Jr(w) dw)``."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-6
    s = np.where(small, 1.0, th)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(s)) / s ** 2)
    c = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0, (s - np.sin(s)) / s ** 3)
    return np.eye(3) - b * K + c * (K @ K)


def so3_right_jacobian_inv(w) -> np.ndarray:
    """Inverse right Jacobian (..., 3, 3): ``Log(Exp(w) Exp(d)) = w + Jr^-1(w) d + O(d^2)``."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-6
    s = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0 + th ** 2 / 720.0,
                 1.0 / s ** 2 - (1.0 + np.cos(s)) / (2.0 * s * np.sin(s)))
    return np.eye(3) + 0.5 * K + c * (K @ K)


def make_transform(R, t):
    """Stack rotation(s) (..., 3, 3) and translation(s) (..., 3) into (..., 4, 4)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T):
    """Inverse of rigid transform(s) (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(R, -(R @ T[..., :3, 3:4])[..., 0])


def pose_to_transform(xyz, rpy):
    """A docs/format.md pose ``{xyz, rpy}`` (SI, rad) to a 4x4 transform."""
    return make_transform(rpy_to_matrix(rpy), xyz)


def transform_to_pose(T):
    """4x4 transform to ``(xyz, rpy)`` arrays (SI, rad)."""
    T = np.asarray(T, dtype=float)
    return T[..., :3, 3].copy(), matrix_to_rpy(T[..., :3, :3])
