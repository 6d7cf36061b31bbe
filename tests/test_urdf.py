"""URDF parsing, URDF forward kinematics and the URDF -> DH conversion."""
import re
import signal
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import least_squares

from probcal.cli import main
from probcal.errors import ProbcalError
from probcal.model.kinematics import forward
from probcal.spatial import rot_y, rot_z, rpy_to_matrix
from probcal.urdf import URDFModel, parse_urdf, read_urdf, urdf_chain, urdf_forward, zero_axes

ROOT = Path(__file__).resolve().parents[1]
TIAGO = ROOT / "datasets" / "tiago"
TIAGO_URDF = TIAGO / "tiago.urdf"
TIAGO_JOINTS = ["torso_lift_joint"] + [f"arm_{i}_joint" for i in range(1, 8)]


def _fmt(values):
    return " ".join(v if isinstance(v, str) else repr(float(v)) for v in values)


def make_urdf(joints, name="synth", extra=""):
    """URDF text of a chain l0 -> l1 -> ... from (type, xyz, rpy, axis, extra_xml) tuples."""
    links = "".join(f'<link name="l{i}"/>' for i in range(len(joints) + 1))
    body = []
    for i, (jtype, xyz, rpy, axis, more) in enumerate(joints):
        ax = "" if axis is None else f'<axis xyz="{_fmt(axis)}"/>'
        body.append(
            f'<joint name="j{i + 1}" type="{jtype}"><parent link="l{i}"/>'
            f'<child link="l{i + 1}"/><origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'
            f'{ax}{more}</joint>')
    return f'<?xml version="1.0"?><robot name="{name}">{links}{"".join(body)}{extra}</robot>'


@contextmanager
def deadline(seconds=20):
    """Fail the block with TimeoutError instead of letting it hang (Unix, main thread)."""
    def stop(*_):
        raise TimeoutError(f"still running after {seconds} s")
    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def cyclic_tiago(folder) -> Path:
    """A copy of tiago.urdf whose base_footprint_joint hangs base_link off the tool link:
    a loop base_link -> ... -> wrist_ft_tool_link -> base_link (base_footprint is left alone)."""
    text = TIAGO_URDF.read_text()
    old = '<joint name="base_footprint_joint" type="fixed">\n    <parent link="base_footprint"/>'
    assert old in text
    path = Path(folder) / "cyclic.urdf"
    path.write_text(text.replace(old, old.replace('"base_footprint"', '"wrist_ft_tool_link"')))
    return path


def cli(capsys, *args):
    """(exit code, stderr) of ``probcal ARGS``."""
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err.strip()


def random_q(chain, rng, count=50):
    lim = chain.arm.limits()
    return rng.uniform(lim[:, 0], lim[:, 1], size=(count, chain.arm.n))


def assert_dh_matches_urdf(chain, seed=1, tol=1e-9):
    q = random_q(chain, np.random.default_rng(seed))
    T_urdf = urdf_forward(chain, q)
    T_dh = chain.base2dh @ forward(chain.arm, q) @ chain.tip2last
    assert np.abs(T_urdf - T_dh).max() < tol


# --- parsing and URDF FK ----------------------------------------------------------------
def test_tiago_chain_parsed():
    model = read_urdf(TIAGO_URDF)
    assert model.name == "tiago" and model.root == "base_footprint"
    chain = model.chain("base_footprint", "wrist_ft_tool_link")
    assert len(chain) == 13
    moving = [j for j in chain if j.moving]
    assert [j.name for j in moving] == TIAGO_JOINTS
    assert moving[0].type == "prismatic" and moving[0].limits == (0.0, 0.35)
    assert moving[1].limits == pytest.approx((0.0, 2.74889357189))
    assert sum(j.type == "fixed" for j in chain) == 5


