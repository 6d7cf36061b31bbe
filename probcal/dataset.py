"""Read, validate and write a dataset folder (the docs/format.md layout).

A dataset is a folder::

    arm.yaml        required   nominal model: name, units, joints (probcal.model.arm)
    frames.yaml     optional   nominal nuisance frames; missing ones start from identity
    sensors.yaml    optional   noise of each measurement file; missing keys get defaults
    poses.csv       \\
    circles.csv      > at least one: open loop, circle point analysis, Jacobian measurement
    wrenches.csv    /
    truth/arm.yaml, truth/frames.yaml   optional: the model that generated synthetic data
    truth/deflection.yaml               optional: its joint deflection (probcal.model.deflection)

Units. ``arm.yaml``'s ``units: {length: m|mm, angle: rad|deg}`` (default m, rad) sets the
unit of every length and angle in every file of the dataset. :func:`load` returns
everything in SI (m, rad); :func:`write` writes in ``dataset.arm.units``. Per column:
revolute joint readings are angles, prismatic ones lengths; ``x, y, z`` lengths;
quaternions, ``tau_<joint>`` (N m, or N for a prismatic joint), ``fx, fy, fz`` (N) and
``mx, my, mz`` (N m) are never scaled. Sigmas: ``position_sigma`` length,
``orientation_sigma`` angle, ``joints.sigma`` angle (revolute joints),
``joints.prismatic_sigma`` length (prismatic joints; a probcal extension), wrench and
torque sigmas unscaled.

Frames (SI 4x4, ``A2B`` = pose of A in B): ``Frames.trackers[name]`` is base2tracker
(arm frame 0 in the tracker frame), ``Frames.markers[name]`` marker2last (marker in the
last link frame n), ``Frames.ft_sensor`` sensor2base (force/torque frame F in frame 0).
A marker written without ``rpy`` is a point marker: identity rotation, and its name is
kept in ``Frames.point_markers`` so that it is written back without ``rpy``. After
:func:`load` every tracker and marker named in a CSV has a frame (identity when
frames.yaml does not give one) and ``ft_sensor`` is set (identity by default) when
wrenches.csv is present.

Default noise (``default_sensors()``, used for every key sensors.yaml leaves out),
chosen for current lab equipment:

=================================  ==========================  =========================
key                                 default                     typical device
=================================  ==========================  =========================
poses/circles ``position_sigma``    0.05 mm (5e-5 m)            laser tracker, optical CMM
poses/circles ``orientation_sigma`` 0.01 deg (1.745e-4 rad)     6-DoF tracker probe
wrenches ``torque_sigma``           0.05 N m                    joint torque sensing
wrenches ``force_sigma``            0.1 N                       6-axis F/T sensor
wrenches ``moment_sigma``           0.005 N m                   6-axis F/T sensor
joints ``sigma``                    0.001 deg (1.745e-5 rad)    17-20 bit rotary encoder
joints ``prismatic_sigma``          0.001 mm (1e-6 m)           linear encoder
=================================  ==========================  =========================

Loaded tables (pandas, SI, RangeIndex, no NaN in any numeric column):
- poses:    pose, <joints>, x, y, z, [qw, qx, qy, qz], tracker, marker, [extra columns]
- circles:  sweep, pose, <joints>, x, y, z, [qw, qx, qy, qz], tracker, marker, [extra]
- wrenches: trial, <joints>, tau_<joint>..., fx, fy, fz, mx, my, mz, [extra]
``pose`` and ``trial`` are int64 when every value is an integer, else strings; ``sweep``,
``tracker`` and ``marker`` are strings (tracker and marker default to the file stem).
Quaternions are normalised to unit norm. Columns that are not part of the format and do
not look like a joint are carried through unchanged (not scaled, not validated).

Every problem raises :class:`~probcal.errors.DatasetError`, one line naming the file
(and the column and 1-based *data row*, header excluded, where relevant).
"""
from __future__ import annotations

import csv
import os
import re
import shutil
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pandas as pd
import yaml

from probcal.errors import DatasetError, ProbcalError
from probcal.model.arm import Arm, joint_scales, joints_differ
from probcal.spatial import matrix_to_rpy, pose_to_transform
from probcal.units import Units, UnitError

__all__ = [
    "DatasetError", "Frames", "Sensors", "Dataset", "load", "write", "default_sensors",
    "read_yaml", "write_yaml_atomic", "write_csv_atomic", "atomic_folder",
    "pose_dict", "transform_from_pose_dict", "MEASUREMENT_FILES", "METHODS",
]

MEASUREMENT_FILES = ("poses", "circles", "wrenches")
METHODS = {"poses": "open-loop", "circles": "cpa", "wrenches": "jmm"}
XYZ = ("x", "y", "z")
QUAT = ("qw", "qx", "qy", "qz")
WRENCH = ("fx", "fy", "fz", "mx", "my", "mz")
ID_COLUMNS = {"poses": ("pose",), "circles": ("sweep", "pose"), "wrenches": ("trial",)}
NAME_COLUMNS = ("tracker", "marker")
SWEEP_TOLERANCE = 1e-12  # relative; readings within a sweep / clamp must be equal


# ---------------------------------------------------------------------------------------
# YAML: floats like 1e-3 (YAML 1.1 reads them as strings), duplicate keys are errors,
# output is block style at the top with short mappings and lists in flow style.
class _Loader(yaml.SafeLoader):
    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


class _FlowList(list):
    pass


class _FlowMap(dict):
    pass


class _Dumper(yaml.SafeDumper):
    def ignore_aliases(self, data):
        return True


_Dumper.add_representer(_FlowList, lambda d, v: d.represent_sequence(
    "tag:yaml.org,2002:seq", v, flow_style=True))
_Dumper.add_representer(_FlowMap, lambda d, v: d.represent_mapping(
    "tag:yaml.org,2002:map", v, flow_style=True))


def _is_scalar(v) -> bool:
    return v is None or isinstance(v, (str, bool, int, float))


def _plain(x, depth: int = 0):
    """Plain Python types for YAML; leaf mappings below the top and scalar lists flow."""
    if isinstance(x, dict):
        items = {str(k): _plain(v, depth + 1) for k, v in x.items()}
        leaf = all(_is_scalar(v) or isinstance(v, _FlowList) for v in items.values())
        return _FlowMap(items) if depth > 0 and items and leaf else items
    if isinstance(x, (list, tuple, np.ndarray)):
        items = [_plain(v, depth + 1) for v in x]
        return _FlowList(items) if all(_is_scalar(v) for v in items) else items
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x)
    if isinstance(x, Path):
        return str(x)
    if _is_scalar(x):
        return x
    raise TypeError(f"cannot write {type(x).__name__} to YAML")


def _dump_yaml(data) -> str:
    return yaml.dump(_plain(data), Dumper=_Dumper, sort_keys=False, width=4096,
                     allow_unicode=True, default_flow_style=False)


def read_text(file: str | Path) -> str:
    """A UTF-8 text file's contents (a byte-order mark dropped); DatasetError naming it
    when it is missing, a folder, unreadable or not UTF-8."""
    file = Path(file)
    try:
        return file.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DatasetError(file, "file not found") from None
    except IsADirectoryError:
        raise DatasetError(file, "is a folder, not a file") from None
    except UnicodeDecodeError:
        raise DatasetError(file, "not a UTF-8 text file") from None
    except OSError as e:
        raise DatasetError(file, f"cannot read: {e.strerror or e}") from None


