"""``probcal simulate``: write a synthetic docs/format.md dataset with its truth."""
from __future__ import annotations

import argparse
from pathlib import Path

from probcal.commands.args import nonnegative_int, plan, positive_int, units as units_arg
from probcal.errors import ProbcalError
from probcal.simulate.profiles import PROFILES

_EPILOG = """\
profiles:
  ideal       Gaussian noise exactly as the written sensors.yaml states, nothing systematic
  sarcos1993  the seed's devices with their systematic errors: Optotrak 3020 (open loop),
              Ascension Bird (CPA), RVDT joint sensors (2 % linearity read as calibrated
              to their noise band), joint torque sensors, FT 500/3000 wrist sensor (1 %
              cross-coupling), CPA servo deflection (up to 1 deg); sensors.yaml states the
              random parts only. Its experiment defaults: JMM trials of +/-30 N m, 25 pairs
              per joint (explicit --jmm-torque / --jmm-repeats win)
  sarcos1993-literal
              sarcos1993 with the RVDTs' 2 % linearity read literally (uncalibrated)
  modern      laser tracker (15 um + 6 um/m, half of it a smooth systematic distortion),
              400,000-count encoders (with a once-per-turn eccentricity), modern F/T
              sensor; sensors.yaml states the random parts only, so a fit of many poses
              can read inconsistent with it (the systematic part is model error)

Every profile perturbs the nominal arm by manufacturing errors (lengths 0.5 mm, alpha and
beta 0.1 deg, theta offsets 0.2 deg) to make the true arm (truth/arm.yaml); with
--nominal, --arm is the true arm as given and --nominal the dataset's arm.yaml.

example:
  probcal simulate --arm sarcos5 --methods open-loop,cpa,jmm --profile ideal --seed 3 --out D
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="write a synthetic dataset (open loop, CPA, JMM) with its truth",
        description="Simulate the seed's calibration experiments on an arm and write a\n"
                    "dataset folder (docs/format.md): arm.yaml (the nominal model), frames.yaml\n"
                    "(rough guesses), sensors.yaml, poses.csv (open loop), circles.csv (CPA),\n"
                    "wrenches.csv (JMM) and truth/ (the true arm and frames behind them).",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arm", required=True, metavar="NAME|arm.yaml",
                   help="a built-in arm (see 'probcal arms') or an arm.yaml path")
    p.add_argument("--methods", default="open-loop,cpa,jmm", metavar="LIST",
                   help="comma-separated, any of open-loop, cpa, jmm (default: all three)")
    p.add_argument("--profile", default="ideal", choices=PROFILES,
                   help="devices and noise (default: ideal; see below)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default: 0)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="dataset folder to write (an existing dataset there is replaced)")
    g = p.add_argument_group("experiment")
    g.add_argument("--poses", type=positive_int, default=None, metavar="N",
                   help="open loop: number of random poses (default: 250)")
    g.add_argument("--configurations", metavar="CSV",
                   help="open loop: measure these configurations instead of random ones (a "
                        "'probcal design' plan: one column per joint, in the arm's units)")
    g.add_argument("--markers", type=positive_int, default=1, metavar="K",
                   help="markers on the last link, m1..mK (default: 1)")
    g.add_argument("--orientation", action="store_true",
                   help="also measure marker orientations (qw, qx, qy, qz)")
    g.add_argument("--cpa-points", type=positive_int, default=None, metavar="N",
                   help="CPA: points per joint sweep over 80%% of its range (default: 30)")
    g.add_argument("--jmm-repeats", type=positive_int, default=None, metavar="N",
                   help="JMM: repeats of the +/- torque trials of each joint (default: the "
                        "profile's, 1; 25 for sarcos1993)")
    g.add_argument("--jmm-torque", type=float, default=None, metavar="NM",
                   help="JMM: trial torque per revolute joint, N m (default: 10, the "
                        "profile's, 30 for sarcos1993; prismatic joints get 50 N)")
    g.add_argument("--preload", type=float, default=0.0, metavar="N",
                   help="JMM, fewer than 6 joints: fixture preload in null(J_F^T), N "
                        "(default: 0)")
    g.add_argument("--tool-deflection", nargs="+", metavar="JOINT=C,B", default=None,
                   help="open loop: these revolute joints give under the tool's weight "
                        "(docs/deflection.md): compliance C in rad per m of moment arm and "
                        "half-backlash B in rad, e.g. j2=0.02,0.002; the truth is written to "
                        "truth/deflection.yaml")
    g.add_argument("--holdout", type=positive_int, default=None, metavar="N",
                   help="also write N held-out open-loop poses of the same truth, frames "
                        "and devices (new random configurations) as a second dataset, "
                        "for 'probcal evaluate'; OUT itself is as without it")
    o = p.add_argument_group("output")
    o.add_argument("--holdout-out", metavar="DIR", default=None,
                   help="folder of the held-out dataset (default: OUT-holdout)")
    o.add_argument("--units", type=units_arg, default=None, metavar="LENGTH,ANGLE",
                   help="units of the written files, e.g. mm,deg (default: the arm's)")
    o.add_argument("--no-nominal-frames", action="store_true",
                   help="write no frame guesses in frames.yaml (default: rough guesses)")
    o.add_argument("--nominal", metavar="arm.yaml", default=None,
                   help="a known-truth experiment with your own nominal: simulate --arm "
                        "exactly (no manufacturing errors drawn: truth/arm.yaml is --arm) "
                        "and write this arm (the same joints) as the dataset's arm.yaml")
    p.set_defaults(func=run)


def _tool_deflection(text: str) -> tuple:
    """``JOINT=C,B`` -> (joint, compliance, backlash), SI numbers."""
    name, sep, rest = str(text).partition("=")
    parts = rest.split(",")
    try:
        if not sep or not name.strip() or len(parts) != 2:
            raise ValueError
        c, b = (float(v) for v in parts)
    except ValueError:
        raise ProbcalError(None, f"--tool-deflection takes JOINT=COMPLIANCE,BACKLASH (rad/m, "
                                 f"rad), got {text!r}") from None
    return name.strip(), c, b


#: simulate's option fields that the command line sets, by their option
OPTION_OF = {"poses": "--poses", "markers": "--markers", "cpa_points": "--cpa-points",
             "jmm_repeats": "--jmm-repeats", "jmm_torque": "--jmm-torque",
             "preload": "--preload", "holdout": "--holdout"}


def _with_option_names(e: ProbcalError) -> ProbcalError:
    """``e`` with a leading 'simulate: cpa_points ...' said as '--cpa-points ...'."""
    head, _, rest = e.message.partition(" ")
    name = rest.split(" ", 1)[0]
    if head == "simulate:" and name in OPTION_OF:
        return type(e)(e.file, OPTION_OF[name] + rest[len(name):])
    return e


def run(args) -> int:
    from probcal.arms import resolve_arm
    from probcal.dataset import DATASET_OWN, NOT_A_DATASET, check_replaceable, write
    from probcal.simulate import simulate, simulate_holdout

    arm = resolve_arm(args.arm)
    # options not given are left out, so the profile's defaults (PROFILE_DEFAULTS) apply
    given = {k: v for k, v in (("poses", args.poses), ("cpa_points", args.cpa_points),
                               ("jmm_repeats", args.jmm_repeats),
                               ("jmm_torque", args.jmm_torque)) if v is not None}
    kwargs = dict(markers=args.markers, orientation=args.orientation, preload=args.preload,
                  units=args.units,
                  nominal_frames="none" if args.no_nominal_frames else "rough", **given)
    if args.tool_deflection:
        kwargs["tool_deflection"] = tuple(_tool_deflection(t) for t in args.tool_deflection)
    nominal = None
    if args.nominal is not None:
        from probcal.model.arm import joints_differ
        nominal = resolve_arm(args.nominal)
        differ = joints_differ(arm, nominal)
        if differ:
            raise ProbcalError(args.nominal, f"--nominal is not a model of --arm: {differ}")
        for a, b in zip(arm.joints, nominal.joints):       # the readings must load with it
            if a.limits is not None and b.limits is not None and \
                    (b.limits[0] > a.limits[0] or b.limits[1] < a.limits[1]):
                raise ProbcalError(args.nominal, f"--nominal's limits of joint {b.name} do not "
                                                 f"hold --arm's, within which the poses are "
                                                 f"drawn: the dataset would not load")
        kwargs.update(length_sigma=0.0, angle_sigma=0.0, offset_sigma=0.0)
    if args.holdout_out is not None and args.holdout is None:
        raise ProbcalError(None, "--holdout-out needs --holdout N")
    from probcal.simulate import parse_methods
    methods = parse_methods(args.methods)
    unused = [opt for opt, given in (("--jmm-repeats", args.jmm_repeats is not None),
                                     ("--jmm-torque", args.jmm_torque is not None),
                                     ("--preload", args.preload != 0.0)) if given]
    if unused and "jmm" not in methods:
        raise ProbcalError(None, f"{', '.join(unused)}: JMM options, but --methods has no jmm")
    if args.preload != 0.0 and arm.n >= 6:
        raise ProbcalError(None, f"--preload acts in the null space of J_F^T, which only arms "
                                 f"with fewer than 6 joints have ({arm.name} has {arm.n})")
    if args.cpa_points is not None and "cpa" not in methods:
        raise ProbcalError(None, "--cpa-points: a CPA option, but --methods has no cpa")
    if args.tool_deflection and "open-loop" not in methods:
        raise ProbcalError(None, "--tool-deflection moves the open-loop poses, but --methods "
                                 "has no open-loop")
    for opt, value in (("--poses", args.poses), ("--configurations", args.configurations)):
        if value is not None and "open-loop" not in methods:
            raise ProbcalError(None, f"{opt}: the open-loop poses, but --methods has no "
                                     f"open-loop")
    planned = plan(args, arm)
    if planned is not None:
        kwargs["configurations"] = planned
    check_replaceable(args.out, foreign=NOT_A_DATASET, own=DATASET_OWN)   # before the work
    held = None
    try:
        if args.holdout is None:
            ds = simulate(arm, args.methods, args.profile, args.seed, **kwargs)
        else:
            ds, held = simulate_holdout(arm, args.methods, args.profile, args.seed,
                                        args.holdout, **kwargs)
    except ProbcalError as e:
        raise _with_option_names(e) from None
    if nominal is not None:                  # the truth is --arm; the nominal the user's
        from dataclasses import replace
        ds = replace(ds, arm=nominal.with_units(ds.arm.units))
        held = None if held is None else replace(held, arm=ds.arm)
    if held is not None:
        held_out = Path(args.holdout_out or f"{str(args.out).rstrip('/')}-holdout")
        if held_out.resolve() == Path(args.out).resolve():
            raise ProbcalError(None, f"--holdout-out {held_out} is the --out folder")
        check_replaceable(held_out, foreign=NOT_A_DATASET, own=DATASET_OWN)   # before anything is written
    write(ds, args.out)
    parts = []
    if ds.poses is not None:
        parts.append(f"poses.csv {ds.poses['pose'].nunique()} poses ({len(ds.poses)} rows)")
    if ds.circles is not None:
        parts.append(f"circles.csv {ds.circles['sweep'].nunique()} sweeps "
                     f"({len(ds.circles)} rows)")
    if ds.wrenches is not None:
        parts.append(f"wrenches.csv {len(ds.wrenches)} trials")
    print(f"wrote {args.out}: {ds.arm.name} ({ds.arm.n} joints), profile {args.profile}, "
          f"seed {args.seed}: {'; '.join(parts)}; truth in {args.out}/truth")
    if held is not None:
        write(held, held_out)
        print(f"wrote {held_out}: {held.poses['pose'].nunique()} held-out poses "
              f"({len(held.poses)} rows) of the same truth")
    return 0