def test_urdf_forward_planar_closed_form():
    # Two revolute joints about y, links of 0.3 and 0.2 m along x: planar arm in x-z.
    text = make_urdf([("revolute", (0, 0, 0.1), (0, 0, 0), (0, 1, 0), '<limit lower="-3" upper="3"/>'),
                      ("continuous", (0.3, 0, 0), (0, 0, 0), (0, 1, 0), ""),
                      ("fixed", (0.2, 0, 0), (0, 0, 0), None, "")])
    model = parse_urdf(text)
    q = np.array([[0.3, -0.7], [1.0, 0.4]])
    T = urdf_forward(model, q, "l0", "l3")
    for Ti, (a, b) in zip(T, q):
        # rotation about +y by a maps x to (cos a, 0, -sin a)
        x = 0.3 * np.cos(a) + 0.2 * np.cos(a + b)
        z = 0.1 - 0.3 * np.sin(a) - 0.2 * np.sin(a + b)
        assert Ti[:3, 3] == pytest.approx([x, 0.0, z], abs=1e-12)
        assert Ti[:3, :3] == pytest.approx(rot_y(a + b), abs=1e-12)


def test_urdf_forward_prismatic_and_origin_order():
    # origin (rotate 90 deg about z, move 1 along x), then translate q along the child's x.
    text = make_urdf([("prismatic", (1, 0, 0), (0, 0, np.pi / 2), (1, 0, 0),
                       '<limit lower="0" upper="1"/>')])
    T = urdf_forward(parse_urdf(text), [[0.25]], "l0", "l1")[0]
    assert T[:3, 3] == pytest.approx([1.0, 0.25, 0.0], abs=1e-12)
    assert T[:3, :3] == pytest.approx(rot_z(np.pi / 2), abs=1e-12)


def test_axis_default_and_normalised():
    text = make_urdf([("revolute", (0, 0, 0), (0, 0, 0), None, '<limit lower="-1" upper="1"/>'),
                      ("revolute", (0, 0, 0), (0, 0, 0), (0, 3, 4), '<limit lower="-1" upper="1"/>')])
    j1, j2 = parse_urdf(text).joints
    assert j1.axis == pytest.approx([1, 0, 0])
    assert j2.axis == pytest.approx([0, 0.6, 0.8])


def test_tiago_fk_reproduces_published_registration_fit():
    """The README's check: registration-only fit of point BL on training, 3.37 / 4.87 mm."""
    model = read_urdf(TIAGO_URDF)

    def load(name):
        df = pd.read_csv(TIAGO / name)
        return (urdf_forward(model, df[TIAGO_JOINTS].to_numpy(), "base_footprint",
                             "wrist_ft_tool_link"), df[["x1", "y1", "z1"]].to_numpy())

    def residual(x, T, y):
        p = T[:, :3, :3] @ x[6:] + T[:, :3, 3]
        return (p @ rpy_to_matrix(x[3:6]).T + x[:3] - y).ravel()

    T, y = load("qualisys_2021-11-30_static_postures.csv")
    fit = least_squares(residual, np.zeros(9), args=(T, y))
    rmse = lambda r: 1e3 * np.sqrt(np.mean(np.sum(r.reshape(-1, 3) ** 2, axis=1)))
    assert rmse(fit.fun) == pytest.approx(3.37, abs=0.005)
    assert fit.x[:3] == pytest.approx([0.0065, 0.1960, -0.3338], abs=6e-4)
    assert fit.x[6:] == pytest.approx([0.0645, 0.0011, 0.0684], abs=6e-4)
    Tv, yv = load("qualisys_2021-11-26_static_postures.csv")
    assert rmse(residual(fit.x, Tv, yv)) == pytest.approx(4.87, abs=0.005)


# --- errors -----------------------------------------------------------------------------
LIM = '<limit lower="-1" upper="1"/>'


