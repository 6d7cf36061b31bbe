"""Predicted marker positions and their uncertainty at new configurations.

For a calibrated result and joint readings ``q`` (N, n), the predicted position of marker
``m`` in tracker ``t``'s frame is ``p = base2tracker * T_0n(q) * marker2last * 0``. Its
covariance has two parts (SI, m^2):

- parameters: ``J_pose Sigma J_pose^T``, with ``Sigma`` the result's covariance of the
  estimated parameters (DH, tracker and marker frames: the named parameters of
  ``covariance.csv``, tracker poses as x, y, z, roll, pitch, yaw; in memory
  ``Result.covariance_all``, which also keeps the parameters that absorb a held one:
  they are estimated, and leaving their strongly correlated terms out would misstate the
  prediction's variance; a result folder whose fit.yaml lists such ``combined``
  parameters cannot be propagated and is refused) and ``J_pose`` (N, 3, P)
  the derivative of ``p`` with respect to them (central differences in those
  parameters, vectorised over poses);
- a new measurement's noise: ``sigma_p^2 I + J_q diag(sigma_q^2) J_q^T`` (the tracker's
  position noise and the joint readings' noise through the arm's joint Jacobian, as the
  pose factor whitens).

``variance_factor`` ``s`` multiplies both parts by ``s^2``: the stated noise model scaled
to the residuals (``s = sqrt(chi2 / dof)`` of the fit, the a-posteriori variance factor).

Honesty against held-out errors ``e`` (predicted minus measured): the squared
Mahalanobis distance ``e^T C^-1 e`` is chi-square(3) when ``C`` is right, so the share of
errors within 1, 2, 3 sigma is compared with the chi-square(3) probabilities of 3.53,
8.02 and 14.16 (68.27 %, 95.45 %, 99.73 %); per axis, ``|e_k| <= k sqrt(C_kk)`` should hold
for 68.27 / 95.45 / 99.73 %. :func:`posture_groups` sorts held-out poses into repeated,
new within the training ranges, and out of range (extrapolation).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.special import chdtr, chdtri

from probcal.errors import CalibrationError
from probcal.model import kinematics as kin
from probcal.spatial import cross, matrix_to_rpy

SIGMA_LEVELS = (1, 2, 3)
#: Gaussian probability within k sigma (1-D); the 3-D Mahalanobis shares target the same
GAUSS_SHARE = {k: float(chdtr(1, k * k)) for k in SIGMA_LEVELS}
#: chi-square(3) quantiles with those probabilities
CHI2_3 = {k: float(chdtri(3, 1.0 - GAUSS_SHARE[k])) for k in SIGMA_LEVELS}
POSE_FIELDS = ("x", "y", "z", "roll", "pitch", "yaw")


def link_angles(result, q) -> tuple[np.ndarray, np.ndarray | None]:
    """The joint angles of readings ``q`` under the result's deflection model (the
    readings without one) and its regressor D (N, n, k) or None."""
    model = getattr(result, "deflection", None)
    q = np.asarray(q, dtype=float)
    if model is None:
        return q, None
    D = model.regressor(result.arm, q)
    return model.link_angles(result.arm, q, D), D


def parameter_jacobian(result, q, tracker: str, marker: str):
    """Predicted positions (N, 3) and their Jacobian (N, 3, P) w.r.t. the estimated
    parameters of ``result.covariance`` (in its order, SI) at readings ``q``. Parameters of
    other trackers and markers get zero columns; a deflection parameter moves the joint
    angles along its regressor column (probcal.model.deflection).

    Analytic (one forward kinematics pass): DH columns from the parameter twists
    (:func:`probcal.model.kinematics.param_twists`), deflection columns from the joint
    twists times the regressor, frame columns in closed form (x, y, z a unit column;
    roll, pitch, yaw through dR of R = Rz(y) Ry(p) Rx(r); a marker's orientation does not
    move its origin)."""
    q, D = link_angles(result, q)
    deflection_names = [] if D is None else result.deflection.names(result.arm)
    if tracker not in result.trackers:
        raise CalibrationError(None, f"the result has no tracker {tracker!r} "
                                     f"(it has {', '.join(result.trackers)})")
    if marker not in result.markers:
        raise CalibrationError(None, f"the result has no marker {marker!r} "
                                     f"(it has {', '.join(result.markers)})")
    arm, Tt, Tm = result.arm, result.trackers[tracker], result.markers[marker]
    q = np.atleast_2d(q)
    F = kin.frames(arm, q)
    T = F[:, -1]
    pb = T[:, :3, :3] @ Tm[:3, 3] + T[:, :3, 3]                    # marker in frame 0
    Rt = Tt[:3, :3]
    p0 = pb @ Rt.T + Tt[:3, 3]
    names = list(_covariance(result).index)
    index = {n: i for i, n in enumerate(arm.param_names)}
    J = np.zeros((len(q), 3, len(names)))
    dh = [(c, index[n]) for c, n in enumerate(names) if n in index and n not in deflection_names]
    if dh:
        om, v0 = kin.param_twists(arm, q, F)
        cols = [i for _, i in dh]
        Jp = kin.point_velocity(om[:, cols], v0[:, cols], pb)      # (N, 3, k), frame 0
        J[:, :, [c for c, _ in dh]] = Rt @ Jp
    dfl = [(c, deflection_names.index(n)) for c, n in enumerate(names) if n in deflection_names]
    if dfl:
        om, v0 = kin.joint_twists(arm, q, F)
        Jq = kin.point_velocity(om, v0, pb)                        # (N, 3, n)
        J[:, :, [c for c, _ in dfl]] = Rt @ (Jq @ D[:, :, [k for _, k in dfl]])
    for c, name in enumerate(names):
        if name in index or name in deflection_names:
            continue
        kind, label, field = _frame_parameter(name)
        if (kind, label) not in (("tracker", tracker), ("marker", marker)):
            continue
        k = POSE_FIELDS.index(field)
        if kind == "marker":
            if k < 3:
                J[:, :, c] = T[:, :3, k] @ Rt.T                      # Rt R0n e_k
            continue                                                # orientation: 0
        if k < 3:
            J[:, k, c] = 1.0
        else:
            J[:, :, c] = pb @ _rpy_derivative(Tt[:3, :3], k - 3).T
    return p0, J


def _rpy_derivative(R: np.ndarray, k: int) -> np.ndarray:
    """dR/d(roll, pitch, yaw)[k] of R = Rz(y) Ry(p) Rx(r) at R's own roll, pitch, yaw."""
    from probcal.spatial import rot_x, rot_y, rot_z, skew
    r, p, y = matrix_to_rpy(R)
    Rz, Ry, Rx = rot_z(y), rot_y(p), rot_x(r)
    e = np.eye(3)
    if k == 0:
        return Rz @ Ry @ Rx @ skew(e[0])
    if k == 1:
        return Rz @ Ry @ skew(e[1]) @ Rx
    return skew(e[2]) @ Rz @ Ry @ Rx


