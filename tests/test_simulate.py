"""The simulator, checked from outside: an independent reading of FORMAT.md.

The reference below (``Ref*`` and ``ref_*``) uses only yaml, pandas and numpy on the
written files: it does not import probcal's kinematics, units or dataset code. It
rebuilds every measurement from ``truth/`` at the recorded joint readings and checks that
the residuals of the ideal profile are white with the sigmas that ``sensors.yaml`` states
(errors in variables: joint-reading noise propagated through numerical Jacobians).
FORMAT.md's constant ``c`` of ``wrenches.csv`` is unknown to a reader; it is estimated as
the mean of ``tau - J_F^T w`` over the rows (the simulator writes it nowhere).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from probcal import sensors as S
from probcal.arms import builtin_arm
from probcal.cli import main
from probcal.dataset import load, write
from probcal.errors import ProbcalError
from probcal.model.arm import Arm, Joint
from probcal.simulate import simulate
from probcal.units import Units

DEG = np.pi / 180


# ---------------------------------------------------------------------------------------
# Independent reference implementation of FORMAT.md (numpy + yaml + pandas only)

def _rot(axis, t):
    t = np.asarray(t, dtype=float)
    c, s = np.cos(t), np.sin(t)
    R = np.zeros(t.shape + (4, 4))
    R[..., 3, 3] = 1
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    k = 3 - i - j
    R[..., k, k] = 1
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def _trans(axis, v):
    v = np.asarray(v, dtype=float)
    T = np.zeros(v.shape + (4, 4))
    T[..., [0, 1, 2, 3], [0, 1, 2, 3]] = 1
    T[..., "xyz".index(axis), 3] = v
    return T


class RefDataset:
    """A FORMAT.md dataset folder read with yaml and pandas, converted to SI."""

    def __init__(self, root: Path):
        self.root = Path(root)
        nominal = yaml.safe_load((self.root / "arm.yaml").read_text())
        units = nominal["units"]
        self.L = {"m": 1.0, "mm": 1e-3}[units["length"]]
        self.A = {"rad": 1.0, "deg": DEG}[units["angle"]]
        arm = yaml.safe_load((self.root / "truth" / "arm.yaml").read_text())
        self.joints = []
        for j in arm["joints"]:
            jt = {"name": j["name"], "prismatic": j.get("type", "revolute") == "prismatic",
                  "a": j.get("a", 0.0) * self.L, "d": j.get("d", 0.0) * self.L,
                  "alpha": j.get("alpha", 0.0) * self.A,
                  "theta_offset": j.get("theta_offset", 0.0) * self.A}
            if "beta" in j:
                jt["beta"] = j["beta"] * self.A
            self.joints.append(jt)
        self.names = [j["name"] for j in self.joints]
        fr = yaml.safe_load((self.root / "truth" / "frames.yaml").read_text()) or {}
        self.trackers = {k: self.pose(v) for k, v in (fr.get("trackers") or {}).items()}
        self.markers = {k: self.pose(v) for k, v in (fr.get("markers") or {}).items()}
        self.ft_sensor = self.pose(fr["ft_sensor"]) if fr.get("ft_sensor") else None
        s = yaml.safe_load((self.root / "sensors.yaml").read_text())
        self.sensors = s
        self.sigma_q = np.array([s["joints"]["prismatic_sigma"] * self.L if j["prismatic"]
                                 else s["joints"]["sigma"] * self.A for j in self.joints])

    def pose(self, d) -> np.ndarray:
        xyz = np.asarray(d.get("xyz", [0, 0, 0]), dtype=float) * self.L
        r, p, y = np.asarray(d.get("rpy", [0, 0, 0]), dtype=float) * self.A
        T = _rot("z", y) @ _rot("y", p) @ _rot("x", r)
        T[:3, 3] = xyz
        return T

    def table(self, name: str) -> pd.DataFrame:
        df = pd.read_csv(self.root / f"{name}.csv")
        for j in self.joints:
            df[j["name"]] = df[j["name"]] * (self.L if j["prismatic"] else self.A)
        if name != "wrenches":
            for c in "xyz":
                df[c] = df[c] * self.L
        return df

    def chain(self, q) -> list[np.ndarray]:
        """T_0j (N, 4, 4) for j = 0..n from A_j products (FORMAT.md's definition)."""
        q = np.atleast_2d(q)
        T = [np.broadcast_to(np.eye(4), (len(q), 4, 4))]
        for i, j in enumerate(self.joints):
            theta = j["theta_offset"] + (0.0 if j["prismatic"] else q[:, i])
            d = j["d"] + (q[:, i] if j["prismatic"] else 0.0)
            if "beta" in j:
                A = _rot("z", theta) @ _trans("x", j["a"]) @ _rot("x", j["alpha"]) \
                    @ _rot("y", j["beta"])
            else:
                A = _rot("z", theta) @ _trans("z", d) @ _trans("x", j["a"]) \
                    @ _rot("x", j["alpha"])
            T.append(T[-1] @ A)
        return T

    def marker_pose(self, q, tracker, marker) -> np.ndarray:
        return self.trackers[tracker] @ self.chain(q)[-1] @ self.markers[marker]

    def jacobian_F(self, q) -> np.ndarray:
        """J_F (N, 6, n): [v of F's origin; omega] of the last link, in F coordinates."""
        T = self.chain(q)
        R_F, p_F = self.ft_sensor[:3, :3], self.ft_sensor[:3, 3]
        cols = []
        for i, j in enumerate(self.joints):
            z, o = T[i][:, :3, 2], T[i][:, :3, 3]
            if j["prismatic"]:
                v, w = z, np.zeros_like(z)
            else:
                v, w = np.cross(z, p_F - o), z
            cols.append(np.concatenate([v @ R_F, w @ R_F], axis=1))
        return np.stack(cols, axis=2)


def _log_so3(R):
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    th = np.arccos(cos)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return w * np.where(th < 1e-9, 0.5, th / (2 * np.sin(np.maximum(th, 1e-9))))[..., None]


def _quat_to_R(q):
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _num_jac(f, q, h=1e-6):
    """d f(q) / d q by central differences: f (N, n) -> (N, m); returns (N, m, n)."""
    cols = []
    for i in range(q.shape[1]):
        dq = np.zeros_like(q)
        dq[:, i] = h
        cols.append((f(q + dq) - f(q - dq)) / (2 * h))
    return np.stack(cols, axis=2)


def _whiten(r, C):
    """r (N, m), C (N, m, m) -> whitened residuals (N, m)."""
    Lc = np.linalg.cholesky(C)
    return np.linalg.solve(Lc, r[..., None])[..., 0]


def ref_tracker_z(ref: RefDataset, name: str) -> np.ndarray:
    """Whitened position (and orientation) residuals of poses.csv or circles.csv."""
    df = ref.table(name)
    q = df[ref.names].to_numpy()
    sig = ref.sensors[name]
    out = []
    for (tr, mk), idx in df.groupby(["tracker", "marker"]).groups.items():
        rows = df.loc[idx]
        qq = q[idx]
        T = ref.marker_pose(qq, tr, mk)
        r = rows[["x", "y", "z"]].to_numpy() - T[:, :3, 3]
        J = _num_jac(lambda x: ref.marker_pose(x, tr, mk)[:, :3, 3], qq)
        C = (sig["position_sigma"] * ref.L) ** 2 * np.eye(3) \
            + J @ (ref.sigma_q[:, None] ** 2 * np.swapaxes(J, 1, 2))
        out.append(_whiten(r, C).ravel())
        if "qw" in rows:
            Rm = _quat_to_R(rows[["qw", "qx", "qy", "qz"]].to_numpy())
            R0 = T[:, :3, :3]
            rr = _log_so3(np.swapaxes(R0, 1, 2) @ Rm)
            Jr = _num_jac(lambda x: _log_so3(
                np.swapaxes(R0, 1, 2) @ ref.marker_pose(x, tr, mk)[:, :3, :3]), qq)
            Cr = (sig["orientation_sigma"] * ref.A) ** 2 * np.eye(3) \
                + Jr @ (ref.sigma_q[:, None] ** 2 * np.swapaxes(Jr, 1, 2))
            out.append(_whiten(rr, Cr).ravel())
    return np.concatenate(out)


def ref_wrench_z(ref: RefDataset) -> np.ndarray:
    """Whitened residuals of tau = J_F^T w + c with c estimated as the mean over rows."""
    df = ref.table("wrenches")
    q = df[ref.names].to_numpy()
    tau = df[[f"tau_{n}" for n in ref.names]].to_numpy()
    w = df[["fx", "fy", "fz", "mx", "my", "mz"]].to_numpy()
    s = ref.sensors["wrenches"]
    J = ref.jacobian_F(q)                                    # (M, 6, n)
    r = tau - np.einsum("kin,ki->kn", J, w)
    e = r - r.mean(axis=0)
    M, n = tau.shape
    Sw = np.diag([s["force_sigma"] ** 2] * 3 + [s["moment_sigma"] ** 2] * 3)
    C0 = s["torque_sigma"] ** 2 * np.eye(n) + np.swapaxes(J, 1, 2) @ Sw @ J
    G = _num_jac(lambda x: np.einsum("kin,ki->kn", ref.jacobian_F(x), w), q)
    Gc = G - G.mean(axis=0)
    C = (1 - 2 / M) * C0 + C0.sum(axis=0) / M ** 2 \
        + Gc @ (ref.sigma_q[:, None] ** 2 * np.swapaxes(Gc, 1, 2))
    return _whiten(e, C).ravel()


def check_white(z, what):
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.8 < rms < 1.2, f"{what}: whitened RMS {rms:.3f}"
    assert np.abs(z).max() < 6, f"{what}: max |z| {np.abs(z).max():.2f}"
    return rms


# ---------------------------------------------------------------------------------------
# Arms

def stanford_arm() -> Arm:
    """A Stanford-arm-like RRPRRR (standard DH) with a prismatic joint 3."""
    lim = (-150 * DEG, 150 * DEG)
    return Arm("stanford", (
        Joint("j1", a=0.0, d=0.412, alpha=-90 * DEG, limits=lim),
        Joint("j2", a=0.0, d=0.154, alpha=90 * DEG, limits=lim),
        Joint("j3", type="prismatic", a=0.0, d=0.0, alpha=0.0, theta_offset=-90 * DEG,
              limits=(0.3, 0.8)),
        Joint("j4", a=0.0, d=0.0, alpha=-90 * DEG, limits=lim),
        Joint("j5", a=0.0, d=0.0, alpha=90 * DEG, limits=lim),
        Joint("j6", a=0.0, d=0.263, alpha=0.0, limits=lim)), units=Units("m", "deg"))


ARMS = {
    "sarcos5": lambda: builtin_arm("sarcos5"),
    "puma560": lambda: builtin_arm("puma560"),
    "iiwa14": lambda: builtin_arm("iiwa14"),
    "ur5": lambda: builtin_arm("ur5"),
    "stanford": stanford_arm,
}

# ideal datasets, written once per module: (arm, units, options)
CASES = {
    "sarcos5": ("sarcos5", None, {}),
    "puma560-orient-2markers": ("puma560", None, {"orientation": True, "markers": 2}),
    "iiwa14": ("iiwa14", None, {}),
    "ur5-hayati": ("ur5", None, {"orientation": True}),
    "stanford-prismatic": ("stanford", None, {}),
    "stanford-mm-deg": ("stanford", Units("mm", "deg"), {"orientation": True}),
    "sarcos5-mm-rad-preload": ("sarcos5", Units("mm", "rad"), {"preload": 20.0}),
}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    out = {}
    for key, (arm, units, opts) in CASES.items():
        ds = simulate(ARMS[arm](), profile="ideal", seed=11, units=units, jmm_repeats=20,
                      **opts)
        write(ds, root / key)
        out[key] = root / key
    return out


# ---------------------------------------------------------------------------------------
# The outside check: every measurement reproduced from truth/ within the stated noise

@pytest.mark.parametrize("case", list(CASES))
def test_ideal_measurements_reproduced_from_truth(written, case):
    ref = RefDataset(written[case])
    check_white(ref_tracker_z(ref, "poses"), f"{case} poses")
    check_white(ref_tracker_z(ref, "circles"), f"{case} circles")
    check_white(ref_wrench_z(ref), f"{case} wrenches")


def test_reference_detects_a_wrong_truth(written, tmp_path):
    """The check can fail: a 1 mm change of one true length is seen."""
    ref = RefDataset(written["puma560-orient-2markers"])
    ref.joints[1]["a"] += 1e-3
    z = ref_tracker_z(ref, "poses")
    assert np.sqrt(np.mean(z ** 2)) > 2


def test_cli_must_show(tmp_path):
    """FORMAT.md layout from the issue's command line, checked by the reference."""
    out = tmp_path / "D"
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop,cpa,jmm",
                 "--profile", "ideal", "--seed", "3", "--out", str(out)]) == 0
    for f in ("arm.yaml", "frames.yaml", "sensors.yaml", "poses.csv", "circles.csv",
              "wrenches.csv", "truth/arm.yaml", "truth/frames.yaml"):
        assert (out / f).is_file(), f
    ref = RefDataset(out)
    check_white(ref_tracker_z(ref, "poses"), "poses")
    check_white(ref_tracker_z(ref, "circles"), "circles")
    # 10 wrench rows: too few for a tight RMS bound, but every row must fit
    assert np.abs(ref_wrench_z(ref)).max() < 6