@pytest.mark.parametrize("text, base, tip, match", [
    (make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM)]), "l0", "nope",
     "unknown tip link 'nope'"),
    (make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM)]), "base", "l1",
     "unknown base link 'base'"),
    (make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM)]), "l1", "l0",
     "no chain from 'l1' to 'l0'.*swap"),
    (make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM)]), "l1", "l1",
     "same link"),
    (make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM),
                ("planar", (0, 0, 0), (0, 0, 0), (0, 0, 1), "")]), "l0", "l2",
     "'j2'.*is planar"),
    (make_urdf([("floating", (0, 0, 0), (0, 0, 0), None, ""),
                ("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM)]), "l0", "l2",
     "'j1'.*is floating"),
])
def test_chain_errors(text, base, tip, match):
    with pytest.raises(ProbcalError, match=match) as e:
        parse_urdf(text, file="robot.urdf").chain(base, tip)
    assert str(e.value).startswith("robot.urdf: ") and "\n" not in str(e.value)


def test_branch_is_no_chain():
    text = ('<robot name="r"><link name="a"/><link name="b"/><link name="c"/>'
            '<joint name="ab" type="fixed"><parent link="a"/><child link="b"/></joint>'
            '<joint name="ac" type="fixed"><parent link="a"/><child link="c"/></joint></robot>')
    with pytest.raises(ProbcalError, match="no chain from 'b' to 'c'"):
        parse_urdf(text, "r.urdf").chain("b", "c")


@pytest.mark.parametrize("text, match", [
    ("<robot><link name='a'/>", "not valid XML"),
    ("<model name='x'/>", "root element is <model>"),
    (make_urdf([("revolute", (0, 0, "x"), (0, 0, 0), (0, 0, 1), LIM)]),
     "joint 'j1': <origin xyz=.* is not 3 numbers"),
    (make_urdf([("revolute", (0, 0, 0), (0, 0), (0, 0, 1), LIM)]), "joint 'j1': <origin rpy="),
    (make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), '<limit lower="a" upper="1"/>')]),
     "joint 'j1': <limit lower='a'> is not a number"),
    (make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), '<limit lower="1" upper="-1"/>')]),
     "joint 'j1': <limit lower='1' upper='-1'> has lower > upper$"),
    (make_urdf([("prismatic", (0, 0, 0), (0, 0, 0), (0, 0, 1), '<limit lower="0.2"/>')]),
     r"joint 'j1': <limit lower='0.2' upper=None> has lower > upper \(an absent bound is 0\)"),
    (make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 0), LIM)]), "zero axis"),
    (make_urdf([("weird", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM)]), "unknown type 'weird'"),
    ('<robot name="r"><link name="a"/><joint name="j" type="fixed"><parent link="a"/>'
     '<child link="b"/></joint></robot>', "child link 'b' is not defined"),
    ('<robot name="r"><link name="a"/><link name="b"/><link name="c"/>'
     '<joint name="j1" type="fixed"><parent link="a"/><child link="c"/></joint>'
     '<joint name="j2" type="fixed"><parent link="b"/><child link="c"/></joint></robot>',
     "child of two joints"),
])
def test_parse_errors(text, match):
    with pytest.raises(ProbcalError, match=match) as e:
        parse_urdf(text, file="bad.urdf")
    assert str(e.value).startswith("bad.urdf: ")


def test_equal_or_absent_limits_give_none():
    def limits(lim, jtype="revolute"):
        joint = (jtype, (0, 0, 0), (0, 0, 0), (0, 0, 1), lim)
        return parse_urdf(make_urdf([joint])).joints[0].limits
    assert limits('<limit lower="0.5" upper="0.5"/>') is None
    assert limits('<limit effort="1" velocity="1"/>') is None          # both absent: 0, 0
    assert limits("") is None
    assert limits('<limit lower="1" upper="-1"/>', "continuous") is None   # ignored
    assert limits('<limit upper="0.3"/>', "prismatic") == (0.0, 0.3)


LOOP = ('<robot name="r"><link name="a"/><link name="b"/><link name="c"/><link name="d"/>'
        '<joint name="ab" type="fixed"><parent link="a"/><child link="b"/></joint>'
        '<joint name="bc" type="fixed"><parent link="b"/><child link="c"/></joint>'
        '<joint name="cd" type="fixed"><parent link="c"/><child link="d"/></joint>'
        '<joint name="db" type="fixed"><parent link="d"/><child link="b"/></joint></robot>')


@pytest.mark.parametrize("text, loop", [
    # a root link (a) exists, yet b -> c -> d -> b is a loop
    (LOOP.replace('<joint name="ab" type="fixed"><parent link="a"/><child link="b"/></joint>',
                  ""), "b -[bc]-> c -[cd]-> d -[db]-> b"),
    # no root link at all: every link is some joint's child
    (LOOP.replace('<joint name="ab" type="fixed"><parent link="a"/><child link="b"/>',
                  '<joint name="ba" type="fixed"><parent link="b"/><child link="a"/>'),
     "b -[bc]-> c -[cd]-> d -[db]-> b"),
    ('<robot name="r"><link name="a"/><link name="b"/><joint name="aa" type="fixed">'
     '<parent link="a"/><child link="a"/></joint></robot>', "a -[aa]-> a"),
])
def test_loop_is_a_one_line_error(text, loop):
    with pytest.raises(ProbcalError, match="the joints form a loop") as e:
        parse_urdf(text, file="loop.urdf")
    msg = str(e.value)
    assert msg.startswith("loop.urdf: ") and "\n" not in msg
    if loop:
        assert loop in msg


