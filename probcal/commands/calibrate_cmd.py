"""probcal calibrate DATASET --out RESULT [--methods ...] [--robust huber|cauchy]
[--model auto|frames|offsets|flange|full|prior] [--validation DATASET] [--folds K]
[--predictive-cv] [--joint-sigma SIGMA|auto] [--deflection JOINTS|auto]"""
from __future__ import annotations

import sys
from pathlib import Path

from probcal.commands.args import positive_float, positive_int
from probcal.errors import ProbcalError


def register(sub):
    p = sub.add_parser("calibrate", help="calibrate a dataset (every method present, fused)",
                       description="Calibrate the arm of a dataset folder with every method "
                                   "present (open-loop, cpa, jmm) fused in one factor graph, "
                                   "or the methods named, and write a result folder.")
    p.add_argument("dataset", help="dataset folder (docs/format.md)")
    p.add_argument("--out", required=True, help="result folder to write (replaced atomically)")
    p.add_argument("--methods", help="comma-separated subset of open-loop,cpa,jmm "
                                     "(default: all present)")
    p.add_argument("--robust", choices=["huber", "cauchy"],
                   help="per-measurement robust kernel against outliers")
    p.add_argument("--robust-k", type=positive_float, help="kernel width in whitened units "
                                                  "(default 1.345 (huber) / 2.385 (cauchy) "
                                                  "times sqrt(measurement dimension))")
    p.add_argument("--prior", metavar="LENGTH,ANGLE",
                   help="manufacturing tolerances as a prior on every DH parameter, in the "
                        "dataset's units (e.g. 0.5,0.2 for 0.5 mm and 0.2 deg, or 0.5mm,0.2deg); "
                        "with --model "
                        "prior or auto it is the prior rung's tolerance, relative to the "
                        "noise scaled by the variance factor (docs/tiago.md)")
    p.add_argument("--model", choices=["auto", "frames", "offsets", "flange", "full", "prior"],
                   default="full",
                   help="DH parameters to estimate: frames (registration only), offsets "
                        "(joint offsets), flange (those that move the last frame's origin), "
                        "full (every identifiable one, the default), prior "
                        "(all, with tolerance priors; the tolerance chosen like auto without "
                        "--prior), auto (the rung with the smallest error on poses not "
                        "fitted: --validation, or K-fold cross-validation)")
    p.add_argument("--validation", metavar="DATASET",
                   help="dataset of the same arm, trackers and markers to choose the model "
                        "on (default: cross-validation over the training poses); with a "
                        "fixed --model its prediction error is reported")
    p.add_argument("--folds", type=int,
                   help="folds of the cross-validation over poses (default 5; used by --model "
                        "auto|prior and --joint-sigma auto without --validation, and by "
                        "--predictive-cv)")
    p.add_argument("--predictive-cv", action="store_true",
                   help="also measure by K-fold cross-validation over the poses (--folds) how "
                        "much the scaled covariance underestimates the errors at poses not "
                        "fitted (fit.yaml predictive_variance; used by probcal evaluate "
                        "--uncertainty cv)")
    p.add_argument("--joint-sigma", metavar="SIGMA|auto",
                   help="revolute joint-reading noise, replacing sensors.yaml's (a number in "
                        "the dataset's angle unit or with a unit: 0.1deg, 0.5mrad); auto "
                        "chooses it among 0.25, 0.5, 1, 2, 5 mrad and the stated one like "
                        "--model auto (with the full model)")
    p.add_argument("--deflection", metavar="JOINTS|auto",
                   help="estimate the compliance and backlash under the tool's weight of "
                        "these revolute joints (comma-separated names) from the open-loop "
                        "poses, written to deflection.yaml (docs/deflection.md); auto adds "
                        "joints one at a time while the error on poses not fitted "
                        "(--validation, or cross-validation) drops by more than 1 %%")
    p.add_argument("--gravity", metavar="X,Y,Z",
                   help="gravity's direction in the arm's frame 0 for --deflection "
                        "(default 0,0,-1: frame 0's z up)")
    p.add_argument("--no-wrench-span", action="store_true",
                   help="JMM with fewer than 6 joints: do not assume that the trial wrenches "
                        "span the range of the Jacobian (the seed's pseudoinverse model); for "
                        "a clamp whose compliance adds internal wrenches (off by itself when "
                        "the wrenches span more directions than the arm has joints)")
    p.add_argument("--no-reweight", action="store_true",
                   help="when fusing, keep every method's stated noise even if its residuals "
                        "are inconsistent with it (default: scale such a method's noise)")
    p.add_argument("--max-iterations", type=positive_int, default=100,
                   help="Levenberg-Marquardt iterations per solve (default 100)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=run)


def _progress(text: str) -> None:
    """A step of the choices, on stderr as it starts."""
    print(f"probcal calibrate: {text} ...", file=sys.stderr, flush=True)


def run(args) -> int:
    from probcal import choices as ch              # the library, on use (fast --help)
    from probcal import selection
    from probcal.dataset import NOT_A_RESULT, RESULT_OWN, check_replaceable, load
    from probcal.results import write_result
    from probcal.summary import summary_text

    check_replaceable(args.out, foreign=NOT_A_RESULT, own=RESULT_OWN)   # before the work
    if args.robust_k is not None and args.robust is None:
        raise ProbcalError(None, "--robust-k needs --robust huber|cauchy")
    dataset = load(args.dataset)
    note = dataset.sensors.defaulted_prismatic_note(dataset.arm)
    if note and not args.quiet:
        print(f"note: {note}", file=sys.stderr)
    methods = None
    if args.methods is not None:
        from probcal.graph import method_names
        methods = method_names(args.methods)
        if not methods:
            raise ProbcalError(None, "--methods names no method (use any of open-loop, cpa, "
                                     "jmm, comma-separated)")
    if args.no_wrench_span:
        used = methods if methods is not None else dataset.methods
        if "jmm" not in used or dataset.arm.n >= 6:
            raise ProbcalError(None, "--no-wrench-span has no effect here: it drops the seed's "
                                     "model of a JMM with fewer than 6 joints (these data: "
                                     f"{', '.join(used)}, {dataset.arm.n} joints)")
    units = dataset.arm.units
    choices = ch.Choices(
        model=args.model,
        prior=ch.parse_prior(args.prior, units) if args.prior else None,
        joint_sigma=None if args.joint_sigma is None else
        ch.parse_joint_sigma(args.joint_sigma, units),
        deflection=None if args.deflection is None else ch.parse_deflection(args.deflection),
        gravity=None if args.gravity is None else ch.parse_gravity(args.gravity),
        folds=5 if args.folds is None else args.folds, predictive_cv=args.predictive_cv)
    choices.check()                                  # before loading the validation data
    choices.check_folds(args.folds, validation=args.validation is not None)
    if args.validation is not None and not args.validation.strip():
        raise ProbcalError(None, "--validation is empty: give a dataset folder")
    if args.validation is not None and Path(args.validation).resolve() == \
            Path(args.dataset).resolve():
        raise ProbcalError(Path(args.validation), "--validation names the dataset itself: "
                                                  "choices scored on the poses they were "
                                                  "fitted to prefer the largest model; give "
                                                  "held-out poses")
    validation = load(args.validation) if args.validation else None
    outcome = ch.calibrate_with(dataset, choices, methods, validation=validation,
                                progress=None if args.quiet else _progress,
                                robust=args.robust, robust_k=args.robust_k,
                                max_iterations=args.max_iterations,
                                reweight=not args.no_reweight,
                                wrench_span=not args.no_wrench_span)
    result = outcome.result
    write_result(result, args.out)
    if not args.quiet:
        tables = outcome.tables(units)
        if tables:
            print(tables)
        print(summary_text(result))
        print(selection.model_line(result, units))
        if args.predictive_cv:
            print(selection.predictive_line(result.fit["predictive_variance"]))
        print(f"  result written to {args.out}")
    return 0
