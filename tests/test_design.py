"""Observability indices and pose selection: definitions, Jacobian columns against central
differences, greedy/exchange against brute force, the CLI, and designed poses beating
random poses in held-out error."""
import itertools
import re

import numpy as np
import pandas as pd
import pytest

from probcal.analysis.metrics import error_summary, heldout_errors
from probcal.analysis.observability import (default_marker, index_from_eigenvalues,
                                            indices_from_singular_values,
                                            observability_indices, pose_jacobians)
from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.cli import main
from probcal.dataset import Dataset, default_sensors
from probcal.design import (_logdet, _swap_logdet_gains, candidate_configurations, design_poses,
                            measure_configurations, read_configurations, select_poses,
                            with_poses, write_configurations)
from probcal.errors import DatasetError, ProbcalError
from probcal.model import kinematics as kin
from probcal.simulate.experiment import simulate


def test_index_definitions():
    s = np.array([4.0, 2.0, 1.0])
    o = indices_from_singular_values(s, m=2)
    assert o["O1"] == pytest.approx(8 ** (1 / 3) / np.sqrt(2))
    assert o["O2"] == pytest.approx(0.25)
    assert o["O3"] == pytest.approx(1.0)
    assert o["O4"] == pytest.approx(0.25)
    assert o["O5"] == pytest.approx(1 / (1 / 16 + 1 / 4 + 1))
    deficient = indices_from_singular_values([3.0, 1.0, 0.0], m=2)
    assert all(deficient[k] == 0.0 for k in ("O1", "O2", "O3", "O4", "O5"))


def test_eigenvalue_form_matches_singular_values():
    rng = np.random.default_rng(0)
    blocks = rng.normal(size=(4, 7, 3, 5))                 # 4 sets of 7 poses
    for name in ("O1", "O2", "O3", "O4", "O5"):
        lam = np.linalg.eigvalsh(np.einsum("snkl,snkm->slm", blocks, blocks))
        v = index_from_eigenvalues(name, lam, 7)
        ref = [observability_indices(b)[name] for b in blocks]
        np.testing.assert_allclose(v, ref, rtol=1e-10)


def _sensors_without_joint_noise():
    s = default_sensors()
    s.joints["sigma"] = 0.0
    s.joints["prismatic_sigma"] = 0.0
    return s


def test_jacobian_columns_against_central_differences():
    """Whitened DH, tracker (right perturbation [omega, v]) and marker columns."""
    import gtsam
    arm = builtin_arm("puma560")
    rng = np.random.default_rng(1)
    q = candidate_configurations(arm, 6, rng)
    T = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.3, -0.2, 1.0), np.array([1.0, -0.5, 0.3])).matrix()
    p_m = np.array([0.03, 0.05, 0.12])
    sens = _sensors_without_joint_noise()
    sig = sens.poses["position_sigma"]
    free = np.ones(arm.n_params, dtype=bool)
    J = pose_jacobians(arm, q, p_m, T, sensors=sens, free=free)
    assert J.blocks.shape == (6, 3, arm.n_params + 9)

    def pos(params=arm.params, Ttb=T, pm=p_m):
        M = np.eye(4)
        M[:3, 3] = pm
        return (Ttb @ kin.forward(arm.with_params(params), q) @ M)[:, :3, 3] / sig

    e = 1e-6
    num = []
    for c in range(arm.n_params):
        d = np.zeros(arm.n_params)
        d[c] = e
        num.append((pos(arm.params + d) - pos(arm.params - d)) / (2 * e))
    for c in range(6):
        d = np.zeros(6)
        d[c] = e
        num.append((pos(Ttb=T @ gtsam.Pose3.Expmap(d).matrix())
                    - pos(Ttb=T @ gtsam.Pose3.Expmap(-d).matrix())) / (2 * e))
    for c in range(3):
        d = np.zeros(3)
        d[c] = e
        num.append((pos(pm=p_m + d) - pos(pm=p_m - d)) / (2 * e))
    num = np.stack(num, axis=-1)
    np.testing.assert_allclose(J.blocks, num, rtol=1e-6, atol=1e-6 * np.abs(num).max())


