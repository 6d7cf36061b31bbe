#!/usr/bin/env python
"""Is the joint deflection estimate consistent with its covariance? A Monte Carlo study.

Each seed simulates a puma560 whose joints j2 and j3 deflect under the tool's weight
(compliance and backlash, docs/deflection.md), computed here independently of probcal
(plain DH products, one pose at a time): three point markers read by a tracker at random
poses, with Gaussian position noise; the joint readings are exact. probcal calibrates
each dataset with ``--deflection j2,j3`` (the library call), and the four deflection
parameters' errors against the truth give the NEES (Mahalanobis norm with the reported
covariance; chi-square(4) when the covariance is right) and per-parameter z-scores. Also
printed: the share of fits whose chi-square test passes, and the same data fitted rigid.

    python scripts/deflection_consistency.py [--seeds 40] [--poses 60] [--sigma-um 50]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import pandas as pd
from scipy import stats

from probcal.arms import resolve_arm
from probcal.calibration import calibrate
from probcal.dataset import Dataset, Frames, default_sensors
from probcal.spatial import make_transform, so3_exp

ARM = resolve_arm("puma560")
JOINTS = (1, 2)                                   # j2, j3 (0-based)
COMPLIANCE = (0.02, -0.012)                       # rad per m of moment arm
BACKLASH = (0.002, 0.0015)                        # rad
SMOOTHING = 0.01                                  # m
DOWN = np.array([0.0, 0.0, -1.0])
MARKERS = np.array([[0.05, 0.0, 0.1], [-0.04, 0.03, 0.13], [0.01, -0.06, 0.11]])
BASE2TRACKER = make_transform(so3_exp([0.1, -0.2, 0.3]), [1.5, -0.4, 0.2])
NAMES = [f"deflection.j{j + 1}.{t}" for j in JOINTS for t in ("compliance", "backlash")]


def _dh(theta, d, a, alpha):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                     [0, sa, ca, d], [0, 0, 0, 1.0]])


def _chain(q):
    T = [np.eye(4)]
    for jt, qj in zip(ARM.joints, q):
        T.append(T[-1] @ _dh(jt.theta_offset + qj, jt.d, jt.a, jt.alpha))
    return T


def link_angles(q):
    """Readings deflected: q_j + c_j m_j + b_j tanh(m_j / s), one pose."""
    T = _chain(q)
    load = MARKERS.mean(axis=0)
    p = T[-1][:3, :3] @ load + T[-1][:3, 3]
    out = np.array(q, float)
    for j, c, b in zip(JOINTS, COMPLIANCE, BACKLASH):
        m = T[j][:3, 2] @ np.cross(p - T[j][:3, 3], DOWN)
        out[j] += c * m + b * np.tanh(m / SMOOTHING)
    return out


def simulate(seed: int, poses: int, sigma: float) -> Dataset:
    rng = np.random.default_rng(seed)
    lo, hi = np.radians([-150, -100, -120, -200, -90, -200]), \
        np.radians([150, 100, 120, 200, 90, 200])
    q = rng.uniform(lo, hi, size=(poses, ARM.n))
    rows = []
    for i in range(poses):
        Tn = _chain(link_angles(q[i]))[-1]
        for k, p in enumerate(MARKERS):
            x = (BASE2TRACKER @ Tn @ np.r_[p, 1.0])[:3] + sigma * rng.normal(size=3)
            rows.append({"pose": i, "tracker": "lt", "marker": f"m{k}",
                         **dict(zip(ARM.joint_names, q[i])), "x": x[0], "y": x[1], "z": x[2]})
    sensors = default_sensors()
    sensors.poses["position_sigma"] = sigma
    sensors.joints["sigma"] = 1e-7
    return Dataset(ARM, Frames(), sensors, poses=pd.DataFrame(rows))


def positive_int(text: str) -> int:
    """argparse type: an integer of at least 1."""
    from probcal.commands.args import positive_int as check
    return check(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=positive_int, default=40, help="seeds 0..N-1 (default 40)")
    ap.add_argument("--poses", type=positive_int, default=60,
                    help="open-loop poses per seed, at least 10 (default 60)")
    ap.add_argument("--sigma-um", type=float, default=50.0, help="tracker noise, um (default 50)")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.poses < 10 or not args.sigma_um > 0:
        ap.error("--seeds >= 1, --poses >= 10 and --sigma-um > 0")
    truth = np.array([v for pair in zip(COMPLIANCE, BACKLASH) for v in pair])
    nees, z, passed, rigid_passed = [], [], 0, 0
    t0 = time.perf_counter()
    for s in range(args.seeds):
        ds = simulate(1000 + s, args.poses, args.sigma_um * 1e-6)
        r = calibrate(ds, deflection=["j2", "j3"])
        p = r.parameters.set_index("name")
        e = p.loc[NAMES, "estimate"].to_numpy() - truth
        C = r.covariance.loc[NAMES, NAMES].to_numpy()
        nees.append(float(e @ np.linalg.solve(C, e)))
        z.append(e / np.sqrt(np.diag(C)))
        passed += 0.001 < r.fit["p_value"] < 0.999
        rigid_passed += 0.001 < calibrate(ds).fit["p_value"] < 0.999
        print(f"seed {s + 1}/{args.seeds}: NEES {nees[-1]:.2f}", file=sys.stderr, flush=True)
    nees, z = np.array(nees), np.array(z)
    lo, hi = stats.chi2.ppf([0.005, 0.995], 4 * len(nees)) / len(nees)
    inside = lo <= nees.mean() <= hi
    print(f"deflection consistency: puma560, j2 and j3, {args.seeds} seeds x {args.poses} "
          f"poses x 3 markers, tracker {args.sigma_um:g} um ({time.perf_counter() - t0:.1f} s)")
    print(f"  mean NEES {nees.mean():.3f} on 4 (99 % interval {lo:.2f}-{hi:.2f}): "
          f"{'consistent' if inside else 'INCONSISTENT'}")
    print(f"  {'parameter':<26} {'z mean':>7} {'z std':>6}")
    for name, zm, zs in zip(NAMES, z.mean(axis=0), z.std(axis=0)):
        print(f"  {name:<26} {zm:>7.3f} {zs:>6.3f}")
    print(f"  chi-square test passed: {passed}/{args.seeds} with the deflection, "
          f"{rigid_passed}/{args.seeds} fitted rigid")
    return 0


if __name__ == "__main__":
    from benchtools import run_script
    sys.exit(run_script(main))
