"""Built-in arms: published poses, independent forward kinematics, loading and the CLI."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from probcal import arms
from probcal.cli import main
from probcal.errors import ProbcalError
from probcal.model.arm import Arm
from probcal.model.kinematics import forward
from probcal.units import Units

NAMES = ["iiwa14", "puma560", "sarcos5", "ur5"]
DEG = np.pi / 180


# --- an independent oracle: plain 4x4 matrix products, nothing from probcal ------------
def _rz(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rx(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[1.0, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])


def _trans(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ \
        np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ \
        np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    T = np.eye(4)
    T[:3, :3] = R
    return T


def dh_fk(table, q):
    """Standard DH: rows (d, a, alpha) in m and rad; T = prod Rz(q) Tz(d) Tx(a) Rx(alpha)."""
    T = np.eye(4)
    for (d, a, alpha), qj in zip(table, q):
        T = T @ _rz(qj) @ _trans(0, 0, d) @ _trans(a, 0, 0) @ _rx(alpha)
    return T


# Robotics Toolbox for Python, models.DH.Puma560: d1 = 26.45 inch.
PUMA_DH = [(26.45 * 0.0254, 0.0, 90 * DEG), (0.0, 0.4318, 0.0), (0.15005, 0.0203, -90 * DEG),
           (0.4318, 0.0, 90 * DEG), (0.0, 0.0, -90 * DEG), (0.0, 0.0, 0.0)]
# Universal Robots' UR5 standard DH table.
UR5_DH = [(0.089159, 0.0, 90 * DEG), (0.0, -0.425, 0.0), (0.0, -0.39225, 0.0),
          (0.10915, 0.0, 90 * DEG), (0.09465, 0.0, -90 * DEG), (0.0823, 0.0, 0.0)]
# iiwa_stack's iiwa14 URDF: joint origins (xyz, rpy), every joint about its own z; flange
# 0.045 m beyond link 7.
IIWA_URDF = [((0, 0, 0.1575), (0, 0, 0)), ((0, 0, 0.2025), (np.pi / 2, 0, np.pi)),
             ((0, 0.2045, 0), (np.pi / 2, 0, np.pi)), ((0, 0, 0.2155), (np.pi / 2, 0, 0)),
             ((0, 0.1845, 0), (-np.pi / 2, np.pi, 0)), ((0, 0, 0.2155), (np.pi / 2, 0, 0)),
             ((0, 0.081, 0), (-np.pi / 2, np.pi, 0))]


def urdf_fk(chain, q, flange):
    T = np.eye(4)
    for (xyz, rpy), qj in zip(chain, q):
        T = T @ _trans(*xyz) @ _rpy(*rpy) @ _rz(qj)
    return T @ _trans(*flange)


def random_q(arm, n, seed):
    lim = arm.limits()
    return np.random.default_rng(seed).uniform(lim[:, 0], lim[:, 1], size=(n, arm.n))


# --- published poses -------------------------------------------------------------------
def test_puma560_flange_at_zero_is_the_published_one():
    T = forward(arms.builtin_arm("puma560"), np.zeros(6))[0]
    np.testing.assert_allclose(T[:3, 3], [0.4521, -0.15005, 1.10363], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_puma560_at_qn_matches_the_published_pose_and_the_oracle():
    qn = np.array([0, 45, 180, 0, 45, 0]) * DEG       # the toolbox's qn
    T = forward(arms.builtin_arm("puma560"), qn)[0]
    # RVC3-python README, puma.fkine(puma.qn), printed to 4 decimals
    np.testing.assert_allclose(T[:3, 3], [0.5963, -0.1501, 0.6575], atol=6e-5)
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(T, dh_fk(PUMA_DH, qn), atol=1e-12)


def test_puma560_matches_the_oracle_for_random_q():
    arm = arms.builtin_arm("puma560")
    Q = random_q(arm, 50, seed=1)
    T = forward(arm, Q)
    for Tk, q in zip(T, Q):
        np.testing.assert_allclose(Tk, dh_fk(PUMA_DH, q), atol=1e-12)


def test_ur5_hayati_model_equals_standard_dh_for_random_q():
    arm = arms.builtin_arm("ur5")
    assert [j.is_hayati for j in arm.joints] == [False, True, True, False, False, False]
    assert all(j.beta == 0.0 for j in arm.joints if j.is_hayati)
    Q = random_q(arm, 200, seed=2)
    T = forward(arm, Q)
    for Tk, q in zip(T, Q):
        np.testing.assert_allclose(Tk, dh_fk(UR5_DH, q), rtol=0, atol=1e-12)


def test_ur5_at_zero_is_stretched_along_minus_x():
    # Worked by hand from the DH table: a2 + a3 along x0; d4 along z3 = -y0; d5 along
    # z4 = -z0 (after alpha4 = 90); d6 along z5 = -y0 (after alpha5 = -90).
    T = forward(arms.builtin_arm("ur5"), np.zeros(6))[0]
    np.testing.assert_allclose(T[:3, 3], [-0.81725, -0.19145, -0.005491], atol=1e-12)


def test_iiwa14_matches_the_urdf_chain_for_random_q():
    arm = arms.builtin_arm("iiwa14")
    Q = random_q(arm, 50, seed=3)
    T = forward(arm, Q)
    for Tk, q in zip(T, Q):
        np.testing.assert_allclose(Tk, urdf_fk(IIWA_URDF, q, (0, 0, 0.045)), atol=1e-12)


def test_iiwa14_stands_straight_up_at_zero():
    T = forward(arms.builtin_arm("iiwa14"), np.zeros(7))[0]
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.36 + 0.42 + 0.40 + 0.126], atol=1e-12)


def test_sarcos5_starts_like_the_format_example():
    arm = arms.builtin_arm("sarcos5")
    assert arm.n == 5 and not arm.hayati_mask.any()
    j1, j2 = arm.joints[:2]
    assert j1.alpha == pytest.approx(90 * DEG) and j2.alpha == pytest.approx(-90 * DEG)
    assert j2.theta_offset == pytest.approx(135 * DEG)


# --- every built-in arm ----------------------------------------------------------------
def test_list_arms():
    assert arms.list_arms() == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_builtin_loads_round_trips_and_has_limits(name):
    arm = arms.builtin_arm(name)
    assert isinstance(arm, Arm) and arm.name == name
    assert arm.units == Units("m", "deg")
    assert all(j.limits is not None and j.limits[0] < j.limits[1] for j in arm.joints)
    d = arm.to_dict()
    assert all("limits" in jd for jd in d["joints"])
    back = Arm.from_dict(yaml.safe_load(yaml.safe_dump(d)))
    assert back.param_names == arm.param_names
    assert [j.type for j in back.joints] == [j.type for j in arm.joints]
    np.testing.assert_allclose(back.params, arm.params, rtol=0, atol=1e-15)
    np.testing.assert_allclose(back.limits(), arm.limits(), rtol=0, atol=1e-14)
    assert _dicts_close(back.to_dict(), d)


def _dicts_close(a, b):
    assert a["name"] == b["name"] and a["units"] == b["units"]
    for ja, jb in zip(a["joints"], b["joints"], strict=True):
        assert ja.keys() == jb.keys()
        for k in ja:
            if isinstance(ja[k], str):
                assert ja[k] == jb[k]
            else:
                np.testing.assert_allclose(ja[k], jb[k], rtol=0, atol=1e-12)
    return True


@pytest.mark.parametrize("name", NAMES)
def test_arm_info(name):
    info = arms.arm_info(name)
    arm = arms.builtin_arm(name)
    assert info["name"] == name and info["dof"] == arm.n
    assert info["joints"] == arm.joint_names
    assert info["types"] == ["revolute"] * arm.n
    assert info["links"] == ["Hayati" if h else "DH" for h in arm.hayati_mask]
    assert len(info["source"]) > 20


def test_builtin_yaml_text_is_the_arm():
    for name in NAMES:
        data = yaml.safe_load(arms.arm_yaml(name))
        np.testing.assert_array_equal(Arm.from_dict(data).params, arms.builtin_arm(name).params)


# --- resolving names and paths ---------------------------------------------------------
def test_unknown_builtin_lists_the_names():
    with pytest.raises(ProbcalError) as e:
        arms.builtin_arm("puma")
    msg = str(e.value)
    assert "puma" in msg and all(n in msg for n in NAMES) and "\n" not in msg


def test_resolve_builtin_file_and_folder(tmp_path):
    assert arms.resolve_arm("ur5") is arms.builtin_arm("ur5")
    (tmp_path / "arm.yaml").write_text(arms.arm_yaml("puma560"))
    for given in (tmp_path / "arm.yaml", str(tmp_path / "arm.yaml"), tmp_path, str(tmp_path)):
        arm = arms.resolve_arm(given)
        np.testing.assert_array_equal(arm.params, arms.builtin_arm("puma560").params)


def test_resolve_prefers_a_path_that_looks_like_one(tmp_path, monkeypatch):
    d = tmp_path / "ur5"
    d.mkdir()
    (d / "arm.yaml").write_text(arms.arm_yaml("sarcos5"))
    monkeypatch.chdir(tmp_path)
    assert arms.resolve_arm("ur5").n == 6               # a bare built-in name
    assert arms.resolve_arm("./ur5").n == 5             # a path


@pytest.mark.parametrize("text, expected", [
    ("name: x\njoints: [\n", "YAML syntax error"),
    ("name: x\nunits: {length: m, angle: deg}\njoints:\n  - {name: j1, bogus: 1}\n",
     "unknown keys ['bogus']"),
    ("name: x\nunits: {length: inch}\njoints:\n  - {name: j1}\n", "unknown length unit"),
    ("just a string\n", "must be a mapping"),
])
def test_resolve_bad_file_names_the_file(tmp_path, text, expected):
    p = tmp_path / "arm.yaml"
    p.write_text(text)
    with pytest.raises(ProbcalError) as e:
        arms.resolve_arm(p)
    assert e.value.file == str(p) and expected in str(e.value) and "\n" not in str(e.value)


def test_resolve_missing(tmp_path):
    with pytest.raises(ProbcalError, match="nothere.yaml: file not found"):
        arms.resolve_arm(tmp_path / "nothere.yaml")
    with pytest.raises(ProbcalError, match="not a built-in arm"):
        arms.resolve_arm("nothere")


# --- CLI -------------------------------------------------------------------------------
def test_cli_lists_all_arms(capsys):
    assert main(["arms"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:4] == ["name", "dof", "joints", "source"]
    rows = {ln.split()[0]: ln.split() for ln in lines[1:]}
    assert sorted(rows) == NAMES
    assert [rows[n][1] for n in NAMES] == ["7", "6", "5", "6"]
    assert "Hayati" in " ".join(rows["ur5"])


def test_cli_prints_the_arm_yaml(capsys):
    assert main(["arms", "iiwa14"]) == 0
    out = capsys.readouterr().out
    assert out == arms.arm_yaml("iiwa14")
    assert Arm.from_dict(yaml.safe_load(out)).n == 7


def test_cli_unknown_arm_is_a_one_line_error(capsys):
    assert main(["arms", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("probcal: error: unknown built-in arm 'nope'") and err.count("\n") == 1
