"""probcal calibrate DATASET --out RESULT [--methods ...] [--robust huber|cauchy]
[--model auto|frames|offsets|flange|full|prior] [--validation DATASET] [--folds K]
[--predictive-cv] [--joint-sigma SIGMA|auto] [--deflection JOINTS|auto]"""
from __future__ import annotations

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
    p.add_argument("--max-iterations", type=positive_int, default=100)
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=run)


def _tolerance(text, units):
    """``--prior LENGTH,ANGLE`` (bare numbers in the arm's units, or with units:
    ``1mm,0.5deg``) -> SI (length, angle)."""
    from probcal.importers import parse_quantity

    parts = str(text).split(",")
    if len(parts) != 2:
        raise ProbcalError(None, f"--prior must be LENGTH,ANGLE, got {text!r}")
    try:
        length = parse_quantity(parts[0], "length", units.length)
        angle = parse_quantity(parts[1], "angle", units.angle)
    except ProbcalError as e:
        raise ProbcalError(None, f"--prior: {e.message}") from None
    if not (length > 0 and angle > 0):
        raise ProbcalError(None, f"--prior tolerances must be positive, got {text!r}")
    return length, angle


def _gravity(text) -> tuple:
    """``--gravity X,Y,Z`` -> a direction (3 finite numbers, not all zero)."""
    parts = str(text).split(",")
    try:
        g = [float(v) for v in parts]
    except ValueError:
        g = []
    if len(g) != 3 or not all(abs(v) < float("inf") for v in g) or \
            max(abs(v) for v in g) < 1e-300:
        raise ProbcalError(None, f"--gravity must be three numbers X,Y,Z (a direction in "
                                 f"frame 0, not zero), got {text!r}")
    return tuple(g)


def _folds(args) -> int:
    """The number of folds, refusing ``--folds`` where nothing is cross-validated."""
    if args.folds is None:
        return 5
    selecting = args.model in ("auto", "prior") or args.joint_sigma == "auto" or \
        (args.deflection or "").strip() == "auto"
    if not args.predictive_cv and (args.validation is not None or not selecting):
        raise ProbcalError(None, "--folds has no effect here: it is the cross-validation of "
                                 "--model auto|prior or --joint-sigma auto without "
                                 "--validation, or of --predictive-cv")
    return args.folds