def test_identifiable_columns_of_sarcos5():
    arm = builtin_arm("sarcos5")
    q = candidate_configurations(arm, 200, np.random.default_rng(2))
    J = pose_jacobians(arm, q)
    held = {n for n, f in zip(arm.param_names, J.free) if not f}
    assert {"j1.theta_offset", "j1.d"} <= held
    assert J.names[-9:] == ["tracker.wx", "tracker.wy", "tracker.wz", "tracker.vx",
                            "tracker.vy", "tracker.vz", "marker.x", "marker.y", "marker.z"]
    s = np.linalg.svd(J.scaled().reshape(-1, len(J.names)), compute_uv=False)
    assert s[-1] > 1e-6 * s[0]                         # the kept columns are independent
    J6 = pose_jacobians(arm, q[:20], orientation=True, free=J.free)
    assert J6.blocks.shape == (20, 6, len(J.names) + 3) and J6.names[-1] == "marker.vz"
    # the default marker is off the last joint's axis
    assert np.linalg.norm(default_marker(arm)[:2]) > 0.04


def _brute_best_addition(info, M, chosen, ridge):
    best, arg = -np.inf, None
    for c in range(len(info)):
        if c in chosen:
            continue
        v = _logdet(M + info[c] + ridge * np.eye(len(M)))
        if v > best:
            best, arg = v, c
    return arg


def test_greedy_adds_the_best_candidate_each_time():
    rng = np.random.default_rng(3)
    blocks = rng.normal(size=(40, 3, 7)) * rng.uniform(0.2, 2.0, size=(40, 1, 1))
    chosen = select_poses(blocks, 6, "O1", "greedy")
    info = np.einsum("nkl,nkm->nlm", blocks, blocks)
    M = np.zeros((7, 7))
    for t, c in enumerate(chosen):
        assert c == _brute_best_addition(info, M, list(chosen[:t]), 1e-8)
        M += info[c]
    assert len(set(chosen)) == 6


def test_swap_gains_against_direct_determinants():
    rng = np.random.default_rng(8)
    blocks = rng.normal(size=(12, 3, 6))
    info = np.einsum("nkl,nkm->nlm", blocks, blocks)
    chosen = [1, 4, 7]
    M = info[chosen].sum(axis=0) + 1e-3 * np.eye(6)
    gains = _swap_logdet_gains(blocks, M, chosen)
    for c in set(range(12)) - set(chosen):
        for pos, i in enumerate(chosen):
            direct = _logdet(M - info[i] + info[c]) - _logdet(M)
            assert gains[c, pos] == pytest.approx(direct, abs=1e-9)
    assert np.allclose(gains[chosen[0], 0], 0.0)          # swapping a pose for itself


@pytest.mark.parametrize("index", ["O1", "O2", "O3", "O4", "O5"])
def test_exchange_is_a_local_optimum_and_no_worse_than_greedy(index):
    rng = np.random.default_rng(4)
    blocks = rng.normal(size=(14, 3, 5)) * rng.uniform(0.2, 2.0, size=(14, 1, 1))
    K = 4

    def value(sel):
        return observability_indices(blocks[list(sel)])[index]

    g = select_poses(blocks, K, index, "greedy")
    x = select_poses(blocks, K, index, "exchange")
    assert value(x) >= value(g) * (1 - 1e-9)
    for pos, c in itertools.product(range(K), range(len(blocks))):
        if c in x:
            continue
        swapped = list(x)
        swapped[pos] = c
        assert value(swapped) <= value(x) * (1 + 1e-7), (pos, c)


