#!/usr/bin/env python
"""Sensor trade study: how calibration accuracy (psi_l, psi_a) follows the sensors.

The seed paper remarks that accuracy tracked the price of the tracker. Here, on the
ideal profile (Gaussian noise of exactly the stated sigmas), three quantities are swept
one at a time from the ideal defaults (tracker 0.1 mm, F/T 0.5 N / 0.05 N m, 250 poses):

- tracker: the position sigma of the tracker used by open loop and CPA (mm);
- ft: the F/T sensor's force and moment sigmas, as a multiple of the defaults (JMM);
- poses: the number of open-loop poses.

At each point and seed every method set the quantity affects is calibrated (open loop,
CPA, JMM alone, and all three fused) and psi_l (mm), psi_a (deg) are computed over the
identifiable parameters (:mod:`probcal.analysis.metrics`); a set the quantity does not
affect sees exactly the same data as at the defaults (the simulator's streams are
independent), so it is shown at its default value (dashed). The Cramer-Rao bound at the
truth (:mod:`probcal.analysis.cramer_rao`, on each seed's noise-free twin) gives the
predicted psi, sqrt(mean CRB variance), on a finer grid (dotted). Both are the RMS over
seeds, so that under an efficient estimator the two agree in expectation.

Writes into --out: trade_study.csv (one row per sweep, value, seed and method set),
trade_summary.csv (RMS and mean over seeds), trade_tracker.png, trade_ft.png,
trade_poses.png.

    python scripts/trade_study.py [--arm sarcos5] [--seeds 8] [--out out/trade_study]
        [--workers N] [--crb-points 9] [--quick]
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")      # tiny LAPACK calls: threads only add contention

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

METHODS = ("open-loop", "cpa", "jmm")
FUSED = "+".join(METHODS)
#: sweep -> (axis label, Monte Carlo values, quick values, methods it affects)
SWEEPS = {
    "tracker": ("tracker position sigma (mm)", [0.01, 0.05, 0.15, 0.5, 2.5], [0.05, 0.5],
                ("open-loop", "cpa")),
    "ft": ("F/T sensor sigma (x 0.5 N, 0.05 N m)", [0.1, 0.3, 1.0, 3.0, 10.0], [0.3, 3.0],
           ("jmm",)),
    "poses": ("open-loop poses", [25, 50, 100, 250, 500, 1000], [25, 50], ("open-loop",)),
}
DEFAULTS = {"tracker": 0.1, "ft": 1.0}


def point_options(sweep: str, value: float, base_poses: int) -> dict:
    """simulate() options of one point of a sweep (ideal profile, SI sigmas)."""
    from probcal.simulate.profiles import IDEAL_SIGMAS
    if sweep == "baseline":
        return {"poses": base_poses}
    if sweep == "tracker":
        s = float(value) * 1e-3
        return {"poses": base_poses, "sigmas": {"poses": {"position_sigma": s},
                                                "circles": {"position_sigma": s}}}
    if sweep == "ft":
        w = IDEAL_SIGMAS["wrenches"]
        return {"poses": base_poses, "sigmas": {"wrenches": {
            "force_sigma": w["force_sigma"] * value, "moment_sigma": w["moment_sigma"] * value}}}
    if sweep == "poses":
        return {"poses": int(value)}
    raise ValueError(f"unknown sweep {sweep!r}")


def method_sets(sweep: str) -> list[list[str]]:
    """The method sets a sweep affects (the baseline: all)."""
    if sweep == "baseline":
        return [[m] for m in METHODS] + [list(METHODS)]
    return [[m] for m in SWEEPS[sweep][3]] + [list(METHODS)]


def task(item: dict, *, arm, base_poses: int) -> list[dict]:
    """One (sweep, value, seed): rows of psi and CRB-predicted psi per affected method
    set; ``item["crb_only"]``: the bound only (no calibration)."""
    import numpy as np

    from probcal.analysis.consistency import trial_scores
    from probcal.analysis.cramer_rao import cramer_rao, noise_free_twin
    from probcal.calibration import calibrate
    from probcal.simulate import simulate

    sweep, value, seed, crb_only = item["sweep"], item["value"], item["seed"], item["crb_only"]
    opts = point_options(sweep, value, base_poses)
    ds = simulate(arm, METHODS, "ideal", seed, **opts)
    twin = noise_free_twin(arm, METHODS, seed, ds.sensors, **opts)
    rows = []
    for ms in method_sets(sweep):
        row = {"sweep": sweep, "value": value, "seed": seed, "methods": "+".join(ms),
               "kind": "crb" if crb_only else "mc", "psi_l": np.nan, "psi_a": np.nan}
        result, failed = None, []
        if not crb_only:
            try:
                result = calibrate(ds, ms)
                s = trial_scores(result.parameters, result.covariance, ds.truth_arm, result.arm)
                row.update(psi_l=s["psi_l"], psi_a=s["psi_a"],
                           nees_per_dof=s["nees"] / s["nees_dof"] if s["nees_dof"] else np.nan)
            except Exception as ex:                              # noqa: BLE001 (a row)
                result = None
                failed.append(f"calibration: {_message(ex)}")
        try:                      # the bound needs no calibration (held mask at the truth)
            crb = cramer_rao(twin, result, ms)
            row.update(crb_psi_l=crb.psi_l(), crb_psi_a=crb.psi_a())
        except Exception as ex:                                  # noqa: BLE001
            failed.append(f"bound: {_message(ex)}")
        row.update(status="error" if failed else "ok", error="; ".join(failed) or None)
        rows.append(row)
    return rows


def _message(ex: BaseException) -> str:
    return " ".join(f"{type(ex).__name__}: {ex}".split())[:300]


def crb_grid(values, integer: bool, points: int) -> list:
    import numpy as np
    if points <= 0:
        return []
    grid = np.geomspace(min(values), max(values), points)
    return sorted({int(round(v)) for v in grid}) if integer else [float(v) for v in grid]


def run_tasks(items, workers, **kw) -> list[dict]:
    from probcal.batch import executor
    rows, t0 = [], time.perf_counter()
    with executor(workers=workers) as ex:
        for done, (i, res) in enumerate(ex.run(task, [([it], [kw]) for it in items]), start=1):
            it = items[i]
            if isinstance(res, BaseException):
                res = [[{**{k: it[k] for k in ("sweep", "value", "seed")},
                         "methods": "+".join(ms), "kind": "crb" if it["crb_only"] else "mc",
                         "status": "error", "error": f"task failed: {res}"}
                        for ms in method_sets(it["sweep"])]]
            rows.extend(res[0])
            bad = sum(r["status"] != "ok" for r in res[0])
            print(f"{it['sweep']}={it['value']:g} seed {it['seed']}"
                  f"{' (bound)' if it['crb_only'] else ''}: {done}/{len(items)} done, "
                  f"{time.perf_counter() - t0:.1f} s{f', {bad} error(s)' if bad else ''}",
                  file=sys.stderr, flush=True)
    return rows


def summarize(df):
    """RMS and mean over seeds per (sweep, value, kind, methods)."""
    import numpy as np
    ok = df.copy()           # failed calibrations have NaN psi (their bound is kept)
    for c in ("psi_l", "psi_a", "crb_psi_l", "crb_psi_a"):
        if c not in ok.columns:
            ok[c] = np.nan
    keys = ["sweep", "value", "kind", "methods"]

    def rms(x):
        x = x.to_numpy(dtype=float)
        x = x[np.isfinite(x)]
        return float(np.sqrt(np.mean(x ** 2))) if len(x) else np.nan

    g = ok.groupby(keys, sort=True)
    out = g.agg(calibrated=("psi_l", "count"), psi_l_mean=("psi_l", "mean"),
                psi_a_mean=("psi_a", "mean"), crb_psi_l_mean=("crb_psi_l", "mean"),
                crb_psi_a_mean=("crb_psi_a", "mean")).reset_index()
    for c in ("psi_l", "psi_a", "crb_psi_l", "crb_psi_a"):
        out[f"{c}_rms"] = g[c].apply(rms).to_numpy()
    return out


COLORS = {"open-loop": "C0", "cpa": "C1", "jmm": "C2", FUSED: "C3"}


def plot(summary, out: Path, base_poses: int = 250) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from probcal.plots import save_png_atomic

    files = []
    base = summary[(summary["sweep"] == "baseline") & (summary["kind"] == "mc")]
    for sweep, (label, _, _, affects) in SWEEPS.items():
        s = summary[summary["sweep"] == sweep]
        if s.empty:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        lo, hi = s["value"].min(), s["value"].max()
        for ax, q, unit in zip(axes, ("psi_l", "psi_a"), ("mm", "deg")):
            for ms, color in COLORS.items():
                mc = s[(s["kind"] == "mc") & (s["methods"] == ms)].sort_values("value")
                if not mc.empty:
                    ax.plot(mc["value"], mc[f"{q}_rms"], "o-", color=color, label=ms)
                    crb = s[(s["methods"] == ms)].sort_values("value")
                    crb = crb.groupby("value")[f"crb_{q}_rms"].mean()
                    ax.plot(crb.index, crb.to_numpy(), ":", color=color, lw=1.2)
                else:
                    b = base[base["methods"] == ms]
                    if not b.empty:
                        ax.plot([lo, hi], [b[f"{q}_rms"].iloc[0]] * 2, "--", color=color,
                                lw=1, label=f"{ms} (unaffected)")
            if sweep in DEFAULTS or sweep == "poses":
                ax.axvline(DEFAULTS.get(sweep, base_poses), color="0.6", lw=0.8)
            ax.set_xscale("log")
            ax.set_yscale("log")
            _plain_log_ticks(ax, sorted(s["value"].unique()))
            ax.set_xlabel(label)
            ax.set_ylabel(f"{q} ({unit}), RMS over seeds")
            ax.grid(True, which="both", alpha=0.3)
        axes[0].plot([], [], "k:", label="Cramer-Rao prediction")
        axes[0].legend(fontsize=7)
        fig.suptitle(f"trade study: {sweep} (affects {', '.join(affects)} and fused)",
                     fontsize=10)
        fig.tight_layout()
        files.append(out / f"trade_{sweep}.png")
        save_png_atomic(fig, files[-1], dpi=120)
    return files


def _plain_log_ticks(ax, xvalues) -> None:
    """Log axes labelled as plain numbers: x at the sweep's values (at most 8 labelled), y at
    1, 2, 5 of each decade when it spans two decades or less, else the decades."""
    from matplotlib.ticker import FixedLocator, FormatStrFormatter, LogLocator, NullFormatter
    step = max(1, -(-len(xvalues) // 8))
    ax.xaxis.set_major_locator(FixedLocator(xvalues[::step]))
    ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    lo, hi = ax.get_ylim()
    ax.yaxis.set_minor_formatter(NullFormatter())
    if lo > 0 and hi / lo <= 100.0:
        ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.tick_params(labelsize=8)


def positive_int(text: str) -> int:
    """argparse type: an integer of at least 1."""
    from probcal.commands.args import positive_int as check
    return check(text)


def nonnegative_int(text: str) -> int:
    """argparse type: an integer of at least 0."""
    from probcal.commands.args import nonnegative_int as check
    return check(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arm", default="sarcos5",
                    help="built-in arm or an arm.yaml (default sarcos5)")
    ap.add_argument("--seeds", type=positive_int, default=8,
                    help="seeds 0..N-1 per point (default 8)")
    ap.add_argument("--poses", type=positive_int, default=250,
                    help="open-loop poses away from the poses sweep (default 250)")
    ap.add_argument("--crb-points", type=nonnegative_int, default=9,
                    help="points of the finer Cramer-Rao grid per sweep (default 9; 0: none)")
    ap.add_argument("--out", type=Path, default=Path("out/trade_study"),
                    help="the tables and the figure (default out/trade_study)")
    ap.add_argument("--workers", type=int, default=None,
                    help="Dask worker processes (default: one per CPU; 0: this process)")
    ap.add_argument("--quick", action="store_true",
                    help="two values per sweep, one seed, 50 poses, no finer grid (smoke test)")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be at least 1")

    import pandas as pd

    from probcal.arms import resolve_arm
    from probcal.errors import ProbcalError

    seeds = [0] if args.quick else list(range(args.seeds))
    base_poses = 50 if args.quick else args.poses
    crb_points = 0 if args.quick else args.crb_points
    items = [{"sweep": "baseline", "value": 0.0, "seed": s, "crb_only": False} for s in seeds]
    for sweep, (_, values, quick, _) in SWEEPS.items():
        mc = quick if args.quick else values
        items += [{"sweep": sweep, "value": v, "seed": s, "crb_only": False}
                  for v in mc for s in seeds]
        grid = [v for v in crb_grid(mc, sweep == "poses", crb_points) if v not in mc]
        items += [{"sweep": sweep, "value": v, "seed": s, "crb_only": True}
                  for v in grid for s in seeds]
    try:
        arm = resolve_arm(args.arm)
        args.out.mkdir(parents=True, exist_ok=True)
        rows = run_tasks(items, args.workers, arm=arm, base_poses=base_poses)
    except ProbcalError as e:
        print(f"trade_study: error: {e}", file=sys.stderr)
        return 2
    df = pd.DataFrame(rows)
    df.to_csv(args.out / "trade_study.csv", index=False)
    summary = summarize(df)
    summary.to_csv(args.out / "trade_summary.csv", index=False)
    errors = int((df["status"] != "ok").sum())
    with pd.option_context("display.width", 200, "display.max_rows", 500,
                           "display.float_format", "{:.3g}".format):
        print(f"arm {arm.name}, ideal profile, seeds {seeds[0]}..{seeds[-1]}, "
              f"{base_poses} poses away from the poses sweep; psi_l mm, psi_a deg, RMS over "
              f"seeds; {errors} row(s) with errors")
        mc = summary[summary["kind"] == "mc"]
        print(mc[["sweep", "value", "methods", "calibrated", "psi_l_rms", "crb_psi_l_rms",
                  "psi_a_rms", "crb_psi_a_rms"]].to_string(index=False))
    if summary.empty:
        print("trade_study: every calibration failed; see trade_study.csv", file=sys.stderr)
        return 1
    files = plot(summary, args.out, base_poses)
    print("wrote " + ", ".join(str(f) for f in [args.out / "trade_study.csv",
                                                 args.out / "trade_summary.csv", *files]))
    return 0


if __name__ == "__main__":
    from benchtools import run_script
    sys.exit(run_script(main))
