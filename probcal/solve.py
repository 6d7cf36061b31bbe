"""Identify, optimize, and report: from measurements and initial values to a Result.

Steps: build the graph with every DH parameter free -> linearize at the initial values ->
find the identifiable parameters (:mod:`probcal.identifiability`) -> rebuild with the held
ones fixed at nominal -> GTSAM Levenberg-Marquardt -> Marginals for the covariance of every
estimated parameter. Held parameters keep their nominal value and get no standard
deviation. Everything here is SI; :mod:`probcal.results` converts to the dataset's units.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
import pandas as pd
import scipy.linalg
from scipy.special import chdtrc

from probcal.errors import CalibrationError
from probcal.graph import InitialValues, Measurements, Problem, build
from probcal.identifiability import Identifiability, find_identifiable
from probcal.model.arm import Arm
from probcal.spatial import matrix_to_rpy

POSE_FIELDS = ("x", "y", "z", "roll", "pitch", "yaw")
LOOSE_TIES = 1e3      # CPA axis ties this many times looser for the first, continuation solve
ROBUST_LAMBDA_MAX = 1e12  # LM damping bound with a robust kernel (GTSAM default 1e5)


@dataclass
class Result:
    """A calibrated model with its uncertainty (SI inside; see probcal.results to write)."""

    arm: Arm                         # calibrated (held parameters at nominal)
    nominal_arm: Arm
    trackers: dict                   # name -> base2tracker 4x4
    markers: dict                    # name -> marker2last 4x4
    marker_is_pose: dict             # name -> bool (orientation estimated)
    sensor2base: np.ndarray | None
    parameters: pd.DataFrame         # name, kind, nominal, estimate, std, identifiable (SI)
    covariance: pd.DataFrame         # estimated parameters only (SI)
    residuals: pd.DataFrame          # method, batch, measurement, component, whitened
    fit: dict                        # chi-square test, iterations, timings, per method
    identifiability: Identifiability
    methods: list = field(default_factory=list)
    torque_offset: np.ndarray | None = None
    prior_dominated: dict = field(default_factory=dict)
    # every estimated parameter's covariance, those that absorb a held one included
    # (``covariance`` leaves them out); for propagating the uncertainty to predictions
    covariance_all: pd.DataFrame | None = None
    # the optimizer's solution, every variable (to start a solve of the same graph from)
    values: gtsam.Values | None = None
    # the joint deflection model with its estimated parameters (probcal.model.deflection)
    deflection: object = None


def identify(meas: Measurements, init: InitialValues, *, tol: float = 1e-7, robust=None,
             robust_k=None, dh_prior_sigma=None, hold=None, file=None) -> Identifiability:
    """Which DH parameters these measurements determine, judged at the initial values
    (the graph with every parameter free, linearized; see probcal.identifiability).

    ``hold``: optional (4n,) bool mask of DH parameters held at their initial values by
    request (a smaller model); they are not analysed and never estimated. Sensor frames
    (and other nuisance variables) the data cannot determine are a CalibrationError
    naming ``file``: LM could not move from the start.
    """
    arm = init.arm
    # the JMM trials' true wrenches are pinned by their priors and do not change which DH
    # parameters are determined: judge with them folded into the noise (a smaller system)
    full = build(replace(_still_joints_still(meas), latent_wrenches=False), init,
                 np.ones(arm.n_params, dtype=bool), robust=robust, robust_k=robust_k,
                 dh_prior_sigma=dh_prior_sigma)
    A_nui, A_dh = linear_blocks(full)
    dh_columns = np.concatenate([full.layout.free_columns(j) for j, k in enumerate(full.dh_keys)
                                 if k is not None] or [np.zeros(0, dtype=int)])
    if hold is not None:
        keep = ~np.asarray(hold, dtype=bool)[dh_columns]
        A_dh, dh_columns = A_dh[:, keep], dh_columns[keep]
    # the deflection terms are nuisance columns (visited first) reported as parameters:
    # checked for absorbing held DH ones, by name
    terms, start = {}, 0
    for key, label, _ in full.nuisance_keys:
        if label == "deflection":
            names = [n for n, f in zip(meas.deflection.names(arm), meas.deflection.free) if f]
            terms = {start + i: n for i, n in enumerate(names)}
        start += full.dims[key]
    ident = find_identifiable(A_nui, A_dh, tol=tol, model_columns=list(terms))
    if ident.nuisance_rank < ident.nuisance_dim:
        raise CalibrationError(file, f"the data do not determine the sensor frames: a "
                                     f"direction of them changes no measurement (mostly "
                                     f"{', '.join(_null_direction(full, A_nui))}); the poses "
                                     f"need more varied motion (did a joint never move?)")
    ident.model_aliases = {terms[c]: hs for c, hs in (ident.model_aliases or {}).items()}
    return ident.expand(dh_columns, arm.n_params)


def _reading_unit_hint(meas: Measurements) -> str:
    """'; ... in rad in a deg file?' when the open-loop readings (SI) look like another
    unit than arm.yaml's: every revolute one within +-3.14 deg in a deg arm, or every
    prismatic one within 1 % of its limits' span in a mm arm (m read as mm)."""
    batches = [b for _, _, b, _ in meas.pose_batches]
    if not batches:
        return ""
    arm, Q = meas.arm, np.abs(np.concatenate([b.q for b in batches]))
    rev = Q[:, arm.revolute_mask]
    if arm.units.angle == "deg" and rev.size and 0 < rev.max() <= np.radians(np.pi):
        return ("; every revolute reading lies within +-3.14 deg: readings in rad in a "
                "deg dataset?")
    if arm.units.length == "mm":
        for k, j in enumerate(arm.joints):
            if j.is_prismatic and j.limits is not None and \
                    0 < Q[:, k].max() <= 0.01 * (j.limits[1] - j.limits[0]):
                return (f"; joint {j.name} reads at most {Q[:, k].max() * 1000:.3g} mm, 1 % of "
                        f"its limits' span: readings in m in a mm dataset?")
    return ""


