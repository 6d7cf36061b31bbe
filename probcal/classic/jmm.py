"""Jacobian measurement method (JMM), the seed paper's closed form.

The arm's endpoint is clamped to a wrist force/torque sensor (frame F) at one
configuration q; each trial k applies joint torques and records them with the wrench
``w_k = [f; m]`` the endpoint exerts on the sensor (F coordinates, about F's origin).
Static equilibrium: ``tau_k = J^T w_k + c`` with ``J`` (6, n) the Jacobian of the last
link's twist ``[v at F's origin; omega]`` in F coordinates (as
:func:`probcal.model.kinematics.geometric_jacobian`) and ``c`` (n,) constant torques
(gravity and bias).

Matrix shapes, as in the paper: ``T`` (n, k) joint torques and ``W`` (6, k) wrenches, a
column per trial, so ``T = J^T W + c 1^T``. The constant is eliminated by differences
``dT = J^T dW`` (dT (n, m), dW (6, m)):
- ``"lsq"`` (default): c as an extra unknown, ``T = [J^T c] [W; 1^T]`` by least squares.
  That equals centring every trial on the trial mean (dT = T - mean, dW = W - mean; m = k),
  then ``c = mean(T) - J^T mean(W)``. Uses every trial.
- ``"pairs"`` (paper eqs. 4-6): +/- torque pairs, ``dT = tau_+ - tau_-`` (m = k/2).
- ``"bias"`` (paper eqs. 13-15): subtract a trial with no applied torque (m = k - 1),
  ``c = tau_0 - J^T w_0``.
Then (r = min(n, 6) independent differences needed):
- n >= 6: ``J^T = dT dW^-1`` (eq. 8, m = 6) or ``J^T = dT dW^T (dW dW^T)^-1`` (m > 6).
  For n = 7 the servoed joint's read torque is one of the rows; nothing else changes.
- n < 6 (eq. 12, 5 DOF): the arm exerts only an n-dimensional family of wrenches, so dW
  has rank n and J is fixed only within the wrenches' span. ``J = dW (dW^T dW)^-1 dT^T``
  (m = n) is the minimum-norm solution of ``dW^T J = dT^T`` (J's columns in the span of
  the wrenches): exact when the wrenches lie in the span of J's columns, otherwise J's
  part outside the wrenches' span is set to zero. For m > n the same with dW replaced by
  its best rank-n approximation (truncated SVD). When the wrench noise is given and the
  differences carry more than n directions above it (wrenches with parts in null(J^T):
  a preload that varies between trials, a compliant clamp), those directions are data,
  not noise: J is then solved on every direction above the noise floor (all 6: plain
  least squares), as for n >= 6.

A revolute column ``[v; omega]`` is the axis direction ``omega/|omega|`` through the point
``omega x v / |omega|^2`` (the axis point nearest F's origin; v = p x omega for an axis
through p). A prismatic column is the direction ``v/|v|``. |omega| (|v|) is 1 for an
exact Jacobian, and the pitch ``omega . v / |omega|^2`` is 0; both are diagnostics.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from probcal.classic.cpa import reading_tolerance
from probcal.errors import CalibrationError
from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.spatial import cross, invert_transform

GRAVITY_METHODS = ("lsq", "pairs", "bias")
WRENCH_COLUMNS = ("fx", "fy", "fz", "mx", "my", "mz")
DEFAULT_MAX_COND = 1e8


@dataclass(frozen=True, eq=False)
class JacobianFit:
    """A measured Jacobian (SI) and its diagnostics."""

    J: np.ndarray                  # (6, n) [v at F's origin; omega] in F coordinates
    c: np.ndarray                  # (n,) constant torques (gravity + bias)
    residuals: np.ndarray          # (n, k) T - J^T W - c 1^T
    method: str                    # "lsq" | "pairs" | "bias"
    n_differences: int             # independent differences (k - 1, k/2 or k - 1)
    wrench_singular_values: np.ndarray  # of dW (6, m), descending
    wrench_cond: float             # s_1 / s_r of dW (r = min(n, 6))
    jacobian_cond: float           # s_1 / s_r of J
    excess_rank: float             # n < 6: s_{n+1} / s_1 of dW (0 if the wrenches are rank n)
    rank: int = 0                  # directions of dW solved on (n < 6: n, or more above noise)

    @property
    def rms(self) -> np.ndarray:
        """(n,) RMS torque residual of each joint."""
        return np.sqrt(np.mean(self.residuals ** 2, axis=1))


@dataclass(frozen=True, eq=False)
class ScrewAxes:
    """Joint axes from a Jacobian's columns, in the Jacobian's frame F (SI)."""

    directions: np.ndarray   # (n, 3) unit
    points: np.ndarray       # (n, 3) axis point nearest F's origin (zeros for prismatic)
    norms: np.ndarray        # (n,) |omega| (revolute) or |v| (prismatic); 1 when exact
    pitches: np.ndarray      # (n,) omega.v/|omega|^2, m/rad (0 when exact); nan prismatic

    def lines(self):
        """The axes as :class:`probcal.model.lines.Line` objects, base to tip."""
        from probcal.model.lines import Line
        return [Line(d.copy(), p.copy()) for d, p in zip(self.directions, self.points)]


# --- differencing and the solve --------------------------------------------------------
def difference_trials(T, W, method: str = "lsq", *, pairs=None, bias_trial: int = 0,
                      file=None):
    """Eliminate c: returns (dT (n, m), dW (6, m)) for ``method`` (module docstring).

    ``pairs``: list of (plus, minus) column indices (default (0, 1), (2, 3), ...);
    ``bias_trial``: column index of the trial with no applied torque.
    """
    k = T.shape[1]
    if method == "lsq":
        return T - T.mean(axis=1, keepdims=True), W - W.mean(axis=1, keepdims=True)
    if method == "pairs":
        if pairs is None:
            if k % 2:
                raise CalibrationError(file, f"{k} trials cannot form +/- pairs (odd count); "
                                       f"give the pairs or use the least-squares bias")
            pairs = [(i, i + 1) for i in range(0, k, 2)]
        idx = np.asarray(pairs, dtype=int).reshape(-1, 2)
        if idx.size and (idx.min() < 0 or idx.max() >= k):
            raise CalibrationError(file, f"trial pairs refer to trials outside 1..{k}")
        return T[:, idx[:, 0]] - T[:, idx[:, 1]], W[:, idx[:, 0]] - W[:, idx[:, 1]]
    if method == "bias":
        if not 0 <= bias_trial < k:
            raise CalibrationError(file, f"bias trial {bias_trial + 1} is outside 1..{k}")
        rest = np.delete(np.arange(k), bias_trial)
        return T[:, rest] - T[:, [bias_trial]], W[:, rest] - W[:, [bias_trial]]
    raise CalibrationError(file, f"unknown gravity elimination {method!r} "
                           f"(use one of: {', '.join(GRAVITY_METHODS)})")


def noise_floor(m: int) -> float:
    """Largest singular value expected of an (6, m) matrix of unit noise."""
    return float(np.sqrt(m) + np.sqrt(6.0))


def wrench_directions(W, wrench_sigma, method: str = "lsq") -> int:
    """How many directions the trials' wrench differences (``W`` (6, k), SI) span above
    their noise (``wrench_sigma`` (6,)): whitened singular values above the noise floor.
    For n < 6 the seed's model says n (the arm exerts an n-dimensional family); more means
    the wrenches have parts that reach no joint."""
    W = np.asarray(W, dtype=float)
    _, dW = difference_trials(np.zeros((1, W.shape[1])), W, method)
    sw = _whitened_singular_values(dW, wrench_sigma, method)
    return int(np.sum(sw >= noise_floor(dW.shape[1])))


def _whitened_singular_values(dW, wrench_sigma, method: str) -> np.ndarray:
    """Singular values of the wrench differences ``dW`` (6, m) in units of their noise
    (a difference of two trials has sqrt(2) times a trial's)."""
    sig = np.asarray(wrench_sigma, dtype=float).reshape(6)
    noise = 1.0 if method == "lsq" else np.sqrt(2.0)
    return np.linalg.svd(dW / (sig[:, None] * noise), compute_uv=False)


def _cond(s, r):
    return float(s[0] / s[r - 1]) if s[r - 1] > 0 else float("inf")


def jacobian_from_wrenches(T, W, *, method: str = "lsq", pairs=None, bias_trial: int = 0,
                           max_cond: float = DEFAULT_MAX_COND, wrench_sigma=None,
                           rank: int | None = None,
                           file: str | Path | None = None) -> JacobianFit:
    """The Jacobian from joint torques ``T`` (n, k) and wrenches ``W`` (6, k), SI.

    ``wrench_sigma`` (6,) (N, N m): per-component noise of W. When given, the smallest
    needed singular value of the whitened differences must rise above the noise floor
    (about sqrt(m) + sqrt(6) for unit noise), else the data cannot fix J in that
    direction; and for n < 6, J is solved on every direction above it (module docstring).
    ``rank``: the number of directions of the differences to solve on instead (n < 6; at
    least n, at most 6). Raises CalibrationError naming ``file`` for too few or dependent
    trials and for a singular configuration (condition number of dW or J above
    ``max_cond``).
    """
    T = np.atleast_2d(np.asarray(T, dtype=float))
    W = np.asarray(W, dtype=float)
    n, k = T.shape
    if W.shape != (6, k):
        raise CalibrationError(file, f"wrenches must be (6, {k}) for {k} trials, got {W.shape}")
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(W))):
        raise CalibrationError(file, "torques or wrenches are not finite")
    dT, dW = difference_trials(T, W, method, pairs=pairs, bias_trial=bias_trial, file=file)
    m = dT.shape[1]
    r = min(n, 6)
    rank_needed = m - 1 if method == "lsq" else m   # centring removes one dimension
    if rank_needed < r:
        raise CalibrationError(file, f"{k} trials give {rank_needed} independent wrench "
                               f"differences ({method}); a {n}-joint Jacobian needs at least {r}")
    U, s, Vt = np.linalg.svd(dW, full_matrices=False)
    cond = _cond(s, r)
    if not cond <= max_cond:
        raise CalibrationError(file, f"the wrenches span fewer than {r} independent directions "
                               f"(condition number {cond:.3g} > {max_cond:.3g}): the "
                               f"configuration is singular or the trials are not independent")
    sw = None
    if wrench_sigma is not None:
        sw = _whitened_singular_values(dW, wrench_sigma, method)
        floor = noise_floor(m)
        if sw[r - 1] < floor:
            raise CalibrationError(
                file, f"the wrenches leave a direction at the noise level (whitened singular "
                      f"value {sw[r - 1]:.3g} < noise floor {floor:.3g}; condition number "
                      f"{cond:.3g}): the configuration is singular or the applied torques too "
                      f"small")
    if rank is None:                                  # r: the seed's rank, min(n, 6)
        rank = r if sw is None else int(np.sum(sw >= floor))
    rank = min(max(int(rank), r), 6, rank_needed)
    if rank > r:
        # least squares on the whitened directions above the noise:
        # dT = (J^T D) (D^-1 dW), D = diag(wrench_sigma)
        sig = np.ones(6) if wrench_sigma is None else \
            np.asarray(wrench_sigma, dtype=float).reshape(6)
        Uw, s_w, Vtw = np.linalg.svd(dW / sig[:, None], full_matrices=False)
        Jt = dT @ (Vtw[:rank].T / s_w[:rank]) @ Uw[:, :rank].T / sig[None, :]
    else:
        # J^T = dT dW_r^+ with dW_r the rank-r truncation: eq. 8 / least squares for
        # n >= 6, eq. 12 for n < 6
        Jt = dT @ ((Vt[:r].T / s[:r]) @ U[:, :r].T)  # (n, 6)
    J = Jt.T
    sJ = np.linalg.svd(J, compute_uv=False)
    jcond = _cond(sJ, r)
    if not jcond <= max_cond:
        raise CalibrationError(file, f"the measured Jacobian is singular (condition number "
                               f"{jcond:.3g} > {max_cond:.3g}): a singular configuration")
    if method == "bias":
        c = T[:, bias_trial] - Jt @ W[:, bias_trial]
    else:
        c = (T - Jt @ W).mean(axis=1)
    res = T - Jt @ W - c[:, None]
    excess = float(s[r] / s[0]) if r < len(s) else 0.0
    return JacobianFit(J=J, c=c, residuals=res, method=method, n_differences=rank_needed,
                       wrench_singular_values=s, wrench_cond=cond, jacobian_cond=jcond,
                       excess_rank=excess, rank=rank)


