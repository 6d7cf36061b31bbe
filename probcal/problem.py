"""From a loaded dataset to the graph's measurement batches and initial values.

Initial values need no user guesses (frames.yaml is optional):
- open loop: each tracker frame and marker offset by alternating registration
  (:func:`probcal.classic.registration.initial_open_loop_frames`) with the nominal arm;
- CPA: each sweep's circle (or line) from the classical plane-and-circle fit; a tracker
  seen only by CPA is registered by matching the fitted axes to the nominal arm's axes;
- JMM: the Jacobian from the closed form (torques against wrenches), its screw axes
  registered to the nominal arm's axes give the sensor frame; ``c`` from the same fit.
Where frames.yaml does give a guess (docs/format.md: nominal guesses), it is a candidate too
(open loop: the guessed tracker and marker, and the registration started from the
guessed marker; JMM: the guessed sensor frame), and the candidate that fits that
method's own data best is the start.
"""
from __future__ import annotations

import copy
import hashlib
from collections import OrderedDict

import numpy as np

from probcal.classic.cpa import fit_sweep, poorly_determined
from probcal.classic.jmm import jacobian_from_wrenches, jacobian_to_axes, wrench_directions
from probcal.classic.registration import (initial_open_loop_frames, marker_offset_given_tracker,
                                          marker_rotation_given_tracker)
from probcal.dataset import QUAT, WRENCH, Dataset
from probcal.errors import CalibrationError
from probcal.factors.circle import SweepPoints
from probcal.factors.pose_tracker import PoseBatch
from probcal.factors.wrench import WrenchBatch
from probcal.graph import METHODS, InitialValues, Measurements, method_names
from probcal.model import kinematics as kin
from probcal.spatial import invert_transform, make_transform, quat_to_matrix


def select_methods(dataset: Dataset, methods=None) -> list[str]:
    """The methods to use: all present by default; an absent one asked for is an error.
    ``methods``: a list of names, or one comma-separated string ("open-loop,cpa")."""
    present = dataset.methods
    if methods is None:
        return present
    file = dataset.path
    methods = method_names(methods)
    if not methods:
        raise CalibrationError(file, f"no method asked for (use any of {', '.join(METHODS)}, "
                                     f"or None for every method present)")
    out = []
    for m in methods:
        if m not in METHODS:
            raise CalibrationError(file, f"unknown method {m!r} (use {', '.join(METHODS)})")
        if m not in present:
            need = {"open-loop": "poses.csv", "cpa": "circles.csv", "jmm": "wrenches.csv"}[m]
            raise CalibrationError(file, f"method {m} needs {need}, which this dataset lacks")
        out.append(m)
    return out


AXIS_TIE_RATIO = 1e-3     # a circle's tie to its joint axis, relative to the point noise
AXIS_TIE_LENGTH = 0.1     # m: the tie's direction sigma is its position sigma over this


