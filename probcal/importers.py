"""Import measurements from other layouts into a docs/format.md dataset.

The "wide" layout (the TIAGo/Qualisys data, FIGAROH): one CSV row per static pose, with
one column per joint and one group of columns per tracked point, e.g. ``x1, y1, z1`` (a
point) or ``x, y, z, qw, qx, qy, qz`` (a point with orientation). Each row becomes one
``pose`` of ``poses.csv`` with one row per marker (docs/format.md: several markers of one pose
are several rows with the same ``pose``).

Units: the CSV's lengths (marker coordinates, prismatic joints) are in ``length_unit``
and its revolute joint readings in ``angle_unit``; everything returned here is SI and
the dataset is written in the arm's units by :func:`probcal.dataset.write`. Marker
positions far beyond the arm's reach in ``length_unit`` (mm read as m) are refused
(:func:`probcal.dataset.check_position_scale`).
"""
from __future__ import annotations

import csv

import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from probcal.dataset import check_header_names, read_header
from probcal.errors import DatasetError, ProbcalError
from probcal.model.arm import Arm, joint_scales
from probcal.units import LENGTH_TO_SI, ANGLE_TO_SI, UnitError, Units

_GROUP = re.compile(r"^([xyz])(\d+)$")


@dataclass(frozen=True)
class MarkerColumns:
    """A marker's name and its CSV columns: ``x, y, z`` or ``x, y, z, qw, qx, qy, qz``."""

    name: str
    columns: tuple[str, ...]

    def __post_init__(self):
        if len(self.columns) not in (3, 7):
            raise ProbcalError(None, f"marker {self.name!r}: give 3 columns (x,y,z) or 7 "
                               f"(x,y,z,qw,qx,qy,qz), not {len(self.columns)}")

    @property
    def has_orientation(self) -> bool:
        return len(self.columns) == 7


def parse_marker_spec(spec: str) -> MarkerColumns:
    """``"p1=x1,y1,z1"`` (or with 7 columns) -> MarkerColumns; errors name the spec."""
    name, sep, cols = spec.partition("=")
    columns = tuple(c.strip() for c in cols.split(",") if c.strip())
    if not sep or not name.strip() or not columns:
        raise ProbcalError(None, f"marker spec {spec!r}: expected NAME=X,Y,Z "
                           f"(e.g. p1=x1,y1,z1)")
    return MarkerColumns(name.strip(), columns)


def parse_joint_map(specs) -> dict[str, str]:
    """``["arm_joint=csv_column", ...]`` -> {arm joint: CSV column}."""
    out = {}
    for spec in specs or ():
        joint, sep, column = spec.partition("=")
        if not sep or not joint.strip() or not column.strip():
            raise ProbcalError(None, f"joint map {spec!r}: expected ARM_JOINT=CSV_COLUMN")
        out[joint.strip()] = column.strip()
    return out


def detect_marker_groups(columns, prefix: str = "p") -> list[MarkerColumns]:
    """Markers from columns ``x<k>, y<k>, z<k>`` (all three present), named ``<prefix><k>``.

    Ordered by k. Incomplete groups (e.g. an ``x3`` without ``z3``) are an error.
    """
    groups: dict[str, set[str]] = {}
    for c in columns:
        m = _GROUP.match(str(c))
        if m:
            groups.setdefault(m.group(2), set()).add(m.group(1))
    out = []
    for k in sorted(groups, key=int):
        if groups[k] != {"x", "y", "z"}:
            missing = sorted({"x", "y", "z"} - groups[k])
            raise ProbcalError(None, f"marker group {k}: columns {', '.join(c + k for c in missing)} "
                               f"missing")
        out.append(MarkerColumns(f"{prefix}{k}", (f"x{k}", f"y{k}", f"z{k}")))
    return out


