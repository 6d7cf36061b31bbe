#!/usr/bin/env python
"""Monte Carlo speed-up of ``probcal batch simulate`` on Dask: 2 workers against 1.

Each trial simulates an open-loop experiment (default: sarcos5, 100 poses, ideal
profile), calibrates it and scores it against its truth. For each worker count the
script starts a LocalCluster (processes, one thread each) and imports probcal on every
worker (start-up is not timed), then times
``probcal.batch.batch_simulate(..., scheduler=<that cluster>)`` end to end: task
submission, the trials, and the client appending every row to summary.csv. With
``--repeats R`` the worker counts take turns R times and the best time of each is kept
(other load on the machine then hits every count alike). It prints the time per worker
count, the speed-up against the first count, and checks that every count produced the
same rows (parallelism must not change results).

    python scripts/mc_speedup.py [--trials 1000] [--workers 1,2] [--repeats 1]
                                 [--arm sarcos5] [--poses 100]
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path


def _warm():
    import probcal.analysis.consistency  # noqa: F401
    import probcal.batch  # noqa: F401
    import probcal.calibration  # noqa: F401
    import probcal.simulate  # noqa: F401  (imported for its cost)
    return os.getpid()


def _counts(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of integers, "
                                         f"got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"worker counts must be >= 1, got {text!r}")
    return values


def positive_int(text: str) -> int:
    """argparse type: an integer of at least 1."""
    from probcal.commands.args import positive_int as check
    return check(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=positive_int, default=1000,
                    help="Monte Carlo trials (default 1000)")
    ap.add_argument("--workers", type=_counts, default=[1, 2], help="worker counts to compare, e.g. 1,2 (default 1,2)")
    ap.add_argument("--arm", default="sarcos5", help="built-in arm or an arm.yaml (default sarcos5)")
    ap.add_argument("--methods", default="open-loop", help="comma-separated (default open-loop)")
    ap.add_argument("--poses", type=positive_int, default=100,
                    help="open-loop poses per trial (default 100)")
    ap.add_argument("--chunk", type=positive_int, default=None,
                    help="trials per task (default: auto)")
    ap.add_argument("--repeats", type=positive_int, default=1,
                    help="runs per worker count, interleaved; the best is reported "
                         "(default 1)")
    ap.add_argument("--out", help="keep the batch folders here (default: a temporary folder)")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.repeats < 1:
        ap.error("--trials and --repeats must be at least 1")

    from dask.distributed import Client, LocalCluster

    from probcal.arms import resolve_arm
    from probcal.batch import batch_simulate, read_summary

    # LocalCluster(silence_logs=...) restores the log level when it closes, before its
    # scheduler does: quiet the distributed loggers for the whole script instead
    logging.getLogger("distributed").setLevel(logging.ERROR)
    arm = resolve_arm(args.arm)
    tmp = None
    root = Path(args.out) if args.out else Path(tmp := tempfile.mkdtemp(prefix="mc_speedup-"))
    print(f"mc_speedup: {args.trials} trials of {arm.name} {args.methods}, {args.poses} poses, "
          f"ideal profile; {os.cpu_count()} CPUs")
    clusters = {}
    try:
        for n in args.workers:
            t0 = time.perf_counter()
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", silence_logs=logging.ERROR)
            client = Client(cluster)
            client.run(_warm)
            clusters[n] = (cluster, client)
            print(f"  {n}-worker cluster started and warmed in {time.perf_counter() - t0:.1f} s "
                  f"(not timed)")
        times = {n: [] for n in args.workers}
        summaries = {}
        for r in range(args.repeats):                  # interleaved: load drifts hit both
            for n in args.workers:
                out = root / f"workers-{n}" / f"run-{r}"
                print(f"  run {r + 1} of {args.repeats}, {n} worker{'s' * (n != 1)}: "
                      f"{args.trials} trials ...", file=sys.stderr, flush=True)
                report = batch_simulate(arm, args.methods, out, seeds=range(args.trials),
                                        simulate_options={"poses": args.poses},
                                        scheduler=clusters[n][0].scheduler_address,
                                        chunk=args.chunk, progress=False)
                if report.skipped:
                    print(f"  note: {report.skipped} trials were already in {out}; "
                          f"use a fresh --out")
                times[n].append(report.seconds)
                summaries[n] = read_summary(out).sort_values("seed").reset_index(drop=True)
    finally:
        for cluster, client in clusters.values():
            client.close()
            cluster.close()
        if tmp and (sys.exc_info()[0] is not None):       # failed: the folder goes too
            import shutil
            shutil.rmtree(tmp, ignore_errors=True)
    for n in args.workers:
        best = min(times[n])
        ok = int((summaries[n]["status"] == "ok").sum())
        runs = ", ".join(f"{t:.2f}" for t in times[n])
        print(f"workers {n}: {best:8.2f} s  ({args.trials / best:7.1f} trials/s, {ok} ok; "
              f"best of {len(times[n])}: {runs} s)")
    times = {n: min(v) for n, v in times.items()}
    base = args.workers[0]
    for n in args.workers[1:]:
        print(f"speed-up {n} workers vs {base}: {times[base] / times[n]:.2f}x")
    ref = summaries[base]
    same = True
    for n in args.workers[1:]:
        other = summaries[n]
        for c in ("seed", "status", "chi2", "nees"):
            a, b = ref[c], other[c]
            if not (a.equals(b) or ((a - b).abs().max() <= 1e-9 * (1 + a.abs().max())
                                    if a.dtype.kind == "f" else False)):
                same = False
                print(f"  rows differ between {base} and {n} workers in column {c}")
    print(f"identical results across worker counts: {'yes' if same else 'NO'}")
    if tmp:
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
    return 0 if same else 1


if __name__ == "__main__":
    from benchtools import run_script
    sys.exit(run_script(main))
