"""probcal evaluate RESULT DATASET [--out errors.csv] [--plot PNG] [--uncertainty scaled|cv|stated|none]
[--without-deflection]"""
from __future__ import annotations


def register(sub):
    p = sub.add_parser("evaluate", help="prediction errors of a result on held-out poses",
                       description="Predict the tracker poses of DATASET (poses.csv, for "
                                   "example a session not used for calibration) with the "
                                   "calibrated RESULT folder, and print the position "
                                   "(and orientation) errors per marker and overall, "
                                   "how many errors fall within 1, 2, 3 predicted sigma, "
                                   "and which poses lie beyond the joint ranges the result "
                                   "was calibrated over (fit.yaml joint_ranges).")
    p.add_argument("result", help="result folder written by 'probcal calibrate'")
    p.add_argument("dataset", help="dataset folder with poses.csv (the same joints)")
    p.add_argument("--out", help="CSV of every row's error (ex, ey, ez: predicted minus "
                                 "measured, in the tracker frame), in the dataset's units, "
                                 "with outside_range naming the joints beyond the calibrated "
                                 "ranges (written atomically)")
    p.add_argument("--plot", metavar="PNG",
                   help="figure of the predicted 1-sigma against each actual error and of "
                        "the Mahalanobis distances against chi(3), poses beyond the "
                        "calibrated joint ranges apart (written atomically)")
    p.add_argument("--uncertainty", choices=("scaled", "cv", "stated", "none"),
                   default="scaled",
                   help="predicted covariance: the result's parameter covariance plus the "
                        "dataset's sensor noise, scaled by the fit's variance factor "
                        "sqrt(chi2/dof) (default); cv: scaled, then multiplied by the "
                        "cross-validated factor of 'calibrate --predictive-cv'; as stated; "
                        "or not computed")
    p.add_argument("--without-deflection", action="store_true",
                   help="ignore the result's deflection.yaml: predict with its arm.yaml and "
                        "frames.yaml alone, as a tool that reads only those would")
    p.set_defaults(func=run)


def _check_order(result, dataset) -> None:
    """RESULT then DATASET: a result folder has parameters.csv, a dataset a measurement
    file; given the other way round, say so rather than what each lacks."""
    from pathlib import Path

    from probcal.dataset import MEASUREMENT_FILES
    from probcal.errors import ProbcalError
    r, d = Path(result), Path(dataset)
    r_is_dataset = any((r / f"{k}.csv").is_file() for k in MEASUREMENT_FILES)
    if r_is_dataset and (d / "parameters.csv").is_file() and not (r / "parameters.csv").is_file():
        raise ProbcalError(None, f"{result} is a dataset and {dataset} a calibration result: "
                                 f"the order is probcal evaluate RESULT DATASET")


def run(args) -> int:
    from probcal.commands.args import note_inside_folders
    from probcal.dataset import check_output_file, check_png_target, load, write_csv_atomic
    from probcal.errors import ProbcalError
    from probcal.evaluation import evaluate

    if args.out:
        check_output_file(args.out)
    if args.plot:
        check_png_target(args.plot, "--plot", {"--out": args.out})
        if args.uncertainty == "none":
            raise ProbcalError(None, "--plot draws the predicted uncertainty: not with "
                                     "--uncertainty none")
    _check_order(args.result, args.dataset)
    dataset = load(args.dataset)
    ev = evaluate(args.result, dataset, uncertainty=args.uncertainty,
                  without_deflection=args.without_deflection)
    units = dataset.arm.units
    print(ev.text(units))
    if args.out:
        write_csv_atomic(args.out, ev.errors_in_units(units))
        print(f"wrote {args.out}")
    if args.plot:
        ev.plot(args.plot, title=f"{args.result} on {args.dataset}")
        print(f"wrote {args.plot}")
    note_inside_folders(args.out, args.plot)
    return 0