# ---------------------------------------------------------------------------------------
# Structure of what is written

def test_round_trip_and_structure(written):
    ds = load(written["puma560-orient-2markers"])
    assert ds.methods == ["open-loop", "cpa", "jmm"]
    assert ds.truth_arm is not None and ds.truth_frames is not None
    # manufacturing errors: the truth differs from the nominal by realistic amounts
    dp = ds.truth_arm.params - ds.arm.params
    lengths = np.array([k == "length" for k in ds.arm.param_kinds])
    assert 0 < np.abs(dp[lengths]).max() < 3e-3
    assert 0 < np.abs(dp[~lengths]).max() < 1.2 * DEG
    # two markers per pose, one reading per pose
    poses = ds.poses
    assert set(poses["marker"]) == {"m1", "m2"}
    assert (poses.groupby("pose")["marker"].count() == 2).all()
    assert (poses.groupby("pose")[ds.arm.joint_names].nunique() == 1).all().all()
    # poses within the limits shrunk by 10 %
    lim = ds.arm.limits()
    q = poses[ds.arm.joint_names].to_numpy()
    margin = 0.05 * (lim[:, 1] - lim[:, 0]) - 1e-3
    assert (q > lim[:, 0] + margin).all() and (q < lim[:, 1] - margin).all()
    # tracker 1.5-3 m from the workspace, markers 5-15 cm from the flange
    T = ds.truth_frames.trackers["tracker"]
    assert 1.0 < np.linalg.norm(T[:3, 3]) < 4.0
    for M in ds.truth_frames.markers.values():
        assert 0.05 <= np.linalg.norm(M[:3, 3]) <= 0.15


