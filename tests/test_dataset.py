"""probcal.dataset: FORMAT.md loading (SI conversion), validation errors, writing.

Validation cases each break one thing in a valid hand-written dataset (mm, deg) and
check that exactly a DatasetError comes out, on one line, naming the file and the
problem. Round trips write a random dataset and load it back, in m/rad and mm/deg.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from probcal import dataset as dsm
from probcal.dataset import (
    Dataset, DatasetError, Frames, atomic_folder, default_sensors, load, pose_dict,
    read_yaml, transform_from_pose_dict, write, write_csv_atomic, write_yaml_atomic,
)
from probcal.errors import DatasetError as ErrorsDatasetError
from probcal.model.arm import Arm, Joint
from probcal.spatial import make_transform, pose_to_transform, quat_to_matrix, rpy_to_matrix
from probcal.units import SI, Units

DEG = np.pi / 180.0
MM = 1e-3

ARM = """\
name: t3
units: {length: mm, angle: deg}
joints:
  - {name: j1, type: revolute, a: 0.0, d: 100.0, alpha: 90.0, theta_offset: 0.0}
  - {name: j2, type: prismatic, a: 10.0, d: 0.0, alpha: 0.0, theta_offset: 0.0}
  - {name: j3, type: revolute, a: 430.0, alpha: 0.0, theta_offset: 0.0, beta: 1e-3}
"""
FRAMES = """\
trackers:
  t1: {xyz: [1000, 0, 0], rpy: [0, 0, 90]}
markers:
  m1: {xyz: [0, 0, 50]}
  m2: {xyz: [10, 0, 50], rpy: [90, 0, 0]}