def _covariance(result) -> pd.DataFrame:
    full = getattr(result, "covariance_all", None)
    return result.covariance if full is None else full


def _frame_parameter(name: str) -> tuple[str, str, str]:
    """``tracker.<name>.<field>`` -> ("tracker", name, field); likewise markers."""
    kind, _, rest = name.partition(".")
    label, _, field = rest.rpartition(".")
    return kind, label, field


def noise_covariance(result, q, tracker: str, marker: str, position_sigma: float,
                     joint_sigma) -> np.ndarray:
    """(N, 3, 3) covariance of one new measurement: ``sigma_p^2 I + J_q S_q J_q^T``."""
    q, _ = link_angles(result, q)
    arm, Tt, Tm = result.arm, result.trackers[tracker], result.markers[marker]
    F = kin.frames(arm, q)
    T = F[:, -1]
    p0 = T[:, :3, :3] @ Tm[:3, 3] + T[:, :3, 3]
    om, v0 = kin.joint_twists(arm, q, F)
    Jq = np.swapaxes((cross(om, p0[:, None, :]) + v0) @ Tt[:3, :3].T, 1, 2)   # (N, 3, n)
    sq = np.broadcast_to(np.asarray(joint_sigma, dtype=float), (arm.n,))
    return np.einsum("nik,k,njk->nij", Jq, sq ** 2, Jq) + position_sigma ** 2 * np.eye(3)


