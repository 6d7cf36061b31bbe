"""Calibrate a dataset: any set of methods, fused in one factor graph.

``calibrate(dataset)`` uses every method present in the dataset; ``methods`` picks some.
The result is in SI; :func:`probcal.results.write_result` writes it in the dataset's units.

A DH singularity that no parametrization in the model avoids: a prismatic joint j whose
next axis is (nominally) parallel to it, ``alpha_j = 0``. Hayati links (``beta``) are
revolute only, so the tilt between the two axes has one DH parameter, ``alpha_j``; its
direction is ``theta_offset`` of joint j+1 (with the tracker's yaw when j is the first
joint), which at zero tilt does nothing and is held. Example (TIAGo): the torso lift and
``arm_1_joint``. So after solving, identifiability is judged again at the estimate for
these direction parameters (:data:`REIDENTIFY_TOL`); once ``alpha_j`` is estimated away
from zero the direction is determined, and the problem is solved once more from the
estimate with it free. (Other held parameters stay held: a ``d`` between nearly parallel
revolute axes also becomes weakly determined away from the nominal, but it is the ill-
conditioned direction that Hayati links exist for.)
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from probcal.analysis.ranges import joint_ranges
from probcal.classic.jmm import wrench_directions
from probcal.dataset import Dataset, as_dataset
from probcal.errors import CalibrationError
from probcal.graph import InitialValues
from probcal.model.deflection import (DOWN, Deflection, deflection_joints, unit_direction,
                                      with_determined_terms)
from probcal.problem import initial_values, measurements
from probcal.reweight import scale_noise, scales_settled, updated_scales
from probcal.solve import Result, identify, solve

#: share of a held parameter's column-scaled effect left at the estimate to free it there
REIDENTIFY_TOL = 1e-5


def tilt_direction_mask(arm, parallel_tol: float = 2.0 * np.pi / 180) -> np.ndarray:
    """(4n,) bool: ``theta_offset`` of each joint after a plain-DH prismatic joint whose
    ``alpha`` is within ``parallel_tol`` of 0 or pi (module docstring)."""
    mask = np.zeros(arm.n_params, dtype=bool)
    for j in range(arm.n - 1):
        joint = arm.joints[j]
        a = abs(np.arctan2(np.sin(joint.alpha), np.cos(joint.alpha)))
        if joint.is_prismatic and not joint.is_hayati and min(a, np.pi - a) < parallel_tol:
            mask[4 * (j + 1)] = True
    return mask


def prior_vector(arm, dh_prior_sigma) -> np.ndarray | None:
    """(4n,) prior sigmas from a (length, angle) pair or a (4n,) array (SI)."""
    if dh_prior_sigma is None:
        return None
    try:
        prior = np.asarray(dh_prior_sigma, dtype=float)
    except (TypeError, ValueError):
        prior = np.array([np.nan])
    if prior.shape == (2,):
        prior = np.array([prior[0] if k == "length" else prior[1] for k in arm.param_kinds])
    if prior.shape != (arm.n_params,) or not np.all(np.isfinite(prior) & (prior > 0)):
        raise CalibrationError(None, f"dh_prior_sigma must be (length, angle) or one sigma per "
                                     f"DH parameter ({arm.n_params}), finite and above 0, got "
                                     f"{dh_prior_sigma!r}")
    return prior


def calibrate(dataset: Dataset, methods=None, *, robust: str | None = None,
              robust_k: float | None = None, dh_prior_sigma=None,
              max_iterations: int = 100, hold=None, reidentify: bool = True,
              start: Result | None = None, reweight: bool = True,
              wrench_span: bool = True, deflection=None, gravity=None) -> Result:
    """Calibrated model, frames and covariance from ``dataset`` (see probcal.solve).

    ``dh_prior_sigma``: optional (length m, angle rad) manufacturing tolerances, a prior
    on every DH parameter centred at nominal (a 2-sequence or a (4n,) array).
    ``hold``: optional (4n,) bool mask of DH parameters kept at nominal (a smaller model,
    see probcal.selection). ``reidentify``: judge the tilt-direction parameters of a
    prismatic joint's parallel neighbour again at the estimate (module docstring); done
    for open-loop data only: from JMM alone the freed direction's linearized covariance
    was measured inconsistent (NEES 62 on 24 dof, simulated TIAGo).
    ``start``: a previous result to start from (its arm and frames; a warm start, as used
    by cross-validation); held parameters stay at nominal. ``reweight``: when several
    methods are fused, scale the stated noise of a method whose residuals are inconsistent
    with it (:mod:`probcal.reweight`); consistent data are never reweighted.
    ``wrench_span``: JMM with fewer than 6 joints, the seed's model of the trial wrenches
    (they span the range of J_F; ``probcal.graph.Measurements.wrench_span``).
    ``deflection``: names of revolute joints whose compliance and backlash under the
    tool's weight are estimated with the open-loop poses (:mod:`probcal.model.deflection`;
    the load point is the centroid of the starting marker offsets), ``gravity`` its
    direction in frame 0 (default -z).
    """
    t0 = time.perf_counter()
    dataset = as_dataset(dataset)
    check_robust(robust, robust_k)
    _check_arguments(dataset, max_iterations, hold, start, gravity)
    meas = measurements(dataset, methods)
    meas.wrench_span, span_note = _wrench_span(meas, wrench_span)
    if start is not None and meas.methods == ["open-loop"]:
        init = _warm(InitialValues(arm=dataset.arm, trackers={}, markers={}), start,
                     dataset.arm, hold)
        if not all(t in init.trackers for t, _, _, _ in meas.pose_batches) or \
                not all(m in init.markers for _, m, _, _ in meas.pose_batches):
            init = _warm(initial_values(dataset, meas), start, dataset.arm, hold)
    else:
        init = _initial_values(dataset, meas)
        if start is not None:
            init = _warm(init, start, dataset.arm, hold)
    prior = prior_vector(dataset.arm, dh_prior_sigma)
    if deflection:
        meas.deflection = _deflection_model(dataset, meas, init, deflection, gravity, start,
                                            _pinned_offsets(dataset.arm, hold, prior))
    kwargs = dict(nominal_frames={"trackers": dataset.frames.trackers,
                                  "markers": dataset.frames.markers,
                                  "ft_sensor": dataset.frames.ft_sensor},
                  robust=robust, robust_k=robust_k, dh_prior_sigma=prior,
                  max_iterations=max_iterations,
                  file=None if dataset.path is None else str(dataset.path))
    t_first = time.perf_counter()
    result = solve(meas, init, hold=hold, **kwargs)
    if reidentify and meas.methods == ["open-loop"]:
        result = _reidentify(meas, init, result, hold, kwargs)
    first = result
    phases = {"first_solve": time.perf_counter() - t_first}
    before = {k: result.fit[k] for k in ("chi2_measurements_before", "position_rms_before")}
    start = (meas, init)
    if meas.deflection is not None:
        meas, init, result = _deflection_at_estimate(meas, init, result, kwargs)
        if "deflection_at_estimate" in result.fit["seconds"]:
            phases["deflection_at_estimate"] = result.fit["seconds"]["deflection_at_estimate"]
    if reweight and len(meas.methods) > 1:
        result = _reweighted(meas, init, result, kwargs)
    if result is not first:                     # later solves: the first one's time too
        result.fit["seconds"].update(phases)
    result.fit.update(before)                   # "before": at the start, whatever followed
    if result.fit.get("noise_scale"):           # and whitened as 'after' is, to compare
        result.fit["chi2_measurements_before_scaled"] = _chi2_at_start(
            *start, result, kwargs)
    result.fit["joint_ranges"] = joint_ranges(dataset, meas.methods)
    # the joint-reading noise the fit whitened with (SI; fit.yaml in the arm's units)
    result.fit["joint_noise"] = {"revolute": float(dataset.sensors.joints["sigma"]),
                                 "prismatic": float(dataset.sensors.joints["prismatic_sigma"])}
    if span_note:
        result.fit["wrench_span"] = span_note
    result.fit["seconds"]["total"] = time.perf_counter() - t0
    return result


def _check_arguments(dataset, max_iterations, hold, start, gravity) -> None:
    """calibrate's other arguments, each a CalibrationError naming it."""
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) \
            or max_iterations < 1:
        raise CalibrationError(None, f"max_iterations must be an integer of at least 1, got "
                                     f"{max_iterations!r}")
    n = dataset.arm.n_params
    if hold is not None and np.shape(hold) != (n,):
        raise CalibrationError(None, f"hold must be a ({n},) mask over the DH parameters, got "
                                     f"shape {np.shape(hold)}")
    if start is not None and not isinstance(start, Result):
        raise CalibrationError(None, f"start must be a probcal.solve.Result (a fit of this "
                                     f"arm), got {type(start).__name__}")
    if gravity is not None:
        try:
            unit_direction(gravity)
        except ValueError as e:
            raise CalibrationError(None, f"{e} (a direction in frame 0)") from None


