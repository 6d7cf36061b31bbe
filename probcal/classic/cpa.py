"""Circle point analysis (CPA), the seed paper's closed form.

One joint is swept at a time while a tracker measures a marker on the last link. For a
revolute joint the marker traces a circle: a least-squares plane (SVD), the points
projected into it, an algebraic circle (Pratt) refined to the geometric (orthogonal
distance) circle by Gauss-Newton; the joint axis is the plane normal through the circle
centre. A prismatic joint's marker traces a line (SVD), whose direction is the axis.

Conventions:
- Points are (N, 3) in the tracker frame, metres; readings (N,) of the swept joint (rad
  or m). Every returned vector is in the tracker frame.
- An axis direction is signed by the right-hand rule: with increasing reading the marker
  turns counter-clockwise about +direction (revolute), or moves along +direction
  (prismatic).
- ``basis`` rows ``u, v, w`` are a right-handed frame with ``w`` the signed axis direction.
  A line's uncertainty is the (4, 4) covariance ``line_cov`` of ``[tilt_u, tilt_v, off_u,
  off_v]``: the direction ``w + tilt_u u + tilt_v v`` (rad) through ``point + off_u u +
  off_v v`` (m).
- The revolute fit's covariance ``cov`` (6, 6) is over ``[centre x, y, z, tilt_u, tilt_v,
  radius]``, ``sigma^2 (J^T J)^-1`` with J the Jacobian of the 3-D residuals (out of plane,
  radial) of every point; sigma is the given point sigma or else the residual estimate.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from probcal.errors import CalibrationError
from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.spatial import cross, invert_transform

_COLLINEAR_TOL = 1e-9     # relative second singular value of a sweep's spread
_IDENTICAL_TOL = 1e-12    # relative distance below which two points are the same point


@dataclass(frozen=True, eq=False)
class SweepFit:
    """One sweep's fitted joint axis (tracker frame, SI). See the module conventions."""

    joint: str
    joint_type: str            # 'revolute' | 'prismatic'
    direction: np.ndarray      # (3,) unit, signed axis direction (= the circle normal)
    point: np.ndarray          # (3,) circle centre (revolute) or points' centroid (prismatic)
    radius: float              # circle radius (m); nan for a line
    basis: np.ndarray          # (3, 3) rows u, v, direction (right-handed)
    residuals: np.ndarray      # (N, 2): revolute [out of plane, radial]; line [along u, along v]
    positions: np.ndarray      # (N,) angle about the axis from u (rad) / distance along it (m)
    phase: float               # positions ~= readings + phase (angles wrapped)
    scale: float               # fitted d(position)/d(reading), 1 for a consistent joint
    reading_residuals: np.ndarray  # (N,) positions - readings - phase (wrapped to +-pi)
    span: float                # range of the swept joint's readings (rad or m)
    sigma: float               # point sigma behind the covariances (nan if unknown)
    line_cov: np.ndarray       # (4, 4) [tilt_u, tilt_v, off_u, off_v]; nan if sigma unknown
    cov: np.ndarray | None = None  # revolute (6, 6) [centre xyz, tilt_u, tilt_v, radius]
    marker: str | None = None
    tracker: str | None = None

    @property
    def centre(self) -> np.ndarray:
        return self.point

    @property
    def normal(self) -> np.ndarray:
        return self.direction

    @property
    def n_points(self) -> int:
        return len(self.residuals)

    @property
    def out_of_plane(self) -> np.ndarray:
        return self.residuals[:, 0]

    @property
    def radial(self) -> np.ndarray:
        return self.residuals[:, 1]

    @property
    def rms(self) -> float:
        """RMS of the points' distances from the fitted circle (or line), m."""
        return float(np.sqrt(np.mean(np.sum(self.residuals ** 2, axis=1))))

    @property
    def axis_sigma(self) -> float:
        """Standard deviation of the axis direction (rad): the largest of its two tilts."""
        C = self.line_cov[:2, :2]
        if not np.all(np.isfinite(C)):
            return float("nan") if np.any(np.isnan(C)) else float("inf")
        return float(np.sqrt(np.max(np.linalg.eigvalsh(C))))

    @property
    def circle2tracker(self) -> np.ndarray:
        """4x4 pose of the circle frame (origin at the centre, z along the axis)."""
        T = np.eye(4)
        T[:3, :3] = self.basis.T
        T[:3, 3] = self.point
        return T

    @property
    def line(self):
        """The axis as a :class:`probcal.model.lines.Line`."""
        from probcal.model.lines import Line
        return Line(self.direction.copy(), self.point.copy())

    def point_at(self, reading: float) -> np.ndarray:
        """The marker's position (tracker frame) predicted at a reading of the swept joint."""
        u, v, w = self.basis
        if self.joint_type == "prismatic":
            return self.point + w * (reading + self.phase)
        ang = reading + self.phase
        return self.point + self.radius * (np.cos(ang) * u + np.sin(ang) * v)