def read_yaml(file: str | Path) -> Any:
    """Parse a YAML file; DatasetError for a missing, unreadable, empty or invalid file."""
    file = Path(file)
    text = read_text(file)
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        kind = "YAML error" if isinstance(e, yaml.constructor.ConstructorError) \
            else "YAML syntax error"
        raise DatasetError(file, f"{kind}{where}: {e.problem or e.context}") from None
    except yaml.YAMLError as e:
        raise DatasetError(file, f"YAML syntax error: {e}") from None
    except RecursionError:
        raise DatasetError(file, "YAML nested too deeply to read") from None
    if data is None:
        raise DatasetError(file, "file is empty")
    return data


def _regular_target(path: Path) -> Path:
    """Where an atomic write of ``path`` lands: a symbolic link's target (the link stays),
    else ``path``; a DatasetError when that is something other than a regular file (a
    named pipe or a device would be replaced by the rename, not written)."""
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    if path.exists() and not path.is_file() and not path.is_dir():
        raise DatasetError(path, "is not a regular file (a pipe, socket or device); write "
                                 "to a file")
    return path


def write_text_atomic(path: str | Path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` (UTF-8 unless told, ``\n`` line ends) next to ``path`` and rename it
    into place: readers see the old or the new file, never a partial one. Missing parent
    folders are created; a symbolic link is written through (its target replaced); a pipe
    or device is refused."""
    path = _regular_target(Path(path))
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:12]}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "w", encoding=encoding, newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _remove_quietly(tmp)
        raise DatasetError(path, f"cannot write: {e.strerror or e}") from None
    except BaseException:
        _remove_quietly(tmp)
        raise


def _remove_quietly(path: Path) -> None:
    """Remove a temporary file if it is there; never raise (the caller's error is the one
    to report: a parent that is a file makes the unlink fail too)."""
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def write_yaml_atomic(path: str | Path, data) -> None:
    """Write ``data`` (dicts, lists, numbers, numpy scalars/arrays) as YAML, atomically.

    Floats keep full precision (repr round trip). The file is written next to ``path``
    and renamed into place, so readers see the old or the new file, never a partial one.
    """
    write_text_atomic(Path(path), _dump_yaml(data))


def _csv_text(df: pd.DataFrame, index: bool = False) -> str:
    return df.to_csv(index=index, lineterminator="\n")


def write_csv_atomic(path: str | Path, df: pd.DataFrame, index: bool = False) -> None:
    """Write ``df`` as CSV (floats as repr, so they round trip exactly), atomically.

    With ``index=True`` the index is the first column (its header is the index name,
    empty when the index has none: the layout of a result's ``covariance.csv``).
    """
    write_text_atomic(Path(path), _csv_text(df, index=index))


def present(path: str | Path) -> bool:
    """Whether an optional file is there: False when nothing is, True for a file, and a
    DatasetError for anything else (a folder of that name is not the file left out)."""
    path = Path(path)
    if not path.exists():
        return False
    if not path.is_file():
        raise DatasetError(path, "is not a file")
    return True


def check_replaceable(path: str | Path, marker: str = "arm.yaml", foreign: tuple = (),
                      own: tuple | None = None) -> None:
    """Raise DatasetError unless :func:`atomic_folder` may write ``path`` (its rules)."""
    path = Path(path)
    if path.is_symlink():
        raise DatasetError(path, f"is a symbolic link (to {path.resolve()}); give the folder "
                                 f"itself, or a new name")
    if path.exists() and not path.is_dir():
        raise DatasetError(path, "exists and is not a folder")
    owner = path.absolute().parent
    if path.name == "truth" and any((owner / f"{k}.csv").is_file() for k in MEASUREMENT_FILES):
        raise DatasetError(path, f"is the truth/ folder of the dataset {owner}; write "
                                 f"elsewhere")
    parent = next((p for p in path.resolve().parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise DatasetError(path, f"cannot create the folder: {parent} is a file, not a folder")
    if path.is_dir() and any(path.iterdir()) and not (path / marker).is_file():
        raise DatasetError(path, f"folder exists, is not empty and has no {marker}; "
                                 f"refusing to replace it")
    for name, what in foreign:
        if (path / name).is_file():
            raise DatasetError(path, f"is {what} (it has {name}); refusing to replace it: "
                                     f"write to another folder")
    if own is not None and path.is_dir():
        entries, what = own
        extra = sorted(str(p.relative_to(path)) for p in path.rglob("*")
                       if p.is_file() and str(p.relative_to(path).as_posix()) not in entries)
        if extra:
            names = ", ".join(extra[:3]) + (f" and {len(extra) - 3} more" if len(extra) > 3
                                             else "")
            raise DatasetError(path, f"holds {names}, which probcal does not write in a "
                                     f"{what}; refusing to replace the folder (it would "
                                     f"delete {'them' if len(extra) > 1 else 'it'}): move "
                                     f"{'them' if len(extra) > 1 else 'it'} or write to "
                                     f"another folder")


def _check_parents(path: Path, option: str) -> None:
    """The nearest existing parent of ``path`` must be a folder, not a file."""
    for parent in path.resolve().parents:
        if parent.exists():
            if not parent.is_dir():
                raise DatasetError(path, f"{option}: {parent} is a file, not a folder")
            break


def check_file_target(path: str | Path, option: str = "--out") -> None:
    """Raise DatasetError unless a file can be written at ``path``: not a folder, and the
    nearest existing parent a folder, not a file."""
    path = Path(path)
    try:
        if path.is_dir():
            raise DatasetError(path, f"{option} is a directory; give a file name")
        _regular_target(path)
        _check_parents(path, option)
    except OSError as e:                          # a name too long, for example
        raise DatasetError(path, f"{option}: {e.strerror or e}") from None


def check_figure_folder(path: str | Path, option: str = "--png") -> None:
    """Raise DatasetError unless figures can be written into the folder ``path``: not a
    file, not a dataset or result folder, creatable."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DatasetError(path, f"{option} must be a folder; it is a file")
    if (path / "arm.yaml").is_file():
        raise DatasetError(path, f"{option} is a dataset or result folder; give another")
    _check_parents(path, option)


def owning_folder(path: str | Path, *, arm_yaml_counts: bool = True
                  ) -> tuple[Path, str, str] | None:
    """(folder, kind, file) when ``path`` is one of the own files (:data:`DATASET_OWN`,
    :data:`RESULT_OWN`, truth/ ones included) of a probcal dataset or result folder: one
    holding a measurement file or parameters.csv (or, with ``arm_yaml_counts``, an
    arm.yaml); else None."""
    path = Path(path).absolute()
    # truth/arm.yaml before arm.yaml: the outermost folder is named
    for rel in sorted(set(DATASET_OWN[0] + RESULT_OWN[0]), key=lambda r: -len(Path(r).parts)):
        parts = Path(rel).parts
        if len(path.parts) <= len(parts) or path.parts[-len(parts):] != parts:
            continue
        folder = path.parents[len(parts) - 1]
        kind = folder_kind(folder) or (
            "dataset" if arm_yaml_counts and (folder / "arm.yaml").is_file() else None)
        if kind:
            return folder, kind, rel
    return None


def folder_kind(folder: str | Path) -> str | None:
    """'result' for a folder holding parameters.csv, 'dataset' for one holding a
    measurement file, else None."""
    folder = Path(folder)
    if (folder / "parameters.csv").is_file():
        return "result"
    if any((folder / f"{k}.csv").is_file() for k in MEASUREMENT_FILES):
        return "dataset"
    return None


def check_output_file(path: str | Path, option: str = "--out") -> None:
    """Raise DatasetError unless a single output file may be written at ``path``
    (:func:`check_file_target`) and it is not one of the files of a dataset or result
    folder (evaluate's errors.csv written over a result's parameters.csv or
    deflection.yaml, or a dataset's truth/arm.yaml, for example)."""
    path = Path(path)
    check_file_target(path, option)
    owner = owning_folder(path)
    if owner is not None:
        folder, kind, rel = owner
        raise DatasetError(path, f"{option} would overwrite the {rel} of the probcal {kind} "
                                 f"folder {folder}; write elsewhere")


def check_not_input(path: str | Path, inputs, option: str = "--out") -> None:
    """Raise DatasetError if the output ``path`` is one of a command's input files
    (``inputs``: (name, path or None) pairs), which writing would destroy."""
    target = Path(path).resolve()
    for name, given in inputs:
        if given is not None and Path(given).is_file() and Path(given).resolve() == target:
            raise DatasetError(path, f"{option} is {name}, an input of this command: write "
                                     f"elsewhere")


def check_png_target(path: str | Path, option: str = "--plot", others: dict | None = None
                     ) -> None:
    """Raise DatasetError unless a PNG figure may be written at ``path``: a ``.png`` name,
    :func:`check_output_file`'s rules, and none of ``others`` (option -> path: the
    command's other outputs, e.g. ``{"--out": "errors.csv"}``)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise DatasetError(path, f"{option} writes a PNG image: give a file name ending "
                                 f"in .png")
    check_output_file(path, option)
    for other_option, other in (others or {}).items():
        if other is not None and Path(other).resolve() == path.resolve():
            raise DatasetError(path, f"{option} and {other_option} are the same file; "
                                     f"give two names")


#: what :func:`write` will not replace, and what :func:`probcal.results.write_result` will not
NOT_A_DATASET = (("parameters.csv", "a calibration result"),)
NOT_A_RESULT = tuple((f"{k}.csv", "a dataset") for k in MEASUREMENT_FILES)
#: the files a dataset folder and a result folder may hold (paths inside the folder): an
#: existing folder holding anything else (a parent folder of datasets that happens to hold
#: an arm.yaml, a report saved in a result) is never replaced
DATASET_OWN = (("arm.yaml", "frames.yaml", "sensors.yaml", "poses.csv", "circles.csv",
                "wrenches.csv", "truth/arm.yaml", "truth/frames.yaml", "truth/deflection.yaml"),
               "dataset")
RESULT_OWN = (("arm.yaml", "frames.yaml", "parameters.csv", "covariance.csv",
               "prediction_covariance.csv", "residuals.csv", "deflection.yaml", "fit.yaml"),
              "result")


@contextmanager
def atomic_folder(path: str | Path, marker: str = "arm.yaml", foreign: tuple = (),
                  own: tuple | None = None) -> Iterator[Path]:
    """Build a folder in a temporary sibling and move it to ``path`` when the block ends.

    Yields the temporary folder to fill. On success an existing ``path`` is replaced
    only after the new folder is complete; if the block raises, ``path`` is untouched
    and the temporary folder removed. To avoid deleting unrelated data, an existing
    non-empty folder without ``marker`` (default ``arm.yaml``) is never replaced, nor one
    holding a file of ``foreign`` ((file name, what such a folder is) pairs: a dataset is
    not replaced by a result, nor a result by a dataset), nor one holding a file not among
    ``own`` ((paths, what the folder is): :data:`DATASET_OWN`, :data:`RESULT_OWN`).
    """
    path = Path(path)
    check_replaceable(path, marker, foreign, own)
    token = uuid.uuid4().hex[:12]
    tmp = path.parent / f".{path.name}.tmp-{token}"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    except OSError as e:
        raise DatasetError(path, f"cannot create folder: {e.strerror or e}") from None
    try:
        yield tmp
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        where = Path(e.filename) if e.filename else tmp
        where = path / where.relative_to(tmp) if where.is_relative_to(tmp) else where
        raise DatasetError(where, f"cannot write: {e.strerror or e}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = path.parent / f".{path.name}.old-{token}"
    moved = False
    try:
        if path.exists():
            os.rename(path, old)
            moved = True
        os.rename(tmp, path)
    except OSError as e:
        if moved and not path.exists():
            os.rename(old, path)
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(path, f"cannot replace folder: {e.strerror or e}") from None
    if moved:
        shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------------------
# Poses {xyz, rpy}
def _number(v, file, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise DatasetError(file, f"{where} must be a number, got {v!r}")
    v = float(v)
    if not np.isfinite(v):
        raise DatasetError(file, f"{where} must be finite, got {v!r}")
    return v


def _vector3(v, file, where: str) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise DatasetError(file, f"{where} must be a list of 3 numbers, got {v!r}")
    return np.array([_number(x, file, f"{where}[{i}]") for i, x in enumerate(v)])


def pose_dict(T, units: Units, rpy: bool = True) -> dict:
    """``{xyz: [...], rpy: [...]}`` of a 4x4 SI transform in ``units`` (``rpy=False``
    omits the rotation, as for a point marker)."""
    T = np.asarray(T, dtype=float)
    out = {"xyz": [float(v) / units.length_scale + 0.0 for v in T[:3, 3]]}  # + 0.0: no -0.0
    if rpy:
        out["rpy"] = [float(v) / units.angle_scale + 0.0 for v in matrix_to_rpy(T[:3, :3])]
    return out


def transform_from_pose_dict(d, units: Units, file, where: str = "pose") -> np.ndarray:
    """The 4x4 SI transform of a ``{xyz, rpy}`` mapping written in ``units``.

    A missing ``xyz`` or ``rpy`` is zero. ``where`` names the entry in error messages,
    e.g. ``trackers.poses``.
    """
    if not isinstance(d, dict):
        raise DatasetError(file, f"{where} must be a mapping "
                                 f"{{xyz: [x, y, z], rpy: [roll, pitch, yaw]}}, got {d!r}")
    extra = sorted(str(k) for k in set(d) - {"xyz", "rpy"})
    if extra:
        raise DatasetError(file, f"{where}: unknown keys {extra} (use xyz and rpy)")
    xyz = _vector3(d.get("xyz", [0.0, 0.0, 0.0]), file, f"{where}.xyz") * units.length_scale
    rpy = _vector3(d.get("rpy", [0.0, 0.0, 0.0]), file, f"{where}.rpy") * units.angle_scale
    return pose_to_transform(xyz, rpy)


# ---------------------------------------------------------------------------------------
@dataclass
class Frames:
    """Nuisance frames, SI 4x4: trackers base2tracker, markers marker2last,
    ft_sensor sensor2base. ``point_markers``: markers given without ``rpy``."""

    trackers: dict[str, np.ndarray] = field(default_factory=dict)
    markers: dict[str, np.ndarray] = field(default_factory=dict)
    ft_sensor: np.ndarray | None = None
    point_markers: set[str] = field(default_factory=set)

    @classmethod
    def from_dict(cls, data, units: Units, file) -> "Frames":
        """Read the frames.yaml mapping (written in ``units``)."""
        if not isinstance(data, dict):
            raise DatasetError(file, "must be a mapping with trackers, markers, ft_sensor")
        extra = sorted(str(k) for k in set(data) - {"trackers", "markers", "ft_sensor"})
        if extra:
            raise DatasetError(file, f"unknown keys {extra} (use trackers, markers, ft_sensor)")
        out = cls()
        for section in ("trackers", "markers"):
            entries = data.get(section) or {}
            if not isinstance(entries, dict):
                raise DatasetError(file, f"{section} must be a mapping of name -> "
                                         f"{{xyz, rpy}}")
            for name, pose in entries.items():
                T = transform_from_pose_dict(pose, units, file, f"{section}.{name}")
                getattr(out, section)[str(name)] = T
                if section == "markers" and "rpy" not in pose:
                    out.point_markers.add(str(name))
        if data.get("ft_sensor") is not None:
            out.ft_sensor = transform_from_pose_dict(data["ft_sensor"], units, file,
                                                     "ft_sensor")
        return out

    def to_dict(self, units: Units) -> dict:
        """The frames.yaml mapping in ``units``."""
        out = {}
        if self.trackers:
            out["trackers"] = {k: pose_dict(T, units) for k, T in self.trackers.items()}
        if self.markers:
            out["markers"] = {k: pose_dict(T, units, rpy=k not in self.point_markers)
                              for k, T in self.markers.items()}
        if self.ft_sensor is not None:
            out["ft_sensor"] = pose_dict(self.ft_sensor, units)
        return out


SENSOR_KEYS = {  # section -> key -> unit kind
    "poses": {"position_sigma": "length", "orientation_sigma": "angle"},
    "circles": {"position_sigma": "length", "orientation_sigma": "angle"},
    "wrenches": {"torque_sigma": "none", "force_sigma": "none", "moment_sigma": "none"},
    "joints": {"sigma": "angle", "prismatic_sigma": "length"},
}
#: SI bounds of a plausible sigma per unit kind (beyond them the whitening over- or
#: underflows, and the value is almost surely in a wrong unit): m, rad, N or N m
SIGMA_BOUNDS = {"length": (1e-12, 100.0), "angle": (1e-12, np.pi),
                "none": (1e-12, 1e6)}
_DEFAULT_SIGMAS = {
    "poses": {"position_sigma": 5e-5, "orientation_sigma": np.deg2rad(0.01)},
    "circles": {"position_sigma": 5e-5, "orientation_sigma": np.deg2rad(0.01)},
    "wrenches": {"torque_sigma": 0.05, "force_sigma": 0.1, "moment_sigma": 0.005},
    "joints": {"sigma": np.deg2rad(0.001), "prismatic_sigma": 1e-6},
}


@dataclass
class Sensors:
    """Noise standard deviations, SI (m, rad, N, N m); every key of SENSOR_KEYS present."""

    poses: dict
    circles: dict
    wrenches: dict
    joints: dict
    #: "section.key" of each sigma sensors.yaml gave (the others are the defaults)
    given: frozenset = field(default=frozenset(), compare=False)

    def joint_sigmas(self, arm: Arm) -> np.ndarray:
        """(n,) joint reading sigma per joint: rad for revolute, m for prismatic."""
        return np.array([self.joints["prismatic_sigma"] if j.is_prismatic
                         else self.joints["sigma"] for j in arm.joints])

    @classmethod
    def from_dict(cls, data, units: Units, file) -> "Sensors":
        """Read the sensors.yaml mapping (in ``units``); missing keys take the defaults."""
        if not isinstance(data, dict):
            raise DatasetError(file, "must be a mapping with poses, circles, wrenches, joints")
        extra = sorted(str(k) for k in set(data) - set(SENSOR_KEYS))
        if extra:
            raise DatasetError(file, f"unknown sections {extra} (use {', '.join(SENSOR_KEYS)})")
        out = default_sensors()
        for section, keys in SENSOR_KEYS.items():
            given = data.get(section) or {}
            if not isinstance(given, dict):
                raise DatasetError(file, f"{section} must be a mapping of sigmas")
            bad = sorted(str(k) for k in set(given) - set(keys))
            if bad:
                raise DatasetError(file, f"{section}: unknown keys {bad} "
                                         f"(use {', '.join(keys)})")
            for key, value in given.items():
                v = _number(value, file, f"{section}.{key}")
                if v <= 0.0:
                    raise DatasetError(file, f"{section}.{key} must be positive, got {v!r}")
                si, (low, high) = v * units.scale(keys[key]), SIGMA_BOUNDS[keys[key]]
                if not low <= si <= high:
                    unit = {"length": units.length, "angle": units.angle,
                            "none": "N or N m"}[keys[key]]
                    raise DatasetError(file, f"{section}.{key} = {v:g} is not a plausible "
                                             f"sigma ({low / units.scale(keys[key]):g} to "
                                             f"{high / units.scale(keys[key]):g} {unit}): a "
                                             f"wrong unit?")
                getattr(out, section)[key] = si
        return replace(out, given=frozenset(f"{section}.{key}" for section in SENSOR_KEYS
                                            for key in (data.get(section) or {})))

    def defaulted_prismatic_note(self, arm: Arm) -> str | None:
        """A note when sensors.yaml gave the joints' ``sigma`` but not ``prismatic_sigma``
        and the arm has prismatic joints: FORMAT.md's one joint sigma is read as the
        revolute joints' (an angle); the prismatic ones keep the default."""
        prismatic = [j.name for j in arm.joints if j.is_prismatic]
        if not prismatic or "joints.prismatic_sigma" in self.given or \
                "joints.sigma" not in self.given:
            return None
        u = arm.units
        return (f"sensors.yaml gives joints.sigma (the revolute joints', in {u.angle}) but no "
                f"joints.prismatic_sigma: {', '.join(prismatic)} "
                f"{'reads' if len(prismatic) == 1 else 'read'} with the default "
                f"{self.joints['prismatic_sigma'] / u.length_scale:g} {u.length}")

    def to_dict(self, units: Units) -> dict:
        """The sensors.yaml mapping in ``units`` (every key written)."""
        return {section: {k: float(getattr(self, section)[k]) / units.scale(kind)
                          for k, kind in keys.items()}
                for section, keys in SENSOR_KEYS.items()}


def default_sensors() -> Sensors:
    """The documented default noise (module docstring), SI."""
    return Sensors(**{s: {k: float(v) for k, v in d.items()} for s, d in _DEFAULT_SIGMAS.items()})


@dataclass
class Dataset:
    """A loaded dataset, all SI; ``arm.units`` are the units its files are written in."""

    arm: Arm
    frames: Frames
    sensors: Sensors
    poses: pd.DataFrame | None = None
    circles: pd.DataFrame | None = None
    wrenches: pd.DataFrame | None = None
    truth_arm: Arm | None = None
    truth_frames: Frames | None = None
    path: Path | None = None
    truth_deflection: object = None        # probcal.model.deflection.Deflection

    @property
    def methods(self) -> list[str]:
        """The methods the data supports, among "open-loop", "cpa", "jmm"."""
        return [METHODS[k] for k in MEASUREMENT_FILES if getattr(self, k) is not None]


# ---------------------------------------------------------------------------------------
# Tables
def _measurement_columns(kind: str, arm: Arm, quat: bool) -> list[str]:
    if kind == "wrenches":
        return [f"tau_{j}" for j in arm.joint_names] + list(WRENCH)
    return list(XYZ) + (list(QUAT) if quat else [])


def _canonical(kind: str, arm: Arm, quat: bool) -> list[str]:
    """Column order of a table: ids, joints, measurements, names."""
    names = list(NAME_COLUMNS) if kind != "wrenches" else []
    return list(ID_COLUMNS[kind]) + arm.joint_names + _measurement_columns(kind, arm, quat) \
        + names


def _scales(kind: str, arm: Arm) -> dict[str, float]:
    """Column -> factor from file units to SI, for the columns that are scaled."""
    u = arm.units
    out = {j.name: (u.length_scale if j.is_prismatic else u.angle_scale) for j in arm.joints}
    if kind != "wrenches":
        out.update({c: u.length_scale for c in XYZ})
    return out


def _row(i: int) -> str:
    return f"data row {i + 1}"


def _joint_list(arm: Arm) -> str:
    return ", ".join(arm.joint_names)


def _looks_like_joint(col: str, arm: Arm) -> str | None:
    """The joint name an unknown column seems to refer to, or None."""
    if col.startswith("tau_"):
        return col[4:]
    stems = {m.group(1) for m in (re.fullmatch(r"(.*?)\d+", n) for n in arm.joint_names) if m}
    m = re.fullmatch(r"(.*?)\d+", col)
    return col if m and m.group(1) in stems else None


def read_header(file: Path) -> list[str]:
    """The first non-blank CSV row, stripped; one-line DatasetErrors if there is none or
    the file cannot be read as UTF-8 CSV."""
    try:
        with open(file, newline="", encoding="utf-8-sig") as f:
            for row in csv.reader(f):
                if row:
                    return [c.strip() for c in row]
    except UnicodeDecodeError:
        raise DatasetError(file, "not a UTF-8 text file") from None
    except csv.Error as e:
        raise DatasetError(file, f"malformed CSV header: {e}") from None
    except OSError as e:
        raise DatasetError(file, f"cannot read: {e.strerror or e}") from None
    raise DatasetError(file, "file is empty")


def check_header_names(header: list[str], file) -> None:
    """Every column of a CSV header named, and no name twice; not one column holding
    another separator (';', tab, '|')."""
    if len(header) == 1 and any(sep in header[0] for sep in ";\t|"):
        sep = next(c for c in ";\t|" if c in header[0])
        raise DatasetError(file, f"reads as one column: the file seems separated by {sep!r}; "
                                 f"write it comma-separated with '.' decimals")
    for i, c in enumerate(header):
        if not c:
            raise DatasetError(file, f"column {i + 1} has an empty name")
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise DatasetError(file, f"duplicate columns {', '.join(dup)}")


def _check_columns(kind: str, header: list[str], arm: Arm, file) -> tuple[bool, list[str]]:
    """Validate a header; returns (has quaternions, extra columns in file order)."""
    check_header_names(header, file)
    present = set(header)
    quat = [c for c in QUAT if c in present]
    if quat and len(quat) != 4:
        missing = [c for c in QUAT if c not in present]
        raise DatasetError(file, f"has {', '.join(quat)} but not {', '.join(missing)} "
                                 f"(give all of qw, qx, qy, qz or none)")
    known = set(_canonical(kind, arm, bool(quat)))
    extras = [c for c in header if c not in known]
    for c in extras:
        joint = _looks_like_joint(c, arm)
        if joint is not None and joint not in arm.joint_names:
            raise DatasetError(file, f"column {c!r}: unknown joint {joint!r} "
                                     f"(arm.yaml has {_joint_list(arm)})")
    required = [c for c in _canonical(kind, arm, bool(quat)) if c not in NAME_COLUMNS]
    missing = [c for c in required if c not in present]
    if missing:
        raise DatasetError(file, f"missing column{'s' if len(missing) > 1 else ''} "
                                 f"{', '.join(missing)}")
    return bool(quat), extras


#: id and name cells (case-insensitive) that are a stringified missing value: str() of
#: NaN, None and pandas.NA. A short id such as "NA" stays a name.
MISSING_TEXTS = frozenset({"nan", "none", "<na>"})


def check_sensor_name(option: str, name: str) -> None:
    """A ProbcalError (one line, naming ``option``) for a tracker or marker name that a
    dataset could not hold: empty, or one that reads back as a missing value."""
    if not name.strip():
        raise ProbcalError(None, f"{option} must be a name, got an empty one")
    if name.strip().lower() in MISSING_TEXTS:
        raise ProbcalError(None, f"{option} {name!r} reads back as a missing value from "
                                 f"the CSV files: choose another name")


def _id_column(s: pd.Series, name: str, file, integer: bool) -> pd.Series:
    s = s.astype(str).str.strip()
    empty = (s == "").to_numpy()
    if empty.any():
        raise DatasetError(file, f"column {name!r} is empty at {_row(int(np.argmax(empty)))}")
    missing = s.str.lower().isin(MISSING_TEXTS).to_numpy()
    if missing.any():
        i = int(np.argmax(missing))
        raise DatasetError(file, f"column {name!r} reads {s.iloc[i]!r} at {_row(i)}: a missing "
                                 f"value, not a name")
    if integer and s.str.fullmatch(r"[+-]?\d{1,18}").all():  # fits int64
        return s.astype("int64")
    return s


def _numeric(df: pd.DataFrame, columns: list[str], file) -> np.ndarray:
    """(N, m) float values of ``columns``; error at the first empty/non-numeric/NaN/inf."""
    out = np.empty((len(df), len(columns)))
    for k, c in enumerate(columns):
        s = df[c]
        if pd.api.types.is_numeric_dtype(s.dtype) and not pd.api.types.is_bool_dtype(s.dtype):
            out[:, k] = s.to_numpy(dtype=float, na_value=np.nan)
        else:
            out[:, k] = pd.to_numeric(s, errors="coerce").to_numpy(dtype=float, na_value=np.nan)
    bad = ~np.isfinite(out)
    if bad.any():
        i, k = divmod(int(np.argmax(bad)), len(columns))
        c, raw = columns[k], df[columns[k]].iloc[i]
        text = str(raw).strip()
        if pd.isna(raw) or text == "":
            what = "an empty or NaN value"
        elif text.lower() in ("nan", "-nan", "+nan"):
            what = "a NaN value"
        elif np.isinf(out[i, k]) or text.lower().lstrip("+-") in ("inf", "infinity"):
            what = "an infinite value"
        else:
            what = f"a non-numeric value {text!r}"
        raise DatasetError(file, f"column {c!r} has {what} at {_row(i)}")
    return out


def _first_change(values: np.ndarray, ref: np.ndarray, ignore: np.ndarray | None = None):
    """(row, col) of the first entry of ``values`` that differs from ``ref``, or None."""
    changed = np.abs(values - ref) > SWEEP_TOLERANCE * np.maximum(
        1.0, np.maximum(np.abs(values), np.abs(ref)))
    if ignore is not None:
        changed &= ~ignore
    if not changed.any():
        return None
    return divmod(int(np.argmax(changed)), values.shape[1])


#: a reading beyond a joint's arm.yaml limits by more than this share of their width is an
#: error (a wrong unit or a bad reading), not over-travel
LIMIT_MARGIN = 0.1


def beyond_limits(q_si: np.ndarray, arm: Arm) -> tuple[int, int] | None:
    """(row, joint) of the first reading (SI, columns in arm order) beyond its joint's
    stated limits by more than :data:`LIMIT_MARGIN` of their width, or None. Joints
    without limits are not checked."""
    for j, joint in enumerate(arm.joints):
        if joint.limits is None:
            continue
        lo, hi = joint.limits
        m = LIMIT_MARGIN * (hi - lo)
        bad = (q_si[:, j] < lo - m) | (q_si[:, j] > hi + m)
        if bad.any():
            return int(np.argmax(bad)), j
    return None


def limits_text(arm: Arm, j: int, value_si: float, units: Units) -> str:
    """'<value> <unit> is outside the limits of joint '<name>', [lo, hi] <unit>'."""
    joint = arm.joints[j]
    s, unit = ((units.length_scale, units.length) if joint.is_prismatic
               else (units.angle_scale, units.angle))
    lo, hi = joint.limits
    return (f"{value_si / s:.6g} {unit} is outside the limits of joint {joint.name!r}, "
            f"[{lo / s:.6g}, {hi / s:.6g}] {unit} (a wrong unit or a bad reading?)")


def _check_limits(q: np.ndarray, arm: Arm, file) -> None:
    """Joint readings (file units, columns in arm order) within the limits arm.yaml states."""
    scale = joint_scales(arm)
    hit = beyond_limits(q * scale, arm)
    if hit is not None:
        i, j = hit
        raise DatasetError(file, f"{_row(i)}: "
                                 f"{limits_text(arm, j, q[i, j] * scale[j], arm.units)}")


#: rows of one pose whose readings of a joint differ by more than this (rad or m) are not
#: one configuration: far above any reading noise, so rows read with their own noise pass
POSE_SPREAD = 0.1


def _check_pose_rows(pose: pd.Series, q: np.ndarray, arm: Arm, file) -> None:
    """The rows of one pose (several markers) are one configuration: their joint readings
    (file units) agree to :data:`POSE_SPREAD`."""
    scale = joint_scales(arm)
    codes, _ = pd.factorize(pose)
    _, first = np.unique(codes, return_index=True)
    far = np.abs(q - q[first[codes]]) * scale > POSE_SPREAD
    if far.any():
        i, j = divmod(int(np.argmax(far)), q.shape[1])
        raise DatasetError(file, f"pose {pose.iloc[i]}: joint {arm.joint_names[j]!r} reads "
                                 f"{q[i, j]:.6g} at {_row(i)} but {q[first[codes[i]], j]:.6g} "
                                 f"at {_row(int(first[codes[i]]))}: the rows of one pose are "
                                 f"its markers at one configuration (give other poses other "
                                 f"ids)")


#: marker positions that spread more than this many times the farthest the arm and its
#: nominal markers can reach are in another length unit than arm.yaml (mm data, m arm);
#: poses.csv markers that spread less than this share of it are too (m data, mm arm)
SPREAD_FACTOR = 10.0
#: m data with a mm arm (or mm data with a m arm: the only length mix-up, 1000-fold)
#: spread the poses 1000 times less than the arm can, at most 0.05 % of 2 x its reach; a
#: local session (a 12 mm patch of a 2.3 m arm: 0.26 %) stays above 0.1 %
SPREAD_SHARE = 0.001


def check_position_scale(table: pd.DataFrame, arm: Arm, frames: "Frames", file, *,
                         poses: bool, stated: str | None = None) -> None:
    """Each marker's positions (SI) lie within the arm's reach of the base: the largest
    distance from their centre is at most ``2 (sum_j hypot(a_j, |d_j| + travel_j) + |m|)``
    (travel: a prismatic joint's largest reading; m: the nominal marker offset). Beyond
    :data:`SPREAD_FACTOR` times that, or for open-loop ``poses`` within
    :data:`SPREAD_SHARE` of it without the travel (circles may be small), the length unit
    is wrong: a DatasetError naming ``file`` and ``stated``, what set the unit (default
    arm.yaml's; import: its --length-unit)."""
    def reach(with_travel: bool) -> float:
        return sum(float(np.hypot(j.a, abs(j.d) + (float(np.abs(table[j.name]).max())
                                                   if j.is_prismatic and with_travel else 0.0)))
                   for j in arm.joints)

    far, near = reach(True), reach(False)
    s, unit = arm.units.length_scale, arm.units.length
    stated = stated or f"arm.yaml's ({unit})"
    for (tracker, marker), rows in table.groupby(["tracker", "marker"], sort=False):
        P = rows[["x", "y", "z"]].to_numpy(dtype=float)
        with np.errstate(over="ignore", invalid="ignore"):     # a 1e308 reading
            spread = float(np.linalg.norm(P - P.mean(axis=0), axis=1).max())
            shown = f"up to {spread / s:.4g}" if np.isfinite(spread / s) else "beyond 1e300"
        offset = float(np.linalg.norm(frames.markers.get(str(marker), np.eye(4))[:3, 3]))
        bound = 2.0 * (far + offset)
        if not spread <= SPREAD_FACTOR * max(bound, 1e-3):
            with np.errstate(over="ignore", invalid="ignore"):
                off = np.nan_to_num(np.linalg.norm(P - np.median(P, axis=0), axis=1), nan=np.inf)
            at = rows.index[int(np.argmax(off))]
            where = f" (farthest: {_row(int(at))})" if isinstance(at, (int, np.integer)) else ""
            raise DatasetError(file, f"marker {marker!r} positions lie {shown} "
                                     f"{unit} from their centre{where}, but the arm and marker "
                                     f"reach at most {bound / s:.4g} {unit}: positions in another "
                                     f"length unit than {stated}?")
        bound = 2.0 * (near + offset)
        if poses and len(rows) > 2 and spread < SPREAD_SHARE * bound:
            still = _barely_moved(rows, arm, max(near, 1e-9))
            if still:
                raise DatasetError(file, f"marker {marker!r} positions lie at most "
                                         f"{spread / s:.4g} {unit} from their centre: the arm "
                                         f"barely moved ({still}); nothing to calibrate from")
            raise DatasetError(file, f"marker {marker!r} positions lie at most {spread / s:.4g} "
                                     f"{unit} from their centre over all poses, though the arm "
                                     f"and marker reach {bound / s:.4g} {unit}: positions in "
                                     f"another length unit than {stated}?")


def _barely_moved(rows: pd.DataFrame, arm: Arm, reach: float) -> str | None:
    """'every joint reading spans at most ...' when no joint of these rows (SI) moved the
    marker by more than :data:`SPREAD_SHARE` of ``reach`` (a turn of ``SPREAD_SHARE`` rad,
    a slide of that share of the reach), else None."""
    span = np.array([float(np.ptp(rows[j.name].to_numpy(float))) for j in arm.joints])
    turn = np.array([span[k] / reach if j.is_prismatic else span[k]
                     for k, j in enumerate(arm.joints)])
    if turn.max(initial=0.0) >= SPREAD_SHARE:
        return None
    k = int(np.argmax(turn))
    j, u = arm.joints[k], arm.units
    shown = span[k] / (u.length_scale if j.is_prismatic else u.angle_scale)
    return (f"every joint's readings span at most {shown:.3g} "
            f"{u.length if j.is_prismatic else u.angle} ({j.name})")


def read_csv_checked(file: Path, **kwargs) -> pd.DataFrame:
    """``pandas.read_csv(file, **kwargs)`` with one-line DatasetErrors for an empty,
    malformed or unreadable file and for a header without data rows."""
    try:
        df = pd.read_csv(file, **kwargs)
    except pd.errors.EmptyDataError:
        raise DatasetError(file, "file is empty") from None
    except (pd.errors.ParserError, ValueError) as e:
        detail = re.sub(r"^Error tokenizing data\. C error: ", "", str(e).strip())
        raise DatasetError(file, f"malformed CSV: {detail[:1].lower()}{detail[1:]}") from None
    except OSError as e:
        raise DatasetError(file, f"cannot read: {e.strerror or e}") from None
    if not len(df.index):
        raise DatasetError(file, "has a header but no data rows")
    return df


def _read_table(file: Path, kind: str, arm: Arm) -> pd.DataFrame:
    """Read and validate one measurement CSV into an SI DataFrame (canonical columns)."""
    header = read_header(file)
    quat, extras = _check_columns(kind, header, arm, file)
    text_cols = [c for c in ID_COLUMNS[kind] + NAME_COLUMNS if c in header]
    numeric_cols = [c for c in _canonical(kind, arm, quat) if c in header and c not in text_cols]
    df = read_csv_checked(file, header=0, names=header, encoding="utf-8-sig",
                          dtype={c: str for c in text_cols}, keep_default_na=False,
                          na_values={c: [""] for c in numeric_cols}, skipinitialspace=True)

    out = {}
    for c in ID_COLUMNS[kind]:
        out[c] = _id_column(df[c], c, file, integer=c in ("pose", "trial"))
    none = np.zeros(len(df), dtype=bool)            # rows without an orientation
    if quat:
        blank = df[list(QUAT)].isna().to_numpy()
        partial = blank.any(axis=1) & ~blank.all(axis=1)
        if partial.any():
            raise DatasetError(file, f"{_row(int(np.argmax(partial)))} has some of qw, qx, "
                                     f"qy, qz but not all (a point marker's row leaves all "
                                     f"four empty)")
        none = blank.all(axis=1)
        if none.any():
            df = df.copy()
            df.loc[none, list(QUAT)] = 1.0            # parsed as a valid quaternion, then NaN
    values = _numeric(df, numeric_cols, file)
    q = values[:, :arm.n]  # joint columns come first in canonical order

    if kind == "circles":
        sweep = out["sweep"]
        unknown = ~sweep.isin(arm.joint_names).to_numpy()
        if unknown.any():
            i = int(np.argmax(unknown))
            raise DatasetError(file, f"column 'sweep' names unknown joint {sweep.iloc[i]!r} "
                                     f"at {_row(i)} (arm.yaml has {_joint_list(arm)})")
        codes, uniques = pd.factorize(sweep)
        _, first = np.unique(codes, return_index=True)
        swept = np.array([arm.joint_index(s) for s in uniques])[codes]
        ignore = np.zeros_like(q, dtype=bool)
        ignore[np.arange(len(q)), swept] = True
        hit = _first_change(q, q[first[codes]], ignore)
        if hit is not None:
            i, j = hit
            raise DatasetError(file, f"sweep {sweep.iloc[i]!r}: joint {arm.joint_names[j]!r} "
                                     f"changes at {_row(i)}; only the swept joint may change "
                                     f"within a sweep")
    _check_limits(q, arm, file)
    if kind == "poses":
        _check_pose_rows(out["pose"], q, arm, file)
    if kind == "wrenches":
        hit = _first_change(q, q[:1])
        if hit is not None:
            i, j = hit
            raise DatasetError(file, f"joint {arm.joint_names[j]!r} changes at {_row(i)}; every "
                                     f"row must have the same clamped configuration")
    if quat:
        k = numeric_cols.index("qw")
        norm = np.linalg.norm(values[:, k:k + 4], axis=1)
        zero = norm < 1e-12
        if zero.any():
            raise DatasetError(file, f"quaternion (qw, qx, qy, qz) has zero norm at "
                                     f"{_row(int(np.argmax(zero)))}")
        values[:, k:k + 4] /= norm[:, None]
        values[none, k:k + 4] = np.nan

    scales = _scales(kind, arm)
    for k, c in enumerate(numeric_cols):
        out[c] = values[:, k] * scales.get(c, 1.0)
    if kind != "wrenches":
        for c in NAME_COLUMNS:
            out[c] = (_id_column(df[c], c, file, integer=False) if c in df
                      else pd.Series([kind] * len(df), dtype=str))
    for c in extras:
        out[c] = df[c]
    if quat and none.any() and kind != "wrenches":
        _check_orientation_per_marker(out["marker"], none, file)
    columns = [c for c in _canonical(kind, arm, quat) if c in out] + extras
    return pd.DataFrame({c: out[c] for c in columns}, index=pd.RangeIndex(len(df)))


def _check_orientation_per_marker(markers, none: np.ndarray, file) -> None:
    """One marker's rows all have an orientation or none (whichever tracker saw them):
    its frame is one pose or one point in the calibration."""
    key = pd.Series(np.asarray(markers, dtype=str))
    mixed = key[none].isin(set(key[~none]))
    if mixed.any():
        i = int(np.flatnonzero(none)[int(np.argmax(mixed.to_numpy()))])
        raise DatasetError(file, f"marker {key.iloc[i]!r} has no orientation at {_row(i)} but "
                                 f"has one on other rows: give it on every row of that "
                                 f"marker or on none")


def _first_not_finite(table: pd.DataFrame, numeric: list, kind: str, where):
    """(row, column) of the first value of ``numeric`` in ``table`` that is not a finite
    number, or None; a point marker's rows may leave the quaternion empty (NaN, checked
    per marker)."""
    none = np.zeros(len(table), dtype=bool)
    if kind != "wrenches" and all(c in table.columns for c in QUAT):
        none = table[list(QUAT)].isna().to_numpy().all(axis=1)
        if none.any():
            _check_orientation_per_marker(table["marker"].to_numpy(), none, where)
    _, hit = numeric_values(table, [c for c in numeric if not (none.any() and c in QUAT)])
    if hit is None and none.any() and any(c in QUAT for c in numeric):
        _, hit = numeric_values(table[~none], [c for c in numeric if c in QUAT])
        if hit is not None:
            hit = (int(np.flatnonzero(~none)[hit[0]]), hit[1])
    return hit


def _file_table(df: pd.DataFrame, kind: str, arm: Arm, file) -> pd.DataFrame:
    """An SI table in the file's units and column order, for writing."""
    if len(df) == 0:
        raise DatasetError(file, "cannot write an empty table")
    quat = any(c in df.columns for c in QUAT)
    required = [c for c in _canonical(kind, arm, quat) if c not in NAME_COLUMNS]
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise DatasetError(file, f"cannot write: missing columns {', '.join(missing)}")
    out = df.reset_index(drop=True).copy()
    if kind != "wrenches":
        for c in NAME_COLUMNS:
            if c not in out:
                out[c] = kind
    for c, s in _scales(kind, arm).items():
        out[c] = out[c].to_numpy(dtype=float) / s
    hit = _first_not_finite(out, [c for c in required if c not in ID_COLUMNS[kind]], kind,
                            file)
    if hit is not None:
        raise DatasetError(file, f"cannot write: {hit[1]} is not a finite number at row "
                                 f"{hit[0]} (load would refuse the file)")
    known = _canonical(kind, arm, quat)
    return out[known + [c for c in out.columns if c not in known]]


# ---------------------------------------------------------------------------------------
def load_arm(file: str | Path, units: Units | None = None) -> Arm:
    """arm.yaml -> Arm (DatasetErrors naming the file); with ``units`` (truth/arm.yaml) the
    file must agree or omit them. The one reader of arm.yaml files: datasets, results and
    ``--arm PATH``."""
    file = Path(file)
    data = read_yaml(file)
    if not isinstance(data, dict):
        raise DatasetError(file, "must be a mapping with name, units and joints")
    if units is not None:
        if data.get("units") is None:
            data = {**data, "units": units.to_dict()}
        else:
            try:
                own = Units.from_dict(data["units"])
            except UnitError as e:
                raise DatasetError(file, str(e)) from None
            if own != units:
                raise DatasetError(file, f"units {own.to_dict()} differ from arm.yaml's "
                                         f"{units.to_dict()}")
    try:
        return Arm.from_dict(data)
    except ValueError as e:                       # ModelError, UnitError
        raise DatasetError(file, str(e)) from None


def as_dataset(data, what: str = "dataset") -> "Dataset":
    """``data`` itself when a :class:`Dataset`, the folder it names (:func:`load`) when a
    path; anything else is a ProbcalError (library callers pass either)."""
    if isinstance(data, Dataset):
        check_tables(data)
        return data
    if isinstance(data, (str, Path)):
        return load(data)
    raise ProbcalError(None, f"{what}: expected a Dataset or a dataset folder path, got "
                             f"{type(data).__name__}")


def check_tables(ds: Dataset) -> None:
    """A Dataset built in memory holds what :func:`load` would give: an arm, frames and
    sensors, and tables (SI) that are DataFrames with rows, the columns of their file
    (docs/format.md; ``tracker`` and ``marker`` included) and finite numbers; else a
    DatasetError naming the table."""
    for name, want in (("arm", Arm), ("frames", Frames), ("sensors", Sensors)):
        if not isinstance(getattr(ds, name), want):
            got = type(getattr(ds, name)).__name__
            raise DatasetError(ds.path, f"the dataset's {name} is {got}, not a {want.__name__}")
    arm = ds.arm
    for kind in MEASUREMENT_FILES:
        table = getattr(ds, kind)
        if table is None:
            continue
        where = f"{kind}.csv" if ds.path is None else Path(ds.path) / f"{kind}.csv"
        where = f"{where} (the {kind} table in memory)" if ds.path is None else where
        if not isinstance(table, pd.DataFrame):
            raise DatasetError(where, f"is {type(table).__name__}, not a pandas DataFrame")
        if len(table) == 0:
            raise DatasetError(where, "has no rows (leave the table out: None)")
        quat = any(c in table.columns for c in QUAT)
        names = list(NAME_COLUMNS) if kind != "wrenches" else []
        need = _canonical(kind, arm, quat)
        missing = [c for c in need if c not in table.columns]
        if missing:
            raise DatasetError(where, f"missing columns {', '.join(missing)} (the arm's joints "
                                      f"are {_joint_list(arm)})")
        numeric = [c for c in need if c not in names and c not in ID_COLUMNS[kind]]
        hit = _first_not_finite(table, numeric, kind, where)
        if hit is not None:
            i, c = hit
            raise DatasetError(where, f"{c} is {str(table[c].iloc[i])!r} at row {i} (table "
                                      f"index {table.index[i]!r}): not a finite number")


def numeric_values(table: pd.DataFrame, columns) -> tuple[np.ndarray, tuple | None]:
    """``table[columns]`` as floats (text that is no number becomes NaN), and (row
    position, column) of the first value that is not a finite number, or None."""
    sub = table[list(columns)]
    if all(pd.api.types.is_numeric_dtype(t) and not pd.api.types.is_bool_dtype(t)
           for t in sub.dtypes):
        values = sub.to_numpy(float)                  # the usual case: no parsing needed
    else:
        values = sub.apply(pd.to_numeric, errors="coerce").to_numpy(float)
    bad = ~np.isfinite(values)
    if not bad.any():
        return values, None
    i, j = map(int, np.argwhere(bad)[0])
    return values, (i, list(columns)[j])


def load(path: str | Path) -> Dataset:
    """Read and validate the dataset folder ``path``; everything returned is SI."""
    if not isinstance(path, (str, Path)):
        raise DatasetError(None, f"a dataset folder path is needed, got {type(path).__name__}")
    root = Path(path)
    if not root.exists():
        raise DatasetError(root, "dataset folder does not exist")
    if not root.is_dir():
        raise DatasetError(root, "is not a folder (a dataset is a folder holding arm.yaml "
                                 "and measurement CSVs)")
    arm_file = root / "arm.yaml"
    if not arm_file.exists():
        raise DatasetError(arm_file, "missing: every dataset needs arm.yaml (the nominal model)")
    arm = load_arm(arm_file)
    units = arm.units

    frames_file = root / "frames.yaml"
    frames = (Frames.from_dict(read_yaml(frames_file), units, frames_file)
              if frames_file.exists() else Frames())
    sensors_file = root / "sensors.yaml"
    sensors = (Sensors.from_dict(read_yaml(sensors_file), units, sensors_file)
               if sensors_file.exists() else default_sensors())

    tables = {k: _read_table(root / f"{k}.csv", k, arm)
              for k in MEASUREMENT_FILES if (root / f"{k}.csv").exists()}
    if not tables:
        if (root / "parameters.csv").is_file():
            raise DatasetError(root, "is a calibration result, not a dataset (it has "
                                     "parameters.csv and no measurement file; give the "
                                     "dataset it was calibrated from)")
        raise DatasetError(root, "no measurement file: need at least one of poses.csv, "
                                 "circles.csv, wrenches.csv")
    for k in ("poses", "circles"):
        if k in tables:
            for name in pd.unique(tables[k]["tracker"]):
                frames.trackers.setdefault(str(name), np.eye(4))
            for name in pd.unique(tables[k]["marker"]):
                frames.markers.setdefault(str(name), np.eye(4))
    for k in ("poses", "circles"):
        if k in tables:
            check_position_scale(tables[k], arm, frames, root / f"{k}.csv", poses=k == "poses")
    if "wrenches" in tables and frames.ft_sensor is None:
        frames.ft_sensor = np.eye(4)

    truth_arm = truth_frames = None
    truth = root / "truth"
    if truth.exists() and not truth.is_dir():
        raise DatasetError(truth, "is not a folder (a dataset's truth/ holds the true "
                                  "arm.yaml and frames.yaml of a simulation)")
    if present(root / "truth" / "arm.yaml"):
        truth_file = root / "truth" / "arm.yaml"
        truth_arm = load_arm(truth_file, units)
        differ = joints_differ(arm, truth_arm)
        if differ:
            raise DatasetError(truth_file, f"does not match arm.yaml: {differ}")
    if present(root / "truth" / "frames.yaml"):
        f = root / "truth" / "frames.yaml"
        truth_frames = Frames.from_dict(read_yaml(f), units, f)
    truth_deflection = None
    if present(root / "truth" / "deflection.yaml"):
        from probcal.model.deflection import from_dict as deflection_from_dict
        f = root / "truth" / "deflection.yaml"
        truth_deflection = deflection_from_dict(read_yaml(f), arm, f)
    return Dataset(arm=arm, frames=frames, sensors=sensors, poses=tables.get("poses"),
                   circles=tables.get("circles"), wrenches=tables.get("wrenches"),
                   truth_arm=truth_arm, truth_frames=truth_frames, path=root,
                   truth_deflection=truth_deflection)


def write(dataset: Dataset, path: str | Path) -> None:
    """Write ``dataset`` as a docs/format.md folder in ``dataset.arm.units``, atomically.

    The folder is built next to ``path`` and moved into place when complete; an
    existing dataset folder at ``path`` is replaced only then.
    """
    if not isinstance(dataset, Dataset):
        raise DatasetError(path, f"write needs a Dataset, got {type(dataset).__name__}")
    path = Path(path)
    arm, units = dataset.arm, dataset.arm.units
    tables = {k: _file_table(getattr(dataset, k), k, arm, path / f"{k}.csv")
              for k in MEASUREMENT_FILES if getattr(dataset, k) is not None}
    if not tables:
        raise DatasetError(path, "nothing to write: the dataset has no poses, circles or "
                                 "wrenches")
    texts = {
        "arm.yaml": _dump_yaml(arm.to_dict(units)),
        "frames.yaml": _dump_yaml(dataset.frames.to_dict(units)),
        "sensors.yaml": _dump_yaml(dataset.sensors.to_dict(units)),
    }
    texts.update({f"{k}.csv": _csv_text(df) for k, df in tables.items()})
    if dataset.truth_arm is not None:
        texts["truth/arm.yaml"] = _dump_yaml(dataset.truth_arm.to_dict(units))
    if dataset.truth_frames is not None:
        texts["truth/frames.yaml"] = _dump_yaml(dataset.truth_frames.to_dict(units))
    if dataset.truth_deflection is not None:
        from probcal.model.deflection import to_dict as deflection_dict
        texts["truth/deflection.yaml"] = _dump_yaml(deflection_dict(dataset.truth_deflection,
                                                                    arm, units))
    with atomic_folder(path, foreign=NOT_A_DATASET, own=DATASET_OWN) as tmp:
        for name, text in texts.items():
            target = tmp / name
            target.parent.mkdir(exist_ok=True)
            with open(target, "w", encoding="utf-8", newline="\n") as f:
                f.write(text)
