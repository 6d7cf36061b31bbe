#!/usr/bin/env python
"""Benchmark of probcal's batched kinematics: FK plus the parameter Jacobian.

1. Batched ``forward`` + ``point_jacobian`` over N poses of a 7-DOF arm (KUKA iiwa 14
   DH) against a per-pose Python loop calling the same functions one pose at a time
   (what a naive implementation does); prints both times and their ratio.
2. Scaling: time and peak memory (tracemalloc) of the batched call for several N, with
   time/N and memory/N; the verdict is the growth exponent of time and of memory
   (``benchtools.growth_text``: linear up to N^1.15, over all sizes and over the last
   step). The exit status is 1 when memory (tracemalloc: deterministic) is not linear;
   time's verdict is printed only (on a loaded machine it flips between runs).

Times are the best of ``--repeats`` runs of ``time.perf_counter``.

    python scripts/bench_kinematics.py [--poses 10000] [--sizes 1000,2000,...] [--repeats 3]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from probcal.model.arm import Arm, Joint
from probcal.model.kinematics import forward, point_jacobian
from benchtools import growth_text, peak_memory, run_script

DEFAULT_SIZES = (1000, 2000, 5000, 10000, 20000)
MARKER = np.array([0.05, -0.02, 0.10])   # a point fixed in the last link frame (m)


def iiwa_arm() -> Arm:
    """The built-in iiwa14 when probcal.arms provides it, else the same DH built here."""
    try:
        from probcal.arms import builtin_arm
        return builtin_arm("iiwa14")
    except ImportError:
        d = (0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126)
        alpha = np.deg2rad((-90, 90, 90, -90, -90, 90, 0))
        return Arm("iiwa14-dh", tuple(Joint(f"j{i + 1}", d=d[i], alpha=float(alpha[i]))
                                      for i in range(7)))


def random_poses(arm: Arm, n: int, rng: np.random.Generator) -> np.ndarray:
    lim = arm.limits()
    return rng.uniform(lim[:, 0], lim[:, 1], size=(n, arm.n))


def batched(arm: Arm, q: np.ndarray):
    T = forward(arm, q)
    p, J = point_jacobian(arm, q, MARKER)
    return T, p, J


def per_pose(arm: Arm, q: np.ndarray):
    out_T, out_p, out_J = [], [], []
    for qk in q:
        T = forward(arm, qk)
        p, J = point_jacobian(arm, qk, MARKER)
        out_T.append(T[0])
        out_p.append(p[0])
        out_J.append(J[0])
    return np.stack(out_T), np.stack(out_p), np.stack(out_J)


def best_time(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=10000,
                    help="poses for the batched vs per-pose comparison (default 10000)")
    ap.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)),
                    help="comma-separated increasing batch sizes for the scaling test "
                         f"(default {','.join(map(str, DEFAULT_SIZES))})")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many runs (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="random poses' seed (default 0)")
    args = ap.parse_args(argv)
    try:
        args.sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--sizes must be comma-separated integers, got {args.sizes!r}")
    if args.poses < 1 or args.repeats < 1 or not args.sizes or min(args.sizes) < 1:
        ap.error("--poses, --repeats and every size must be positive")
    if any(b <= a for a, b in zip(args.sizes, args.sizes[1:])):
        ap.error(f"--sizes must increase, got {','.join(map(str, args.sizes))}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    rng = np.random.default_rng(args.seed)
    arm = iiwa_arm()
    print(f"arm: {arm.name} ({arm.n} joints, {arm.n_params} parameters); "
          f"forward + point_jacobian; best of {args.repeats}")

    q = random_poses(arm, args.poses, rng)
    res_b, res_l = batched(arm, q), per_pose(arm, q)
    diff = max(float(np.max(np.abs(b - l))) for b, l in zip(res_b, res_l))
    if diff > 1e-12:
        print(f"error: batched and per-pose results differ by {diff:.3g}", file=sys.stderr)
        return 1
    t_b = best_time(lambda: batched(arm, q), args.repeats)
    t_l = best_time(lambda: per_pose(arm, q), args.repeats)
    print(f"batched   N={args.poses}: {t_b:.4f} s ({1e6 * t_b / args.poses:.2f} us/pose)")
    print(f"per-pose  N={args.poses}: {t_l:.4f} s ({1e6 * t_l / args.poses:.2f} us/pose)")
    print(f"ratio per-pose/batched: {t_l / t_b:.1f}x  (max difference {diff:.1e})")

    print("\nscaling of the batched call")
    print(f"{'N':>8} {'time [s]':>10} {'time/N [us]':>12} {'peak [MiB]':>11} {'peak/N [B]':>11}")
    times, peaks = [], []
    for n in args.sizes:
        qn = random_poses(arm, n, rng)
        t = best_time(lambda: batched(arm, qn), args.repeats)
        m = peak_memory(lambda: batched(arm, qn))
        times.append(t)
        peaks.append(m)
        print(f"{n:>8} {t:>10.4f} {1e6 * t / n:>12.2f} {m / 2**20:>11.2f} {m / n:>11.0f}",
              flush=True)
    (t_text, t_ok), (m_text, m_ok) = (growth_text(args.sizes, v) for v in (times, peaks))
    print(f"time:   {t_text}" + ("" if t_ok else " (timing noise reads as growth: run "
                                            "again on a quiet machine)"))
    print(f"memory: {m_text}")
    return 0 if m_ok else 1


if __name__ == "__main__":
    sys.exit(run_script(main))
