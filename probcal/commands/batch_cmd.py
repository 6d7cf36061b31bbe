"""``probcal batch calibrate|simulate``: many calibrations on Dask, resumable (probcal.batch)."""
from __future__ import annotations

import argparse
import sys

from probcal.commands.args import plan, positive_float
from probcal.simulate.profiles import PROFILES

_EPILOG = """\
RESULTS holds summary.csv (one row per dataset or seed, appended as each task finishes),
batch.yaml (the settings) and the result folders. Re-run the same command to resume a
killed run: rows with status ok (and a complete result folder) are skipped, error rows
are retried (unless --keep-errors), a line cut short by the kill is repaired.
Exit status: 0 when every row is ok, 1 when some failed (named on the terminal and in the
summary's error column), 2 for a usage or setup error (nothing run).
"""


def _count(text: str, least: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < least:
        raise argparse.ArgumentTypeError(f"must be at least {least}, got {v}")
    return v


def _workers(text):
    return _count(text, 0)


def _positive(text):
    return _count(text, 1)


def _common(p) -> None:
    p.add_argument("--out", required=True, metavar="RESULTS", help="batch folder (created, or "
                                                                   "resumed when it exists)")
    d = p.add_argument_group("where to run")
    d.add_argument("--workers", type=_workers, metavar="N",
                   help="local Dask worker processes, one thread each (default: one per CPU; "
                        "0: run in this process without Dask)")
    d.add_argument("--scheduler", metavar="ADDRESS",
                   help="use a running Dask scheduler, e.g. tcp://host:8786 (its workers "
                        "must see the same paths)")
    d.add_argument("--chunk", type=_positive, metavar="K",
                   help="items per Dask task (default: calibrate 1, simulate automatic)")
    p.add_argument("--robust", choices=["huber", "cauchy"],
                   help="per-measurement robust kernel against outliers")
    p.add_argument("--robust-k", type=positive_float, help="kernel width in whitened units "
                   "(default 1.345 (huber) / 2.385 (cauchy) times sqrt(measurement "
                   "dimension))")
    p.add_argument("--max-iterations", type=_positive, default=100,
                   help="Levenberg-Marquardt iterations per solve (default 100)")
    p.add_argument("--keep-errors", action="store_true",
                   help="on a re-run, do not retry rows with status error")
    p.add_argument("--quiet", action="store_true", help="no progress line, no summary (failures and warnings "
                   "still go to stderr)")


def register(sub) -> None:
    p = sub.add_parser("batch", help="calibrate many datasets or Monte Carlo seeds on Dask",
                       description="Run many calibrations on Dask with a resumable summary.")
    bs = p.add_subparsers(dest="batch_command", metavar="{calibrate,simulate}")
    bs.required = True

    c = bs.add_parser("calibrate", help="calibrate many dataset folders",
                      description="Calibrate each dataset folder into RESULTS/<folder name> "
                                  "and write RESULTS/summary.csv (fit, and NEES and psi "
                                  "against truth/ when present).",
                      epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("datasets", nargs="+", metavar="DATASET", help="dataset folders (docs/format.md)")
    c.add_argument("--methods", help="comma-separated subset of open-loop,cpa,jmm "
                                     "(default: all present in each dataset)")
    m = c.add_argument_group("modelling choices (as probcal calibrate; each made on every "
                             "dataset's --validation dataset, or by cross-validation over its "
                             "own poses; bare numbers in its units)")
    m.add_argument("--model", choices=["auto", "frames", "offsets", "flange", "full", "prior"],
                   default="full", help="DH parameters to estimate (default full)")
    m.add_argument("--prior", metavar="LENGTH,ANGLE",
                   help="tolerance prior on every DH parameter (e.g. 0.5mm,0.2deg)")
    m.add_argument("--joint-sigma", metavar="SIGMA|auto",
                   help="revolute joint-reading noise (e.g. 0.5mrad), or auto")
    m.add_argument("--deflection", metavar="JOINTS|auto",
                   help="joints whose compliance and backlash to estimate, or auto")
    m.add_argument("--gravity", metavar="X,Y,Z", help="gravity in frame 0 for --deflection")
    m.add_argument("--validation", metavar="PATTERN",
                   help="each dataset's validation dataset, to make the auto choices on "
                        "and to score the fit on (summary validation_rmse): {dataset} is "
                        "the dataset's path, {name} its folder name, e.g. "
                        "'{dataset}-holdout' (default: cross-validation over its poses)")
    m.add_argument("--folds", type=int, help="cross-validation folds (default 5)")
    m.add_argument("--predictive-cv", action="store_true",
                   help="also measure the predictive variance factor by cross-validation")
    _common(c)
    c.set_defaults(func=run_calibrate)

    s = bs.add_parser("simulate", help="Monte Carlo: simulate, calibrate and score many seeds",
                      description="For each seed: simulate a dataset with its truth, calibrate "
                                  "it, score it (NEES, coverage, psi_l, psi_a); one summary "
                                  "row per seed, then the consistency table.",
                      epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--arm", required=True, metavar="NAME|arm.yaml",
                   help="a built-in arm (see 'probcal arms') or an arm.yaml path")
    s.add_argument("--methods", default="open-loop", metavar="LIST",
                   help="comma-separated, any of open-loop, cpa, jmm (default: open-loop)")
    s.add_argument("--profile", default="ideal", choices=tuple(PROFILES),
                   help="devices and noise, as 'probcal simulate --profile' (default: ideal)")
    s.add_argument("--seeds", default="0:100", metavar="A:B",
                   help="seeds A..B-1 (or A:B:STEP, or a,b,c); default 0:100")
    s.add_argument("--poses", type=_positive, metavar="N",
                   help="open loop: poses per trial (default: the simulator's)")
    s.add_argument("--configurations", metavar="CSV",
                   help="open loop: measure these configurations in every trial instead of "
                        "random ones (a 'probcal design' plan, in the arm's units)")
    s.add_argument("--markers", type=_positive, metavar="K", help="markers on the last link")
    s.add_argument("--orientation", action="store_true", help="also measure orientations")
    s.add_argument("--cpa-points", type=_positive, metavar="N", help="CPA points per sweep")
    s.add_argument("--plot", metavar="PNG",
                   help="also write the Monte Carlo figure: normalized errors against N(0,1), "
                        "empirical / reported std per parameter, NEES against chi-square "
                        "(from the whole summary; re-run the same command to redraw)")
    s.add_argument("--keep-results", action="store_true",
                   help="also write each seed's result folder to RESULTS/results/seed-NNNNNN")
    _common(s)
    s.set_defaults(func=run_simulate)


def _calibrate_options(args) -> dict:
    if args.robust_k is not None and args.robust is None:
        from probcal.errors import ProbcalError
        raise ProbcalError(None, "--robust-k sets the robust kernel's width: give --robust "
                                 "too")
    return {k: v for k, v in (("robust", args.robust), ("robust_k", args.robust_k),
                              ("max_iterations", args.max_iterations)) if v is not None}


def _finish(report, args) -> int:
    """The headline on stdout (not with --quiet); failures and warnings on stderr, always."""
    if not args.quiet:
        print(report.headline())
    for line in report.problems():
        print(line, file=sys.stderr)
    return 0 if report.failed == 0 else 1


def run_calibrate(args) -> int:
    from probcal.batch import batch_calibrate
    from probcal.graph import method_names
    methods = method_names(args.methods) if args.methods else None
    _calibrate_options(args)                      # checked as for batch simulate
    choices = {"model": args.model, "prior": args.prior, "joint_sigma": args.joint_sigma,
               "deflection": args.deflection, "gravity": args.gravity, "folds": args.folds,
               "predictive_cv": args.predictive_cv}
    report = batch_calibrate(args.datasets, args.out, methods=methods, robust=args.robust,
                             robust_k=args.robust_k, max_iterations=args.max_iterations,
                             choices=choices, validation=args.validation,
                             scheduler=args.scheduler, workers=args.workers,
                             chunk=args.chunk or 1, retry_errors=not args.keep_errors,
                             progress=not args.quiet)
    return _finish(report, args)


def run_simulate(args) -> int:
    from probcal.arms import resolve_arm
    from probcal.batch import batch_simulate, parse_seeds, read_summary
    from probcal.dataset import check_png_target
    arm = resolve_arm(args.arm)
    seeds = parse_seeds(args.seeds)
    if args.plot:                   # before the seeds run; a .png is none of the batch's files
        check_png_target(args.plot)
    sim = {k: v for k, v in (("poses", args.poses), ("markers", args.markers),
                             ("cpa_points", args.cpa_points)) if v is not None}
    if args.orientation:
        sim["orientation"] = True
    planned = plan(args, arm)
    if planned is not None:
        sim["configurations"] = planned
    report = batch_simulate(arm, args.methods, args.out, profile=args.profile, seeds=seeds,
                            simulate_options=sim, calibrate_options=_calibrate_options(args),
                            keep_results=args.keep_results, scheduler=args.scheduler,
                            workers=args.workers, chunk=args.chunk,
                            retry_errors=not args.keep_errors, progress=not args.quiet)
    summary = read_summary(report.summary)
    if not args.quiet:
        from probcal.analysis.consistency import consistency_table
        table = consistency_table(summary)
        if len(table):
            print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    if args.plot:
        from probcal.plots import save_png_atomic
        from probcal.report.monte_carlo import monte_carlo_figure
        fig = monte_carlo_figure(summary, title=f"{arm.name}, {args.methods}, profile "
                                                f"{args.profile}: {len(summary)} seeds")
        save_png_atomic(fig, args.plot)
        if not args.quiet:
            print(f"wrote {args.plot}")
    return _finish(report, args)
