#!/usr/bin/env python
"""Benchmark of open-loop calibration: probcal's factor graph against two baselines.

The same problem (the built-in 7-DOF KUKA iiwa 14, one tracker, one point marker,
simulated by :func:`probcal.simulate.simulate`, profile ``ideal``) is solved at each size,
in the same run, by
1. probcal: ``calibrate(dataset, ['open-loop'])`` (registration, identifiability, GTSAM
   Levenberg-Marquardt over batched factors, Marginals for the covariance);
2. scipy: ``OpenLoopLSQ().fit(arm, poses, sensors)`` (registration, identifiability,
   ``least_squares`` with a vectorized analytic Jacobian, covariance from a QR);
3. naive GTSAM: one ``gtsam.CustomFactor`` per pose (``pose_residuals`` on a one-row
   batch), the same variables and held parameters as probcal (taken from probcal's
   result, so its identifiability is not timed), LM + Marginals; skipped above
   ``--naive-max`` poses (it is ~30x slower).

Printed per size: times (best of ``--repeats`` of ``time.perf_counter``, the range over
the repeats in brackets, and the best ``time.process_time``; the methods' repeats are
interleaved so machine load hits them alike), the ratios probcal/scipy and naive/probcal,
the agreement of the estimates (max |difference| / probcal's std, and of the std), and
probcal's phases (``result.fit['seconds']``; 'rest' is what they do not cover). Then the
linearity of probcal: time/N and peak memory/N (tracemalloc: Python and numpy
allocations; GTSAM's C++ memory is not counted) with a verdict from the fitted exponent
of ``cpu time ~ N^b`` (CPU time: machine load disturbs it least): 'linear' when b <= 1.15.
On a shared machine run with ``OPENBLAS_NUM_THREADS=1``: threaded BLAS on the tall,
thin products of the identifiability analysis slows down many times under contention.

    python scripts/bench_calibrate.py [--sizes 250,2000,20000] [--repeats 3]
                                      [--naive-max 2000] [--seed 0] [--joint-sigma 0]

Exit status 0, or 1 when the estimates disagree (more than 0.05 std) or time or memory
is not linear (benchtools.growth_text: every size, and the last step alone).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace

import gtsam
import numpy as np

from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.classic.open_loop import OpenLoopLSQ
from probcal.factors.common import ParamLayout, set_jacobians
from probcal.factors.pose_tracker import pose_residuals
from probcal.problem import initial_values, measurements
from probcal.simulate import simulate
from probcal.spatial import matrix_to_rpy
from benchtools import growth_text, peak_memory

DEFAULT_SIZES = (250, 2000, 20000)
TARGET = 1.5          # the bound on probcal / scipy
AGREE = 0.05          # max |difference| / std for the estimates to agree
S = gtsam.symbol


def make_dataset(arm, poses: int, seed: int, joint_sigma: float):
    """Simulated open-loop dataset (ideal profile; ``joint_sigma`` rad, noise and stated)."""
    return simulate(arm, ["open-loop"], "ideal", seed=seed, poses=poses,
                    sigmas={"joints": {"sigma": joint_sigma}})


# --- 1. probcal -------------------------------------------------------------------------
def run_probcal(dataset):
    return calibrate(dataset, ["open-loop"])


# --- 2. scipy ---------------------------------------------------------------------------
def run_scipy(dataset):
    """OpenLoopLSQ.fit: its covariance (QR of the Jacobian at the solution) is part of fit."""
    return OpenLoopLSQ().fit(dataset.arm, dataset.poses, dataset.sensors).result_


# --- 3. naive GTSAM: one CustomFactor per pose ------------------------------------------
def _pose_factor(arm, layout, one, joints, dh_keys, cols, tracker_key, marker_key):
    """A CustomFactor of one pose (``one``: a PoseBatch of one row); ``dh_keys`` are
    the keys of ``joints`` (those with free DH parameters ``cols``)."""
    marker_dim = 6 if one.has_orientation else 3
    dims = [len(c) for c in cols] + [6, marker_dim]

    def error(this, values, H):
        free = [None] * arm.n
        for j, key in zip(joints, dh_keys):
            free[j] = values.atVector(key)
        cur = arm.with_params(layout.full_params(free))
        Ttb = values.atPose3(tracker_key).matrix()
        if one.has_orientation:
            Tm = values.atPose3(marker_key).matrix()
        else:
            Tm = np.eye(4)
            Tm[:3, 3] = values.atPoint3(marker_key)
        if H is None:
            return pose_residuals(cur, one, Ttb, Tm, jacobians=False)
        r, (J_par, J_trk, J_mk) = pose_residuals(cur, one, Ttb, Tm)
        set_jacobians(H, [J_par[:, c] for c in cols] + [J_trk, J_mk], marker_dim, dims)
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(marker_dim),
                              [*dh_keys, tracker_key, marker_key], error)


def run_naive(dataset, free: np.ndarray):
    """One factor per pose over probcal's variables, ``free``: probcal's DH mask (4n,).

    Returns (parameter estimates by name, DH std by name, number of factors)."""
    meas = measurements(dataset, ["open-loop"])
    init = initial_values(dataset, meas)
    arm = meas.arm
    layout = ParamLayout(init.arm, free)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    joints = [j for j in range(arm.n) if len(layout.free_columns(j))]
    dh_keys = [S("d", j) for j in joints]
    cols = [layout.free_columns(j) for j in joints]
    for key, c in zip(dh_keys, cols):
        values.insert(key, init.arm.params[c].copy())
    tracker_keys, marker_keys, marker_is_pose = {}, {}, {}
    for tracker, marker, batch, _ in meas.pose_batches:
        if tracker not in tracker_keys:
            tracker_keys[tracker] = S("t", len(tracker_keys))
            values.insert(tracker_keys[tracker], gtsam.Pose3(init.trackers[tracker]))
        if marker not in marker_keys:
            marker_keys[marker] = S("m", len(marker_keys))
            marker_is_pose[marker] = batch.has_orientation
            T = init.markers[marker]
            values.insert(marker_keys[marker], gtsam.Pose3(T) if batch.has_orientation
                          else np.asarray(T[:3, 3], dtype=float))
        for i in range(len(batch.q)):
            one = replace(batch, q=batch.q[i:i + 1], xyz=batch.xyz[i:i + 1],
                          quat_R=None if batch.quat_R is None else batch.quat_R[i:i + 1])
            graph.add(_pose_factor(arm, layout, one, joints, dh_keys, cols,
                                   tracker_keys[tracker], marker_keys[marker]))
    params = gtsam.LevenbergMarquardtParams()            # as probcal.solve
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    est = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    marginals = gtsam.Marginals(graph, est)
    kv = gtsam.KeyVector()
    for k in [*dh_keys, *tracker_keys.values(), *marker_keys.values()]:
        kv.append(k)
    cov = marginals.jointMarginalCovariance(kv).fullMatrix()

    free_vals = [None] * arm.n
    for j, key in zip(joints, dh_keys):
        free_vals[j] = est.atVector(key)
    params_hat = layout.full_params(free_vals)
    estimate, std = {}, {}
    dh_cols = np.concatenate(cols)
    for i, c in enumerate(dh_cols):
        estimate[arm.param_names[c]] = params_hat[c]
        std[arm.param_names[c]] = float(np.sqrt(cov[i, i]))
    for name, key in tracker_keys.items():
        T = est.atPose3(key).matrix()
        for f, v in zip(("x", "y", "z", "roll", "pitch", "yaw"),
                        np.r_[T[:3, 3], matrix_to_rpy(T[:3, :3])]):
            estimate[f"tracker.{name}.{f}"] = v
    for name, key in marker_keys.items():
        if marker_is_pose[name]:
            T = est.atPose3(key).matrix()
            vals = zip(("x", "y", "z", "roll", "pitch", "yaw"),
                       np.r_[T[:3, 3], matrix_to_rpy(T[:3, :3])])
        else:
            vals = zip(("x", "y", "z"), est.atPoint3(key))
        for f, v in vals:
            estimate[f"marker.{name}.{f}"] = v
    return estimate, std, graph.size()


# --- comparison -------------------------------------------------------------------------
def _wrap(d: np.ndarray, angle: np.ndarray) -> np.ndarray:
    return np.where(angle, (d + np.pi) % (2 * np.pi) - np.pi, d)


def agreement(probcal_params, other_estimate: dict, other_std: dict | None = None):
    """(max |est - probcal| / probcal std, its name, (min, max) of other std / probcal std)
    over probcal's estimated parameters that the other method also reports."""
    rows = probcal_params[probcal_params.identifiable & probcal_params.name.isin(other_estimate)]
    est = np.array([other_estimate[n] for n in rows.name])
    angle = (rows.kind == "angle").to_numpy()
    z = np.abs(_wrap(est - rows.estimate.to_numpy(), angle)) / rows["std"].to_numpy()
    k = int(np.argmax(z))
    ratio = None
    if other_std:
        common = rows[rows.name.isin(other_std)]
        r = np.array([other_std[n] for n in common.name]) / common["std"].to_numpy()
        ratio = (float(r.min()), float(r.max()))
    return float(z[k]), str(rows.name.iloc[k]), ratio, len(rows)