def jacobian_from_velocities(qdot, twists, *, max_cond: float = DEFAULT_MAX_COND,
                             file: str | Path | None = None) -> np.ndarray:
    """The velocity-sensing variant: ``xdot = J qdot`` for k samples.

    ``qdot`` (k, n) joint rates, ``twists`` (6, k) measured ``[v at F's origin; omega]``
    (F coordinates); returns J (6, n) = twists qdot (qdot^T qdot)^-1 (least squares).
    """
    Q = np.asarray(qdot, dtype=float)
    X = np.asarray(twists, dtype=float)
    if Q.ndim != 2 or X.shape != (6, Q.shape[0]):
        raise CalibrationError(file, f"qdot must be (k, n) and twists (6, k); got {Q.shape} "
                               f"and {X.shape}")
    k, n = Q.shape
    if k < n:
        raise CalibrationError(file, f"{k} velocity samples; a {n}-joint Jacobian needs "
                               f"at least {n}")
    s = np.linalg.svd(Q, compute_uv=False)
    cond = _cond(s, n)
    if not cond <= max_cond:
        raise CalibrationError(file, f"the joint rates are not independent (condition number "
                               f"{cond:.3g} > {max_cond:.3g})")
    Jt, *_ = np.linalg.lstsq(Q, X.T, rcond=None)
    return Jt.T