#: units a command-line quantity may carry beyond the dataset units of docs/format.md
QUANTITY_LENGTHS = {**LENGTH_TO_SI, "cm": 1e-2, "um": 1e-6}
QUANTITY_ANGLES = {**ANGLE_TO_SI, "mrad": 1e-3, "urad": 1e-6}
#: a command-line quantity: a number and an optional unit (groups: number, unit)
QUANTITY = re.compile(r"\s*([-+0-9.eE]+)\s*([a-z]*)\s*")


def parse_quantity(text, kind: str, default_unit: str) -> float:
    """``"0.2mm"``, ``"0.5mrad"``, ``"0.05deg"`` or a bare number (in ``default_unit``)
    -> SI float. ``kind``: 'length' or 'angle'."""
    table = QUANTITY_LENGTHS if kind == "length" else QUANTITY_ANGLES
    m = QUANTITY.fullmatch(str(text))
    unit = (m.group(2) if m else "") or default_unit
    try:
        value = float(m.group(1)) if m else float("nan")
    except ValueError:
        value = float("nan")
    if unit not in table or not np.isfinite(value):
        raise ProbcalError(None, f"{text!r} is not {'an' if kind[0] in 'aeiou' else 'a'} {kind} (a number, optionally with a "
                           f"unit: {', '.join(table)})")
    return value * table[unit]


def _read_wide_csv(path: Path) -> tuple[pd.DataFrame, list[int]]:
    """The CSV (comma-separated, '.' decimals) and the file line of each data row. Header
    names are stripped; empty or repeated names, rows with more fields than the header
    (beyond empty trailing ones: a delimiter at the end of each line), and a file that
    reads as one column (another separator) are one-line DatasetErrors."""
    if path.is_dir():
        raise DatasetError(path, "is a folder, not a CSV file")
    if not path.is_file():
        raise DatasetError(path, "file not found")
    header = read_header(path)                    # stripped, BOM skipped
    while len(header) > 1 and header[-1] == "":    # a delimiter at the end of the line
        header.pop()
    check_header_names(header, path)
    lines, rows = [], []
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        started = False
        for row in reader:
            if not row or not any(cell.strip() for cell in row):
                continue
            if not started:                       # the header
                started = True
                continue
            if len(row) > len(header):
                if any(cell.strip() for cell in row[len(header):]):
                    raise DatasetError(path, f"line {reader.line_num}: {len(row)} fields, "
                                             f"the header has {len(header)}")
                row = row[:len(header)]
            elif len(row) < len(header):
                raise DatasetError(path, f"line {reader.line_num}: {len(row)} fields, the "
                                         f"header has {len(header)}")
            lines.append(reader.line_num)
            rows.append([cell.strip() for cell in row])
    if not rows:
        raise DatasetError(path, "no data rows")
    raw = pd.DataFrame(rows, columns=header).replace("", np.nan)
    return raw, lines