def test_selection_errors_are_one_line():
    blocks = np.random.default_rng(5).normal(size=(10, 3, 9))
    with pytest.raises(ProbcalError, match="cannot determine 9 parameters .* at least 3"):
        select_poses(blocks, 2)
    with pytest.raises(ProbcalError, match="from 10 candidates: give at least 11"):
        select_poses(blocks, 11)
    with pytest.raises(ProbcalError, match="unknown observability index"):
        select_poses(blocks, 4, index="O9")
    with pytest.raises(ProbcalError, match="unknown selection method"):
        select_poses(blocks, 4, method="annealing")


def test_measure_configurations_uses_the_truth():
    ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 0, poses=5)
    rng = np.random.default_rng(6)
    q = candidate_configurations(ds.arm, 400, rng)
    exact = measure_configurations(ds, q, rng, noise=False)
    assert list(exact.columns) == list(ds.poses.columns)
    e = heldout_errors(ds.truth_arm, ds.truth_frames, exact)
    assert e["position_error"].max() < 1e-12
    noisy = measure_configurations(ds, q, rng)
    d = noisy[["x", "y", "z"]].to_numpy() - exact[["x", "y", "z"]].to_numpy()
    sig = ds.sensors.poses["position_sigma"]
    assert 0.9 * sig < d.std() < 1.1 * sig            # joint noise adds < 1 % here
    with pytest.raises(ProbcalError, match="truth"):
        measure_configurations(Dataset(ds.arm, ds.frames, ds.sensors), q, rng)


def test_configurations_round_trip_in_the_arms_units(tmp_path):
    arm = builtin_arm("puma560")                        # deg in its files
    q = candidate_configurations(arm, 5, np.random.default_rng(7))
    f = tmp_path / "poses.csv"
    write_configurations(f, arm, q)
    df = pd.read_csv(f)
    assert list(df.columns) == ["pose"] + arm.joint_names
    np.testing.assert_allclose(df[arm.joint_names].to_numpy(), np.rad2deg(q))
    np.testing.assert_allclose(read_configurations(f, arm), q)
    df.drop(columns="j3").to_csv(f, index=False)
    with pytest.raises(DatasetError, match="missing joint columns") as e:
        read_configurations(f, arm)
    assert "\n" not in str(e.value) and str(f) in str(e.value)