ft_sensor: {xyz: [0, 0, 500], rpy: [180, 0, 0]}
"""
SENSORS = """\
poses: {position_sigma: 0.15, orientation_sigma: 0.05}
circles: {position_sigma: 2.5e-1}
wrenches: {torque_sigma: 0.05, force_sigma: 0.5, moment_sigma: 0.05}
joints: {sigma: 0.02}
"""
POSES = """\
pose,j1,j2,j3,x,y,z,qw,qx,qy,qz,tracker,marker
0,90,100,0,1000,0,0,1,0,0,0,t1,m1
0,90,100,0,1000,5,0,1,0,0,0,t1,m2
1,45,50,1,2,3,4,0,0,0,2,t1,m1
"""
CIRCLES = """\
sweep,pose,j1,j2,j3,x,y,z
j1,0,0,1,2,1,2,3
j1,1,10,1,2,1,2,3
j1,2,20,1,2,1,2,3
j3,3,0,1,5,1,2,3
j3,4,0,1,6,1,2,3
"""
WRENCHES = """\
trial,j1,j2,j3,tau_j1,tau_j2,tau_j3,fx,fy,fz,mx,my,mz
1,10,20,30,1.5,2,3,4,5,6,7,8,9
2,10,20,30,-1.5,2,3,4,5,6,7,8,9
"""
FILES = {"arm.yaml": ARM, "frames.yaml": FRAMES, "sensors.yaml": SENSORS,
         "poses.csv": POSES, "circles.csv": CIRCLES, "wrenches.csv": WRENCHES}


def make_folder(root: Path, files=None, **changes) -> Path:
    """A dataset folder from FILES; ``changes`` maps file name (dots as _) to text or None."""
    files = dict(FILES if files is None else files)
    for key, text in changes.items():
        name = key.replace("_yaml", ".yaml").replace("_csv", ".csv").replace("__", "/")
        if text is None:
            files.pop(name, None)
        else:
            files[name] = text
    root.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


@pytest.fixture
def folder(tmp_path):
    return make_folder(tmp_path / "ds")


def snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


# --- loading ------------------------------------------------------------------------
def test_error_is_the_shared_one():
    assert DatasetError is ErrorsDatasetError


def test_load_converts_everything_to_si(folder):
    ds = load(folder)
    arm = ds.arm
    assert arm.units == Units("mm", "deg")
    assert arm.joints[0].d == pytest.approx(0.1) and arm.joints[0].alpha == pytest.approx(np.pi / 2)
    assert arm.joints[2].beta == pytest.approx(1e-3 * DEG)

    p = ds.poses
    assert list(p.columns) == ["pose", "j1", "j2", "j3", "x", "y", "z", "qw", "qx", "qy", "qz",
                               "tracker", "marker"]
    np.testing.assert_allclose(p["j1"], [np.pi / 2, np.pi / 2, np.pi / 4], rtol=1e-15)
    np.testing.assert_allclose(p["j2"], [0.1, 0.1, 0.05], rtol=1e-15)       # prismatic: mm
    np.testing.assert_allclose(p[["x", "y", "z"]].to_numpy()[1], [1.0, 0.005, 0.0])
    np.testing.assert_allclose(p[["qw", "qx", "qy", "qz"]].to_numpy()[2], [0, 0, 0, 1])  # unit
    assert p["pose"].dtype == np.int64 and list(p["tracker"]) == ["t1"] * 3

    c = ds.circles
    assert list(c["tracker"]) == ["circles"] * 5 and list(c["marker"]) == ["circles"] * 5
    np.testing.assert_allclose(c["j1"], np.array([0, 10, 20, 0, 0]) * DEG)

    w = ds.wrenches
    assert list(w.columns) == ["trial", "j1", "j2", "j3", "tau_j1", "tau_j2", "tau_j3",
                               "fx", "fy", "fz", "mx", "my", "mz"]
    np.testing.assert_array_equal(w["tau_j1"], [1.5, -1.5])                # never scaled
    np.testing.assert_array_equal(w[["fx", "mz"]].to_numpy()[0], [4.0, 9.0])
    np.testing.assert_allclose(w["j2"], [0.02, 0.02])

    f = ds.frames
    np.testing.assert_allclose(f.trackers["t1"], make_transform(rpy_to_matrix([0, 0, np.pi / 2]),
                                                                [1.0, 0, 0]), atol=1e-15)
    np.testing.assert_allclose(f.markers["m1"], make_transform(np.eye(3), [0, 0, 0.05]))
    assert f.point_markers == {"m1"}
    np.testing.assert_allclose(f.ft_sensor[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    np.testing.assert_allclose(f.ft_sensor[:3, 3], [0, 0, 0.5])
    # names only in the CSVs start from identity
    np.testing.assert_array_equal(f.trackers["circles"], np.eye(4))
    np.testing.assert_array_equal(f.markers["circles"], np.eye(4))

    s = ds.sensors
    assert s.poses["position_sigma"] == pytest.approx(0.15e-3)
    assert s.poses["orientation_sigma"] == pytest.approx(0.05 * DEG)
    assert s.circles["position_sigma"] == pytest.approx(0.25e-3)           # 2.5e-1 is a float
    assert s.circles["orientation_sigma"] == default_sensors().circles["orientation_sigma"]
    assert s.wrenches == {"torque_sigma": 0.05, "force_sigma": 0.5, "moment_sigma": 0.05}
    np.testing.assert_allclose(s.joint_sigmas(arm), [0.02 * DEG, 1e-6, 0.02 * DEG])
    assert ds.methods == ["open-loop", "cpa", "jmm"]
    assert ds.path == folder and ds.truth_arm is None and ds.truth_frames is None


def test_optional_files_and_defaults(tmp_path):
    root = make_folder(tmp_path / "ds", frames_yaml=None, sensors_yaml=None,
                       circles_csv=None, wrenches_csv=None)
    ds = load(root)
    assert ds.methods == ["open-loop"] and ds.circles is None and ds.wrenches is None
    assert ds.sensors == default_sensors()
    assert set(ds.frames.trackers) == {"t1"} and set(ds.frames.markers) == {"m1", "m2"}
    assert ds.frames.ft_sensor is None and not ds.frames.point_markers
    for T in [*ds.frames.trackers.values(), *ds.frames.markers.values()]:
        np.testing.assert_array_equal(T, np.eye(4))
    only_wrenches = load(make_folder(tmp_path / "w", frames_yaml=None, poses_csv=None,
                                     circles_csv=None))
    assert only_wrenches.methods == ["jmm"]
    np.testing.assert_array_equal(only_wrenches.frames.ft_sensor, np.eye(4))


def test_default_sensors_are_documented_and_positive():
    s = default_sensors()
    for section, keys in dsm.SENSOR_KEYS.items():
        assert set(getattr(s, section)) == set(keys)
        assert all(v > 0 for v in getattr(s, section).values())
    assert s.poses["position_sigma"] == 5e-5 and s.joints["sigma"] == pytest.approx(0.001 * DEG)
    assert "0.05 mm (5e-5 m)" in dsm.__doc__
    s.poses["position_sigma"] = 1.0                       # a fresh copy every call
    assert default_sensors().poses["position_sigma"] == 5e-5


def test_truth_folder(tmp_path):
    truth_arm = ARM.replace("units: {length: mm, angle: deg}\n", "").replace("a: 430.0", "a: 431.0")
    root = make_folder(tmp_path / "ds", truth__arm_yaml=truth_arm, truth__frames_yaml=FRAMES)
    ds = load(root)
    assert ds.truth_arm.units == ds.arm.units            # no units: the dataset's
    assert ds.truth_arm.joints[2].a == pytest.approx(0.431)
    np.testing.assert_allclose(ds.truth_frames.markers["m2"], ds.frames.markers["m2"])
    assert set(ds.truth_frames.trackers) == {"t1"}       # truth is as written, not filled


def test_extra_columns_are_carried_through(tmp_path):
    poses = POSES.replace("tracker,marker", "tracker,marker,time,note")
    poses = "\n".join(line + (",12.5,a" if i else "") for i, line in
                      enumerate(poses.strip().split("\n"))) + "\n"
    root = make_folder(tmp_path / "ds", poses_csv=poses)
    ds = load(root)
    assert list(ds.poses.columns)[-2:] == ["time", "note"]
    np.testing.assert_array_equal(ds.poses["time"], [12.5] * 3)          # not scaled
    write(ds, tmp_path / "out")
    assert list(load(tmp_path / "out").poses.columns) == list(ds.poses.columns)


def test_string_ids_and_whitespace(tmp_path):
    poses = "pose , j1, j2, j3, x, y, z\na1, 1, 2, 3, 4, 5, 6\nNA, 1, 2, 3, 4, 5, 6\n"
    ds = load(make_folder(tmp_path / "ds", poses_csv=poses))
    assert list(ds.poses["pose"]) == ["a1", "NA"]        # "NA" is a name, not a missing value
    huge = poses.replace("a1", "123456789012345678901").replace("NA", "7")
    assert list(load(make_folder(tmp_path / "h", poses_csv=huge)).poses["pose"]) == \
        ["123456789012345678901", "7"]
    np.testing.assert_allclose(ds.poses["z"], [6e-3, 6e-3])


# --- validation ---------------------------------------------------------------------
def bad_row(text, row, column, value):
    """Replace the value of ``column`` in 1-based data row ``row`` of a CSV text."""
    lines = text.strip().split("\n")
    header = lines[0].split(",")
    cells = lines[row].split(",")
    cells[header.index(column)] = value
    lines[row] = ",".join(cells)
    return "\n".join(lines) + "\n"


def drop_column(text, column):
    rows = [line.split(",") for line in text.strip().split("\n")]
    k = rows[0].index(column)
    return "\n".join(",".join(r[:k] + r[k + 1:]) for r in rows) + "\n"


CASES = {
    # name: (changes to the valid folder, file that must be named, phrases in the message)
    "arm missing": ({"arm_yaml": None}, "arm.yaml", ["missing"]),
    "arm empty": ({"arm_yaml": ""}, "arm.yaml", ["empty"]),
    "arm comments only": ({"arm_yaml": "# nothing\n"}, "arm.yaml", ["empty"]),
    "arm syntax": ({"arm_yaml": "name: t\nunits: {length: mm\njoints: []\n"}, "arm.yaml",
                   ["YAML syntax error", "line 3"]),
    "arm not a mapping": ({"arm_yaml": "- j1\n- j2\n"}, "arm.yaml", ["mapping"]),
    "arm duplicate key": ({"arm_yaml": ARM + "name: again\n"}, "arm.yaml",
                          ["YAML error", "duplicate key 'name'", "line 7"]),
    "unknown length unit": ({"arm_yaml": ARM.replace("length: mm", "length: inch")}, "arm.yaml",
                            ["unknown length unit 'inch'"]),
    "unknown angle unit": ({"arm_yaml": ARM.replace("angle: deg", "angle: grad")}, "arm.yaml",
                           ["unknown angle unit 'grad'"]),
    "bad joint type": ({"arm_yaml": ARM.replace("prismatic", "spherical")}, "arm.yaml",
                       ["j2", "unknown type"]),
    "no measurements": ({"poses_csv": None, "circles_csv": None, "wrenches_csv": None}, "ds",
                        ["no measurement file"]),
    "csv empty": ({"poses_csv": ""}, "poses.csv", ["empty"]),
    "csv header only": ({"circles_csv": "sweep,pose,j1,j2,j3,x,y,z\n"}, "circles.csv",
                        ["no data rows"]),
    "missing column": ({"poses_csv": drop_column(POSES, "z")}, "poses.csv",
                       ["missing column z"]),
    "missing joint column": ({"wrenches_csv": drop_column(WRENCHES, "j3")}, "wrenches.csv",
                             ["missing column j3"]),
    "missing tau column": ({"wrenches_csv": drop_column(WRENCHES, "tau_j2")}, "wrenches.csv",
                           ["missing column tau_j2"]),
    "missing sweep column": ({"circles_csv": drop_column(CIRCLES, "sweep")}, "circles.csv",
                             ["missing column sweep"]),
    "non-numeric": ({"poses_csv": bad_row(POSES, 2, "j2", "abc")}, "poses.csv",
                    ["column 'j2'", "non-numeric value 'abc'", "data row 2"]),
    "nan": ({"circles_csv": bad_row(CIRCLES, 4, "y", "nan")}, "circles.csv",
            ["column 'y'", "NaN", "data row 4"]),
    "blank": ({"wrenches_csv": bad_row(WRENCHES, 2, "mx", "")}, "wrenches.csv",
              ["column 'mx'", "empty", "data row 2"]),
    "infinite": ({"poses_csv": bad_row(POSES, 3, "x", "inf")}, "poses.csv",
                 ["column 'x'", "infinite", "data row 3"]),
    "first bad row wins": ({"poses_csv": bad_row(bad_row(POSES, 3, "j1", "?"), 2, "z", "?")},
                           "poses.csv", ["column 'z'", "data row 2"]),
    "empty pose id": ({"poses_csv": bad_row(POSES, 2, "pose", "")}, "poses.csv",
                      ["column 'pose' is empty", "data row 2"]),
    "marker reads nan": ({"poses_csv": bad_row(POSES, 2, "marker", "nan")}, "poses.csv",
                         ["column 'marker' reads 'nan'", "data row 2", "missing value"]),
    "tracker reads None": ({"poses_csv": bad_row(POSES, 1, "tracker", "None")}, "poses.csv",
                           ["column 'tracker' reads 'None'", "data row 1"]),
    "short row": ({"poses_csv": POSES + "2,1,2\n"}, "poses.csv", ["data row 4"]),
    "long row": ({"poses_csv": POSES + "2,1,2,3,4,5,6,1,0,0,0,t1,m1,9\n"}, "poses.csv",
                 ["malformed CSV: expected 13 fields in line 5, saw 14"]),
    "unknown joint column": ({"poses_csv": POSES.replace("qz,tracker", "qz,j4").replace(
        "0,t1,m1\n", "0,1,m1\n")}, "poses.csv", ["column 'j4'", "unknown joint 'j4'"]),
    "unknown tau": ({"wrenches_csv": WRENCHES.replace("mz\n", "mz,tau_j9\n").replace(
        "8,9\n", "8,9,0\n")}, "wrenches.csv", ["column 'tau_j9'", "unknown joint 'j9'"]),
    "unknown sweep joint": ({"circles_csv": bad_row(CIRCLES, 4, "sweep", "j7")}, "circles.csv",
                            ["unknown joint 'j7'", "data row 4"]),
    "sweep other joint changes": ({"circles_csv": bad_row(CIRCLES, 3, "j3", "2.0000001")},
                                  "circles.csv",
                                  ["sweep 'j1'", "joint 'j3' changes", "data row 3"]),
    "wrench configuration changes": ({"wrenches_csv": bad_row(WRENCHES, 2, "j2", "20.5")},
                                     "wrenches.csv", ["joint 'j2' changes", "data row 2",
                                                      "clamped configuration"]),
    "zero quaternion": ({"poses_csv": POSES.replace("0,0,0,2,t1", "0,0,0,0,t1")}, "poses.csv",
                        ["zero norm", "data row 3"]),
    "partial quaternion": ({"poses_csv": drop_column(POSES, "qy")}, "poses.csv",
                           ["qw, qx, qz", "qy"]),
    "duplicate column": ({"poses_csv": POSES.replace("x,y,z,qw", "x,y,x,qw")}, "poses.csv",
                         ["duplicate columns x"]),
    "empty column name": ({"circles_csv": CIRCLES.replace("z\n", "z,\n", 1)}, "circles.csv",
                          ["column 9 has an empty name"]),
    "frames empty": ({"frames_yaml": ""}, "frames.yaml", ["empty"]),
    "frames syntax": ({"frames_yaml": "trackers:\n  t1: {xyz: [1, 2, 3]\n"}, "frames.yaml",
                      ["YAML syntax error", "line"]),
    "frames unknown key": ({"frames_yaml": "tracker:\n  t1: {xyz: [0, 0, 0]}\n"},
                           "frames.yaml", ["unknown keys ['tracker']"]),
    "frames bad xyz": ({"frames_yaml": FRAMES.replace("[1000, 0, 0]", "[1000, 0]")},
                       "frames.yaml", ["trackers.t1.xyz", "3 numbers"]),
    "frames non-number": ({"frames_yaml": FRAMES.replace("[0, 0, 90]", "[0, zero, 90]")},
                          "frames.yaml", ["trackers.t1.rpy[1]", "number"]),
    "frames pose key": ({"frames_yaml": FRAMES.replace("rpy: [90", "rot: [90")},
                        "frames.yaml", ["markers.m2", "unknown keys ['rot']"]),
    "sensors unknown section": ({"sensors_yaml": SENSORS + "tracker: {position_sigma: 1}\n"},
                                "sensors.yaml", ["unknown sections ['tracker']"]),
    "sensors unknown key": ({"sensors_yaml": SENSORS.replace("position_sigma: 0.15",
                                                             "sigma: 0.15")},
                            "sensors.yaml", ["poses", "unknown keys ['sigma']"]),
    "sensors negative": ({"sensors_yaml": SENSORS.replace("sigma: 0.02", "sigma: -0.02")},
                         "sensors.yaml", ["joints.sigma must be positive"]),
    "sensors not a number": ({"sensors_yaml": SENSORS.replace("0.5,", "big,")},
                             "sensors.yaml", ["wrenches.force_sigma must be a number"]),
    "truth units differ": ({"truth__arm_yaml": ARM.replace("length: mm", "length: m")},
                           "truth/arm.yaml", ["differ from arm.yaml"]),
    "truth joints differ": ({"truth__arm_yaml": ARM.replace("name: j3", "name: k3")},
                            "truth/arm.yaml", ["does not match arm.yaml", "(j1, j2, k3)"]),
    "truth joint type differs": ({"truth__arm_yaml": ARM.replace("prismatic", "revolute")},
                                 "truth/arm.yaml", ["joint 'j2' is revolute, not prismatic"]),
    "truth frames": ({"truth__frames_yaml": "markers: [1, 2]\n"}, "truth/frames.yaml",
                     ["markers must be a mapping"]),
    "arm unknown key": ({"arm_yaml": ARM.replace("units:", "unit:")}, "arm.yaml",
                        ["unknown keys ['unit'] and no units"]),
    "arm boolean": ({"arm_yaml": ARM.replace("d: 100.0", "d: true")}, "arm.yaml",
                    ["j1", "d is not a number"]),
    "arm three limits": ({"arm_yaml": ARM.replace("theta_offset: 0.0}", "theta_offset: 0.0, "
                                                  "limits: [-90, 0, 90]}", 1)}, "arm.yaml",
                         ["j1", "limits must be [low, high]"]),
    "reading beyond limits": ({"arm_yaml": ARM.replace("theta_offset: 0.0}", "theta_offset: "
                                                       "0.0, limits: [-100, 100]}", 1),
                               "poses_csv": bad_row(POSES, 3, "j1", "1000")}, "poses.csv",
                              ["data row 3: 1000 deg is outside the limits of joint 'j1', "
                               "[-100, 100] deg", "wrong unit"]),
    "positions in metres, arm in mm": (
        {"poses_csv": POSES.replace("1000,0,0,1", "1.0,0,0,1").replace("1000,5,0", "1.0,0.005,0")
         .replace("2,3,4,0", "1.002,0.003,0.004,0") + "2,45,50,2,1.001,0.001,0,1,0,0,0,t1,m1\n"},
        "poses.csv", ["marker 'm1' positions lie at most", "over all poses",
                      "another length unit than arm.yaml's (mm)"]),
    "positions in micrometres": ({"poses_csv": bad_row(POSES, 1, "x", "1000000")}, "poses.csv",
                                 ["marker 'm1' positions lie up to", "reach at most",
                                  "another length unit than arm.yaml's (mm)"]),
    "circle far beyond reach": ({"circles_csv": bad_row(CIRCLES, 2, "x", "1e7")}, "circles.csv",
                                ["marker 'circles' positions lie up to", "another length unit"]),
    "pose rows disagree": ({"poses_csv": bad_row(POSES, 2, "j1", "120")}, "poses.csv",
                           ["pose 0: joint 'j1' reads 120 at data row 2 but 90 at data row 1",
                            "other ids"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_validation_error(tmp_path, name):
    changes, file, phrases = CASES[name]
    root = make_folder(tmp_path / "ds", **changes)
    with pytest.raises(Exception) as info:
        load(root)
    e = info.value
    assert type(e) is DatasetError, f"{type(e).__name__}: {e}"
    msg = str(e)
    assert "\n" not in msg
    assert e.file == str(root / file) if file != "ds" else e.file == str(root)
    assert msg.startswith(f"{e.file}: ")
    for phrase in phrases:
        assert phrase in msg, msg


def test_folder_problems(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="is not a folder"):
        load(tmp_path / "file")
    root = make_folder(tmp_path / "ds")
    (root / "poses.csv").write_bytes(b"pose,j1\n\xff\xfe,1\n")
    with pytest.raises(DatasetError, match="poses.csv: not a UTF-8"):
        load(root)


def test_windows_line_endings_and_bom(tmp_path):
    crlf = {k: v.replace("\n", "\r\n") for k, v in FILES.items()}
    root = make_folder(tmp_path / "ds", files=crlf)
    (root / "poses.csv").write_bytes(b"\xef\xbb\xbf" + (root / "poses.csv").read_bytes())
    ds = load(root)
    assert list(ds.poses.columns)[0] == "pose" and list(ds.poses["marker"]) == ["m1", "m2", "m1"]
    assert_tables_equal(ds.circles, load(make_folder(tmp_path / "lf")).circles, exact=True)


def test_unknown_names_in_csv_are_fine(tmp_path):
    poses = POSES.replace("t1,m2", "t9,m9")
    ds = load(make_folder(tmp_path / "ds", poses_csv=poses))
    np.testing.assert_array_equal(ds.frames.trackers["t9"], np.eye(4))
    np.testing.assert_array_equal(ds.frames.markers["m9"], np.eye(4))


def test_sweep_tolerance_is_relative_1e12(tmp_path):
    ok = bad_row(CIRCLES, 3, "j3", repr(2.0 * (1 + 1e-13)))
    load(make_folder(tmp_path / "a", circles_csv=ok))
    bad = bad_row(CIRCLES, 3, "j3", repr(2.0 * (1 + 1e-11)))
    with pytest.raises(DatasetError, match="joint 'j3' changes"):
        load(make_folder(tmp_path / "b", circles_csv=bad))


# --- round trips --------------------------------------------------------------------
def random_transform(rng):
    return pose_to_transform(rng.normal(size=3), rng.uniform(-1.5, 1.5, size=3))


def random_dataset(units: Units, seed=0) -> Dataset:
    rng = np.random.default_rng(seed)
    arm = Arm("rt", (Joint("j1", a=0.1, d=0.3, alpha=np.pi / 2, theta_offset=0.1),
                     Joint("j2", "prismatic", a=0.02, alpha=-0.3, limits=(0.0, 0.4)),
                     Joint("j3", a=0.43, beta=0.01, theta_offset=-0.2)), units)
    n = 12
    q = np.repeat(rng.uniform(-2, 2, size=(n // 2, 3)), 2, axis=0)   # two markers a pose
    q[:, 1] = np.abs(q[:, 1]) / 5.0                                   # within j2's limits
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    poses = pd.DataFrame({"pose": np.arange(n) // 2, "j1": q[:, 0], "j2": q[:, 1], "j3": q[:, 2],
                          "x": rng.normal(size=n), "y": rng.normal(size=n),
                          "z": rng.normal(size=n), "qw": quat[:, 0], "qx": quat[:, 1],
                          "qy": quat[:, 2], "qz": quat[:, 3],
                          "tracker": "lt", "marker": np.where(np.arange(n) % 2, "a", "b")})
    qc = np.tile(q[0], (6, 1))
    qc[:3, 0] = rng.uniform(-2, 2, 3)
    qc[3:, 2] = rng.uniform(-2, 2, 3)
    circles = pd.DataFrame({"sweep": ["j1"] * 3 + ["j3"] * 3, "pose": np.arange(6),
                            "j1": qc[:, 0], "j2": qc[:, 1], "j3": qc[:, 2],
                            "x": rng.normal(size=6), "y": rng.normal(size=6),
                            "z": rng.normal(size=6), "tracker": "circles", "marker": "a"})
    wr = {"trial": np.arange(4), **{j: np.full(4, q[1, k]) for k, j in enumerate(arm.joint_names)}}
    wr.update({c: rng.normal(size=4) for c in ["tau_j1", "tau_j2", "tau_j3", *dsm.WRENCH]})
    frames = Frames(trackers={"lt": random_transform(rng), "circles": random_transform(rng)},
                    markers={"a": random_transform(rng),
                             "b": make_transform(np.eye(3), [0, 0, 0.1])},
                    ft_sensor=random_transform(rng), point_markers={"b"})
    sensors = default_sensors()
    sensors.poses["position_sigma"] = 2e-4
    sensors.joints["prismatic_sigma"] = 3e-5
    truth = arm.with_params(arm.params + rng.normal(scale=1e-3, size=arm.n_params))
    return Dataset(arm, frames, sensors, poses=poses, circles=circles,
                   wrenches=pd.DataFrame(wr), truth_arm=truth,
                   truth_frames=Frames({"lt": random_transform(rng)}, {"a": random_transform(rng)},
                                       None))


def assert_frames_close(a: Frames, b: Frames):
    assert list(a.trackers) == list(b.trackers) and list(a.markers) == list(b.markers)
    for k in a.trackers:
        np.testing.assert_allclose(a.trackers[k], b.trackers[k], rtol=0, atol=1e-14)
    for k in a.markers:
        np.testing.assert_allclose(a.markers[k], b.markers[k], rtol=0, atol=1e-14)
    assert (a.ft_sensor is None) == (b.ft_sensor is None)
    if a.ft_sensor is not None:
        np.testing.assert_allclose(a.ft_sensor, b.ft_sensor, rtol=0, atol=1e-14)
    assert a.point_markers == b.point_markers


def assert_tables_equal(a: pd.DataFrame, b: pd.DataFrame, exact: bool):
    assert list(a.columns) == list(b.columns)
    for c in a.columns:
        if a[c].dtype.kind == "f":
            if exact and c not in dsm.QUAT:
                np.testing.assert_array_equal(a[c], b[c], err_msg=c)
            else:
                np.testing.assert_allclose(a[c], b[c], rtol=1e-15, atol=1e-15, err_msg=c)
        else:
            assert list(a[c]) == list(b[c]), c


@pytest.mark.parametrize("units", [SI, Units("mm", "deg"), Units("m", "deg"), Units("mm", "rad")])
def test_round_trip(tmp_path, units):
    ds = random_dataset(units)
    write(ds, tmp_path / "out")
    back = load(tmp_path / "out")
    assert back.arm.units == units
    assert "units: {length: %s, angle: %s}" % (units.length, units.angle) in \
        (tmp_path / "out" / "arm.yaml").read_text()
    for got, want in [(back.arm, ds.arm), (back.truth_arm, ds.truth_arm)]:
        assert got.joint_names == want.joint_names and got.joints[1].limits is not None
        np.testing.assert_allclose(got.params, want.params, rtol=1e-15, atol=1e-17)
        np.testing.assert_allclose(got.joints[1].limits, want.joints[1].limits, rtol=1e-15)
    exact = units == SI
    for k in dsm.MEASUREMENT_FILES:
        assert_tables_equal(getattr(back, k), getattr(ds, k), exact)
    assert_frames_close(back.frames, ds.frames)
    assert_frames_close(back.truth_frames, ds.truth_frames)
    for section in dsm.SENSOR_KEYS:
        for key, v in getattr(ds.sensors, section).items():
            assert getattr(back.sensors, section)[key] == pytest.approx(v, rel=1e-15)
    # the written files are in the dataset's units
    written = pd.read_csv(tmp_path / "out" / "poses.csv")
    np.testing.assert_allclose(written["x"], ds.poses["x"] / units.length_scale, rtol=1e-15)
    np.testing.assert_allclose(written["j2"], ds.poses["j2"] / units.length_scale, rtol=1e-15)
    np.testing.assert_allclose(written["j3"], ds.poses["j3"] / units.angle_scale, rtol=1e-15)
    # writing again what was loaded gives the same files
    write(back, tmp_path / "again")
    again = load(tmp_path / "again")
    for k in dsm.MEASUREMENT_FILES:
        assert_tables_equal(getattr(again, k), getattr(back, k), exact)


def test_hand_written_folder_round_trips(folder, tmp_path):
    ds = load(folder)
    write(ds, tmp_path / "out")
    back = load(tmp_path / "out")
    for k in dsm.MEASUREMENT_FILES:
        assert_tables_equal(back.__dict__[k], ds.__dict__[k], exact=False)
    assert_frames_close(back.frames, ds.frames)
    text = (tmp_path / "out" / "frames.yaml").read_text()
    assert "  m1: {xyz: [0.0, 0.0, 50.0]}\n" in text      # point marker keeps no rpy
    assert "  t1: {xyz: [1000.0, 0.0, 0.0], rpy: [0.0, 0.0, 90.0]}\n" in text


def test_write_does_not_mutate_and_fills_names(tmp_path):
    ds = random_dataset(Units("mm", "deg"))
    one = ds.poses[ds.poses["marker"] == "a"].reset_index(drop=True)   # one marker a pose
    ds.poses = one.drop(columns=["tracker", "marker"])
    before = ds.poses.copy()
    write(ds, tmp_path / "out")
    pd.testing.assert_frame_equal(ds.poses, before)
    back = load(tmp_path / "out")
    assert set(back.poses["tracker"]) == {"poses"} and set(back.poses["marker"]) == {"poses"}


def test_write_rejects_incomplete_tables(tmp_path):
    ds = random_dataset(SI)
    ds.poses = ds.poses.drop(columns=["y"])
    with pytest.raises(DatasetError, match=r"poses.csv: cannot write: missing columns y"):
        write(ds, tmp_path / "out")
    empty = Dataset(ds.arm, Frames(), default_sensors())
    with pytest.raises(DatasetError, match="nothing to write"):
        write(empty, tmp_path / "out")
    assert not (tmp_path / "out").exists()


# --- atomic writing -----------------------------------------------------------------
def test_write_replaces_an_existing_dataset(tmp_path, folder):
    """A dataset replaces a dataset whole (a measurement file the new one lacks goes), but
    never a folder that holds files a dataset does not have: those are named, not deleted."""
    (folder / "notes.txt").write_text("old\n")
    before = snapshot(folder)
    with pytest.raises(DatasetError, match="holds notes.txt, which probcal does not write in "
                                           "a dataset"):
        write(random_dataset(SI), folder)
    assert snapshot(folder) == before
    (folder / "notes.txt").unlink()
    new = random_dataset(SI)
    new.wrenches = None
    write(new, folder)
    assert not (folder / "wrenches.csv").exists()
    assert load(folder).arm.name == "rt"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]     # no temporary leftovers


def test_failing_write_leaves_the_old_folder_untouched(tmp_path, folder, monkeypatch):
    before = snapshot(folder)
    real_open = open

    def failing_open(file, *args, **kwargs):
        if str(file).endswith("poses.csv"):
            raise OSError(28, "No space left on device", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(dsm, "open", failing_open, raising=False)
    with pytest.raises(DatasetError, match=r"poses.csv: cannot write: No space left"):
        write(random_dataset(SI), folder)
    monkeypatch.undo()
    assert snapshot(folder) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_failing_rename_restores_the_old_folder(tmp_path, folder, monkeypatch):
    before = snapshot(folder)
    real_rename = os.rename
    calls = []

    def rename(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:                                        # the new folder's move
            raise OSError(13, "Permission denied")
        return real_rename(src, dst)

    monkeypatch.setattr(dsm.os, "rename", rename)
    with pytest.raises(DatasetError, match="cannot replace folder"):
        write(random_dataset(SI), folder)
    monkeypatch.undo()
    assert snapshot(folder) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_write_refuses_to_replace_other_folders(tmp_path):
    other = tmp_path / "home"
    other.mkdir()
    (other / "thesis.tex").write_text("precious")
    with pytest.raises(DatasetError, match="refusing to replace"):
        write(random_dataset(SI), other)
    assert (other / "thesis.tex").read_text() == "precious"
    (tmp_path / "plain").write_text("x")
    with pytest.raises(DatasetError, match="not a folder"):
        write(random_dataset(SI), tmp_path / "plain")
    empty = tmp_path / "empty"
    empty.mkdir()
    write(random_dataset(SI), empty)                               # an empty folder is fine
    assert (empty / "arm.yaml").is_file()


def test_atomic_folder_cleans_up_on_error(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_folder(tmp_path / "new") as tmp:
            (tmp / "arm.yaml").write_text("x")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_write_yaml_and_csv_atomic(tmp_path, monkeypatch):
    y = tmp_path / "r.yaml"
    data = {"a": np.float64(1 / 3), "b": [np.int64(1), 2.5e-17], "c": {"d": np.array([1.0, 2.0])},
            "e": [{"name": "x", "v": 0.1}]}
    write_yaml_atomic(y, data)
    text = y.read_text()
    assert "c: {d: [1.0, 2.0]}\n" in text and "- {name: x, v: 0.1}\n" in text
    back = read_yaml(y)
    assert back["a"] == 1 / 3 and back["b"] == [1, 2.5e-17] and back["c"]["d"] == [1.0, 2.0]

    c = tmp_path / "cov.csv"
    cov = pd.DataFrame([[1 / 3, 1e-300], [1e-300, 2.0]], index=["j1.a", "j1.d"],
                       columns=["j1.a", "j1.d"])
    write_csv_atomic(c, cov, index=True)
    assert c.read_text().split("\n")[0] == ",j1.a,j1.d"
    back = pd.read_csv(c, index_col=0)
    np.testing.assert_array_equal(back.to_numpy(), cov.to_numpy())   # repr round trip

    def failing_replace(src, dst):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(dsm.os, "replace", failing_replace)
    with pytest.raises(DatasetError, match="r.yaml: cannot write"):
        write_yaml_atomic(y, {"a": 2})
    with pytest.raises(DatasetError, match="cov.csv: cannot write"):
        write_csv_atomic(c, cov * 2, index=True)
    monkeypatch.undo()
    assert read_yaml(y)["a"] == 1 / 3
    np.testing.assert_array_equal(pd.read_csv(c, index_col=0).to_numpy(), cov.to_numpy())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cov.csv", "r.yaml"]


# --- small helpers ------------------------------------------------------------------
def test_pose_dict_round_trip():
    rng = np.random.default_rng(3)
    T = random_transform(rng)
    for units in (SI, Units("mm", "deg")):
        d = pose_dict(T, units)
        np.testing.assert_allclose(transform_from_pose_dict(d, units, "f.yaml"), T, atol=1e-14)
        assert set(pose_dict(T, units, rpy=False)) == {"xyz"}
    d = pose_dict(T, Units("mm", "deg"))
    np.testing.assert_allclose(d["xyz"], T[:3, 3] * 1000)
    np.testing.assert_array_equal(transform_from_pose_dict({}, SI, "f.yaml"), np.eye(4))
    with pytest.raises(DatasetError, match=r"f.yaml: here must be a mapping"):
        transform_from_pose_dict([1, 2, 3], SI, "f.yaml", "here")
    with pytest.raises(DatasetError, match=r"f.yaml: here.xyz\[2\] must be a number"):
        transform_from_pose_dict({"xyz": [1, 2, True]}, SI, "f.yaml", "here")


def test_yaml_exponent_floats(tmp_path):
    f = tmp_path / "a.yaml"
    f.write_text("a: 1e-3\nb: -2E+4\nc: 1.5e3\nd: .5e-2\ne: version1e3\n")
    assert read_yaml(f) == {"a": 1e-3, "b": -2e4, "c": 1.5e3, "d": 0.005, "e": "version1e3"}


def test_quaternions_are_normalised(tmp_path):
    ds = load(make_folder(tmp_path / "ds"))
    q = ds.poses[list(dsm.QUAT)].to_numpy()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-15)
    np.testing.assert_allclose(quat_to_matrix(q[2]), rpy_to_matrix([0, 0, np.pi]), atol=1e-15)


def _big_dataset(n: int, rng) -> Dataset:
    """random_dataset's arm with n poses and n circle points (readings within the limits)."""
    ds = random_dataset(SI)
    lo, hi = ds.arm.limits().T
    lo, hi = np.maximum(lo, -2), np.minimum(hi, 2)
    big = pd.DataFrame({"pose": np.arange(n),
                        **{j: rng.uniform(lo[k], hi[k], n)
                           for k, j in enumerate(ds.arm.joint_names)},
                        "x": rng.normal(size=n), "y": rng.normal(size=n), "z": rng.normal(size=n),
                        "qw": np.ones(n), "qx": np.zeros(n), "qy": np.zeros(n), "qz": np.zeros(n),
                        "tracker": "lt", "marker": "a"})
    sweeps = np.repeat(ds.arm.joint_names, -(-n // 3))[:n]
    qc = np.tile([0.1, 0.2, 0.3], (n, 1))
    col = np.searchsorted(ds.arm.joint_names, sweeps)
    qc[np.arange(n), col] = rng.uniform(lo[col], hi[col])
    circles = pd.DataFrame({"sweep": sweeps, "pose": np.arange(n),
                            **{j: qc[:, k] for k, j in enumerate(ds.arm.joint_names)},
                            "x": rng.normal(size=n), "y": rng.normal(size=n),
                            "z": rng.normal(size=n), "tracker": "c", "marker": "a"})
    ds.poses, ds.circles = big, circles
    return ds


def test_load_time_grows_linearly_with_rows(tmp_path):
    """20000 rows load as they were written, in about 10x the time of 2000 (linear; a
    ratio in one process, not an absolute time)."""
    rng = np.random.default_rng(7)
    times = {}
    for n in (2000, 20000):
        ds = _big_dataset(n, rng)
        write(ds, tmp_path / f"big{n}")
        load(tmp_path / f"big{n}")                          # warm caches and imports
        t = time.perf_counter()
        back = load(tmp_path / f"big{n}")
        times[n] = time.perf_counter() - t
        assert len(back.poses) == n and len(back.circles) == n
        np.testing.assert_array_equal(back.poses["x"], ds.poses["x"])
    ratio = times[20000] / times[2000]
    assert ratio < 30, f"10x the rows took {ratio:.1f}x the time (linear: about 10)"


def test_rows_of_one_pose_may_carry_their_own_reading_noise(tmp_path):
    """Markers of one pose read with slightly different joint values (an outside generator
    that draws reading noise per row) load; repeated rows of a marker load too."""
    noisy = bad_row(POSES, 2, "j1", "90.3")
    noisy += "1,45,50,1,2.1,3,4,0,0,0,2,t1,m1\n"
    root = make_folder(tmp_path / "ds", poses_csv=noisy)
    ds = load(root)
    assert len(ds.poses) == 4 and ds.poses["pose"].tolist() == [0, 0, 1, 1]


def test_arm_yaml_may_carry_other_top_level_keys(tmp_path):
    root = make_folder(tmp_path / "ds", arm_yaml=ARM + "description: a test arm\n")
    assert load(root).arm.units == Units("mm", "deg")


def test_a_local_session_is_not_taken_for_a_length_unit_mix_up(tmp_path):
    """Poses of a small patch (joints within +-0.01 rad: the marker within about 10 mm of
    its centre, 0.35 % of twice sarcos5's reach) are a valid session; it was refused as
    'positions in another length unit' (below 1 %). The same positions in metres with the
    arm in mm (1000 times smaller) are still refused."""
    from dataclasses import replace
    from probcal.arms import builtin_arm
    from probcal.simulate import simulate
    from probcal.units import Units
    arm = builtin_arm("sarcos5")
    rng = np.random.default_rng(5)
    q = np.radians([10.0, 20.0, -15.0, 30.0, 5.0]) + rng.uniform(-0.01, 0.01, (30, 5))
    ds = simulate(arm, ["open-loop"], "ideal", 5, configurations=q)
    write(ds, tmp_path / "local")
    P = load(tmp_path / "local").poses[["x", "y", "z"]].to_numpy()
    assert 0.002 < np.linalg.norm(P - P.mean(axis=0), axis=1).max() < 0.02
    write(replace(ds, arm=arm.with_units(Units("mm", "deg"))), tmp_path / "mm")
    poses = pd.read_csv(tmp_path / "mm" / "poses.csv")
    poses[["x", "y", "z"]] /= 1000.0                       # metres in a mm dataset
    poses.to_csv(tmp_path / "mm" / "poses.csv", index=False)
    with pytest.raises(DatasetError, match="another length unit than arm.yaml's \\(mm\\)"):
        load(tmp_path / "mm")


def test_point_and_oriented_markers_share_one_poses_file(tmp_path):
    """FORMAT.md's qw, qx, qy, qz are optional; a rigid body tracked with its orientation
    and loose point markers go in one poses.csv, a point marker's rows leaving all four
    empty (they were refused: 'an empty or NaN value'). Calibrated, the oriented marker is
    a pose and the point one a point, and the fit is consistent; some but not all four
    empty, or one marker with and without, is one line."""
    from dataclasses import replace as dc_replace
    from probcal.arms import builtin_arm
    from probcal.calibration import calibrate
    from probcal.simulate import simulate
    ds = simulate(builtin_arm("ur5"), ["open-loop"], "ideal", 4, poses=80, markers=2,
                  orientation=True)
    write(ds, tmp_path / "D")
    poses = pd.read_csv(tmp_path / "D" / "poses.csv")
    quat = ["qw", "qx", "qy", "qz"]
    poses.loc[poses["marker"] == "m2", quat] = np.nan
    poses.to_csv(tmp_path / "D" / "poses.csv", index=False)
    loaded = load(tmp_path / "D")
    assert loaded.poses.loc[loaded.poses["marker"] == "m2", "qw"].isna().all()
    r = calibrate(loaded)
    names = set(r.parameters["name"])
    assert "marker.m1.roll" in names and "marker.m2.x" in names
    assert "marker.m2.roll" not in names
    assert r.fit["p_value"] > 1e-3
    r_mem = calibrate(dc_replace(loaded, path=None))      # the same table in memory
    assert r_mem.fit["chi2"] == pytest.approx(r.fit["chi2"])
    write(loaded, tmp_path / "again")                      # and written back (it refused)
    again = load(tmp_path / "again")
    assert again.poses.loc[again.poses["marker"] == "m2", "qw"].isna().all()
    assert np.allclose(again.poses.loc[again.poses["marker"] == "m1", quat],
                       loaded.poses.loc[loaded.poses["marker"] == "m1", quat])
    bad = poses.copy()
    bad.loc[bad.index[bad["marker"] == "m1"][0], "qx"] = np.nan
    bad.to_csv(tmp_path / "D" / "poses.csv", index=False)
    with pytest.raises(DatasetError, match="has some of qw, qx, qy, qz but not all"):
        load(tmp_path / "D")
    bad = poses.copy()
    bad.loc[bad.index[bad["marker"] == "m1"][3], quat] = np.nan
    bad.to_csv(tmp_path / "D" / "poses.csv", index=False)
    with pytest.raises(DatasetError, match="marker .m1. has no orientation at data row "
                                           "7 but has one on other rows"):
        load(tmp_path / "D")
