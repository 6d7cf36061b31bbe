"""Tests of probcal.model.lines: joint axes (lines) <-> DH / Hayati parameters."""
import numpy as np
import pytest

from probcal.model import kinematics as kin
from probcal.model.arm import Arm, Joint
from probcal.model.lines import (DEFAULT_PARALLEL_TOL, Line, arm_to_lines, axis_errors,
                                 common_normal, lines_to_arm, nominally_parallel,
                                 undetermined_by_lines)
from probcal.spatial import invert_transform, pose_to_transform
from random_arms import prism5


# --- helpers -----------------------------------------------------------------------------
def random_pose(rng, t=1.0):
    return pose_to_transform(rng.uniform(-t, t, 3), rng.uniform(-np.pi, np.pi, 3))


def random_arm(rng, n, kinds=None) -> Arm:
    """Random DH arm mixing generic, intersecting, parallel, coincident, Hayati (exactly
    parallel, 1e-6 rad and 1e-2 rad off parallel) links and prismatic joints."""
    choices = ["generic", "intersecting", "parallel", "coincident", "hayati", "prismatic"]
    joints = []
    for i in range(n):
        kind = kinds[i] if kinds is not None else rng.choice(
            choices, p=[0.35, 0.1, 0.12, 0.05, 0.18, 0.2])
        name = f"j{i + 1}"
        th, d = rng.uniform(-np.pi, np.pi), rng.uniform(-0.5, 0.5)
        a, al = rng.uniform(-0.5, 0.5), rng.uniform(-np.pi, np.pi)
        flip = rng.choice([0.0, np.pi])
        if kind == "generic":
            joints.append(Joint(name, a=a, d=d, alpha=al, theta_offset=th))
        elif kind == "intersecting":
            joints.append(Joint(name, a=0.0, d=d, alpha=al, theta_offset=th))
        elif kind == "parallel":
            joints.append(Joint(name, a=a, d=d, alpha=flip, theta_offset=th))
        elif kind == "coincident":
            joints.append(Joint(name, a=0.0, d=d, alpha=flip, theta_offset=th))
        elif kind == "hayati":
            tilt = rng.choice([0.0, 1e-6, 1e-2])
            joints.append(Joint(name, a=rng.choice([-1, 1]) * rng.uniform(0.1, 0.5),
                                alpha=flip + tilt * rng.normal(), theta_offset=th,
                                beta=tilt * rng.normal()))
        else:
            joints.append(Joint(name, type="prismatic", a=a, d=d, alpha=al, theta_offset=th))
    return Arm("random", tuple(joints))


def param_diff(arm_a: Arm, arm_b: Arm) -> np.ndarray:
    """|parameter differences|, angles wrapped to [-pi, pi)."""
    d = arm_a.params - arm_b.params
    ang = np.array(arm_a.param_kinds) == "angle"
    d[ang] = (d[ang] + np.pi) % (2 * np.pi) - np.pi
    return np.abs(d)


def types_of(arm):
    return [j.type for j in arm.joints]


def max_axis_error(arm, res, W, q):
    """Largest angle/distance between the original's axes at q (in W) and the result's."""
    mine = arm_to_lines(res.arm, q, res.base2world)
    return axis_errors(mine, arm_to_lines(arm, q, W), types_of(arm)).max()


def ur5_dh() -> Arm:
    """UR5 in standard DH (negative a2, a3; parallel axes 2, 3, 4)."""
    a = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]
    d = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]
    al = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]
    return Arm("ur5-dh", tuple(Joint(f"j{i + 1}", a=a[i], d=d[i], alpha=al[i])
                               for i in range(6)))


def puma() -> Arm:
    a = [0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0]
    d = [0.0, 0.0, 0.15005, 0.4318, 0.0, 0.0]
    al = [np.pi / 2, 0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0.0]
    return Arm("puma", tuple(Joint(f"j{i + 1}", a=a[i], d=d[i], alpha=al[i])
                             for i in range(6)))


LAST = ("theta_offset", "d", "a", "alpha")