def _pinned_offsets(arm, hold, prior) -> set:
    """Joints whose ``theta_offset`` is held at nominal or pulled to it by a prior: for
    them the deflection's reference would not be a mere reparametrization (it would move
    what 'nominal' means, from the arm at no deflection to the arm at the mean one)."""
    out = set()
    for j, joint in enumerate(arm.joints):
        k = arm.param_names.index(f"{joint.name}.theta_offset")
        if (hold is not None and hold[k]) or (prior is not None and np.isfinite(prior[k])):
            out.add(j)
    return out


def starting_deflection(dataset, meas, init, joints: tuple, gravity=None, pinned=()):
    """(Deflection of the joint indices ``joints`` with the load at the starting markers'
    centroid and its reference at the open-loop poses' means, except for the ``pinned``
    joints (:func:`_pinned_offsets`), its regressor D over those poses at the starting
    arm); a CalibrationError when the measurements have no open-loop poses."""
    if not meas.pose_batches:
        raise CalibrationError(dataset.path, "--deflection moves the joint angles of the "
                                             "open-loop poses: it needs the open-loop method"
                               + (" (--methods leaves it out)" if dataset.poses is not None
                                  else " (poses.csv)"))
    points = [init.markers[m][:3, 3] for _, m, _, _ in meas.pose_batches]
    model = Deflection(joints=joints, load_point=np.mean(points, axis=0),
                       gravity=DOWN if gravity is None else gravity)
    q = pose_readings(meas)
    model = model.centred(init.arm, q, skip=pinned)
    return model, model.regressor(init.arm, q)