def test_cpa_sweeps(written):
    ds = load(written["iiwa14"])
    c = ds.circles
    names = ds.arm.joint_names
    assert list(pd.unique(c["sweep"])) == names
    lim = ds.arm.limits()
    for j, name in enumerate(names):
        rows = c[c["sweep"] == name]
        assert len(rows) == 30
        others = [n for n in names if n != name]
        assert (rows[others].nunique() == 1).all()
        span = rows[name].max() - rows[name].min()
        assert span == pytest.approx(0.8 * (lim[j, 1] - lim[j, 0]), rel=1e-3)


def test_jmm_structure(written):
    for case, n in (("sarcos5", 5), ("puma560-orient-2markers", 6), ("iiwa14", 7)):
        ds = load(written[case])
        w = ds.wrenches
        assert len(w) == 2 * min(n, 6) * 20
        assert list(w["trial"]) == list(range(len(w)))
        assert (w[ds.arm.joint_names].nunique() == 1).all()
        tau = w[[f"tau_{j}" for j in ds.arm.joint_names]].to_numpy()
        # trial k drives joint k // 2 by + then -; on the driven joints the others' torques
        # stay at c (within noise), so the driven joint stands out
        d = tau[0::2] - tau[1::2]
        driven = min(n, 6)
        assert np.allclose(np.abs(d[:driven, :driven]).argmax(axis=1), np.arange(driven))
        assert np.allclose(np.diag(d[:driven, :driven]), 20.0, atol=0.5)


