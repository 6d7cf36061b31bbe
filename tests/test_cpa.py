"""Circle point analysis closed form: fits, covariances, degenerate sweeps, DH pipeline."""
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from probcal.classic.cpa import (circle_jacobian, circle_residuals, combine_axes, cpa_calibrate,
                                 fit_circle, fit_line)
from probcal.dataset import Dataset, Frames, default_sensors
from probcal.errors import CalibrationError
from probcal.model import kinematics as kin
from probcal.spatial import pose_to_transform
from random_arms import prism5, random_arm

ARMS = {  # name: (n, Hayati joint index or None, prismatic joint index or None)
    "5dof": (5, None, None), "6dof": (6, None, None), "7dof": (7, None, None),
    "hayati": (6, 2, None), "prismatic": (6, None, 2)}



def make_sweeps(arm, q_home, base2tracker, markers, n_points=9, arc=2.0, travel=0.2,
                rng=None, sigma=0.0):
    """circles table: each joint swept about q_home; markers: name -> point in frame n."""
    rows = []
    for i, j in enumerate(arm.joints):
        span = travel if j.is_prismatic else arc
        q = np.tile(q_home, (n_points, 1))
        q[:, i] = q_home[i] + np.linspace(-span / 2, span / 2, n_points)
        T = base2tracker @ kin.forward(arm, q)
        for name, p in markers.items():
            xyz = T[:, :3, :3] @ p + T[:, :3, 3]
            if sigma:
                xyz = xyz + rng.normal(scale=sigma, size=xyz.shape)
            for k in range(n_points):
                rows.append({"sweep": j.name, "pose": k + 1,
                             **{jn: q[k, m] for m, jn in enumerate(arm.joint_names)},
                             "x": xyz[k, 0], "y": xyz[k, 1], "z": xyz[k, 2],
                             "tracker": "laser", "marker": name})
    return pd.DataFrame(rows)


def dataset_for(arm, circles, sigma=5e-5):
    sensors = default_sensors()
    sensors.circles["position_sigma"] = sigma
    return Dataset(arm=arm, frames=Frames(), sensors=sensors, circles=circles)


def axes_in(arm, q, base2tracker):
    d, p = kin.joint_axes(arm, q)
    R, t = base2tracker[:3, :3], base2tracker[:3, 3]
    return d @ R.T, p @ R.T + t


def dist_to_line(x, d, p):
    return np.linalg.norm(np.cross(x - p, d))


def sweep_points(rng, n=12, arc=2.5, radius=0.3, sigma=0.0, R=None, centre=None):
    """Points on a circle (tracker frame) with readings: (points, q, centre, R).

    The circle turns counter-clockwise about R[:, 2] with increasing reading."""
    if R is None:
        R = pose_to_transform([0, 0, 0], rng.normal(size=3))[:3, :3]
    if centre is None:
        centre = rng.normal(size=3)
    q = np.linspace(-arc / 2, arc / 2, n) + 0.4
    local = np.stack([radius * np.cos(q), radius * np.sin(q), np.zeros(n)], axis=1)
    pts = local @ R.T + centre
    if sigma:
        pts = pts + rng.normal(scale=sigma, size=pts.shape)
    return pts, q, centre, R