def read_wide(csv_path, arm: Arm, *, markers="auto", joint_map: dict | None = None,
              tracker: str = "tracker", length_unit: str = "m", angle_unit: str = "rad",
              pose_column: str | None = None, marker_prefix: str = "p",
              skip_nan: bool = False) -> pd.DataFrame:
    """A wide CSV -> the SI ``poses`` table of docs/format.md (one row per pose and marker).

    ``markers``: "auto" (groups ``x<k>,y<k>,z<k>`` named ``<marker_prefix><k>``) or a list
    of :class:`MarkerColumns` / spec strings ``"p1=x1,y1,z1"``. ``joint_map``: {arm joint:
    CSV column}; unmapped arm joints are read from the column of their own name.
    ``pose_column``: integer pose ids from this column (default: the row number, from 0).
    ``skip_nan``: drop poses with a missing joint reading and markers with a missing
    coordinate instead of raising. Columns: ``pose, <arm joints>, x, y, z,
    [qw, qx, qy, qz], tracker, marker``. Raises DatasetError naming the CSV.
    """
    path = Path(csv_path)
    try:
        units = Units(length_unit, angle_unit)
    except UnitError as e:
        raise ProbcalError(None, str(e)) from None
    raw, lines = _read_wide_csv(path)

    def line(row: int) -> str:
        return f"line {lines[row]}"
    joint_map = dict(joint_map or {})
    unknown = [j for j in joint_map if j not in arm.joint_names]
    if unknown:
        raise DatasetError(path, f"--joint-map names {', '.join(map(repr, unknown))}, not "
                           f"joints of arm {arm.name!r} ({', '.join(arm.joint_names)})")
    joint_cols = [joint_map.get(j, j) for j in arm.joint_names]
    if markers == "auto":
        try:
            mk = detect_marker_groups(raw.columns, marker_prefix)
        except ProbcalError as e:
            raise DatasetError(path, e.message) from None
        if not mk:
            raise DatasetError(path, "no marker columns x<k>, y<k>, z<k> found; name them "
                               "with --markers NAME=X,Y,Z")
    else:
        mk = [m if isinstance(m, MarkerColumns) else parse_marker_spec(m) for m in markers]
    if not mk:
        raise DatasetError(path, "no markers given")
    names = [m.name for m in mk]
    if len(set(names)) != len(names):
        raise DatasetError(path, f"duplicate marker names {names}")
    if len({m.has_orientation for m in mk}) > 1:
        raise DatasetError(path, "either every marker has an orientation (7 columns) or "
                           "none has")
    owner = {}
    for m in mk:
        for c in m.columns:
            if c in owner and owner[c] != m.name:
                raise DatasetError(path, f"markers {owner[c]!r} and {m.name!r} both read "
                                         f"column {c!r}: each marker has its own columns")
            owner[c] = m.name
    clash = [c for c in owner if c in joint_cols or c == pose_column]
    if clash:
        raise DatasetError(path, f"marker {owner[clash[0]]!r} reads column {clash[0]!r}, "
                                 f"which is also a joint or pose column")
    needed = joint_cols + [c for m in mk for c in m.columns] + ([pose_column] if pose_column
                                                                else [])
    missing = [c for c in dict.fromkeys(needed) if c not in raw.columns]
    if missing:
        raise DatasetError(path, f"missing columns {', '.join(map(repr, missing))} (the CSV "
                           f"has {', '.join(map(repr, map(str, raw.columns)))})")

    def numeric(col) -> np.ndarray:
        values = pd.to_numeric(raw[col], errors="coerce").to_numpy(dtype=float)
        written_nan = raw[col].astype(str).str.strip().str.lower().eq("nan").to_numpy()
        bad = np.isnan(values) & raw[col].notna().to_numpy() & ~written_nan   # 'nan': missing
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DatasetError(path, f"{line(row)}, column {col!r}: {raw[col].iloc[row]!r} "
                               f"is not a number")
        if np.isinf(values).any():
            row = int(np.flatnonzero(np.isinf(values))[0])
            raise DatasetError(path, f"{line(row)}, column {col!r}: not finite")
        return values

    scale = joint_scales(arm, units)
    q = np.column_stack([numeric(c) * s for c, s in zip(joint_cols, scale)])
    if pose_column:
        ids = numeric(pose_column)
        if np.isnan(ids).any() or np.any(ids != np.round(ids)):
            raise DatasetError(path, f"pose column {pose_column!r} must hold integers")
        if len(np.unique(ids)) != len(ids):
            raise DatasetError(path, f"pose column {pose_column!r} repeats an id")
        ids = ids.astype(int)
    else:
        ids = np.arange(len(raw))
    keep_pose = ~np.isnan(q).any(axis=1)
    if not keep_pose.all() and not skip_nan:
        row = int(np.flatnonzero(~keep_pose)[0])
        col = joint_cols[int(np.flatnonzero(np.isnan(q[row]))[0])]
        raise DatasetError(path, f"{line(row)}, column {col!r}: missing joint reading "
                           f"(use --skip-nan to drop such poses)")
    _check_limits(q, arm, joint_cols, units, path)
    blocks = []
    for m in mk:
        xyz = np.column_stack([numeric(c) for c in m.columns[:3]]) * units.length_scale
        cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
        values = xyz
        if m.has_orientation:
            quat = np.column_stack([numeric(c) for c in m.columns[3:]])
            norm = np.linalg.norm(quat, axis=1)
            bad = np.flatnonzero(np.isfinite(norm) & (np.abs(norm - 1.0) > 1e-3))
            if bad.size:
                raise DatasetError(path, f"{line(bad[0])}, marker {m.name!r}: the "
                                   f"quaternion has norm {norm[bad[0]]:.6g}, not 1")
            quat = quat / norm[:, None]
            cols.update(qw=quat[:, 0], qx=quat[:, 1], qy=quat[:, 2], qz=quat[:, 3])
            values = np.column_stack([xyz, quat])
        ok = keep_pose & ~np.isnan(values).any(axis=1)
        if not (ok | ~keep_pose).all() and not skip_nan:
            row = int(np.flatnonzero(~ok & keep_pose)[0])
            col = m.columns[int(np.flatnonzero(np.isnan(values[row]))[0])]
            raise DatasetError(path, f"{line(row)}, column {col!r}: missing marker "
                               f"coordinate (use --skip-nan to drop such markers)")
        block = pd.DataFrame({"pose": ids, **{j: q[:, i] for i, j in
                                              enumerate(arm.joint_names)}, **cols})
        block["tracker"] = tracker
        block["marker"] = m.name
        block["_row"] = np.arange(len(raw))
        blocks.append(block[ok])
    out = pd.concat(blocks, ignore_index=True)
    if out.empty:
        raise DatasetError(path, "no complete measurement left after dropping missing values")
    out = out.sort_values(["_row", "marker"], key=_marker_order(names), kind="stable")
    out = out.drop(columns="_row").reset_index(drop=True)
    out.attrs["csv_rows"] = len(raw)
    out.attrs["rows_skipped"] = int((~keep_pose).sum())            # a joint reading missing
    out.attrs["readings_skipped"] = int(keep_pose.sum()) * len(mk) - len(out)   # a coordinate
    return out