def test_jmm_preload_in_left_null_space(written):
    """5 DOF with a preload: |w| grows but the torques are unchanged (within noise)."""
    ref = RefDataset(written["sarcos5-mm-rad-preload"])
    w = ref.table("wrenches")[["fx", "fy", "fz", "mx", "my", "mz"]].to_numpy()
    J = ref.jacobian_F(ref.table("wrenches")[ref.names].to_numpy()[:1])[0]
    U = np.linalg.svd(J)[0]
    null = w @ U[:, 5:]                       # component in null(J^T)
    assert np.abs(null.mean(axis=0)).max() > 1.0
    assert null.std(axis=0).max() < 1.0       # a constant preload plus sensor noise


def test_nominal_frames_options(tmp_path):
    arm = builtin_arm("puma560")
    rough = simulate(arm, "open-loop,jmm", seed=1, poses=20)
    T_true = rough.truth_frames.trackers["tracker"]
    T_guess = rough.frames.trackers["tracker"]
    assert 1e-3 < np.linalg.norm(T_true[:3, 3] - T_guess[:3, 3]) < 0.5
    assert rough.frames.ft_sensor is not None
    none = simulate(arm, "open-loop", seed=1, poses=20, nominal_frames="none")
    assert none.frames.trackers == {} and none.frames.ft_sensor is None
    write(none, tmp_path / "N")
    assert load(tmp_path / "N").frames.trackers["tracker"] == pytest.approx(np.eye(4))


def test_seeded_and_independent_of_methods():
    arm = builtin_arm("sarcos5")
    a = simulate(arm, "open-loop,cpa,jmm", "sarcos1993", seed=5, poses=30)
    b = simulate(arm, "open-loop,cpa,jmm", "sarcos1993", seed=5, poses=30)
    c = simulate(arm, "cpa", "sarcos1993", seed=5)
    d = simulate(arm, "open-loop,cpa,jmm", "sarcos1993", seed=6, poses=30)
    pd.testing.assert_frame_equal(a.poses, b.poses)
    pd.testing.assert_frame_equal(a.wrenches, b.wrenches)
    pd.testing.assert_frame_equal(a.circles, c.circles)
    assert np.array_equal(a.truth_arm.params, c.truth_arm.params)
    assert not np.array_equal(a.truth_arm.params, d.truth_arm.params)