# --- timing -----------------------------------------------------------------------------
def timed(fn):
    """(wall seconds, CPU seconds of this process, fn's result)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)),
                    help="comma-separated numbers of poses (default 250,2000,20000)")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many runs (default 3)")
    ap.add_argument("--naive-max", type=int, default=2000,
                    help="skip the naive one-factor-per-pose GTSAM above this many poses "
                         "(default 2000)")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    ap.add_argument("--joint-sigma", type=float, default=0.0,
                    help="joint-reading noise, deg (default 0: then all three solve exactly "
                         "the same least squares; probcal and the naive graph propagate it, "
                         "scipy ignores it)")
    args = ap.parse_args(argv)
    try:
        args.sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--sizes must be comma-separated integers, got {args.sizes!r}")
    if not args.sizes or min(args.sizes) < 30:
        ap.error("--sizes: every size must be at least 30 poses")
    if args.repeats < 1:
        ap.error("--repeats must be positive")
    if args.joint_sigma < 0:
        ap.error("--joint-sigma must be >= 0")
    return args


class Runs:
    """Wall and CPU times of the repeats of one method, and the result of the fastest."""

    def __init__(self):
        self.wall, self.cpu, self.best = [], [], None

    def run(self, fn):
        wall, cpu, out = timed(fn)
        if not self.wall or wall < min(self.wall):
            self.best = out
        self.wall.append(wall)
        self.cpu.append(cpu)

    def __str__(self):
        return (f"{min(self.wall):.3f} s  [{min(self.wall):.3f}-{max(self.wall):.3f}]  "
                f"cpu {min(self.cpu):.3f} s")


def main(argv=None) -> int:
    args = parse_args(argv)
    arm = builtin_arm("iiwa14")
    js = np.deg2rad(args.joint_sigma)
    print(f"arm: {arm.name} ({arm.n} joints, {arm.n_params} DH parameters); open loop, one "
          f"tracker, one point marker; simulate profile ideal, joint sigma "
          f"{args.joint_sigma:g} deg, seed {args.seed}")
    print(f"times: best of {args.repeats} (wall: time.perf_counter, [range over the repeats]; "
          f"cpu: time.process_time); OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}; naive GTSAM up to "
          f"{args.naive_max} poses")
    warm = make_dataset(arm, 60, args.seed, js)              # imports, caches: not timed
    warm_result = run_probcal(warm)
    run_scipy(warm)
    run_naive(warm, warm_result.identifiability.free)

    status = 0
    summary = []
    for n in args.sizes:
        ds = make_dataset(arm, n, args.seed, js)
        p, s, nv = Runs(), Runs(), Runs()
        for _ in range(args.repeats):                        # interleaved
            p.run(lambda: run_probcal(ds))
            s.run(lambda: run_scipy(ds))
        res, sres = p.best, s.best
        if n <= args.naive_max:
            for _ in range(args.repeats):
                nv.run(lambda: run_naive(ds, res.identifiability.free))
        naive = nv.best
        fit = res.fit
        print(f"\nN={n} ({fit['n_measurement_rows']} residuals, {fit['n_estimated']} "
              f"estimated, {fit['n_held']} DH parameters held)")
        print(f"  probcal  {p}  {fit['iterations']} LM iterations")
        print(f"  scipy    {s}  {sres.iterations} Jacobians, {sres.nfev} residual evaluations")
        print(f"  naive    {nv}  {naive[2]} factors" if naive is not None else
              f"  naive    skipped (N > --naive-max {args.naive_max})")
        r_ps, c_ps = min(p.wall) / min(s.wall), min(p.cpu) / min(s.cpu)
        print(f"  ratio probcal/scipy: {r_ps:.2f}x (cpu {c_ps:.2f}x; target <= {TARGET}: "
              f"{'met' if r_ps <= TARGET else 'NOT met'})")
        if naive is not None:
            print(f"  ratio naive/probcal: {min(nv.wall) / min(p.wall):.1f}x "
                  f"(cpu {min(nv.cpu) / min(p.cpu):.1f}x)")
        else:
            print("  ratio naive/probcal: skipped")

        s_params, _ = sres.parameter_table()
        comparisons = [("scipy", dict(zip(s_params.name, s_params.estimate)),
                        dict(zip(s_params.name, s_params["std"])))]
        if naive is not None:
            comparisons.append(("naive", naive[0], naive[1]))
        for label, est, std in comparisons:
            z, name, ratio, count = agreement(res.parameters, est, std)
            exact = args.joint_sigma == 0 or label == "naive"
            ok = z <= AGREE
            if exact and not ok:
                status = 1
            dev = max(abs(ratio[0] - 1.0), abs(ratio[1] - 1.0))
            word = ("agree" if ok else "DISAGREE") if exact else \
                "info (scipy ignores the joint noise: not checked)"
            print(f"  agreement {label} vs probcal: max |diff|/std = {z:.1e} ({name}, "
                  f"{count} parameters), max |std ratio - 1| = {dev:.1e}: {word}")
        sec = dict(fit["seconds"])
        total = sec.pop("total")
        parts = ", ".join(f"{k} {v:.3f}" for k, v in sec.items())
        print(f"  probcal phases [s]: {parts}, rest {total - sum(sec.values()):.3f} "
              f"(total {total:.3f}; calibrate {min(p.wall):.3f} wall)")
        mem_p = peak_memory(lambda: run_probcal(ds))
        mem_s = peak_memory(lambda: run_scipy(ds))
        summary.append((n, p, s, nv if naive is not None else None, mem_p, mem_s))

    print("\nsummary (best wall times)")
    print(f"{'N':>7} {'probcal [s]':>12} {'scipy [s]':>10} {'naive [s]':>10} "
          f"{'probcal/scipy':>14} {'naive/probcal':>14}")
    for n, p, s, nv, _, _ in summary:
        tp, tsc = min(p.wall), min(s.wall)
        nv_s = f"{min(nv.wall):>10.3f}" if nv is not None else f"{'skipped':>10}"
        rn = f"{min(nv.wall) / tp:>13.1f}x" if nv is not None else f"{'-':>14}"
        print(f"{n:>7} {tp:>12.3f} {tsc:>10.3f} {nv_s} {tp / tsc:>13.2f}x {rn}")

    print("\nlinearity of probcal (verdict from cpu time, which machine load disturbs least; "
          "peak memory: tracemalloc, GTSAM's C++ memory not counted)")
    print(f"{'N':>7} {'wall [s]':>9} {'cpu [s]':>8} {'cpu/N [us]':>11} {'peak [MiB]':>11} "
          f"{'peak/N [kB]':>12} {'scipy peak/N [kB]':>18}")
    for n, p, _, _, mp, ms in summary:
        print(f"{n:>7} {min(p.wall):>9.3f} {min(p.cpu):>8.3f} {1e6 * min(p.cpu) / n:>11.1f} "
              f"{mp / 2**20:>11.2f} {mp / n / 1e3:>12.2f} {ms / n / 1e3:>18.2f}")
    sizes = [row[0] for row in summary]
    cpu_text, cpu_ok = growth_text(sizes, [min(row[1].cpu) for row in summary])
    wall_text, _ = growth_text(sizes, [min(row[1].wall) for row in summary])
    mem_text, mem_ok = growth_text(sizes, [row[4] for row in summary])
    print(f"time/N:   cpu {cpu_text}; wall {wall_text}")
    print(f"memory/N: {mem_text}")
    return status if cpu_ok and mem_ok else 1


if __name__ == "__main__":
    sys.exit(main())