# --- the circle fit --------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(ARMS))
def test_every_joint_axis_exact(name):
    rng = np.random.default_rng(11)
    n, hay, pri = ARMS[name]
    arm = random_arm(n, rng, hay, pri)
    q0 = rng.uniform(-1, 1, n)
    base2tracker = pose_to_transform(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
    df = make_sweeps(arm, q0, base2tracker, {"m": np.array([0.05, -0.08, 0.12])})
    dirs, pts = axes_in(arm, q0, base2tracker)
    for i, j in enumerate(arm.joints):
        g = df[df.sweep == j.name]
        fit = (fit_line if j.is_prismatic else fit_circle)(
            g[["x", "y", "z"]].to_numpy(), g[j.name].to_numpy(), joint=j.name)
        assert np.allclose(fit.direction, dirs[i], atol=1e-9, rtol=0)
        assert abs(fit.scale - 1.0) < 1e-9
        assert np.max(np.abs(fit.reading_residuals)) < 1e-9
        assert fit.rms < 1e-12
        if not j.is_prismatic:
            assert dist_to_line(fit.point, dirs[i], pts[i]) < 1e-9
            # the fitted circle predicts the marker at any reading of the joint
            qq = q0.copy()
            qq[i] += 0.37
            T = base2tracker @ kin.forward(arm, qq)[0]
            expect = T[:3, :3] @ np.array([0.05, -0.08, 0.12]) + T[:3, 3]
            assert np.allclose(fit.point_at(qq[i]), expect, atol=1e-9, rtol=0)


def test_three_points_exact_and_sigma_needed_for_precision_check():
    rng = np.random.default_rng(2)
    pts, q, centre, R = sweep_points(rng, n=3, arc=1.0)
    axis = R[:, 2]
    fit = fit_circle(pts, q, point_sigma=1e-4)
    assert np.allclose(fit.point, centre, atol=1e-12)
    assert np.allclose(fit.direction, axis, atol=1e-12)
    assert abs(fit.radius - 0.3) < 1e-12
    assert np.isfinite(fit.axis_sigma) and fit.axis_sigma > 0
    bare = fit_circle(pts, q)      # no sigma and no residual dof: covariance unknown
    assert np.isnan(bare.sigma) and np.all(np.isnan(bare.line_cov))
    with pytest.raises(CalibrationError, match="give a point sigma"):
        fit_circle(pts, q, max_axis_sigma=0.01, file="circles.csv")


def test_direction_follows_right_hand_rule():
    rng = np.random.default_rng(3)
    pts, q, centre, R = sweep_points(rng)
    axis = R[:, 2]
    assert np.allclose(fit_circle(pts, q).direction, axis, atol=1e-12)
    assert np.allclose(fit_circle(pts, -q).direction, -axis, atol=1e-12)
    # shuffled rows give the same answer
    perm = rng.permutation(len(q))
    assert np.allclose(fit_circle(pts[perm], q[perm]).direction, axis, atol=1e-12)
    assert np.allclose(fit_line(np.outer(q, axis) + centre, q).direction, axis, atol=1e-12)
    assert np.allclose(fit_line(np.outer(q, axis) + centre, -q).direction, -axis, atol=1e-12)


def test_circle_jacobian_matches_central_differences():
    rng = np.random.default_rng(4)
    pts, q, *_ = sweep_points(rng, sigma=2e-3)
    fit = fit_circle(pts, q)
    c, B, r = fit.point, fit.basis, fit.radius
    J = circle_jacobian(pts, c, B, r).reshape(-1, 6)

    def res(th):
        u, v, w = B
        w2 = w + th[3] * u + th[4] * v
        w2 /= np.linalg.norm(w2)
        u2 = u - w2 * (u @ w2)
        u2 /= np.linalg.norm(u2)
        return circle_residuals(pts, c + th[:3], np.stack([u2, np.cross(w2, u2), w2]),
                                r + th[5]).reshape(-1)

    num = np.zeros_like(J)
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1e-6
        num[:, k] = (res(e) - res(-e)) / 2e-6
    assert np.allclose(J, num, atol=1e-8, rtol=0)


def test_fit_is_a_least_squares_minimum():
    """Plane by SVD, then the geometric circle in it: the gradients of the out-of-plane
    residuals (centre along the normal, tilts) and of the radial ones (in-plane centre,
    radius) vanish."""
    rng = np.random.default_rng(5)
    pts, q, *_ = sweep_points(rng, arc=1.2, sigma=3e-3)
    fit = fit_circle(pts, q)
    J = circle_jacobian(pts, fit.point, fit.basis, fit.radius)
    u, v, w = fit.basis
    g_plane = fit.out_of_plane @ J[:, 0]                  # (6,)
    g_radial = fit.radial @ J[:, 1]
    scale = np.linalg.norm(fit.residuals) * np.linalg.norm(J)
    assert abs(g_plane[:3] @ w) < 1e-9 * scale and np.all(np.abs(g_plane[3:5]) < 1e-9 * scale)
    assert abs(g_radial[:3] @ u) < 1e-9 * scale and abs(g_radial[:3] @ v) < 1e-9 * scale
    assert abs(g_radial[5]) < 1e-9 * scale


def test_axis_covariance_matches_monte_carlo():
    rng = np.random.default_rng(6)
    sigma = 1e-3
    pts0, q, centre, R = sweep_points(rng, n=15, arc=1.5)
    axis = R[:, 2]
    tilts, offs, predicted = [], [], None
    for _ in range(300):
        fit = fit_circle(pts0 + rng.normal(scale=sigma, size=pts0.shape), q, point_sigma=sigma)
        u, v, _ = fit.basis
        tilts.append([axis @ u, axis @ v])
        moved = centre - fit.point
        offs.append([moved @ u, moved @ v])
        predicted = fit.line_cov
    tilts, offs = np.array(tilts), np.array(offs)
    # per-component standard deviation within 15% (300 samples: ~4% sampling error)
    emp = np.sqrt(np.r_[np.var(tilts, axis=0), np.var(offs, axis=0)])
    pred = np.sqrt(np.diag(predicted))
    assert np.all(np.abs(emp / pred - 1.0) < 0.15), (emp, pred)
    # residual-based sigma estimate is close to the truth
    est = fit_circle(pts0 + rng.normal(scale=sigma, size=pts0.shape), q).sigma
    assert 0.6 * sigma < est < 1.4 * sigma


def test_noisy_fit_is_sensible():
    rng = np.random.default_rng(7)
    pts, q, centre, R = sweep_points(rng, n=20, arc=2.0, sigma=1e-4)
    axis = R[:, 2]
    fit = fit_circle(pts, q, point_sigma=1e-4)
    ang = np.arccos(min(1.0, fit.direction @ axis))
    assert ang < 4 * fit.axis_sigma
    assert dist_to_line(centre, fit.direction, fit.point) < 1e-3
    assert 0.5e-4 < fit.rms < 2e-4
    assert abs(fit.scale - 1) < 1e-2


# --- degenerate sweeps -----------------------------------------------------------------
def one_line(e):
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("circles.csv: sweep j2")
    return msg


def test_degenerate_sweeps_raise_clear_errors():
    rng = np.random.default_rng(8)
    pts, q, centre, R = sweep_points(rng, n=6)
    axis = R[:, 2]
    kw = dict(joint="j2", file="circles.csv")
    with pytest.raises(CalibrationError) as e:
        fit_circle(pts[:2], q[:2], **kw)
    assert "at least 3" in one_line(e)
    with pytest.raises(CalibrationError) as e:
        fit_circle(np.outer(q, axis) + centre, q, **kw)
    assert "collinear" in one_line(e)
    dup = pts.copy()
    dup[4] = dup[1]
    with pytest.raises(CalibrationError) as e:
        fit_circle(dup, q, **kw)
    assert "points 2 and 5 are identical" in one_line(e)
    with pytest.raises(CalibrationError) as e:
        fit_circle(pts, np.full_like(q, 0.3), **kw)
    assert "does not change" in one_line(e)
    with pytest.raises(CalibrationError) as e:
        fit_line(pts[:1], q[:1], **kw)
    assert "at least 2" in one_line(e)


def test_short_arc_fails_the_precision_check():
    rng = np.random.default_rng(9)
    sigma = 5e-4
    pts, q, *_ = sweep_points(rng, n=10, arc=np.radians(3.0), sigma=sigma)
    with pytest.raises(CalibrationError) as e:
        fit_circle(pts, q, point_sigma=sigma, max_axis_sigma=np.radians(1.0), joint="j2",
                   file="circles.csv")
    msg = one_line(e)
    assert "arc of 3" in msg and "more than 1 deg" in msg
    long_pts, long_q, *_ = sweep_points(rng, n=10, arc=np.radians(120.0), sigma=sigma)
    fit = fit_circle(long_pts, long_q, point_sigma=sigma, max_axis_sigma=np.radians(1.0))
    assert fit.axis_sigma < np.radians(1.0)


def test_combining_markers_of_one_sweep():
    rng = np.random.default_rng(10)
    pts, q, centre, R = sweep_points(rng, n=12, radius=0.3, sigma=1e-4)
    axis = R[:, 2]
    # a second marker: a concentric circle of another radius, further along the axis
    pts2, *_ = sweep_points(rng, n=12, radius=0.1, sigma=1e-4, R=R, centre=centre + 0.05 * axis)
    f1 = fit_circle(pts, q, point_sigma=1e-4)
    f2 = fit_circle(pts2, q, point_sigma=1e-4)
    d, p, cov = combine_axes([f1, f2])
    assert np.arccos(min(1, d @ axis)) < 4 * np.sqrt(np.max(np.linalg.eigvalsh(cov[:2, :2])))
    # the combination is at least as precise as each fit
    assert np.trace(cov[:2, :2]) <= min(np.trace(f.line_cov[:2, :2]) for f in (f1, f2))
    assert dist_to_line(centre, d, p) < 1e-3
    # covariances are carried between the fits' bases: the same fit described in a basis
    # turned about its axis halves the covariance
    c, sn = np.cos(0.7), np.sin(0.7)
    turn = np.array([[c, sn, 0], [-sn, c, 0], [0, 0, 1]])         # rows: u', v', w
    B = turn[:2, :2]
    G = np.zeros((4, 4))
    G[:2, :2] = G[2:, 2:] = B
    aniso = f1.line_cov + np.diag([4.0, 0.0, 0.0, 9.0]) * f1.line_cov.max()
    f1a = replace(f1, line_cov=aniso)
    f1b = replace(f1, basis=turn @ f1.basis, line_cov=G @ aniso @ G.T)
    d, p, cov = combine_axes([f1a, f1b])
    assert np.allclose(cov, aniso / 2, atol=1e-12 * aniso.max(), rtol=1e-9)
    assert np.allclose(d, f1.direction, atol=1e-15) and np.allclose(p, f1.point, atol=1e-15)
    # noise free, the combination is exact
    e1, *_ = sweep_points(rng, n=5, radius=0.3, R=R, centre=centre)
    e2, *_ = sweep_points(rng, n=5, radius=0.1, R=R, centre=centre - 0.2 * axis)
    qq = np.linspace(-1.25, 1.25, 5) + 0.4
    d, p, _ = combine_axes([fit_circle(e1, qq, point_sigma=1e-4),
                            fit_circle(e2, qq, point_sigma=1e-4)])
    assert np.allclose(d, axis, atol=1e-12) and dist_to_line(centre, d, p) < 1e-12


# --- the pipeline ----------------------------------------------------------------------
def check_lines_to_arm_available():
    return pytest.importorskip("probcal.model.lines")


@pytest.mark.parametrize("name", sorted(ARMS))
def test_cpa_calibrate_noise_free(name):
    lines = check_lines_to_arm_available()
    rng = np.random.default_rng(20)
    n, hay, pri = ARMS[name]
    arm = random_arm(n, rng, hay, pri)
    q0 = rng.uniform(-1, 1, n)
    base2tracker = pose_to_transform(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
    markers = {"a": np.array([0.05, -0.08, 0.12]), "b": np.array([-0.1, 0.02, 0.07])}
    df = make_sweeps(arm, q0, base2tracker, markers)
    nominal = arm.with_params(arm.params + rng.uniform(-0.02, 0.02, arm.n_params))
    res = cpa_calibrate(dataset_for(nominal, df))
    assert np.allclose(res.q_home, q0, atol=1e-12)
    # the axes in the tracker frame
    dirs, pts = axes_in(arm, q0, base2tracker)
    for i, (line, j) in enumerate(zip(res.lines, arm.joints)):
        assert np.allclose(line.direction, dirs[i], atol=1e-9, rtol=0)
        if not j.is_prismatic:
            assert dist_to_line(line.point, dirs[i], pts[i]) < 1e-9
    # the parameters that lines determine
    # every parameter the lines fix (behind the prismatic joint 3 of "prismatic", link 3's
    # d and a and link 4's d followed the template but were not listed undetermined)
    undetermined = set(lines.undetermined_by_lines(arm))
    assert set(res.conversion.undetermined) == undetermined
    for k, pname in enumerate(arm.param_names):
        if pname not in undetermined:
            assert abs(res.arm.params[k] - arm.params[k]) < 1e-9, pname
    # the calibrated arm, tracker frame and marker points reproduce every measured point
    for marker, p in res.marker_points.items():
        g = df[df.marker == marker]
        T = res.base2tracker @ kin.forward(res.arm, g[arm.joint_names].to_numpy())
        pred = T[:, :3, :3] @ p + T[:, :3, 3]
        assert np.allclose(pred, g[["x", "y", "z"]].to_numpy(), atol=1e-9, rtol=0)
    # with the true arm as the template, the undetermined parameters and the tracker
    # frame come out true as well
    exact = cpa_calibrate(dataset_for(arm, df))
    assert np.allclose(exact.arm.params, arm.params, atol=1e-9, rtol=0)
    assert np.allclose(exact.base2tracker, base2tracker, atol=1e-9, rtol=0)
    for marker, p in markers.items():
        assert np.allclose(exact.marker_points[marker], p, atol=1e-9, rtol=0)


def test_cpa_prismatic_arm_noise_free_from_the_nominal():
    """R-P-R-P-R-R with nearly normal axes 1 and 2 (an outside audit's case): from
    noiseless circles and the nominal, every parameter the conversion does not list
    undetermined is the true one, and none is far from it (j2.a came out 92 mm off,
    not listed, from a 0.3 mm error of the nominal's j2.d)."""
    lines = check_lines_to_arm_available()
    nominal = prism5()
    rng = np.random.default_rng(22)
    kinds = np.array(nominal.param_kinds)
    arm = nominal.with_params(nominal.params + rng.normal(size=nominal.n_params)
                              * np.where(kinds == "angle", 0.003, 0.0005))
    q0 = rng.uniform(-0.5, 0.5, 6)
    base2tracker = pose_to_transform(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
    df = make_sweeps(arm, q0, base2tracker, {"a": np.array([0.05, -0.08, 0.12])})
    res = cpa_calibrate(dataset_for(nominal, df))
    und = set(res.conversion.undetermined)
    assert {"j2.d", "j2.a", "j4.d", "j4.a", "j5.d"} <= und
    assert und == set(lines.undetermined_by_lines(arm))
    err = np.abs(res.arm.params - arm.params)
    for k, pname in enumerate(arm.param_names):
        if pname not in und:
            assert err[k] < 1e-9, pname
    lengths = kinds == "length"
    assert err[lengths].max() < 2 * np.abs(nominal.params - arm.params)[lengths].max()


def test_cpa_calibrate_with_noise_is_sensible():
    check_lines_to_arm_available()
    rng = np.random.default_rng(21)
    arm = random_arm(6, rng)
    q0 = rng.uniform(-1, 1, 6)
    base2tracker = pose_to_transform(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
    sigma = 5e-5
    df = make_sweeps(arm, q0, base2tracker, {"a": np.array([0.2, -0.1, 0.15])},
                     n_points=15, arc=2.5, rng=rng, sigma=sigma)
    res = cpa_calibrate(dataset_for(arm, df, sigma), template_arm=arm,
                        max_axis_sigma=np.radians(1.0))
    dirs, pts = axes_in(arm, q0, base2tracker)
    for i, (line, cov) in enumerate(zip(res.lines, res.line_covs)):
        ang = np.arccos(min(1.0, line.direction @ dirs[i]))
        assert ang < 5 * np.sqrt(np.max(np.linalg.eigvalsh(cov[:2, :2]))) + 1e-12
        assert dist_to_line(line.point, dirs[i], pts[i]) < 2e-3
    for f in res.fits:
        assert 0.3 * sigma < f.rms < 3 * sigma
    for marker, p in res.marker_points.items():
        g = df[df.marker == marker]
        T = res.base2tracker @ kin.forward(res.arm, g[arm.joint_names].to_numpy())
        pred = T[:, :3, :3] @ p + T[:, :3, 3]
        assert np.sqrt(np.mean((pred - g[["x", "y", "z"]].to_numpy()) ** 2)) < 2e-3


def test_cpa_calibrate_rejects_inconsistent_tables():
    rng = np.random.default_rng(22)
    arm = random_arm(3, rng)
    q0 = rng.uniform(-1, 1, 3)
    df = make_sweeps(arm, q0, np.eye(4), {"a": np.array([0.2, 0.0, 0.1])})
    other = df.copy()
    other.loc[other.sweep == "j3", "j1"] += 0.1          # a different home in sweep j3
    with pytest.raises(CalibrationError, match="different home configurations .*joint j1"):
        cpa_calibrate(dataset_for(arm, other))
    moving = df.copy()
    moving.loc[(moving.sweep == "j2") & (moving.pose == 3), "j1"] += 0.1
    with pytest.raises(CalibrationError, match="sweep j2: joint j1 moves"):
        cpa_calibrate(dataset_for(arm, moving))
    with pytest.raises(CalibrationError, match="no sweep of joint.*j2"):
        cpa_calibrate(dataset_for(arm, df[df.sweep != "j2"]))
    two = df.copy()
    two.loc[two.sweep == "j1", "tracker"] = "camera"
    with pytest.raises(CalibrationError, match="one tracker, found camera, laser"):
        cpa_calibrate(dataset_for(arm, two))
    with pytest.raises(CalibrationError, match="circles.csv: no circle measurements"):
        cpa_calibrate(Dataset(arm=arm, frames=Frames(), sensors=default_sensors()))
    short = df[df.pose <= 2]
    with pytest.raises(CalibrationError, match=r"^circles.csv: sweep j1: 2 points"):
        cpa_calibrate(dataset_for(arm, short))


def test_line_covariance_matches_monte_carlo():
    rng = np.random.default_rng(23)
    sigma = 1e-3
    axis = np.array([0.36, -0.48, 0.8])
    q = np.linspace(0.0, 0.3, 10)
    pts0 = np.outer(q, axis) + np.array([0.1, 0.2, 0.3])
    tilts = []
    for _ in range(300):
        fit = fit_line(pts0 + rng.normal(scale=sigma, size=pts0.shape), q, point_sigma=sigma)
        tilts.append(fit.basis[:2] @ axis)
    emp = np.std(np.array(tilts), axis=0)
    pred = np.sqrt(np.diag(fit.line_cov)[:2])
    assert np.all(np.abs(emp / pred - 1.0) < 0.15), (emp, pred)


def test_cpa_through_the_file_format(tmp_path):
    """A dataset written in mm and deg, loaded back (SI), calibrates like the table."""
    from probcal import dataset as ds
    from probcal.units import Units
    check_lines_to_arm_available()
    rng = np.random.default_rng(24)
    arm = random_arm(5, rng).with_units(Units("mm", "deg"))
    q0 = rng.uniform(-1, 1, 5)
    base2tracker = pose_to_transform(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
    df = make_sweeps(arm, q0, base2tracker, {"m1": np.array([0.05, -0.08, 0.12])})
    ds.write(dataset_for(arm, df), tmp_path / "set")
    loaded = ds.load(tmp_path / "set")
    res = cpa_calibrate(loaded)
    direct = cpa_calibrate(dataset_for(arm, df))
    assert np.allclose(res.arm.params, direct.arm.params, atol=1e-9, rtol=0)
    assert np.allclose(res.base2tracker, direct.base2tracker, atol=1e-9, rtol=0)
    assert res.tracker == "laser" and set(res.marker_points) == {"m1"}
    with pytest.raises(CalibrationError, match=r"set/circles.csv: sweep j2: 2 points"):
        loaded.circles = loaded.circles[(loaded.circles.sweep != "j2")
                                        | (loaded.circles.pose <= 2)]
        cpa_calibrate(loaded)


def test_circle_and_line_fits_take_memory_linear_in_the_points():
    """The plane, circle and line fits of a sweep keep no points x points matrix (a full
    SVD's U did: 3.2 GB at 20000 points); peak memory (tracemalloc) grows with the points."""
    import tracemalloc

    from probcal.classic.cpa import fit_circle, fit_line
    rng = np.random.default_rng(0)

    def peak(fit, n):
        t = np.linspace(0.0, 1.5, n)
        if fit is fit_circle:
            pts = np.column_stack([0.3 * np.cos(t), 0.3 * np.sin(t), np.zeros(n)])
        else:
            pts = np.column_stack([t, 0.5 * t, np.zeros(n)])
        pts = pts + rng.normal(0.0, 1e-5, pts.shape)
        tracemalloc.start()
        fit(pts, t)
        out = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return out

    for fit in (fit_circle, fit_line):
        small, large = peak(fit, 1000), peak(fit, 8000)
        assert large < 12 * small, (fit.__name__, small, large)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("readings", [[0.0, 3.3, 6.6, 9.9], [0.0, 5.0, 10.0],
                                      [-4.0, -0.5, 2.9, 6.4, 9.9]])
def test_fit_circle_sign_with_reading_steps_of_half_a_turn_or_more(sign, readings):
    """A ur5 joint swept over 576 deg in 3-5 points: steps of 192-288 deg alias the wrapped
    angle increments; the axis must still point along the joint's positive sense, the
    reading scale be 1 and the reading residuals vanish."""
    from probcal.classic.cpa import fit_circle
    q = np.array(readings)
    R = pose_to_transform([0.3, -0.1, 0.2], [0.4, 0.2, -0.7])[:3, :3]      # axis = R e_z
    pts = 0.2 * np.stack([np.cos(sign * q), np.sin(sign * q), np.zeros_like(q)], 1) @ R.T
    fit = fit_circle(pts + [1.0, 2.0, 0.5], q, point_sigma=1e-5, joint="j")
    assert fit.direction @ (sign * R[:, 2]) == pytest.approx(1.0, abs=1e-9)
    assert fit.scale == pytest.approx(1.0, abs=1e-9)
    assert np.max(np.abs(fit.reading_residuals)) < 1e-9


def test_cpa_home_readings_of_many_sweeps_within_the_tolerance_of_their_mean():
    """iiwa14 seed 16 (ideal): the stationary j2 reads 1.80233 in one sweep and 1.80255 in
    another; a range test at 6 sigma refused it (about 1 seed in 200)."""
    from probcal.arms import builtin_arm
    from probcal.simulate import simulate
    ds = simulate(builtin_arm("iiwa14"), ["cpa"], "ideal", 16)
    r = cpa_calibrate(ds)
    assert len(r.fits) == 7


def test_the_graph_refuses_a_sweep_whose_axis_it_cannot_linearize(tmp_path, capsys):
    """A short arc (2 % of the range) or a marker on the swept axis leaves the axis known
    to several degrees: the linearized covariance would be made up (NEES/dof up to 5860 in
    an audit), so calibrate refuses the sweep in one line; 10 % of the range passes."""
    from probcal.calibration import calibrate
    from probcal.classic.cpa import MAX_AXIS_SIGMA, fit_sweep, poorly_determined
    from probcal.cli import main
    from probcal.dataset import write
    from probcal.simulate import simulate
    short = simulate("sarcos5", ["cpa"], "ideal", 0, cpa_range=0.02)
    with pytest.raises(CalibrationError, match=r"sweep j\d: its \d+ points .* give the axis "
                                               r"direction to .* deg only"):
        calibrate(short)
    write(short, tmp_path / "short")
    assert main(["calibrate", str(tmp_path / "short"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "too poorly for a linearized covariance" in err
    assert "circles.csv: sweep j" in err
    assert not (tmp_path / "r").exists()
    # three points leave no scatter to judge by: the stated sigma judges them
    three = simulate("sarcos5", ["cpa"], "ideal", 1, cpa_range=0.02, cpa_points=3)
    with pytest.raises(CalibrationError, match=r"give the axis direction"):
        calibrate(three)
    # the gate is the fit's own axis sigma: the 10 % sweeps are inside it
    ok = simulate("sarcos5", ["cpa"], "ideal", 0, cpa_range=0.1)
    arm = ok.arm
    for name, g in ok.circles.groupby("sweep"):
        fit = fit_sweep(g[["x", "y", "z"]].to_numpy(float) * arm.units.length_scale,
                        g[name].to_numpy(float) * arm.units.angle_scale)
        assert fit.axis_sigma < MAX_AXIS_SIGMA and poorly_determined(fit) is None
    assert calibrate(ok).fit["dof"] > 0


def test_closed_forms_build_puma560_parallel_j2_j3_as_parallel():
    """puma560 with the 1993 sensors: the CPA's servo deflection and the JMM's noise tilt
    the fitted j2 and j3 axes 0.1-1.2 deg apart (0.08 deg in truth). Converted as skew
    lines their common normal lay metres away (j2.d -14 m to +163 m over four seeds, listed
    determined); both closed forms now build the nominally parallel link as parallel: j2.d
    is the nominal's, j2.d and j3.d are listed undetermined, and a2 and the sum of the
    d's are near the truth."""
    from probcal.arms import builtin_arm
    from probcal.classic.jmm import jmm_calibrate
    from probcal.simulate import simulate
    ds = simulate(builtin_arm("puma560"), ["cpa", "jmm"], "sarcos1993", 0)
    t = ds.truth_arm.joints
    for r in (cpa_calibrate(ds), jmm_calibrate(ds)):
        j = r.arm.joints
        assert j[1].d == ds.arm.joints[1].d
        assert {"j2.d", "j3.d"} <= set(r.conversion.undetermined)
        assert "j2.a" not in r.conversion.undetermined
        assert abs(j[1].d + j[2].d - (t[1].d + t[2].d)) < 0.03
        assert abs(j[1].a - t[1].a) < 0.005