def test_tiago_with_a_loop_names_it(tmp_path):
    with deadline():
        with pytest.raises(ProbcalError) as e:
            read_urdf(cyclic_tiago(tmp_path))
    msg = str(e.value)
    assert msg.startswith(f"{tmp_path / 'cyclic.urdf'}: the joints form a loop")
    assert "wrist_ft_tool_link -[base_footprint_joint]-> base_link" in msg
    assert "torso_lift_link -[arm_1_joint]-> arm_1_link" in msg


def test_walks_round_a_loop_stop():
    """A URDFModel built without parse_urdf (which refuses loops) cannot hang either."""
    model = parse_urdf(LOOP.replace('<joint name="db" type="fixed"><parent link="d"/>'
                                    '<child link="b"/></joint>', ""), "loop.urdf")
    ab, bc, cd = model.joints
    looped = URDFModel(model.name, model.links, (ab, bc, cd, replace_parent(ab, "d")),
                       file="loop.urdf")
    with deadline():
        with pytest.raises(ProbcalError, match="loop.urdf: the joints form a loop"):
            looped.chain("a", "d")
        with pytest.raises(ProbcalError, match="loop.urdf: the joints form a loop"):
            URDFModel("r", ("c",), (replace_parent(bc, "c"),), file="loop.urdf").root


def replace_parent(joint, parent):
    from dataclasses import replace
    return replace(joint, parent=parent)


def test_cli_from_urdf_with_a_loop(tmp_path, capsys):
    with deadline():
        code, err = cli(capsys, "model", "from-urdf", cyclic_tiago(tmp_path), "--base",
                        "base_footprint", "--tip", "wrist_ft_tool_link", "--out",
                        tmp_path / "arm.yaml")
    assert code == 2 and "\n" not in err and "cyclic.urdf: the joints form a loop" in err
    assert not (tmp_path / "arm.yaml").exists()


def test_missing_file(tmp_path):
    with pytest.raises(ProbcalError, match="missing.urdf: cannot read"):
        read_urdf(tmp_path / "missing.urdf")


