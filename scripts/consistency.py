#!/usr/bin/env python
"""Is the reported covariance right? A Monte Carlo over seeds of the ideal profile.

For each seed: simulate every method on the arm (ideal profile: Gaussian noise of exactly
the stated sigmas), calibrate each method alone and all of them fused, and score each
calibration against its truth (:mod:`probcal.analysis.consistency`) and against the
Cramer-Rao bound at the truth (:mod:`probcal.analysis.cramer_rao`, linearized on the
seed's noise-free twin). Over the seeds, per method set:

- NEES: sum of ``e^T C^-1 e`` over the summed dof (1 when consistent) and its chi-square
  95 % and 99 % intervals; the same with the CRB in place of C (1 when the estimator
  attains the bound);
- coverage of the 1- and 2-sigma intervals per parameter (expected 68.3 % / 95.4 %);
- per parameter: RMS reported std / RMS error over seeds (reported/empirical) with its
  95 % interval under consistency, and RMS reported std / RMS CRB std (reported/CRB).

Writes into --out: rows.csv (one row per seed and method set), consistency.csv,
parameters.csv, and nees.png, coverage.png, std_ratios.png. Prints the tables.

    python scripts/consistency.py [--seeds 100] [--arm sarcos5] [--methods open-loop,cpa,jmm]
        [--poses 250] [--out out/consistency] [--workers N]

``--seeds N`` runs seeds 0..N-1; ``A:B`` or ``a,b,c`` pick them. ``--workers 0`` runs in this
process; otherwise a Dask LocalCluster (probcal.batch.executor), one process per CPU.
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")      # tiny LAPACK calls: threads only add contention

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

SIGMA_LEVELS = (0.95, 0.99)


def trial(seed: int, *, arm, methods: list[str], method_sets: list[list[str]],
          poses: int) -> list[dict]:
    """One seed: a row per method set (status ok, or error with a one-line message)."""
    import numpy as np

    from probcal.analysis.consistency import dh_errors, trial_scores
    from probcal.analysis.cramer_rao import cramer_rao, noise_free_twin
    from probcal.calibration import calibrate
    from probcal.simulate import simulate

    t0 = time.perf_counter()
    ds = simulate(arm, methods, "ideal", seed, poses=poses)
    twin = noise_free_twin(arm, methods, seed, ds.sensors, poses=poses)
    rows = []
    for ms in method_sets:
        row = {"seed": int(seed), "methods": "+".join(ms)}
        try:
            result = calibrate(ds, ms)
            row.update(chi2=result.fit["chi2"], dof=result.fit["dof"])
            row.update(trial_scores(result.parameters, result.covariance, ds.truth_arm,
                                    result.arm))
            crb = cramer_rao(twin, result)
            err = dh_errors(result.parameters, result.covariance, ds.truth_arm)
            if list(err["name"]) != list(crb.covariance.index):
                raise ValueError("the bound and the result cover other parameters")
            e = err["error"].to_numpy()
            row["nees_crb"] = float(e @ np.linalg.solve(crb.covariance.to_numpy(), e))
            std = crb.std
            for n in arm.param_names:
                row[f"crb.{n}"] = float(std.get(n, np.nan))
            row.update(crb_psi_l=crb.psi_l(), crb_psi_a=crb.psi_a(), status="ok")
        except Exception as ex:                                  # noqa: BLE001 (a row)
            row.update(status="error", error=" ".join(f"{type(ex).__name__}: {ex}".split()))
        rows.append(row)
    for r in rows:
        r["seconds"] = time.perf_counter() - t0
    return rows


def parse_seed_arg(text: str) -> list[int]:
    from probcal.batch import parse_seeds
    if text.strip().isdigit():
        n = int(text)
        if n < 1:
            raise argparse.ArgumentTypeError("--seeds must be at least 1")
        return list(range(n))
    return parse_seeds(text)


def run_trials(seeds, workers, **kw) -> list[dict]:
    """Every seed's rows, on probcal.batch's executor, a progress line per seed."""
    from probcal.batch import executor
    rows, t0 = [], time.perf_counter()
    chunks = [([s], [kw]) for s in seeds]
    with executor(workers=workers) as ex:
        for done, (i, res) in enumerate(ex.run(trial, chunks), start=1):
            if isinstance(res, BaseException):
                res = [[{"seed": seeds[i], "methods": "+".join(ms), "status": "error",
                         "error": f"task failed: {res}"} for ms in kw["method_sets"]]]
            seed_rows = res[0]
            rows.extend(seed_rows)
            bad = sum(r["status"] != "ok" for r in seed_rows)
            nees = " ".join(f"{r['methods']}={r['nees'] / r['nees_dof']:.2f}"
                            for r in seed_rows if r["status"] == "ok" and r["nees_dof"])
            print(f"seed {seeds[i]}: {done}/{len(seeds)} done, {time.perf_counter() - t0:.1f} s"
                  f"{f', {bad} error(s)' if bad else ''}; NEES/dof {nees}",
                  file=sys.stderr, flush=True)
    return rows


def summarize(rows, arm):
    """consistency table (per method set) and parameter table (per set and parameter)."""
    import numpy as np
    import pandas as pd
    from scipy import stats

    from probcal.analysis.consistency import consistency_table, nees_interval, \
        parameter_coverage

    df = pd.DataFrame(rows)
    ok = df[df["status"] == "ok"]
    table = consistency_table(df, level=SIGMA_LEVELS[0])
    extra = []
    for methods, g in ok.groupby("methods", sort=True):
        d = g["nees_dof"].to_numpy(dtype=int)
        D = int(d.sum())
        row = {"methods": methods}
        for level in SIGMA_LEVELS:
            lo, hi = nees_interval(d, level)
            row[f"nees_lo_{round(level * 100)}"] = lo / D
            row[f"nees_hi_{round(level * 100)}"] = hi / D
        row["nees_crb_per_dof"] = float(g["nees_crb"].sum() / D)
        row["errors"] = int((df[df["methods"] == methods]["status"] != "ok").sum())
        extra.append(row)
    table = (table.drop(columns=["nees_lo", "nees_hi"])
             .rename(columns={"consistent": "consistent_95"})
             .merge(pd.DataFrame(extra), on="methods"))
    table["consistent_99"] = ((table["nees_lo_99"] <= table["nees_per_dof"])
                              & (table["nees_per_dof"] <= table["nees_hi_99"]))
    order = {m: k for k, m in enumerate(dict.fromkeys(df["methods"]))}     # as run
    table = table.sort_values("methods", key=lambda c: c.map(order), ignore_index=True)
    params = []
    for methods, g in ok.groupby("methods", sort=True):
        cov = parameter_coverage(g)
        cov.insert(0, "methods", methods)
        for k, n in enumerate(cov["name"]):
            e = g[f"err.{n}"].to_numpy(dtype=float)
            s = g[f"std.{n}"].to_numpy(dtype=float)
            c = g[f"crb.{n}"].to_numpy(dtype=float)
            m = np.isfinite(e) & np.isfinite(s) & np.isfinite(c)
            N = int(m.sum())
            if N == 0:
                continue
            rms_std = np.sqrt(np.mean(s[m] ** 2))
            cov.loc[k, "rms_std"] = rms_std
            cov.loc[k, "rms_crb"] = np.sqrt(np.mean(c[m] ** 2))
            cov.loc[k, "reported_over_empirical"] = rms_std / np.sqrt(np.mean(e[m] ** 2))
            cov.loc[k, "ratio_lo"] = np.sqrt(N / stats.chi2.ppf(0.975, N))
            cov.loc[k, "ratio_hi"] = np.sqrt(N / stats.chi2.ppf(0.025, N))
            cov.loc[k, "reported_over_crb"] = rms_std / np.sqrt(np.mean(c[m] ** 2))
        params.append(cov[cov["trials"] > 0])
    params = pd.concat(params, ignore_index=True) if params else pd.DataFrame()
    if not params.empty:
        params = params.sort_values("methods", key=lambda c: c.map(order), kind="stable",
                                    ignore_index=True)
    return df, table, params


def plot(df, table, params, out: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from scipy import stats

    from probcal.analysis.consistency import SIGMA_PROBABILITY
    from probcal.plots import save_png_atomic

    ok = df[df["status"] == "ok"]
    sets = list(table["methods"])
    files = []
    # NEES histograms against the chi-square density
    fig, axes = plt.subplots(1, len(sets), figsize=(3.6 * len(sets), 3.2), squeeze=False)
    for ax, ms in zip(axes[0], sets):
        g = ok[ok["methods"] == ms]
        dof = int(np.median(g["nees_dof"]))
        v = g["nees"].to_numpy(dtype=float)
        x = np.linspace(0, max(stats.chi2.ppf(0.999, dof), v.max() * 1.05), 300)
        ax.hist(v, bins=max(8, int(np.sqrt(len(v)) * 1.5)), density=True, alpha=0.6,
                label=f"NEES ({len(v)} seeds)")
        ax.plot(x, stats.chi2.pdf(x, dof), "k-", label=f"chi-square, {dof} dof")
        ax.set_title(ms, fontsize=9)
        ax.set_xlabel("NEES")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("density")
    fig.tight_layout()
    files.append(out / "nees.png")
    save_png_atomic(fig, files[-1], dpi=120)
    # coverage bars per parameter
    fig, axes = plt.subplots(len(sets), 1, figsize=(9, 2.3 * len(sets)), squeeze=False)
    for ax, ms in zip(axes[:, 0], sets):
        p = params[params["methods"] == ms]
        x = np.arange(len(p))
        ax.bar(x - 0.2, p["coverage_1sigma"], 0.4, label="within 1 sigma")
        ax.bar(x + 0.2, p["coverage_2sigma"], 0.4, label="within 2 sigma")
        for k in (1, 2):
            ax.axhline(SIGMA_PROBABILITY[k], color="k", ls="--", lw=0.8)
        ax.set_xticks(x, p["name"], rotation=60, fontsize=7)
        ax.set_ylim(0, 1.25)
        ax.set_ylabel("coverage")
        ax.set_title(ms, fontsize=9)
    axes[0][0].plot([], [], "k--", lw=0.8, label="expected (68.3 %, 95.4 %)")
    axes[0][0].legend(fontsize=7, loc="upper left", ncol=3)
    fig.tight_layout()
    files.append(out / "coverage.png")
    save_png_atomic(fig, files[-1], dpi=120)
    # std ratios per parameter
    fig, axes = plt.subplots(len(sets), 1, figsize=(9, 2.3 * len(sets)), squeeze=False)
    for ax, ms in zip(axes[:, 0], sets):
        p = params[params["methods"] == ms]
        x = np.arange(len(p))
        ax.fill_between(x, p["ratio_lo"], p["ratio_hi"], color="0.85",
                        label="95 % band (consistent)")
        r = p["reported_over_empirical"].to_numpy(float)
        out_of_band = (r < p["ratio_lo"].to_numpy(float)) | (r > p["ratio_hi"].to_numpy(float))
        ax.plot(x[~out_of_band], r[~out_of_band], "o", color="tab:blue",
                label="reported / empirical")
        if out_of_band.any():
            ax.plot(x[out_of_band], r[out_of_band], "o", color="tab:red",
                    label="... outside the band")
        ax.plot(x, p["reported_over_crb"], "s", mfc="none", color="tab:orange",
                label="reported / CRB")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xticks(x, p["name"], rotation=60, fontsize=7)
        ax.set_ylabel("std ratio")
        ax.set_title(ms, fontsize=9)
        top = max(1.2, float(np.nanmax(p[["ratio_hi", "reported_over_empirical",
                                           "reported_over_crb"]].to_numpy())) + 0.3)  # legend room
        ax.set_ylim(min(0.8, float(np.nanmin(p[["ratio_lo", "reported_over_empirical",
                                                "reported_over_crb"]].to_numpy())) - 0.1), top)
    entries = {}                                   # every panel's entries, once, on top
    for ax in axes[:, 0]:
        for h, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, h)
    axes[0][0].legend(list(entries.values()), list(entries), fontsize=7, loc="upper left",
                      ncol=4)
    fig.tight_layout()
    files.append(out / "std_ratios.png")
    save_png_atomic(fig, files[-1], dpi=120)
    return files


def positive_int(text: str) -> int:
    """argparse type: an integer of at least 1."""
    from probcal.commands.args import positive_int as check
    return check(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=parse_seed_arg, default=list(range(100)),
                    help="N (seeds 0..N-1), A:B or a,b,c (default 100)")
    ap.add_argument("--arm", default="sarcos5",
                    help="built-in arm or an arm.yaml (default sarcos5)")
    ap.add_argument("--methods", default="open-loop,cpa,jmm",
                    help="comma-separated; each alone, and all fused when more than one "
                         "(default open-loop,cpa,jmm)")
    ap.add_argument("--poses", type=positive_int, default=250, help="open-loop poses per seed (default 250)")
    ap.add_argument("--out", type=Path, default=Path("out/consistency"),
                    help="batch folders and the summary (default out/consistency)")
    ap.add_argument("--workers", type=int, default=None,
                    help="Dask worker processes (default: one per CPU; 0: this process)")
    args = ap.parse_args(argv)

    import pandas as pd

    from probcal.arms import resolve_arm
    from probcal.errors import ProbcalError
    from probcal.simulate import parse_methods

    try:
        arm = resolve_arm(args.arm)
        methods = parse_methods(args.methods)
        sets = [[m] for m in methods] + ([methods] if len(methods) > 1 else [])
        args.out.mkdir(parents=True, exist_ok=True)
        rows = run_trials(args.seeds, args.workers, arm=arm, methods=methods,
                          method_sets=sets, poses=args.poses)
    except ProbcalError as e:
        print(f"consistency: error: {e}", file=sys.stderr)
        return 2
    df, table, params = summarize(rows, arm)
    df.to_csv(args.out / "rows.csv", index=False)
    table.to_csv(args.out / "consistency.csv", index=False)
    params.to_csv(args.out / "parameters.csv", index=False)
    with pd.option_context("display.width", 200, "display.max_columns", 30,
                           "display.max_rows", 500, "display.float_format", "{:.3g}".format):
        print(f"arm {arm.name}, ideal profile, {len(args.seeds)} seeds, {args.poses} poses")
        print(table[["methods", "trials", "dof", "nees_per_dof", "nees_lo_95", "nees_hi_95",
                     "nees_lo_99", "nees_hi_99", "consistent_95", "consistent_99",
                     "nees_crb_per_dof",
                     "coverage_1sigma", "coverage_2sigma", "chi2_per_dof", "errors"]]
              .to_string(index=False))
        print()
        if not params.empty:
            print(params[["methods", "name", "trials", "coverage_1sigma", "coverage_2sigma",
                          "rms_error", "rms_std", "rms_crb", "reported_over_empirical",
                          "ratio_lo", "ratio_hi", "reported_over_crb"]].to_string(index=False))
    if table.empty:
        print("consistency: every calibration failed; see rows.csv", file=sys.stderr)
        return 1
    files = plot(df, table, params, args.out)
    print("wrote " + ", ".join(str(f) for f in [args.out / "rows.csv",
                                                 args.out / "consistency.csv",
                                                 args.out / "parameters.csv", *files]))
    return 0


if __name__ == "__main__":
    from benchtools import run_script
    sys.exit(run_script(main))
