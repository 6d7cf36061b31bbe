"""Wide CSV import (TIAGo / FIGAROH layout) and the `probcal import` / `model` commands."""
import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from probcal import dataset as ds
from probcal.cli import main
from probcal.errors import DatasetError, ProbcalError
from probcal.importers import (detect_marker_groups, import_wide, parse_marker_spec,
                               parse_quantity, read_wide)
from probcal.model.arm import Arm, Joint
from probcal.units import Units

ROOT = Path(__file__).resolve().parents[1]
TIAGO = ROOT / "datasets" / "tiago"
TRAIN = TIAGO / "qualisys_2021-11-30_static_postures.csv"
TIAGO_JOINTS = ["torso_lift_joint"] + [f"arm_{i}_joint" for i in range(1, 8)]


def tiago_like_arm(units=Units("m", "rad")):
    """A stand-in with TIAGo's joint names and types (geometry is irrelevant here)."""
    return Arm("tiago", tuple([Joint("torso_lift_joint", "prismatic", d=0.8)]
                              + [Joint(n, a=0.1) for n in TIAGO_JOINTS[1:]]), units)


def write_csv(path, df):
    df.to_csv(path, index=False)
    return path


def small_wide(tmp_path, **over):
    df = pd.DataFrame({"a": [0.1, 0.2, 0.3], "b": [10.0, 20.0, 30.0],
                       "x1": [1.0, 2.0, 3.0], "y1": [4.0, 5.0, 6.0], "z1": [7.0, 8.0, 9.0],
                       "x2": [0.5, 0.6, 0.7], "y2": [0.0, 0.0, 0.0], "z2": [1.0, 1.0, 1.0]})
    for k, v in over.items():
        df[k] = v
    return write_csv(tmp_path / "wide.csv", df)


def small_arm(units=Units("m", "rad")):
    return Arm("two", (Joint("j1"), Joint("j2", "prismatic")), units)


# --- the shipped data -------------------------------------------------------------------
def test_shipped_copy_matches_protocol_hashes():
    protocol = yaml.safe_load((TIAGO / "protocol.yaml").read_text())
    files = {f: h for s in protocol["sessions"] for f, h in s["files"].items()}
    assert len(files) == 4
    for name, sha in files.items():
        assert hashlib.sha256((TIAGO / name).read_bytes()).hexdigest() == sha


def test_tiago_training_csv_becomes_37_poses_by_4_markers(tmp_path):
    arm = tiago_like_arm()
    data = import_wide(TRAIN, arm, tmp_path / "train", tracker="qualisys")
    raw = pd.read_csv(TRAIN)
    loaded = ds.load(tmp_path / "train")
    p = loaded.poses
    assert p["pose"].nunique() == 37 and len(p) == 37 * 4
    assert p.groupby("pose").size().eq(4).all()
    assert sorted(p["marker"].unique()) == ["p1", "p2", "p3", "p4"]
    assert set(p["tracker"]) == {"qualisys"}
    assert loaded.arm.joint_names == TIAGO_JOINTS
    # values survive the round trip, marker k of pose i is row i's x<k>, y<k>, z<k>
    for k in (1, 4):
        mk = p[p["marker"] == f"p{k}"].sort_values("pose")
        assert mk[["x", "y", "z"]].to_numpy() == pytest.approx(
            raw[[f"x{k}", f"y{k}", f"z{k}"]].to_numpy(), abs=1e-12)
        assert mk[TIAGO_JOINTS].to_numpy() == pytest.approx(raw[TIAGO_JOINTS].to_numpy(),
                                                            abs=1e-12)
    assert data.poses.shape == p.shape


def test_units_converted_to_the_arms(tmp_path):
    csv = small_wide(tmp_path)
    arm = small_arm(Units("mm", "deg"))
    # CSV in mm (markers, prismatic j2) and deg (revolute j1)
    p = read_wide(csv, arm, joint_map={"j1": "a", "j2": "b"}, length_unit="mm",
                  angle_unit="deg")
    assert p["j1"].to_numpy()[::2] == pytest.approx(np.radians([0.1, 0.2, 0.3]))
    assert p["j2"].to_numpy()[::2] == pytest.approx([0.01, 0.02, 0.03])
    assert p["x"].to_numpy()[::2] == pytest.approx([1e-3, 2e-3, 3e-3])
    import_wide(csv, arm, tmp_path / "d", joint_map={"j1": "a", "j2": "b"},
                length_unit="mm", angle_unit="deg")
    written = pd.read_csv(tmp_path / "d" / "poses.csv")   # in the arm's units: mm, deg
    first = written[written["pose"] == 0].iloc[0]
    assert first["j1"] == pytest.approx(0.1) and first["j2"] == pytest.approx(10.0)
    assert first["x"] == pytest.approx(1.0)