def jacobian_to_axes(J, joint_types) -> ScrewAxes:
    """Screw axes (in J's frame F) from the columns of J (6, n); see the module docstring."""
    J = np.asarray(J, dtype=float)
    v, om = J[:3].T, J[3:].T                      # (n, 3)
    pris = np.array([t == "prismatic" for t in joint_types])
    if len(pris) != J.shape[1]:
        raise ValueError(f"{len(pris)} joint types for a Jacobian with {J.shape[1]} columns")
    nom = np.linalg.norm(om, axis=1)
    nv = np.linalg.norm(v, axis=1)
    norms = np.where(pris, nv, nom)
    safe = np.where(norms > 0, norms, 1.0)
    dirs = np.where(pris[:, None], v, om) / safe[:, None]
    om2 = np.where(nom > 0, nom, 1.0) ** 2
    points = np.where(pris[:, None], 0.0, cross(om, v) / om2[:, None])
    pitches = np.where(pris, np.nan, np.sum(om * v, axis=1) / om2)
    return ScrewAxes(directions=dirs, points=points, norms=norms, pitches=pitches)


# --- the pipeline ----------------------------------------------------------------------
@dataclass(eq=False)
class JMMResult:
    """The closed-form JMM calibration (SI).

    ``arm``: DH model from the axes; ``sensor2base``: pose of the F/T sensor frame F in
    frame 0 (docs/format.md's ``ft_sensor``); ``sensor2last``: F in the last link frame n at
    the clamped configuration ``q``; ``fit``: the measured Jacobian; ``axes`` and ``lines``:
    the joint axes in F.
    """

    arm: Arm
    sensor2base: np.ndarray
    sensor2last: np.ndarray
    q: np.ndarray
    fit: JacobianFit
    axes: ScrewAxes
    lines: list
    conversion: object = None   # the lines_to_arm result

    @property
    def J(self) -> np.ndarray:
        return self.fit.J