def run(args) -> int:
    from probcal import selection                 # the library, on use (fast --help)
    from probcal.calibration import calibrate
    from probcal.dataset import NOT_A_RESULT, check_replaceable, load
    from probcal.results import write_result
    from probcal.summary import summary_text

    check_replaceable(args.out, foreign=NOT_A_RESULT)         # before the work, not after
    if args.robust_k is not None and args.robust is None:
        raise ProbcalError(None, "--robust-k needs --robust huber|cauchy")
    if args.prior is not None and args.model in ("frames", "offsets", "flange"):
        raise ProbcalError(None, f"--prior has no effect with --model {args.model} (it is a "
                                 f"prior for --model full, the tolerance of prior and auto)")
    args.folds = _folds(args)
    dataset = load(args.dataset)
    methods = None
    if args.methods is not None:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        if not methods:
            raise ProbcalError(None, "--methods names no method (use any of open-loop, cpa, "
                                     "jmm, comma-separated)")
    prior = _tolerance(args.prior, dataset.arm.units) if args.prior else None
    validation = load(args.validation) if args.validation else None
    kwargs = dict(robust=args.robust, robust_k=args.robust_k,
                  max_iterations=args.max_iterations, reweight=not args.no_reweight,
                  wrench_span=not args.no_wrench_span)
    auto_deflection = args.deflection is not None and args.deflection.strip() == "auto"
    if args.gravity is not None and args.deflection is None:
        raise ProbcalError(None, "--gravity has no effect without --deflection")
    if args.deflection is not None:
        if auto_deflection and prior is not None and args.model == "full":
            raise ProbcalError(None, "--deflection auto cannot score the absolute --prior of "
                                     "--model full; use --model prior --prior LENGTH,ANGLE")
        if not auto_deflection:
            names = [n.strip() for n in args.deflection.split(",") if n.strip()]
            if not names:
                raise ProbcalError(None, "--deflection names no joint (comma-separated "
                                         "joint names, or auto)")
            kwargs["deflection"] = names
        if args.gravity is not None:
            kwargs["gravity"] = _gravity(args.gravity)
    sigma_info = None
    if args.joint_sigma == "auto":
        sigma, sigma_info = selection.select_joint_sigma(
            dataset, methods, validation=validation, folds=args.folds, **kwargs)
        dataset = selection.with_joint_sigma(dataset, sigma)
    elif args.joint_sigma is not None:
        from probcal.importers import parse_quantity
        try:
            sigma = parse_quantity(args.joint_sigma, "angle", dataset.arm.units.angle)
        except ProbcalError as e:
            raise ProbcalError(None, f"--joint-sigma: {e.message}") from None
        if not sigma > 0:
            raise ProbcalError(None, f"--joint-sigma must be positive, got {args.joint_sigma}")
        dataset = selection.with_joint_sigma(dataset, sigma)
    if args.predictive_cv and prior is not None and args.model == "full":
        raise ProbcalError(None, "--predictive-cv cannot cross-validate the absolute --prior "
                                 "of --model full; use --model prior --prior LENGTH,ANGLE")
    chosen = None
    if args.model == "full":
        # the plain calibration (its --prior is an absolute prior, as before)
        result = calibrate(dataset, methods, dh_prior_sigma=prior, **kwargs)
    else:
        result, chosen = selection.calibrate_model(
            dataset, args.model, methods, tolerance=prior, validation=validation,
            folds=args.folds,
            tolerances=[prior] if prior is not None else selection.DEFAULT_TOLERANCES,
            **kwargs)
    deflection_info = None
    if auto_deflection:
        rung, _ = selection._candidate_of(result)
        previous = result.fit
        result, deflection_info = selection.select_deflection(
            dataset, rung, methods, validation=validation, folds=args.folds, **kwargs)
        if "model_selection" in previous:               # the rung chosen without deflection
            result.fit["model_selection"] = previous["model_selection"]
        result.fit["deflection_selection"] = deflection_info
        seconds = result.fit["seconds"]
        seconds["with_selection"] = previous["seconds"].get(
            "with_selection", previous["seconds"]["total"]) + deflection_info["seconds"]
        if result.deflection is not None:
            kwargs["deflection"] = list(deflection_info["chosen"])
    if validation is not None and (chosen is None or auto_deflection):
        result.fit["validation"] = selection.validation_score(result, validation)
    if args.joint_sigma is not None:
        result.fit["joint_sigma"] = (dataset.sensors.joints["sigma"]
                                     / dataset.arm.units.angle_scale)
    if sigma_info is not None:
        result.fit["joint_sigma_selection"] = sigma_info
        seconds = result.fit["seconds"]                # the whole selection, both searches
        seconds["with_selection"] = seconds.get("with_selection", seconds["total"]) + \
            sigma_info["seconds"]
    if args.predictive_cv:
        result.fit["predictive_variance"] = selection.predictive_variance_factor(
            dataset, result, methods, folds=args.folds, **kwargs)
    write_result(result, args.out)
    if not args.quiet:
        if sigma_info is not None:
            print(selection.joint_sigma_text(sigma_info))
        if chosen is not None:
            print(chosen.text(dataset.arm.units))
        if deflection_info is not None:
            print(selection.deflection_text(deflection_info))
        print(summary_text(result, out=args.out))
        print(selection.model_line(result, dataset.arm.units))
        if args.predictive_cv:
            print(selection.predictive_line(result.fit["predictive_variance"]))
    return 0
