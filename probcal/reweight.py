"""Per-method noise scale when methods are fused (variance component estimation).

Each method's ``sensors.yaml`` sigmas state its random noise. When a method's whitened
residuals are far larger than that (systematic errors the file does not state, such as the
1993 Bird's distortion field), fusing it at its stated weight would let it pull the shared DH
parameters away from what the better methods determine. After a first solve, a method whose
chi-square is inconsistent with its stated noise (``p < 0.001``, only ever too large) has every
sigma of its measurements scaled by ``sqrt(chi2 / r)`` and the problem is solved again
(Helmert's variance component estimation, a few rounds). ``r`` is the method's redundancy
(``fit.yaml: redundancy_per_method``, :func:`probcal.solve.redundancy_per_method`): its rows
less its own latents and its share of the estimated parameters; the functions below call it
``rows``. Methods whose noise is stated right
are left alone when every method's is (consistent data are not reweighted); a right one
that an overweighted method's pull flags in the first round comes back to within its
sampling spread of 1, not always to exactly 1 (tests/test_reweight.py: x1.02).

Each round re-estimates every scaled method's factor from its residuals under the current
scales (:func:`updated_scales`), so a factor can shrink as well as grow: a method whose
residuals were inflated only because another, overweighted method pulled the shared
parameters returns to its stated noise once that method is scaled. Factors never go below
1 (the stated noise is a floor); the rounds end when no factor changes by more than
:data:`SCALE_TOL`.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.special import chdtrc

from probcal.graph import Measurements

P_INCONSISTENT = 1e-3
#: relative change of every factor below which the rounds stop
SCALE_TOL = 0.01


def noise_scales(chi2: dict, rows: dict, p: float = P_INCONSISTENT) -> dict:
    """Scale (>= 1) per method whose chi-square is too large for its rows at level ``p``."""
    out = {}
    for method, value in chi2.items():
        n = rows.get(method, 0)
        if n and chdtrc(n, value) < p:
            out[method] = float(np.sqrt(value / n))
    return out


def updated_scales(total: dict, chi2: dict, rows: dict, p: float = P_INCONSISTENT) -> dict:
    """The factors for the next round: each scaled method's ``total`` times
    ``sqrt(chi2 / rows)`` of the solve under ``total`` (at least 1; a method back at 1 is
    dropped), and :func:`noise_scales` for the methods not scaled yet."""
    out = {m: k for m, k in noise_scales(chi2, rows, p).items() if m not in total}
    for m, k in total.items():
        n = rows.get(m, 0)
        k = k * float(np.sqrt(chi2[m] / n)) if n and m in chi2 else k
        if k > 1.0 + SCALE_TOL:
            out[m] = k
    return out


def scales_settled(old: dict, new: dict) -> bool:
    """True when no factor changed by more than :data:`SCALE_TOL` (absent = 1)."""
    return all(abs(new.get(m, 1.0) / old.get(m, 1.0) - 1.0) <= SCALE_TOL
               for m in set(old) | set(new))


def scale_noise(meas: Measurements, scales: dict) -> Measurements:
    """A copy of ``meas`` with each method's measurement sigmas multiplied by its scale
    (open loop: the tracker's and, in its whitening, the joint readings')."""
    s = {m: float(v) for m, v in scales.items()}
    out = replace(meas)
    if "open-loop" in s:
        k = s["open-loop"]
        out.pose_batches = [(t, m, replace(b, position_sigma=b.position_sigma * k,
                                           orientation_sigma=b.orientation_sigma * k), ids)
                            for t, m, b, ids in meas.pose_batches]
        # the joint readings' part of the pose whitening too: all of the method's noise
        out.open_loop_joint_scale = meas.open_loop_joint_scale * k
    if "cpa" in s:
        k = s["cpa"]
        out.sweeps = [(name, t, j, replace(pts, sigma=pts.sigma * k), qh)
                      for name, t, j, pts, qh in meas.sweeps]
        out.axis_sigma_direction = meas.axis_sigma_direction * k
        out.axis_sigma_position = meas.axis_sigma_position * k
    if "jmm" in s and meas.wrench is not None:
        k = s["jmm"]
        b, q0 = meas.wrench
        out.wrench = (replace(b, torque_sigma=b.torque_sigma * k, force_sigma=b.force_sigma * k,
                              moment_sigma=b.moment_sigma * k, whitener=None), q0)
    return out
