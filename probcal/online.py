"""Online calibration: update the estimate as open-loop measurements stream in.

The stream is a docs/format.md ``poses`` table (SI) cut into chunks of consecutive poses
(:func:`chunks`); each chunk is a small batch. Two estimators, with the batch graph's
variables, measurement model and whitening (:mod:`probcal.factors.pose_tracker`):

- :class:`ISAM2Calibrator`: GTSAM's ISAM2; every chunk adds one pose-tracker factor per
  (tracker, marker) and ISAM2 relinearizes and re-solves incrementally. Parameters:
  relinearize threshold ``1e-5`` (m, rad: the default 0.1 never relinearizes calibration
  parameters; measured, the final estimate then stays 0.3 batch std off instead of 1e-4),
  ``relinearizeSkip = 1``, and a Gauss-Newton wildfire threshold of 0 (the default 0.001
  may stop back-substitution short of sub-millimetre changes; here every factor touches
  every DH variable, the Bayes tree is one clique and it made no measured difference).
  After the warm-up and at :meth:`finish` the estimate is iterated to convergence.
  Constant cost per update: with one clique, every ISAM2 update re-linearizes (a Python
  callback each) and re-eliminates every factor it holds, so only the ``window`` (10) most
  recent chunks stay nonlinear; older ones are folded into one linear prior (their
  Gaussian at the current estimate) that replaces them. :meth:`finish` puts the folded
  chunks back and iterates, so the final answer relinearizes all the data (once).
- :class:`EKFCalibrator`: filterpy's ``ExtendedKalmanFilter`` over the parameters. State:
  the identifiable DH parameters, each tracker frame and each marker. A Pose3 (a tracker,
  a marker with orientation) is held as a reference pose and a tangent ``xi`` in the state
  (``T = T_ref Exp(xi)``, ``xi = [omega, v]``); after every update ``xi`` is folded into
  ``T_ref`` and reset to 0, the covariance carried over by the right Jacobian of
  ``Exp`` (error-state filtering). Measurement: the chunk's marker positions (and
  orientations), whitened per pose by the batch factor's ``Sigma_i^(-1/2)`` (position
  noise plus joint noise through the arm), so ``R = I``; ``H`` is the analytic Jacobian
  of :func:`probcal.factors.pose_tracker.pose_residuals`. Process model: static
  parameters, ``x_k+1 = x_k + w``, ``w ~ N(0, Q)`` with ``Q = 0`` by default (a constant
  arm); a tiny ``process_noise`` lets the filter follow slow drift instead. Prior:
  centred at the warm-up's initial values, wide (``PRIOR_SIGMA``: 1 cm and 1 deg on DH
  parameters, 5 cm and 3 deg on frames), so it adds about 1e-6 of the information of a
  few hundred poses and the filter ends at the batch answer.

Warm-up and identifiability: the estimators wait for the first chunks holding at least
``warmup`` poses (default 30). From those they take the initial values (registration with
the nominal arm, :func:`probcal.problem.initial_values`) and the identifiable parameters
(:func:`probcal.identifiability.find_identifiable` on the linearized warm-up graph, as
:func:`probcal.solve.solve` does on all the data). A few dozen generic poses already show
every structural non-identifiability, so this is the set the batch finds; the parameters
held at nominal stay held for the rest of the stream. So the warm-up also waits for as
many residual rows as unknowns and for every joint to move (:func:`probcal.solve.still_joints`;
at most :data:`WARMUP_STRETCH` times ``warmup`` (at least 30) poses, then a still joint is held as batch
holds it), and a later chunk that moves a joint the warm-up held still is refused. ISAM2
then takes the warm-up chunks in one update; the EKF filters them chunk by chunk from its
prior.

Change detection: before a chunk is used, its innovation ``y`` (whitened residual at the
current estimate, sign flipped) is tested with the normalized innovation squared
``NIS = y^T S^-1 y``, ``S = I + H P H^T`` (P: the current covariance of the variables it
involves), against the chi-square quantile ``alarm`` (default 99.9 %) with as many degrees
of freedom as the chunk has rows. A static model that no longer fits (a joint offset that
changed) is flagged; the estimators keep going (restart them after a flagged change).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np
import pandas as pd
from filterpy.kalman import ExtendedKalmanFilter
from scipy.special import chdtri
from scipy.linalg import block_diag

from probcal.dataset import Dataset
from probcal.errors import ProbcalError
from probcal.factors.pose_tracker import make_pose_factor, pose_residuals
from probcal.graph import build
from probcal.problem import initial_values, measurements
from probcal.solve import (POSE_FIELDS, identify, pose_param_jacobian, still_joints,
                           still_tolerance)
from probcal.spatial import matrix_to_rpy

DEG = np.pi / 180.0
#: EKF prior standard deviations (SI) around the warm-up's initial values
PRIOR_SIGMA = {"length": 0.01, "angle": 1.0 * DEG, "frame_position": 0.05,
               "frame_angle": 3.0 * DEG}


#: a warm-up waits for every joint to move until it holds this many times ``warmup`` poses
#: (``warmup`` counted as at least 30)
WARMUP_STRETCH = 4


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _check_count(name: str, v, least: int) -> None:
    if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= least):
        raise ProbcalError(None, f"{name} must be an integer of at least {least}, got {v!r}")


def chunks(poses: pd.DataFrame, size: int) -> list[pd.DataFrame]:
    """The stream cut into chunks of ``size`` consecutive poses (in order of first
    appearance of their ``pose`` id; a pose's rows stay together)."""
    _check_count("chunk size", size, 1)
    ids = pd.unique(poses["pose"])
    return [poses[poses["pose"].isin(ids[i:i + size])] for i in range(0, len(ids), size)]


@dataclass
class Step:
    """One update: after ``n_poses`` poses in all; the chunk's ``rows``, its NIS (NaN when
    there is no prior to test against) and the chi-square threshold it was tested with."""

    chunk: int
    n_poses: int
    rows: int
    nis: float
    threshold: float
    flagged: bool


def _missing(cells: pd.Series) -> np.ndarray:
    """(N,) bool: cells that are no id or name: NaN, empty, or a missing value's text."""
    from probcal.dataset import MISSING_TEXTS
    return cells.isna().to_numpy() | cells.astype(str).str.strip().str.lower().isin(
        MISSING_TEXTS | {""}).to_numpy()


def _plain_text(v) -> str:
    """A table cell for a message: numbers as printed (40, inf, not np.int64(40)), text
    quoted."""
    return repr(v) if isinstance(v, str) else str(v)


class _Online:
    """What both estimators share: warm-up, layout, the named parameters and history."""

    method = ""

    def __init__(self, template: Dataset, *, warmup: int = 30, alarm: float = 0.999,
                 tol: float = 1e-7):
        _check_count("warmup", warmup, 1)
        if not (_is_number(alarm) and 0.0 < alarm < 1.0):
            raise ProbcalError(None, f"alarm must be in (0, 1), got {alarm!r}")
        if not (_is_number(tol) and 0.0 < tol < 1.0):
            raise ProbcalError(None, f"tol must be in (0, 1), got {tol!r}")
        from probcal.dataset import as_dataset
        template = as_dataset(template, "template")
        self.template = template
        self.warmup = warmup
        self.alarm = alarm
        self.tol = tol
        self._buffer: list[pd.DataFrame] = []
        self._history: list[pd.DataFrame] = []
        self.steps_: list[Step] = []
        self.chunks_ = 0                       # chunks taken (empty ones are not counted)
        self.n_poses_ = 0
        self.ready_ = False
        self._seen: set = set()                # pose ids taken

    # --- stream ----------------------------------------------------------------------
    def update(self, poses: pd.DataFrame) -> list[Step]:
        """Take one chunk (a ``poses`` table, SI). Returns the steps made: none while
        warming up, one per buffered chunk when the warm-up completes, else one. A chunk
        that is not a valid poses table (:meth:`check_chunk`) raises ProbcalError and is
        not used: the estimator stays as it was."""
        if isinstance(poses, pd.DataFrame) and len(poses) == 0:
            return []
        poses = self.check_chunk(poses)
        if self.ready_:
            self._check_still(poses)
            self._take(poses)
            return [self._step(poses)]
        self._take(poses)
        self._buffer.append(poses)
        n = sum(p["pose"].nunique() for p in self._buffer)
        if n < self.warmup:
            return []
        meas = self._warm_measurements()
        if not self._warm(meas, n):
            return []
        return self._begin(meas)

    def _take(self, poses: pd.DataFrame) -> None:
        self.chunks_ += 1
        self._seen.update(poses["pose"].tolist())

    def _warm_measurements(self):
        """The open-loop measurements of the buffered warm-up chunks."""
        return measurements(self._view(pd.concat(self._buffer, ignore_index=True)),
                            ["open-loop"])

    def _warm(self, meas, n: int) -> bool:
        """Whether the buffered poses (``n`` of them, at least ``warmup``; ``meas`` their
        measurements) can fix the parameters held for the stream: as many residual rows as
        unknowns, and every joint moved (:func:`probcal.solve.still_joints`) or
        :data:`WARMUP_STRETCH` times ``warmup`` (at least 30) poses waited for (a joint still
        until then is held, as batch holds a joint that never moves)."""
        rows = sum(b.dim for _, _, b, _ in meas.pose_batches)
        trackers = {t for t, _, _, _ in meas.pose_batches}
        oriented = {m: b.has_orientation for _, m, b, _ in meas.pose_batches}
        frames = 6 * len(trackers) + sum(6 if o else 3 for o in oriented.values())
        if rows < self.template.arm.n_params + frames:
            return False
        return not still_joints(meas).any() or n >= WARMUP_STRETCH * max(self.warmup, 30)

    def _begin(self, meas) -> list[Step]:
        """End the warm-up on the buffered chunks (``meas`` their measurements): set up,
        then take them."""
        self._setup(meas)
        self.still_ = still_joints(meas)
        self._still_at = np.concatenate([b.q for _, _, b, _ in meas.pose_batches]).mean(axis=0)
        self._still_sigma = meas.joint_sigma
        buffered, self._buffer = self._buffer, []
        self.ready_ = True
        return self._start(buffered)

    def _check_still(self, poses: pd.DataFrame) -> None:
        """A ProbcalError if the chunk moves a joint that the warm-up did not move: the
        parameters only its motion shows were held for the whole stream."""
        arm = self.template.arm
        for j in np.flatnonzero(self.still_):
            name = arm.joint_names[j]
            moved = np.abs(poses[name].to_numpy(float) - self._still_at[j]) > \
                still_tolerance(self._still_sigma[j])
            if moved.any():
                raise ProbcalError(None, f"chunk {self.chunks_ + 1}: joint {name} moves, but "
                                         f"it did not in the warm-up, so the parameters only "
                                         f"its motion shows are held for the whole stream; "
                                         f"restart with a warm-up that moves every joint")

    def check_chunk(self, poses: pd.DataFrame) -> pd.DataFrame:
        """The chunk as the estimators need it: ``pose``, the template arm's joint columns
        and ``x, y, z`` (``qw, qx, qy, qz`` if the template's poses have them), finite
        numbers, readings within the arm's limits (as :func:`probcal.dataset.load`
        checks them); ``tracker`` and ``marker`` default to ``poses`` (docs/format.md). Raises
        ProbcalError naming the chunk and what is wrong."""
        from probcal.dataset import QUAT, beyond_limits, limits_text, numeric_values
        arm = self.template.arm
        where = f"chunk {self.chunks_ + 1}"
        if not isinstance(poses, pd.DataFrame):
            raise ProbcalError(None, f"{where}: a poses table (pandas DataFrame) is needed, "
                                     f"got {type(poses).__name__}")
        template = self.template.poses
        quat = template is not None and all(c in template.columns for c in QUAT)
        needed = ["pose", *arm.joint_names, "x", "y", "z", *(QUAT if quat else ())]
        missing = [c for c in needed if c not in poses.columns]
        if missing:
            raise ProbcalError(None, f"{where}: missing columns {', '.join(missing)} (the arm's "
                                     f"joints are {', '.join(arm.joint_names)})")
        numeric = needed[1:]
        point = np.zeros(len(poses), dtype=bool)     # a point marker's row: no quaternion
        if quat:
            point = poses[list(QUAT)].isna().to_numpy().all(axis=1)
        values, hit = numeric_values(poses, numeric)
        if hit is not None and point.any():
            filled = poses.copy()
            filled.loc[point, list(QUAT)] = 1.0
            values, hit = numeric_values(filled, numeric)
            values = values.copy()
            values[point, len(numeric) - 4:] = np.nan
        if hit is not None:
            i, c = hit
            raise ProbcalError(None, f"{where}: {c} of pose "
                                     f"{_plain_text(poses['pose'].iloc[i])} is "
                                     f"{_plain_text(poses[c].iloc[i])}, not a finite number")
        hit = beyond_limits(values[:, :arm.n], arm)
        if hit is not None:
            i, j = hit
            raise ProbcalError(None, f"{where}: pose {_plain_text(poses['pose'].iloc[i])}: "
                                     f"{limits_text(arm, j, values[i, j], arm.units)}")
        if quat:
            k = numeric.index("qw")
            zero = np.linalg.norm(np.nan_to_num(values[:, k:k + 4], nan=1.0), axis=1) < 1e-12
            if zero.any():
                raise ProbcalError(None, f"{where}: pose "
                                         f"{_plain_text(poses['pose'].iloc[int(np.argmax(zero))])}"
                                         f": quaternion (qw, qx, qy, qz) has zero norm")
        ids = poses["pose"]
        bad = _missing(ids)
        if bad.any():
            raise ProbcalError(None, f"{where}: a pose id reads "
                                     f"{_plain_text(ids.iloc[int(np.argmax(bad))])}, not an id")
        again = [p for p in pd.unique(ids) if p in self._seen]
        if again:
            raise ProbcalError(None, f"{where}: pose {_plain_text(again[0])} was streamed "
                                     f"before: each pose is taken once")
        out = poses.copy()
        out[numeric] = values
        for c in ("tracker", "marker"):
            if c not in out.columns:
                out[c] = "poses"
            names = out[c]
            bad = _missing(names)
            if bad.any():
                raise ProbcalError(None, f"{where}: pose "
                                         f"{_plain_text(ids.iloc[int(np.argmax(bad))])}: {c} "
                                         f"reads {_plain_text(names.iloc[int(np.argmax(bad))])}"
                                         f", not a name")
        if quat and self.ready_:
            marker = out["marker"].astype(str).to_numpy()
            is_pose = np.array([self.marker_is_pose_.get(m, not p)
                                for m, p in zip(marker, point)])
            wrong = is_pose == point
            if wrong.any():
                i = int(np.argmax(wrong))
                raise ProbcalError(None, f"{where}: pose {_plain_text(ids.iloc[i])}: marker "
                                         f"{marker[i]!r} {'has no' if point[i] else 'has an'} "
                                         f"orientation, but {'had one' if point[i] else 'had none'}"
                                         f" in the warm-up")
        return out

    def run(self, poses: pd.DataFrame, chunk: int = 10) -> "_Online":
        """Feed a whole stream in chunks of ``chunk`` poses, then :meth:`finish`."""
        for c in chunks(poses, chunk):
            self.update(c)
        return self.finish()

    def finish(self) -> "_Online":
        """End the stream (a warm-up still waiting for rows or a joint to move ends on
        what was streamed, if that is at least ``warmup`` poses)."""
        if not self.ready_:
            n = sum(p["pose"].nunique() for p in self._buffer)
            if n < self.warmup:
                raise ProbcalError(self.template.path, f"only {n} poses streamed: the "
                                                       f"warm-up needs {self.warmup}")
            self._begin(self._warm_measurements())
        return self

    # --- setup -----------------------------------------------------------------------
    def _view(self, poses: pd.DataFrame) -> Dataset:
        return replace(self.template, poses=poses, circles=None, wrenches=None)

    def _batches(self, poses: pd.DataFrame) -> list:
        batches = measurements(self._view(poses), ["open-loop"]).pose_batches
        for tracker, marker, _, _ in batches:
            if tracker not in self.tracker_keys_ or marker not in self.marker_keys_:
                raise ProbcalError(self.template.path, f"tracker {tracker!r} / marker "
                                   f"{marker!r} first appears after the warm-up")
        return batches

    def _setup(self, meas) -> None:
        """Initial values, identifiability and the graph layout from the warm-up's
        measurements ``meas``."""
        view = self._view(pd.concat(self._buffer, ignore_index=True))
        init = initial_values(view, meas)
        self.identifiability_ = identify(meas, init, tol=self.tol)
        problem = build(meas, init, self.identifiability_.free)
        self.problem_ = problem
        self.init_ = init
        self.layout_ = problem.layout
        self.tracker_keys_ = problem.tracker_keys
        self.marker_keys_ = problem.marker_keys
        self.marker_is_pose_ = {m: problem.dims[k] == 6 for m, k in problem.marker_keys.items()}
        # estimated variables in a fixed order: DH keys, trackers, markers
        self.dh_joints_ = [j for j, k in enumerate(problem.dh_keys) if k is not None]
        self.keys_ = [problem.dh_keys[j] for j in self.dh_joints_] + \
            list(problem.tracker_keys.values()) + list(problem.marker_keys.values())

    def _threshold(self, rows: int) -> float:
        return float(chdtri(rows, 1.0 - self.alarm))

    def _record(self, rows: int, nis: float) -> Step:
        thr = self._threshold(rows)
        step = Step(chunk=len(self.steps_), n_poses=self.n_poses_, rows=rows, nis=float(nis),
                    threshold=thr, flagged=bool(np.isfinite(nis) and nis > thr))
        self.steps_.append(step)
        params, _ = self.estimate()
        h = params[["name", "estimate", "std"]].copy()
        h.insert(0, "n_poses", self.n_poses_)
        self._history.append(h)
        return step

    # --- results ---------------------------------------------------------------------
    @property
    def steps(self) -> pd.DataFrame:
        """One row per update: chunk, n_poses, rows, nis, threshold, flagged."""
        return pd.DataFrame([s.__dict__ for s in self.steps_])

    @property
    def history(self) -> pd.DataFrame:
        """Estimate and std of every parameter after every update (long table: n_poses,
        name, estimate, std; SI)."""
        self._check_ready()
        return pd.concat(self._history, ignore_index=True)

    def _check_ready(self) -> None:
        if not self.ready_:
            n = sum(p["pose"].nunique() for p in self._buffer)
            raise ProbcalError(self.template.path, f"still warming up: {n} of the "
                                                   f"{self.warmup} poses streamed, no "
                                                   f"estimate yet")

    def _state(self):
        """(free DH values per joint, trackers {name: 4x4}, markers {name: 4x4},
        tangent covariance in ``keys_`` order)."""
        raise NotImplementedError

    def estimate(self) -> tuple[pd.DataFrame, pd.DataFrame]:
        """Current estimate: a parameters table (name, kind, estimate, std, identifiable;
        SI, named as :class:`probcal.solve.Result`'s) and the covariance of the
        parameters with a standard deviation."""
        self._check_ready()
        free_vals, trackers, markers, cov_t = self._state()
        arm = self.init_.arm
        cal = arm.with_params(self.layout_.full_params(free_vals))
        names, kinds, est, blocks = [], [], [], []
        for j in self.dh_joints_:
            for c in self.layout_.free_columns(j):
                names.append(arm.param_names[c])
                kinds.append(arm.param_kinds[c])
                est.append(cal.params[c])
            blocks.append(np.eye(len(self.layout_.free_columns(j))))
        frames = [(f"tracker.{t}", trackers[t], True) for t in self.tracker_keys_] + \
            [(f"marker.{m}", markers[m], self.marker_is_pose_[m]) for m in self.marker_keys_]
        for label, T, is_pose in frames:
            fields = POSE_FIELDS if is_pose else POSE_FIELDS[:3]
            vals = np.r_[T[:3, 3], matrix_to_rpy(T[:3, :3])][:len(fields)]
            blocks.append(pose_param_jacobian(T) if is_pose else np.eye(3))
            for f, v in zip(fields, vals):
                names.append(f"{label}.{f}")
                kinds.append("length" if f in ("x", "y", "z") else "angle")
                est.append(v)
        B = block_diag(*blocks)
        cov = B @ cov_t @ B.T
        aliased = {arm.param_names[k] for k in (self.identifiability_.aliases or {})}
        ok = np.array([n not in aliased for n in names])
        std = np.where(ok, np.sqrt(np.clip(np.diag(cov), 0.0, None)), np.nan)
        params = pd.DataFrame({"name": names, "kind": kinds, "estimate": est, "std": std,
                               "identifiable": ok})
        keep = [n for n, o in zip(names, ok) if o]
        idx = np.flatnonzero(ok)
        covariance = pd.DataFrame(cov[np.ix_(idx, idx)], index=keep, columns=keep)
        return params, covariance

    @property
    def arm_(self):
        """The calibrated arm at the current estimate (held parameters at nominal)."""
        self._check_ready()
        free_vals, _, _, _ = self._state()
        return self.init_.arm.with_params(self.layout_.full_params(free_vals))


# --- ISAM2 -------------------------------------------------------------------------------
class ISAM2Calibrator(_Online):
    """Incremental smoothing (GTSAM ISAM2) over the batch graph's variables; see the
    module docstring."""

    method = "isam2"

    def __init__(self, template: Dataset, *, warmup: int = 30, alarm: float = 0.999,
                 relinearize_threshold: float = 1e-5, relinearize_skip: int = 1,
                 wildfire_threshold: float = 0.0, max_iterations: int = 20,
                 window: int | None = 10, tol: float = 1e-7):
        super().__init__(template, warmup=warmup, alarm=alarm, tol=tol)
        if window is not None:
            _check_count("window", window, 0)
        _check_count("relinearize_skip", relinearize_skip, 1)
        _check_count("max_iterations", max_iterations, 1)
        for name, v in (("relinearize_threshold", relinearize_threshold),
                        ("wildfire_threshold", wildfire_threshold)):
            if not (_is_number(v) and np.isfinite(v) and v >= 0):
                raise ProbcalError(None, f"{name} must be a finite number >= 0, got {v!r}")
        self.window = window
        self.relinearize_threshold = relinearize_threshold
        self.relinearize_skip = relinearize_skip
        self.wildfire_threshold = wildfire_threshold
        self.max_iterations = max_iterations

    def _factors(self, batches) -> list:
        p = self.problem_
        return [make_pose_factor(self.layout_, batch, p.dh_keys, self.tracker_keys_[t],
                                 self.marker_keys_[m]) for t, m, batch, _ in batches]

    def _start(self, buffered) -> list[Step]:
        params = gtsam.ISAM2Params()
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(self.wildfire_threshold)
        params.setOptimizationParams(gn)
        params.setRelinearizeThreshold(self.relinearize_threshold)
        params.relinearizeSkip = self.relinearize_skip
        params.findUnusedFactorSlots = True           # reuse the slots of folded chunks
        self.isam_ = gtsam.ISAM2(params)
        graph = gtsam.NonlinearFactorGraph()
        rows = 0
        for c in buffered:
            batches = self._batches(c)
            rows += sum(batch.dim for _, _, batch, _ in batches)
            for f in self._factors(batches):
                graph.add(f)
            self.n_poses_ += c["pose"].nunique()
        result = self.isam_.update(graph, self.problem_.values)
        self._recent = list(result.getNewFactorsIndices())  # chunk factors kept nonlinear
        self._prior = None            # slot of the linear prior of the folded chunks
        self._folded = []             # the folded chunk factors, for finish()
        self._converge()
        return [self._record(rows, np.nan)]

    def _add(self, graph: gtsam.NonlinearFactorGraph) -> None:
        """Add a chunk's factors. Every factor involves every estimated variable: the
        Bayes tree is one clique and ISAM2 re-linearizes and re-eliminates every factor it
        holds at every update. So beyond ``window`` chunks, the oldest are folded, in the
        same update, into one linear prior that replaces them: the sum of their Gaussians
        and the previous prior's at the current estimate (a HessianFactor in a
        LinearContainerFactor)."""
        n, remove = graph.size(), []
        if self.window is not None and len(self._recent) > self.window:
            old = self._recent[:len(self._recent) - self.window]
            remove = old + ([] if self._prior is None else [self._prior])
            held = self.isam_.getFactorsUnsafe()
            self._folded += [held.at(i) for i in old]
            x0 = self.isam_.calculateEstimate()
            lin = gtsam.GaussianFactorGraph()
            for i in remove:
                lin.push_back(held.at(i).linearize(x0))
            graph.add(gtsam.LinearContainerFactor(gtsam.HessianFactor(lin), x0))
            self._recent = self._recent[len(old):]
        new = list(self.isam_.update(graph, gtsam.Values(), remove).getNewFactorsIndices())
        self._recent += new[:n]
        if remove:
            self._prior = new[n]

    def _converge(self) -> None:
        """Empty updates until the estimate stops moving (relinearizing every time)."""
        prev = self._vector(self.isam_.calculateEstimate())
        for _ in range(self.max_iterations):
            self.isam_.update()
            cur = self._vector(self.isam_.calculateEstimate())
            if np.max(np.abs(cur - prev)) < 1e-12:
                break
            prev = cur

    def _vector(self, values) -> np.ndarray:
        """Every estimated variable flattened (DH vectors, 3x4 of poses, points)."""
        out = [values.atVector(self.problem_.dh_keys[j]) for j in self.dh_joints_]
        out += [values.atPose3(k).matrix()[:3].ravel() for k in self.tracker_keys_.values()]
        for m, k in self.marker_keys_.items():
            out.append(values.atPose3(k).matrix()[:3].ravel() if self.marker_is_pose_[m]
                       else np.asarray(values.atPoint3(k)))
        return np.concatenate(out)

    def _step(self, poses: pd.DataFrame) -> Step:
        batches = self._batches(poses)
        factors = self._factors(batches)
        est = self.isam_.calculateEstimate()
        lin = gtsam.GaussianFactorGraph()
        keys = []
        for f in factors:
            lin.push_back(f.linearize(est))
            keys += [k for k in f.keys() if k not in keys]
        keys = [k for k in self.keys_ if k in keys]
        ordering = gtsam.Ordering()
        for k in keys:
            ordering.push_back(k)
        A, b = lin.jacobian(ordering)                 # b = -whitened residual = innovation
        P = self._joint_covariance(keys)
        S = np.eye(len(b)) + A @ P @ A.T
        nis = float(b @ np.linalg.solve(S, b))
        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            graph.add(f)
        self._add(graph)
        self.n_poses_ += poses["pose"].nunique()
        return self._record(len(b), nis)

    def _joint_covariance(self, keys) -> np.ndarray:
        jm = self.isam_.jointMarginalCovariance(keys)
        return np.block([[jm.at(a, b) for b in keys] for a in keys])

    def finish(self) -> "ISAM2Calibrator":
        """Put the folded chunks back (nonlinear, in place of their linear prior) and
        iterate to convergence: the final estimate relinearizes all the data."""
        super().finish()
        if self._prior is not None:
            graph = gtsam.NonlinearFactorGraph()
            for f in self._folded:
                graph.add(f)
            result = self.isam_.update(graph, gtsam.Values(), [self._prior])
            self._recent = list(result.getNewFactorsIndices()) + self._recent
            self._prior, self._folded = None, []
        self._converge()
        return self

    def _state(self):
        est = self.isam_.calculateEstimate()
        p = self.problem_
        free_vals = [est.atVector(k) if k is not None else None for k in p.dh_keys]
        trackers = {t: est.atPose3(k).matrix() for t, k in self.tracker_keys_.items()}
        markers = {}
        for m, k in self.marker_keys_.items():
            if self.marker_is_pose_[m]:
                markers[m] = est.atPose3(k).matrix()
            else:
                T = np.eye(4)
                T[:3, 3] = est.atPoint3(k)
                markers[m] = T
        return free_vals, trackers, markers, self._joint_covariance(self.keys_)


# --- EKF ---------------------------------------------------------------------------------
class EKFCalibrator(_Online):
    """Extended Kalman filter (filterpy) over the parameters; see the module docstring.

    ``prior_sigma``: a dict like :data:`PRIOR_SIGMA`; ``process_noise``: per-update
    random-walk sigma as a fraction of the prior sigma (default 0: static parameters).
    """

    method = "ekf"

    def __init__(self, template: Dataset, *, warmup: int = 30, alarm: float = 0.999,
                 prior_sigma: dict | None = None, process_noise: float = 0.0,
                 tol: float = 1e-7):
        super().__init__(template, warmup=warmup, alarm=alarm, tol=tol)
        prior_sigma = dict(prior_sigma or {})
        unknown = sorted(set(prior_sigma) - set(PRIOR_SIGMA))
        if unknown:
            raise ProbcalError(None, f"prior_sigma: unknown key(s) {', '.join(unknown)} (use "
                                     f"{', '.join(PRIOR_SIGMA)})")
        for key, v in prior_sigma.items():
            if not (_is_number(v) and np.isfinite(v) and v > 0):
                raise ProbcalError(None, f"prior_sigma[{key!r}] must be a positive number "
                                         f"(SI), got {v!r}")
        self.prior_sigma = {**PRIOR_SIGMA, **prior_sigma}
        if not (_is_number(process_noise) and np.isfinite(process_noise) and process_noise >= 0):
            raise ProbcalError(None, f"process_noise must be a finite number >= 0, got "
                                     f"{process_noise!r}")
        self.process_noise = float(process_noise)

    def _start(self, buffered) -> list[Step]:
        arm, lay, ps = self.init_.arm, self.layout_, self.prior_sigma
        x0, sig, self.slices_, self.poses_ = [], [], {}, {}
        at = 0

        def slot(label, values, sigmas):
            nonlocal at
            self.slices_[label] = slice(at, at + len(values))
            at += len(values)
            x0.extend(values)
            sig.extend(sigmas)

        self.dh_cols_ = np.concatenate([lay.free_columns(j) for j in self.dh_joints_])
        slot("dh", arm.params[self.dh_cols_],
             [ps["length"] if arm.param_kinds[c] == "length" else ps["angle"]
              for c in self.dh_cols_])
        frame_sig = [ps["frame_angle"]] * 3 + [ps["frame_position"]] * 3
        for t in self.tracker_keys_:
            self.poses_[f"t:{t}"] = self.init_.trackers[t].copy()
            slot(f"t:{t}", np.zeros(6), frame_sig)
        for m in self.marker_keys_:
            if self.marker_is_pose_[m]:
                self.poses_[f"m:{m}"] = self.init_.markers[m].copy()
                slot(f"m:{m}", np.zeros(6), frame_sig)
            else:
                slot(f"m:{m}", self.init_.markers[m][:3, 3], [ps["frame_position"]] * 3)
        D = at
        kf = ExtendedKalmanFilter(dim_x=D, dim_z=1)     # R is passed with every chunk
        kf.x = np.asarray(x0, dtype=float)
        kf.P = np.diag(np.square(sig))
        kf.F = np.eye(D)
        kf.Q = np.diag(np.square(self.process_noise * np.asarray(sig)))
        self.kf_ = kf
        return [self._step(c) for c in buffered]

    def _frames(self, x):
        trackers = {t: self.poses_[f"t:{t}"]
                    @ gtsam.Pose3.Expmap(x[self.slices_[f"t:{t}"]]).matrix()
                    for t in self.tracker_keys_}
        markers = {}
        for m in self.marker_keys_:
            s = self.slices_[f"m:{m}"]
            if self.marker_is_pose_[m]:
                markers[m] = self.poses_[f"m:{m}"] @ gtsam.Pose3.Expmap(x[s]).matrix()
            else:
                T = np.eye(4)
                T[:3, 3] = x[s]
                markers[m] = T
        return trackers, markers

    def _free_values(self, x) -> list:
        vals = [None] * self.init_.arm.n
        at = self.slices_["dh"].start
        for j in self.dh_joints_:
            n = len(self.layout_.free_columns(j))
            vals[j] = x[at:at + n]
            at += n
        return vals

    def _linearize(self, batches):
        """Whitened residual (m,) and its Jacobian (m, D) at the current state."""
        x = self.kf_.x
        arm = self.init_.arm.with_params(self.layout_.full_params(self._free_values(x)))
        trackers, markers = self._frames(x)
        rs, Hs = [], []
        for t, m, batch, _ in batches:
            r, (J_par, J_trk, J_mk) = pose_residuals(arm, batch, trackers[t], markers[m])
            H = np.zeros((len(r), len(x)))
            H[:, self.slices_["dh"]] = J_par[:, self.dh_cols_]
            H[:, self.slices_[f"t:{t}"]] = J_trk
            H[:, self.slices_[f"m:{m}"]] = J_mk
            rs.append(r)
            Hs.append(H)
        return np.concatenate(rs), np.vstack(Hs)

    def _step(self, poses: pd.DataFrame) -> Step:
        batches = self._batches(poses)
        kf = self.kf_
        kf.predict()
        r, H = self._linearize(batches)
        m = len(r)
        # measurement z = whitened positions; h(x) - z = r(x), so z - h(x) = -r
        kf.update(np.zeros(m), lambda _x: H, lambda _x: r, R=np.eye(m))
        nis = float(kf.y @ kf.SI @ kf.y)
        self._reset()
        self.n_poses_ += poses["pose"].nunique()
        return self._record(m, nis)

    def _reset(self) -> None:
        """Fold every Pose3 tangent into its reference pose; carry P by Exp's Jacobian."""
        kf = self.kf_
        G = np.eye(len(kf.x))
        for label, T in self.poses_.items():
            s = self.slices_[label]
            xi = kf.x[s].copy()
            G[s, s] = gtsam.Pose3.ExpmapDerivative(xi)
            self.poses_[label] = T @ gtsam.Pose3.Expmap(xi).matrix()
            kf.x[s] = 0.0
        kf.P = G @ kf.P @ G.T

    def _state(self):
        x = self.kf_.x
        trackers, markers = self._frames(x)
        return self._free_values(x), trackers, markers, self.kf_.P.copy()


def run_online(dataset: Dataset, method: str = "isam2", chunk: int = 10, **options) -> _Online:
    """Stream ``dataset.poses`` in chunks of ``chunk`` poses through ``method`` (``isam2``
    or ``ekf``; ``options`` go to its class) and return the finished estimator."""
    import inspect
    classes = {"isam2": ISAM2Calibrator, "ekf": EKFCalibrator}
    if method not in classes:
        raise ProbcalError(None, f"unknown online method {method!r} (use isam2 or ekf)")
    known = [k for k in inspect.signature(classes[method]).parameters if k != "template"]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ProbcalError(None, f"unknown option(s) {', '.join(unknown)} for {method} (it "
                                 f"takes {', '.join(known)})")
    from probcal.dataset import as_dataset
    dataset = as_dataset(dataset)
    if dataset.poses is None:
        raise ProbcalError(dataset.path, "online calibration needs open-loop poses")
    return classes[method](dataset, **options).run(dataset.poses, chunk)
