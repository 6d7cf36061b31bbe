#!/usr/bin/env python
"""Cost per update of online ISAM2 calibration over a long stream, folded against unfolded.

Streams one simulated open-loop experiment (ideal profile) through
:class:`probcal.online.ISAM2Calibrator` twice in this process, side by side: with the
default ``window`` (chunks older than it folded into one linear prior) and with
``window=None`` (every chunk kept nonlinear, the baseline). Prints the CPU time per update
over the first and the last 10 % of the updates, their ratio (flat is about 1), the total
time of each and their ratio, and how far the final estimates are apart in batch standard
deviations (finish() puts the folded chunks back, so they should agree).

    python scripts/bench_online.py [--arm sarcos5] [--poses 3000] [--chunk 10] [--seed 0]

Exit status 0 when the folded run's last updates cost at most 1.5 times its first and the
final estimates agree to 1e-3 std; 1 otherwise. No absolute time is asserted anywhere.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from probcal.arms import resolve_arm
from probcal.calibration import calibrate
from probcal.online import ISAM2Calibrator, chunks
from probcal.simulate.experiment import simulate
from probcal.commands.args import positive_int


def stream(dataset, size: int, **options) -> tuple[list[float], float, object]:
    """CPU seconds of every update after the warm-up, the total (finish included) and the
    finished calibrator."""
    est = ISAM2Calibrator(dataset, **options)
    times = []
    t0 = time.process_time()
    for c in chunks(dataset.poses, size):
        t = time.process_time()
        est.update(c)
        if est.ready_:
            times.append(time.process_time() - t)
    est.finish()
    return times, time.process_time() - t0, est


def ends(times: list[float]) -> tuple[float, float]:
    """Mean of the first and of the last 10 % of ``times`` (at least one each)."""
    k = max(1, len(times) // 10)
    return float(np.mean(times[:k])), float(np.mean(times[-k:]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arm", default="sarcos5", help="built-in arm or an arm.yaml (default sarcos5)")
    ap.add_argument("--poses", type=positive_int, default=3000,
                    help="open-loop poses streamed (default 3000)")
    ap.add_argument("--chunk", type=positive_int, default=10,
                    help="poses per update (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    args = ap.parse_args(argv)
    if args.poses < 10 * args.chunk:
        ap.error("--poses must be at least 10 chunks")
    ds = simulate(resolve_arm(args.arm), ["open-loop"], "ideal", args.seed, poses=args.poses)
    print(f"{args.arm}: {args.poses} poses in chunks of {args.chunk}, seed {args.seed}")
    runs = {}
    for label, options in (("folded (window 10)", {}), ("unfolded (window None)",
                                                         {"window": None})):
        times, total, est = stream(ds, args.chunk, **options)
        first, last = ends(times)
        runs[label] = (first, last, total, est)
        print(f"  {label:<24} per update {1e3 * first:7.2f} ms first 10 %, {1e3 * last:7.2f} "
              f"ms last 10 % (x{last / first:.2f}); total {total:6.2f} s", flush=True)
    (f1, l1, t1, a), (f0, l0, t0, b) = runs.values()
    batch = calibrate(ds)
    std = batch.parameters.set_index("name")["std"]
    names = list(batch.covariance.index)
    ea, eb = (e.estimate()[0].set_index("name")["estimate"] for e in (a, b))
    z = float(((ea[names] - eb[names]) / std[names]).abs().max())
    print(f"ratio unfolded/folded: last updates x{l0 / l1:.2f}, total x{t0 / t1:.2f}")
    print(f"final estimates apart: {z:.2g} batch std (max over {len(names)} parameters)")
    flat = l1 / f1 <= 1.5
    print(f"folded cost per update: {'flat' if flat else 'GROWS'} (last/first {l1 / f1:.2f})")
    return 0 if flat and z < 1e-3 else 1


if __name__ == "__main__":
    from benchtools import run_script
    sys.exit(run_script(main))
