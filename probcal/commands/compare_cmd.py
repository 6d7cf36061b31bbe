"""probcal compare A B [C ...] [--postures DATASET|CSV] [--samples N] [--seed S]
[--uncertainty scaled|stated] [--out table.csv] [--plot PNG]"""
from __future__ import annotations

from probcal.commands.args import nonnegative_int

HELP_PLOT = ("figure of each compared parameter's z and of the last frame's position gaps "
             "over the postures beside what the uncertainties alone give (written "
             "atomically)")


def register(sub):
    p = sub.add_parser("compare", help="do two calibrations of one arm agree within their "
                                       "uncertainty?",
                       description="Compare the geometry of result folder B against result "
                                   "folder A (two sessions, two methods, before and after a "
                                   "repair): every DH parameter (and joint deflection term) "
                                   "side by side with the difference, its standard deviation "
                                   "and z; a chi-square test over the parameters both "
                                   "estimate, with their full covariances; and how far apart "
                                   "the two models put the last DH frame at the same "
                                   "postures, after the rigid motion that aligns them best "
                                   "(a base registration) and in frame 0 as written. "
                                   "Tracker and marker frames are not compared. A or B may "
                                   "be an arm.yaml (a nominal, a simulation's truth), taken "
                                   "as exact.")
    p.add_argument("a", metavar="A", help="result folder written by 'probcal calibrate', "
                                          "or an arm.yaml")
    p.add_argument("b", metavar="B", help="another result folder (or arm.yaml) of the same "
                                          "arm")
    p.add_argument("more", metavar="C", nargs="*", default=[],
                   help="more results: then every pair is compared, and a table of the "
                        "pairs' tests and aligned gaps is printed with the matrix of "
                        "p-values (--out: a row per pair; --plot: the matrix)")
    p.add_argument("--uncertainty", choices=("scaled", "stated"), default="scaled",
                   help="each covariance scaled by its fit's variance factor chi2/dof "
                        "(default), or as stated")
    p.add_argument("--postures", metavar="DATASET|CSV",
                   help="compare the last DH frame at these postures: a dataset folder's "
                        "poses.csv, or a configurations CSV ('probcal design'); default: "
                        "random postures in the joint ranges both were calibrated over")
    p.add_argument("--samples", type=int, default=None,
                   help="number of random postures (default 1000)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the random postures "
                                                       "(default 0)")
    p.add_argument("--out", help="CSV of the parameter table, in A's units (written "
                                 "atomically)")
    p.add_argument("--plot", metavar="PNG", help=HELP_PLOT)
    p.set_defaults(func=run)


def run(args) -> int:
    from probcal.analysis.comparison import DEFAULT_SAMPLES, compare_many, compare_results
    from probcal.commands.args import check_outputs, print_and_write
    from probcal.errors import ProbcalError

    check_outputs(args.out, args.plot, [("A", args.a), ("B", args.b),
                                        ("--postures", args.postures)]
                  + [(f"result {k + 3}", c) for k, c in enumerate(args.more)])
    if args.postures is not None and args.samples is not None:
        raise ProbcalError(None, "--samples sets the number of random postures: not with "
                                 "--postures")
    kwargs = dict(uncertainty=args.uncertainty, postures=args.postures,
                  samples=DEFAULT_SAMPLES if args.samples is None else args.samples,
                  seed=args.seed)
    outcome = compare_many([args.a, args.b, *args.more], **kwargs) if args.more else \
        compare_results(args.a, args.b, **kwargs)
    return print_and_write(outcome, args.out, args.plot)