#: a joint whose open-loop readings all lie within this many reading sigmas of each other
#: did not move: its reading noise is no excitation
STILL_SIGMAS = 10.0
#: ... and within this (rad or m) whatever the sigma: a large trial sigma (--joint-sigma
#: auto tries up to 5 mrad) must not call a joint that moved 2.9 deg still
STILL_CAP = 1e-3


def still_tolerance(sigma):
    """The span (rad or m, like ``sigma``) within which a joint's readings count as still:
    :data:`STILL_SIGMAS` reading sigmas, at most :data:`STILL_CAP`."""
    return np.minimum(STILL_SIGMAS * np.asarray(sigma, dtype=float), STILL_CAP)


def still_joints(meas: Measurements) -> np.ndarray:
    """(n,) bool: the joints whose open-loop readings all lie within :data:`STILL_SIGMAS`
    reading sigmas (and :data:`STILL_CAP`) of each other (did not move; all False without
    poses)."""
    batches = [b for _, _, b, _ in meas.pose_batches]
    if not batches:
        return np.zeros(meas.arm.n, dtype=bool)
    Q = np.concatenate([b.q for b in batches])
    sigma = np.max([b.joint_sigma for b in batches], axis=0)
    return np.ptp(Q, axis=0) <= still_tolerance(sigma)


def _still_joints_still(meas: Measurements) -> Measurements:
    """``meas`` with the open-loop readings of every joint that did not move (all its
    readings within :data:`STILL_SIGMAS` sigmas) set to their mean. Judged on the noisy
    readings, such a joint's axis seemed excited by noise alone: its link parameters and
    the sensor frames came out "determined" with standard deviations of metres and tens of
    degrees (j1 never moving: j1.a 0.58 m, tracker yaw 64 deg)."""
    batches = [b for _, _, b, _ in meas.pose_batches]
    if not batches:
        return meas
    Q = np.concatenate([b.q for b in batches])
    still = still_joints(meas)
    if not still.any():
        return meas
    mean = Q.mean(axis=0)

    def steady(b):
        q = b.q.copy()
        q[:, still] = mean[still]
        return replace(b, q=q)
    return replace(meas, pose_batches=[(t, m, steady(b), ids)
                                       for t, m, b, ids in meas.pose_batches])


def _null_direction(problem: Problem, A_nuisance: np.ndarray) -> list[str]:
    """The three nuisance columns (by name) that weigh most in the direction of the
    column-scaled ``A_nuisance`` that it maps nearest to zero."""
    scale = np.linalg.norm(A_nuisance, axis=0)
    scale[scale == 0] = 1.0
    v = np.linalg.svd(A_nuisance / scale, full_matrices=False)[2][-1]
    names = np.array(_column_names(problem, [k for k, _, _ in problem.nuisance_keys]))
    return list(names[np.argsort(-np.abs(v))[:3]])