# ---------------------------------------------------------------------------------------
# Realistic profiles: systematic errors show, the stated (random-only) sigmas are small

@pytest.mark.parametrize("profile", ["sarcos1993", "sarcos1993-literal", "modern"])
def test_realistic_profiles(tmp_path, profile):
    ds = simulate(builtin_arm("sarcos5"), profile=profile, seed=2, jmm_repeats=5)
    write(ds, tmp_path / profile)
    ref = RefDataset(tmp_path / profile)
    z_poses = ref_tracker_z(ref, "poses")
    z_circles = ref_tracker_z(ref, "circles")
    # systematic parts are not in sensors.yaml: the whitened residuals are too large
    # (sarcos1993: the calibrated RVDTs' residual linearity and the Optotrak's distortion
    # in the poses, the Bird's distortion in the circles; sarcos1993-literal: the RVDTs'
    # 2 % linearity; modern: systematic half of the tracker's error and encoder eccentricity)
    bounds = {"sarcos1993": (1.3, 3.0), "sarcos1993-literal": (3.0, 3.0), "modern": (1.3, 1.3)}
    assert np.sqrt(np.mean(z_poses ** 2)) > bounds[profile][0]
    assert np.sqrt(np.mean(z_circles ** 2)) > bounds[profile][1]
    # JMM: the F/T sensor's random noise dominates its 1 % coupling error at these loads,
    # so the wrench residuals are near white; sensors.yaml states the devices' random parts
    assert np.isfinite(ref_wrench_z(ref)).all()
    ft = S.FT500_3000() if profile.startswith("sarcos1993") else S.ModernFT()
    assert ds.sensors.wrenches["force_sigma"] == ft.random_sigma["force_sigma"]
    trackers = set(ds.poses["tracker"]) | set(ds.circles["tracker"])
    if profile.startswith("sarcos1993"):
        assert trackers == {"optotrak", "bird"}
        assert set(ds.circles["marker"]) == {"bird_receiver"}
        # RVDT readings sit on the 12-bit grid of each joint's range
        lim = ds.arm.limits()
        counts = (ds.poses[ds.arm.joint_names].to_numpy() - lim[:, 0]) / \
            ((lim[:, 1] - lim[:, 0]) / 4096)
        assert np.allclose(counts, np.round(counts), atol=1e-6)
    else:
        assert trackers == {"laser_tracker"}


def test_profile_experiment_defaults_and_explicit_options_win():
    from probcal.simulate.profiles import PROFILE_DEFAULTS, PROFILES
    arm = builtin_arm("sarcos5")
    assert set(PROFILE_DEFAULTS) == set(PROFILES)
    n_pairs = PROFILE_DEFAULTS["sarcos1993"]["jmm_repeats"]
    ds = simulate(arm, ["jmm"], profile="sarcos1993", seed=1)
    assert len(ds.wrenches) == 2 * arm.n * n_pairs
    tau = ds.wrenches[[f"tau_{j}" for j in arm.joint_names]].to_numpy()
    # the +/- trials span twice the trial torque (30 N m) around the gravity torques
    assert np.ptp(tau, axis=0).max() > 2 * 0.9 * PROFILE_DEFAULTS["sarcos1993"]["jmm_torque"]
    ds = simulate(arm, ["jmm"], profile="sarcos1993", seed=1, jmm_repeats=1, jmm_torque=10.0)
    assert len(ds.wrenches) == 2 * arm.n
    assert np.ptp(ds.wrenches[[f"tau_{j}" for j in arm.joint_names]].to_numpy(), axis=0).max() \
        < 2 * 15.0
    assert len(simulate(arm, ["jmm"], profile="ideal", seed=1).wrenches) == 2 * arm.n


