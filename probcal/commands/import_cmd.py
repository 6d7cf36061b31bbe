"""``probcal import``: turn measurements in other layouts into a docs/format.md dataset."""
from __future__ import annotations

import sys
from dataclasses import replace


def register(subparsers) -> None:
    parser = subparsers.add_parser("import", help="import measurements into a dataset",
                                   description="Import measurements into a dataset folder.")
    sub = parser.add_subparsers(dest="import_format", metavar="FORMAT")
    sub.required = True
    p = sub.add_parser(
        "wide", help="one row per pose: joint columns and x<k>,y<k>,z<k> marker groups",
        description="Import a wide CSV (one row per static pose, one column per joint, one "
                    "column group per tracked point, as in FIGAROH) as poses.csv with one "
                    "row per pose and marker.")
    p.add_argument("csv", metavar="CSV", help="the tracker's wide CSV: a row per pose, "
                   "x<k>,y<k>,z<k> per marker point and a column per joint")
    p.add_argument("--arm", required=True, metavar="ARM",
                   help="nominal arm: an arm.yaml or a built-in arm name (copied in)")
    p.add_argument("--out", required=True, metavar="DATASET", help="dataset folder to write")
    mk = p.add_mutually_exclusive_group()
    mk.add_argument("--markers", nargs="+", metavar="NAME=X,Y,Z",
                    help="marker columns, e.g. p1=x1,y1,z1 (7 columns add qw,qx,qy,qz)")
    mk.add_argument("--marker-groups", choices=["auto"],
                    help="auto: every x<k>,y<k>,z<k> group is marker <prefix><k> (default)")
    p.add_argument("--marker-prefix", default=None, help="name prefix for --marker-groups "
                   "auto (default p: markers p1, p2, ...)")
    p.add_argument("--tracker", default=None,
                   help="tracker name (default: the one tracker of --frames, else 'tracker')")
    p.add_argument("--joint-map", nargs="+", default=[], metavar="JOINT=COLUMN",
                   help="CSV column of an arm joint (default: the joint's own name)")
    p.add_argument("--length-unit", default="m", choices=["m", "mm"],
                   help="CSV unit of marker coordinates and prismatic joints (default m)")
    p.add_argument("--angle-unit", default="rad", choices=["rad", "deg"],
                   help="CSV unit of revolute joint readings (default rad)")
    p.add_argument("--pose-column", help="column of integer pose ids (default: row number)")
    p.add_argument("--skip-nan", action="store_true",
                   help="drop poses with a missing joint and markers with a missing "
                        "coordinate instead of failing")
    p.add_argument("--frames", metavar="FRAMES.yaml",
                   help="nominal frames to copy in (e.g. from probcal model from-urdf "
                        "--frames-out), in the arm's units")
    s = p.add_argument_group("sensor noise (a number in the CSV units, or with a unit: "
                             "0.2mm, 0.05deg)")
    s.add_argument("--position-sigma", help="tracker position noise")
    s.add_argument("--orientation-sigma", help="tracker orientation noise")
    s.add_argument("--joint-sigma", help="revolute joint reading noise")
    s.add_argument("--prismatic-sigma", help="prismatic joint reading noise")
    p.set_defaults(func=run)


