"""Tracker observations of markers on the last link, and their docs/format.md table.

A marker's true pose in the tracker frame is ``base2tracker @ T_0n(q) @ marker2last``;
its position (and orientation, as a scalar-first quaternion) goes through the tracker's
noise model. Rows are pose-major: pose i's markers are consecutive rows sharing ``pose``.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.spatial import matrix_to_quat


def marker_table(arm: Arm, q_true, readings, base2tracker, markers: dict, tracker,
                 rng: np.random.Generator, orientation: bool, tracker_name: str,
                 leading: dict | None = None) -> pd.DataFrame:
    """Measure every marker at every configuration: a table of N * K rows (SI).

    ``q_true`` (N, n) drive the true ``arm``; ``readings`` (N, n) are what the joint
    sensors said; ``markers`` maps marker name -> marker2last (4x4); ``leading`` holds
    columns (N,) put first (e.g. ``sweep``). Columns: [leading], ``pose``, the joints,
    ``x, y, z``, [``qw, qx, qy, qz``], ``tracker``, ``marker``.
    """
    names = list(markers)
    N, K = len(q_true), len(names)
    M = np.stack([markers[m] for m in names])                     # (K, 4, 4)
    T = np.asarray(base2tracker) @ kin.forward(arm, q_true)       # (N, 4, 4)
    P = (T[:, None] @ M[None]).reshape(N * K, 4, 4)
    xyz = tracker.measure(P[:, :3, 3], rng)
    cols = {k: np.repeat(np.asarray(v), K) for k, v in (leading or {}).items()}
    cols["pose"] = np.repeat(np.arange(N), K)
    for j, name in enumerate(arm.joint_names):
        cols[name] = np.repeat(readings[:, j], K)
    cols.update(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2])
    if orientation:
        quat = matrix_to_quat(tracker.measure_rotation(P[:, :3, :3], P[:, :3, 3], rng))
        cols.update(qw=quat[:, 0], qx=quat[:, 1], qy=quat[:, 2], qz=quat[:, 3])
    cols["tracker"] = np.full(N * K, tracker_name, dtype=object)
    cols["marker"] = np.tile(np.array(names, dtype=object), N)
    return pd.DataFrame(cols)