def test_marker_specs_and_order(tmp_path):
    csv = small_wide(tmp_path)
    p = read_wide(csv, small_arm(), joint_map={"j1": "a", "j2": "b"},
                  markers=["tip=x2,y2,z2", "bl=x1,y1,z1"], tracker="cam")
    assert list(p["marker"][:2]) == ["tip", "bl"] and list(p["pose"]) == [0, 0, 1, 1, 2, 2]
    assert p.iloc[1][["x", "y", "z"]].tolist() == [1.0, 4.0, 7.0]
    assert list(p.columns) == ["pose", "j1", "j2", "x", "y", "z", "tracker", "marker"]


def test_orientation_markers(tmp_path):
    csv = small_wide(tmp_path, qw=[1.0, 0.0, 0.5], qx=[0.0, 1.0, 0.5], qy=[0.0, 0.0, 0.5],
                     qz=[0.0, 0.0, 0.5])
    p = read_wide(csv, small_arm(), joint_map={"j1": "a", "j2": "b"},
                  markers=["m=x1,y1,z1,qw,qx,qy,qz"])
    assert p[["qw", "qx", "qy", "qz"]].to_numpy()[2] == pytest.approx([0.5] * 4)


def test_pose_column_and_skip_nan(tmp_path):
    csv = small_wide(tmp_path, id=[7, 8, 9], x2=[0.5, np.nan, 0.7], a=[0.1, 0.2, np.nan])
    kw = dict(joint_map={"j1": "a", "j2": "b"}, pose_column="id")
    with pytest.raises(DatasetError, match="line 4, column 'a': missing joint reading"):
        read_wide(csv, small_arm(), **kw)
    p = read_wide(csv, small_arm(), skip_nan=True, **kw)
    assert list(zip(p["pose"], p["marker"])) == [(7, "p1"), (7, "p2"), (8, "p1")]
    assert (p.attrs["rows_skipped"], p.attrs["readings_skipped"]) == (1, 1)


def test_import_says_what_skip_nan_dropped_and_names_its_tracker(tmp_path, capsys):
    """The import line counts the dropped CSV rows (a joint missing) and marker readings (a
    coordinate missing) apart; without --tracker the tracker is 'tracker' (as in earlier
    versions), or the one tracker of --frames (what from-urdf --frames-out wrote)."""
    csv = small_wide(tmp_path, j1=[0.1, 0.2, np.nan], j2=[10.0, 20.0, 30.0],
                     x2=[0.5, np.nan, 0.7])
    (tmp_path / "arm.yaml").write_text(yaml.safe_dump(small_arm().to_dict()))
    assert main(["import", "wide", str(csv), "--arm", str(tmp_path / "arm.yaml"), "--out",
                 str(tmp_path / "D"), "--skip-nan"]) == 0
    out = capsys.readouterr().out
    assert "2 poses x 2 markers" in out
    assert "dropped 1 CSV row (a joint reading missing) and 1 marker reading (a " \
           "coordinate missing)" in out
    assert set(pd.read_csv(tmp_path / "D" / "poses.csv")["tracker"]) == {"tracker"}
    (tmp_path / "frames.yaml").write_text("trackers:\n  mocap: {xyz: [0, 0, 0]}\n")
    assert main(["import", "wide", str(csv), "--arm", str(tmp_path / "arm.yaml"), "--out",
                 str(tmp_path / "F"), "--skip-nan", "--frames",
                 str(tmp_path / "frames.yaml")]) == 0
    assert "tracker 'mocap'" in capsys.readouterr().out
    assert set(pd.read_csv(tmp_path / "F" / "poses.csv")["tracker"]) == {"mocap"}


