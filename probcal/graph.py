"""Assemble one factor graph for any set of methods over shared DH variables.

Variables (GTSAM keys):
- ``d<j>``: joint j's free DH parameters (vector; a fully held joint has no key);
- ``t<i>``: tracker i's frame, base2tracker (Pose3); ``m<i>``: marker i in the last link
  frame (Point3, or Pose3 when its orientation is measured);
- per CPA sweep s: ``c<s>`` circle (or line) frame in its tracker's frame (Pose3, z along
  the axis, origin at the centre), ``r<s>`` radius (vector 1), ``h<s>`` the sweep's joint
  readings (vector n, prior at the readings);
- ``e0``: the joint deflection parameters (vector, probcal.model.deflection), when modelled;
  they move the open-loop poses' joint angles only;
- JMM: ``f0`` sensor2base (Pose3), ``g0`` constant torques c (vector n), ``k0`` the clamped
  readings (vector n, prior at the readings), ``w<c>`` per chunk of trials their true
  wrenches (vector 6 K, prior at the measured ones) or, for n < 6 under the seed's model,
  their ``lam`` (vector n K; true wrench ``w0 + J_F lam``) with ``y0`` the preload w0.
Open loop: one pose factor per (tracker, marker) batch, except that point markers of one
tracker read at the same poses form one group factor (their joint errors are shared).
Circle and line frames have gauge freedoms (rotation about their own axis; a line also
slides along it): a prior fixes them at the initial value. The cost does not change along
a gauge direction, so these priors bias nothing.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from probcal.factors.circle import AxisTie, make_axis_factor, make_circle_factor
from probcal.factors.common import ParamLayout
from probcal.factors.pose_tracker import PointGroupBatch, make_group_factor, make_pose_factor
from probcal.factors.wrench import (make_span_factor, make_span_profile_factor,
                                    make_wrench_factor, make_wrench_profile_factor,
                                    span_batches, wrench_whitener)
from probcal.model import kinematics as kin
from probcal.model.arm import Arm

METHODS = ("open-loop", "cpa", "jmm")
ROBUST_KERNELS = ("huber", "cauchy")


def method_names(methods) -> list[str]:
    """The names of a list of methods or of one comma-separated string, as given (the
    caller checks them against :data:`METHODS`)."""
    parts = methods.split(",") if isinstance(methods, str) else methods
    return [m.strip() for m in parts if m.strip()]
#: JMM: every trial in one factor with its latents (true wrench, or lam for n < 6)
#: profiled out (probcal.factors.wrench._Profile), with or without a robust kernel. False
#: builds the reference graph with the latents as variables, WRENCH_CHUNK trials a factor:
#: the same optimum and marginals (tests compare them), but its cost grows as K^2
PROFILE_JMM = True
WRENCH_CHUNK = 8      # JMM trials per static-wrench factor (each with its true-wrench variable)
# JMM n < 6: sigma of the preload's gauge prior, in wrench sigmas. Loose against the data
# (the trials hold w0's other part to sigma / sqrt(K)), and no looser: at 100 GTSAM's
# Marginals found the system indeterminate and the dense fallback grew as K^3.
PRELOAD_PRIOR = 10.0
S = gtsam.symbol


@dataclass
class Measurements:
    """Everything the graph needs, in SI, grouped into batches (built by probcal.problem)."""

    arm: Arm
    pose_batches: list = field(default_factory=list)      # (tracker, marker, PoseBatch, pose ids)
    sweeps: list = field(default_factory=list)            # (name, tracker, joint, SweepPoints, q_home)
    wrench: tuple | None = None                           # (WrenchBatch, q0)
    joint_sigma: np.ndarray | None = None                 # (n,)
    axis_sigma_direction: float = 1e-6                    # rad: ties a circle to its joint axis
    axis_sigma_position: float = 1e-7                     # m
    latent_wrenches: bool = True                          # JMM: true wrenches as variables
    open_loop_joint_scale: float = 1.0                    # open loop's joint sigmas times
                                                          # this (probcal.reweight)
    group_markers: bool = True                            # point markers read at the same
                                                          # poses share their joint errors
    wrench_span: bool = True                              # JMM, n < 6: wrenches span range(J_F)
    deflection: object = None                             # probcal.model.deflection.Deflection:
                                                          # open-loop joint angles q + D(q) e

    @property
    def methods(self) -> list[str]:
        out = []
        if self.pose_batches:
            out.append("open-loop")
        if self.sweeps:
            out.append("cpa")
        if self.wrench is not None:
            out.append("jmm")
        return out


@dataclass
class InitialValues:
    """Starting point of every variable (SI; 4x4 transforms)."""

    arm: Arm
    trackers: dict
    markers: dict
    circles: dict = field(default_factory=dict)           # sweep -> (circle2tracker, radius)
    sensor2base: np.ndarray | None = None
    torque_offset: np.ndarray | None = None               # c


def _point_groups(meas: Measurements):
    """Split ``meas.pose_batches`` into rigid groups and single batches. A group: the
    point-marker batches (no orientations, the same position sigma) of one tracker whose
    pose ids and joint readings are identical, at least two of them. Returns ([(tracker,
    [(marker, batch), ...], ids)], [single pose_batches entries])."""
    groups, singles, seen = [], [], {}
    for entry in meas.pose_batches:
        tracker, marker, batch, ids = entry
        if batch.has_orientation:
            singles.append(entry)
            continue
        key = (tracker, tuple(ids), float(batch.position_sigma))
        seen.setdefault(key, []).append(entry)
    for (tracker, ids, _), entries in seen.items():
        base = entries[0][2].q
        same = [e for e in entries if np.array_equal(e[2].q, base)]
        rest = [e for e in entries if not np.array_equal(e[2].q, base)]
        singles.extend(rest)
        if len(same) >= 2:
            groups.append((tracker, [(m, b) for _, m, b, _ in same], list(ids)))
        else:
            singles.extend(same)
    return groups, singles


@dataclass
class FactorInfo:
    method: str
    label: str                # tracker/marker, sweep name, ...
    kind: str                 # pose, pose-group, circle, axis, wrench, wrench-measured,
                              # wrench-span
    index: int                # position in the graph
    per_measurement: int      # residual rows per measurement
    ids: list                 # measurement ids (pose ids, point index, trial)
    latent: int = 0           # dims per measurement of its own latent variables (JMM lam,
                              # or the true wrenches whose prior this factor is)
    profiled: bool = False    # those latents are solved inside the factor (variable
                              # projection), not graph variables; they still take dof


@dataclass
class Problem:
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    layout: ParamLayout
    dh_keys: list
    nuisance_keys: list       # (key, label, kind) kind in pose3, point3, vector
    factors: list
    tracker_keys: dict
    marker_keys: dict
    sensor_key: int | None
    dims: dict                # key -> tangent dimension
    gauge_priors: int = 0     # how many rows of gauge priors were added


def build(meas: Measurements, init: InitialValues, free: np.ndarray, *, robust=None,
          robust_k=None, dh_prior_sigma: np.ndarray | None = None) -> Problem:
    """The factor graph and initial values for the given free-parameter mask."""
    arm = meas.arm
    layout = ParamLayout(init.arm, np.asarray(free, dtype=bool))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    dims: dict = {}
    dh_keys = []
    touched = _touched_joints(meas)
    for j in range(arm.n):
        cols = layout.free_columns(j)
        if len(cols) and j in touched:
            key = S("d", j)
            values.insert(key, init.arm.params[cols].copy())
            dims[key] = len(cols)
            dh_keys.append(key)
        else:
            dh_keys.append(None)
    nuisance = []
    factors: list[FactorInfo] = []
    jsig = meas.joint_sigma if meas.joint_sigma is not None else np.zeros(arm.n)

    def kval(dim):
        base = 1.345 if robust == "huber" else 2.3849
        return robust_k if robust_k is not None else base * np.sqrt(dim)

    tracker_keys, marker_keys = {}, {}

    def tracker_key(name):
        if name not in tracker_keys:
            key = S("t", len(tracker_keys))
            values.insert(key, gtsam.Pose3(init.trackers[name]))
            dims[key] = 6
            tracker_keys[name] = key
            nuisance.append((key, f"tracker.{name}", "pose3"))
        return tracker_keys[name]

    def marker_key(marker, batch):
        if marker not in marker_keys:
            key = S("m", len(marker_keys))
            T = init.markers[marker]
            if batch.has_orientation:
                values.insert(key, gtsam.Pose3(T))
                dims[key] = 6
                nuisance.append((key, f"marker.{marker}", "pose3"))
            else:
                values.insert(key, np.asarray(T[:3, 3], dtype=float))
                dims[key] = 3
                nuisance.append((key, f"marker.{marker}", "point3"))
            marker_keys[marker] = key
        return marker_keys[marker]

    groups, singles = _point_groups(meas) if meas.group_markers and np.any(jsig > 0) else \
        ([], list(meas.pose_batches))
    jsig_pose = jsig * meas.open_loop_joint_scale
    e_key = None
    if meas.deflection is not None and meas.pose_batches and meas.deflection.free.any():
        e_key = S("e", 0)
        free_terms = meas.deflection.free
        values.insert(e_key, np.asarray(meas.deflection.values, dtype=float)[free_terms].copy())
        dims[e_key] = int(free_terms.sum())
        nuisance.append((e_key, "deflection", "vector"))

    def deflected(q):
        """(D, key): the estimated terms' regressor at this solve's starting geometry
        (probcal.model.deflection; held terms stay at their values, 0)."""
        if e_key is None:
            return None
        D = meas.deflection.regressor(init.arm, q)
        fixed = D[:, :, ~free_terms] @ meas.deflection.values[~free_terms]
        if np.any(fixed):
            raise ValueError("held deflection terms must be 0")
        return D[:, :, free_terms], e_key

    for tracker, marker, batch, ids in singles:
        tk = tracker_key(tracker)
        mk = marker_key(marker, batch)
        batch = replace(batch, robust=robust, robust_k=kval(6 if batch.has_orientation else 3),
                        joint_sigma=jsig_pose)
        factors.append(FactorInfo("open-loop", f"{tracker}/{marker}", "pose", graph.size(),
                                  6 if batch.has_orientation else 3, list(ids)))
        graph.add(make_pose_factor(layout, batch, dh_keys, tk, mk, deflection=deflected(batch.q)))
    for tracker, members, ids in groups:
        tk = tracker_key(tracker)
        mks = [marker_key(marker, batch) for marker, batch in members]
        first = members[0][1]
        group = PointGroupBatch(q=first.q, xyz=np.stack([b.xyz for _, b in members], axis=1),
                                position_sigma=first.position_sigma, joint_sigma=jsig_pose,
                                robust=robust, robust_k=kval(3 * len(members)))
        label = f"{tracker}/" + "+".join(m for m, _ in members)
        factors.append(FactorInfo("open-loop", label, "pose-group", graph.size(),
                                  3 * len(members), list(ids)))
        graph.add(make_group_factor(layout, group, dh_keys, tk, mks,
                                    deflection=deflected(group.q)))

    for s, (name, tracker, joint, points, q_home) in enumerate(meas.sweeps):
        tk = tracker_key(tracker)
        ck, rk, hk = S("c", s), S("r", s), S("h", s)
        C, radius = init.circles[name]
        values.insert(ck, gtsam.Pose3(C))
        dims[ck] = 6
        nuisance.append((ck, f"circle.{name}", "pose3"))
        line = arm.joints[joint].is_prismatic
        points = replace(points, line=line, robust=robust, robust_k=kval(2))
        if not line:
            values.insert(rk, np.array([radius], dtype=float))
            dims[rk] = 1
            nuisance.append((rk, f"circle.{name}.radius", "vector"))
        factors.append(FactorInfo("cpa", name, "circle", graph.size(), 2,
                                  list(range(len(points.xyz)))))
        graph.add(make_circle_factor(points, ck, None if line else rk))
        # gauge: rotation about the circle's own axis (and, for a line, sliding along it)
        # sigmas on the scale of the circle's own uncertainty keep the system well
        # conditioned; the other directions get no information worth the name
        gauge = np.full(6, 1e4)
        gauge[2] = points.sigma / max(radius, 1e-3)
        if line:
            gauge[5] = points.sigma
        graph.add(gtsam.PriorFactorPose3(ck, gtsam.Pose3(C), gtsam.noiseModel.Diagonal.Sigmas(gauge)))
        qk = _joint_reading_variable(graph, values, dims, nuisance, hk, q_home, jsig,
                                     f"sweep.{name}.q")
        tie = AxisTie(joint, line, meas.axis_sigma_direction, meas.axis_sigma_position)
        factors.append(FactorInfo("cpa", name, "axis", graph.size(), tie.dim, [name]))
        graph.add(make_axis_factor(layout, tie, dh_keys, tk, ck, qk, q_const=q_home))

    sensor_key = None
    if meas.wrench is not None:
        batch, q0 = meas.wrench
        sensor_key, gk, kk = S("f", 0), S("g", 0), S("k", 0)
        values.insert(sensor_key, gtsam.Pose3(init.sensor2base))
        dims[sensor_key] = 6
        nuisance.append((sensor_key, "ft_sensor", "pose3"))
        values.insert(gk, np.asarray(init.torque_offset, dtype=float))
        dims[gk] = arm.n
        nuisance.append((gk, "torque_offset", "vector"))
        qk = _joint_reading_variable(graph, values, dims, nuisance, kk, q0, jsig, "clamp.q")
        constrained = meas.latent_wrenches and meas.wrench_span and arm.n < 6
        if constrained:
            # errors in variables under the seed's 5-DOF model: trial i's true wrench is
            # w0 + J_F lam_i (a constant preload plus a wrench in the range of J_F); lam_i
            # and w0 are variables, the measured wrenches are residuals of the factor.
            # The range part of w0 trades with the mean of the lam_i (n gauge directions):
            # a prior far looser than the data holds it.
            sig6 = batch.wrench_sigma
            w0 = batch.wrench.mean(axis=0)
            ok = S("y", 0)
            values.insert(ok, w0.copy())
            dims[ok] = 6
            nuisance.append((ok, "wrenches.preload", "vector"))
            graph.add(gtsam.PriorFactorVector(
                ok, w0, gtsam.noiseModel.Diagonal.Sigmas(PRELOAD_PRIOR * sig6)))
            base = replace(batch, robust=robust, robust_k=kval(arm.n + 6))
            if PROFILE_JMM:
                # every trial in one factor, its lam_i profiled out (variable projection):
                # the same optimum and marginals as lam variables, without K / 8 factors
                # and variables (GTSAM hands each Python factor a copy of all the
                # values: the cost grew as K^2)
                factors.append(FactorInfo("jmm", "wrenches", "wrench", graph.size(),
                                          arm.n + 6, list(range(len(batch.tau))),
                                          latent=arm.n, profiled=True))
                graph.add(make_span_profile_factor(layout, base, dh_keys, sensor_key, gk, qk,
                                                   ok, q_const=q0))
            else:                   # the reference: lam_i as variables, 8 trials a factor
                JF0 = kin.geometric_jacobian(init.arm, q0[None, :], init.sensor2base)[0]
                lam0 = np.linalg.lstsq(JF0, (batch.wrench - w0).T, rcond=None)[0].T  # (K, n)
                for ci, start in enumerate(range(0, len(batch.tau), WRENCH_CHUNK)):
                    rows = slice(start, start + WRENCH_CHUNK)
                    part = replace(base, tau=batch.tau[rows], wrench=batch.wrench[rows])
                    lk = S("w", ci)
                    values.insert(lk, lam0[rows].reshape(-1).copy())
                    dims[lk] = lam0[rows].size
                    nuisance.append((lk, f"wrenches.{ci}.lambda", "vector"))
                    ids = list(range(start, start + len(part.tau)))
                    factors.append(FactorInfo("jmm", "wrenches", "wrench", graph.size(),
                                              arm.n + 6, ids, latent=arm.n))
                    graph.add(make_span_factor(layout, part, dh_keys, sensor_key, gk, qk, ok,
                                               lk, q_const=q0))
        elif meas.latent_wrenches:
            # errors in variables: each trial's true wrench has a prior at the measured
            # one, so only the torque noise whitens the static-wrench rows (a robust
            # kernel acts on the torque rows). In the reference graph the true wrenches
            # are variables, in chunks of trials each with its own (one dense variable of
            # 6 K would cost O(K^3) to eliminate).
            sig6 = batch.wrench_sigma
            base = replace(batch, robust=robust, robust_k=kval(arm.n),
                           whitener=np.eye(arm.n) / batch.torque_sigma)
            if PROFILE_JMM:
                # every trial in one factor, its true wrench profiled out (as lam above):
                # per trial its n torque rows, then its 6 measured-wrench rows
                factors.append(FactorInfo("jmm", "wrenches", "wrench", graph.size(),
                                          arm.n + 6, list(range(len(batch.tau))), latent=6,
                                          profiled=True))
                graph.add(make_wrench_profile_factor(layout, base, dh_keys, sensor_key, gk,
                                                     qk, q_const=q0))
            else:                   # the reference: true wrenches as variables, 8 a factor
                for ci, start in enumerate(range(0, len(batch.tau), WRENCH_CHUNK)):
                    rows = slice(start, start + WRENCH_CHUNK)
                    part = replace(base, tau=batch.tau[rows], wrench=batch.wrench[rows])
                    wk = S("w", ci)
                    measured = part.wrench.reshape(-1)
                    values.insert(wk, measured.copy())
                    dims[wk] = measured.size
                    nuisance.append((wk, f"wrenches.{ci}.true", "vector"))
                    ids = list(range(start, start + len(part.tau)))
                    # the measured wrenches are measurements too: their rows count in the
                    # method's chi-square, and the true wrenches' 6 dims per trial in its dof
                    factors.append(FactorInfo("jmm", "wrenches", "wrench-measured",
                                              graph.size(), 6, ids, latent=6))
                    sigmas = np.tile(sig6, len(part.tau))
                    graph.add(gtsam.PriorFactorVector(
                        wk, measured, gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
                    factors.append(FactorInfo("jmm", "wrenches", "wrench", graph.size(), arm.n,
                                              ids))
                    graph.add(make_wrench_factor(layout, part, dh_keys, sensor_key, gk, qk,
                                                 q_const=q0, wrench_key=wk))
        else:
            batch = replace(batch, robust=robust, robust_k=kval(arm.n),
                            whitener=wrench_whitener(init.arm, batch, q0, init.sensor2base))
            factors.append(FactorInfo("jmm", "wrenches", "wrench", graph.size(), arm.n,
                                      list(range(len(batch.tau)))))
            graph.add(make_wrench_factor(layout, batch, dh_keys, sensor_key, gk, qk, q_const=q0))
        if meas.wrench_span and not constrained:
            # the seed's 5-DOF model (eq. 12) as a pseudo-measurement: the measured trial
            # wrenches span range(J_F) (used where the true wrenches are folded in)
            for sb in span_batches(init.arm, meas.wrench[0], q0, init.sensor2base):
                factors.append(FactorInfo("jmm", "wrench span", "wrench-span", graph.size(),
                                          arm.n, []))
                graph.add(make_wrench_factor(layout, sb, dh_keys, sensor_key, None, qk,
                                             q_const=q0))

    if dh_prior_sigma is not None:
        for j, key in enumerate(dh_keys):
            if key is None:
                continue
            cols = layout.free_columns(j)
            graph.add(gtsam.PriorFactorVector(key, arm.params[cols],
                                              gtsam.noiseModel.Diagonal.Sigmas(dh_prior_sigma[cols])))
    return Problem(graph=graph, values=values, layout=layout, dh_keys=dh_keys,
                   nuisance_keys=nuisance, factors=factors, tracker_keys=tracker_keys,
                   marker_keys=marker_keys, sensor_key=sensor_key, dims=dims)


def _touched_joints(meas: Measurements) -> set[int]:
    """Joints whose DH parameters some factor depends on.

    Open loop: all. CPA: the links before each swept joint (its axis is z_{j-1}). JMM: the
    links before the last joint (the Jacobian's columns are the axes z_0..z_{n-1}).
    """
    n = meas.arm.n
    if meas.pose_batches:
        return set(range(n))
    out: set[int] = set()
    for _, _, j, _, _ in meas.sweeps:
        out.update(range(j))
    if meas.wrench is not None:
        out.update(range(n - 1))
    return out


def _joint_reading_variable(graph, values, dims, nuisance, key, q, sigma, label):
    """A vector variable for joint readings with a prior at the readings (errors in
    variables), or None when the readings are exact (sigma 0): then they are constants."""
    sigma = np.asarray(sigma, dtype=float)
    if not np.all(sigma > 0):
        return None
    values.insert(key, np.asarray(q, dtype=float).copy())
    dims[key] = len(q)
    nuisance.append((key, label, "vector"))
    graph.add(gtsam.PriorFactorVector(key, np.asarray(q, dtype=float),
                                      gtsam.noiseModel.Diagonal.Sigmas(sigma)))
    return key
