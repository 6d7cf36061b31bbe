"""probcal predict RESULT CONFIGURATIONS [--tracker T] [--markers M ...]
[--uncertainty scaled|cv|stated] [--out predicted.csv]"""
from __future__ import annotations

HELP_PLOT = ("figure of every configuration's predicted 1-sigma per marker, with and without "
             "the joint noise, those beyond the calibrated ranges marked (written atomically)")


def register(sub):
    p = sub.add_parser("predict", help="where a calibrated arm puts its markers at planned "
                                       "configurations, and how sure it is",
                       description="Predict the marker positions of the calibrated RESULT "
                                   "at CONFIGURATIONS (no measurement needed) in the "
                                   "tracker's frame, each with its 1-sigma uncertainty from "
                                   "the calibration's covariance and the joint-reading "
                                   "noise, and flag configurations "
                                   "beyond the joint ranges the result was calibrated over "
                                   "(extrapolation). Prints the median and largest sigma "
                                   "per marker; --out writes every row.")
    p.add_argument("result", help="result folder written by 'probcal calibrate'")
    p.add_argument("configurations", metavar="CONFIGURATIONS",
                   help="a configurations CSV (pose and one column per joint, in the "
                        "result's units, as 'probcal design' writes) or a dataset folder "
                        "(the joint readings of its poses.csv)")
    p.add_argument("--tracker", help="tracker frame to predict in (default: the result's "
                                     "only one)")
    p.add_argument("--markers", nargs="+", metavar="MARKER",
                   help="markers to predict (default: all of the result's)")
    p.add_argument("--uncertainty", choices=("scaled", "cv", "stated"), default="scaled",
                   help="the covariance scaled by the fit's variance factor sqrt(chi2/dof) "
                        "(default); cv: also by the cross-validated factor of 'calibrate "
                        "--predictive-cv', for configurations not calibrated at; or as "
                        "stated")
    p.add_argument("--joint-sigma", metavar="SIGMA|fit", default="fit",
                   help="revolute joint-reading noise to add (the arm's actual angles "
                        "scatter about its readings), e.g. 0.5mrad (a bare number is in the "
                        "result's angle unit), 0 for none; scaled like the covariance. "
                        "Default: the one the fit was made with (calibrate --joint-sigma), "
                        "else, for a dataset CONFIGURATIONS, its sensors.yaml one (as "
                        "'probcal evaluate'), else none")
    p.add_argument("--out", help="CSV of every configuration and marker: pose, tracker, "
                                 "marker, x, y, z, the joint readings, sx, sy, sz, sigma "
                                 "(the RMS per axis), sigma_max, sigma_calibration, the "
                                 "covariance c00..c22 (length unit squared) and "
                                 "outside_range, in the result's units (written atomically)")
    p.add_argument("--plot", metavar="PNG", help=HELP_PLOT)
    p.set_defaults(func=run)


def _is_zero(text: str, units) -> bool:
    """``--joint-sigma 0``, ``0deg``, ``0 mrad``: no joint noise."""
    from probcal.errors import ProbcalError
    from probcal.importers import parse_quantity
    try:
        return parse_quantity(text, "angle", units.angle) == 0
    except ProbcalError:
        return False                      # parse_joint_sigma then names the problem


def run(args) -> int:
    from pathlib import Path

    from probcal.analysis.prediction import predict_result
    from probcal.choices import parse_joint_sigma
    from probcal.errors import ProbcalError
    from probcal.dataset import (check_not_input, check_output_file, check_png_target,
                                 write_csv_atomic)
    from probcal.dataset import load
    from probcal.design import read_postures, unit_hint
    from probcal.results import load_result

    if args.plot:
        check_png_target(args.plot, "--plot", {"--out": args.out})
        check_not_input(args.plot, (("CONFIGURATIONS", args.configurations),), "--plot")
    if args.out:
        check_output_file(args.out)
        check_not_input(args.out, (("CONFIGURATIONS", args.configurations),))
    arm = load_result(args.result, frames_required=False)["arm"]
    sigma = args.joint_sigma
    if sigma != "fit":
        if sigma.strip() == "auto":
            raise ProbcalError(None, "--joint-sigma: give a value, 0 or fit (auto chooses "
                                     "one when calibrating)")
        sigma = 0.0 if _is_zero(sigma, arm.units) else parse_joint_sigma(sigma, arm.units)
    q, _, ids = read_postures(args.configurations, arm)
    sensors = load(args.configurations).sensors if Path(args.configurations).is_dir() \
        else None
    forecast = predict_result(args.result, q, uncertainty=args.uncertainty,
                              tracker=args.tracker, markers=args.markers, ids=ids,
                              joint_sigma=sigma, sensors=sensors)
    hint = unit_hint(q, arm, args.configurations) if sensors is None else None
    if hint:
        forecast.notes.insert(0, hint)
    print(forecast.text(arm.units))
    if args.out:
        write_csv_atomic(args.out, forecast.table_in_units(arm.units, arm))
        print(f"wrote {args.out}")
    if args.plot:
        forecast.plot(args.plot)
        print(f"wrote {args.plot}")
    return 0