def test_cpa_deflection_moves_truth_not_readings():
    """With servo deflection the stationary joints move (<= 1 deg) while their readings
    stay constant over the sweep; the swept joint's points are unchanged."""
    from probcal.model import kinematics as kin
    from probcal.simulate.cpa import simulate_cpa
    arm = builtin_arm("sarcos5")
    home = np.array([10, -20, 30, 40, 0]) * DEG
    quiet = dict(base2tracker=np.eye(4), markers={"m": np.eye(4)},
                 tracker=S.GaussianTracker(), joints=S.GaussianJoints(prismatic=np.zeros(5)),
                 masses=np.full(5, 2.0))
    still = simulate_cpa(arm, arm.limits(), home, rng=np.random.default_rng(0), **quiet)
    moved = simulate_cpa(arm, arm.limits(), home, rng=np.random.default_rng(0),
                         deflection=S.ServoDeflection.for_joints(np.zeros(5)), **quiet)
    names = arm.joint_names
    pd.testing.assert_frame_equal(still[["sweep"] + names], moved[["sweep"] + names])
    xyz = ["x", "y", "z"]
    p_still, p_moved = still[xyz].to_numpy(), moved[xyz].to_numpy()
    # readings are the truth without deflection: FK reproduces the undeflected points
    T = kin.forward(arm, still[names].to_numpy())
    assert np.abs(T[:, :3, 3] - p_still).max() < 1e-12
    gap = np.linalg.norm(p_moved - p_still, axis=1)
    reach = 0.9  # m, an upper bound on the flange's distance from any axis
    assert 1e-4 < gap.max() < 1.0 * DEG * reach * 5
    # the first sweep (j1, a vertical axis) changes no gravity load of the others? no:
    # j1 turns the whole arm about z0, which leaves every gravity torque unchanged
    first = (still["sweep"] == "j1").to_numpy()
    assert gap[first].max() < 1e-9