def predict_positions(result, poses: pd.DataFrame, *, sensors=None,
                      variance_factor: float = 1.0, include_noise: bool = True,
                      fit_joint_sigma: bool = True) -> pd.DataFrame:
    """Predicted position, its covariance and the error of every row of a poses table.

    ``result``: a :class:`probcal.solve.Result` or a :class:`ResultModel`
    (:func:`load_result_model`); ``poses``: a dataset's poses table (SI). ``sensors``: a
    dataset.Sensors for a new measurement's noise (None: the parameter part only); with
    ``fit_joint_sigma`` its revolute joint sigma is replaced by the one the fit was made
    with (fit.yaml ``joint_sigma``, from ``--joint-sigma``), as ``probcal evaluate`` does.
    Columns: pose, tracker, marker, x, y, z (predicted), ex, ey, ez (predicted minus
    measured), c00..c22 (covariance, m^2), sigma (sqrt(trace / 3)), mahalanobis2.
    """
    arm = result.arm
    fitted = (getattr(result, "fit", None) or {}).get("joint_sigma")
    if sensors is not None and fit_joint_sigma and fitted is not None:
        from dataclasses import replace
        sensors = replace(sensors, joints={**sensors.joints,
                                           "sigma": float(fitted) * arm.units.angle_scale})
    cov = _covariance(result).to_numpy(float)
    s2 = float(variance_factor) ** 2
    out = []
    for (tracker, marker), rows in poses.groupby(["tracker", "marker"], sort=False):
        q = rows[arm.joint_names].to_numpy(float)
        p, J = parameter_jacobian(result, q, str(tracker), str(marker))
        C = (J @ cov) @ np.swapaxes(J, 1, 2)           # J cov J^T (BLAS, not a 3-operand einsum)
        if include_noise and sensors is not None:
            C = C + noise_covariance(result, q, str(tracker), str(marker),
                                     sensors.poses["position_sigma"], sensors.joint_sigmas(arm))
        C = C * s2
        e = p - rows[["x", "y", "z"]].to_numpy(float)
        d2 = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])
        block = pd.DataFrame({"row": rows.index, "pose": rows["pose"].to_numpy(),
                              "tracker": str(tracker), "marker": str(marker),
                              "x": p[:, 0], "y": p[:, 1], "z": p[:, 2],
                              "ex": e[:, 0], "ey": e[:, 1], "ez": e[:, 2]})
        for i in range(3):
            for j in range(3):
                block[f"c{i}{j}"] = C[:, i, j]
        block["sigma"] = np.sqrt(np.trace(C, axis1=1, axis2=2) / 3.0)
        block["mahalanobis2"] = d2
        out.append(block)
    table = pd.concat(out, ignore_index=True).sort_values("row", kind="stable")
    return table.drop(columns="row").reset_index(drop=True)


def coverage(table: pd.DataFrame) -> dict:
    """Share of errors within 1, 2, 3 sigma: 3-D (Mahalanobis against chi-square(3)) and
    per axis; with the Gaussian targets. ``table`` from :func:`predict_positions`."""
    d2 = table["mahalanobis2"].to_numpy(float)
    out = {"n": int(len(d2)), "target": {k: GAUSS_SHARE[k] for k in SIGMA_LEVELS},
           "mahalanobis": {k: float(np.mean(d2 <= CHI2_3[k])) for k in SIGMA_LEVELS},
           "mean_mahalanobis2": float(np.mean(d2)) if len(d2) else float("nan")}
    axes = {}
    for i, a in enumerate("xyz"):
        z = np.abs(table[f"e{a}"].to_numpy(float)) / np.sqrt(table[f"c{i}{i}"].to_numpy(float))
        axes[a] = {k: float(np.mean(z <= k)) for k in SIGMA_LEVELS}
    out["per_axis"] = axes
    return out


def _nearest_posture(train_q, q) -> tuple[np.ndarray, np.ndarray]:
    """For each row of ``q``: the training posture nearest by the largest joint
    difference, and that difference (inf without training postures). Row by row, so
    memory stays linear in the number of postures."""
    train_q, q = np.asarray(train_q, float), np.asarray(q, float)
    near, dist = np.zeros(len(q), dtype=int), np.full(len(q), np.inf)
    if len(train_q):
        for i, row in enumerate(q):
            d = np.abs(train_q - row).max(axis=1)
            near[i] = int(d.argmin())
            dist[i] = d[near[i]]
    return near, dist


def posture_groups(train_q, q, *, repeat_tol: float = 0.01, margin: float = 0.05) -> np.ndarray:
    """'repeated' (every joint within ``repeat_tol`` of some training pose), 'new' (inside
    the training ranges widened by ``margin``) or 'out of range', per row of ``q``."""
    train_q, q = np.asarray(train_q, float), np.asarray(q, float)
    rep = _nearest_posture(train_q, q)[1] <= repeat_tol
    lo, hi = train_q.min(axis=0) - margin, train_q.max(axis=0) + margin
    inside = np.all((q >= lo) & (q <= hi), axis=1)
    return np.where(rep, "repeated", np.where(inside, "new", "out of range"))