# --- helpers -------------------------------------------------------------------------
def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def _check_inputs(points, readings, joint, file, minimum):
    points = np.asarray(points, dtype=float)
    readings = np.asarray(readings, dtype=float).reshape(-1)
    where = f"sweep {joint}"
    if points.ndim != 2 or points.shape[1] != 3:
        raise CalibrationError(file, f"{where}: points must be (N, 3), got {points.shape}")
    if len(readings) != len(points):
        raise CalibrationError(file, f"{where}: {len(points)} points but {len(readings)} readings")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(readings))):
        raise CalibrationError(file, f"{where}: points or readings are not finite")
    if len(points) < minimum:
        raise CalibrationError(file, f"{where}: {len(points)} points; a "
                               f"{'circle' if minimum == 3 else 'line'} needs at least {minimum}")
    spread = np.ptp(points, axis=0).max()
    from scipy.spatial import cKDTree
    pairs = cKDTree(points).query_pairs(max(spread, 1e-300) * _IDENTICAL_TOL)
    if spread == 0.0 or pairs:
        i, j = sorted(min(pairs)) if pairs else (0, 1)
        raise CalibrationError(file, f"{where}: points {i + 1} and {j + 1} are identical "
                               f"({points[i].tolist()}); each point must be a distinct position")
    if np.ptp(readings) == 0.0:
        raise CalibrationError(file, f"{where}: the swept joint's reading does not change")
    return points, readings


def _right_handed(u, w):
    u = u - w * (u @ w)
    u = u / np.linalg.norm(u)
    return np.stack([u, cross(w, u), w])