def test_nan_marker_error(tmp_path):
    csv = small_wide(tmp_path, y2=[0.0, np.nan, 0.0])
    with pytest.raises(DatasetError, match="line 3, column 'y2': missing marker coordinate"):
        read_wide(csv, small_arm(), joint_map={"j1": "a", "j2": "b"})


@pytest.mark.parametrize("kwargs, match", [
    (dict(), "missing columns 'j1', 'j2'"),
    (dict(joint_map={"j1": "a", "j9": "b"}), "'j9', not joints of arm 'two'"),
    (dict(joint_map={"j1": "a", "j2": "b"}, markers=["m=x1,y1,zz"]), "missing columns 'zz'"),
    (dict(joint_map={"j1": "a", "j2": "b"}, markers=["p1=x1,y1,z1", "p2=x1,y2,z2"]),
     "markers 'p1' and 'p2' both read column 'x1'"),
    (dict(joint_map={"j1": "a", "j2": "b"}, markers=["p1=x1,y1,a"]),
     "marker 'p1' reads column 'a', which is also a joint"),
    (dict(joint_map={"j1": "a", "j2": "b"}, markers=["m=x1,y1,z1", "m=x2,y2,z2"]),
     "duplicate marker names"),
    (dict(joint_map={"j1": "a", "j2": "b"}, pose_column="a"), "must hold integers"),
    (dict(joint_map={"j1": "a", "j2": "b"}, pose_column="id"), "repeats an id"),
    (dict(joint_map={"j1": "a", "j2": "b"}, pose_column="y2"),
     "marker 'p2' reads column 'y2', which is also a joint or pose column"),
])
def test_read_errors(tmp_path, kwargs, match):
    csv = small_wide(tmp_path, id=[4, 5, 4])
    with pytest.raises(DatasetError, match=match) as e:
        read_wide(csv, small_arm(), **kwargs)
    assert str(e.value).startswith(str(csv)) and "\n" not in str(e.value)


def test_non_numeric_and_missing_file(tmp_path):
    csv = small_wide(tmp_path, z1=["1", "oops", "2"])
    with pytest.raises(DatasetError, match="line 3, column 'z1': 'oops' is not a number"):
        read_wide(csv, small_arm(), joint_map={"j1": "a", "j2": "b"})
    with pytest.raises(DatasetError, match="file not found"):
        read_wide(tmp_path / "none.csv", small_arm())


def test_detect_groups_and_specs():
    cols = ["x2", "y2", "z2", "x10", "y10", "z10", "x1", "y1", "z1", "xx", "t"]
    assert [m.name for m in detect_marker_groups(cols, "m")] == ["m1", "m2", "m10"]
    with pytest.raises(ProbcalError, match="marker group 3: columns z3 missing"):
        detect_marker_groups(["x3", "y3"])
    assert parse_marker_spec("p1 = x1, y1 ,z1").columns == ("x1", "y1", "z1")
    for bad in ("p1", "=x,y,z", "p1=x1,y1"):
        with pytest.raises(ProbcalError):
            parse_marker_spec(bad)


def test_parse_quantity():
    assert parse_quantity("0.2mm", "length", "m") == pytest.approx(2e-4)
    assert parse_quantity("0.2", "length", "mm") == pytest.approx(2e-4)
    assert parse_quantity("1e-3", "angle", "deg") == pytest.approx(np.radians(1e-3))
    assert parse_quantity("0.05 deg", "angle", "rad") == pytest.approx(np.radians(0.05))
    assert parse_quantity("0.5mrad", "angle", "deg") == pytest.approx(5e-4)
    assert parse_quantity("250um", "length", "mm") == pytest.approx(2.5e-4)
    for bad in ("1km", "abc", "nan", "0.2deg"):
        with pytest.raises(ProbcalError, match="is not a length"):
            parse_quantity(bad, "length", "m")
    with pytest.raises(ProbcalError, match="is not an angle"):
        parse_quantity("0.5mm", "angle", "rad")