def check_robust(robust, robust_k) -> None:
    """A CalibrationError unless ``robust`` is None or a kernel of
    :data:`probcal.graph.ROBUST_KERNELS` and ``robust_k`` None or a finite number > 0."""
    from probcal.graph import ROBUST_KERNELS
    if robust is not None and robust not in ROBUST_KERNELS:
        raise CalibrationError(None, f"unknown robust kernel {robust!r} (use "
                                     f"{' or '.join(ROBUST_KERNELS)})")
    if robust_k is None:
        return
    if isinstance(robust_k, bool) or not isinstance(robust_k, (int, float, np.number)) or \
            not (np.isfinite(robust_k) and robust_k > 0):
        raise CalibrationError(None, f"robust_k must be a finite number above 0, got "
                                     f"{robust_k!r}")


def pose_readings(meas) -> np.ndarray:
    """(N, n) the joint readings of the open-loop poses, batch after batch (a posture seen
    by several markers once per marker: the deflection's reference weighs each posture
    by its number of rows, as the fit does)."""
    return np.vstack([b.q for _, _, b, _ in meas.pose_batches])


def _deflection_model(dataset, meas, init, joints, gravity, start, pinned=()):
    """The Deflection of ``joints`` (names) at the load point of the starting markers, its
    terms the poses cannot determine held at 0, or a CalibrationError naming a joint none
    of whose terms they determine."""
    file = None if dataset.path is None else dataset.path / "poses.csv"
    idx = deflection_joints(dataset.arm, joints, file=dataset.path)
    model, D = starting_deflection(dataset, meas, init, idx, gravity, pinned)
    model = with_determined_terms(model, init.arm, D, file)
    old = getattr(start, "deflection", None) if start is not None else None
    if old is not None and old.joints == model.joints and \
            np.allclose(old.gravity, model.gravity) and np.array_equal(old.free, model.free) \
            and np.array_equal(old.reference != 0, model.reference != 0):
        return old            # a warm start: the same load point, from its values
    return model


#: m: the deflection's load point is moved to the estimated markers' centroid and the fit
#: repeated until it moves less than this (at most DEFLECTION_ROUNDS more solves)
DEFLECTION_LOAD_TOL = 1e-4
DEFLECTION_ROUNDS = 3