def test_transmission_joints_ignored():
    extra = ('<transmission name="t"><joint name="j1"><hardwareInterface>x</hardwareInterface>'
             '</joint></transmission>')
    model = parse_urdf(make_urdf([("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM)],
                                 extra=extra))
    assert [j.name for j in model.joints] == ["j1"]


# --- URDF -> DH -------------------------------------------------------------------------
def test_tiago_dh_matches_urdf():
    chain = urdf_chain(TIAGO_URDF, "base_footprint", "wrist_ft_tool_link")
    assert chain.arm.joint_names == TIAGO_JOINTS
    assert [j.type for j in chain.arm.joints] == ["prismatic"] + ["revolute"] * 7
    assert chain.arm.joints[0].limits == (0.0, 0.35)
    assert chain.arm.joints[4].limits == pytest.approx((-0.392699081699, 2.35619449019))
    assert_dh_matches_urdf(chain)


def test_tiago_sub_chain_matches_urdf():
    chain = urdf_chain(TIAGO_URDF, "torso_lift_link", "arm_7_link")
    assert chain.arm.joint_names == TIAGO_JOINTS[1:]
    assert_dh_matches_urdf(chain, seed=2)


def _random_rpy(rng):
    return tuple(rng.uniform(-np.pi, np.pi, 3))


def synthetic_cases():
    rng = np.random.default_rng(7)
    lim = '<limit lower="-2.5" upper="2.5"/>'
    plim = '<limit lower="-0.2" upper="0.4"/>'
    generic = [("revolute", tuple(rng.uniform(-0.3, 0.3, 3)), _random_rpy(rng),
                tuple(rng.normal(size=3)), lim) for _ in range(6)]
    # A planar arm: three parallel axes along y (not z), one continuous, fixed joints between.
    planar = [("fixed", (0.1, 0.2, 0.3), (0.3, -0.2, 0.1), None, ""),
              ("revolute", (0, 0, 0.2), (0, 0, 0), (0, 1, 0), lim),
              ("continuous", (0.4, 0, 0), (0, 0, 0), (0, 1, 0), ""),
              ("fixed", (0.05, 0, 0.01), (0, 0, 0), None, ""),
              ("revolute", (0.3, 0.02, 0), (0, 0, 0), (0, -1, 0), lim),
              ("fixed", (0.1, 0, 0), (0.2, 0.3, -0.4), None, "")]
    # Prismatic joints (one first, parallel to the next revolute, like a torso lift; one
    # in the middle along x) and axes in every direction.
    prismatic = [("prismatic", (0.1, 0, 0.5), (0, 0, 0), (0, 0, 1), plim),
                 ("revolute", (0.2, 0.05, 0.1), (0, 0, -np.pi / 2), (0, 0, 1), lim),
                 ("revolute", (0.1, 0, 0), (np.pi / 2, 0, 0), (0, 0, 1), lim),
                 ("prismatic", (0.2, 0.03, 0), (0, 0, 0), (1, 0, 0), plim),
                 ("revolute", (0, 0, 0.15), _random_rpy(rng), (0.3, -0.4, 0.5), lim),
                 ("fixed", (0, 0, 0.05), _random_rpy(rng), None, "")]
    # Consecutive parallel axes not along any frame axis, with offsets along the axis.
    n = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    parallel = [("revolute", (0.0, 0.0, 0.1), (0, 0, 0), tuple(n), lim),
                ("revolute", tuple(0.3 * np.cross(n, [0, 0, 1]) + 0.05 * n), (0, 0, 0),
                 tuple(n), lim),
                ("revolute", (0.2, -0.1, 0.3), (0.4, 0.5, 0.6), (0, 0, 1), lim),
                ("revolute", (0, 0, 0), (0, 0, 0), (1, 0, 0), lim)]
    # SCARA: R, R, P, R all vertical (the prismatic one pointing down).
    scara = [("revolute", (0, 0, 0.4), (0, 0, 0), (0, 0, 1), lim),
             ("revolute", (0.3, 0, 0), (0, 0, 0), (0, 0, 1), lim),
             ("prismatic", (0.25, 0, 0), (0, 0, 0), (0, 0, -1), plim),
             ("revolute", (0, 0, -0.1), (0, 0, 0), (0, 0, 1), lim)]
    # Gantry: three orthogonal prismatic joints, then a revolute one.
    gantry = [("prismatic", (0, 0, 0), (0, 0, 0), (1, 0, 0), plim),
              ("prismatic", (0.1, 0, 0), (0, 0, 0), (0, 1, 0), plim),
              ("prismatic", (0, 0.2, 0), (0, 0, 0), (0, 0, 1), plim),
              ("revolute", (0.05, 0, 0.1), (0, 0, 0), (0, 0, 1), lim)]
    return {"generic-6R": generic, "planar-parallel-y": planar, "prismatic": prismatic,
            "parallel-skew": parallel, "scara": scara, "gantry": gantry}


@pytest.mark.parametrize("case", list(synthetic_cases()))
def test_synthetic_dh_matches_urdf(case):
    joints = synthetic_cases()[case]
    text = make_urdf(joints)
    chain = urdf_chain(parse_urdf(text, f"{case}.urdf"), "l0", f"l{len(joints)}")
    assert chain.arm.n == sum(j[0] != "fixed" for j in joints)
    assert_dh_matches_urdf(chain, seed=3)


def test_parallel_axes_give_hayati_links():
    joints = synthetic_cases()["planar-parallel-y"]
    chain = urdf_chain(parse_urdf(make_urdf(joints)), "l0", "l6")
    assert [j.is_hayati for j in chain.arm.joints] == [True, True, False]
    assert chain.arm.joints[1].limits is None            # continuous
    plain = urdf_chain(parse_urdf(make_urdf(joints)), "l0", "l6", hayati=False)
    assert not any(j.is_hayati for j in plain.arm.joints)
    assert_dh_matches_urdf(plain)


def test_mimic_noted():
    joints = [("revolute", (0, 0, 0), (0, 0, 0), (0, 0, 1), LIM),
              ("revolute", (0.2, 0, 0), (np.pi / 2, 0, 0), (0, 0, 1),
               LIM + '<mimic joint="j1" multiplier="2"/>')]
    chain = urdf_chain(parse_urdf(make_urdf(joints)), "l0", "l2")
    assert chain.arm.n == 2
    assert any("'j2' mimics 'j1'" in n for n in chain.notes)


def test_zero_axes_of_tiago():
    d, p, _ = zero_axes(read_urdf(TIAGO_URDF).chain("base_footprint", "wrist_ft_tool_link"))
    assert d[0] == pytest.approx([0, 0, 1]) and d[1] == pytest.approx([0, 0, 1])
    assert p[1] == pytest.approx([-0.062 + 0.15505, 0.014, 0.0985 + 0.193 + 0.597 - 0.151])


def test_urdf_forward_checks_q():
    chain = urdf_chain(TIAGO_URDF, "torso_lift_link", "arm_7_link")
    with pytest.raises(ProbcalError, match=r"q must be \(N, 7\)"):
        urdf_forward(chain, np.zeros((2, 8)))
    with pytest.raises(ProbcalError, match="needs base and tip"):
        urdf_forward(TIAGO_URDF, np.zeros(7))


def test_units_and_name():
    from probcal.units import Units
    chain = urdf_chain(TIAGO_URDF, "base_footprint", "wrist_ft_tool_link",
                       units=Units("mm", "deg"), name="tiago-arm")
    assert chain.arm.units == Units("mm", "deg") and chain.arm.name == "tiago-arm"
    d = chain.arm.to_dict()
    assert d["joints"][7]["d"] == pytest.approx(66.575)       # 46 + 7.85 + 12.725 mm
    assert d["joints"][0]["limits"] == pytest.approx([0.0, 350.0])


# --- from-urdf: outputs and options -----------------------------------------------------
TIP = ["--base", "base_footprint", "--tip", "wrist_ft_tool_link"]


def test_from_urdf_refuses_to_write_its_input_or_one_file_twice(tmp_path, capsys, monkeypatch):
    urdf = tmp_path / "robot.urdf"
    urdf.write_text(TIAGO_URDF.read_text())
    before = urdf.read_text()
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path / "sub")
    for outs, match in [(["--out", urdf], "--out is the input URDF"),
                        (["--out", "../robot.urdf"], "--out is the input URDF"),
                        (["--out", "a.yaml", "--frames-out", urdf],
                         "--frames-out is the input URDF"),
                        (["--out", "f.yaml", "--frames-out", "../sub/f.yaml"],
                         "--frames-out is --out")]:
        code, err = cli(capsys, "model", "from-urdf", urdf, *TIP, *outs)
        assert code == 2 and match in err and "\n" not in err, (outs, err)
    assert urdf.read_text() == before
    assert not list((tmp_path / "sub").iterdir())


def test_from_urdf_out_under_a_file_or_a_directory(tmp_path, capsys):
    (tmp_path / "somefile").write_text("x")
    (tmp_path / "adir").mkdir()
    arm = tmp_path / "arm.yaml"
    arm.write_text("earlier\n")
    for outs, match in [(["--out", tmp_path / "somefile" / "x.yaml"], "somefile is a file"),
                        (["--out", tmp_path / "somefile" / "a" / "x.yaml"],
                         "somefile is a file"),
                        (["--out", tmp_path / "adir"], "--out is a directory"),
                        (["--out", arm, "--frames-out", tmp_path / "somefile" / "f.yaml"],
                         "--frames-out: .*somefile is a file"),
                        (["--out", arm, "--frames-out", tmp_path / "adir"],
                         "--frames-out is a directory")]:
        code, err = cli(capsys, "model", "from-urdf", TIAGO_URDF, *TIP, *outs)
        assert code == 2 and "\n" not in err and "Error" not in err, (outs, err)
        assert re.search(match, err), err
    assert arm.read_text() == "earlier\n"                 # not overwritten by a failing run
    assert list((tmp_path / "adir").iterdir()) == []


@pytest.mark.parametrize("options, match", [
    (["--frames-out", "f.yaml", "--marker-xyz", "1", "nan", "3"],
     "--marker-xyz 1.0 nan 3.0: coordinates must be finite"),
    (["--frames-out", "f.yaml", "--marker-xyz", "inf", "0", "0"], "--marker-xyz inf"),
    (["--frames-out", "f.yaml", "--markers", "a", "b", "a"], "--markers: a given more than once"),
    (["--markers", "a", "b"], "--markers without --frames-out"),
    (["--marker-xyz", "1", "2", "3"], "--marker-xyz without --frames-out"),
    (["--tracker", "q", "--marker-orientation"],
     "--tracker, --marker-orientation without --frames-out"),
])
def test_from_urdf_frame_options_checked(tmp_path, capsys, monkeypatch, options, match):
    monkeypatch.chdir(tmp_path)
    code, err = cli(capsys, "model", "from-urdf", TIAGO_URDF, *TIP, "--out", "arm.yaml",
                    *options)
    assert code == 2 and err.startswith(f"probcal: error: {match}") and "\n" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_from_urdf_frames_defaults(tmp_path, capsys):
    from probcal.dataset import read_yaml
    code, _ = cli(capsys, "model", "from-urdf", TIAGO_URDF, *TIP, "--out", tmp_path / "a.yaml",
                  "--frames-out", tmp_path / "new" / "f.yaml")
    frames = read_yaml(tmp_path / "new" / "f.yaml")
    assert code == 0 and list(frames["trackers"]) == ["poses"]
    assert list(frames["markers"]) == ["poses"] and list(frames["markers"]["poses"]) == ["xyz"]


def test_real_world_urdf_quirks(tmp_path, capsys):
    """From an audit of real URDFs: blanks before <?xml (Baxter's xacro output) are read;
    with two root links (an orphan link listed first) the default --base is the root
    above --tip, not the first root; xacro left in the file is a one-line 'run xacro
    first'; a URDF in mm gets one note."""
    joints = [("revolute", (0, 0, 0.3), (0, 0, 0), (0, 0, 1), ""),
              ("revolute", (0.4, 0, 0), (0, 0, 0), (0, 1, 0), "")]
    text = make_urdf(joints)
    blank = tmp_path / "blank.urdf"
    blank.write_text("  \n  " + text)
    assert cli(capsys, "model", "from-urdf", blank, "--tip", "l2", "--out",
               tmp_path / "a.yaml")[0] == 0
    two = tmp_path / "two_roots.urdf"
    two.write_text(text.replace('<link name="l0"/>', '<link name="orphan"/><link name="l0"/>'))
    assert read_urdf(two).root == "orphan" and read_urdf(two).root_of("l2") == "l0"
    assert cli(capsys, "model", "from-urdf", two, "--tip", "l2", "--out",
               tmp_path / "b.yaml")[0] == 0
    xacro = text.replace('<robot name="synth">',
                         '<robot name="synth" xmlns:xacro="http://www.ros.org/wiki/xacro">')
    for name, bad, phrase in (
            ("expr", xacro.replace('xyz="0.4 0.0 0.0"', 'xyz="${a} 0 0"'),
             "unexpanded xacro expression in <origin xyz='${a} 0 0'>: run xacro first"),
            ("include", xacro.replace("</robot>", '<xacro:include filename="arm.xacro"/>'
                                                  "</robot>"),
             "unexpanded xacro element <xacro:include>: run xacro first")):
        path = tmp_path / f"{name}.urdf"
        path.write_text(bad)
        code, err = cli(capsys, "model", "from-urdf", path, "--tip", "l2", "--out",
                        tmp_path / f"{name}.yaml")
        assert code == 2 and "\n" not in err and phrase in err and str(path) in err, err
    harmless = tmp_path / "property.urdf"                 # defines nothing the robot needs
    harmless.write_text(xacro.replace("</robot>", '<xacro:property name="k" value="1"/></robot>'))
    assert len(read_urdf(harmless).joints) == 2
    mm = tmp_path / "mm.urdf"
    mm.write_text(make_urdf([(t, tuple(1000 * v for v in x), r, a, m)
                             for t, x, r, a, m in joints]))
    code = main(["model", "from-urdf", str(mm), "--tip", "l2", "--out", str(tmp_path / "m.yaml")])
    printed = capsys.readouterr().out
    assert code == 0 and printed.count("note:") == 1
    assert "2 joint origin(s) of the chain lie beyond 10 m" in printed and "in mm?" in printed