def test_bad_options():
    arm = builtin_arm("sarcos5")
    with pytest.raises(ProbcalError, match="unknown options"):
        simulate(arm, poses_count=3)
    with pytest.raises(ProbcalError, match="unknown profile"):
        simulate(arm, profile="perfect")
    with pytest.raises(ProbcalError, match="unknown method 'cmm' \\(use any"):
        simulate(arm, methods="open-loop,cmm")
    with pytest.raises(ProbcalError, match="cpa_points"):
        simulate(arm, cpa_points=2)
    with pytest.raises(ProbcalError, match="ideal profile only"):
        simulate(arm, profile="modern", sigmas={"joints": {"sigma": 1e-3}})


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["simulate", "--arm", "no-such-arm", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("probcal: error:") and "\n" not in err
    assert main(["simulate", "--arm", "sarcos5", "--methods", "cpa,xyz",
                 "--out", str(tmp_path / "x")]) == 2
    assert "unknown method 'xyz' (use any of" in capsys.readouterr().err


def test_cli_options(tmp_path):
    out = tmp_path / "P"
    assert main(["simulate", "--arm", "ur5", "--methods", "open-loop", "--poses", "40",
                 "--markers", "3", "--orientation", "--units", "mm,deg",
                 "--no-nominal-frames", "--seed", "1", "--out", str(out)]) == 0
    arm = yaml.safe_load((out / "arm.yaml").read_text())
    assert arm["units"] == {"length": "mm", "angle": "deg"}
    df = pd.read_csv(out / "poses.csv")
    assert len(df) == 120 and {"qw", "qx", "qy", "qz"} <= set(df.columns)
    assert not (out / "circles.csv").exists()
    check_white(ref_tracker_z(RefDataset(out), "poses"), "ur5 mm/deg poses")


def test_cli_holdout_poses_of_the_same_truth(tmp_path, capsys):
    """--holdout: OUT is byte for byte the dataset without it; the held-out poses are new
    configurations whose measurements the reference reproduces from the same truth."""
    base = ["simulate", "--arm", "puma560", "--methods", "open-loop,cpa", "--poses", "30",
            "--markers", "2", "--seed", "5"]
    assert main(base + ["--out", str(tmp_path / "plain")]) == 0
    assert main(base + ["--out", str(tmp_path / "D"), "--holdout", "25"]) == 0
    assert "wrote " + str(tmp_path / "D-holdout") + ": 25 held-out poses" in capsys.readouterr().out
    for f in ("arm.yaml", "frames.yaml", "sensors.yaml", "poses.csv", "circles.csv",
              "truth/arm.yaml", "truth/frames.yaml"):
        assert (tmp_path / "D" / f).read_bytes() == (tmp_path / "plain" / f).read_bytes(), f
    held = tmp_path / "D-holdout"
    assert not (held / "circles.csv").exists()
    assert (held / "truth/arm.yaml").read_bytes() == (tmp_path / "D/truth/arm.yaml").read_bytes()
    hp, dp = pd.read_csv(held / "poses.csv"), pd.read_csv(tmp_path / "D" / "poses.csv")
    assert sorted(hp["pose"].unique()) == list(range(30, 55)) and len(hp) == 50
    joints = [c for c in dp.columns if c.startswith("j")]
    d = np.abs(hp[joints].to_numpy()[:, None] - dp[joints].to_numpy()[None]).max(axis=2)
    assert d.min() > 1e-3                                   # not repeats of the first poses
    check_white(ref_tracker_z(RefDataset(held), "poses"), "held-out poses")
    # named folder; errors are one line
    assert main(base + ["--out", str(tmp_path / "E"), "--holdout", "5", "--holdout-out",
                        str(tmp_path / "H")]) == 0 and (tmp_path / "H" / "poses.csv").is_file()
    for bad, why in ((["--methods", "cpa", "--holdout", "5"], "add open-loop"),
                     (["--holdout-out", str(tmp_path / "H2")], "needs --holdout"),
                     (["--holdout", "5", "--holdout-out", str(tmp_path / "F")], "is the --out")):
        assert main(["simulate", "--arm", "puma560", "--out", str(tmp_path / "F")] + bad) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and why in err, err


# ---------------------------------------------------------------------------------------
# Building blocks

@pytest.mark.parametrize("arm", ["puma560", "stanford"])
def test_gravity_torques_are_the_potential_gradient(arm):
    from probcal.model import kinematics as kin
    from probcal.simulate.gravity import G, gravity_torques
    a = ARMS[arm]()
    m = np.linspace(1.0, 3.0, a.n)
    q = np.random.default_rng(0).uniform(*a.limits().T, size=(20, a.n)) * 0.8

    def V(x):
        return (kin.frames(a, x)[:, 1:, 2, 3] * m * G).sum(axis=1, keepdims=True)

    num = _num_jac(V, q)[:, 0, :]
    assert np.allclose(gravity_torques(a, q, m), num, atol=1e-6)


def test_trial_torques_layout():
    from probcal.simulate.jmm import trial_torques
    t = trial_torques([10.0, 20.0, 5.0], driven=2, repeats=2)
    assert t.shape == (8, 3)
    assert np.array_equal(t[:4], [[10, 0, 0], [-10, 0, 0], [0, 20, 0], [0, -20, 0]])
    assert np.array_equal(t[4:], t[:4])


def test_well_conditioned_beats_random_configurations():
    from probcal.simulate.configurations import (condition_numbers, random_configurations,
                                                 scaled_jacobians, well_conditioned)
    arm = builtin_arm("iiwa14")
    point = np.array([0.0, 0.0, 0.1])
    q, c = well_conditioned(arm, point, np.random.default_rng(0), 500, columns=6)
    qs = random_configurations(arm.limits(), 500, np.random.default_rng(1))
    others = condition_numbers(scaled_jacobians(arm, qs, point)[:, :, :6])
    assert c == pytest.approx(condition_numbers(scaled_jacobians(arm, q, point)[:, :, :6])[0])
    assert c < np.median(others) and c < 10


def test_three_joint_arm_all_methods(tmp_path):
    """Fewer than 5 joints: the pseudoinverse wrench and a preload still fit FORMAT.md."""
    arm = Arm("planar3", tuple(Joint(f"j{i}", a=0.3, limits=(-2.0, 2.0)) for i in range(1, 4)))
    write(simulate(arm, seed=0, jmm_repeats=20, preload=10.0), tmp_path / "P")
    ref = RefDataset(tmp_path / "P")
    check_white(ref_tracker_z(ref, "poses"), "planar poses")
    check_white(ref_tracker_z(ref, "circles"), "planar circles")
    check_white(ref_wrench_z(ref), "planar wrenches")


@pytest.mark.parametrize("arm", ["puma560", "ur5", "sarcos5"])
def test_last_axis_is_fixed_in_frame_n_and_markers_avoid_it(arm):
    """Points on last_axis do not move when the last joint turns; markers keep 4 cm off."""
    from probcal.model import kinematics as kin
    from probcal.simulate.truth import last_axis
    a = ARMS[arm]()
    p, d = last_axis(a)
    q = np.tile(np.random.default_rng(0).uniform(-1, 1, a.n), (5, 1))
    q[:, -1] = np.linspace(-2, 2, 5)
    T = kin.forward(a, q)
    for s in (0.0, 0.3):
        x = T[:, :3, :3] @ (p + s * d) + T[:, :3, 3]
        assert np.ptp(x, axis=0).max() < 1e-12
    ds = simulate(a, "open-loop,cpa", seed=1, poses=10, markers=5)
    for M in ds.truth_frames.markers.values():
        off = M[:3, 3] - p
        assert np.linalg.norm(off - (off @ d) * d) >= 0.04


def test_cli_measures_a_design_plan_of_configurations(tmp_path, capsys):
    """--configurations: the open-loop poses are the plan's configurations (readings within
    the joint noise of them, one pose per row, in order), measured from the same truth and
    reproduced by the reference; the held-out poses follow them; errors are one line."""
    from probcal.design import candidate_configurations, write_configurations
    arm = builtin_arm("puma560")
    q = candidate_configurations(arm, 12, np.random.default_rng(4))
    plan = tmp_path / "plan.csv"
    write_configurations(plan, arm, q)
    base = ["simulate", "--arm", "puma560", "--methods", "open-loop", "--markers", "2",
            "--seed", "5", "--configurations", str(plan)]
    assert main(base + ["--out", str(tmp_path / "D"), "--holdout", "6"]) == 0
    capsys.readouterr()
    ds = load(tmp_path / "D")
    readings = ds.poses.drop_duplicates("pose")[arm.joint_names].to_numpy()
    assert list(ds.poses["pose"].unique()) == list(range(12)) and len(ds.poses) == 24
    sigma = ds.sensors.joints["sigma"]
    assert np.abs(readings - q).max() < 6 * sigma and np.abs(readings - q).max() > 0
    check_white(ref_tracker_z(RefDataset(tmp_path / "D"), "poses"), "planned poses")
    held = load(tmp_path / "D-holdout")
    assert sorted(held.poses["pose"].unique()) == list(range(12, 18))
    bad = tmp_path / "bad.csv"
    q_out = q[:2].copy()
    q_out[1, 2] = np.radians(500.0)
    write_configurations(bad, arm, q_out)
    for extra, why in ((["--configurations", str(bad)], "bad.csv: row 3: j3 = 500 deg is "
                                                        "outside its limits"),
                       (["--configurations", str(plan), "--poses", "3"], "give one"),
                       (["--configurations", str(plan), "--methods", "cpa"], "no open-loop"),
                       (["--configurations", str(tmp_path / "none.csv")], "file not found")):
        assert main(["simulate", "--arm", "puma560", "--out", str(tmp_path / "F")] + extra) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and why in err, err
    assert not (tmp_path / "F").exists()


def test_simulate_an_exact_truth_beside_your_own_nominal(tmp_path, capsys):
    """A known-truth experiment with a truth the user chose: --arm is simulated exactly
    (no manufacturing errors drawn on top: they turned an edited a = 1.2 mm into 0.98 mm
    and d = 0 into 0.73 mm) and --nominal is written as the dataset's arm.yaml, the
    held-out dataset's too; the calibration then finds --arm. Another arm is refused."""
    from probcal.dataset import load_arm, write_yaml_atomic
    nominal = builtin_arm("sarcos5")
    kinds = np.array(nominal.param_kinds)
    truth = nominal.with_params(nominal.params + np.where(kinds == "length", 0.002,
                                                          np.radians(0.2)))
    write_yaml_atomic(tmp_path / "true.yaml", truth.to_dict(truth.units))
    write_yaml_atomic(tmp_path / "nominal.yaml", nominal.to_dict(nominal.units))
    assert main(["simulate", "--arm", str(tmp_path / "true.yaml"), "--nominal",
                 str(tmp_path / "nominal.yaml"), "--methods", "open-loop", "--poses", "100",
                 "--holdout", "20", "--seed", "2", "--out", str(tmp_path / "D")]) == 0
    assert np.array_equal(load_arm(tmp_path / "D" / "truth" / "arm.yaml").params, truth.params)
    for folder in ("D", "D-holdout"):
        assert np.allclose(load(tmp_path / folder).arm.params, nominal.params, atol=1e-12)
    from probcal.calibration import calibrate
    r = calibrate(load(tmp_path / "D"))
    p = r.parameters.set_index("name")
    est = p[p["identifiable"].astype(bool) & p.index.isin(truth.param_names)]
    true = dict(zip(truth.param_names, truth.params))
    z = (est["estimate"] - est.index.map(true)) / est["std"]
    assert np.abs(z).max() < 4.5, z
    capsys.readouterr()
    assert main(["simulate", "--arm", str(tmp_path / "true.yaml"), "--nominal", "puma560",
                 "--out", str(tmp_path / "X")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--nominal is not a model of --arm" in err and "\n" not in err


def test_a_nominal_whose_limits_do_not_hold_the_poses_is_refused(tmp_path, capsys):
    """An outside review: --nominal with narrower limits than --arm wrote a dataset its
    own loader then refused (a reading beyond the nominal's limits)."""
    from probcal.dataset import write_yaml_atomic
    arm = builtin_arm("sarcos5")
    narrow = Arm(arm.name, tuple(Joint(j.name, j.type, a=j.a, d=j.d, alpha=j.alpha,
                                       theta_offset=j.theta_offset, limits=(-0.01, 0.01))
                                 for j in arm.joints), arm.units)
    write_yaml_atomic(tmp_path / "narrow.yaml", narrow.to_dict(arm.units))
    assert main(["simulate", "--arm", "sarcos5", "--nominal", str(tmp_path / "narrow.yaml"),
                 "--methods", "open-loop", "--out", str(tmp_path / "D")]) == 2
    err = capsys.readouterr().err.strip()
    assert "limits of joint j1 do not hold --arm's" in err and "\n" not in err
    assert not (tmp_path / "D").exists()