def _deflection_at_estimate(meas, init, result, kwargs):
    """Solve again with the deflection regressor at the estimate: the calibrated arm and
    the load point at the centroid of the estimated markers (the first solve took both at
    the start; evaluation uses the estimate), until the load point settles. The same
    parameters are estimated, and the first solve's identifiability is kept (calibrate
    keeps its 'before' statistics). Returns the measurements and initial values of the
    last solve too."""
    t0 = time.perf_counter()
    first = result
    markers = [m for _, m, _, _ in meas.pose_batches]
    for _ in range(DEFLECTION_ROUNDS):
        load = np.mean([result.markers[m][:3, 3] for m in markers], axis=0)
        model = result.deflection
        if np.linalg.norm(load - model.load_point) < DEFLECTION_LOAD_TOL and result is not first:
            break
        # the reference stays the start's: the estimate's offsets are relative to it
        meas = replace(meas, deflection=replace(model, load_point=load))
        init = replace(init, arm=result.arm, trackers=dict(result.trackers),
                       markers=dict(result.markers))
        result = solve(meas, init, hold=~first.identifiability.free, **kwargs)
    if result is first:
        return meas, init, result
    fit = result.fit
    fit["iterations"] = int(first.fit["iterations"] + fit["iterations"])
    if "reidentified" in first.fit:
        fit["reidentified"] = first.fit["reidentified"]
    _carry_identifiability(result, first, np.zeros(first.identifiability.free.size, bool))
    fit["seconds"]["deflection_at_estimate"] = time.perf_counter() - t0
    return meas, init, result


def _wrench_span(meas, wanted: bool) -> tuple[bool, str | None]:
    """JMM with n < 6: the seed's model that the trial wrenches span only the range of
    J_F holds unless they span more than n directions above their noise, or the caller
    does not want it (``--no-wrench-span``); then it is not assumed, and the returned note
    (fit.yaml ``wrench_span``: what rebuilds the fit, e.g. the report's 'before') says
    why."""
    if meas.wrench is None or meas.arm.n >= 6:
        return wanted, None
    if not wanted:
        return False, ("not assumed (--no-wrench-span): each trial's wrench is only tied to "
                       "its measurement")
    batch = meas.wrench[0]
    spanned = wrench_directions(batch.wrench.T, batch.wrench_sigma)
    if spanned <= meas.arm.n:
        return True, None
    return False, (f"not assumed: the trial wrenches span {spanned} directions above their "
                   f"noise, more than the {meas.arm.n} a {meas.arm.n}-joint arm exerts, so "
                   f"each trial's wrench is only tied to its measurement")


def _initial_values(dataset: Dataset, meas) -> InitialValues:
    """probcal.problem.initial_values, its errors naming the dataset when they name nothing."""
    try:
        return initial_values(dataset, meas)
    except CalibrationError as e:
        if e.file is None and dataset.path is not None:
            raise CalibrationError(dataset.path, f"starting values: {e.message}") from None
        raise


def _chi2_at_start(meas, init, result: Result, kwargs) -> dict:
    """Chi-square per method at the first solve's start, with the fit's final noise (its
    noise_scale): the 'before' that compares with the fit's 'after'."""
    from probcal.graph import build
    from probcal.solve import chi2_per_method
    problem = build(scale_noise(meas, result.fit["noise_scale"]), init,
                    result.identifiability.free, robust=kwargs["robust"],
                    robust_k=kwargs["robust_k"], dh_prior_sigma=kwargs["dh_prior_sigma"])
    return {m: float(v) for m, v in chi2_per_method(problem, problem.values).items()}


def _reweighted(meas, init: InitialValues, result: Result, kwargs,
                rounds: int = 8) -> Result:
    """Fused solve again with each inconsistent method's noise scaled (probcal.reweight),
    the factors re-estimated each round until they settle; every round estimates the
    parameters ``result`` does (the caller's held ones stay held)."""
    total: dict = {}
    done = 0
    t0 = time.perf_counter()
    iterations = result.fit["iterations"]
    for done in range(rounds + 1):
        fit = result.fit
        # each method's redundancy: its rows less its latents and its share of the
        # estimated parameters (probcal.solve.redundancy_per_method)
        new = updated_scales(total, fit["chi2_measurements_after"],
                             fit["redundancy_per_method"])
        if scales_settled(total, new) or done == rounds:
            break
        total = new
        # the same parameters as the solve it starts from: only the noise changes, and an
        # identifiability judged again under other weights could free others (whose start
        # values would not fit: puma560, 1993 profile, deflecting j2 raised a ValueError)
        again = solve(scale_noise(meas, total), init, hold=~result.identifiability.free,
                      start_values=result.values, **kwargs)
        # held by request there: keep the reasons, and the parameters that absorb a held
        # one (puma560 j2.d for j3.d lost 'combined', and one seed of 100 made a Monte
        # Carlo table inconsistent, NEES 866 on 17 dof)
        _carry_identifiability(again, result, np.zeros(meas.arm.n_params, dtype=bool))
        result = again
        iterations += result.fit["iterations"]
    if total:
        result.fit["noise_scale"] = {m: float(k) for m, k in sorted(total.items())}
        result.fit["reweight_rounds"] = int(done)
        result.fit["iterations"] = int(iterations)     # every round's, as the time counts
        result.fit["seconds"]["reweighting"] = time.perf_counter() - t0
    return result


