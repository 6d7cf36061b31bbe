"""``probcal model``: ``from-urdf`` (a URDF chain -> a nominal arm.yaml) and ``to-urdf`` (a
calibrated arm back into the URDF's joint origins)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from probcal.errors import ProbcalError
from probcal.model.arm import SIZE_RATIO, size_ratio
from probcal.units import UnitError, Units


def register(subparsers) -> None:
    parser = subparsers.add_parser("model", help="arm models from and to URDF",
                                   description="Build a nominal arm model (arm.yaml) from a "
                                               "URDF, or write a calibrated one back into it.")
    sub = parser.add_subparsers(dest="model_command", metavar="ACTION")
    sub.required = True
    p = sub.add_parser(
        "from-urdf", help="DH model of a URDF chain",
        description="Convert the chain BASE -> TIP of a URDF to an arm.yaml (standard DH, "
                    "Hayati links for consecutive parallel axes). Prints base2dh (pose of "
                    "DH frame 0 in the BASE link) and tip2last (pose of the TIP link in the "
                    "last DH frame n): T_base_tip(q) = base2dh T_0n(q) tip2last.")
    p.add_argument("urdf", metavar="ROBOT.urdf")
    p.add_argument("--base", help="base link (default: the root link above --tip)")
    p.add_argument("--tip", required=True, help="tip link (the link carrying the markers)")
    p.add_argument("--out", required=True, metavar="ARM.yaml", help="arm.yaml to write")
    p.add_argument("--units", default="m,rad", metavar="LENGTH,ANGLE",
                   help="units of the written files: m|mm , rad|deg (default m,rad)")
    p.add_argument("--name", help="arm name (default: the URDF robot name)")
    p.add_argument("--no-hayati", action="store_true",
                   help="plain DH even for parallel consecutive axes (ill-conditioned)")
    p.add_argument("--frames-out", metavar="FRAMES.yaml",
                   help="also write nominal frames: the tracker frame taken as the BASE "
                        "link and each marker at the TIP link's origin (or --marker-xyz)")
    p.add_argument("--tracker", help="tracker name in --frames-out (default: 'poses', "
                   "the name a poses.csv without a tracker column gives its tracker)")
    p.add_argument("--markers", nargs="+", metavar="NAME",
                   help="marker names in --frames-out (default: 'poses', likewise; for a "
                        "tracker CSV of several points, the names 'probcal import wide' "
                        "gives them: p1 p2 ...)")
    p.add_argument("--marker-xyz", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="nominal marker position in the TIP link, in the --units length")
    p.add_argument("--marker-orientation", action="store_true",
                   help="write the markers with rpy (marker frame = TIP link frame); by "
                        "default they are point markers (xyz only)")
    p.set_defaults(func=run)

    t = sub.add_parser(
        "to-urdf", help="write a calibrated arm into a copy of its URDF",
        description="Write a copy of ROBOT.urdf whose chain BASE -> TIP reproduces the "
                    "calibrated arm of RESULT (a result folder or an arm.yaml converted "
                    "from this URDF by from-urdf): only the <origin> of the chain's moving "
                    "joints changes. Prints how far each origin moved and, from the "
                    "result's frames.yaml, the tracker's pose of the BASE link and each "
                    "marker's pose in the TIP link.")
    t.add_argument("result", metavar="RESULT", help="result folder (or arm.yaml)")
    t.add_argument("--urdf", required=True, metavar="ROBOT.urdf",
                   help="the URDF the arm was converted from")
    t.add_argument("--base", help="base link (default: the root link above --tip)")
    t.add_argument("--tip", required=True, help="tip link (as given to from-urdf)")
    t.add_argument("--out", required=True, metavar="CALIBRATED.urdf",
                   help="URDF to write (atomically; may not be ROBOT.urdf itself)")
    t.add_argument("--no-hayati", action="store_true",
                   help="the arm was converted with from-urdf --no-hayati")
    t.add_argument("--frames-out", metavar="FRAMES.yaml",
                   help="also write the tracker's pose of the BASE link and each marker's "
                        "pose in the TIP link (the ones printed) at full precision, in "
                        "frames.yaml's layout with the BASE link in place of DH frame 0 and "
                        "the TIP link in place of frame n (the F/T sensor frame is left out)")
    t.set_defaults(func=run_to_urdf)


def parse_units(text: str) -> Units:
    parts = [s.strip() for s in str(text).split(",")]
    if len(parts) != 2:
        raise ProbcalError(None, f"--units {text!r}: expected LENGTH,ANGLE such as m,deg")
    try:
        return Units(*parts)
    except UnitError as e:
        raise ProbcalError(None, f"--units: {e}") from None


def format_pose(T: np.ndarray, units: Units, position_only: bool = False) -> str:
    from probcal.spatial import transform_to_pose
    xyz, rpy = transform_to_pose(T)
    xyz, rpy = (np.where(np.abs(v) < 1e-10, 0.0, v) for v in (xyz, rpy))   # rounding noise
    xyz, rpy = xyz / units.length_scale + 0.0, rpy / units.angle_scale + 0.0
    text = f"xyz: [{', '.join(f'{v:.6g}' for v in xyz)}]  "
    if position_only:
        return text + f"({units.length})"
    return text + f"rpy: [{', '.join(f'{v:.6g}' for v in rpy)}]  ({units.length}, {units.angle})"


def format_arm(arm, units: Units) -> str:
    """A table of the DH/Hayati parameters in ``units``."""
    L, A = units.length_scale, units.angle_scale
    head = (f"{'joint':<20} {'type':<9} {'theta_off':>10} {'d':>10} {'a':>10} "
            f"{'alpha':>10} {'beta':>10}")
    rows = [head]
    for j in arm.joints:
        d = "-" if j.is_hayati else f"{j.d / L:.6g}"
        beta = f"{j.beta / A:.6g}" if j.is_hayati else "-"
        rows.append(f"{j.name:<20} {j.type:<9} {j.theta_offset / A:>10.6g} {d:>10} "
                    f"{j.a / L:>10.6g} {j.alpha / A:>10.6g} {beta:>10}")
    return "\n".join(rows)


def _tidy_pose(pose: dict, units: Units, tol: float = 1e-10) -> dict:
    """A {xyz, rpy} mapping with rounding noise (below ``tol`` m or rad) written as 0."""
    scale = {"xyz": units.length_scale, "rpy": units.angle_scale}
    return {k: [0.0 if abs(v) * scale[k] < tol else v for v in vals] for k, vals in pose.items()}


def check_out(path, option: str, taken: dict) -> Path:
    """``path`` given to ``option`` as a file to write, refused (ProbcalError) before any
    work when it resolves to one of ``taken`` (description -> path: the inputs and the
    other outputs), is a directory, lies under an existing file or is one of the files of
    a dataset or result folder (a from-urdf --out into a dataset)."""
    from probcal.dataset import check_file_target, owning_folder

    path = Path(path)
    resolved = path.resolve()
    for what, other in taken.items():
        if other is not None and resolved == Path(other).resolve():
            raise ProbcalError(path, f"{option} is {what}; write it to another file")
    check_file_target(path, option)
    owner = owning_folder(path, arm_yaml_counts=False)   # a lone arm.yaml may be rewritten
    if owner is not None:
        folder, kind, rel = owner
        raise ProbcalError(path, f"{option} would overwrite the {rel} of the probcal "
                                 f"{kind} folder {folder}; write it elsewhere")
    return path


def make_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ProbcalError(path, f"cannot create its folder ({e.strerror or e})") from None


def _frame_options(args) -> tuple[str, list[str], np.ndarray | None]:
    """(tracker, markers, marker xyz or None) of from-urdf, checked; they need --frames-out."""
    given = [opt for opt, v in (("--tracker", args.tracker), ("--markers", args.markers),
                                ("--marker-xyz", args.marker_xyz),
                                ("--marker-orientation", args.marker_orientation or None))
             if v is not None]
    if given and not args.frames_out:
        raise ProbcalError(None, f"{', '.join(given)} without --frames-out: they only go "
                                 f"into the frames file")
    markers = args.markers or ["poses"]
    from probcal.dataset import check_sensor_name
    for option, names in (("--tracker", [args.tracker] if args.tracker is not None else []),
                          ("--markers", markers)):
        for name in names:
            check_sensor_name(option, name)
    twice = sorted({m for m in markers if markers.count(m) > 1})
    if twice:
        raise ProbcalError(None, f"--markers: {', '.join(twice)} given more than once")
    xyz = None if args.marker_xyz is None else np.asarray(args.marker_xyz, dtype=float)
    if xyz is not None and not np.all(np.isfinite(xyz)):
        raise ProbcalError(None, f"--marker-xyz {' '.join(map(str, args.marker_xyz))}: "
                                 f"coordinates must be finite numbers")
    return args.tracker or "poses", markers, xyz


def run(args) -> int:
    from probcal import dataset as ds
    from probcal.urdf import read_urdf, urdf_chain

    units = parse_units(args.units)
    tracker, markers, marker_xyz = _frame_options(args)
    out = check_out(args.out, "--out", {"the input URDF": args.urdf})
    frames_out = None
    if args.frames_out:
        frames_out = check_out(args.frames_out, "--frames-out",
                               {"the input URDF": args.urdf, "--out": args.out})
    model = read_urdf(args.urdf)
    base = args.base or model.root_of(args.tip)
    chain = urdf_chain(model, base, args.tip, units=units, name=args.name,
                       hayati=not args.no_hayati)
    frames_data = None
    if frames_out:
        offset = np.eye(4)
        if marker_xyz is not None:
            offset[:3, 3] = marker_xyz * units.length_scale
        marker2last = chain.tip2last @ offset
        frames = ds.Frames(trackers={tracker: chain.base2dh},
                           markers={m: marker2last.copy() for m in markers},
                           point_markers=set() if args.marker_orientation else set(markers))
        frames_data = {section: {name: _tidy_pose(pose, units) for name, pose in entries.items()}
                       for section, entries in frames.to_dict(units).items()}
    for path in (out, frames_out):
        if path:
            make_parent(path)
    ds.write_yaml_atomic(out, chain.arm.to_dict(units))
    print(f"wrote {args.out}: {chain.arm.n} joints, {base} -> {args.tip} "
          f"({units.length}, {units.angle})")
    print(format_arm(chain.arm, units))
    print(f"base2dh  (DH frame 0 in {base}):  {format_pose(chain.base2dh, units)}")
    print(f"tip2last ({args.tip} in DH frame {chain.arm.n}):  "
          f"{format_pose(chain.tip2last, units)}")
    for note in chain.notes:
        print(f"note: {note}")
    if frames_out:
        ds.write_yaml_atomic(frames_out, frames_data)
        print(f"wrote {args.frames_out}: tracker {tracker!r} = {base} frame, "
              f"markers {', '.join(markers)} at the {args.tip} "
              f"{'origin' if marker_xyz is None else 'point --marker-xyz'}")
        if not args.markers:
            print("note: the marker is named 'poses'; 'probcal import wide' names a CSV's "
                  "points p1, p2, ...: give those as --markers to start them here")
    return 0


def _load_arm_and_frames(path: Path):
    from probcal.dataset import Frames, read_yaml
    from probcal.errors import DatasetError
    from probcal.model.arm import Arm
    from probcal.results import load_result

    if path.is_dir():
        r = load_result(path)
        return r["arm"], r["frames"], r.get("deflection"), r["parameters"]
    try:
        return Arm.from_dict(read_yaml(path)), Frames(), None, None
    except ValueError as e:
        raise DatasetError(path, str(e)) from None


def _check_converted_from(parameters, arm, chain, result: Path) -> str | None:
    """Whether a result's nominal (parameters.csv; ``arm`` its calibrated model) is the
    arm ``chain`` converts to: another parametrization is a ProbcalError; other values a
    note (the export is right for a nominal corrected after from-urdf, wrong for a
    result of another URDF or chain); None when they agree or there is no nominal."""
    if parameters is None or arm.joint_names != chain.arm.joint_names:
        return None     # an arm.yaml (no nominal), or other joints: said where they meet
    units = arm.units
    nominal = dict(zip(parameters["name"], parameters["nominal"]))
    converted = chain.arm
    ratio = size_ratio(arm, converted)
    if not 1.0 / SIZE_RATIO < ratio < SIZE_RATIO:
        raise ProbcalError(chain.file, f"the chain {chain.base} -> {chain.tip} converts to "
                                       f"links {ratio:.3g} times as long as RESULT's: an "
                                       f"<origin> in another unit than metres?")
    missing = [n for n in converted.param_names if n not in nominal]
    if missing:
        raise ProbcalError(result / "parameters.csv",
                           f"RESULT's arm is parametrized otherwise than this URDF chain "
                           f"converts ({missing[0]} is not one of its parameters: Hayati "
                           f"links on parallel axes, or not): give --no-hayati exactly when "
                           f"from-urdf had it")
    for name, value, kind in zip(converted.param_names, converted.params,
                                 converted.param_kinds):
        tol = 1e-6 * (1.0 if kind == "angle" else max(1.0, np.abs(converted.params).max()))
        if abs(float(nominal[name]) * units.scale(kind) - value) > tol:
            return (f"RESULT's nominal {name} is {nominal[name]:.6g} {units.name(kind)}, but "
                    f"this URDF chain ({chain.base} -> {chain.tip}) converts to "
                    f"{value / units.scale(kind):.6g}: right if the nominal was corrected "
                    f"after from-urdf, wrong if RESULT is of another URDF, --base or --tip")
    return None


def run_to_urdf(args) -> int:
    from probcal.spatial import invert_transform, so3_log
    from probcal.urdf import read_urdf, urdf_chain
    from probcal.urdf_export import write_calibrated_urdf

    urdf, result = Path(args.urdf), Path(args.result)
    out = check_out(args.out, "--out", {"the input URDF": urdf, "RESULT": result})
    if result.is_dir() and result.resolve() in out.resolve().parents:
        raise ProbcalError(out, "--out is inside the RESULT folder; write the URDF elsewhere")
    frames_out = None
    if args.frames_out:
        frames_out = check_out(args.frames_out, "--frames-out",
                               {"the input URDF": urdf, "RESULT": result, "--out": out})
        if result.is_dir() and result.resolve() in frames_out.resolve().parents:
            raise ProbcalError(frames_out, "--frames-out is inside the RESULT folder; write "
                                           "it elsewhere")
    arm, frames, deflection, parameters = _load_arm_and_frames(result)
    if frames_out and not (frames.trackers or frames.markers):
        raise ProbcalError(result, "--frames-out: RESULT has no frames (an arm.yaml, or a "
                                   "result without frames.yaml)")
    units = arm.units
    model = read_urdf(urdf)
    base = args.base or model.root_of(args.tip)
    chain = urdf_chain(model, base, args.tip, units=units, hayati=not args.no_hayati)
    differs = _check_converted_from(parameters, arm, chain, result)
    make_parent(out)
    cal = write_calibrated_urdf(urdf, chain, arm, out)
    L, A, lu = units.shown.length_scale, units.angle_scale, units.shown.length   # mm for m
    print(f"wrote {out}: {len(cal.origins)} joint origins of {base} -> {args.tip} calibrated")
    print(f"  {'joint':<20} {'moved':>10} {'turned':>10}")
    for j in chain.moving_joints:
        d = invert_transform(j.origin) @ cal.origins[j.name]
        print(f"  {j.name:<20} {np.linalg.norm(d[:3, 3]) / L:>7.4g} {lu:<2} "
              f"{np.linalg.norm(so3_log(d[:3, :3])) / A:>7.4g} {units.angle}")
    gauge = cal.base2dh @ invert_transform(chain.base2dh)
    print(f"DH frame 0 on {base}: {np.linalg.norm(gauge[:3, 3]) / L:.4g} {lu} and "
          f"{np.linalg.norm(so3_log(gauge[:3, :3])) / A:.4g} {units.angle} from where "
          f"from-urdf put it (how the chain sits on {base}, which no tracker sees: chosen "
          f"to keep every link nearest its URDF pose; the tracker frame takes it, no "
          f"origin in the file moves by it)")
    if np.linalg.norm(so3_log(gauge[:3, :3])) > np.radians(5):
        first = next((j.name for j in chain.moving_joints if j.type != "prismatic"), None)
        print(f"note: a large turn of the mounting is the tracker frame and the first "
              f"revolute joint's offset trading (the tracker sees only their sum): the "
              f"export gives it to the mounting, so {first}'s zero stays where the URDF has "
              f"it (docs/real-robot.md)")
    tip_move = invert_transform(chain.tip2last) @ cal.tip2last     # the tip link on frame n
    print(f"the {args.tip} link on the last DH frame: moved "
          f"{np.linalg.norm(tip_move[:3, 3]) / L:.4g} {lu}, turned "
          f"{np.linalg.norm(so3_log(tip_move[:3, :3])) / A:.4g} {units.angle} (a tool or "
          f"marker defined in the {args.tip} link moves with it)")
    base_in_dh = invert_transform(cal.base2dh)
    for name, T in frames.trackers.items():
        print(f"tracker {name}: {base} in the tracker frame:  "
              f"{format_pose(T @ base_in_dh, units)}")
    tip_from_last = invert_transform(cal.tip2last)
    for name, T in frames.markers.items():
        pose = format_pose(tip_from_last @ T, units,                 # a point: no rpy
                           position_only=name in frames.point_markers)
        print(f"marker {name}: in the {args.tip} link:  {pose}")
    if frames_out:
        from probcal.dataset import Frames, write_yaml_atomic
        linked = Frames(trackers={n: T @ base_in_dh for n, T in frames.trackers.items()},
                        markers={n: tip_from_last @ T for n, T in frames.markers.items()},
                        point_markers=set(frames.point_markers))
        make_parent(frames_out)
        write_yaml_atomic(frames_out, linked.to_dict(units))
        print(f"wrote {args.frames_out}: the tracker pose(s) of the {base} link and the "
              f"marker(s) in the {args.tip} link ({units.length}, {units.angle})")
    if deflection is not None:
        joints = ", ".join(arm.joints[j].name for j in deflection.joints)
        rigid = ("the arm at the fitted poses' mean deflection, without the deflection's "
                 "change with the posture" if deflection.reference.any() else
                 "the rigid geometry fitted together with it (a result of an earlier "
                 "version: at no deflection), which predicts well only with the deflection "
                 "applied to the joint readings")
        print(f"note: the result's joint deflection ({joints}; deflection.yaml) has no URDF "
              f"form: this URDF is {rigid} (docs/deflection.md)")
    if differs:
        print(f"note: {differs}", file=sys.stderr)
    return 0
