"""probcal predict: where a calibrated arm puts its markers at planned configurations,
and how sure it is."""
import numpy as np
import pandas as pd
import pytest
import yaml

from probcal.analysis import prediction
from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.cli import main
from probcal.dataset import load, write
from probcal.design import write_configurations
from probcal.results import write_result
from probcal.simulate import simulate
from random_arms import marker_positions

SEEDS = range(6)


def _truth_positions(dataset_dir, marker, q):
    """Marker positions of the simulator's truth at readings q (SI), from its own files:
    T = base2tracker(tracker) A_1 ... A_n marker2last(marker), standard DH, m and deg."""
    arm = yaml.safe_load((dataset_dir / "truth" / "arm.yaml").read_text())
    frames = yaml.safe_load((dataset_dir / "truth" / "frames.yaml").read_text())
    assert arm["units"] == {"length": "m", "angle": "deg"}

    def pose(f):              # {xyz, rpy}: R = Rz(yaw) Ry(pitch) Rx(roll) (URDF), deg
        from scipy.spatial.transform import Rotation
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", f.get("rpy", [0, 0, 0]),
                                        degrees=True).as_matrix()
        T[:3, 3] = f["xyz"]
        return T

    (tracker,) = frames["trackers"].values()
    Tt, Tm = pose(tracker), pose(frames["markers"][marker])
    out = []
    for qk in q:
        T = Tt.copy()
        for j, qj in zip(arm["joints"], qk):
            th, al = qj + np.radians(j["theta_offset"]), np.radians(j["alpha"])
            ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
            T = T @ np.array([[ct, -st * ca, st * sa, j["a"] * ct],
                              [st, ct * ca, -ct * sa, j["a"] * st],
                              [0, sa, ca, j["d"]], [0, 0, 0, 1]])
        out.append((T @ Tm)[:3, 3])
    return np.array(out)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """sarcos5 open loop, ideal sensors, one marker: a result per seed, with its truth."""
    root = tmp_path_factory.mktemp("predict")
    out = []
    for seed in SEEDS:
        ds = simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", seed, poses=40)
        write(ds, root / f"D{seed}")
        write_result(calibrate(load(root / f"D{seed}")), root / f"R{seed}")
        out.append((root / f"D{seed}", root / f"R{seed}"))
    return out


def test_the_predicted_uncertainty_covers_the_truth(fitted):
    """At new configurations inside the calibrated ranges, the calibrated model's error
    against the truth (no measurement in between) has Mahalanobis^2 of mean 3 under the
    predicted covariance, over seeds."""
    d2 = []
    for data, result in fitted:
        arm = load(data).arm
        ranges = yaml.safe_load((result / "fit.yaml").read_text())["joint_ranges"]
        lo, hi = (np.radians([ranges[j][k] for j in arm.joint_names]) for k in (0, 1))
        q = np.random.default_rng(11).uniform(lo, hi, size=(50, arm.n))
        f = prediction.predict_result(result, q, uncertainty="stated", joint_sigma=0.0)
        assert (f.table["outside_range"] == "").all()
        e = f.table[["x", "y", "z"]].to_numpy() - _truth_positions(data, "m1", q)
        C = f.table[[f"c{i}{j}" for i in range(3) for j in range(3)]].to_numpy()
        C = C.reshape(-1, 3, 3)
        d2.append(np.mean(np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])))
        assert np.allclose(f.table["sigma"], f.table["sigma_calibration"])   # no joint noise
    assert 1.5 < np.mean(d2) < 5.0, d2