def _pratt(xy: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Pratt's algebraic circle (Chernov's SVD form): (centre (2,), radius), None if a line."""
    mean = xy.mean(axis=0)
    X = xy - mean
    s0 = np.sqrt(np.mean(np.sum(X ** 2, axis=1)))
    X = X / s0
    M = np.column_stack([np.sum(X ** 2, axis=1), X, np.ones(len(X))])
    _, s, Vt = np.linalg.svd(M, full_matrices=len(M) < 4)       # Vt 4 x 4, no N x N U
    s = np.concatenate([s, np.zeros(4 - len(s))])
    if s[3] <= 1e-12 * s[0]:
        A = Vt[3]
    else:
        Y = Vt.T @ np.diag(s) @ Vt
        Binv = np.array([[0, 0, 0, -0.5], [0, 1, 0, 0], [0, 0, 1, 0], [-0.5, 0, 0, 0]])
        ev, V = np.linalg.eigh(Y @ Binv @ Y)
        k = np.flatnonzero(ev > 0)
        if len(k) == 0:
            return None
        A = np.linalg.solve(Y, V[:, k[np.argmin(ev[k])]])
    if abs(A[0]) <= 1e-12 * np.linalg.norm(A):
        return None
    centre = -A[1:3] / (2.0 * A[0])
    rad2 = (A[1] ** 2 + A[2] ** 2 - 4.0 * A[0] * A[3]) / (4.0 * A[0] ** 2)
    return centre * s0 + mean, float(np.sqrt(max(rad2, 0.0)) * s0)


def _geometric_circle(xy, centre, radius):
    """Orthogonal-distance circle in the plane by Gauss-Newton (scipy 'lm')."""
    def fun(p):
        return np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]) - p[2]

    def jac(p):
        d = xy - p[:2]
        rho = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-300)
        return np.column_stack([-d[:, 0] / rho, -d[:, 1] / rho, -np.ones(len(xy))])

    from scipy.optimize import least_squares
    sol = least_squares(fun, np.array([*centre, radius]), jac=jac, method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    return sol.x[:2], float(abs(sol.x[2]))


def circle_residuals(points, centre, basis, radius):
    """3-D residuals (N, 2) [out of plane, radial] of points from a circle.

    ``basis`` rows u, v, w (w the normal); the radial residual is the in-plane distance
    from the centre minus the radius.
    """
    d = np.asarray(points, dtype=float) - centre
    h = d @ basis[2]
    rho = np.hypot(d @ basis[0], d @ basis[1])
    return np.column_stack([h, rho - radius])


def circle_jacobian(points, centre, basis, radius):
    """d residuals / d[centre xyz, tilt_u, tilt_v, radius]: (N, 2, 6).

    A tilt moves the normal to ``w + tilt_u u + tilt_v v`` (first order).
    """
    u, v, w = basis
    d = np.asarray(points, dtype=float) - centre
    h = d @ w
    inplane = d - h[:, None] * w
    rho = np.maximum(np.linalg.norm(inplane, axis=1), 1e-300)
    what = inplane / rho[:, None]
    N = len(d)
    J = np.zeros((N, 2, 6))
    J[:, 0, :3] = -w
    J[:, 0, 3] = d @ u
    J[:, 0, 4] = d @ v
    J[:, 1, :3] = -what
    J[:, 1, 3] = -h * (what @ u)
    J[:, 1, 4] = -h * (what @ v)
    J[:, 1, 5] = -1.0
    return J


def _sigma(point_sigma, residuals, n_params):
    if point_sigma is not None:
        return float(point_sigma)
    dof = residuals.size - n_params
    if dof <= 0:
        return float("nan")
    return float(np.sqrt(np.sum(residuals ** 2) / dof))


#: a sweep whose axis direction is known worse than this (rad), at the larger of the stated
#: point sigma and the points' scatter, is refused by the graph: its circle factor's
#: linearization no longer holds, so the covariance would be made up
#: (sarcos5, ideal profile, 12 seeds: sweeps of 10 % of the range, largest axis sigma
#: 1.8-5.0 deg, NEES/dof 0.7-1.6; of 6 %, 4.5-7.4 deg, NEES/dof 0.9-19, the three above
#: 7 deg at 1.1, 3.7 and 19; a marker 0.2 mm from the axis, 9.6 deg)
MAX_AXIS_SIGMA = np.radians(6.0)


def poorly_determined(fit: SweepFit, limit: float = MAX_AXIS_SIGMA) -> str | None:
    """Why the sweep's axis is too uncertain for a linearized covariance (its direction's
    sigma, at the fit's point sigma, above ``limit``, or not finite), or None. The fit needs
    a point sigma (given, or from the points' scatter)."""
    s = fit.axis_sigma
    if s <= limit:
        return None
    if fit.joint_type == "revolute":
        what = (f"an arc of {np.degrees(fit.span):.3g} deg at {1e3 * fit.radius:.3g} mm from "
                f"the axis")
    else:
        what = f"a travel of {1e3 * fit.span:.3g} mm"
    known = f"to {np.degrees(s):.2g} deg only" if np.isfinite(s) else "not at all"
    return (f"sweep {fit.joint}: its {fit.n_points} points ({what}, point sigma "
            f"{1e3 * fit.sigma:.2g} mm) give the axis direction {known}, more than "
            f"{np.degrees(limit):.3g} deg: too poorly for a linearized covariance (sweep a "
            f"longer arc, put the marker farther from the axis, add points, or leave the "
            f"sweep's rows out)")


def _check_precision(fit: SweepFit, max_axis_sigma, file):
    if max_axis_sigma is None:
        return fit
    if not np.isfinite(fit.sigma):
        raise CalibrationError(file, f"sweep {fit.joint}: {fit.n_points} points leave no "
                               f"residual to estimate the noise; give a point sigma to check "
                               f"max_axis_sigma")
    why = poorly_determined(fit, max_axis_sigma)
    if why:
        raise CalibrationError(file, why)
    return fit


def _reading_fit(positions, readings):
    """Least-squares slope of positions against readings (1 for a consistent joint)."""
    qc = readings - readings.mean()
    scale = float(qc @ (positions - positions.mean()) / (qc @ qc))
    return scale


# --- the fits ------------------------------------------------------------------------
def fit_circle(points, readings, *, point_sigma: float | None = None,
               max_axis_sigma: float | None = None, joint: str = "?",
               file: str | Path | None = None) -> SweepFit:
    """Fit a revolute joint's axis to one sweep of marker points.

    points (N, 3) tracker frame (m), readings (N,) of the swept joint (rad), N >= 3.
    ``point_sigma`` (m, isotropic) sets the covariance; None estimates it from the
    residuals (needs N > 3). ``max_axis_sigma`` (rad): raise CalibrationError if the
    axis direction's standard deviation exceeds it (a too short arc for the noise).
    Raises CalibrationError for fewer than 3 points, identical or collinear points, or a
    reading that does not change.
    """
    points, readings = _check_inputs(points, readings, joint, file, 3)
    centroid = points.mean(axis=0)
    X = points - centroid
    _, s, Vt = np.linalg.svd(X, full_matrices=False)                  # N >= 3: Vt 3 x 3
    if s[1] <= _COLLINEAR_TOL * s[0]:
        raise CalibrationError(file, f"sweep {joint}: the {len(points)} points are collinear; "
                               f"no circle (is the marker on the joint axis, or the joint "
                               f"prismatic?)")
    basis = _right_handed(Vt[0], Vt[2])
    xy = X @ basis[:2].T
    alg = _pratt(xy)
    if alg is None:
        raise CalibrationError(file, f"sweep {joint}: the points lie on a straight line in "
                               f"their plane; no circle")
    c2, radius = _geometric_circle(xy, *alg)
    centre = centroid + c2 @ basis[:2]
    d = points - centre
    ang = np.arctan2(d @ basis[1], d @ basis[0])
    # Sign by the right-hand rule: angle increments against reading increments. Steps of
    # half a turn or more between sorted readings alias the wrapped increments; then the
    # sign whose angles follow the readings (the larger resultant of ang - q) wins.
    order = np.argsort(readings, kind="stable")
    dq = np.diff(readings[order])
    big_steps = bool(np.any(dq >= np.pi))
    if big_steps:
        flip = abs(np.mean(np.exp(-1j * ang - 1j * readings))) > \
            abs(np.mean(np.exp(1j * ang - 1j * readings)))
    else:
        flip = _wrap(np.diff(ang[order])) @ dq < 0.0
    if flip:
        basis = np.stack([basis[0], -basis[1], -basis[2]])
        ang = -ang
    unwrapped = np.empty_like(ang)
    if big_steps:              # unwrap against the readings, not point to point
        mid = float(np.angle(np.mean(np.exp(1j * (ang - readings)))))
        unwrapped = readings + mid + _wrap(ang - readings - mid)
    else:
        unwrapped[order] = np.unwrap(ang[order])
    scale = _reading_fit(unwrapped, readings)
    phase = float(np.angle(np.mean(np.exp(1j * (ang - readings)))))
    reading_res = _wrap(ang - readings - phase)
    res = circle_residuals(points, centre, basis, radius)
    sigma = _sigma(point_sigma, res, 6)
    J = circle_jacobian(points, centre, basis, radius).reshape(-1, 6)
    JtJ = J.T @ J
    if np.isfinite(sigma) and np.linalg.cond(JtJ) < 1e15:
        cov = sigma ** 2 * np.linalg.inv(JtJ)
    else:
        cov = np.full((6, 6), np.inf if np.isfinite(sigma) else np.nan)
    L = np.zeros((4, 6))
    L[0, 3] = L[1, 4] = 1.0
    L[2, :3], L[3, :3] = basis[0], basis[1]
    line_cov = L @ cov @ L.T if np.all(np.isfinite(cov)) else np.full((4, 4), cov[0, 0])
    fit = SweepFit(joint=joint, joint_type="revolute", direction=basis[2].copy(),
                   point=centre, radius=radius, basis=basis, residuals=res, positions=ang,
                   phase=phase, scale=scale, reading_residuals=reading_res,
                   span=float(np.ptp(readings)), sigma=sigma, line_cov=line_cov, cov=cov)
    return _check_precision(fit, max_axis_sigma, file)


def fit_line(points, readings, *, point_sigma: float | None = None,
             max_axis_sigma: float | None = None, joint: str = "?",
             file: str | Path | None = None) -> SweepFit:
    """Fit a prismatic joint's axis direction to one sweep (N >= 2 points, SVD line).

    Same conventions and options as :func:`fit_circle`; the point is the centroid (a
    prismatic axis has no position). ``line_cov``: tilt variance sigma^2 / sum(t^2) with
    t the centred positions along the line, offset variance sigma^2 / N.
    """
    points, readings = _check_inputs(points, readings, joint, file, 2)
    centroid = points.mean(axis=0)
    X = points - centroid
    _, s, Vt = np.linalg.svd(X, full_matrices=False)                  # N >= 2: Vt[0], Vt[1]
    w = Vt[0]
    t = X @ w
    if t @ (readings - readings.mean()) < 0.0:
        w, t = -w, -t
    basis = _right_handed(Vt[1], w)
    res = X @ basis[:2].T
    scale = _reading_fit(t, readings)
    phase = float(np.mean(t - readings))
    sigma = _sigma(point_sigma, res, 4)
    tt = float(t @ t)
    line_cov = np.diag([1 / tt, 1 / tt, 1 / len(t), 1 / len(t)]) * sigma ** 2 \
        if np.isfinite(sigma) else np.full((4, 4), np.nan)
    fit = SweepFit(joint=joint, joint_type="prismatic", direction=w.copy(), point=centroid,
                   radius=float("nan"), basis=basis, residuals=res, positions=t, phase=phase,
                   scale=scale, reading_residuals=t - readings - phase,
                   span=float(np.ptp(readings)),
                   sigma=sigma, line_cov=line_cov)
    return _check_precision(fit, max_axis_sigma, file)


def fit_sweep(points, readings, joint_type: str = "revolute", **kw) -> SweepFit:
    """:func:`fit_circle` for a revolute joint, :func:`fit_line` for a prismatic one."""
    return (fit_line if joint_type == "prismatic" else fit_circle)(points, readings, **kw)


def combine_axes(fits: list[SweepFit]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One joint's axis from several markers' fits: information-weighted (direction,
    point, line_cov) in the first fit's basis; equal weights when covariances are unknown.

    Each fit's line and covariance are expressed as tilts and offsets in the first fit's
    basis, at its plane (through its point, normal to its direction); a prismatic axis
    combines directions only.
    """
    f0 = fits[0]
    if len(fits) == 1:
        return f0.direction.copy(), f0.point.copy(), f0.line_cov.copy()
    u, v, w = f0.basis
    xs, infos = [], []
    known = all(np.all(np.isfinite(f.line_cov)) for f in fits)
    for f in fits:
        dk = f.direction / (f.direction @ w)
        s = (w @ (f0.point - f.point)) / (w @ f.direction)   # move along line k to plane 0
        pk = f.point + s * f.direction
        x = np.array([dk @ u, dk @ v, (pk - f0.point) @ u, (pk - f0.point) @ v])
        # fit k's (tilt, offset) at its own point -> at the moved point (off += s * tilt),
        # then from its basis (u_k, v_k) to the first fit's (u, v)
        T = np.eye(4)
        T[2, 0] = T[3, 1] = s
        B = np.array([[u @ f.basis[0], u @ f.basis[1]], [v @ f.basis[0], v @ f.basis[1]]])
        G = np.zeros((4, 4))
        G[:2, :2] = G[2:, 2:] = B
        Ck = G @ T @ f.line_cov @ T.T @ G.T if known else np.eye(4)
        if f.joint_type == "prismatic":
            Ck = Ck.copy()
            Ck[2:, :] = 0.0
            Ck[:, 2:] = 0.0
            Ck[2, 2] = Ck[3, 3] = 1.0
        xs.append(x)
        infos.append(np.linalg.pinv(Ck, hermitian=True))
    info = np.sum(infos, axis=0)
    cov = np.linalg.pinv(info, hermitian=True)
    x = cov @ np.sum([I @ x for I, x in zip(infos, xs)], axis=0)
    d = w + x[0] * u + x[1] * v
    d /= np.linalg.norm(d)
    p = f0.point + x[2] * u + x[3] * v
    if not known:
        cov = np.full((4, 4), np.nan)
    elif f0.joint_type == "prismatic":
        cov[2:, :] = cov[:, 2:] = np.nan
    return d, p, cov


# --- the pipeline ----------------------------------------------------------------------
@dataclass(eq=False)
class CPAResult:
    """The closed-form CPA calibration (SI).

    ``arm`` is the DH model from the axes; ``base2tracker`` the pose of its frame 0 in the
    tracker frame; ``q_home`` (n,) the common home configuration of the sweeps, at which
    ``lines`` (joint axes, tracker frame, base to tip) hold; ``line_covs`` their (4, 4)
    covariances (module conventions); ``fits`` every (joint, marker) sweep fit;
    ``marker_points`` each marker's position in the last link frame n of ``arm``.
    """

    arm: Arm
    base2tracker: np.ndarray
    tracker: str
    q_home: np.ndarray
    lines: list
    line_covs: list
    fits: list[SweepFit]
    marker_points: dict[str, np.ndarray] = field(default_factory=dict)
    conversion: object = None   # the lines_to_arm result


def _file(dataset, name):
    path = getattr(dataset, "path", None)
    return str(Path(path) / name) if path is not None else name


def reading_tolerance(arm: Arm, sensors, tol) -> np.ndarray:
    """(n,) tolerance on equal joint readings: given, else 1e-6 + 6 joint sigmas."""
    if tol is not None:
        return np.broadcast_to(np.asarray(tol, dtype=float), (arm.n,))
    sig = np.zeros(arm.n)
    if sensors is not None and hasattr(sensors, "joint_sigmas"):
        sig = np.asarray(sensors.joint_sigmas(arm), dtype=float)
    return 1e-6 + 6.0 * sig


def _home_configuration(df, arm: Arm, tol: np.ndarray, file) -> np.ndarray:
    """The common home: each joint's reading in the sweeps where it does not move (the
    mean; every reading must lie within ``tol`` of it: a range test would refuse noisy
    readings of many sweeps by chance)."""
    names = arm.joint_names
    values = {n: [] for n in names}
    for sweep, g in df.groupby("sweep", sort=False):
        for n in names:
            if n == sweep:
                continue
            col = g[n].to_numpy(dtype=float)
            if np.max(np.abs(col - col.mean())) > tol[arm.joint_index(n)]:
                raise CalibrationError(file, f"sweep {sweep}: joint {n} moves by "
                                       f"{np.ptp(col):.3g} within the sweep; only the swept "
                                       f"joint may move")
            values[n].append((sweep, float(np.mean(col))))
    q = np.empty(arm.n)
    for i, n in enumerate(names):
        vals = values[n]
        if not vals:   # a one-joint arm: its home is where its own sweep starts
            q[i] = float(df.loc[df["sweep"] == n, n].iloc[0])
            continue
        v = np.array([x for _, x in vals])
        if np.max(np.abs(v - v.mean())) > tol[i]:
            lo, hi = vals[int(np.argmin(v))], vals[int(np.argmax(v))]
            raise CalibrationError(
                file, f"sweeps have different home configurations (joint {n} is {lo[1]:.6g} "
                      f"in sweep {lo[0]} and {hi[1]:.6g} in sweep {hi[0]}); the closed-form "
                      f"CPA needs one common home configuration")
        q[i] = float(np.mean(v))
    return q


def cpa_calibrate(dataset, template_arm: Arm | None = None, *,
                  max_axis_sigma: float | None = None, home_tol: float | None = None,
                  point_sigma: float | None = None, **lines_kw) -> CPAResult:
    """Closed-form CPA on ``dataset.circles``: every joint's axis, then DH by lines_to_arm.

    Every joint must have a sweep; every sweep must share one home configuration (each
    stationary joint's readings lie within ``home_tol`` of their mean (scalar or (n,), rad
    or m; default 1e-6 + 6 joint sigmas))
    and one tracker. Several markers on one sweep are fitted separately and combined
    (:func:`combine_axes`). ``point_sigma`` (m) defaults to the dataset's circles
    ``position_sigma``. ``template_arm`` (default: the dataset's nominal arm) supplies
    joint types and the conventions lines cannot determine; ``lines_kw`` go to
    :func:`probcal.model.lines.lines_to_arm` (``parallel`` defaults to the template's
    :func:`~probcal.model.lines.nominally_parallel` links).
    """
    file = _file(dataset, "circles.csv")
    df = getattr(dataset, "circles", None)
    if df is None or len(df) == 0:
        raise CalibrationError(file, "no circle measurements for CPA")
    arm = template_arm if template_arm is not None else dataset.arm
    sensors = getattr(dataset, "sensors", None)
    if point_sigma is None and sensors is not None:
        point_sigma = (sensors.circles or {}).get("position_sigma")
    home_tol = reading_tolerance(arm, sensors, home_tol)
    df = df.copy()
    for col, default in (("tracker", "circles"), ("marker", "circles")):
        if col not in df.columns:
            df[col] = default
    df["sweep"] = df["sweep"].astype(str)
    unknown = sorted(set(df["sweep"]) - set(arm.joint_names))
    if unknown:
        raise CalibrationError(file, f"sweeps of unknown joints {unknown} (the arm has "
                               f"{', '.join(arm.joint_names)})")
    missing = [n for n in arm.joint_names if n not in set(df["sweep"])]
    if missing:
        raise CalibrationError(file, f"no sweep of joint(s) {', '.join(missing)}; the "
                               f"closed-form CPA needs every joint's axis")
    trackers = sorted(set(df["tracker"].astype(str)))
    if len(trackers) != 1:
        raise CalibrationError(file, f"the closed-form CPA needs one tracker, found "
                               f"{', '.join(trackers)}")
    q_home = _home_configuration(df, arm, home_tol, file)

    fits: list[SweepFit] = []
    axes, covs = [], []
    for i, joint in enumerate(arm.joints):
        g = df[df["sweep"] == joint.name]
        joint_fits = []
        for marker, gm in g.groupby("marker", sort=True):
            f = fit_sweep(gm[["x", "y", "z"]].to_numpy(dtype=float),
                          gm[joint.name].to_numpy(dtype=float), joint.type,
                          point_sigma=point_sigma, max_axis_sigma=max_axis_sigma,
                          joint=joint.name if g["marker"].nunique() == 1
                          else f"{joint.name} (marker {marker})", file=file)
            f = replace(f, joint=joint.name, marker=str(marker), tracker=trackers[0])
            joint_fits.append(f)
        fits.extend(joint_fits)
        d, p, c = combine_axes(joint_fits)
        axes.append((d, p))
        covs.append(c)

    from probcal.model.lines import DEFAULT_HAYATI_ANGLE, Line, lines_to_arm, nominally_parallel
    lines = [Line(d, p) for d, p in axes]
    try:
        lines_kw.setdefault("parallel", nominally_parallel(arm, lines_kw.get(
            "hayati_angle", DEFAULT_HAYATI_ANGLE)))
        conv = lines_to_arm(lines, q_home, [j.type for j in arm.joints], arm.joint_names,
                            template=arm, **lines_kw)
    except ValueError as e:
        raise CalibrationError(file, f"the fitted axes give no arm: {e}") from None
    new_arm = conv.arm
    base2tracker = np.asarray(conv.base2world, dtype=float)
    # Each marker's home position from the circles, mapped into frame n.
    last2tracker = base2tracker @ kin.forward(new_arm, q_home)[0]
    tracker2last = invert_transform(last2tracker)
    marker_points = {}
    for marker in sorted({f.marker for f in fits}):
        ps = [f.point_at(q_home[arm.joint_index(f.joint)]) for f in fits if f.marker == marker]
        p = np.mean(ps, axis=0)
        marker_points[marker] = tracker2last[:3, :3] @ p + tracker2last[:3, 3]
    return CPAResult(arm=new_arm, base2tracker=base2tracker, tracker=trackers[0],
                     q_home=q_home, lines=lines, line_covs=covs, fits=fits,
                     marker_points=marker_points, conversion=conv)
