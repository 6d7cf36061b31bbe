#!/usr/bin/env python
"""Do designed calibration poses beat random ones? Held-out error at equal K.

For each seed: :func:`probcal.simulate.experiment.simulate` draws the true arm and frames
(ideal profile); ``--candidates`` random configurations are drawn and every selection
(index O1..O5, greedy or exchange; :mod:`probcal.design`) chooses K of them on the nominal
arm, with the marker at the dataset's rough guess. Each chosen set, and ``--random-sets``
random sets of K, is measured with the truth and the stated sensor noise
(:func:`probcal.design.measure_configurations`) ``--repeats`` times, calibrated with
:func:`probcal.calibration.calibrate`, and scored by the RMS marker position error on 200
fresh random poses measured exactly (model error, not noise).

Printed per K and selection: the median held-out RMSE (um) over seeds and noise draws,
its ratio to the random sets' median, and the median of the set's O1..O5 (same scaled
Jacobian for every set).

    python scripts/design_study.py [--arm sarcos5] [--poses 15,30] [--seeds 6]
                                   [--candidates 1000] [--random-sets 3] [--repeats 2]
                                   [--selections O1:greedy,O1:exchange,O3:greedy,...]

Exit status 0, or 1 when the first selection does not beat random at every K.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from probcal.analysis.metrics import error_summary, heldout_errors
from probcal.analysis.observability import INDICES
from probcal.arms import resolve_arm
from probcal.calibration import calibrate
from probcal.design import (candidate_configurations, design_poses, measure_configurations,
                            with_poses)
from probcal.simulate.experiment import simulate

DEFAULT_SELECTIONS = "O1:exchange,O1:greedy,O2:greedy,O3:greedy,O4:greedy,O5:greedy"


def heldout_rmse(ds, q, held, rng) -> float:
    r = calibrate(with_poses(ds, measure_configurations(ds, q, rng)))
    e = heldout_errors(r.arm, {"trackers": r.trackers, "markers": r.markers}, held)
    return error_summary(e)["position_rmse"]


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arm", default="sarcos5", help="built-in arm or an arm.yaml (default sarcos5)")
    p.add_argument("--poses", default="15,30", help="comma-separated numbers of poses K (default 15,30)")
    p.add_argument("--seeds", type=positive_int, default=6, help="seeds 0..N-1 (default 6)")
    p.add_argument("--candidates", type=positive_int, default=1000,
                   help="random candidate configurations per seed (default 1000)")
    p.add_argument("--random-sets", type=positive_int, default=3,
                   help="random pose sets per seed, the baseline (default 3)")
    p.add_argument("--repeats", type=positive_int, default=2, help="noise draws per designed set (default 2)")
    p.add_argument("--selections", default=DEFAULT_SELECTIONS,
                   help="comma-separated INDEX:METHOD (default: %(default)s)")
    a = p.parse_args(argv)
    try:
        a.poses = [int(k) for k in a.poses.split(",")]
        a.selections = [tuple(s.split(":")) for s in a.selections.split(",")]
    except ValueError:
        p.error("--poses: comma-separated integers; --selections: INDEX:METHOD pairs")
    for sel in a.selections:
        if len(sel) != 2 or sel[0] not in INDICES or sel[1] not in ("greedy", "exchange"):
            p.error(f"--selections: bad entry {':'.join(sel)!r}")
    return a


def positive_int(text: str) -> int:
    """argparse type: an integer of at least 1."""
    from probcal.commands.args import positive_int as check
    return check(text)


def main(argv=None) -> int:
    a = parse_args(argv)
    arm = resolve_arm(a.arm)
    labels = [f"{i} {m}" for i, m in a.selections] + ["random"]
    print(f"{arm.name}: {a.seeds} seeds, {a.candidates} candidates, {a.random_sets} random "
          f"sets, {a.repeats} noise draws per design; held-out RMSE on 200 fresh poses")
    ok = True
    t0 = time.perf_counter()
    for K in a.poses:
        err = {lab: [] for lab in labels}
        idx = {lab: [] for lab in labels}
        for seed in range(a.seeds):
            print(f"design_study: K = {K}, seed {seed + 1} of {a.seeds} ...", file=sys.stderr,
                  flush=True)
            ds = simulate(arm, ["open-loop"], "ideal", seed, poses=K)
            rng = np.random.default_rng(10_000 + seed)
            cand = candidate_configurations(arm, a.candidates, rng)
            held = measure_configurations(ds, candidate_configurations(arm, 200, rng), rng,
                                          noise=False)
            ref = None
            for (index, method), lab in zip(a.selections, labels):
                d = design_poses(arm, K, cand, index=index, method=method,
                                 marker2last=ds.frames.markers["m1"], sensors=ds.sensors)
                ref = ref or d
                idx[lab].append(ref.indices_of(d.q))
                err[lab] += [heldout_rmse(ds, d.q, held, rng) for _ in range(a.repeats)]
            for _ in range(a.random_sets):
                q = candidate_configurations(arm, K, rng)
                idx["random"].append(ref.indices_of(q))
                err["random"].append(heldout_rmse(ds, q, held, rng))
        base = float(np.median(err["random"]))
        print(f"\nK = {K}")
        print(f"{'selection':14s}{'RMSE um':>10s}{'/random':>9s}" +
              "".join(f"{k:>10s}" for k in INDICES))
        for lab in labels:
            med = float(np.median(err[lab]))
            o = {k: float(np.median([v[k] for v in idx[lab]])) for k in INDICES}
            print(f"{lab:14s}{med * 1e6:10.1f}{med / base:9.2f}" +
                  "".join(f"{o[k]:10.3g}" for k in INDICES))
        ok &= float(np.median(err[labels[0]])) < base
    print(f"\n{time.perf_counter() - t0:.0f} s; {labels[0]} "
          f"{'beats' if ok else 'does NOT beat'} random at every K")
    return 0 if ok else 1


if __name__ == "__main__":
    from benchtools import run_script
    sys.exit(run_script(main))