def test_the_joint_noise_part_is_the_numerical_joint_jacobian(fitted):
    data, result = fitted[0]
    model = prediction.load_result_model(result)
    arm = model.arm
    q = np.random.default_rng(2).uniform(-1, 1, size=(7, arm.n))
    sigma = 1e-3
    with_noise = prediction.predict_configurations(model, q, joint_sigma=sigma)
    without = prediction.predict_configurations(model, q)
    c = [f"c{i}{j}" for i in range(3) for j in range(3)]
    got = (with_noise[c].to_numpy() - without[c].to_numpy()).reshape(-1, 3, 3)
    Tt, Tm = model.trackers["tracker"], model.markers["m1"]
    h = 1e-6
    for k in range(len(q)):
        J = np.zeros((3, arm.n))
        for j in range(arm.n):
            dq = np.zeros(arm.n)
            dq[j] = h
            J[:, j] = (marker_positions(arm, Tt, Tm, q[k:k + 1] + dq)
                       - marker_positions(arm, Tt, Tm, q[k:k + 1] - dq))[0] / (2 * h)
        np.testing.assert_allclose(got[k], sigma ** 2 * J @ J.T, rtol=1e-5, atol=1e-16)
    assert (with_noise["sigma"] > without["sigma"]).all()
    np.testing.assert_allclose(with_noise["sigma_calibration"], without["sigma"], rtol=1e-12)