def _check_limits(q: np.ndarray, arm: Arm, joint_cols, units: Units, path) -> None:
    """Readings (SI) within the arm's stated limits, as loading checks them
    (:func:`probcal.dataset.beyond_limits`): beyond is a wrong --angle-unit /
    --length-unit or a bad cell."""
    from probcal.dataset import beyond_limits, limits_text

    hit = beyond_limits(q, arm)
    if hit is not None:
        i, j = hit
        raise DatasetError(path, f"line {i + 2}, column {joint_cols[j]!r}: "
                                 f"{limits_text(arm, j, q[i, j], units)}")


def _marker_order(names):
    rank = {n: i for i, n in enumerate(names)}

    def key(col):
        return col.map(rank) if col.name == "marker" else col
    return key


def import_wide(csv_path, arm: Arm, out=None, *, sensors=None, frames=None,
                **read_kwargs):
    """Build (and with ``out``, write) a dataset from a wide CSV; returns the Dataset.

    ``sensors``: a :class:`probcal.dataset.Sensors` (default: the documented defaults);
    ``frames``: nominal :class:`probcal.dataset.Frames` (default: identity). Other keyword
    arguments go to :func:`read_wide`. ``out`` is the dataset folder to write.
    """
    from probcal import dataset as ds

    poses = read_wide(csv_path, arm, **read_kwargs)
    nominal = frames if frames is not None else ds.Frames()
    ds.check_position_scale(poses, arm, nominal, Path(csv_path), poses=True,
                            stated=f"--length-unit's ({read_kwargs.get('length_unit', 'm')})")
    data = ds.Dataset(arm=arm, frames=frames if frames is not None else ds.Frames(),
                      sensors=sensors if sensors is not None else ds.default_sensors(),
                      poses=poses, circles=None, wrenches=None)
    if out is not None:
        ds.write(data, out)
        data = replace(data, path=Path(out))
    return data
