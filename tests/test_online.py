"""Online calibration against batch: ISAM2 and the EKF end at the batch answer and its
covariance; a joint offset that changes mid-stream is flagged by the NIS test."""
import gtsam
import numpy as np
import pandas as pd
import pytest

from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.design import candidate_configurations, measure_configurations, with_poses
from probcal.errors import ProbcalError
from probcal.online import EKFCalibrator, chunks, run_online
from probcal.simulate.experiment import simulate


@pytest.fixture(scope="module")
def stream():
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 3, poses=250)
    return ds, calibrate(ds)


def _compare(online, batch):
    """Estimate differences in batch sigmas, std ratios, and the largest covariance
    difference relative to sqrt(C_ii C_jj)."""
    p, C = online.estimate()
    names = list(batch.covariance.index)
    assert set(C.index) == set(names)
    p = p.set_index("name")
    b = batch.parameters.set_index("name")
    z = ((p.loc[names, "estimate"] - b.loc[names, "estimate"]) / b.loc[names, "std"]).to_numpy()
    ratio = (p.loc[names, "std"] / b.loc[names, "std"]).to_numpy()
    Cb = batch.covariance.loc[names, names].to_numpy()
    Co = C.loc[names, names].to_numpy()
    d = np.sqrt(np.diag(Cb))
    return np.abs(z).max(), ratio, np.abs((Co - Cb) / np.outer(d, d)).max()


def _same_identifiable(online, batch):
    held = set(batch.parameters.loc[~batch.parameters["identifiable"], "name"])
    p, _ = online.estimate()
    dh = set(online.init_.arm.param_names)
    online_held = dh - set(p.loc[p["identifiable"], "name"])
    assert online_held == held


def test_isam2_ends_at_the_batch_answer(stream):
    ds, batch = stream
    online = run_online(ds, "isam2", chunk=10)
    z, ratio, cov = _compare(online, batch)
    assert z < 0.01, z                      # measured ~1e-4 sigma
    assert np.all(np.abs(ratio - 1) < 2e-3), ratio
    assert cov < 2e-3, cov
    _same_identifiable(online, batch)
    steps = online.steps
    assert steps["n_poses"].iloc[0] == 30 and steps["n_poses"].iloc[-1] == 250
    assert not steps["flagged"].any()       # a constant arm raises no alarm
    assert np.isnan(steps["nis"].iloc[0]) and steps["nis"].iloc[1:].notna().all()


def test_ekf_ends_at_the_batch_answer(stream):
    ds, batch = stream
    online = run_online(ds, "ekf", chunk=10)
    z, ratio, cov = _compare(online, batch)
    assert z < 0.1, z                       # measured ~0.02 sigma
    assert np.all(np.abs(ratio - 1) < 0.01), ratio
    assert cov < 0.01, cov
    _same_identifiable(online, batch)
    steps = online.steps
    assert len(steps) == 25 and not steps["flagged"].any()
    # static model, Q = 0: every parameter's std only shrinks as data arrive
    h = online.history.pivot(index="n_poses", columns="name", values="std")
    assert (h.iloc[-1] <= h.iloc[2] * (1 + 1e-6)).all()
    assert (h.iloc[-1] < 0.5 * h.iloc[2]).any()


def test_orientations_and_two_markers():
    """Pose3 markers (EKF error-state reset) and two marker batches per chunk."""
    ds = simulate(builtin_arm("ur5"), ["open-loop"], "ideal", 1, poses=100, markers=2,
                  orientation=True)
    batch = calibrate(ds)
    for method, tol in (("isam2", 0.01), ("ekf", 0.3)):
        z, ratio, _ = _compare(run_online(ds, method, chunk=10), batch)
        assert z < tol, (method, z)
        assert np.all(np.abs(ratio - 1) < 0.01), (method, ratio)
    # ISAM2 folding old chunks into a linear prior (window 2) with Pose3 markers: along the
    # stream within 1e-3 batch std of the unfolded estimates, and the same at the end
    from probcal.online import ISAM2Calibrator
    folded, full = ISAM2Calibrator(ds, window=2), ISAM2Calibrator(ds, window=None)
    for c in chunks(ds.poses, 10):
        folded.update(c)
        full.update(c)
    std = batch.parameters.set_index("name")["std"]
    names = list(batch.covariance.index)
    a = folded.history.set_index(["n_poses", "name"])["estimate"]
    b = full.history.set_index(["n_poses", "name"])["estimate"]
    assert ((a - b).unstack()[names] / std[names]).abs().to_numpy().max() < 1e-3  # 1e-4
    assert folded.isam_.getFactorsUnsafe().nrFactors() < full.isam_.getFactorsUnsafe().nrFactors()
    z, ratio, _ = _compare(folded.finish(), batch)
    assert z < 0.01 and np.all(np.abs(ratio - 1) < 0.01), (z, ratio)


