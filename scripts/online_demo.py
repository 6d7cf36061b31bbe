#!/usr/bin/env python
"""Online calibration demo: ISAM2 and the EKF as poses stream in, against batch.

Simulates an open-loop experiment (:func:`probcal.simulate.experiment.simulate`, ideal
profile), streams its poses in chunks through :class:`probcal.online.ISAM2Calibrator` and
:class:`probcal.online.EKFCalibrator`, and plots each identifiable DH parameter's error
against the truth (mm or deg) with its 2-sigma band versus the number of poses, the batch
answer (:func:`probcal.calibration.calibrate` on all poses) as a dashed line. The last
panel streams a second experiment in which ``--change-joint``'s offset moves by
``--change-deg`` at pose ``--change-at`` and plots each chunk's NIS against the chi-square
99.9 % threshold.

    python scripts/online_demo.py [--arm sarcos5] [--poses 300] [--chunk 10] [--seed 0]
                                  [--change-joint j3] [--change-deg 0.5] [--change-at 150]
                                  [--out online.png]

Prints the final agreement with batch (max |online - batch| / batch std, std ratios) and
the first flagged chunk. Exit status 0.
"""
from __future__ import annotations

import argparse
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from probcal.arms import resolve_arm  # noqa: E402
from probcal.calibration import calibrate  # noqa: E402
from probcal.design import (candidate_configurations, measure_configurations,  # noqa: E402
                            with_poses)
from probcal.online import run_online  # noqa: E402
from probcal.plots import save_png_atomic  # noqa: E402
from probcal.simulate.experiment import simulate  # noqa: E402
from probcal.commands.args import positive_int  # noqa: E402

COLORS = {"isam2": "tab:blue", "ekf": "tab:orange"}
STYLE = {"isam2": {"lw": 2.0, "ls": "-"}, "ekf": {"lw": 1.0, "ls": "--"}}


def agreement(online, batch) -> tuple[float, float, float]:
    p, _ = online.estimate()
    p = p.set_index("name")
    b = batch.parameters.set_index("name")
    names = list(batch.covariance.index)
    z = (p.loc[names, "estimate"] - b.loc[names, "estimate"]) / b.loc[names, "std"]
    r = p.loc[names, "std"] / b.loc[names, "std"]
    return float(z.abs().max()), float(r.min()), float(r.max())


def changed_stream(arm, a):
    ds = simulate(arm, ["open-loop"], "ideal", a.seed + 1, poses=10)
    rng = np.random.default_rng(a.seed)
    q = candidate_configurations(arm, a.poses, rng)
    params = ds.truth_arm.params.copy()
    params[ds.truth_arm.param_names.index(f"{a.change_joint}.theta_offset")] += \
        np.deg2rad(a.change_deg)
    before = measure_configurations(ds, q[:a.change_at], rng)
    after = measure_configurations(ds, q[a.change_at:], rng,
                                   arm=ds.truth_arm.with_params(params))
    after["pose"] += a.change_at
    return with_poses(ds, pd.concat([before, after], ignore_index=True))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arm", default="sarcos5", help="built-in arm or an arm.yaml (default sarcos5)")
    p.add_argument("--poses", type=positive_int, default=300,
                   help="open-loop poses streamed (default 300)")
    p.add_argument("--chunk", type=positive_int, default=10, help="poses per update (default 10)")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument("--change-joint", default="j3",
                   help="joint whose offset moves in the second stream (default j3)")
    p.add_argument("--change-deg", type=float, default=0.5,
                   help="how far it moves, deg (default 0.5)")
    p.add_argument("--change-at", type=int, default=150,
                   help="the pose at which it moves (default 150)")
    p.add_argument("--out", default="online.png", help="the figure (default online.png)")
    a = p.parse_args(argv)
    arm = resolve_arm(a.arm)

    ds = simulate(arm, ["open-loop"], "ideal", a.seed, poses=a.poses)
    batch = calibrate(ds)
    runs = {m: run_online(ds, m, chunk=a.chunk) for m in ("isam2", "ekf")}
    for m, o in runs.items():
        z, lo, hi = agreement(o, batch)
        print(f"{m:6s} final vs batch: max |difference| {z:.3g} batch std, "
              f"std ratio {lo:.4f}..{hi:.4f}")

    truth = dict(zip(ds.truth_arm.param_names, ds.truth_arm.params))
    kinds = dict(zip(arm.param_names, arm.param_kinds))
    bp = batch.parameters.set_index("name")
    names = [n for n in batch.covariance.index if n in truth]
    ncol = 4
    nrow = -(-(len(names) + 1) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.0 * ncol, 2.6 * nrow), squeeze=False)
    for ax, name in zip(axes.flat, names):
        s = 1e3 if kinds[name] == "length" else 180.0 / np.pi
        unit = "mm" if kinds[name] == "length" else "deg"
        for m, o in runs.items():
            h = o.history
            h = h[h["name"] == name]
            e = (h["estimate"] - truth[name]) * s
            ax.plot(h["n_poses"], e, color=COLORS[m], label=m, **STYLE[m])
            ax.fill_between(h["n_poses"], e - 2 * h["std"] * s, e + 2 * h["std"] * s,
                            color=COLORS[m], alpha=0.2, lw=0)
        ax.axhline((bp.loc[name, "estimate"] - truth[name]) * s, color="k", ls="--", lw=0.8,
                   label="batch")
        ax.axhline(0.0, color="0.6", lw=0.5)
        ax.set_title(f"{name} error ({unit})", fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=7)

    stream = changed_stream(arm, a)
    ax = axes.flat[len(names)]
    for m in ("isam2", "ekf"):
        st = run_online(stream, m, chunk=a.chunk).steps
        ax.semilogy(st["n_poses"], st["nis"] / st["threshold"], marker="o", ms=3,
                    color=COLORS[m], label=m, **STYLE[m])
        first = st.loc[st["flagged"], "n_poses"]
        print(f"{m:6s} change of {a.change_joint}.theta_offset by {a.change_deg} deg at pose "
              f"{a.change_at}: first flagged after {first.min() if len(first) else 'never'} "
              f"poses ({int(st['flagged'].sum())} chunks flagged)")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axvline(a.change_at, color="r", lw=0.8, ls=":")
    ax.set_title(f"NIS / chi2 99.9% ({a.change_joint} offset +{a.change_deg} deg)", fontsize=9)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7)
    for ax in axes.flat[len(names) + 1:]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("poses", fontsize=8)
    fig.suptitle(f"{arm.name}: online calibration, estimate - truth with 2-sigma bands",
                 fontsize=11)
    fig.tight_layout()
    save_png_atomic(fig, a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    from benchtools import run_script
    sys.exit(run_script(main))