def repeat_differences(train_q, train_y, q, y, *, repeat_tol: float = 0.01) -> dict:
    """Model-free session repeatability: at each posture of ``q`` that repeats a training
    posture (every joint within ``repeat_tol``, as :func:`posture_groups`; the nearest
    by the largest joint difference), the measured position minus the training session's
    at that posture. ``train_y`` (N, 3), ``y`` (M, 3) in one tracker frame.

    Returns ``rows`` (indices into q), ``train_rows``, ``diff`` (K, 3), ``shift`` (3,) (their
    mean: a shift of the whole session against the training one) and ``rms`` (the RMS
    norm of ``diff``): what a model that reproduced the training session exactly would
    score on these postures, the floor of any calibration fitted to it. One marker's
    rows: a ValueError when the readings and positions differ in length, or when every
    posture comes as a block of k > 1 identical rows (a poses table, a row per marker)."""
    train_q, q = np.atleast_2d(np.asarray(train_q, float)), np.atleast_2d(np.asarray(q, float))
    train_y, y = np.asarray(train_y, float), np.asarray(y, float)
    for what, Q, Y in (("training", train_q, train_y), ("held-out", q, y)):
        if Y.shape != (len(Q), 3):
            raise ValueError(f"the {what} positions are {Y.shape}, expected ({len(Q)}, 3): "
                             f"one row per posture")
        k = int(np.argmax(np.r_[np.any(Q[1:] != Q[0], axis=1), True])) + 1 if len(Q) else 0
        if k > 1 and len(Q) % k == 0 and np.all(Q.reshape(-1, k, Q.shape[1])
                                                == Q[::k][:, None]):
            raise ValueError(f"the {what} readings come in blocks of {k} identical rows: "
                             f"pass one marker's rows (a poses table has a row per marker)")
    near, dist = _nearest_posture(train_q, q)
    rows = np.flatnonzero(dist <= repeat_tol)
    diff = y[rows] - train_y[near[rows]]
    empty = not len(rows)
    return {"rows": rows, "train_rows": near[rows], "diff": diff,
            "shift": np.full(3, np.nan) if empty else diff.mean(axis=0),
            "rms": float("nan") if empty else float(np.sqrt(np.mean(np.sum(diff ** 2, 1))))}


def plot_coverage(tables: dict, path, title: str = "") -> Path:
    """PNG: predicted 1-sigma (sqrt(trace C / 3)) against the actual error norm per held-
    out row, and the empirical CDF of the Mahalanobis distance against chi(3)'s.
    ``tables``: label -> table of :func:`predict_positions`."""
    from matplotlib.figure import Figure          # no pyplot: the caller's backend stays

    fig = Figure(figsize=(10, 4.2))
    a1, a2 = fig.subplots(1, 2)
    smax = emax = 0.0
    for label, t in tables.items():
        err = 1e3 * np.sqrt(t["ex"] ** 2 + t["ey"] ** 2 + t["ez"] ** 2)
        a1.scatter(1e3 * t["sigma"], err, s=12, alpha=0.7, label=label)
        smax, emax = max(smax, float(1e3 * t["sigma"].max())), max(emax, float(err.max()))
        d = np.sort(np.sqrt(t["mahalanobis2"].to_numpy(float)))
        a2.step(d, np.arange(1, len(d) + 1) / len(d), where="post", label=label)
    xs = np.linspace(0, 1.1 * smax, 50)
    for k in SIGMA_LEVELS:
        a1.plot(xs, np.sqrt(CHI2_3[k]) * xs, lw=0.8, ls="--", color="0.5")
    a1.set_xlim(0, 1.1 * smax)
    a1.set_ylim(0, 1.05 * emax)
    a1.set_xlabel("predicted 1-sigma, sqrt(trace C / 3) (mm)")
    a1.set_ylabel("actual error norm (mm)")
    a1.set_title("dashed: 68 / 95 / 99.7 % radius (isotropic C)", fontsize=9)
    r = np.linspace(0, max(6.0, a2.get_xlim()[1]), 200)
    a2.plot(r, chdtr(3, r ** 2), color="k", lw=1.5, label="chi(3): a right covariance")
    a2.set_xlabel("Mahalanobis distance sqrt(e^T C^-1 e)")
    a2.set_ylabel("share of held-out errors")
    a2.legend(fontsize=8)
    a1.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    from probcal.plots import save_png_atomic
    return save_png_atomic(fig, path)


@dataclass
class ResultModel:
    """What prediction needs from a result folder: arm, frames and covariance in SI;
    ``fit`` as fit.yaml holds it, in the result's units (``joint_ranges``,
    ``joint_noise``, ``joint_sigma``; an in-memory Result's ``fit`` has the first two in SI)."""

    arm: object
    trackers: dict
    markers: dict
    marker_is_pose: dict
    covariance: pd.DataFrame
    fit: dict
    deflection: object = None      # probcal.model.deflection.Deflection, when modelled
    frames_file: Path | None = None   # where the trackers and markers come from (messages)

    @property
    def variance_factor(self) -> float:
        """``sqrt(chi2 / dof)`` of the fit (NaN when fit.yaml does not give it)."""
        chi2, dof = self.fit.get("chi2"), self.fit.get("dof")
        return float(np.sqrt(chi2 / dof)) if chi2 is not None and dof else float("nan")