def marginal_covariance(problem: Problem, values, keys: list, file=None) -> np.ndarray:
    """Joint marginal covariance (tangent space) of ``keys``: GTSAM's Marginals, or, when
    its Cholesky finds the system too poorly conditioned, a dense QR of the whitened
    Jacobian (every variable, then the block of ``keys``). A direction that is truly
    undetermined is a CalibrationError."""
    kv = gtsam.KeyVector()
    for k in keys:
        kv.append(k)
    try:
        return gtsam.Marginals(problem.graph, values).jointMarginalCovariance(kv).fullMatrix()
    except RuntimeError:
        pass
    ordering = gtsam.Ordering()
    all_keys = list(keys) + [k for k in problem.dims if k not in set(keys)]
    for k in all_keys:
        ordering.push_back(k)
    A, _ = problem.graph.linearize(values).jacobian(ordering)
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    R = np.linalg.qr(A / scale, mode="r")
    d = np.abs(np.diag(R))
    if A.shape[0] < A.shape[1] or d.min(initial=1.0) < 1e-10 * d.max(initial=1.0):
        V = np.linalg.svd(R, full_matrices=True)[2]          # A's: R is its QR factor
        names = np.array(_column_names(problem, all_keys))[np.argsort(-np.abs(V[-1]))[:3]]
        raise CalibrationError(file, f"the covariance cannot be computed: the data leave a "
                                     f"direction of the frames or parameters undetermined "
                                     f"(mostly {', '.join(names)})")
    Rinv = np.linalg.inv(R)
    cov = (Rinv @ Rinv.T) / np.outer(scale, scale)
    m = sum(problem.dims[k] for k in keys)
    return cov[:m, :m]


def _column_names(problem: Problem, keys) -> list[str]:
    """A name per tangent column of ``keys`` (in order): DH parameters by name, a pose's
    six components as rot x..z, trans x..z (GTSAM's Pose3 tangent), others by index."""
    arm = problem.layout.arm
    labels = {k: (label, kind) for k, label, kind in problem.nuisance_keys}
    out = []
    for k in keys:
        if k in problem.dh_keys:
            out += [arm.param_names[c]
                    for c in problem.layout.free_columns(problem.dh_keys.index(k))]
            continue
        label, kind = labels.get(k, (str(k), "vector"))
        parts = {"pose3": ("rx", "ry", "rz", "tx", "ty", "tz"), "point3": ("x", "y", "z")}
        out += [f"{label}.{c}" for c in parts.get(kind, range(problem.dims[k]))]
    return out


def linear_blocks(problem: Problem):
    """Dense whitened Jacobian at problem.values split into nuisance and DH columns."""
    lin = problem.graph.linearize(problem.values)
    order_keys = [k for k, _, _ in problem.nuisance_keys] + [k for k in problem.dh_keys if k is not None]
    ordering = gtsam.Ordering()
    for k in order_keys:
        ordering.push_back(k)
    A, _ = lin.jacobian(ordering)
    n_nui = sum(problem.dims[k] for k, _, _ in problem.nuisance_keys)
    return A[:, :n_nui], A[:, n_nui:]


def _angles_near(arm: Arm, nominal: Arm) -> Arm:
    """``arm`` with every angle parameter (theta_offset of a revolute joint, alpha, beta)
    within half a turn of its nominal: the same kinematics, as a reader expects it (a
    weakly determined direction can drift by whole turns in LM)."""
    from probcal.analysis.consistency import wrap_angle
    p, p0 = arm.params, nominal.params
    angle = np.array([k == "angle" for k in arm.param_kinds])
    p[angle] = p0[angle] + wrap_angle(p[angle] - p0[angle])
    return arm.with_params(p)


def pose_param_jacobian(T: np.ndarray) -> np.ndarray:
    """d(x, y, z, roll, pitch, yaw) / d(xi) for T Exp(xi), xi = [omega, v] (6 x 6)."""
    P = gtsam.Pose3(T)

    def f(xi):
        M = P.retract(xi).matrix()
        return np.r_[M[:3, 3], matrix_to_rpy(M[:3, :3])]

    J = np.empty((6, 6))
    e = 1e-7
    for k in range(6):
        d = np.zeros(6)
        d[k] = e
        diff = f(d) - f(-d)
        diff[3:] = (diff[3:] + np.pi) % (2 * np.pi) - np.pi
        J[:, k] = diff / (2 * e)
    return J