def test_design_command(tmp_path, capsys):
    out = tmp_path / "poses.csv"
    rc = main(["design", "--arm", "sarcos5", "--candidates", "300", "--poses", "12",
               "--index", "O1", "--seed", "3", "--out", str(out), "--random-sets", "5"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "designed" in text and "random (median of 5)" in text
    df = pd.read_csv(out)
    arm = builtin_arm("sarcos5")
    assert list(df.columns) == ["pose"] + arm.joint_names and len(df) == 12
    lim = np.rad2deg(arm.limits())
    assert ((df[arm.joint_names] >= lim[:, 0]) & (df[arm.joint_names] <= lim[:, 1])).all().all()
    designed = [float(v) for v in text.splitlines()[2].split()[1:]]
    median = [float(v) for v in text.splitlines()[3].split()[4:]]
    assert designed[0] > median[0]                      # O1: what it maximized
    rc = main(["design", "--arm", "sarcos5", "--candidates", "50", "--poses", "3",
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("probcal: error:") and err.count("\n") == 1


def _heldout_rmse(ds, q, held, rng):
    r = calibrate(with_poses(ds, measure_configurations(ds, q, rng)))
    e = heldout_errors(r.arm, {"trackers": r.trackers, "markers": r.markers}, held)
    return error_summary(e)["position_rmse"]


def test_designed_poses_beat_random_poses_in_heldout_error():
    """K = 15 poses of sarcos5 over 6 seeds: the D-optimal (exchange) set, measured three
    times, against three random sets, all scored on 200 fresh random poses measured
    exactly."""
    arm = builtin_arm("sarcos5")
    K = 15
    designed, random = [], []
    for seed in range(6):
        ds = simulate(arm, ["open-loop"], "ideal", seed, poses=K)
        rng = np.random.default_rng(100 + seed)
        cand = candidate_configurations(arm, 500, rng)
        d = design_poses(arm, K, cand, method="exchange", marker2last=ds.frames.markers["m1"],
                         sensors=ds.sensors)
        held = measure_configurations(ds, candidate_configurations(arm, 200, rng), rng,
                                      noise=False)
        for _ in range(3):
            designed.append(_heldout_rmse(ds, d.q, held, rng))
            q = candidate_configurations(arm, K, rng)
            assert d.indices()["O1"] > d.indices_of(q)["O1"]
            random.append(_heldout_rmse(ds, q, held, rng))
    assert np.median(designed) < 0.75 * np.median(random), (designed, random)


def test_design_refuses_more_candidates_than_memory_holds(tmp_path, monkeypatch, capsys):
    """The pilot's estimate of the design's peak memory scales to the real one, and a
    candidate count that would not fit is one line (the process was killed silently)."""
    import tracemalloc

    from probcal.commands import design_cmd
    from probcal.design import memory_needed
    arm = builtin_arm("iiwa14")
    q = candidate_configurations(arm, 3000, np.random.default_rng(0))
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        design_poses(arm, 15, q)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert memory_needed(arm, 3000, 15) == pytest.approx(peak, rel=0.25)
    monkeypatch.setattr(design_cmd, "_available_memory", lambda: 2 ** 30)    # 1 GiB free
    out = tmp_path / "plan.csv"
    assert main(["design", "--arm", "iiwa14", "--candidates", "1000000", "--poses", "15",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "needs about" in err and "1.0 GiB available" in err and "\n" not in err
    assert not out.exists()


def test_a_plan_file_is_read_strictly(tmp_path):
    """A row longer than the header was read shifted by one column (pandas took the first
    field for an index) and a column for a joint the arm lacks was ignored: both are one
    line now, as are a repeated column and a folder."""
    arm = builtin_arm("sarcos5")
    cases = {"pose,j1,j2,j3,j4,j5\n0,10,20,30,40,50,7\n": "row 2 has 7 fields, the header 6",
             "pose,j1,j2,j3,j4,j5,j6\n0,1,2,3,4,5,6\n": "columns ['j6'] are not joints",
             "pose,j1,j2,j3,j3,j4,j5\n0,1,2,3,3,4,5\n": "repeated columns ['j3']",
             "pose,j1,j2,j3,j4,j5\n0,1,2,,4,5\n": "row 2, column j3: not a number"}
    for k, (text, why) in enumerate(cases.items()):
        f = tmp_path / f"p{k}.csv"
        f.write_text(text)
        with pytest.raises(DatasetError, match=re.escape(why)) as e:
            read_configurations(f, arm)
        assert "\n" not in str(e.value)
    with pytest.raises(DatasetError, match="is a folder"):
        read_configurations(tmp_path, arm)
    f = tmp_path / "ok.csv"
    f.write_text("j5,j4,j3,j2,j1\n5,4,3,2,1\n")                 # any order, pose optional
    np.testing.assert_allclose(read_configurations(f, arm), np.radians([[1, 2, 3, 4, 5]]))


def test_a_marker_on_the_last_axes_observes_no_wrist_turn():
    """A marker at puma560's wrist centre (--marker 0,0,0) does not move when j4, j5 or
    j6 turn: those columns are round-off (1e-12 against 2e4), which scaled to unit length
    passed as identifiable (17 DH parameters), and the design optimised noise (its O2
    below the random median). They are unobserved now, and the design beats random."""
    from probcal.analysis.observability import pose_jacobians
    from probcal.arms import builtin_arm
    arm = builtin_arm("puma560")
    rng = np.random.default_rng(1)
    q = np.column_stack([rng.uniform(lo, hi, 300) for lo, hi in (j.limits for j in arm.joints)])
    J = pose_jacobians(arm, q, np.zeros(3))
    for name in ("j5.theta_offset", "j6.theta_offset", "j6.alpha"):
        assert name not in J.names
    full = np.abs(J.blocks).max(axis=(0, 1))              # every kept column observed
    assert full.min() > 1e-6 * full.max(), dict(zip(J.names, full))