def test_expmap_derivative_is_the_right_jacobian():
    """The EKF's covariance reset assumes Exp(xi + d) = Exp(xi) Exp(J(xi) d)."""
    xi = np.array([0.3, -0.2, 0.5, 0.1, 0.4, -0.3])
    d = 1e-6 * np.array([1.0, -2.0, 0.5, 3.0, -1.0, 2.0])
    J = gtsam.Pose3.ExpmapDerivative(xi)
    lhs = gtsam.Pose3.Expmap(xi + d)
    rhs = gtsam.Pose3.Expmap(xi).compose(gtsam.Pose3.Expmap(J @ d))
    assert np.abs(lhs.matrix() - rhs.matrix()).max() < 1e-11


def _changed_stream(seed, change_at=150, total=300, deg=0.5):
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", seed, poses=20)
    rng = np.random.default_rng(seed)
    q = candidate_configurations(ds.arm, total, rng)
    params = ds.truth_arm.params.copy()
    params[ds.truth_arm.param_names.index("j3.theta_offset")] += np.deg2rad(deg)
    before = measure_configurations(ds, q[:change_at], rng)
    after = measure_configurations(ds, q[change_at:], rng, arm=ds.truth_arm.with_params(params))
    after["pose"] += change_at
    return with_poses(ds, pd.concat([before, after], ignore_index=True))


@pytest.mark.parametrize("method", ["isam2", "ekf"])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_changed_joint_offset_is_flagged(method, seed):
    """j3's offset moves by 0.5 deg at measurement 150 (chunks of 10 poses)."""
    steps = run_online(_changed_stream(seed), method, chunk=10).steps
    flagged = steps.loc[steps["flagged"], "n_poses"]
    assert len(flagged) and flagged.min() > 150          # never before the change
    assert flagged.min() <= 150 + 3 * 10                  # within three chunks after it


def test_stream_errors():
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 0, poses=20)
    with pytest.raises(ProbcalError, match="warm-up needs 30"):
        run_online(ds, "isam2")
    with pytest.raises(ProbcalError, match="unknown online method"):
        run_online(ds, "particle")
    with pytest.raises(ProbcalError, match="chunk size"):
        chunks(ds.poses, 0)
    assert [c["pose"].nunique() for c in chunks(ds.poses, 8)] == [8, 8, 4]
    est = EKFCalibrator(ds, warmup=10)
    assert est.update(ds.poses[ds.poses["pose"] < 5]) == []       # still warming up
    assert len(est.update(ds.poses[ds.poses["pose"].between(5, 9)])) == 2


def test_process_noise_lets_the_ekf_follow_a_change():
    stream = _changed_stream(0)
    i = stream.truth_arm.param_names.index("j3.theta_offset")
    new = stream.truth_arm.params[i] + np.deg2rad(0.5)
    out = {}
    for q in (0.0, 0.01):
        p, _ = run_online(stream, "ekf", chunk=10, process_noise=q).estimate()
        out[q] = p.set_index("name").loc["j3.theta_offset", ["estimate", "std"]]
    static, drifting = out[0.0], out[0.01]
    assert abs(static["estimate"] - new) > 10 * static["std"]       # averages old and new
    assert abs(drifting["estimate"] - new) < 3 * drifting["std"]    # follows the change
    assert drifting["std"] > static["std"]