def measurements(dataset: Dataset, methods=None, *, axis_sigma_direction=None,
                 axis_sigma_position=None) -> Measurements:
    """Group the dataset's tables into batches (one per tracker/marker, sweep, clamp).

    The CPA axis ties are near-constraints: by default ``AXIS_TIE_RATIO`` times the circle
    point sigma (position) and that over ``AXIS_TIE_LENGTH`` (direction), so they stay far
    tighter than what the circles determine while the system stays well conditioned for
    any tracker accuracy.
    """
    methods = select_methods(dataset, methods)
    arm = dataset.arm
    names = arm.joint_names
    sens = dataset.sensors
    jsig = sens.joint_sigmas(arm)
    tie = AXIS_TIE_RATIO * sens.circles["position_sigma"]
    meas = Measurements(
        arm=arm, joint_sigma=jsig,
        axis_sigma_direction=axis_sigma_direction or tie / AXIS_TIE_LENGTH,
        axis_sigma_position=axis_sigma_position or tie)
    if "open-loop" in methods:
        df = dataset.poses
        has_q = all(c in df.columns for c in QUAT)
        for (tracker, marker), g in df.groupby(["tracker", "marker"], sort=True):
            # a point marker's rows leave the quaternion empty (NaN) in a file with some
            oriented = has_q and bool(np.isfinite(g[list(QUAT)].to_numpy(float)).all())
            R = quat_to_matrix(g[list(QUAT)].to_numpy()) if oriented else None
            batch = PoseBatch(q=g[names].to_numpy(float), xyz=g[["x", "y", "z"]].to_numpy(float),
                              quat_R=R, position_sigma=sens.poses["position_sigma"],
                              orientation_sigma=sens.poses["orientation_sigma"], joint_sigma=jsig)
            meas.pose_batches.append((tracker, marker, batch, g["pose"].tolist()))
    if "cpa" in methods:
        df = dataset.circles
        for (sweep, tracker, marker), g in df.groupby(["sweep", "tracker", "marker"], sort=True):
            j = arm.joint_index(sweep)
            label = sweep if df[df.sweep == sweep][["tracker", "marker"]].drop_duplicates().shape[0] == 1 \
                else f"{sweep}/{tracker}/{marker}"
            pts = SweepPoints(xyz=g[["x", "y", "z"]].to_numpy(float),
                              sigma=sens.circles["position_sigma"],
                              readings=g[sweep].to_numpy(float))
            meas.sweeps.append((label, tracker, j, pts, g[names].to_numpy(float)[0].copy()))
    if "jmm" in methods:
        df = dataset.wrenches
        batch = WrenchBatch(tau=df[[f"tau_{n}" for n in names]].to_numpy(float),
                            wrench=df[list(WRENCH)].to_numpy(float),
                            torque_sigma=sens.wrenches["torque_sigma"],
                            force_sigma=sens.wrenches["force_sigma"],
                            moment_sigma=sens.wrenches["moment_sigma"])
        meas.wrench = (batch, df[names].to_numpy(float)[0].copy())
    return meas


def register_lines(dirs_a, points_a, dirs_b, points_b, prismatic=None) -> np.ndarray:
    """Rigid ``A2B`` that best maps lines given in frame A onto the same lines in frame B.

    Rotation: Kabsch on the directions; translation: least squares making each mapped
    point of A lie on its line in B (prismatic lines give direction only). Needs two
    non-parallel lines.
    """
    da, db = np.asarray(dirs_a, float), np.asarray(dirs_b, float)
    H = da.T @ db
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    rows, rhs = [], []
    for k in range(len(da)):
        if prismatic is not None and prismatic[k]:
            continue
        P = np.eye(3) - np.outer(db[k], db[k])
        rows.append(P)
        rhs.append(P @ (np.asarray(points_b[k]) - R @ np.asarray(points_a[k])))
    if not rows:
        return make_transform(R, np.zeros(3))
    t, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return make_transform(R, t)


#: starting values of the last few distinct inputs (model selection fits one dataset many
#: times: every candidate, joint sigma and deflection starts from the same registration)
_STARTS: OrderedDict = OrderedDict()
_STARTS_KEPT = 8


def initial_values(dataset: Dataset, meas: Measurements) -> InitialValues:
    """Starting values of every variable (module docstring); a copy of the stored ones
    when the arm, the guesses and the measured values are those of a recent call (the
    start does not depend on the noise, except the wrench directions' threshold, which
    is part of the key)."""
    key = _start_key(dataset, meas)
    if key in _STARTS:
        _STARTS.move_to_end(key)
    else:
        _STARTS[key] = _initial_values(dataset, meas)
        while len(_STARTS) > _STARTS_KEPT:
            _STARTS.popitem(last=False)
    return copy.deepcopy(_STARTS[key])


