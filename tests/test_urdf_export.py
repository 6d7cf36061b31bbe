"""probcal model to-urdf: a calibrated arm written back into its URDF's joint origins,
checked by an independent URDF forward kinematics of the written file."""
from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from probcal.cli import main
from probcal.model.kinematics import forward
from probcal.results import load_result
from probcal.spatial import invert_transform
from probcal.urdf import parse_urdf, urdf_chain, urdf_forward
from probcal.urdf_export import calibrated_chain, calibrated_urdf_text
from test_urdf import (TIAGO_URDF, cli, cyclic_tiago, deadline, make_urdf, random_q,
                       synthetic_cases)

CASES = {**synthetic_cases(), "tiago": None}


def _chain(case):
    if case == "tiago":
        text = TIAGO_URDF.read_text()
        return text, urdf_chain(parse_urdf(text), "base_footprint", "wrist_ft_tool_link")
    joints = synthetic_cases()[case]
    text = make_urdf(joints, extra="<!-- kept --><transmission name='t'/>")
    return text, urdf_chain(parse_urdf(text, f"{case}.urdf"), "l0", f"l{len(joints)}")


def _perturbed(arm, rng, length=1e-3, angle=np.deg2rad(0.5)):
    kinds = np.array(arm.param_kinds)
    scale = np.where(kinds == "length", length, angle)
    return arm.with_params(arm.params + rng.normal(size=len(kinds)) * scale)


@pytest.mark.parametrize("case", list(CASES))
def test_nominal_arm_gives_the_urdf_back(case):
    _, chain = _chain(case)
    cal = calibrated_chain(chain, chain.arm)
    for j in chain.moving_joints:
        assert np.abs(cal.origins[j.name] - j.origin).max() < 1e-12
    assert np.abs(cal.base2dh - chain.base2dh).max() < 1e-12
    assert np.abs(cal.tip2last - chain.tip2last).max() < 1e-12


@pytest.mark.parametrize("case", list(CASES))
def test_written_urdf_reproduces_the_calibrated_arm(case):
    text, chain = _chain(case)
    rng = np.random.default_rng(11)
    arm = _perturbed(chain.arm, rng)
    cal = calibrated_chain(chain, arm)
    out = calibrated_urdf_text(text, cal.origins)
    model = parse_urdf(out)
    q = random_q(chain, rng, 40)
    T_urdf = urdf_forward(model, q, chain.base, chain.tip)       # independent, from the text
    T_dh = cal.base2dh @ forward(arm, q) @ cal.tip2last
    assert np.abs(T_urdf - T_dh).max() < 1e-9
    # only the moving joints' origins changed; the rest of the file is kept
    moving = {j.name for j in chain.moving_joints}
    old = {j.name: j for j in parse_urdf(text).joints}
    for j in model.joints:
        assert np.array_equal(j.axis, old[j.name].axis) and j.limits == old[j.name].limits
        if j.name not in moving:
            assert np.abs(j.origin - old[j.name].origin).max() < 1e-15
    if case != "tiago":
        assert "<!-- kept -->" in out and "<transmission" in out
    # the links stay near their nominal poses (the perturbation is 1 mm / 0.5 deg)
    for j in chain.moving_joints:
        d = invert_transform(j.origin) @ cal.origins[j.name]
        assert np.linalg.norm(d[:3, 3]) < 0.02


@pytest.mark.parametrize("case", ["generic-6R", "prismatic", "tiago"])
def test_what_a_tracker_cannot_see_leaves_the_urdf_as_it_was(case):
    """Turning the whole arm about its first axis (the first joint's offset, or for a
    prismatic first joint its theta) is a motion of the arm on its base, which the
    tracker frame absorbs: the written URDF is the nominal one, the turn goes into the
    chain's mounting (base2dh)."""
    _, chain = _chain(case)
    arm = chain.arm
    first = arm.joints[0]
    turned = replace(arm, joints=(replace(first, theta_offset=first.theta_offset + 0.7),
                                  *arm.joints[1:]))
    cal = calibrated_chain(chain, turned)
    for j in chain.moving_joints:
        assert np.abs(cal.origins[j.name] - j.origin).max() < 1e-9
    assert np.abs(cal.base2dh - chain.base2dh).max() > 0.1