# --- commands ---------------------------------------------------------------------------
def test_cli_tiago_end_to_end(tmp_path, capsys):
    arm_yaml, frames_yaml = tmp_path / "arm.yaml", tmp_path / "frames.yaml"
    assert main(["model", "from-urdf", str(TIAGO / "tiago.urdf"), "--base", "base_footprint",
                 "--tip", "wrist_ft_tool_link", "--out", str(arm_yaml), "--units", "mm,deg",
                 "--frames-out", str(frames_yaml), "--tracker", "qualisys",
                 "--markers", "p1", "p2", "p3", "p4"]) == 0
    out = capsys.readouterr().out
    assert "base2dh" in out and "tip2last" in out and "arm_7_joint" in out
    assert main(["import", "wide", str(TRAIN), "--arm", str(arm_yaml), "--out",
                 str(tmp_path / "train"), "--tracker", "qualisys", "--frames",
                 str(frames_yaml), "--position-sigma", "0.5mm"]) == 0
    assert "37 poses x 4 markers" in capsys.readouterr().out
    data = ds.load(tmp_path / "train")
    assert data.arm.units == Units("mm", "deg")
    assert data.sensors.poses["position_sigma"] == pytest.approx(5e-4)
    assert set(data.frames.markers) == {"p1", "p2", "p3", "p4"}
    assert "qualisys" in data.frames.trackers
    # nominal frames: tracker = base_footprint, markers at the wrist_ft_tool_link origin
    from probcal.model.kinematics import forward
    from probcal.urdf import urdf_forward
    q = data.poses.groupby("pose").first()[TIAGO_JOINTS].to_numpy()
    T_dh = data.frames.trackers["qualisys"] @ forward(data.arm, q) @ data.frames.markers["p1"]
    T_urdf = urdf_forward(TIAGO / "tiago.urdf", q, "base_footprint", "wrist_ft_tool_link")
    assert np.abs(T_dh[:, :3, 3] - T_urdf[:, :3, 3]).max() < 1e-6   # mm/deg files round-trip


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["model", "from-urdf", str(TIAGO / "tiago.urdf"), "--tip", "gripper_link",
                 "--out", str(tmp_path / "a.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("probcal: error: ") and "unknown tip link 'gripper_link'" in err
    assert "\n" not in err
    arm_yaml = tmp_path / "arm.yaml"
    assert main(["model", "from-urdf", str(TIAGO / "tiago.urdf"), "--tip", "arm_7_link",
                 "--out", str(arm_yaml)]) == 0
    capsys.readouterr()
    assert main(["import", "wide", str(TRAIN), "--arm", str(arm_yaml), "--out",
                 str(tmp_path / "d"), "--joint-map", "arm_1_joint=arm_one"]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing columns 'arm_one'" in err and "\n" not in err


def test_a_csv_in_mm_imported_as_metres_is_refused(tmp_path, capsys):
    """The TIAGo CSV's marker columns written in mm but imported without --length-unit mm
    (its lengths read as metres, 1000x too far for the arm): one line naming the CSV and
    the option, nothing written; with --length-unit mm it imports."""
    import pandas as pd
    arm_yaml = tmp_path / "arm.yaml"
    assert main(["model", "from-urdf", str(TIAGO / "tiago.urdf"), "--base", "base_footprint",
                 "--tip", "wrist_ft_tool_link", "--out", str(arm_yaml)]) == 0
    d = pd.read_csv(TRAIN)
    xyz = [c for c in d.columns if c[:1] in "xyz" and c[1:].isdigit()]
    d[xyz] *= 1000.0
    csv = tmp_path / "mm.csv"
    d.to_csv(csv, index=False)
    capsys.readouterr()
    assert main(["import", "wide", str(csv), "--arm", str(arm_yaml), "--out",
                 str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{csv}: marker 'p1' positions lie up to" in err
    assert "another length unit than --length-unit's (m)?" in err
    assert not (tmp_path / "d").exists()
    assert main(["import", "wide", str(csv), "--arm", str(arm_yaml), "--out",
                 str(tmp_path / "d"), "--length-unit", "mm"]) == 0


def test_readings_beyond_the_arms_limits_name_the_line(tmp_path):
    """A reading far beyond arm.yaml's limits is a wrong unit or a bad cell: refused with
    its CSV line; within 10 % of the range beyond a limit it is over-travel, accepted."""
    arm = Arm("two", (Joint("j1", limits=(-1.0, 1.0)), Joint("j2", "prismatic",
                                                           limits=(0.0, 40.0))), Units("m", "rad"))
    ok = read_wide(small_wide(tmp_path, a=[0.1, 1.15, -1.19]), arm,
                   joint_map={"j1": "a", "j2": "b"})
    assert len(ok) == 6
    csv = small_wide(tmp_path, a=[0.1, 57.3, 0.3])          # degrees read as radians
    with pytest.raises(DatasetError, match=r"line 3, column 'a': 57.3 rad is outside the "
                                           r"limits of joint 'j1', \[-1, 1\] rad"):
        read_wide(csv, arm, joint_map={"j1": "a", "j2": "b"})
    with pytest.raises(DatasetError, match=r"line 4, column 'b': 50000 mm .* \[0, 40000\] mm"):
        read_wide(small_wide(tmp_path, b=[1.0, 2.0, 50.0e3]), arm.with_units(Units("mm", "rad")),
                  joint_map={"j1": "a", "j2": "b"}, length_unit="mm")


@pytest.mark.parametrize("text, match", [
    ("a,b,x1,y1,z1\n0.1,0.2,1,2,3,\n0.3,0.4,4,5,6,\n", None),          # trailing delimiter
    ("a,b,x1,y1,z1\n0.1,0.2,1,2,3,9\n", "line 2: 6 fields, the header has 5"),
    ("a,b,x1,x1,z1\n0.1,0.2,1,2,3\n", "duplicate columns x1"),
    ("a;b;x1;y1;z1\n0,1;0,2;1;2;3\n", "seems separated by ';'"),
    (" a , b ,x1,y1,z1\n0.1,0.2,1,2,3\n", None),                         # spaces in the header
    ("a,b,x1,y1,z1\n0.1,0.2,1,2,3\n\n0.3,x,4,5,6\n", "line 4, column 'b': 'x' is not"),
])
def test_wide_csv_layouts(tmp_path, text, match):
    """An outside audit's layouts: a delimiter at the end of every data row once shifted
    every column by one (j1 read j2's values) and a repeated column read its first copy,
    silently; now the first imports right, the second is an error. Other separators, short
    or long rows say what is wrong, and line numbers count the file's own lines."""
    csv = tmp_path / "w.csv"
    csv.write_text(text)
    if match is None:
        p = read_wide(csv, small_arm(), joint_map={"j1": "a", "j2": "b"})
        assert p["j1"].iloc[0] == pytest.approx(0.1) and p["x"].iloc[0] == pytest.approx(1.0)
        assert p["z"].iloc[0] == pytest.approx(3.0)
    else:
        with pytest.raises(DatasetError, match=match) as e:
            read_wide(csv, small_arm(), joint_map={"j1": "a", "j2": "b"})
        assert "\n" not in str(e.value)


def test_a_huge_reading_is_one_error_without_numpy_warnings(tmp_path):
    import warnings
    csv = small_wide(tmp_path, x1=[1.0, 1e308, 3.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")                 # a RuntimeWarning would fail here
        with pytest.raises(DatasetError, match="marker 'p1' positions lie beyond 1e300"):
            import_wide(csv, small_arm(), tmp_path / "D", joint_map={"j1": "a", "j2": "b"},
                        length_unit="mm")


def test_a_delimiter_ending_every_line_and_a_missing_value_name(tmp_path, capsys):
    """docs/real-robot.md: a delimiter at the end of every line is fine (the header's empty
    last name was refused); a --tracker or marker name that reads back as a missing value
    ('nan') is refused at import (it was written, and calibrate then refused the dataset)."""
    arm_yaml = tmp_path / "arm.yaml"
    assert main(["model", "from-urdf", str(TIAGO / "tiago.urdf"), "--tip", "arm_7_link",
                 "--out", str(arm_yaml)]) == 0
    trailing = tmp_path / "trailing.csv"
    trailing.write_text("".join(line + ",\n" for line in TRAIN.read_text().splitlines()))
    assert main(["import", "wide", str(trailing), "--arm", str(arm_yaml), "--out",
                 str(tmp_path / "d")]) == 0
    assert ds.load(tmp_path / "d").poses["pose"].nunique() == 37
    capsys.readouterr()
    for option in (["--tracker", "nan"], ["--markers", "None=x1,y1,z1"]):
        assert main(["import", "wide", str(TRAIN), "--arm", str(arm_yaml), "--out",
                     str(tmp_path / "e"), *option]) == 2
        err = capsys.readouterr().err.strip()
        assert "reads back as a missing value" in err and "\n" not in err, err
        assert not (tmp_path / "e").exists()