@pytest.mark.parametrize("method", ["isam2", "ekf"])
def test_a_bad_chunk_is_refused_and_the_estimator_goes_on(stream, method):
    """A chunk with a NaN, a missing joint, a string or a reading far beyond the limits
    is a ProbcalError naming the chunk, the pose and the column, before anything uses it
    (a NaN once made every later EKF estimate NaN and broke ISAM2 for good); the next
    good chunks give the same answer as a stream without the bad ones. Before the
    warm-up ends, estimate() says so."""
    from probcal.online import ISAM2Calibrator
    ds, _ = stream
    cls = ISAM2Calibrator if method == "isam2" else EKFCalibrator
    parts = chunks(ds.poses, 10)
    online, clean = cls(ds), cls(ds)
    with pytest.raises(ProbcalError, match="still warming up: 0 of the 30 poses"):
        online.estimate()
    for k, c in enumerate(parts):
        if k in (1, 5):                                 # once warming up, once after
            nan = c.copy()
            nan.iloc[2, nan.columns.get_loc("x")] = np.nan
            with pytest.raises(ProbcalError,            # the same count for both methods
                               match=rf"^chunk {k + 1}: x of pose \d+ is nan, not a finite"):
                online.update(nan)
            with pytest.raises(ProbcalError, match="missing columns j3"):
                online.update(c.drop(columns=["j3"]))
            text = c.astype({"j2": object})
            text.iloc[0, text.columns.get_loc("j2")] = "abc"
            with pytest.raises(ProbcalError, match="j2 of pose .* 'abc', not a finite"):
                online.update(text)
            far = c.copy()
            far.iloc[0, far.columns.get_loc("j2")] = 10.0         # rad, beyond the limits
            with pytest.raises(ProbcalError, match="outside the limits of joint 'j2'"):
                online.update(far)
        online.update(c)
        clean.update(c)
    a, _ = online.finish().estimate()
    b, _ = clean.finish().estimate()
    np.testing.assert_allclose(a["estimate"], b["estimate"], rtol=0, atol=1e-12)


def test_isam2_holds_a_bounded_number_of_factors(stream):
    """Chunks older than the window are folded into one linear prior, so ISAM2 holds at
    most window + 1 chunk factors and the prior whatever the stream's length (constant cost
    per update); estimates along the stream stay at the unfolded ones, and finish() puts
    the folded chunks back: the final answer is the one without folding."""
    from probcal.online import ISAM2Calibrator
    ds, batch = stream
    folded, full = ISAM2Calibrator(ds, window=3), ISAM2Calibrator(ds, window=None)
    held = []
    for c in chunks(ds.poses, 10):
        folded.update(c)
        full.update(c)
        if folded.ready_:
            held.append(folded.isam_.getFactorsUnsafe().nrFactors())
    assert max(held) == 3 + 2 and held[-1] == 3 + 2
    assert full.isam_.getFactorsUnsafe().nrFactors() == 25         # one per chunk
    std = batch.parameters.set_index("name")["std"]
    a = folded.history.set_index(["n_poses", "name"])["estimate"]
    b = full.history.set_index(["n_poses", "name"])["estimate"]
    names = list(batch.covariance.index)
    z = ((a - b).unstack()[names] / std[names]).abs().to_numpy()
    assert z.max() < 0.01, z.max()                           # measured 2e-3
    assert folded.finish().isam_.getFactorsUnsafe().nrFactors() == 25
    zf, _, _ = _compare(folded, batch)
    zn, _, _ = _compare(full.finish(), batch)
    assert abs(zf - zn) < 1e-4, (zf, zn)


@pytest.mark.parametrize("method", ["isam2", "ekf"])
def test_the_warm_up_waits_for_every_joint_to_move_and_for_enough_rows(stream, method):
    """From an outside audit: with j1 still for the first 40 poses the warm-up held j1.a,
    j1.alpha, j2.d and j2.theta_offset for the whole stream (83 batch std off at the end,
    21 of 23 chunks flagged); with warmup=3 it held 14 of 20 DH parameters (the EKF raised
    a raw ValueError). The warm-up now waits until j1 moves, and for as many rows as
    unknowns: both end where batch does, with its held set and no alarm."""
    rng = np.random.default_rng(1)
    q = rng.uniform(-1.2, 1.2, (250, 5))
    q[:40, 0] = 0.3
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 1, configurations=q)
    moving, moving_batch = stream
    for online, batch, first in ((run_online(ds, method, chunk=10), calibrate(ds), 50),
                                 (run_online(moving, method, chunk=1, warmup=3), moving_batch,
                                  10)):
        _same_identifiable(online, batch)
        assert _compare(online, batch)[0] < 0.2
        assert not online.steps["flagged"].any()
        if method == "isam2":                 # its first step takes the whole warm-up
            assert online.steps["n_poses"].iloc[0] == first