def _file(dataset, name):
    path = getattr(dataset, "path", None)
    return str(Path(path) / name) if path is not None else name


def jmm_calibrate(dataset, template_arm: Arm | None = None, *, method: str = "lsq",
                  pairs=None, bias_trial=None, max_cond: float = DEFAULT_MAX_COND,
                  noise_floor: bool = True, config_tol: float | None = None,
                  **lines_kw) -> JMMResult:
    """Closed-form JMM on ``dataset.wrenches``: J, its screw axes, then DH by lines_to_arm.

    Rows are trials at one clamped configuration (joint readings equal within
    ``config_tol``, default 1e-6 + 6 joint sigmas). ``pairs`` are (plus, minus) trial
    labels, ``bias_trial`` the label of the no-torque trial (default the first row).
    ``noise_floor`` checks the wrenches against the dataset's wrench sigmas.
    ``template_arm`` (default the dataset's nominal) gives joint types and the conventions
    lines cannot fix; ``lines_kw`` go to :func:`probcal.model.lines.lines_to_arm`
    (``parallel`` defaults to the template's :func:`~probcal.model.lines.nominally_parallel`
    links).
    """
    file = _file(dataset, "wrenches.csv")
    df = getattr(dataset, "wrenches", None)
    if df is None or len(df) == 0:
        raise CalibrationError(file, "no wrench measurements for JMM")
    arm = template_arm if template_arm is not None else dataset.arm
    names = arm.joint_names
    tau_cols = [f"tau_{n}" for n in names]
    missing = [c for c in [*names, *tau_cols, *WRENCH_COLUMNS] if c not in df.columns]
    if missing:
        raise CalibrationError(file, f"missing columns {', '.join(missing)}")
    sensors = getattr(dataset, "sensors", None)
    config_tol = reading_tolerance(arm, sensors, config_tol)
    Q = df[names].to_numpy(dtype=float)
    spread = np.ptp(Q, axis=0)
    if np.any(spread > config_tol):
        j = int(np.argmax(spread / config_tol))
        raise CalibrationError(file, f"joint {names[j]} changes by {spread[j]:.3g} between "
                               f"trials; JMM needs one clamped configuration")
    q = Q.mean(axis=0)
    T = df[tau_cols].to_numpy(dtype=float).T
    W = df[list(WRENCH_COLUMNS)].to_numpy(dtype=float).T
    labels = [str(t) for t in df["trial"]] if "trial" in df.columns else \
        [str(i + 1) for i in range(len(df))]

    def index(label):
        try:
            return labels.index(str(label))
        except ValueError:
            raise CalibrationError(file, f"no trial {label} among the {len(labels)} "
                                   f"trials") from None

    pair_idx = None if pairs is None else [(index(a), index(b)) for a, b in pairs]
    bias_idx = 0 if bias_trial is None else index(bias_trial)
    wsig = None
    if noise_floor and sensors is not None and sensors.wrenches:
        fs, ms = sensors.wrenches.get("force_sigma"), sensors.wrenches.get("moment_sigma")
        if fs and ms:
            wsig = np.array([fs] * 3 + [ms] * 3, dtype=float)
    fit = jacobian_from_wrenches(T, W, method=method, pairs=pair_idx, bias_trial=bias_idx,
                                 max_cond=max_cond, wrench_sigma=wsig, file=file)
    from probcal.model.lines import DEFAULT_HAYATI_ANGLE, lines_to_arm, nominally_parallel
    types = [j.type for j in arm.joints]
    axes = jacobian_to_axes(fit.J, types)
    lines = axes.lines()
    try:
        lines_kw.setdefault("parallel", nominally_parallel(arm, lines_kw.get(
            "hayati_angle", DEFAULT_HAYATI_ANGLE)))
        conv = lines_to_arm(lines, q, types, names, template=arm, **lines_kw)
    except ValueError as e:
        raise CalibrationError(file, f"the measured axes give no arm: {e}") from None
    base2sensor = np.asarray(conv.base2world, dtype=float)
    sensor2base = invert_transform(base2sensor)
    sensor2last = invert_transform(kin.forward(conv.arm, q)[0]) @ sensor2base
    return JMMResult(arm=conv.arm, sensor2base=sensor2base, sensor2last=sensor2last, q=q,
                     fit=fit, axes=axes, lines=lines, conversion=conv)