def test_mismatched_arm_is_a_clear_error():
    _, chain = _chain("tiago")
    _, other = _chain("generic-6R")
    with pytest.raises(Exception, match="not the chain's moving joints"):
        calibrated_chain(chain, other.arm)
    joints = synthetic_cases()["planar-parallel-y"]
    text = make_urdf(joints)
    hayati = urdf_chain(parse_urdf(text), "l0", "l6")
    plain = urdf_chain(parse_urdf(text), "l0", "l6", hayati=False)
    with pytest.raises(Exception, match="no-hayati"):
        calibrated_chain(hayati, plain.arm)


@pytest.fixture(scope="module")
def tiago_result(tmp_path_factory):
    from test_tiago import bench
    w = tmp_path_factory.mktemp("to-urdf")
    run = lambda *a: main([str(x) for x in a])          # noqa: E731
    assert run("model", "from-urdf", TIAGO_URDF, "--base", "base_footprint", "--tip",
               "wrist_ft_tool_link", "--out", w / "arm.yaml", "--units", "mm,deg",
               "--frames-out", w / "frames.yaml", "--tracker", "qualisys", "--markers",
               "p1", "p2", "p3", "p4") == 0
    csv = bench.DATA / bench.SESSIONS["train"][0]
    assert run("import", "wide", csv, "--arm", w / "arm.yaml", "--frames", w / "frames.yaml",
               "--out", w / "train", "--tracker", "qualisys", "--position-sigma", "0.2mm") == 0
    assert run("calibrate", w / "train", "--out", w / "result", "--model", "flange",
               "--quiet") == 0
    return w


