"""probcal predict RESULT CONFIGURATIONS [--tracker T] [--markers M ...]
[--uncertainty scaled|cv|stated] [--joint-sigma SIGMA|fit] [--out predicted.csv] [--plot PNG]"""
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
                        "result's angle unit), 0 for no joint noise at all; scaled like "
                        "the covariance. Default ('fit'): the one 'calibrate --joint-sigma' "
                        "chose, "
                        "else, for a dataset CONFIGURATIONS, its sensors.yaml one (as "
                        "'probcal evaluate'), else what the fit whitened with (fit.yaml "
                        "joint_noise)")
    p.add_argument("--out", help="CSV of every configuration and marker: pose, tracker, "
                                 "marker, x, y, z, the joint readings, sx, sy, sz, sigma "
                                 "(the RMS per axis), sigma_max, sigma_calibration, the "
                                 "covariance c00..c22 (length unit squared) and "
                                 "outside_range, in the result's units (written atomically)")
    p.add_argument("--plot", metavar="PNG", help=HELP_PLOT)
    p.set_defaults(func=run)


def run(args) -> int:
    from probcal.analysis.prediction import predict_at
    from probcal.commands.args import check_outputs, print_and_write

    check_outputs(args.out, args.plot, (("CONFIGURATIONS", args.configurations),))
    forecast = predict_at(args.result, args.configurations, uncertainty=args.uncertainty,
                          tracker=args.tracker, markers=args.markers,
                          joint_sigma=args.joint_sigma)
    return print_and_write(forecast, args.out, args.plot)