def load_result_model(path, loaded: dict | None = None) -> ResultModel:
    """Read a result folder for prediction: covariance.csv (prediction_covariance.csv when
    some parameters are estimated only in combination with held ones) converted to SI by
    the kind of each parameter (DH by the arm, frame x/y/z lengths, roll/pitch/yaw angles).
    ``loaded``: the folder as :func:`probcal.results.load_result` already read it."""
    from probcal.results import load_result

    r = loaded if loaded is not None else load_result(path)
    arm, frames = r["arm"], r["frames"]
    combined = (r.get("fit") or {}).get("combined") or []
    if combined:
        # covariance.csv leaves them out; prediction_covariance.csv (written since) has them
        cov = r.get("prediction_covariance")
        if cov is None or not set(combined) <= set(cov.index):
            raise CalibrationError(Path(path) / "covariance.csv",
                                   f"leaves out {', '.join(combined)} (estimated together "
                                   f"with held parameters) and the folder has no "
                                   f"prediction_covariance.csv with them: the prediction's "
                                   f"covariance would be wrong; calibrate again to write it")
    elif "covariance" not in r:
        raise CalibrationError(Path(path) / "covariance.csv", "missing: no covariance to "
                                                              "propagate")
    else:
        cov = r["covariance"]
    kinds = dict(zip(arm.param_names, arm.param_kinds))
    deflection = r.get("deflection")
    if deflection is not None:
        kinds.update(zip(deflection.names(arm), deflection.kinds() * len(deflection.joints)))
    u = arm.units
    scale = np.array([u.scale(kinds[n]) if n in kinds else
                      (u.length_scale if n.rsplit(".", 1)[-1] in ("x", "y", "z")
                       else u.angle_scale) for n in cov.index])
    cov = cov * np.outer(scale, scale)
    return ResultModel(arm=arm, trackers=dict(frames.trackers), markers=dict(frames.markers),
                       marker_is_pose={m: m not in frames.point_markers for m in frames.markers},
                       covariance=cov, fit=r.get("fit") or {}, deflection=deflection,
                       frames_file=Path(path) / "frames.yaml")


# --- predictions at planned configurations (no measurement) ------------------------------
PREDICT_UNCERTAINTY = ("scaled", "cv", "stated")