def solve(meas: Measurements, init: InitialValues, *, nominal_frames=None, robust=None,
          robust_k=None, dh_prior_sigma=None, max_iterations: int = 100, tol: float = 1e-7,
          file: str | None = None, hold=None, start_values: gtsam.Values | None = None
          ) -> Result:
    """Calibrate: identifiability, LM, marginals. ``nominal_frames`` (trackers, markers,
    sensor2base) only supplies the 'nominal' column of nuisance parameters. ``hold``:
    optional (4n,) bool mask of DH parameters kept at their initial values (see identify).
    ``start_values``: a previous solution of the same graph (``Result.values``, e.g. with
    other noise) to start LM from; identifiability and the 'before' statistics are still
    those at ``init``. Ignored unless it holds exactly the variables of this graph."""
    t0 = time.perf_counter()
    arm = init.arm
    ident = identify(meas, init, tol=tol, robust=robust, robust_k=robust_k,
                     dh_prior_sigma=dh_prior_sigma, hold=hold, file=file)
    t_ident = time.perf_counter()
    problem = build(meas, init, ident.free, robust=robust, robust_k=robust_k,
                    dh_prior_sigma=dh_prior_sigma)
    chi2_before = chi2_per_method(problem, problem.values)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    if robust is not None:
        # the robust residual s(e) r has the cost's exact Jacobian (RobustRows), whose
        # Gauss-Newton model overshoots where rho is far from quadratic (Cauchy outliers):
        # LM then needs more damping than GTSAM's default bound of 1e5 allows, or it stops
        # at its start
        params.setlambdaUpperBound(ROBUST_LAMBDA_MAX)
    start = problem.values
    iterations = 0
    if start_values is not None and set(start_values.keys()) == set(start.keys()):
        start = start_values                          # the same graph's solution: no continuation
    elif meas.sweeps:
        # Continuation: the axis ties are near-constraints, and from initial values that
        # miss them by millimetres LM can stall on the first step. Solve with ties as
        # loose as the points first, then tighten them from there.
        loose = replace(meas, axis_sigma_direction=meas.axis_sigma_direction * LOOSE_TIES,
                        axis_sigma_position=meas.axis_sigma_position * LOOSE_TIES)
        loose_problem = build(loose, init, ident.free, robust=robust, robust_k=robust_k,
                              dh_prior_sigma=dh_prior_sigma)
        first = gtsam.LevenbergMarquardtOptimizer(loose_problem.graph, start, params)
        start = first.optimize()
        iterations += first.iterations()
    optimizer = gtsam.LevenbergMarquardtOptimizer(problem.graph, start, params)
    values = optimizer.optimize()
    iterations += optimizer.iterations()
    t_opt = time.perf_counter()
    rows = sum(_rows_per_method(problem).values())
    if optimizer.error() * 2.0 > 1e4 * max(rows, 1) and iterations == 0:
        raise CalibrationError(file, f"the optimizer could not improve on the initial values "
                                     f"(whitened residual RMS {np.sqrt(2 * optimizer.error() / rows):.3g}); "
                                     f"check the nominal model, units and sensors.yaml"
                                     f"{_reading_unit_hint(meas)}")
    est_keys = [k for k in problem.dh_keys if k is not None] + \
               [k for k, label, _ in problem.nuisance_keys
                if label.startswith(("tracker.", "marker.")) or label in ("ft_sensor",
                                                                          "deflection")]
    cov_tangent = marginal_covariance(problem, values, est_keys, file)
    t_cov = time.perf_counter()

    # --- map tangent covariance to named parameters ------------------------------------
    free_vals = [values.atVector(k) if k is not None else None for k in problem.dh_keys]
    cal_arm = _angles_near(arm.with_params(problem.layout.full_params(free_vals)), meas.arm)
    nominal_params, cal_params = meas.arm.params, cal_arm.params
    names, kinds, nominal, estimate, blocks = [], [], [], [], []
    nominal_frames = nominal_frames or {}
    trackers, markers, marker_is_pose = {}, {}, {}
    sensor2base = deflection = None
    for k in est_keys:
        label = next((lab for kk, lab, _ in problem.nuisance_keys if kk == k), None)
        if label is None:                                       # a DH key
            j = problem.dh_keys.index(k)
            cols = problem.layout.free_columns(j)
            for c in cols:
                names.append(arm.param_names[c])
                kinds.append(arm.param_kinds[c])
                nominal.append(nominal_params[c])
                estimate.append(cal_params[c])
            blocks.append(np.eye(len(cols)))
            continue
        kind = next(kd for kk, _, kd in problem.nuisance_keys if kk == k)
        if label == "deflection":
            model = meas.deflection
            full = model.values.copy()
            full[model.free] = values.atVector(k)
            deflection = model.with_values(full)
            for name, knd, v, f in zip(model.names(arm), model.kinds() * len(model.joints),
                                       deflection.values, model.free):
                if f:
                    names.append(name)
                    kinds.append(knd)
                    nominal.append(0.0)
                    estimate.append(float(v))
            blocks.append(np.eye(int(model.free.sum())))
            continue
        if kind == "pose3":
            T = values.atPose3(k).matrix()
            est = np.r_[T[:3, 3], matrix_to_rpy(T[:3, :3])]
            blocks.append(pose_param_jacobian(T))
            fields = POSE_FIELDS
        else:
            p = values.atPoint3(k)
            T = np.eye(4)
            T[:3, 3] = p
            est = np.asarray(p, dtype=float)
            blocks.append(np.eye(3))
            fields = POSE_FIELDS[:3]
        Tn = _nominal_frame(nominal_frames, label)
        nom = np.r_[Tn[:3, 3], matrix_to_rpy(Tn[:3, :3])][:len(fields)]
        for f, vn, ve in zip(fields, nom, est):
            names.append(f"{label}.{f}")
            kinds.append("length" if f in ("x", "y", "z") else "angle")
            nominal.append(vn)
            estimate.append(ve)
        if label.startswith("tracker."):
            trackers[label[len("tracker."):]] = T
        elif label.startswith("marker."):
            markers[label[len("marker."):]] = T
            marker_is_pose[label[len("marker."):]] = kind == "pose3"
        else:
            sensor2base = T
    from scipy.linalg import block_diag
    M = block_diag(*blocks)
    cov = M @ cov_tangent @ M.T
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    rows = pd.DataFrame({"name": names, "kind": kinds, "nominal": nominal,
                         "estimate": estimate, "std": std, "identifiable": True})
    held = [(i, n) for i, n in enumerate(arm.param_names) if not ident.free[i]]
    held_rows = pd.DataFrame({"name": [n for _, n in held],
                              "kind": [arm.param_kinds[i] for i, _ in held],
                              "nominal": [nominal_params[i] for i, _ in held],
                              "estimate": [cal_params[i] for i, _ in held],
                              "std": np.nan, "identifiable": False})
    order = {n: i for i, n in enumerate(arm.param_names)}
    dh_part = pd.concat([rows[rows.name.isin(order)], held_rows], ignore_index=True)
    dh_part = dh_part.iloc[np.argsort([order[n] for n in dh_part.name], kind="stable")]
    parameters = pd.concat([dh_part, rows[~rows.name.isin(order)]], ignore_index=True)
    model = meas.deflection if meas.pose_batches else None
    if model is not None and not model.free.all():
        # terms the poses cannot determine: held at 0, reported as such
        if deflection is None:
            deflection = model
        held_names = [n for n, f in zip(model.names(arm), model.free) if not f]
        kinds_all = dict(zip(model.names(arm), model.kinds() * len(model.joints)))
        parameters = pd.concat([parameters, pd.DataFrame({
            "name": held_names, "kind": [kinds_all[n] for n in held_names], "nominal": 0.0,
            "estimate": 0.0, "std": np.nan, "identifiable": False})], ignore_index=True)
        # DH, then the deflection terms in the model's order, then the frames
        place = {n: i for i, n in enumerate(model.names(arm))}
        key = [(0, i) if n in order else (1, place[n]) if n in place else (2, i)
               for i, n in enumerate(parameters["name"])]
        parameters = parameters.iloc[sorted(range(len(key)), key=key.__getitem__)]
        parameters = parameters.reset_index(drop=True)
    covariance = pd.DataFrame(cov, index=names, columns=names)
    covariance_all = covariance.copy()
    aliased = [arm.param_names[k] for k in (ident.aliases or {})] + \
        list(ident.model_aliases or {})
    if aliased:
        mask = parameters["name"].isin(aliased)
        parameters.loc[mask, "identifiable"] = False
        parameters.loc[mask, "std"] = np.nan
        covariance = covariance.drop(index=aliased, columns=aliased)

    prior_dominated = {}
    if dh_prior_sigma is not None:
        for i, n in enumerate(arm.param_names):
            if ident.free[i] and n in covariance.index:
                prior_dominated[n] = bool(covariance.loc[n, n] > 0.5 * dh_prior_sigma[i] ** 2)

    chi2_after, residuals = residual_table(problem, values)
    # degrees of freedom: every residual row (measurements, the measured wrenches of JMM's
    # true ones among them; joint-reading priors, the effective gauge rows, DH priors)
    # minus every estimated tangent dimension, the profiled latents' included
    m = len(residuals)
    reading_prior_rows = sum(problem.dims[k] for k, label, _ in problem.nuisance_keys
                             if label.endswith(".q"))
    gauge_rows = sum(2 if meas.arm.joints[j].is_prismatic else 1 for _, _, j, _, _ in meas.sweeps)
    # JMM, n < 6: the preload's range part trades with the trials' lam (held by its prior)
    gauge_rows += sum(meas.arm.n for _, label, _ in problem.nuisance_keys
                      if label == "wrenches.preload")
    dh_prior_rows = int(ident.free.sum()) if dh_prior_sigma is not None else 0
    # latents solved inside their factor (JMM lam, variable projection) are estimated too
    profiled = sum(info.latent * len(info.ids) for info in problem.factors if info.profiled)
    dof = (m + reading_prior_rows + gauge_rows + dh_prior_rows - sum(problem.dims.values())
           - profiled)
    chi2_total = float(optimizer.error() * 2.0)
    t_red = time.perf_counter()
    dof_pm = _dof_per_method(problem, dof)
    # one method: the fit's dof; fused: each method's redundancy (its share of the dof)
    redundancy = {m: float(dof) for m in dof_pm} if len(dof_pm) == 1 else \
        redundancy_per_method(problem, values)
    t_red = time.perf_counter() - t_red
    rms_before = position_rms(meas, init.arm, init.trackers, init.markers,
                              deflection=meas.deflection)
    rms_after = position_rms(meas, cal_arm, trackers, markers, deflection=deflection)
    fit = {
        "chi2": chi2_total,
        "dof": int(dof),
        "p_value": float(chdtrc(dof, chi2_total)) if dof > 0 else float("nan"),
        "chi2_measurements_before": chi2_before,
        "chi2_measurements_after": chi2_after,
        "rows_per_method": _rows_per_method(problem),
        "dof_per_method": dof_pm,
        "redundancy_per_method": redundancy,
        "position_rms_before": rms_before,
        "position_rms_after": rms_after,
        "iterations": int(iterations),
        # LM ran out of iterations: the estimate may not be the minimum
        "iteration_limit": bool(optimizer.iterations() >= max_iterations),
        "robust": robust,
        "robust_k": robust_k,
        "combined": aliased,
        "singular_values": [float(v) for v in ident.singular_values],
        "n_measurement_rows": m,
        "n_estimated": int(len(names)),
        "n_held": int((~ident.free).sum()),
        "held": {**ident.reasons(arm.param_names),
                 **(meas.deflection.held if meas.deflection is not None else {}),
                 **ident.model_reasons(arm.param_names)},
        "seconds": {"identifiability": t_ident - t0, "optimize": t_opt - t_ident,
                    "covariance": t_cov - t_opt, "redundancy": t_red,
                    "total": time.perf_counter() - t0},
    }
    torque_offset = None
    for k, label, _ in problem.nuisance_keys:
        if label == "torque_offset":
            torque_offset = values.atVector(k)
    return Result(arm=cal_arm, nominal_arm=meas.arm, trackers=trackers, markers=markers,
                  marker_is_pose=marker_is_pose, sensor2base=sensor2base,
                  parameters=parameters, covariance=covariance, residuals=residuals, fit=fit,
                  identifiability=ident, methods=meas.methods, torque_offset=torque_offset,
                  prior_dominated=prior_dominated, covariance_all=covariance_all,
                  values=values, deflection=deflection)