def _warm(init: InitialValues, start: Result, nominal, hold) -> InitialValues:
    arm = start.arm
    if hold is not None:                              # held parameters stay at nominal
        p = arm.params
        p[np.asarray(hold, bool)] = nominal.params[np.asarray(hold, bool)]
        arm = arm.with_params(p)
    trackers = {**init.trackers, **{k: v for k, v in start.trackers.items()
                                    if k in init.trackers or not init.trackers}}
    markers = {**init.markers, **{k: v for k, v in start.markers.items()
                                  if k in init.markers or not init.markers}}
    return replace(init, arm=arm, trackers=trackers, markers=markers)


def _reidentify(meas, init: InitialValues, result: Result, hold, kwargs) -> Result:
    """Solve again from ``result`` when tilt-direction parameters held at the nominal are
    determined at the estimate (module docstring)."""
    t0 = time.perf_counter()
    at = replace(init, arm=result.arm, trackers=dict(result.trackers),
                 markers=dict(result.markers),
                 sensor2base=result.sensor2base if result.sensor2base is not None
                 else init.sensor2base,
                 torque_offset=result.torque_offset if result.torque_offset is not None
                 else init.torque_offset)
    first = result.identifiability.free
    candidates = tilt_direction_mask(meas.arm) & ~first
    if hold is not None:
        candidates &= ~np.asarray(hold, dtype=bool)
    if not candidates.any():
        return result
    again = identify(meas, at, robust=kwargs["robust"], robust_k=kwargs["robust_k"],
                     dh_prior_sigma=kwargs["dh_prior_sigma"], hold=hold)
    new = again.free & candidates & (again.residual_norms > REIDENTIFY_TOL)
    if not new.any():
        return result
    try:
        second = solve(meas, at, hold=~(first | new), **kwargs)
    except CalibrationError:
        return result                                 # ill-conditioned there: keep the first
    if second.fit["chi2"] > result.fit["chi2"] * (1 + 1e-9):
        return result                                 # no better: keep the first solution
    names = meas.arm.param_names
    fit = second.fit
    for key in ("chi2_measurements_before", "position_rms_before"):
        fit[key] = result.fit[key]
    fit["iterations"] = int(result.fit["iterations"] + fit["iterations"])
    fit["reidentified"] = [names[i] for i in np.flatnonzero(new)]
    _carry_identifiability(second, result, new)
    fit["seconds"]["reidentify"] = time.perf_counter() - t0
    return second


def _carry_identifiability(second: Result, first: Result, new: np.ndarray) -> None:
    """The second solve held the first one's held parameters by request: keep the first
    analysis's reasons, and its parameters that absorb a held one (no std of their own)."""
    names = second.nominal_arm.param_names
    fit = second.fit
    fit["held"] = {n: r for n, r in first.fit["held"].items() if n not in
                   {names[i] for i in np.flatnonzero(new)}}
    aliases = {k: [h for h in hs if not new[h]]
               for k, hs in (first.identifiability.aliases or {}).items()}
    aliases = {k: hs for k, hs in aliases.items() if hs and second.identifiability.free[k]}
    estimated = set(second.covariance.index)
    model = {n: [h for h in hs if not new[h]]
             for n, hs in (first.identifiability.model_aliases or {}).items()}
    model = {n: hs for n, hs in model.items() if hs and n in estimated}
    combined = [names[k] for k in aliases] + list(model)
    if combined:
        p = second.parameters
        mask = p["name"].isin(combined)
        p.loc[mask, "identifiable"] = False
        p.loc[mask, "std"] = np.nan
        keep = [n for n in second.covariance.index if n not in combined]
        second.covariance = second.covariance.loc[keep, keep]
        for n in combined:
            fit["held"][n] = first.fit["held"].get(n, "")
    fit["combined"] = sorted(set(fit.get("combined", [])) | set(combined))
    second.identifiability = replace(second.identifiability, aliases=aliases,
                                     model_aliases=model)