@dataclass
class Forecast:
    """Predicted marker positions at configurations (SI): ``table`` is
    :func:`predict_configurations`' with ``outside_range`` (the joints beyond the
    calibrated ranges, '' inside); ``uncertainty`` what scales the covariance
    (``factor``: s0, or s0 k, or 1)."""

    result: Path
    table: pd.DataFrame
    uncertainty: str
    factor: float
    notes: list
    arm: object = None             # the result's arm (its units are the output's)

    def table_in_units(self, units=None, arm=None) -> pd.DataFrame:
        """``table`` in ``units`` (default the result's: lengths, m^2 -> unit^2, and with
        ``arm``, default the result's, the joint readings)."""
        arm = arm or self.arm
        units = units or arm.units
        out = self.table.copy()
        s = units.length_scale
        if arm is not None:
            from probcal.model.arm import joint_scales
            for name, scale in zip(arm.joint_names, joint_scales(arm, units)):
                out[name] = out[name] / scale
        for c in ("x", "y", "z", "sx", "sy", "sz", "sigma", "sigma_max", "sigma_calibration"):
            out[c] = out[c] / s
        for i in range(3):
            for j in range(3):
                out[f"c{i}{j}"] = out[f"c{i}{j}"] / s ** 2
        return out

    def plot(self, path, title: str = "") -> Path:
        """PNG: each configuration's predicted 1-sigma per marker (total and the
        calibration's part), configurations beyond the calibrated ranges marked."""
        from matplotlib.figure import Figure      # no pyplot: the caller's backend stays

        from probcal.plots import save_png_atomic
        t = self.table
        fig = Figure(figsize=(10, 4.2))
        ax = fig.subplots()
        outside = (t["outside_range"] != "").to_numpy() if "outside_range" in t else \
            np.zeros(len(t), dtype=bool)
        for k, ((tr, mk), g) in enumerate(t.groupby(["tracker", "marker"], sort=False)):
            x = np.arange(len(g))
            color = f"C{k % 10}"
            ax.plot(x, 1e3 * g["sigma"], "o-", ms=3, lw=0.8, color=color,
                    label=f"{tr} / {mk}")
            ax.plot(x, 1e3 * g["sigma_calibration"], ":", lw=0.8, color=color)
            out = outside[g.index.to_numpy()]
            if out.any():
                ax.plot(x[out], 1e3 * g["sigma"].to_numpy()[out], "x", color="black", ms=7,
                        label="beyond the calibrated ranges" if k == 0 else None)
        from matplotlib.ticker import MaxNLocator
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("configuration (in the order given)")
        ax.set_ylabel("predicted 1-sigma, sqrt(trace C / 3) (mm)")
        ax.set_ylim(bottom=0)
        ax.set_title("solid: with the joint-reading noise; dotted: the calibration's part",
                     fontsize=9)
        ax.legend(fontsize=8)
        fig.suptitle(title or f"{self.result}: {self._label()}", fontsize=10)
        fig.tight_layout()
        return save_png_atomic(fig, path)

    def _label(self) -> str:
        return {"stated": "as the fit stated it",
                "scaled": f"scaled by the fit's s0 = {self.factor:.3g}",
                "cv": f"scaled by s0 k = {self.factor:.3g} (for configurations not "
                      f"calibrated at)"}[self.uncertainty]

    def text(self, units=None) -> str:
        units = (units or self.arm.units).shown         # an arm in m: sigmas in mm
        lu, s = units.length, units.length_scale
        label = self._label()
        t = self.table
        n = int(len(t) / max(t.groupby(["tracker", "marker"]).ngroups, 1))
        lines = [f"prediction of {self.result} at {n} configuration{'s' * (n != 1)}: marker "
                 f"positions in the tracker's frame and their 1-sigma (sqrt(trace / 3)), "
                 f"the covariance {label}"]
        head = f"  {'tracker / marker':<24} {'n':>5} {'median sigma':>14} {'max sigma':>12} " \
               f"{'max principal':>14} {'median calib. part':>19}"
        lines.append(head)

        def rows(g, name):
            return (f"  {name:<24} {len(g):>5} {f'{g.sigma.median() / s:.4g} {lu}':>14} "
                    f"{f'{g.sigma.max() / s:.4g} {lu}':>12} "
                    f"{f'{g.sigma_max.max() / s:.4g} {lu}':>14} "
                    f"{f'{g.sigma_calibration.median() / s:.4g} {lu}':>19}")
        for (tr, mk), g in t.groupby(["tracker", "marker"], sort=False):
            lines.append(rows(g, f"{tr} / {mk}"))
        if "outside_range" in t:
            out = t["outside_range"] != ""
            if out.any():
                k = int(out.sum() // max(t.groupby(["tracker", "marker"]).ngroups, 1))
                lines.append(f"  {k} of {n} configurations beyond the calibrated joint ranges "
                             f"(extrapolation): median sigma {t.sigma[out].median() / s:.4g} "
                             f"{lu} against {t.sigma[~out].median() / s:.4g} {lu} inside"
                             if (~out).any() else
                             "  every configuration beyond the calibrated joint ranges "
                             "(extrapolation)")
        lines.extend(f"note: {x}" for x in self.notes)
        return "\n".join(lines)


def predict_configurations(result, q, *, tracker: str | None = None, markers=None,
                           variance_factor: float = 1.0, joint_sigma=0.0,
                           ids=None) -> pd.DataFrame:
    """Where the calibrated model puts ``markers`` (default all the result's) in
    ``tracker``'s frame (default its only one) at readings ``q`` (N, n, SI), and how sure
    it is: the covariance of the result's parameters through the prediction, plus the
    joint-reading noise ``joint_sigma`` (a scalar or (n,), SI: the arm's actual angles
    scatter about its readings) through the joint Jacobian, both times
    ``variance_factor^2``; no tracker noise (this is where the marker is, not a reading
    of it). Columns: pose (``ids``, default 0 .. N-1), tracker, marker, x, y, z, the
    joint readings, sx, sy, sz, sigma (sqrt(trace / 3), the RMS per axis), sigma_max
    (largest principal), sigma_calibration (the parameters' part alone), c00..c22 (m^2).
    ``joint_sigma`` is the readings' own noise, so prismatic joints take theirs (m)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    n = result.arm.n
    if q.ndim != 2 or q.shape[1] != n or not np.all(np.isfinite(q)):
        raise CalibrationError(None, f"readings q must be (N, {n}) finite numbers, one column "
                                     f"per joint of {result.arm.name}, got shape {q.shape}"
                                     + ("" if np.all(np.isfinite(q)) else " with non-finite "
                                        "values"))
    ids = np.arange(len(q)) if ids is None else np.asarray(ids)
    if len(ids) != len(q):
        raise CalibrationError(None, f"{len(ids)} ids for {len(q)} configurations")
    where = getattr(result, "frames_file", None)
    if not result.trackers or not result.markers:
        raise CalibrationError(where, "the result has no tracker or marker frames (it was "
                                      "calibrated without open-loop poses): predict needs a "
                                      "result with poses.csv's tracker and markers")
    if tracker is None:
        if len(result.trackers) != 1:
            raise CalibrationError(where, f"the result has trackers "
                                          f"{', '.join(result.trackers) or 'none'}: name one "
                                          f"(--tracker)")
        tracker = next(iter(result.trackers))
    markers = list(result.markers) if markers is None else list(dict.fromkeys(markers))
    for kind, known, given in (("tracker", result.trackers, [tracker]),
                               ("marker", result.markers, markers)):
        unknown = [g for g in given if g not in known]
        if unknown:
            raise CalibrationError(where, f"the result has no {kind} {unknown[0]!r} (it has "
                                          f"{', '.join(known) or 'none'})")
    cov = _covariance(result).to_numpy(float) * float(variance_factor) ** 2
    out = []
    for marker in markers:
        p, J = parameter_jacobian(result, q, tracker, marker)
        C_cal = (J @ cov) @ np.swapaxes(J, 1, 2)
        C = C_cal + float(variance_factor) ** 2 * (
            noise_covariance(result, q, tracker, marker, 0.0, joint_sigma))
        block = pd.DataFrame({"row": np.arange(len(q)), "pose": ids, "tracker": tracker,
                              "marker": marker, "x": p[:, 0], "y": p[:, 1], "z": p[:, 2]})
        for j, name in enumerate(result.arm.joint_names):
            block[name] = q[:, j]
        d = np.sqrt(np.clip(np.einsum("nii->ni", C), 0.0, None))
        block["sx"], block["sy"], block["sz"] = d[:, 0], d[:, 1], d[:, 2]
        block["sigma"] = np.sqrt(np.clip(np.trace(C, axis1=1, axis2=2), 0.0, None) / 3.0)
        block["sigma_max"] = np.sqrt(np.clip(np.linalg.eigvalsh(C)[:, -1], 0.0, None))
        block["sigma_calibration"] = np.sqrt(np.clip(np.trace(C_cal, axis1=1, axis2=2),
                                                     0.0, None) / 3.0)
        for i in range(3):
            for j in range(3):
                block[f"c{i}{j}"] = C[:, i, j]
        out.append(block)
    table = pd.concat(out, ignore_index=True).sort_values("row", kind="stable")
    return table.reset_index(drop=True)


def _joint_noise(model, joint_sigma, sensors) -> tuple[np.ndarray, str | None]:
    """(n,) joint-reading sigmas (SI) for :func:`predict_result` and where they come from
    (None: there is none). ``joint_sigma`` (rad, or 'fit': fit.yaml ``joint_sigma``) sets
    the revolute joints' (0: none at all); the rest come from ``sensors``, else fit.yaml
    ``joint_noise``."""
    from probcal.errors import ArgumentError

    arm, fit = model.arm, model.fit
    if isinstance(joint_sigma, str) and joint_sigma == "fit":
        chosen = fit.get("joint_sigma")
        sigma = None if chosen is None else float(chosen) * arm.units.angle_scale
    else:
        sigma = float(joint_sigma)
        if not (np.isfinite(sigma) and sigma >= 0):
            raise ArgumentError(None, f"joint_sigma must be 'fit' or >= 0 rad, got "
                                      f"{joint_sigma!r}")
        if sigma == 0:                              # asked for none: none at all
            return np.zeros(arm.n), None
    whitened = fit.get("joint_noise")               # what the fit whitened with
    if sensors is not None:                         # a new session's, as evaluate takes it
        sigmas, source = sensors.joint_sigmas(arm), "the dataset's sensors.yaml"
    elif whitened is not None:
        sigmas = np.where(arm.revolute_mask,
                          float(whitened["revolute"]) * arm.units.angle_scale,
                          float(whitened["prismatic"]) * arm.units.length_scale)
        source = "the fit's, from fit.yaml joint_noise"
    else:
        sigmas, source = np.zeros(arm.n), None
    if sigma:                                       # --joint-sigma, or the fit's choice
        sigmas = np.where(arm.revolute_mask, sigma, sigmas)
        source = "the fit's, from its --joint-sigma" if joint_sigma == "fit" else "as given"
    return sigmas, (source if np.any(sigmas > 0) else None)


def predict_result(result_path, q, *, uncertainty: str = "scaled", tracker: str | None = None,
                   markers=None, ids=None, joint_sigma="fit", sensors=None) -> Forecast:
    """:func:`predict_configurations` of a result folder (``probcal predict``), with the
    covariance scaled as ``uncertainty`` says ('scaled': by the fit's s0; 'cv': s0 times
    the cross-validated factor of ``calibrate --predictive-cv``; 'stated') and each row's
    joints beyond the calibrated ranges (fit.yaml ``joint_ranges``) named.
    ``joint_sigma``: the revolute joints' reading noise (rad; 0: no joint noise at all),
    or 'fit': the one chosen by ``calibrate --joint-sigma`` (fit.yaml ``joint_sigma``).
    The other joints' (and the revolute ones' without a choice) come from ``sensors`` (a
    dataset's, e.g. the one the configurations come from, as ``probcal evaluate`` takes
    it), else from what the fit whitened with (fit.yaml ``joint_noise``), else none (a
    result of earlier versions; a note says so). A result folder without fit.yaml is
    refused: neither s0, nor the calibrated ranges, nor the parameters estimated only in
    combination are known."""
    from probcal.analysis.ranges import outside_ranges, ranges_in_units
    from probcal.errors import ArgumentError

    if uncertainty not in PREDICT_UNCERTAINTY:
        raise ArgumentError(None, f"uncertainty must be one of "
                                  f"{', '.join(PREDICT_UNCERTAINTY)}, got {uncertainty!r}")
    path = Path(result_path)
    if path.is_dir() and not (path / "fit.yaml").is_file():
        raise CalibrationError(path / "fit.yaml", "missing: without it neither s0, nor the "
                                                  "calibrated joint ranges, nor the "
                                                  "parameters estimated in combination are "
                                                  "known")
    model = load_result_model(path)
    notes, factor = [], 1.0
    if uncertainty in ("scaled", "cv"):
        factor = model.variance_factor
        if not np.isfinite(factor):
            dof = model.fit.get("dof")
            why = "no degrees of freedom (dof 0): s0 is unknown" if dof == 0 else \
                "gives no chi2 and dof to scale by"
            raise CalibrationError(path / "fit.yaml", f"{why}: use --uncertainty stated")
        if model.fit.get("robust"):
            notes.append(f"the fit was robust ({model.fit['robust']}): s0 is a rough scale of "
                         f"the kernel-shrunk residuals, not an estimate of the noise")
    if uncertainty == "cv":
        info = model.fit.get("predictive_variance") or {}
        if "factor" not in info:
            raise CalibrationError(path / "fit.yaml", "no predictive_variance: calibrate with "
                                                      "--predictive-cv for --uncertainty cv")
        factor *= float(info["factor"])
    if model.deflection is not None:
        notes.append("with the result's deflection.yaml: the joints deflect under the load "
                     "at each configuration")
    arm = model.arm
    sigmas, source = _joint_noise(model, joint_sigma, sensors)
    if source is None:
        notes.append("no joint-reading noise: " + (
            "--joint-sigma 0" if joint_sigma != "fit" else "fit.yaml records none (a "
            "result of earlier versions) and no dataset gives one; give --joint-sigma to "
            "add it"))
    table = predict_configurations(model, q, tracker=tracker, markers=markers,
                                   variance_factor=factor, joint_sigma=sigmas, ids=ids)
    rev = sigmas[arm.revolute_mask]
    if rev.size and rev.max() > 0:
        a, unit = arm.units.angle_scale, arm.units.angle
        notes.append(f"sigma includes the revolute joints' reading noise {rev.max() / a:.4g} "
                     f"{unit}, {source}" + ("" if factor == 1.0 else
                                          f" ({factor * rev.max() / a:.4g} {unit} once "
                                          f"scaled by {factor:.3g})")
                     + ": the arm's actual angles about its readings; sigma_calibration is "
                       "the calibration's part alone")
    ranges = model.fit.get("joint_ranges")
    if ranges:
        si = ranges_in_units(ranges, arm, arm.units, to_si=True)
        per_pose = np.array(outside_ranges(si, arm.joint_names, np.atleast_2d(q)), dtype=object)
        table["outside_range"] = per_pose[table["row"].to_numpy()]
    table = table.drop(columns="row")
    return Forecast(result=path, table=table, uncertainty=uncertainty, factor=factor,
                    notes=notes, arm=arm)


def predict_at(result_path, configurations, *, uncertainty: str = "scaled",
               tracker: str | None = None, markers=None, joint_sigma="fit") -> Forecast:
    """``probcal predict``: :func:`predict_result` at ``configurations``, a dataset folder
    (its poses' readings and ids; its sensors.yaml joint noise when the fit records none)
    or a configurations CSV (read in the result's units; a note when it looks like
    radians). ``joint_sigma``: 'fit', a value in rad, or a text such as ``0.5mrad`` (a
    bare number in the result's angle unit; 0 for none)."""
    from probcal.choices import parse_joint_sigma
    from probcal.dataset import load, load_arm
    from probcal.design import dataset_postures, read_postures, unit_hint
    from probcal.errors import ArgumentError, DatasetError

    path = Path(result_path)
    if not (path / "arm.yaml").is_file():
        raise DatasetError(path, "is a file: give a result folder" if path.is_file() else
                           "result folder does not exist" if not path.is_dir() else
                           "has no arm.yaml: not a probcal result folder")
    arm = load_arm(path / "arm.yaml")
    if isinstance(joint_sigma, str) and joint_sigma != "fit":
        joint_sigma = parse_joint_sigma(joint_sigma, arm.units, allow_zero=True)
        if joint_sigma == "auto":
            raise ArgumentError(None, "--joint-sigma: give a value, 0 or fit (auto chooses "
                                      "one when calibrating)")
    if Path(configurations).is_dir():
        ds = load(configurations)
        (q, _, ids), sensors = dataset_postures(ds, arm), ds.sensors
    else:
        (q, _, ids), sensors = read_postures(configurations, arm), None
    forecast = predict_result(path, q, uncertainty=uncertainty, tracker=tracker,
                              markers=markers, ids=ids, joint_sigma=joint_sigma,
                              sensors=sensors)
    hint = None if sensors is not None else unit_hint(q, arm, configurations)
    if hint:
        forecast.notes.insert(0, hint)
    return forecast