def position_rms(meas: Measurements, arm: Arm, trackers: dict, markers: dict,
                 deflection=None) -> dict:
    """RMS marker position error (m) per method: open loop against the poses; CPA against
    nothing (its circles are free), so only open-loop batches are scored here.
    ``deflection``: the joint deflection model to apply to the readings, if any."""
    from probcal.model.kinematics import forward
    if not meas.pose_batches:
        return {}
    # one forward pass over every batch's readings (each marker's batch repeats the poses'
    # readings: a call per batch was most of this function's time), then each batch's part
    q = np.concatenate([batch.q for _, _, batch, _ in meas.pose_batches])
    F = forward(arm, q if deflection is None else deflection.link_angles(arm, q))
    err2, count = 0.0, 0
    for tracker, marker, batch, _ in meas.pose_batches:
        T = trackers[tracker] @ F[count:count + len(batch.q)] @ markers[marker]
        err2 += float(np.sum((T[:, :3, 3] - batch.xyz) ** 2))
        count += len(batch.xyz)
    return {"open-loop": float(np.sqrt(err2 / count))}


def _dof_per_method(problem: Problem, total_dof: int | None = None) -> dict:
    """The chi-square each method's residuals should show. One method: the fit's degrees of
    freedom ``total_dof`` (its rows less every estimated dimension). Fused: each method's
    rows less the dimensions of its measurements' own latent variables (JMM's true wrenches
    and, n < 6, a trial's lam); the shared parameters are not shared out, so each is an
    upper bound by at most their number (small against the rows of a fused fit)."""
    dof: dict = {}
    for info in problem.factors:
        dim = int(problem.graph.at(info.index).dim())
        dof[info.method] = dof.get(info.method, 0) + dim - info.latent * (dim // info.per_measurement)
    if len(dof) == 1 and total_dof is not None:
        return {m: int(total_dof) for m in dof}
    return dict(sorted(dof.items()))


def redundancy_per_method(problem: Problem, values) -> dict:
    """Each method's redundancy (Foerstner): its rows less the dimensions its measurements
    take of the estimate, ``r_m = rows_m - latent_m - trace(Sigma Lambda_m)``.

    Linearized at ``values``. A key that only one group of factors touches (a group: a
    method's measurement factors, or every other factor - joint-reading, gauge and DH
    priors - as one) is that group's own latent: it is eliminated from the group's factors
    (GTSAM partial elimination; it takes ``dim`` of the group's rows), and the group's
    Schur complement ``Lambda_m`` over the keys shared with other groups is weighed by their
    joint marginal covariance ``Sigma`` (the inverse of the groups' summed Schur
    complements, i.e. the full problem's marginal over those keys). Latents profiled inside a factor (JMM) are already
    eliminated there (its Gauss-Newton matrix is the Schur complement) and take their
    ``latent`` dims. Memory and time linear in the measurements: the shared keys are the
    DH parameters, frames and per-sweep or per-sensor variables, never per pose or trial.

    The redundancies of all groups sum to (all rows) - (every estimated dimension); the
    fit's dof counts the gauge priors' loose rows (sigma 1e4 on a circle frame's
    determined directions, the JMM preload's data-held part) as no rows, so it is that sum
    less those rows, up to the little information they carry."""
    lin = problem.graph.linearize(values)
    group_of = {info.index: info.method for info in problem.factors}
    rows = _rows_per_method(problem)            # the 'prior' group's rows added below
    profiled: dict = {}
    for info in problem.factors:
        if info.profiled:
            profiled[info.method] = profiled.get(info.method, 0) + info.latent * len(info.ids)
    members: dict = {}
    touching: dict = {}
    for i in range(lin.size()):
        f = lin.at(i)
        if f is None:
            continue
        g = group_of.get(i, "prior")
        members.setdefault(g, []).append(i)
        if g == "prior":
            rows["prior"] = rows.get("prior", 0) + int(problem.graph.at(i).dim())
        for k in f.keys():
            touching.setdefault(k, set()).add(g)
    own = {g: [k for k, gs in touching.items() if gs == {g}] for g in members}
    shared = [k for k in problem.dims if len(touching.get(k, ())) > 1]
    pos, start = {}, 0
    for k in shared:
        pos[k] = start
        start += problem.dims[k]
    schur, removed = {}, {}
    for g, idx in members.items():
        sub = gtsam.GaussianFactorGraph()
        for i in idx:
            sub.push_back(lin.at(i))
        removed[g] = sum(problem.dims[k] for k in own[g])
        if own[g]:
            ordering = gtsam.Ordering()
            for k in own[g]:
                ordering.push_back(k)
            _, sub = sub.eliminatePartialSequential(ordering)
        keys = [k for k in shared if k in set(sub.keys())]
        if keys:
            ordering = gtsam.Ordering()
            for k in keys:
                ordering.push_back(k)
            cols = np.concatenate([np.arange(pos[k], pos[k] + problem.dims[k]) for k in keys])
            schur[g] = (cols, sub.hessian(ordering)[0])
    # the shared keys' marginal covariance: the inverse of the groups' summed Schur
    # complements (every latent eliminated), Jacobi-scaled; GTSAM's Marginals (or the dense
    # fallback) when that is not positive definite
    info_sum = np.zeros((start, start))
    for cols, Lam in schur.values():
        info_sum[np.ix_(cols, cols)] += Lam
    Sigma = _inverse_information(info_sum, problem, values, shared)
    out = {}
    for g in members:
        cols, Lam = schur.get(g, (np.zeros(0, dtype=int), np.zeros((0, 0))))
        trace = float(np.sum(Sigma[np.ix_(cols, cols)] * Lam))
        out[g] = rows.get(g, 0) - profiled.get(g, 0) - removed[g] - trace
    out.pop("prior", None)                      # the priors' share is not a method's
    return dict(sorted(out.items()))


def _inverse_information(info: np.ndarray, problem: Problem, values, keys: list) -> np.ndarray:
    """The inverse of the information ``info`` of ``keys`` (their marginal covariance),
    Jacobi-scaled Cholesky; GTSAM's Marginals (or the dense fallback) when it is not
    positive definite."""
    n = len(info)
    if n == 0:
        return np.zeros((0, 0))
    d = np.sqrt(np.clip(np.diag(info), 0.0, None))
    if np.all(d > 0) and np.all(np.isfinite(info)):
        try:
            L = np.linalg.cholesky(info / np.outer(d, d))
            Linv = scipy.linalg.solve_triangular(L, np.eye(n), lower=True)
            return (Linv.T @ Linv) / np.outer(d, d)
        except np.linalg.LinAlgError:
            pass
    return marginal_covariance(problem, values, keys)


def _rows_per_method(problem: Problem) -> dict:
    """Rows of the residual table per method (each factor's dimension), sorted by method."""
    rows: dict = {}
    for info in problem.factors:
        rows[info.method] = rows.get(info.method, 0) + int(problem.graph.at(info.index).dim())
    return dict(sorted(rows.items()))


def _nominal_frame(nominal_frames: dict, label: str) -> np.ndarray:
    if label.startswith("tracker."):
        T = nominal_frames.get("trackers", {}).get(label[len("tracker."):])
    elif label.startswith("marker."):
        T = nominal_frames.get("markers", {}).get(label[len("marker."):])
    else:
        T = nominal_frames.get("ft_sensor")
    return np.eye(4) if T is None else np.asarray(T, dtype=float)


def chi2_per_method(problem: Problem, values) -> dict:
    """Sum of squared whitened residuals of every measurement factor, per method (as
    :func:`residual_table`, without the table)."""
    chi2: dict = {}
    for info in problem.factors:
        r = np.asarray(problem.graph.at(info.index).whitenedError(values))
        chi2[info.method] = chi2.get(info.method, 0.0) + float(r @ r)
    return chi2


def residual_table(problem: Problem, values) -> tuple[dict, pd.DataFrame]:
    """Whitened residuals of every measurement factor, and chi-square per method."""
    frames = []
    chi2: dict = {}
    for info in problem.factors:
        r = np.asarray(problem.graph.at(info.index).whitenedError(values))
        k = info.per_measurement
        R = r.reshape(-1, k)
        chi2[info.method] = chi2.get(info.method, 0.0) + float(r @ r)
        ids = info.ids if len(info.ids) == len(R) else list(range(len(R)))
        frames.append(pd.DataFrame({
            "method": info.method, "batch": info.label, "kind": info.kind,
            "measurement": np.repeat(np.asarray(ids, dtype=object), k),
            "component": np.tile(np.arange(k), len(R)),
            "whitened": r}))
    table = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(
        columns=["method", "batch", "kind", "measurement", "component", "whitened"])
    return chi2, table