def test_cli_prints_flags_extrapolation_and_writes_the_table(fitted, tmp_path, capsys):
    data, result = fitted[0]
    arm = load(data).arm
    q = np.zeros((4, arm.n))
    q[2:, 1] = np.radians(89.0)                 # j2 far beyond the calibrated range
    plan = tmp_path / "plan.csv"
    write_configurations(plan, arm, q)
    out = tmp_path / "predicted.csv"
    assert main(["predict", str(result), str(plan), "--out", str(out), "--joint-sigma",
                 "0.01deg"]) == 0
    text = capsys.readouterr().out
    assert "at 4 configurations" in text and "tracker / m1" in text
    assert "2 of 4 configurations beyond the calibrated joint ranges" in text
    assert "reading noise 0.01 deg, as given" in text
    df = pd.read_csv(out, keep_default_na=False)
    assert list(df["pose"]) == [0, 1, 2, 3]
    np.testing.assert_allclose(df["j2"], [0, 0, 89, 89], atol=1e-9)     # the arm's deg
    assert {"x", "y", "z", "sx", "sy", "sz", "sigma", "sigma_max", "sigma_calibration",
            "c00", "c22", "outside_range"} <= set(df.columns)
    assert (df["outside_range"][:2] == "").all() and (df["outside_range"][2:] == "j2").all()
    assert df["sigma_calibration"][2] > df["sigma_calibration"][0]    # extrapolation grows
    lib = prediction.predict_result(result, q, joint_sigma=np.radians(0.01))
    np.testing.assert_allclose(df["sigma"], lib.table["sigma"], rtol=1e-9)  # m: SI already
    png = tmp_path / "predicted.png"
    assert main(["predict", str(result), str(plan), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    capsys.readouterr()
    # a dataset's poses: its sensors.yaml joint noise, as evaluate takes it
    assert main(["predict", str(result), str(data)]) == 0
    assert "the dataset's sensors.yaml" in capsys.readouterr().out
    # a plan: the noise the fit whitened with, fit.yaml joint_noise in the arm's units
    fit = yaml.safe_load((result / "fit.yaml").read_text())
    sensors = yaml.safe_load((data / "sensors.yaml").read_text())
    assert fit["joint_noise"]["revolute"] == pytest.approx(sensors["joints"]["sigma"])
    assert main(["predict", str(result), str(plan)]) == 0
    assert f"noise {fit['joint_noise']['revolute']:.4g} deg, the fit's, from fit.yaml " \
        "joint_noise" in capsys.readouterr().out
    import shutil
    shutil.copytree(result, tmp_path / "old")            # a result of earlier versions
    del fit["joint_noise"]
    (tmp_path / "old" / "fit.yaml").write_text(yaml.safe_dump(fit))
    assert main(["predict", str(tmp_path / "old"), str(plan)]) == 0
    assert "no joint-reading noise" in capsys.readouterr().out
    assert main(["predict", str(result), str(plan), "--joint-sigma", "0mrad"]) == 0
    assert "--joint-sigma 0" in capsys.readouterr().out
    none = prediction.predict_at(result, data, joint_sigma="0")      # none, at all joints
    np.testing.assert_allclose(none.table["sigma"], none.table["sigma_calibration"])
    # a plan's own pose ids; one whose readings all look like radians gets a note
    raw = pd.read_csv(plan)
    raw["pose"] = [100, 101, 102, 103]
    raw[arm.joint_names] = np.radians(raw[arm.joint_names]) * 0.01
    raw.to_csv(tmp_path / "plan-rad.csv", index=False)
    out2 = tmp_path / "p2.csv"
    assert main(["predict", str(result), str(tmp_path / "plan-rad.csv"), "--out",
                 str(out2)]) == 0
    assert "if the file is in rad, convert it" in capsys.readouterr().out
    assert list(pd.read_csv(out2)["pose"]) == [100, 101, 102, 103]


def test_bad_input_is_one_line(fitted, tmp_path, capsys):
    data, result = fitted[0]
    plan = tmp_path / "plan.csv"
    write_configurations(plan, load(data).arm, np.zeros((2, 5)))

    def error(*argv):
        assert main(["predict", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "Traceback" not in err
        return err

    assert "an input of this command" in error(str(result), str(plan), "--out", str(plan))
    assert "overwrite" in error(str(result), str(plan), "--out", str(result / "fit.yaml"))
    assert "no marker 'm9'" in error(str(result), str(plan), "--markers", "m9")
    assert "no tracker 'laser'" in error(str(result), str(plan), "--tracker", "laser")
    assert "--predictive-cv" in error(str(result), str(plan), "--uncertainty", "cv")
    assert "--joint-sigma" in error(str(result), str(plan), "--joint-sigma", "auto")
    assert "--joint-sigma" in error(str(result), str(plan), "--joint-sigma", "-1deg")
    assert "does not exist" in error(str(result), str(tmp_path / "none.csv"))
    assert "is a file: give a result folder" in error(str(plan), str(plan))
    assert "frames.yaml" in error(str(result), str(plan), "--markers", "m9")
    import shutil
    shutil.copytree(result, tmp_path / "nofit")
    (tmp_path / "nofit" / "fit.yaml").unlink()
    assert "fit.yaml: missing" in error(str(tmp_path / "nofit"), str(plan), "--uncertainty",
                                        "stated")
    other = tmp_path / "puma"
    write(simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 0, poses=10), other)
    assert "not the result's arm" in error(str(result), str(other))
    jmm = tmp_path / "jmm"                    # no tracker to predict in: nothing to name
    write_result(calibrate(simulate(builtin_arm("sarcos5"), ["jmm"], "ideal", 0)), jmm)
    assert "no tracker or marker frames" in error(str(jmm), str(plan))


def test_a_plan_with_empty_lines_and_repeated_ids(fitted, tmp_path, capsys):
    """An all-empty line (',,,' as a spreadsheet writes it) is skipped for the readings
    and the ids alike; the extrapolation line counts configurations, not distinct ids."""
    data, result = fitted[0]
    arm = load(data).arm
    names = ",".join(arm.joint_names)
    empty = "," * arm.n
    plan = tmp_path / "plan.csv"
    rows = ["7," + ",".join(["0"] * arm.n), empty, "7," + ",".join(["0"] * arm.n),
            "7,0,89," + ",".join(["0"] * (arm.n - 2)),
            "7,0,89," + ",".join(["0"] * (arm.n - 2))]
    plan.write_text(f"pose,{names}\n" + "\n".join(rows) + "\n")
    assert main(["predict", str(result), str(plan)]) == 0
    assert "2 of 4 configurations beyond" in capsys.readouterr().out


def test_the_analytic_parameter_jacobian_is_the_numerical_one():
    """parameter_jacobian (analytic, one FK pass) against central differences of the
    marker position itself, built here from the result's parts: DH (plain, Hayati,
    prismatic), deflection terms (at the regressor of the readings, as predictions hold
    it), tracker x..yaw, a point marker's x, y, z, a pose marker (its orientation moves
    nothing); another tracker's and marker's columns stay zero."""
    from dataclasses import replace
    from types import SimpleNamespace

    from probcal.model import kinematics as kin
    from probcal.model.deflection import Deflection
    from probcal.spatial import make_transform, rpy_to_matrix
    from random_arms import prism5, random_arm
    rng = np.random.default_rng(5)
    fields = prediction.POSE_FIELDS

    def pose(scale):
        return make_transform(rpy_to_matrix(rng.uniform(-1, 1, 3)), rng.uniform(-scale, scale, 3))

    for arm in (builtin_arm("iiwa14"), prism5(), random_arm(7, rng, hayati=4, prismatic=1)):
        rev = [j for j in range(arm.n) if not arm.joints[j].is_prismatic][1:3]
        defl = Deflection(joints=tuple(rev), load_point=np.array([0.05, 0.0, 0.1]),
                          values=rng.uniform(-0.01, 0.01, 2 * len(rev)),
                          reference=rng.uniform(-0.1, 0.1, 2 * len(rev)))
        names = (list(arm.param_names) + [f"tracker.t.{f}" for f in fields]
                 + [f"tracker.u.{f}" for f in fields] + [f"marker.m.{f}" for f in fields[:3]]
                 + [f"marker.m2.{f}" for f in fields] + list(defl.names(arm)))
        res = SimpleNamespace(arm=arm, trackers={"t": pose(1.0), "u": np.eye(4)},
                              markers={"m": pose(0.1), "m2": pose(0.1)},
                              marker_is_pose={"m": False, "m2": True}, deflection=defl,
                              covariance=pd.DataFrame(np.eye(len(names)), names, names),
                              covariance_all=None)
        lo = np.where([j.is_prismatic for j in arm.joints], 0.0, -np.pi)
        hi = np.where([j.is_prismatic for j in arm.joints], 0.3, np.pi)
        q = rng.uniform(lo, hi, (20, arm.n))
        D = defl.regressor(arm, q)                         # held at the readings

        def position(a, d, Tt, Tm):
            return (Tt @ kin.forward(a, d.link_angles(a, q, D)) @ Tm)[:, :3, 3]

        for marker in ("m", "m2"):
            p, J = prediction.parameter_jacobian(res, q, "t", marker)
            Tt, Tm = res.trackers["t"], res.markers[marker]
            np.testing.assert_allclose(p, position(arm, defl, Tt, Tm), atol=1e-12)
            h = 1e-6
            for c, name in enumerate(names):
                def moved(s):
                    if name in arm.param_names:
                        params = arm.params.copy()
                        params[arm.param_names.index(name)] += s
                        return position(arm.with_params(params), defl, Tt, Tm)
                    if name in defl.names(arm):
                        v = defl.values.copy()
                        v[defl.names(arm).index(name)] += s
                        return position(arm, replace(defl, values=v), Tt, Tm)
                    kind, label, field = name.split(".")
                    if (kind, label) not in (("tracker", "t"), ("marker", marker)):
                        return p
                    T = Tt if kind == "tracker" else Tm
                    xyz, rpy = T[:3, 3].copy(), prediction.matrix_to_rpy(T[:3, :3])
                    k = fields.index(field)
                    (xyz if k < 3 else rpy)[k % 3] += s
                    T2 = make_transform(rpy_to_matrix(rpy), xyz)
                    return position(arm, defl, T2, Tm) if kind == "tracker" else \
                        position(arm, defl, Tt, T2)
                num = (moved(h) - moved(-h)) / (2 * h)
                np.testing.assert_allclose(J[:, :, c], num, atol=2e-8, err_msg=name)
