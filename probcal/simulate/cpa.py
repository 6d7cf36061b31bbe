"""Circle point analysis: each joint swept in turn from one home configuration.

Sweep j moves joint j over the central ``sweep_range`` (default 80 %) of its limits in
``points`` evenly spaced steps, every other joint held at its home value. The stationary
joints are read once per sweep (one noise draw, constant over the sweep: docs/format.md's
"only the swept joint's reading changes"); the swept joint is read at every point. With a
``deflection`` model the stationary joints' TRUE values also move, by
``deflection.measure(dtau)`` where ``dtau`` is the change of their gravity torque from
home (the PD servo's deflection), while their readings stay constant. A prismatic joint
sweeps a line, not a circle; it is written all the same.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from probcal.model.arm import Arm
from probcal.simulate.gravity import gravity_torques
from probcal.simulate.tracking import marker_table


def sweep_configurations(limits, home, points: int, sweep_range: float):
    """Commanded configurations (n * points, n) and the swept joint index of each row."""
    limits = np.asarray(limits, dtype=float)
    n = len(limits)
    lo, hi = limits[:, 0], limits[:, 1]
    margin = 0.5 * (1 - sweep_range) * (hi - lo)
    steps = np.linspace(lo + margin, hi - margin, points)          # (points, n)
    swept = np.repeat(np.arange(n), points)
    q = np.tile(np.asarray(home, dtype=float), (n * points, 1))
    q[np.arange(n * points), swept] = steps.T.reshape(-1)
    return q, swept


def simulate_cpa(arm: Arm, limits, home, base2tracker, markers: dict, tracker, joints,
                 rng: np.random.Generator, points: int = 30, sweep_range: float = 0.8,
                 deflection=None, masses=None, orientation: bool = False,
                 tracker_name: str = "tracker") -> pd.DataFrame:
    """The ``circles.csv`` table (SI): sweeps of the true ``arm`` from ``home`` (n,).

    ``deflection`` (a :class:`probcal.sensors.ServoDeflection`, optional) needs the link
    ``masses`` (n,) of the gravity model.
    """
    n = arm.n
    q_cmd, swept = sweep_configurations(limits, home, points, sweep_range)
    rows = np.arange(len(q_cmd))
    moving = np.zeros(q_cmd.shape, dtype=bool)
    moving[rows, swept] = True
    per_point = joints.measure(q_cmd, rng)
    per_sweep = joints.measure(np.tile(np.asarray(home, dtype=float), (n, 1)), rng)
    readings = np.where(moving, per_point, per_sweep[swept])
    q_true = q_cmd
    if deflection is not None:
        dtau = gravity_torques(arm, q_cmd, masses) - gravity_torques(arm, home, masses)
        q_true = q_cmd + deflection.measure(np.where(moving, 0.0, dtau), rng)
    names = np.array(arm.joint_names, dtype=object)
    return marker_table(arm, q_true, readings, base2tracker, markers, tracker, rng,
                        orientation, tracker_name, leading={"sweep": names[swept]})