# --- lines -------------------------------------------------------------------------------
def test_line_basics():
    line = Line([0.0, 0.0, 2.0], [1.0, 2.0, 3.0])
    assert np.allclose(line.direction, [0, 0, 1])
    other = Line(line.direction, line.point + 5.0 * line.direction)
    assert np.allclose(line.moment, other.moment)       # the moment is the line's
    back = Line.from_plucker(line.direction, line.moment)
    assert np.allclose(back.point, [1.0, 2.0, 0.0])     # the point nearest the origin
    assert line.distance_to([4.0, 6.0, -7.0]) == pytest.approx(5.0)
    assert np.allclose(line.closest_point([4.0, 6.0, -7.0]), [1.0, 2.0, -7.0])
    rng = np.random.default_rng(0)
    T = random_pose(rng)
    moved = line.transformed(T)
    assert np.allclose(moved.direction, T[:3, :3] @ line.direction)
    assert moved.distance_to(T[:3, :3] @ [1.0, 2.0, 9.0] + T[:3, 3]) < 1e-12
    # a revolute joint's twist (omega, v0) gives its axis through from_plucker
    arm = puma()
    q = rng.uniform(-1, 1, 6)
    om, v0 = kin.joint_twists(arm, q)
    for line, w, v in zip(arm_to_lines(arm, q), om[0], v0[0]):
        assert axis_errors([Line.from_plucker(w, v)], [line]).max() < 1e-12
    with pytest.raises(ValueError, match="non-zero direction"):
        Line([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="3-vector"):
        Line([1.0, 0.0], [0.0, 0.0, 0.0])


def test_common_normal_skew_intersecting_parallel():
    rng = np.random.default_rng(1)
    for _ in range(20):
        l1 = Line(rng.normal(size=3), rng.normal(size=3))
        l2 = Line(rng.normal(size=3), rng.normal(size=3))
        f1, f2, dist = common_normal(l1, l2)
        # brute force: least squares in the two line parameters
        A = np.stack([l1.direction, -l2.direction], axis=1)
        t, *_ = np.linalg.lstsq(A, l2.point - l1.point, rcond=None)
        assert np.allclose(f1, l1.point + t[0] * l1.direction, atol=1e-12)
        assert np.allclose(f2, l2.point + t[1] * l2.direction, atol=1e-12)
        assert abs((f2 - f1) @ l1.direction) < 1e-12 and abs((f2 - f1) @ l2.direction) < 1e-12
        assert dist == pytest.approx(np.linalg.norm(f2 - f1))
    # intersecting lines
    l1 = Line([1.0, 0, 0], [0.0, 0, 0])
    l2 = Line([1.0, 1.0, 0], [2.0, 2.0, 0])
    f1, f2, dist = common_normal(l1, l2)
    assert dist < 1e-12 and np.allclose(f1, [0, 0, 0]) and np.allclose(f2, [0, 0, 0])
    # parallel lines (and 1e-9 rad off parallel): the normal through l1's point
    for tilt in (0.0, 1e-9):
        l2 = Line([1.0, tilt, 0], [5.0, 3.0, 4.0])
        f1, f2, dist = common_normal(l1, l2)
        assert np.allclose(f1, l1.point) and dist == pytest.approx(5.0)
        assert np.allclose(f2, [0.0, 3.0, 4.0], atol=1e-8)


def test_arm_to_lines_are_the_dh_z_axes():
    rng = np.random.default_rng(2)
    arm = random_arm(rng, 6)
    q = rng.uniform(-1, 1, 6)
    W = random_pose(rng)
    F = kin.frames(arm, q)[0]
    for j, line in enumerate(arm_to_lines(arm, q, W)):
        Fw = W @ F[j]
        assert np.allclose(line.direction, Fw[:3, 2]) and np.allclose(line.point, Fw[:3, 3])


# --- the key property --------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_round_trip_random_arms(seed):
    """arm -> lines (in a random W) -> arm with the original as template: the same arm
    (every parameter to 1e-9 when frame 0 is absorbed), the same W, and the same axes
    and last frame at other configurations."""
    rng = np.random.default_rng(100 + seed)
    for _ in range(40):
        n = int(rng.integers(2, 8))
        arm = random_arm(rng, n)
        q = rng.uniform(-1.5, 1.5, n)
        W = random_pose(rng)
        res = lines_to_arm(arm_to_lines(arm, q, W), q, types_of(arm), template=arm)
        assert res.axis_errors.max() < 1e-9
        und = set(res.undetermined)
        assert und == set(undetermined_by_lines(arm))
        err = param_diff(res.arm, arm)
        if not res.base_gauge:
            assert err.max() < 1e-9, (arm, res.arm)
            assert np.allclose(res.base2world, W, atol=1e-9)
        else:
            keep = [k for k, p in enumerate(arm.param_names) if p not in und]
            assert err[keep].max(initial=0.0) < 1e-9
        for q2 in rng.uniform(-2.5, 2.5, (3, n)):
            assert max_axis_error(arm, res, W, q2) < 1e-9
            if not res.base_gauge:
                T = res.base2world @ kin.forward(res.arm, q2)[0]
                assert np.allclose(T, W @ kin.forward(arm, q2)[0], atol=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_determined_parameters_come_from_the_lines(seed):
    """A template wrong in the determined parameters changes nothing; wrong in the
    undetermined ones, the result takes those it takes from the template (the others
    then follow from the lines and them) and still has the measured axes at every
    configuration."""
    rng = np.random.default_rng(200 + seed)
    for _ in range(30):
        n = int(rng.integers(2, 8))
        arm = random_arm(rng, n)
        q = rng.uniform(-1.5, 1.5, n)
        W = random_pose(rng)
        lines = arm_to_lines(arm, q, W)
        for base in (None, W):
            und = set(undetermined_by_lines(arm, base_known=base is not None))
            free = np.array([p in und for p in arm.param_names])
            exact = lines_to_arm(lines, q, types_of(arm), template=arm, base2world=base)
            taken = np.array([p in exact.from_template for p in arm.param_names])
            assert set(exact.from_template) <= und
            kinds = np.array(arm.param_kinds)
            small = rng.normal(size=arm.n_params) * 2e-3
            big = rng.normal(size=arm.n_params) * np.where(kinds == "angle", 0.2, 0.1)
            wrong_det = arm.with_params(arm.params + np.where(free, 0.0, small))
            res = lines_to_arm(lines, q, types_of(arm), template=wrong_det, base2world=base)
            err = param_diff(res.arm, arm)
            if not res.base_gauge:
                assert err.max() < 1e-9
            else:
                assert err[~free].max(initial=0.0) < 1e-9
            wrong_und = arm.with_params(arm.params + np.where(free, big, 0.0))
            res = lines_to_arm(lines, q, types_of(arm), template=wrong_und, base2world=base)
            assert set(res.undetermined) == und
            assert res.from_template == exact.from_template
            if not res.base_gauge:
                assert param_diff(res.arm, wrong_und)[taken].max(initial=0.0) < 1e-9
            for q2 in rng.uniform(-2.5, 2.5, (2, n)):
                assert max_axis_error(arm, res, W, q2) < 1e-9


def wrong_everywhere(arm, rng, scale=0.01):
    return arm.with_params(arm.params + rng.normal(size=arm.n_params) * scale)


def undetermined_mask(arm, res):
    return np.array([p in res.undetermined for p in arm.param_names])


@pytest.mark.parametrize("seed", range(3))
def test_every_parameter_not_listed_is_fixed_by_the_lines(seed):
    """Exact axes of a random mixed arm, a template wrong in every parameter: every
    parameter not listed undetermined is the true one (the listed ones followed the
    template: the d and a behind a placed prismatic axis, the d after parallel axes)."""
    rng = np.random.default_rng(600 + seed)
    kinds = ["generic", "prismatic", "parallel", "coincident", "hayati", "intersecting"]
    for k in range(40):
        n = int(rng.integers(3, 8))
        arm = random_arm(rng, n, None if k % 2 else
                         list(rng.choice(kinds, n, p=[0.4, 0.3, 0.1, 0.05, 0.1, 0.05])))
        q = rng.uniform(-1.5, 1.5, n)
        W = random_pose(rng)
        lines = arm_to_lines(arm, q, W)
        for base in (None, W):
            res = lines_to_arm(lines, q, types_of(arm), template=wrong_everywhere(arm, rng),
                               base2world=base)
            assert set(res.from_template) <= set(res.undetermined)
            assert set(res.undetermined) == set(undetermined_by_lines(
                arm, base_known=base is not None))
            fixed = ~undetermined_mask(arm, res)
            assert param_diff(res.arm, arm)[fixed].max(initial=0.0) < 1e-9, (arm, res.arm)
            assert max_axis_error(arm, res, W, rng.uniform(-2, 2, n)) < 1e-9


def test_prismatic_axes_gauge_is_reported_and_well_conditioned():
    """Behind the prismatic joint 2 of an R-P-R-P-R-R arm, frame 0's slide moves j2.a
    some 300 times more than j2.d: j2.a absorbs it. (j2.d did: j2.a then came out 300
    times j2.d's template error off, and was not listed undetermined.)"""
    nominal = prism5()
    rng = np.random.default_rng(14)
    kinds = np.array(nominal.param_kinds)
    truth = nominal.with_params(nominal.params + rng.normal(size=nominal.n_params)
                                * np.where(kinds == "angle", 0.003, 0.0005))
    q = rng.uniform(-0.5, 0.5, 6)
    W = random_pose(rng)
    lines = arm_to_lines(truth, q, W)
    res = lines_to_arm(lines, q, template=nominal)
    und = undetermined_mask(truth, res)
    assert {"j2.d", "j2.a", "j4.d", "j4.a", "j5.d"} <= set(res.undetermined)
    assert "j2.a" in res.from_template and "j2.d" not in res.from_template
    assert param_diff(res.arm, truth)[~und].max() < 1e-9
    # no template error is amplified: each length is as near the truth as the template's
    lengths = kinds == "length"
    assert param_diff(res.arm, truth)[lengths].max() < \
        2 * param_diff(nominal, truth)[lengths].max()
    assert max_axis_error(truth, res, W, rng.uniform(-1, 1, 6)) < 1e-12


def test_hayati_link_meeting_its_axis_behind_a_free_height():
    """A coincident link (free height and x) and then a Hayati link whose next axis
    meets the previous one (a = 0 only at the true height): its theta_offset and a (and
    alpha, beta, which are only fixed off that point) are undetermined, whatever the
    template; the next theta too."""
    arm = Arm("ch", (Joint("j1", a=0.1, d=0.2, alpha=1.0),
                     Joint("j2", a=0.0, d=0.25, alpha=0.0, theta_offset=-2.6),
                     Joint("j3", a=0.0, alpha=0.004, theta_offset=2.9, beta=0.007),
                     Joint("j4", a=0.2, d=0.18, alpha=0.8, theta_offset=-2.4),
                     Joint("j5")))
    rng = np.random.default_rng(15)
    q = rng.uniform(-1, 1, 5)
    W = random_pose(rng)
    lines = arm_to_lines(arm, q, W)
    expected = {"j2.theta_offset", "j2.d", "j3.theta_offset", "j3.a", "j3.alpha",
                "j3.beta", "j4.theta_offset", "j4.d"}
    for tmpl in (arm, wrong_everywhere(arm, rng)):
        res = lines_to_arm(lines, q, template=tmpl)
        assert expected <= set(res.undetermined)
        assert set(res.undetermined) == set(undetermined_by_lines(arm))
        assert param_diff(res.arm, arm)[~undetermined_mask(arm, res)].max() < 1e-9
        assert max_axis_error(arm, res, W, rng.uniform(-2, 2, 5)) < 1e-12


def test_frame_0_placed_behind_prismatic_runs_and_hayati_link_1():
    """Two arms whose frame 0 placement failed ('did not converge') with any template:
    three prismatic joints in a row behind a Hayati link 1, and a Hayati link 1 with
    its axis 2 prismatic; one sign of the first common normal has no solution."""
    P = dict(type="prismatic")
    arms = [
        Arm("a", (Joint("j1", a=0.375, alpha=1.544, theta_offset=0.797, beta=1e-6),
                  Joint("j2", a=0.160, d=-0.249, alpha=2.820, theta_offset=0.754),
                  Joint("j3", a=0.178, d=0.299, alpha=-2.881, theta_offset=-0.068, **P),
                  Joint("j4", a=0.465, d=-0.199, alpha=-2.883, theta_offset=2.037, **P),
                  Joint("j5", a=-0.107, d=-0.220, alpha=-1.210, theta_offset=-2.775, **P),
                  Joint("j6", a=-0.376, d=0.074, alpha=1.477, theta_offset=-1.455),
                  Joint("j7", a=-0.366, d=0.053, alpha=2.380, theta_offset=2.339))),
        Arm("b", (Joint("j1", a=0.468, alpha=1.562, theta_offset=2.372, beta=0.01),
                  Joint("j2", a=-0.339, d=0.060, alpha=1.582, theta_offset=0.893, **P),
                  Joint("j3", a=0.360, alpha=-1.528, theta_offset=2.070, beta=1e-6),
                  Joint("j4", a=-0.079, d=-0.138, alpha=1.800, theta_offset=0.623, **P),
                  Joint("j5", a=-0.219, d=0.274, alpha=1.856, theta_offset=2.036, **P),
                  Joint("j6", a=-0.467, d=-0.241, alpha=0.702, theta_offset=1.456),
                  Joint("j7", a=-0.108, d=0.144, alpha=1.004, theta_offset=-0.659)))]
    rng = np.random.default_rng(16)
    for arm in arms:
        q = rng.uniform(-2, 2, arm.n)
        W = random_pose(rng)
        lines = arm_to_lines(arm, q, W)
        exact = lines_to_arm(lines, q, template=arm)
        assert param_diff(exact.arm, arm).max() < 1e-9 and np.allclose(exact.base2world, W)
        res = lines_to_arm(lines, q, template=wrong_everywhere(arm, rng))
        assert param_diff(res.arm, arm)[~undetermined_mask(arm, res)].max() < 1e-9
        assert max_axis_error(arm, res, W, rng.uniform(-2, 2, arm.n)) < 1e-9


@pytest.mark.parametrize("seed", range(2))
def test_without_template_conventions_and_axes(seed):
    rng = np.random.default_rng(300 + seed)
    for _ in range(30):
        n = int(rng.integers(2, 8))
        arm = random_arm(rng, n)
        q = rng.uniform(-1.5, 1.5, n)
        W = random_pose(rng)
        for hayati in ([j.is_hayati for j in arm.joints], "auto"):
            res = lines_to_arm(arm_to_lines(arm, q, W), q, types_of(arm), hayati=hayati)
            assert res.arm.name == "arm" and res.arm.joint_names == arm.joint_names
            assert all(j.a >= -1e-12 for j in res.arm.joints)      # a >= 0 without template
            for q2 in rng.uniform(-2.5, 2.5, (2, n)):
                assert max_axis_error(arm, res, W, q2) < 1e-8
            assert np.allclose(res.last2world, res.base2world @ kin.forward(res.arm, q)[0])


def test_auto_hayati_picks_near_parallel_links():
    rng = np.random.default_rng(4)
    arm = random_arm(rng, 5, ["generic", "hayati", "parallel", "generic", "generic"])
    q = rng.uniform(-1, 1, 5)
    lines = arm_to_lines(arm, q)
    for flag in ("auto", True):
        res = lines_to_arm(lines, q, types_of(arm), hayati=flag)
        assert [j.is_hayati for j in res.arm.joints] == [False, True, True, False, False]
    res = lines_to_arm(lines, q, types_of(arm), hayati=False)
    assert not any(j.is_hayati for j in res.arm.joints)


# --- conventions of a template -----------------------------------------------------------
def test_ur5_negative_a_kept_with_template_and_positive_without():
    arm = ur5_dh()
    rng = np.random.default_rng(5)
    q = rng.uniform(-1, 1, 6)
    W = random_pose(rng)
    lines = arm_to_lines(arm, q, W)
    res = lines_to_arm(lines, q, template=arm)
    assert param_diff(res.arm, arm).max() < 1e-12
    assert res.arm.joints[1].a == pytest.approx(-0.425) and res.arm.joints[2].a < 0
    assert undetermined_by_lines(arm) == ["j1.theta_offset", "j1.d", "j2.d", "j3.d",
                                          "j4.d", *[f"j6.{f}" for f in LAST]]
    bare = lines_to_arm(lines, q, types_of(arm))
    assert bare.arm.joints[1].a == pytest.approx(0.425)
    assert bare.arm.joints[2].a == pytest.approx(0.39225)
    assert bare.arm.joints[0].theta_offset == pytest.approx(0.0)   # the frame 0 rule
    assert bare.arm.joints[0].d == pytest.approx(0.0)
    assert max_axis_error(arm, bare, W, rng.uniform(-2, 2, 6)) < 1e-12


def test_intersecting_axes_alpha_sign_follows_the_template():
    rng = np.random.default_rng(6)
    arm = Arm("x", (Joint("j1", a=0.3, d=0.1, alpha=1.0),
                    Joint("j2", a=0.0, d=0.2, alpha=-1.2, theta_offset=0.4),
                    Joint("j3", a=0.2, d=0.0, alpha=0.5), Joint("j4")))
    q = rng.uniform(-1, 1, 4)
    lines = arm_to_lines(arm, q, random_pose(rng))
    res = lines_to_arm(lines, q, template=arm)
    assert res.arm.joints[1].alpha == pytest.approx(-1.2)
    assert res.arm.joints[1].a == pytest.approx(0.0, abs=1e-12)
    bare = lines_to_arm(lines, q, types_of(arm))
    assert bare.arm.joints[1].alpha == pytest.approx(1.2)           # x = u_j x u_{j+1}
    off = (bare.arm.joints[1].theta_offset - 0.4) % (2 * np.pi)
    assert off == pytest.approx(np.pi)                             # x_2 flipped


# --- degenerate cases --------------------------------------------------------------------
def test_parallel_dh_d_taken_from_template_only_the_sum_is_fixed():
    arm = puma()
    rng = np.random.default_rng(7)
    q = rng.uniform(-1, 1, 6)
    W = random_pose(rng)
    lines = arm_to_lines(arm, q, W)
    # only j2.d + j3.d is fixed: j2.d is the template's, j3.d follows it
    assert undetermined_by_lines(arm) == ["j1.theta_offset", "j1.d", "j2.d", "j3.d",
                                          *[f"j6.{f}" for f in LAST]]
    tmpl = arm.with_params(arm.params + np.eye(24)[5] * 0.05)     # j2.d + 5 cm
    res = lines_to_arm(lines, q, template=tmpl)
    j = res.arm.joints
    assert j[1].d == pytest.approx(0.05) and j[2].d == pytest.approx(0.15005 - 0.05)
    assert max_axis_error(arm, res, W, rng.uniform(-2, 2, 6)) < 1e-12
    bare = lines_to_arm(lines, q, types_of(arm))
    assert bare.arm.joints[1].d == 0.0           # the normal through the previous origin


def tilted(line: Line, rng, angle: float) -> Line:
    """``line`` turned by ``angle`` (rad) about a random axis through its point."""
    axis = rng.normal(size=3)
    axis -= (axis @ line.direction) * line.direction
    R = pose_to_transform(np.zeros(3), angle * axis / np.linalg.norm(axis))[:3, :3]
    return Line(R @ line.direction, line.point)


def test_nominally_parallel_link_is_built_parallel_from_tilted_axes():
    """PUMA 560's j2 and j3 are parallel by design. Axes measured 1 deg off (the 1993
    CPA's servo deflection) have their common normal metres away; ``parallel`` builds
    them as parallel: j2.d is the template's, j2.d and j3.d are listed (only their sum is
    fixed), and the rest stay near the truth (a 0.08 deg tilt, template = nominal)."""
    nominal = puma()
    assert nominally_parallel(nominal) == ["j2"]
    assert nominally_parallel(ur5_dh()) == ["j2", "j3"]
    truth = nominal.with_params(nominal.params + np.eye(24)[7] * np.radians(0.08))  # j2.alpha
    rng = np.random.default_rng(21)
    q = rng.uniform(-1, 1, 6)
    W = random_pose(rng)
    exact = arm_to_lines(truth, q, W)
    # exact axes, the truth as template: the template's normal is the true one, so the
    # arm comes back exactly, with j2.d and j3.d listed
    res = lines_to_arm(exact, q, template=truth, parallel=["j2"])
    assert param_diff(res.arm, truth).max() < 1e-9
    assert max_axis_error(truth, res, W, rng.uniform(-2, 2, 6)) < 1e-9
    assert {"j2.d", "j3.d"} <= set(res.undetermined)
    assert not {"j2.a", "j2.alpha", "j2.theta_offset", "j3.a"} & set(res.undetermined)
    for trial in range(5):
        lines = list(exact)
        lines[2] = tilted(lines[2], rng, np.radians(1.0))
        skew = lines_to_arm(lines, q, template=nominal)
        assert abs(skew.arm.joints[1].d) > 1.0            # the far-off common normal
        assert "j2.d" not in skew.undetermined
        res = lines_to_arm(lines, q, template=nominal, parallel=["j2"])
        j, t = res.arm.joints, truth.joints
        assert j[1].d == nominal.joints[1].d
        assert j[1].d + j[2].d == pytest.approx(t[1].d + t[2].d, abs=0.02)
        assert abs(j[1].a - t[1].a) < 1e-3 and abs(j[2].a - t[2].a) < 0.01
        assert {"j2.d", "j3.d"} <= set(res.undetermined)
        assert not {"j2.a", "j2.alpha", "j3.a", "j3.alpha"} & set(res.undetermined)
        # only the tilt about x_2 is kept: axis 3 is missed by about its angle
        assert np.radians(0.2) < res.axis_errors[2, 0] < np.radians(1.1)
    with pytest.raises(ValueError, match="parallel: unknown joint 'j9'"):
        lines_to_arm(exact, q, template=nominal, parallel=["j9"])
    with pytest.raises(ValueError, match="joint j6 is the last"):
        lines_to_arm(exact, q, template=nominal, parallel=["j6"])


def test_coincident_axes():
    rng = np.random.default_rng(8)
    arm = Arm("c", (Joint("j1", a=0.0, d=0.3, alpha=0.0, theta_offset=0.7),   # axis 2 = axis 1
                    Joint("j2", a=0.2, d=0.1, alpha=1.1, theta_offset=-0.3),
                    Joint("j3", a=0.0, d=0.25, alpha=np.pi, theta_offset=0.2),  # axis 4 = 3
                    Joint("j4", a=0.1, d=0.0, alpha=0.6), Joint("j5")))
    q = rng.uniform(-1, 1, 5)
    W = random_pose(rng)
    # link 1's freedoms are coincident ones; frame 0's turn and slide go to link 2;
    # link 3's go to link 4 (only the sums of theta and of d are fixed)
    assert undetermined_by_lines(arm) == ["j1.theta_offset", "j1.d", "j2.theta_offset",
                                          "j2.d", "j3.theta_offset", "j3.d",
                                          "j4.theta_offset", "j4.d",
                                          *[f"j5.{f}" for f in LAST]]
    lines = arm_to_lines(arm, q, W)
    res = lines_to_arm(lines, q, template=arm)
    assert param_diff(res.arm, arm).max() < 1e-12 and np.allclose(res.base2world, W)
    bare = lines_to_arm(lines, q, types_of(arm))
    assert bare.arm.joints[2].a == 0.0 and bare.arm.joints[2].d == 0.0
    assert bare.arm.joints[2].alpha == pytest.approx(np.pi) or \
        bare.arm.joints[2].alpha == pytest.approx(-np.pi)
    for res in (res, bare):
        assert max_axis_error(arm, res, W, rng.uniform(-2, 2, 5)) < 1e-12


def test_prismatic_joints():
    rng = np.random.default_rng(9)
    P = dict(type="prismatic")
    # a middle prismatic joint: link 2 places it (d, a from the template); link 3's d
    # and a and link 4's d follow that placement
    mid = Arm("m", (Joint("j1", a=0.1, d=0.2, alpha=1.0),
                    Joint("j2", a=0.3, d=0.1, alpha=0.8, theta_offset=0.5),
                    Joint("j3", a=0.05, d=0.4, alpha=-0.7, theta_offset=0.2, **P),
                    Joint("j4", a=0.2, d=0.1, alpha=1.3), Joint("j5")))
    assert undetermined_by_lines(mid) == ["j1.theta_offset", "j1.d", "j2.d", "j2.a",
                                          "j3.d", "j3.a", "j4.d",
                                          *[f"j5.{f}" for f in LAST]]
    # a leading prismatic joint (a rail): link 1 is all template but alpha; frame 1's
    # slide along axis 2 goes to link 2's d
    rail = Arm("r", (Joint("j1", a=0.3, d=0.5, alpha=1.2, theta_offset=0.3, **P),
                     Joint("j2", a=0.2, d=0.1, alpha=-0.9), Joint("j3", a=0.1, alpha=0.4),
                     Joint("j4")))
    assert undetermined_by_lines(rail) == ["j1.theta_offset", "j1.d", "j1.a", "j2.d",
                                           *[f"j4.{f}" for f in LAST]]
    for arm in (mid, rail):
        q = rng.uniform(-0.5, 0.5, arm.n)
        W = random_pose(rng)
        lines = arm_to_lines(arm, q, W)
        # a prismatic axis's position is not observable: move its point anywhere
        i = next(k for k, j in enumerate(arm.joints) if j.is_prismatic)
        lines[i] = Line(lines[i].direction, rng.normal(size=3))
        res = lines_to_arm(lines, q, template=arm)
        assert param_diff(res.arm, arm).max() < 1e-12 and np.allclose(res.base2world, W)
        bare = lines_to_arm(lines, q, types_of(arm))
        for r in (res, bare):
            for q2 in rng.uniform(-1, 1, (3, arm.n)):
                assert max_axis_error(arm, r, W, q2) < 1e-12


def test_nearly_parallel_axes_stable_with_hayati():
    rng = np.random.default_rng(10)
    arm = Arm("h", (Joint("j1", a=0.1, d=0.2, alpha=1.0),
                    Joint("j2", a=0.4, alpha=1e-6, beta=-1e-6, theta_offset=0.3),
                    Joint("j3", a=0.3, alpha=np.pi + 2e-6, beta=1e-6),
                    Joint("j4", a=0.1, d=0.1, alpha=0.9), Joint("j5")))
    q = rng.uniform(-1, 1, 5)
    W = random_pose(rng)
    lines = arm_to_lines(arm, q, W)
    res = lines_to_arm(lines, q, template=arm)
    assert param_diff(res.arm, arm).max() < 1e-11
    assert res.axis_errors.max() < 1e-12
    assert max_axis_error(arm, res, W, rng.uniform(-2, 2, 5)) < 1e-12
    assert undetermined_by_lines(arm) == ["j1.theta_offset", "j1.d",
                                          *[f"j5.{f}" for f in LAST]]
    # standard DH cannot represent these axes stably: below parallel_tol they are
    # snapped to parallel, and the model's axes then miss by about the tilt
    dh = lines_to_arm(lines, q, types_of(arm), hayati=False)
    assert 1e-8 < dh.axis_errors.max() < 10 * DEFAULT_PARALLEL_TOL


def test_hayati_first_link_and_exactly_parallel_chain():
    rng = np.random.default_rng(11)
    # a planar 3R chain: every axis parallel; frame 0's slide is a pure base choice
    planar = Arm("p", (Joint("j1", a=0.4, alpha=0.0, beta=0.0, theta_offset=0.2),
                       Joint("j2", a=0.3, alpha=0.0, beta=0.0), Joint("j3", a=0.1)))
    q = rng.uniform(-1, 1, 3)
    W = random_pose(rng)
    res = lines_to_arm(arm_to_lines(planar, q, W), q, template=planar)
    assert res.base_gauge == ("slide",)
    assert res.undetermined == ("j1.theta_offset", *[f"j3.{f}" for f in LAST])
    assert param_diff(res.arm, planar).max() < 1e-12
    # a Hayati link 1 followed by skew axes: frame 0's slide goes to link 2's d; it
    # moves o_1 along axis 2, so link 1's a, alpha, beta and link 2's theta follow it
    arm = Arm("h", (Joint("j1", a=0.4, alpha=0.01, beta=-0.02, theta_offset=0.2),
                    Joint("j2", a=0.1, d=0.3, alpha=1.0), Joint("j3", a=0.1, alpha=0.5),
                    Joint("j4")))
    assert undetermined_by_lines(arm) == ["j1.theta_offset", "j1.a", "j1.alpha", "j1.beta",
                                          "j2.theta_offset", "j2.d",
                                          *[f"j4.{f}" for f in LAST]]


def test_base2world_given_fixes_link_1_and_is_snapped():
    arm = puma()
    rng = np.random.default_rng(12)
    q = rng.uniform(-1, 1, 6)
    W = random_pose(rng)
    lines = arm_to_lines(arm, q, W)
    wrong = arm.with_params(arm.params + np.r_[0.3, 0.1, 0.0, 0.0, np.zeros(20)])
    res = lines_to_arm(lines, q, template=wrong, base2world=W)
    assert param_diff(res.arm, arm)[:20].max() < 1e-12 and np.allclose(res.base2world, W)
    assert undetermined_by_lines(arm, base_known=True) == ["j2.d", "j3.d",
                                                           *[f"j6.{f}" for f in LAST]]
    # a guess a little off axis 1 is moved onto it
    tilt = pose_to_transform([0.0, 0.002, 0.0], [1e-3, 0.0, 0.0])
    res = lines_to_arm(lines, q, template=arm, base2world=W @ tilt)
    assert np.allclose(res.base2world[:3, 2], lines[0].direction)
    assert lines[0].distance_to(res.base2world[:3, 3]) < 1e-12
    assert res.axis_errors.max() < 1e-12
    with pytest.raises(ValueError, match="z axis is 180.0 deg from joint 1's axis"):
        lines_to_arm(lines, q, template=arm,
                     base2world=W @ pose_to_transform([0, 0, 0], [np.pi, 0, 0]))


def test_last_frame_hint():
    rng = np.random.default_rng(13)
    for _ in range(20):
        n = int(rng.integers(2, 7))
        arm = random_arm(rng, n)
        q = rng.uniform(-1, 1, n)
        W = random_pose(rng)
        hint = W @ kin.forward(arm, q)[0]
        lines = arm_to_lines(arm, q, W)
        kinds = [j.is_hayati for j in arm.joints]
        bare = lines_to_arm(lines, q, types_of(arm), last2world=hint, hayati=kinds)
        shift = invert_transform(hint) @ bare.last2world
        if arm.joints[-1].is_hayati:        # the z line is met; origin and x follow o_{n-1}
            assert np.allclose(shift[:3, 2], [0, 0, 1], atol=1e-9)
            assert np.allclose(shift[:2, 3], 0.0, atol=1e-9)
        elif arm.joints[-1].is_prismatic:   # its placement is free: a shift along z_n
            assert np.allclose(shift[:3, :3], np.eye(3), atol=1e-9)
            assert np.allclose(shift[:2, 3], 0.0, atol=1e-9)
        else:
            assert np.allclose(bare.last2world, hint, atol=1e-9)
        assert not any(p.startswith(f"j{n}.") for p in bare.from_template)
        res = lines_to_arm(lines, q, template=arm, last2world=hint)
        if not res.base_gauge:
            assert param_diff(res.arm, arm).max() < 1e-9
        for q2 in rng.uniform(-2, 2, (2, n)):
            assert max_axis_error(arm, bare, W, q2) < 1e-9
    assert undetermined_by_lines(puma(), last_known=True) == ["j1.theta_offset", "j1.d",
                                                              "j2.d", "j3.d"]


def test_template_names_limits_and_units_are_kept():
    from probcal.units import Units
    arm = Arm("named", (Joint("base", a=0.1, alpha=1.0, limits=(-1.0, 1.0)),
                        Joint("elbow", a=0.2, alpha=0.5), Joint("wrist")),
              units=Units("mm", "deg"))
    q = np.array([0.1, -0.2, 0.3])
    res = lines_to_arm(arm_to_lines(arm, q), q, template=arm)
    assert res.arm.name == "named" and res.arm.joint_names == ["base", "elbow", "wrist"]
    assert res.arm.joints[0].limits == (-1.0, 1.0) and res.arm.units == Units("mm", "deg")
    res = lines_to_arm(arm_to_lines(arm, q), q, ["revolute"] * 3, ["a", "b", "c"],
                       name="x")
    assert res.arm.name == "x" and res.arm.joint_names == ["a", "b", "c"]


def test_bad_input_is_a_clear_error():
    arm = puma()
    q = np.zeros(6)
    lines = arm_to_lines(arm, q)
    with pytest.raises(ValueError, match="q has 5 readings for 6 lines"):
        lines_to_arm(lines, q[:5], types_of(arm))
    with pytest.raises(ValueError, match="joint_types is needed"):
        lines_to_arm(lines, q)
    with pytest.raises(ValueError, match="differ from the template"):
        lines_to_arm(lines, q, ["prismatic"] + ["revolute"] * 5, template=arm)
    with pytest.raises(ValueError, match="template arm 'puma' has 6 joints, but 5 lines"):
        lines_to_arm(lines[:5], q[:5], template=arm)
    with pytest.raises(ValueError, match="joint 1: a Hayati link must be revolute"):
        lines_to_arm(lines, q, ["prismatic"] + ["revolute"] * 5, hayati=[True] + [False] * 5)
    with pytest.raises(ValueError, match="joint j1: a Hayati link needs nearly parallel "
                                         "axes, but axes 1 and 2 are 90.0 deg apart"):
        lines_to_arm(lines, q, types_of(arm), hayati=[True] + [False] * 5)
    with pytest.raises(ValueError, match="hayati must be"):
        lines_to_arm(lines, q, types_of(arm), hayati="yes")
    with pytest.raises(ValueError, match="last link is copied from the template"):
        lines_to_arm(lines, q, template=arm, hayati=[False] * 5 + [True])
    with pytest.raises(ValueError, match="base2world must be a finite 4x4"):
        lines_to_arm(lines, q, template=arm, base2world=np.eye(3))