def _start_key(dataset: Dataset, meas: Measurements) -> bytes:
    """A digest of everything :func:`_initial_values` reads."""
    h = hashlib.blake2b(digest_size=20)

    def add(*items):
        for x in items:
            if isinstance(x, np.ndarray):
                h.update(repr((x.dtype.str, x.shape)).encode())
                h.update(np.ascontiguousarray(x).tobytes())
            else:
                h.update(repr(x).encode())
            h.update(b"|")

    arm = meas.arm
    add(str(dataset.path), [(j.name, j.type, j.fields) for j in arm.joints], arm.params)
    guess = dataset.frames
    for group in (guess.trackers, guess.markers):
        for name in sorted(group):
            add(name, np.asarray(group[name], dtype=float))
    add("ft", None if guess.ft_sensor is None else np.asarray(guess.ft_sensor, dtype=float))
    for tracker, marker, batch, _ in meas.pose_batches:
        add("pose", tracker, marker, batch.q, batch.xyz,
            None if batch.quat_R is None else batch.quat_R)
    for name, tracker, j, pts, q_home in meas.sweeps:
        add("sweep", name, tracker, j, pts.xyz, pts.readings, q_home)
    if meas.wrench is not None:
        batch, q0 = meas.wrench
        add("wrench", batch.tau, batch.wrench, batch.wrench_sigma, batch.torque_sigma, q0)
    return h.digest()


def _initial_values(dataset: Dataset, meas: Measurements) -> InitialValues:
    arm = meas.arm
    trackers, markers = {}, {}
    guess = dataset.frames
    for tracker, marker, batch, _ in meas.pose_batches:
        T_0n = kin.forward(arm, batch.q)
        if tracker in trackers:
            p = marker_offset_given_tracker(T_0n, trackers[tracker], batch.xyz)
        else:
            others = sum(len(b.xyz) for *_, b, _ in meas.pose_batches) > len(batch.xyz)
            trackers[tracker], p = _open_loop_start(arm, batch, T_0n, guess, tracker, marker,
                                                    _poses_file(dataset), others)
        M = np.eye(4)
        M[:3, 3] = p
        if batch.has_orientation:
            M[:3, :3] = marker_rotation_given_tracker(T_0n[:, :3, :3], trackers[tracker],
                                                      batch.quat_R)
        markers[marker] = M
    circles = {}
    cpa_lines: dict = {}
    for name, tracker, j, pts, q_home in meas.sweeps:
        # named by the batch's label: 'j3', or 'j3/tracker/m2' when j3 has several markers
        fit = fit_sweep(pts.xyz, pts.readings, arm.joints[j].type, joint=name,
                        file=_circles_file(dataset))
        # the axis judged at the larger of the stated sigma and the points' scatter (none
        # with 3 points): the same geometry, only its covariance differs
        judged = fit if fit.sigma >= pts.sigma else fit_sweep(
            pts.xyz, pts.readings, arm.joints[j].type, joint=name, point_sigma=pts.sigma,
            file=_circles_file(dataset))
        why = poorly_determined(judged)
        if why:
            raise CalibrationError(_circles_file(dataset), why)
        C = fit.circle2tracker
        circles[name] = (C, 0.0 if np.isnan(fit.radius) else fit.radius)
        cpa_lines.setdefault(tracker, []).append((j, fit.direction, fit.point, q_home))
    for tracker, lines in cpa_lines.items():
        if tracker in trackers:
            continue
        if len(lines) < 2:
            raise CalibrationError(_circles_file(dataset),
                                   f"tracker {tracker!r} sees a single sweep and no open-loop "
                                   f"poses: its frame cannot be found")
        da, pa, db, pb, pris = [], [], [], [], []
        for j, u, c, qh in lines:
            dirs, pts0 = kin.joint_axes(arm, qh)
            da.append(dirs[j])
            pa.append(pts0[j])
            db.append(u)
            pb.append(c)
            pris.append(arm.joints[j].is_prismatic)
        trackers[tracker] = register_lines(da, pa, db, pb, pris)
    sensor2base = torque_offset = None
    if meas.wrench is not None:
        batch, q0 = meas.wrench
        # n < 6: on every direction the wrenches span above their noise (the seed's n, or
        # more when they have parts that reach no joint)
        spanned = wrench_directions(batch.wrench.T, batch.wrench_sigma)
        fit = jacobian_from_wrenches(batch.tau.T, batch.wrench.T, rank=spanned,
                                     file=_wrenches_file(dataset))
        axes = jacobian_to_axes(fit.J, [jt.type for jt in arm.joints])
        dirs0, pts0 = kin.joint_axes(arm, q0)
        base2sensor = register_lines(dirs0, pts0, axes.directions, axes.points,
                                     [jt.is_prismatic for jt in arm.joints])
        sensor2base = invert_transform(base2sensor)
        torque_offset = fit.c
        if guess.ft_sensor is not None:
            c_guess, cost_guess = _torque_fit(arm, batch, q0, guess.ft_sensor)
            if cost_guess < _torque_fit(arm, batch, q0, sensor2base)[1]:
                sensor2base, torque_offset = np.array(guess.ft_sensor, dtype=float), c_guess
    return InitialValues(arm=arm, trackers=trackers, markers=markers, circles=circles,
                         sensor2base=sensor2base, torque_offset=torque_offset)