def test_a_joint_still_through_the_stretched_warm_up_is_held_and_may_not_move_later():
    """j1 still for 130 poses (beyond 4 x warmup): the warm-up ends at 120 poses with j1
    held as batch would hold it, and the chunk that then moves j1 is refused in one line."""
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.2, 1.2, (160, 5))
    q[:130, 0] = 0.3
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 2, configurations=q)
    est = EKFCalibrator(ds)
    cs = chunks(ds.poses, 10)
    for c in cs[:13]:
        est.update(c)
    assert est.ready_ and est.steps["n_poses"].iloc[-1] == 130
    p, _ = est.estimate()
    held = set(est.init_.arm.param_names) - set(p.loc[p["identifiable"], "name"])
    assert {"j1.theta_offset", "j1.d", "j1.a", "j1.alpha"} <= held
    with pytest.raises(ProbcalError, match="joint j1 moves, but it did not in the warm-up"):
        est.update(cs[13])


def test_chunks_and_options_the_stream_cannot_use_are_one_line(stream):
    """A zero quaternion chunk is refused before ISAM2 sees it (it raised GTSAM's
    'Indeterminate linear system' and every later call failed); a pose streamed twice,
    non-integer counts, unknown options and an estimate before the warm-up too."""
    from probcal.online import ISAM2Calibrator
    ds, _ = stream
    ur5 = simulate(builtin_arm("ur5"), ["open-loop"], "ideal", 3, poses=60, orientation=True)
    est = ISAM2Calibrator(ur5)
    cs = chunks(ur5.poses, 10)
    for k, c in enumerate(cs):
        if k == 4:
            bad = c.copy()
            bad.loc[bad.index[0], ["qw", "qx", "qy", "qz"]] = 0.0
            with pytest.raises(ProbcalError, match="quaternion .* has zero norm"):
                est.update(bad)
        est.update(c)
    with pytest.raises(ProbcalError, match="was streamed before"):
        est.update(cs[-1])
    nameless = cs[-1].copy()
    nameless["pose"] += 1000
    nameless.loc[nameless.index[0], "tracker"] = np.nan    # it was dropped, pose counted
    with pytest.raises(ProbcalError, match="tracker reads nan, not a name"):
        est.update(nameless)
    est.finish()
    assert np.isfinite(est.estimate()[0]["std"].dropna()).all()
    with pytest.raises(ProbcalError, match="still warming up"):
        EKFCalibrator(ds).arm_
    for cls, kwargs, match in ((ISAM2Calibrator, {"warmup": 2.5}, "warmup must be an integer"),
                               (ISAM2Calibrator, {"max_iterations": -3}, "max_iterations"),
                               (ISAM2Calibrator, {"relinearize_threshold": -1}, ">= 0"),
                               (EKFCalibrator, {"prior_sigma": {"lenght": 1.0}}, "unknown key"),
                               (EKFCalibrator, {"prior_sigma": {"angle": np.nan}}, "positive")):
        with pytest.raises(ProbcalError, match=match):
            cls(ds, **kwargs)
    with pytest.raises(ProbcalError, match="unknown option.*windw"):
        run_online(ds, "ekf", windw=3)


def test_a_stream_of_an_oriented_and_a_point_marker():
    """A point marker's rows leave the quaternion empty (NaN), as in a poses.csv
    (docs/format.md): ISAM2 ends at the batch answer; a chunk in which the oriented
    marker lost its orientation is refused."""
    from probcal.online import ISAM2Calibrator
    ds = simulate(builtin_arm("ur5"), ["open-loop"], "ideal", 4, poses=80, markers=2,
                  orientation=True)
    poses = ds.poses.copy()
    quat = ["qw", "qx", "qy", "qz"]
    poses.loc[poses["marker"] == "m2", quat] = np.nan
    from dataclasses import replace
    ds = replace(ds, poses=poses)
    batch = calibrate(ds)
    assert "marker.m2.roll" not in set(batch.parameters["name"])
    online = run_online(ds, "isam2", chunk=10)
    assert _compare(online, batch)[0] < 1e-3
    est = ISAM2Calibrator(ds)
    cs = chunks(poses, 10)
    for c in cs[:4]:
        est.update(c)
    bad = cs[4].copy()
    bad.loc[bad["marker"] == "m1", quat] = np.nan
    with pytest.raises(ProbcalError, match="marker 'm1' has no orientation, but had one"):
        est.update(bad)