def run(args) -> int:
    from probcal import dataset as ds
    from probcal.arms import resolve_arm
    from probcal.design import unit_hint
    from probcal.errors import ProbcalError
    from probcal.importers import import_wide, parse_joint_map, parse_quantity

    arm = resolve_arm(args.arm)
    if args.markers and args.marker_prefix is not None:
        raise ProbcalError(None, "--marker-prefix names the --marker-groups auto markers; "
                                 "--markers names its own")
    if args.tracker is not None:
        ds.check_sensor_name("--tracker", args.tracker)
    for entry in args.markers or ():
        ds.check_sensor_name("--markers", entry.split("=", 1)[0])
    ds.check_replaceable(args.out, foreign=ds.NOT_A_DATASET, own=ds.DATASET_OWN)

    def sigma(option, text, kind, unit):
        try:
            value = parse_quantity(text, kind, unit)
        except ProbcalError as e:
            raise ProbcalError(None, f"{option}: {e.message}") from None
        if not value > 0:
            raise ProbcalError(None, f"{option} must be positive, got {text}")
        low, high = ds.SIGMA_BOUNDS[kind]
        if not low <= value <= high:
            raise ProbcalError(None, f"{option} {text} is not a plausible sigma ({low:g} to "
                                     f"{high:g} {'m' if kind == 'length' else 'rad'}): a "
                                     f"wrong unit?")
        return value

    sensors = ds.default_sensors()
    poses, joints = dict(sensors.poses), dict(sensors.joints)
    for option, text, section, key, kind, unit in (
            ("--position-sigma", args.position_sigma, poses, "position_sigma", "length",
             args.length_unit),
            ("--orientation-sigma", args.orientation_sigma, poses, "orientation_sigma",
             "angle", args.angle_unit),
            ("--joint-sigma", args.joint_sigma, joints, "sigma", "angle", args.angle_unit),
            ("--prismatic-sigma", args.prismatic_sigma, joints, "prismatic_sigma", "length",
             args.length_unit)):
        if text is not None:
            section[key] = sigma(option, text, kind, unit)
    sensors = replace(sensors, poses=poses, joints=joints)
    frames = (ds.Frames.from_dict(ds.read_yaml(args.frames), arm.units, args.frames)
              if args.frames else None)
    if args.tracker is None:          # the frames' one tracker (from-urdf --frames-out's)
        args.tracker = next(iter(frames.trackers)) if frames is not None and \
            len(frames.trackers) == 1 else "tracker"
    data = import_wide(
        args.csv, arm, args.out, sensors=sensors, frames=frames,
        markers=args.markers or "auto", joint_map=parse_joint_map(args.joint_map),
        tracker=args.tracker, length_unit=args.length_unit, angle_unit=args.angle_unit,
        pose_column=args.pose_column,
        marker_prefix="p" if args.marker_prefix is None else args.marker_prefix,
        skip_nan=args.skip_nan)
    p = data.poses
    markers = list(dict.fromkeys(p["marker"]))
    if frames is not None:
        for kind, names, known in (("tracker", [args.tracker], frames.trackers),
                                   ("marker", markers, frames.markers)):
            absent = [n for n in names if n not in known]
            if absent:
                print(f"warning: {args.frames} has no {kind} {', '.join(map(repr, absent))} "
                      f"(it has {', '.join(map(repr, known)) or 'none'}); "
                      f"{'it starts' if len(absent) == 1 else 'they start'} from the "
                      f"registration on the data alone",
                      file=sys.stderr)
    hint = unit_hint(p[arm.joint_names].to_numpy(float), arm, args.csv,
                     read_in="--angle-unit deg", angle_unit=args.angle_unit,
                     fix="import it with --angle-unit rad")
    if hint:
        print(f"warning: {hint}", file=sys.stderr)
    n_poses = p["pose"].nunique()
    rows_dropped, readings_dropped = p.attrs["rows_skipped"], p.attrs["readings_skipped"]
    skipped = [f"{_count(rows_dropped, 'CSV row')} (a joint reading missing)"] * \
        (rows_dropped > 0) + [f"{_count(readings_dropped, 'marker reading')} (a coordinate "
                              f"missing)"] * (readings_dropped > 0)
    print(f"wrote {args.out}: {_count(n_poses, 'pose')} x {_count(len(markers), 'marker')} "
          f"({', '.join(markers)}), {len(p)} rows, tracker {args.tracker!r}, arm "
          f"{arm.name!r} in {arm.units.length}/{arm.units.angle}"
          + (f"; --skip-nan dropped {' and '.join(skipped)}" if skipped else ""))
    return 0


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'s' * (n != 1)}"