def _open_loop_start(arm, batch, T_0n, guess, tracker, marker, file=None, others=False):
    """(base2tracker, marker offset) for one tracker's first marker: the registration
    from a zero offset, from frames.yaml's marker, and frames.yaml's tracker (with its
    marker, or the offset that fits it); the one with the smallest position error.
    ``others``: other rows of the file name other trackers or markers (for the message)."""
    n = len(batch.xyz)
    if n < 3:                              # no guess makes up for that: say so
        raise CalibrationError(file, f"tracker {tracker!r} sees marker {marker!r} in {n} "
                                     f"row{'s' * (n != 1)}: registering a tracker takes at "
                                     f"least 3 poses" + (" (the other rows name other "
                                                         "trackers or markers: a mistyped "
                                                         "name?)" if others else ""))
    marker_guess = guess.markers[marker][:3, 3] if marker in guess.markers else None
    candidates, failure = [], None
    for start in ([None] if marker_guess is None else [None, marker_guess]):
        try:      # from a zero offset the flange alone may not move enough to register
            candidates.append(initial_open_loop_frames(arm, batch.q, batch.xyz,
                                                       marker_guess=start))
        except CalibrationError as e:
            failure = failure or e
    if tracker in guess.trackers:
        Tg = guess.trackers[tracker]
        candidates.append((Tg, marker_guess if marker_guess is not None else
                           marker_offset_given_tracker(T_0n, Tg, batch.xyz)))
    if not candidates:
        raise failure

    def error(candidate):
        T, p = candidate
        pred = np.einsum("ij,nj->ni", T[:3, :3], T_0n[:, :3, :3] @ p + T_0n[:, :3, 3]) + T[:3, 3]
        return float(np.sum((pred - batch.xyz) ** 2))

    return min(candidates, key=error)


def _torque_fit(arm, batch, q0, sensor2base):
    """Constant torques c (n,) and the squared torque residual of ``tau = J_F^T w + c``
    with the sensor frame at ``sensor2base`` (c by least squares)."""
    JF = kin.geometric_jacobian(arm, np.asarray(q0, dtype=float)[None, :], sensor2base)[0]
    r = batch.tau - batch.wrench @ JF
    c = r.mean(axis=0)
    return c, float(np.sum((r - c) ** 2))


def _poses_file(dataset):
    return None if dataset.path is None else dataset.path / "poses.csv"


def _circles_file(dataset):
    return None if dataset.path is None else dataset.path / "circles.csv"


def _wrenches_file(dataset):
    return None if dataset.path is None else dataset.path / "wrenches.csv"