def test_cli_writes_a_urdf_that_predicts_what_the_result_predicts(tiago_result, capsys):
    w = tiago_result
    out = w / "calibrated.urdf"
    assert main(["model", "to-urdf", str(w / "result"), "--urdf", str(TIAGO_URDF), "--base",
                 "base_footprint", "--tip", "wrist_ft_tool_link", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "8 joint origins" in text and "tracker qualisys" in text and "marker p1" in text
    res = load_result(w / "result")
    arm, frames = res["arm"], res["frames"]
    chain = urdf_chain(TIAGO_URDF, "base_footprint", "wrist_ft_tool_link")
    cal = calibrated_chain(chain, arm)
    # how far the tip link moved on the last DH frame (what tool offsets in it follow)
    moved = np.linalg.norm((invert_transform(chain.tip2last) @ cal.tip2last)[:3, 3]) * 1e3
    m = re.search(r"the wrist_ft_tool_link link on the last DH frame: moved ([0-9.e+-]+) mm",
                  text)
    assert m and float(m.group(1)) == pytest.approx(moved, rel=1e-3), text
    q = random_q(chain, np.random.default_rng(5), 30)
    T = urdf_forward(parse_urdf(out.read_text()), q, "base_footprint", "wrist_ft_tool_link")
    base_in_tracker = frames.trackers["qualisys"] @ invert_transform(cal.base2dh)
    for name, marker2last in frames.markers.items():
        in_tip = invert_transform(cal.tip2last) @ marker2last
        p_urdf = (base_in_tracker @ T @ in_tip)[:, :3, 3]
        p_result = (frames.trackers["qualisys"] @ forward(arm, q) @ marker2last)[:, :3, 3]
        assert np.abs(p_urdf - p_result).max() < 1e-9, name


def test_cli_errors_are_one_line(tiago_result, capsys, tmp_path):
    w = tiago_result
    base = ["--urdf", str(TIAGO_URDF), "--base", "base_footprint"]
    assert main(["model", "to-urdf", str(w / "result"), *base, "--tip",
                 "wrist_ft_tool_link", "--out", str(TIAGO_URDF)]) == 2
    assert "--out is the input URDF" in capsys.readouterr().err
    assert main(["model", "to-urdf", str(w / "result"), *base, "--tip", "arm_5_link",
                 "--out", str(tmp_path / "x.urdf")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not the chain's moving joints" in err
    assert not (tmp_path / "x.urdf").exists()
    assert main(["model", "to-urdf", str(tmp_path / "nope"), *base, "--tip",
                 "wrist_ft_tool_link", "--out", str(tmp_path / "y.urdf")]) == 2
    assert "nope" in capsys.readouterr().err


TIP = ["--base", "base_footprint", "--tip", "wrist_ft_tool_link"]


@pytest.fixture
def nominal_arm(tmp_path, capsys):
    """An arm.yaml of TIAGo's chain straight from from-urdf (the nominal arm)."""
    arm = tmp_path / "arm.yaml"
    assert main(["model", "from-urdf", str(TIAGO_URDF), *TIP, "--out", str(arm)]) == 0
    capsys.readouterr()
    return arm


def test_cli_to_urdf_with_a_loop(tmp_path, capsys, nominal_arm):
    with deadline():
        code, err = cli(capsys, "model", "to-urdf", nominal_arm, "--urdf",
                        cyclic_tiago(tmp_path), *TIP, "--out", tmp_path / "cal.urdf")
    assert code == 2 and "\n" not in err
    assert "cyclic.urdf: the joints form a loop: wrist_ft_tool_link -[base_footprint_joint]->" \
        in err
    assert not (tmp_path / "cal.urdf").exists()


def test_cli_to_urdf_bad_out_is_one_line(tmp_path, capsys, nominal_arm):
    (tmp_path / "somefile").write_text("x")
    (tmp_path / "adir").mkdir()
    (tmp_path / "result").mkdir()
    before = nominal_arm.read_text()
    for result, out, match in [
            (nominal_arm, tmp_path / "somefile" / "x.urdf", "--out: .*somefile is a file"),
            (nominal_arm, tmp_path / "adir", "--out is a directory"),
            (nominal_arm, nominal_arm, "--out is RESULT"),
            (tmp_path / "result", tmp_path / "result" / "arm.yaml",
             "--out is inside the RESULT folder"),
            (nominal_arm, TIAGO_URDF, "--out is the input URDF")]:
        code, err = cli(capsys, "model", "to-urdf", result, "--urdf", TIAGO_URDF, *TIP,
                        "--out", out)
        assert code == 2 and "\n" not in err and re.search(match, err), (out, err)
    assert nominal_arm.read_text() == before
    assert list((tmp_path / "adir").iterdir()) == list((tmp_path / "result").iterdir()) == []
    code, _ = cli(capsys, "model", "to-urdf", nominal_arm, "--urdf", TIAGO_URDF, *TIP,
                  "--out", tmp_path / "new" / "cal.urdf")
    assert code == 0 and (tmp_path / "new" / "cal.urdf").is_file()


@pytest.mark.parametrize("case", ["scara", "planar-parallel-y", "parallel-skew"])
def test_parallel_axes_keep_the_mounting_home(case):
    """Sliding a chain of (nearly) parallel axes along them, the mounting one way and
    every link back, is almost free for the gauge fit; it once moved a SCARA's mounting
    1.3 m to shave a millimetre off the links. The mounting now stays within millimetres."""
    _, chain = _chain(case)
    for seed in range(4):
        arm = _perturbed(chain.arm, np.random.default_rng(seed))
        cal = calibrated_chain(chain, arm)
        moved = np.linalg.norm(cal.base2dh[:3, 3] - chain.base2dh[:3, 3])
        assert moved < 0.02, (seed, moved)


def test_the_file_around_the_chain_is_kept_byte_for_byte(tmp_path, capsys):
    """to-urdf changes only the chain's origins: the nominal arm writes the file back
    byte for byte (TIAGo's too); the text before and after <robot> (declaration, header
    comments), namespace prefixes and the file's declared encoding are kept."""
    _, chain = _chain("tiago")
    text = TIAGO_URDF.read_text()
    nominal = {j.name: j.origin for j in chain.moving_joints}
    assert calibrated_urdf_text(text, nominal) == text
    joints = synthetic_cases()["scara"]
    body = make_urdf(joints, extra="<xacro:property name='k' value='1'/>")
    body = body.replace('<?xml version="1.0"?>', "").replace(
        '<robot name="synth">', '<robot name="synth" xmlns:xacro="http://www.ros.org/wiki/xacro">')
    src = ('<?xml version="1.0" encoding="ISO-8859-1"?>\n<!-- M\u00fcller, 5 \u00b5m -->\n'
           + body + "\n<!-- the end -->\n")
    urdf = tmp_path / "latin1.urdf"
    urdf.write_bytes(src.encode("latin-1"))
    arm_yaml = tmp_path / "arm.yaml"
    assert cli(capsys, "model", "from-urdf", urdf, "--base", "l0", "--tip", "l4", "--out",
               arm_yaml)[0] == 0
    text = arm_yaml.read_text().replace("a: 0.3,", "a: 0.301,")
    arm_yaml.write_text(text)
    out = tmp_path / "cal.urdf"
    assert cli(capsys, "model", "to-urdf", arm_yaml, "--urdf", urdf, "--base", "l0", "--tip",
               "l4", "--out", out)[0] == 0
    written = out.read_bytes().decode("latin-1")
    assert written.startswith('<?xml version="1.0" encoding="ISO-8859-1"?>\n'
                              '<!-- M\u00fcller, 5 \u00b5m -->\n<robot ')
    assert written.endswith("</robot>\n<!-- the end -->\n")
    assert 'xmlns:xacro="http://www.ros.org/wiki/xacro"' in written
    assert "<xacro:property" in written and "ns0" not in written
    assert written != src


def test_a_urdf_not_in_its_declared_encoding_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.urdf"
    bad.write_bytes(make_urdf(synthetic_cases()["scara"]).replace(
        'name="synth"', 'name="M\u00fcller"').encode("latin-1"))      # no encoding declared
    code, err = cli(capsys, "model", "from-urdf", bad, "--base", "l0", "--tip", "l4", "--out",
                    tmp_path / "a.yaml")
    assert code == 2 and "\n" not in err and "not utf-8 text" in err and str(bad) in err
    assert not (tmp_path / "a.yaml").exists()


def test_a_deflection_result_exports_its_rigid_part_at_the_mean_deflection(tiago_result,
                                                                          capsys):
    """The URDF of a result with deflection.yaml is arm.yaml's geometry, the arm at the
    training poses' mean deflection, and the command says what it lacks."""
    w = tiago_result
    assert main(["calibrate", str(w / "train"), "--out", str(w / "result-deflection"),
                 "--model", "flange", "--deflection", "arm_6_joint", "--quiet"]) == 0
    d = load_result(w / "result-deflection")["deflection"]
    assert d.mean_deflection(8)[6] != 0
    capsys.readouterr()
    out = w / "deflection.urdf"
    assert main(["model", "to-urdf", str(w / "result-deflection"), "--urdf", str(TIAGO_URDF),
                 "--base", "base_footprint", "--tip", "wrist_ft_tool_link",
                 "--out", str(out)]) == 0
    assert "the arm at the fitted poses' mean deflection" in capsys.readouterr().out


SOLIDWORKS_STYLE = """\ufeff<?xml version="1.0" encoding="utf-8"?>\r
<robot name = "sw"\r
  xmlns:xacro="http://www.ros.org/wiki/xacro">\r
  <link name="l0" />\r
  <link name="l1"><inertial><inertia\r
      ixx="1" ixy="0" ixz="0"\r
      iyy="1" iyz="0" izz="1" /></inertial></link>\r
  <link name="l2"/>\r
  <link name="l3"/>\r
  <transmission name="t"><joint name="j2"><hardwareInterface>E</hardwareInterface></joint>\r
  </transmission>\r
  <joint\r
    name="j1"\r
    type="revolute">\r
    <origin\r
      xyz="0 0 0.3"\r
      rpy="0 0 0" />\r
    <parent link="l0" /><child link="l1" />\r
    <axis xyz="0 0 1" /><limit lower="-2" upper="2" effort="1" velocity="1"/>\r
  </joint>\r
  <joint name='j2' type='revolute'>\r
    <parent link='l1'/>\r
    <child link='l2'/>\r
    <axis xyz='0 1 0'/>\r
  </joint>\r
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0.4 0 0.1"></origin><axis xyz="1 0 0"/></joint>\r
</robot>\r
"""


def test_to_urdf_rewrites_only_the_changed_origin_tags(tmp_path, capsys):
    """A SolidWorks-style file (BOM, CRLF, multi-line tags, 'name = ', mixed '/>' and ' />',
    an unused xmlns:xacro, a transmission naming j2 before j2, j2 without <origin>, j3 with
    '<origin ...></origin>'): the nominal arm writes it back byte for byte, and a calibrated
    one changes the three origin tags alone. The ElementTree rewrite reformatted the
    whole file (221 diff lines for 6 origins in an audit), dropped the BOM and the unused
    namespace."""
    urdf = tmp_path / "sw.urdf"
    urdf.write_bytes(SOLIDWORKS_STYLE.encode("utf-8"))
    arm_yaml = tmp_path / "arm.yaml"
    assert cli(capsys, "model", "from-urdf", urdf, "--tip", "l3", "--out", arm_yaml)[0] == 0
    out = tmp_path / "out.urdf"
    assert cli(capsys, "model", "to-urdf", arm_yaml, "--urdf", urdf, "--base", "l0",
               "--tip", "l3", "--out", out)[0] == 0
    assert out.read_bytes() == urdf.read_bytes()
    from probcal.dataset import load_arm, write_yaml_atomic
    nominal = load_arm(arm_yaml)
    arm = _perturbed(nominal, np.random.default_rng(4))
    write_yaml_atomic(arm_yaml, arm.to_dict(arm.units))
    assert cli(capsys, "model", "to-urdf", arm_yaml, "--urdf", urdf, "--base", "l0",
               "--tip", "l3", "--out", out)[0] == 0
    written = out.read_bytes()
    assert written.startswith(b"\xef\xbb\xbf<?xml")
    new, old = written.decode("utf-8-sig"), SOLIDWORKS_STYLE.lstrip("\ufeff")
    origins = re.findall(r"<origin [^>]*/>", new)
    assert len(origins) >= 2
    strip = lambda t: re.sub(r"<origin\b.*?(/>|</origin>)", "<origin/>", t, flags=re.S)  # noqa: E731
    assert strip(new).replace("<joint name='j2' type='revolute'>\r\n    <origin/>\r\n    ",
                              "<joint name='j2' type='revolute'>\r\n    ") == strip(old)
    assert "<transmission name=\"t\"><joint name=\"j2\"><hardwareInterface>" in new
    chain = urdf_chain(parse_urdf(new), "l0", "l3")
    cal = calibrated_chain(urdf_chain(parse_urdf(old), "l0", "l3"), arm)
    q = random_q(chain, np.random.default_rng(2), 20)
    T_urdf = urdf_forward(parse_urdf(new), q, "l0", "l3")
    assert np.abs(T_urdf - cal.base2dh @ forward(arm, q) @ cal.tip2last).max() < 1e-9


def test_to_urdf_refuses_a_urdf_with_an_origin_in_mm(tiago_result, tmp_path, capsys):
    """One <origin> typed in mm (125 for 0.125) converted to a chain 160 times RESULT's
    size; to-urdf printed a note and wrote a junk URDF (the tracker 130 m up)."""
    text = TIAGO_URDF.read_text()
    assert text.count('xyz="0.125 0.0195 -0.031"') == 1
    bad = tmp_path / "mm.urdf"
    bad.write_text(text.replace('xyz="0.125 0.0195 -0.031"', 'xyz="125 19.5 -31"'))
    out = tmp_path / "c.urdf"
    code, err = cli(capsys, "model", "to-urdf", tiago_result / "result", "--urdf", bad, "--base",
                    "base_footprint", "--tip", "wrist_ft_tool_link", "--out", out)
    assert code == 2 and "times as long as RESULT's" in err and "\n" not in err
    assert not out.exists()


def test_to_urdf_writes_the_tracker_and_markers_of_the_links(tiago_result, tmp_path, capsys):
    """From an outside audit: the tracker's pose of the base link existed only as printed
    6-digit text. --frames-out writes it (and each marker in the tip link) at full
    precision; with the calibrated URDF's own forward kinematics (independent, from its
    text) they predict what the result predicts."""
    from probcal.dataset import Frames, read_yaml
    from probcal.units import Units
    w = tiago_result
    out, frames_out = tmp_path / "cal.urdf", tmp_path / "links.yaml"
    assert main(["model", "to-urdf", str(w / "result"), "--urdf", str(TIAGO_URDF), "--base",
                 "base_footprint", "--tip", "wrist_ft_tool_link", "--out", str(out),
                 "--frames-out", str(frames_out)]) == 0
    assert f"wrote {frames_out}" in capsys.readouterr().out
    res = load_result(w / "result")
    arm, frames = res["arm"], res["frames"]
    links = Frames.from_dict(read_yaml(frames_out), Units("mm", "deg"), frames_out)
    q = random_q(urdf_chain(TIAGO_URDF, "base_footprint", "wrist_ft_tool_link"),
                 np.random.default_rng(6), 20)
    T = urdf_forward(parse_urdf(out.read_text()), q, "base_footprint", "wrist_ft_tool_link")
    for name, marker2last in frames.markers.items():
        p_links = (links.trackers["qualisys"] @ T @ links.markers[name])[:, :3, 3]
        p_result = (frames.trackers["qualisys"] @ forward(arm, q) @ marker2last)[:, :3, 3]
        assert np.abs(p_links - p_result).max() < 1e-9, name
    assert main(["model", "to-urdf", str(w / "result"), "--urdf", str(TIAGO_URDF), "--tip",
                 "wrist_ft_tool_link", "--out", str(out), "--frames-out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--frames-out" in err and "\n" not in err
