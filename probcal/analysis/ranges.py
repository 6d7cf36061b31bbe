"""The calibrated joint ranges: where a calibration has seen the arm, and which new
configurations lie beyond it (extrapolation).

A calibration is checked only where its data were taken. :func:`joint_ranges` is the
smallest and largest reading of each joint over the measurements a fit used (the poses
of open-loop, every sweep of CPA, the clamped configuration of JMM); ``calibrate`` stores
it in fit.yaml as ``joint_ranges`` (``{joint: [min, max]}``, radians or degrees for
revolute joints and the length unit for prismatic ones, as arm.yaml). A configuration is
outside the ranges when a joint lies beyond its range by more than the margin
``max(RELATIVE_MARGIN * (max - min), ABSOLUTE_MARGIN)`` (SI: rad or m), so that reading
noise at the edge of the range does not count: on TIAGo's arm_6 (calibrated over
-0.13 ... 0.97 rad) the margin is 0.055 rad, close to the 0.05 of the dataset's protocol.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

#: a joint is beyond its calibrated range by more than this share of the range's width...
RELATIVE_MARGIN = 0.05
#: ...or, for a joint the data did not move, by more than this (rad or m)
ABSOLUTE_MARGIN = 1e-3

_TABLES = {"open-loop": "poses", "cpa": "circles", "jmm": "wrenches"}


def joint_ranges(dataset, methods) -> dict[str, tuple[float, float]]:
    """``{joint: (min, max)}`` (SI) of the joint readings of the tables ``methods`` used."""
    names = list(dataset.arm.joint_names)
    tables = [getattr(dataset, _TABLES[m]) for m in methods if m in _TABLES]
    q = [t[names].to_numpy(float) for t in tables if t is not None and len(t)]
    if not q:
        return {}
    q = np.concatenate(q)
    return {n: (float(lo), float(hi)) for n, lo, hi in zip(names, q.min(0), q.max(0))}


def ranges_in_units(ranges: dict, arm, units, *, to_si: bool = False) -> dict:
    """The ranges converted from SI to ``units`` (or back with ``to_si``): revolute joints
    by the angle unit, prismatic ones by the length unit."""
    prismatic = {j.name: j.is_prismatic for j in arm.joints}
    out = {}
    for name, (lo, hi) in ranges.items():
        s = units.length_scale if prismatic.get(name, False) else units.angle_scale
        s = s if to_si else 1.0 / s
        out[name] = [float(lo) * s, float(hi) * s]
    return out


def outside_ranges(ranges: dict, joint_names, q) -> list[str]:
    """Per row of ``q`` (N, n; SI, columns ``joint_names``): the joints beyond their
    calibrated range by more than the margin, joined by ';' ('' when inside)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    beyond = np.zeros(q.shape, dtype=bool)
    for j, name in enumerate(joint_names):
        if name not in ranges:
            continue
        lo, hi = ranges[name]
        m = max(RELATIVE_MARGIN * (hi - lo), ABSOLUTE_MARGIN)
        beyond[:, j] = (q[:, j] < lo - m) | (q[:, j] > hi + m)
    names = np.asarray(joint_names, dtype=object)
    return [";".join(names[row]) for row in beyond]


def count_outside(outside: pd.Series) -> dict[str, int]:
    """How many rows each joint is outside on (from :func:`outside_ranges`), most first."""
    counts: dict[str, int] = {}
    for joints in outside:
        for name in filter(None, str(joints).split(";")):
            counts[name] = counts.get(name, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
