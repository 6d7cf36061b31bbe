"""Joint screw axes (lines) <-> DH / Hayati parameters.

A revolute joint's axis is a line: a unit direction ``u`` and a point ``p`` on it
(Plucker coordinates ``(u, p x u)``). A prismatic joint's axis is only a direction: its
position in space does not change the arm's motion. :func:`arm_to_lines` gives the axes
of an arm at a configuration; :func:`lines_to_arm` builds DH frames from measured axes
(circle point analysis, the Jacobian measurement method, URDF import).

Conventions (docs/format.md, :mod:`probcal.model.arm`): joint j moves about or along ``z_{j-1}``
of DH frame j-1, ``A_j = Rz(theta_j) Tz(d_j) Tx(a_j) Rx(alpha_j)`` (standard DH) or
``A_j = Rz(theta_j) Tx(a_j) Rx(alpha_j) Ry(beta_j)`` (Hayati). Lines are oriented: the
direction is the joint's positive sense, so ``z_{j-1} = +u_j``. ``A2B`` is the pose of
frame A in frame B; the lines are given in some frame W. SI units throughout.

How :func:`lines_to_arm` builds frame j (z_j on axis j+1) from frame j-1 and axis j+1
------------------------------------------------------------------------------------
- skew axes (DH): x_j along their common normal, from axis j to axis j+1; o_j its foot
  on axis j+1. Then d_j, a_j, theta_j, alpha_j are the normal's foot height on axis j,
  its length, and the angles about z_{j-1} and x_j.
- intersecting axes (DH): a_j = 0 and x_j = +-(u_j x u_{j+1}).
- parallel axes (DH, angle < ``parallel_tol``): the common normal may sit at any height,
  so d_j is taken from the template (0 without one: the normal through o_{j-1}); x_j
  points from axis j to axis j+1. Axes within ``parallel_tol`` of parallel but not exactly
  parallel are treated as parallel: the next axis is then reproduced only to about
  ``parallel_tol`` times its distance (see ``axis_errors``); use a Hayati link instead.
  Measured axes of a link designed parallel (PUMA 560's j2, :func:`nominally_parallel`)
  are better built as parallel while they are within ``hayati_angle`` of it (the joints
  named in ``parallel``): the common normal of two axes phi apart sits about (their
  distance) / phi away, and its height moves by (distance) x (direction error) / phi^2
  (tens of metres from the 1993 CPA, whose servo deflection tilts axes by about 1 deg).
  d_j then comes from the template; the tilt is kept about x_j only, so axis j+1 is
  reproduced to about phi times its distance from the template's normal; and what moves
  with d_j by less than half as much (the tilt couples it, by about phi) counts as
  fixed by the lines.
- coincident axes (parallel, distance < ``coincident_tol``): a_j = 0, alpha_j = 0 or pi;
  x_j is free (theta_j and d_j from the template, 0 without one).
- Hayati link (nearly parallel axes): no d, so o_j is where axis j+1 pierces the plane
  through o_{j-1} normal to z_{j-1}; x_C = (o_j - o_{j-1}) / a_j gives theta_j, and beta_j,
  alpha_j turn z_{j-1} onto u_{j+1}: in the frame C = (x_C, z_{j-1} x x_C, z_{j-1}),
  ``u_{j+1} = Rx(alpha) Ry(beta) e_z = (sin b, -sin a cos b, cos a cos b)``. Principal
  branch |beta| <= pi/2 (or the branch nearer the template). Stable for 1e-6 rad or
  exactly parallel axes. If axis j+1 passes through o_{j-1}, a_j = 0 and theta_j is free.
- next axis prismatic: its position is free, so it is placed by link j's template
  values: x_j = +-(u_j x u_{j+1}) (or, if parallel, theta_j from the template) and
  d_j, a_j from the template (0 without one: the axis then passes through o_{j-1}); for a
  Hayati link theta_j and a_j from the template, alpha_j and beta_j from the direction.

Sign of x_j (every common-normal case): with a template, the sign whose theta_j is
nearer the template's (x_j . x_j_template >= 0); this keeps the template's sign
conventions, e.g. UR5's negative a. Without a template: a_j >= 0, and for intersecting
axes x_j = u_j x u_{j+1} (alpha_j in (0, pi)).

Frame 0 and the last frame
--------------------------
- ``base2world`` given: frame 0 is that pose, snapped onto axis 1 (smallest rotation
  taking its z onto u_1; its origin projected onto axis 1 for a revolute joint 1).
- otherwise frame 0 may turn about and slide along axis 1. The turn is fixed so that
  the theta_offset of the first link that turns with it (among links whose x the lines
  fix up to sign) equals the template's (0 without a template); the slide so that the d
  (or, with a template, the a of a common normal) that moves most with it, among those
  of DH links not taken from the template, equals the template's (0): behind a
  prismatic joint the slide can move an a 300 times more than the next d, whose
  template error would then reach that a 300 times larger. A small Newton solve does
  this (one step when, as usual, the two are link 1's theta_offset and d); if it fails
  (an absorber stops responding on the way), the absorbers are chosen again where it
  stopped, and a sign of the first common normal whose solve fails is dropped. For the
  usual arm, without a template: x_0 = x_1 at
  q_1 = 0 and o_0 is the foot of the common normal of axes 1 and 2. A turn or slide no
  link absorbs (``base_gauge``) is set by reference: x_0 is W's x axis made normal to u_1
  (W's y if nearly parallel), o_0 the given point of axis 1. With a template, both signs
  of the first common normal free of any reference are built and the arm nearer the
  template (all parameters) is kept.
- leading prismatic joints 1..m: frame m (on the first revolute axis) is placed as frame 0
  above; links m..1 are then built backwards with their d, a (and theta_1, and any theta
  not fixed by consecutive directions) from the template.
- last link n: ``last2world`` (a pose of frame n in W at q) fits it like one more axis (its
  z line) with the hint's x and origin settling the free choices; a hint that is a DH
  frame of the arm is met exactly, except: a shift along its z if joint n is prismatic
  (its axis was placed freely), and for a Hayati last link only the hint's z line is
  sure to be met (its origin must lie in the plane through o_{n-1} normal to axis n);
  otherwise the template's last link is copied; otherwise
  zeros (frame n = frame n-1 turned by q_n).

What lines cannot determine (:func:`undetermined_by_lines`, ``result.undetermined``):
every parameter that differs between two arms with these axes (with frame 0 unknown,
from any frame 0). These are taken from the template (zeros without one;
``result.from_template``): the last link's four parameters (the tool frame; "n/a" in
the seed paper); with frame 0 unknown, the theta_offset and d (or a) that absorb its
turn and slide (usually link 1's: "n/a"); the d of a parallel DH link; theta_offset and
d of a coincident link; the d and a (and theta if parallel) of the link that places a
prismatic axis, and d, a, theta_1 of leading prismatic links; theta of a Hayati link
whose next axis meets o_{j-1}, and theta and a of one whose next axis is prismatic.
And the parameters that move with those or with an unabsorbed turn or slide of frame 0
(the reference choice above), found by rebuilding the arm with each such value a step
(``SENSITIVITY_STEP``) away: the next d along parallel axes (only the sum of the d's
counts), the next theta after a coincident link (only the sum of the thetas), d and a
of the link from a placed prismatic axis and the next d, the a, alpha, beta of a Hayati
link 1 and the next theta (frame 0's slide moves o_1 along axis 2), and so on. A link
whose x is along an offset that such a value scales without turning it (a parallel or
Hayati link whose axes meet, behind a free height) can reach a = 0, where x is free: its
theta (alpha, beta if Hayati) and what follows a turn of its frame are listed too. Every
other parameter is fixed by the lines: it equals the true arm's whatever the template
(up to the sign conventions above).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from probcal.model.arm import DH_FIELDS, HAYATI_FIELDS, JOINT_TYPES, Arm, Joint
from probcal.model.kinematics import forward, joint_axes
from probcal.spatial import invert_transform, so3_exp
from probcal.units import SI

DEFAULT_PARALLEL_TOL = 1e-5      # rad: sin(angle) below which consecutive axes are parallel
DEFAULT_COINCIDENT_TOL = 1e-9    # m: distance below which parallel axes coincide
DEFAULT_HAYATI_ANGLE = np.radians(2.0)   # rad: hayati='auto' uses Hayati below this angle
HAYATI_MIN_COS = 1e-3            # |u_j . u_{j+1}| a Hayati link needs (plane intersection)
MAX_BASE_SNAP = 0.1              # rad: largest correction of a given base2world's z axis
SENSITIVITY_STEP = 1e-3          # rad or m: change of a template value to see what follows it
SENSITIVITY_TOL = 1e-11          # rad or m: a larger change (for that step) follows it
_FIELDS = ("theta_offset", "d", "a", "alpha", "beta")   # the columns of _params
_COLUMN = {f: c for c, f in enumerate(_FIELDS)}


# --- lines -----------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Line:
    """An oriented line in some frame: unit ``direction`` (3,) and a ``point`` (3,) on it.

    The direction is normalised on construction. For a prismatic joint only the
    direction has meaning.
    """

    direction: np.ndarray
    point: np.ndarray

    def __post_init__(self):
        u = np.asarray(self.direction, dtype=float).reshape(-1)
        p = np.asarray(self.point, dtype=float).reshape(-1)
        if u.shape != (3,) or p.shape != (3,):
            raise ValueError(f"a Line needs a 3-vector direction and point, got shapes "
                             f"{np.shape(self.direction)} and {np.shape(self.point)}")
        norm = np.linalg.norm(u)
        if not np.all(np.isfinite(u)) or not np.all(np.isfinite(p)) or norm < 1e-12:
            raise ValueError("a Line needs a finite non-zero direction and a finite point")
        object.__setattr__(self, "direction", u / norm)
        object.__setattr__(self, "point", p.copy())

    @property
    def moment(self) -> np.ndarray:
        """Plucker moment ``p x u`` (the same for every point p of the line)."""
        return _cross(self.point, self.direction)

    @classmethod
    def from_plucker(cls, direction, moment) -> "Line":
        """The line with direction u and moment m = p x u; its point is the one nearest
        the origin, ``u x m / |u|^2`` (a twist ``(omega, v0)`` of a revolute joint gives its
        axis as ``from_plucker(omega, v0)``)."""
        u = np.asarray(direction, dtype=float)
        m = np.asarray(moment, dtype=float)
        return cls(u, _cross(u, m) / float(u @ u))

    def transformed(self, A2B) -> "Line":
        """This line (given in frame A) expressed in frame B."""
        T = np.asarray(A2B, dtype=float)
        return Line(T[:3, :3] @ self.direction, T[:3, :3] @ self.point + T[:3, 3])

    def closest_point(self, x) -> np.ndarray:
        """The point of the line nearest x."""
        x = np.asarray(x, dtype=float)
        return self.point + float((x - self.point) @ self.direction) * self.direction

    def distance_to(self, x) -> float:
        """Distance of the point x from the line."""
        return float(np.linalg.norm(np.asarray(x, dtype=float) - self.closest_point(x)))


def common_normal(l1: Line, l2: Line, parallel_tol: float = DEFAULT_PARALLEL_TOL):
    """Feet of the common normal of two lines: ``(foot1, foot2, distance)``.

    ``foot1`` on l1 and ``foot2`` on l2 are the nearest points; ``distance >= 0``. For
    (nearly) parallel lines (sin of their angle < ``parallel_tol``) every normal is
    common: the one through ``l1.point`` is returned.
    """
    u, v = l1.direction, l2.direction
    c = _cross(u, v)
    s2 = float(c @ c)
    dp = l2.point - l1.point
    if np.sqrt(s2) < parallel_tol:
        f1 = l1.point.copy()
        f2 = l2.closest_point(f1)
    else:
        f1 = l1.point + float(_cross(dp, v) @ c) / s2 * u
        f2 = l2.point + float(_cross(dp, u) @ c) / s2 * v
    return f1, f2, float(np.linalg.norm(f2 - f1))


def axis_errors(lines: Sequence[Line], reference: Sequence[Line],
                joint_types: Sequence[str] | None = None) -> np.ndarray:
    """(n, 2): angle (rad) between directions and distance (m) between each pair of lines.

    The distance is the larger of the two points' distances from the other line; it is
    0 for prismatic joints (their position is meaningless).
    """
    out = np.zeros((len(lines), 2))
    for i, (a, b) in enumerate(zip(lines, reference, strict=True)):
        out[i, 0] = np.arctan2(np.linalg.norm(_cross(a.direction, b.direction)),
                               float(a.direction @ b.direction))
        if joint_types is None or joint_types[i] != "prismatic":
            out[i, 1] = max(b.distance_to(a.point), a.distance_to(b.point))
    return out


def arm_to_lines(arm: Arm, q, base2world=None) -> list[Line]:
    """Joint axes at configuration q (n,): axis j is z_{j-1} through o_{j-1}.

    In frame 0, or in W when ``base2world`` (pose of frame 0 in W) is given. A
    prismatic joint's point is o_{j-1} (any point would do).
    """
    q = np.asarray(q, dtype=float).reshape(-1)
    dirs, points = joint_axes(arm, q)
    lines = [Line(d, p) for d, p in zip(dirs, points)]
    if base2world is not None:
        lines = [line.transformed(base2world) for line in lines]
    return lines


# --- the result ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LinesToArmResult:
    """What :func:`lines_to_arm` built.

    ``arm``: the model; ``base2world``: pose of its frame 0 in W; ``last2world``: pose of
    its frame n in W at q; ``undetermined``: names of the parameters the lines do not fix,
    in parameter order: those taken from the template (or the zero rules),
    ``from_template``, and those that move with them or with a ``base_gauge``;
    ``axis_errors``: (n, 2) angle (rad) and distance (m) between each given axis and the
    model's (0 up to rounding unless axes were snapped to parallel by ``parallel_tol``);
    ``base_gauge``: 'turn' (about axis 1) and/or 'slide' (along it) if no parameter absorbed
    that freedom of frame 0, so base2world took it from the reference rule.
    """

    arm: Arm
    base2world: np.ndarray
    last2world: np.ndarray
    undetermined: tuple[str, ...]
    axis_errors: np.ndarray
    base_gauge: tuple[str, ...] = ()
    from_template: tuple[str, ...] = ()


# --- small geometry helpers ----------------------------------------------------------------
def _cross(a, b) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross is slow on single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _wrap(x):
    """Angle(s) into [-pi, pi)."""
    return (np.asarray(x, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def _near(x: float, ref: float | None) -> float:
    """The angle equal to x modulo 2 pi nearest ref (or in [-pi, pi) without ref)."""
    if ref is None:
        return float(_wrap(x))
    return float(ref + _wrap(x - ref))


def _angle_about(a, b, axis) -> float:
    """Signed angle turning direction a onto b about ``axis`` (a, b normal to axis)."""
    return float(np.arctan2(_cross(a, b) @ axis, a @ b))


def _frame(x, z, o) -> np.ndarray:
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, _cross(z, x), z, o
    return T


def _link_matrix(theta, d, a, alpha, beta=None) -> np.ndarray:
    """``Rz(theta) Tz(d) Tx(a) Rx(alpha) [Ry(beta)]`` as a 4x4 transform."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    cb, sb = (1.0, 0.0) if beta is None else (math.cos(beta), math.sin(beta))
    # Rx(alpha) Ry(beta) = [[cb, 0, sb], [sa sb, ca, -sa cb], [-ca sb, sa, ca cb]]
    return np.array([
        [ct * cb - st * sa * sb, -st * ca, ct * sb + st * sa * cb, a * ct],
        [st * cb + ct * sa * sb, ct * ca, st * sb - ct * sa * cb, a * st],
        [-ca * sb, sa, ca * cb, d],
        [0.0, 0.0, 0.0, 1.0]])


def _unit_normal_to(z, candidates=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))):
    """W's x axis made normal to z (W's y when x is within ~25 deg of z)."""
    for e in candidates:
        w = e - (e @ z) * z
        if np.linalg.norm(w) > 0.42:
            return w / np.linalg.norm(w)
    raise AssertionError("unreachable")


# --- the construction ----------------------------------------------------------------------
@dataclass
class _Link:
    """One link as built: theta and d at q (d = 0 for Hayati), a, alpha, beta (or None)."""

    theta: float
    d: float
    a: float
    alpha: float
    beta: float | None
    free: tuple[str, ...] = ()   # fields taken from the template / zero rules
    x_fixed: bool = False        # x of the next frame fixed by the lines (up to sign)
    x_by_offset: bool = False    # x along the next axis's offset (size a) from o_{j-1}


@dataclass
class _State:
    free_rotation: bool          # frame's rotation about its z still free (frame 0 unknown)
    sigma0: float                # sign used at the first unreferenced common normal
    used_sigma0: bool = False


class _Builder:
    """Builds frames 0..n in W from the lines, following the module docstring's rules."""

    def __init__(self, lines, q, types, hayati, names, guide, guided, hint,
                 parallel_tol, coincident_tol):
        self.n = len(lines)
        self.dirs = np.array([line.direction for line in lines])
        self.points = np.array([line.point for line in lines])
        self.q = q
        self.rev = np.array([t == "revolute" for t in types])
        self.hayati = hayati
        self.names = names
        self.g = guide          # (n, 5): theta_offset, d, a, alpha, beta per link
        self.guided = guided
        self.hint = hint
        self.ptol = parallel_tol  # (n,): sin(angle) below which link i's axes count as parallel
        # links whose axes are built as parallel only by a template-widened tolerance
        self.snapped = {i for i in range(self.n - 1) if parallel_tol[i] > parallel_tol[-1]
                        and np.linalg.norm(_cross(self.dirs[i], self.dirs[i + 1]))
                        <= parallel_tol[i]}
        self.ctol = coincident_tol
        self.twist = {}         # link index -> turn of the frame it builds about its z

    def nudged(self, i, field, h) -> "_Builder":
        """A copy whose template value of link i's ``field`` is larger by h."""
        other = copy.copy(self)
        other.g = self.g.copy()
        other.g[i, _COLUMN[field]] += h
        return other

    def twisted(self, i, h) -> "_Builder":
        """A copy that turns the frame link i builds about its z by h (what the free x of
        a link with a = 0 would do)."""
        other = copy.copy(self)
        other.twist = {**self.twist, i: h}
        return other

    # reference values of link i at q: theta and d include the joint reading
    def ref(self, i):
        th, d, a, al, be = self.g[i]
        return (th + (self.q[i] if self.rev[i] else 0.0),
                d + (0.0 if self.rev[i] else self.q[i]), a, al, be)

    def decide(self, nvec, x_ref, conv, state, force_ref=False) -> float:
        """Sign of a common-normal direction ``nvec`` (module docstring)."""
        if force_ref or (self.guided and not state.free_rotation):
            dp = float(nvec @ x_ref)
            return conv if abs(dp) < 1e-12 else float(np.sign(dp))
        if self.guided:
            state.used_sigma0 = True
            return state.sigma0
        return conv

    def step(self, i, F, v, p, next_prismatic, ref, state,
             hint_x=None) -> tuple[_Link, np.ndarray]:
        """Link i (0-based) from frame i (``F``, z on axis i) to the frame on the next axis
        (direction v, point p)."""
        u, o, xp, yp = F[:3, 2], F[:3, 3], F[:3, 0], F[:3, 1]
        th_ref, d_ref, a_ref, al_ref, be_ref = ref
        x_ref = np.cos(th_ref) * xp + np.sin(th_ref) * yp
        force = hint_x is not None
        cr = _cross(u, v)
        sn, cs = float(np.linalg.norm(cr)), float(u @ v)
        free, x_fixed, d, beta, by_offset = [], False, 0.0, None, False
        if self.hayati[i]:
            if abs(cs) < HAYATI_MIN_COS:
                raise ValueError(f"joint {self.names[i]}: a Hayati link needs nearly parallel "
                                 f"axes, but axes {i + 1} and {i + 2} are "
                                 f"{np.degrees(np.arccos(np.clip(cs, -1, 1))):.1f} deg apart")
            if next_prismatic:
                xc, a, free = x_ref, a_ref, ["theta_offset", "a"]
            else:
                # axis i+1 pierces the plane through o normal to u at o_next
                o_next = p + float((o - p) @ u) / float(v @ u) * v
                w = o_next - o
                w = w - (w @ u) * u
                wn = float(np.linalg.norm(w))
                if wn > self.ctol:
                    xc = self.decide(w / wn, x_ref, 1.0, state, force) * w / wn
                    a, x_fixed, by_offset = float(w @ xc), True, True
                else:
                    xc, a, free = x_ref, 0.0, ["theta_offset"]
            theta = _angle_about(xp, xc, u)
            yc = _cross(u, xc)
            c = np.array([v @ xc, v @ yc, v @ u])
            al0 = float(np.arctan2(-c[1], c[2]))
            be0 = float(np.arctan2(c[0], np.hypot(c[1], c[2])))
            branches = [(al0, be0), (float(_wrap(al0 + np.pi)), float(_wrap(np.pi - be0)))]
            if hint_x is not None:
                def score(ab):
                    sa, ca, sb, cb = np.sin(ab[0]), np.cos(ab[0]), np.sin(ab[1]), np.cos(ab[1])
                    return -float((cb * xc + sa * sb * yc - ca * sb * u) @ hint_x)
                alpha, beta = min(branches, key=score)
            elif self.guided:
                alpha, beta = min(branches, key=lambda ab: _wrap(ab[0] - al_ref) ** 2
                                  + _wrap(ab[1] - be_ref) ** 2)
            else:
                alpha, beta = branches[0]
        else:
            if sn > self.ptol[i]:
                nvec = cr / sn
                if next_prismatic:
                    x = self.decide(nvec, x_ref, 1.0, state, force) * nvec
                    d, a, free, x_fixed = d_ref, a_ref, ["d", "a"], True
                else:
                    dp = p - o
                    t1 = float(_cross(dp, v) @ cr) / sn ** 2
                    t2 = float(_cross(dp, u) @ cr) / sn ** 2
                    f, g = o + t1 * u, p + t2 * v
                    dist = float((g - f) @ nvec)
                    conv = -1.0 if dist < -self.ctol else 1.0
                    x = self.decide(nvec, x_ref, conv, state, force) * nvec
                    d, a, x_fixed = t1, float((g - f) @ x), True
            else:
                if next_prismatic:
                    x, d, a, free = x_ref, d_ref, a_ref, ["theta_offset", "d", "a"]
                else:
                    f = o + d_ref * u
                    g = p + float((f - p) @ v) * v
                    w = g - f
                    w = w - (w @ u) * u
                    wn = float(np.linalg.norm(w))
                    d, free = d_ref, ["d"]
                    if wn > self.ctol:
                        x = self.decide(w / wn, x_ref, 1.0, state, force) * w / wn
                        a, x_fixed, by_offset = float(w @ x), True, True
                    else:
                        x, a, free = x_ref, 0.0, ["theta_offset", "d"]
            theta = _angle_about(xp, x, u)
            alpha = float(np.arctan2(cr @ x, cs))
        if x_fixed:
            state.free_rotation = False
        link = _Link(theta, d, a, alpha, beta, tuple(free), x_fixed, by_offset)
        return link, F @ _link_matrix(theta, d, a, alpha, beta)

    def last(self, F, state) -> tuple[_Link, np.ndarray]:
        """Link n: fitted to the last-frame hint, else the template's / zeros."""
        i = self.n - 1
        if self.hint is not None:
            H = self.hint
            u, xp = F[:3, 2], F[:3, 0]
            hx = H[:3, 0] - (H[:3, 0] @ u) * u
            th = _angle_about(xp, hx / np.linalg.norm(hx), u) if np.linalg.norm(hx) > 1e-9 \
                else 0.0
            ref = (th, float((H[:3, 3] - F[:3, 3]) @ u), 0.0, 0.0, 0.0)
            link, Fn = self.step(i, F, H[:3, 2], H[:3, 3], False, ref, state, hint_x=H[:3, 0])
            link.free, link.x_fixed = (), False
            return link, Fn
        th, d, a, al, be = self.ref(i)
        fields = HAYATI_FIELDS if self.hayati[i] else DH_FIELDS
        beta = be if self.hayati[i] else None
        if self.hayati[i]:
            d = 0.0
        link = _Link(th, d, a, al, beta, tuple(fields))
        return link, F @ _link_matrix(th, d, a, al, beta)

    def forward(self, F_root, m, free_rotation, sigma0):
        """Frames m..n and links m..n-1 from the root frame m."""
        state = _State(free_rotation, sigma0)
        frames = [None] * (self.n + 1)
        links = [None] * self.n
        frames[m] = F = F_root
        for i in range(m, self.n - 1):
            links[i], F = self.step(i, F, self.dirs[i + 1], self.points[i + 1],
                                    not self.rev[i + 1], self.ref(i), state)
            if i in self.twist:
                F = F @ _link_matrix(self.twist[i], 0.0, 0.0, 0.0)
            frames[i + 1] = F
        links[-1], frames[-1] = self.last(F, state)
        return frames, links, state

    def backward(self, frames, links, m):
        """Links m-1..0 (leading prismatic joints) from frame m: d, a from the template."""
        for i in range(m - 1, -1, -1):
            F1 = frames[i + 1]
            x1, z1 = F1[:3, 0], F1[:3, 2]
            u = self.dirs[i]
            alpha = float(np.arctan2(_cross(u, z1) @ x1, u @ z1))
            th_ref, d, a, _, _ = self.ref(i)
            cr = _cross(self.dirs[i - 1], u) if i >= 1 else np.zeros(3)
            if np.linalg.norm(cr) > self.ptol[i - 1 if i >= 1 else 0]:
                th = _angle_about(cr / np.linalg.norm(cr), x1, u)
                if self.guided and abs(_wrap(th + np.pi - th_ref)) < abs(_wrap(th - th_ref)):
                    th = float(_wrap(th + np.pi))
                free = ("d", "a")
            else:
                th, free = th_ref, ("theta_offset", "d", "a")
            links[i] = _Link(th, d, a, alpha, None, free)
            frames[i] = F1 @ invert_transform(_link_matrix(th, d, a, alpha))

    def root(self, m, phi, s, sigma0):
        """Frame m on axis m (revolute or, if m = 0, any): (frame, rotation free, sign used)."""
        z = self.dirs[m]
        o = self.points[m] + s * z
        if m >= 1:
            cr = _cross(self.dirs[m - 1], z)
            sn = np.linalg.norm(cr)
            if sn > self.ptol[m - 1]:
                sig = sigma0 if self.guided else 1.0
                return _frame(sig * cr / sn, z, o), False, self.guided
        x = so3_exp(z * phi) @ _unit_normal_to(z)
        return _frame(x, z, o), True, False


def _params(builder, links, template):
    """(n, 5) theta_offset, d, a, alpha, beta (nan for DH) from the built links."""
    out = np.full((builder.n, 5), np.nan)
    for i, L in enumerate(links):
        g = builder.g[i] if template is not None else [None] * 5
        th = L.theta - (builder.q[i] if builder.rev[i] else 0.0)
        d = L.d - (0.0 if builder.rev[i] else builder.q[i])
        out[i, 0] = _near(th, g[0])
        out[i, 1] = 0.0 if L.beta is not None else d
        out[i, 2] = L.a
        out[i, 3] = _near(L.alpha, g[3])
        if L.beta is not None:
            out[i, 4] = _near(L.beta, g[4])
    return out


def _distance(P, guide):
    diff = P - guide
    diff[:, [0, 3, 4]] = _wrap(diff[:, [0, 3, 4]])
    return float(np.nansum(diff ** 2))


def _hayati_kinds(hayati, lines, types, template, n, angle):
    if hayati is None or hayati is False:
        kinds = [j.is_hayati for j in template.joints] if (template is not None
                                                          and hayati is None) else [False] * n
    elif hayati is True or (isinstance(hayati, str) and hayati == "auto"):
        kinds = []
        for i in range(n - 1):
            cs = abs(float(lines[i].direction @ lines[i + 1].direction))
            kinds.append(types[i] == "revolute"
                         and np.arccos(min(cs, 1.0)) < angle)
        kinds.append(template.joints[-1].is_hayati if template is not None else False)
    elif isinstance(hayati, str):
        raise ValueError(f"hayati must be None, 'auto', a bool or a list of bools, "
                         f"got {hayati!r}")
    else:
        kinds = [bool(h) for h in hayati]
        if len(kinds) != n:
            raise ValueError(f"hayati has {len(kinds)} entries for {n} joints")
    for i, k in enumerate(kinds):
        if k and types[i] == "prismatic":
            raise ValueError(f"joint {i + 1}: a Hayati link must be revolute (it is prismatic)")
    return list(kinds)


def nominally_parallel(template: Arm, hayati_angle: float = DEFAULT_HAYATI_ANGLE,
                       coincident_tol: float = DEFAULT_COINCIDENT_TOL) -> list[str]:
    """Joints of ``template`` (but the last) whose DH link joins axes within
    ``hayati_angle`` of parallel and apart (|a| > ``coincident_tol``): PUMA 560's j2.
    Measured axes of such a link are best built as parallel (``lines_to_arm``'s
    ``parallel``)."""
    wide = math.sin(hayati_angle)
    return [j.name for j in template.joints[:-1]
            if not j.is_hayati and abs(math.sin(j.alpha)) < wide and abs(j.a) > coincident_tol]


def _parallel_tolerances(n, names, kinds, parallel, parallel_tol, hayati_angle) -> np.ndarray:
    """Per link i (axes i+1, i+2): sin(``hayati_angle``) for the DH joints named in
    ``parallel``, else ``parallel_tol`` (a Hayati link fits nearly parallel axes as
    they are)."""
    ptol = np.full(n, parallel_tol)
    for name in parallel:
        if name not in names:
            raise ValueError(f"parallel: unknown joint {name!r} (the joints are "
                             f"{', '.join(names)})")
        i = names.index(name)
        if i == n - 1:
            raise ValueError(f"parallel: joint {name} is the last; its link joins no "
                             f"two axes")
        if not kinds[i]:
            ptol[i] = max(parallel_tol, math.sin(hayati_angle))
    return ptol


def lines_to_arm(lines: Sequence[Line], q, joint_types: Sequence[str] | None = None,
                 joint_names: Sequence[str] | None = None, *, base2world=None,
                 last2world=None, template: Arm | None = None, hayati=None,
                 parallel_tol: float = DEFAULT_PARALLEL_TOL,
                 coincident_tol: float = DEFAULT_COINCIDENT_TOL,
                 hayati_angle: float = DEFAULT_HAYATI_ANGLE,
                 parallel: Sequence[str] = (),
                 name: str | None = None) -> LinesToArmResult:
    """A DH/Hayati arm whose joint axes at readings q are ``lines`` (given in frame W).

    ``lines``: n oriented axes (direction = the joint's positive sense; a prismatic
    joint's point is ignored). ``q``: (n,) joint readings at which they were measured.
    ``joint_types``: 'revolute'/'prismatic' per joint (default: the template's).
    ``base2world``: known pose of frame 0 in W (snapped onto axis 1); default: chosen by
    the module docstring's rule and returned. ``last2world``: a pose of frame n in W at q
    that the last link is fitted to. ``template``: a nominal arm whose values fill what
    lines cannot fix and whose sign conventions are kept. ``hayati``: None (the template's
    link kinds; DH without one), 'auto' or True (Hayati for revolute links whose axes are
    within ``hayati_angle`` of parallel), False (all DH) or a list of n bools.
    ``parallel``: names of DH joints whose axes are built as parallel while they are
    within ``hayati_angle`` (rad) of it (for measured axes of :func:`nominally_parallel`
    links). ``parallel_tol`` (rad) and ``coincident_tol`` (m): see the module docstring.
    Names, limits, units and the name default to the template's.
    """
    lines = list(lines)
    n = len(lines)
    if n == 0:
        raise ValueError("lines_to_arm needs at least one line")
    if not all(isinstance(line, Line) for line in lines):
        raise ValueError("lines must be Line objects")
    q = np.asarray(q, dtype=float).reshape(-1)
    if q.shape != (n,):
        raise ValueError(f"q has {q.size} readings for {n} lines")
    if template is not None and template.n != n:
        raise ValueError(f"the template arm {template.name!r} has {template.n} joints, "
                         f"but {n} lines were given")
    if joint_types is None:
        if template is None:
            raise ValueError("joint_types is needed when there is no template")
        joint_types = [j.type for j in template.joints]
    types = [str(t) for t in joint_types]
    if len(types) != n or any(t not in JOINT_TYPES for t in types):
        raise ValueError(f"joint_types must be {n} of {JOINT_TYPES}, got {types}")
    if template is not None and types != [j.type for j in template.joints]:
        raise ValueError(f"joint_types {types} differ from the template's "
                         f"{[j.type for j in template.joints]}")
    if joint_names is None:
        joint_names = template.joint_names if template is not None else \
            [f"j{i + 1}" for i in range(n)]
    names = [str(s) for s in joint_names]
    if len(names) != n:
        raise ValueError(f"{len(names)} joint names for {n} lines")
    kinds = _hayati_kinds(hayati, lines, types, template, n, hayati_angle)
    if (template is not None and last2world is None
            and kinds[-1] != template.joints[-1].is_hayati):
        raise ValueError(f"joint {names[-1]}: the last link is copied from the template, "
                         f"so its kind (Hayati or DH) must be the template's")
    guide = np.zeros((n, 5))
    if template is not None:
        for i, j in enumerate(template.joints):
            guide[i] = [j.theta_offset, 0.0 if j.is_hayati else j.d, j.a, j.alpha,
                        j.beta if j.is_hayati else 0.0]
    hint = None
    if last2world is not None:
        hint = np.asarray(last2world, dtype=float)
        if hint.shape != (4, 4) or not np.all(np.isfinite(hint)):
            raise ValueError("last2world must be a finite 4x4 transform")
    ptol = _parallel_tolerances(n, names, kinds, [str(p) for p in parallel],
                                float(parallel_tol), float(hayati_angle))
    b = _Builder(lines, q, types, kinds, names, guide, template is not None, hint,
                 ptol, float(coincident_tol))
    F0 = None if base2world is None else _snap_base(base2world, lines[0],
                                                    types[0] == "revolute")
    frames, links, _, root, gauge = _build_best(b, F0, template, guide)
    taken = _taken(links, root)
    undetermined = taken | _dependents(b, root, gauge, frames, links, taken)

    P = _params(b, links, template)
    base_joints = template.joints if template is not None else [None] * n
    joints = []
    for i in range(n):
        th, d, a, al, be = P[i]
        limits = base_joints[i].limits if base_joints[i] is not None else None
        joints.append(Joint(name=names[i], type=types[i], a=float(a),
                            d=0.0 if kinds[i] else float(d), alpha=float(al),
                            theta_offset=float(th), beta=float(be) if kinds[i] else None,
                            limits=limits))
    arm = Arm(name=name or (template.name if template is not None else "arm"),
              joints=tuple(joints), units=template.units if template is not None else SI)
    base = frames[0]
    errors = axis_errors(arm_to_lines(arm, q, base), lines, types)
    return LinesToArmResult(arm=arm, base2world=base, last2world=base @ forward(arm, q)[0],
                            undetermined=_named(arm, undetermined), axis_errors=errors,
                            base_gauge=gauge, from_template=_named(arm, taken))


def _named(arm: Arm, pairs) -> tuple[str, ...]:
    """Parameter names of the (link index, field)s ``pairs``, in parameter order."""
    return tuple(f"{j.name}.{f}" for i, j in enumerate(arm.joints) for f in j.fields
                 if (i, f) in pairs)


def _snap_base(base2world, line1: Line, revolute: bool) -> np.ndarray:
    """The given frame 0 turned so its z is axis 1's direction and, for a revolute joint 1,
    its origin projected onto axis 1."""
    B = np.asarray(base2world, dtype=float)
    if B.shape != (4, 4) or not np.all(np.isfinite(B)):
        raise ValueError("base2world must be a finite 4x4 transform")
    z, u = B[:3, 2], line1.direction
    cr = _cross(z, u)
    ang = float(np.arctan2(np.linalg.norm(cr), z @ u))
    if ang > MAX_BASE_SNAP:
        raise ValueError(f"base2world: its z axis is {np.degrees(ang):.1f} deg from joint 1's "
                         f"axis; frame 0's z must be joint 1's axis (positive sense)")
    R = so3_exp(cr / np.linalg.norm(cr) * ang) if np.linalg.norm(cr) > 0 else np.eye(3)
    F = np.eye(4)
    F[:3, :3] = R @ B[:3, :3]
    F[:3, 3] = line1.closest_point(B[:3, 3]) if revolute else B[:3, 3]
    return F


def _place_root(b: _Builder, m: int, sigma0: float, absorbers=None, start=(0.0, 0.0)):
    """Place the root frame m (frame 0 unless joints 1..m are prismatic), build the arm.

    The root's turn phi about and slide s along its axis are solved so that the absorbing
    theta_offset and length (module docstring; ``absorbers`` (kt, kd) to reuse a choice)
    take the template's values, from (phi, s) = ``start``. If that fails (the absorbers
    stop responding on the way: e.g. a Hayati link 1 whose axes meet fixes its x only off
    the meeting point), the absorbers are chosen again where the solve stopped, once.
    Returns (frames, links, whether the free sign ``sigma0`` was used, absorbers, base
    gauge, (phi, s)).
    """
    def run(phi, s):
        F, free_rot, used_root = b.root(m, phi, s, sigma0)
        frames, links, state = b.forward(F, m, free_rot, sigma0)
        return frames, links, state.used_sigma0 or used_root, free_rot

    h = 1e-4
    for attempt in range(2):
        phi, s = start
        links, free_rot = run(phi, s)[1::2]
        turned = run(phi + h, s)[1] if free_rot else None
        slid = run(phi, s + h)[1]
        kt, kd = absorbers if absorbers is not None else \
            _root_absorbers(b, m, links, turned, slid, h)
        try:
            phi, s = _solve_absorbers(b, run, start, links, turned, slid, kt, kd, h)
            break
        except _RootFailure as e:
            if absorbers is not None or attempt:
                raise ValueError(str(e)) from None
            start = e.where

    def full(phi, s):
        frames, links, used, _ = run(phi, s)
        b.backward(frames, links, m)
        return frames, links, used

    frames, links, used = full(phi, s)
    # a turn or slide of the root that no parameter absorbs is a choice of base2world
    # (the reference rule): the base gauge
    gauge = ("turn",) * (free_rot and kt is None) + ("slide",) * (kd is None)
    return frames, links, used, (kt, kd), gauge, (phi, s)


class _RootFailure(ValueError):
    """The root's turn and slide were not solved; ``where``: (phi, s) where it stopped."""

    def __init__(self, message, where):
        super().__init__(message)
        self.where = where


def _solve_absorbers(b, run, start, links, turned, slid, kt, kd, h):
    """(phi, s) from ``start`` (where ``links``, ``turned``, ``slid`` were built) at which
    the absorbers kt, kd take the template's values."""
    def unpack(z):
        return (start[0] + (z[0] if kt is not None else 0.0),
                start[1] + (z[-1] if kd is not None else 0.0))

    def resid_of(lk):
        r = []
        if kt is not None:
            th_off = lk[kt].theta - (b.q[kt] if b.rev[kt] else 0.0)
            r.append(float(_wrap(th_off - b.g[kt, 0])))
        if kd is not None:
            i, f = kd
            value = lk[i].d - (0.0 if b.rev[i] else b.q[i]) if f == "d" else lk[i].a
            r.append(value - b.g[i, _COLUMN[f]])
        return np.array(r)

    k = (kt is not None) + (kd is not None)
    if not k:
        return start
    r0 = resid_of(links)
    cols = []
    if kt is not None:
        cols.append(_angle_first(resid_of(turned) - r0, kt))
    if kd is not None:
        cols.append(_angle_first(resid_of(slid) - r0, kt))
    tol = 1e-13 * (1.0 + max(abs(L.d) for L in links if L is not None))  # d may be large
    return unpack(_solve_root(lambda z: resid_of(run(*unpack(z))[1]), r0,
                              np.array(cols).T / h, kt, tol, unpack))


def _root_absorbers(b, m, links, turned, slid, h):
    """(kt, kd): the first link whose theta_offset responds to the root's turn (among
    links whose x the lines fix) and the (link, 'd' or 'a') of a DH link, not taken from
    the template, that moves most with its slide (the first on a tie; the best
    conditioned: e.g. behind a prismatic joint the slide may move an ``a`` 300 times
    more than the next ``d``). Responses are 1 or 0 up to rounding in the usual cases.
    An ``a`` only with a template (without one a >= 0, not smooth at 0) and not one
    along an offset (``x_by_offset``: a = |offset|)."""
    fwd = range(m, b.n - 1)
    kt = None
    if turned is not None:
        kt = next((i for i in fwd if links[i].x_fixed
                   and abs(_wrap(turned[i].theta - links[i].theta)) > 1e-6 * h), None)
    kd, best = None, 1e-6 * h
    for i in fwd:
        if links[i].beta is not None:
            continue
        for f in ("d", "a") if b.guided and not links[i].x_by_offset else ("d",):
            move = abs(getattr(slid[i], f) - getattr(links[i], f))
            if f not in links[i].free and move > best * (1.0 + 1e-6):
                kd, best = (i, f), move
    return kt, kd


def _angle_first(dr, kt):
    """A residual difference with its turn entry (first, if any) wrapped."""
    if kt is not None:
        dr[0] = _wrap(dr[0])
    return dr


def _solve_root(resid, r, J, kt, tol, unpack):
    """Newton for the root's (turn, slide) from residual r at 0: chord steps with ``J``;
    a step that fails to halve the residual is retried (or, if J was fresh, taken) with
    J refreshed by central differences. A failure is a :class:`_RootFailure` at
    ``unpack(z)``."""
    h = 1e-4

    def jacobian(z):
        return np.array([_angle_first(resid(z + e) - resid(z - e), kt) / (2 * h)
                         for e in np.eye(len(z)) * h]).T

    z, fresh = np.zeros(len(r)), False
    for _ in range(60):
        if np.max(np.abs(r)) < tol:
            return z
        if abs(np.linalg.det(J)) < 1e-8:
            raise _RootFailure("cannot place frame 0 from these lines (its turn or slide "
                               "moves no parameter); give base2world", unpack(z))
        z_new = z - np.linalg.solve(J, r)
        r_new = resid(z_new)
        halved = np.max(np.abs(r_new)) <= 0.5 * np.max(np.abs(r))
        if halved or fresh:
            z, r = z_new, r_new
        fresh = not halved
        if fresh:
            J = jacobian(z)
    if np.max(np.abs(r)) > 1e3 * tol:
        raise _RootFailure("placing frame 0 did not converge; give base2world", unpack(z))
    return z


@dataclass(frozen=True, eq=False)
class _Root:
    """How frame 0 is placed (kept to rebuild the arm from other template values):
    given (``F0``), or root frame m with the free sign ``sigma0``, the absorbers (kt, kd)
    of :func:`_root_absorbers` (None: choose them) and the turn and slide (phi, s) to
    start from."""

    F0: np.ndarray | None
    m: int = 0
    sigma0: float = 1.0
    absorbers: tuple | None = None
    start: tuple = (0.0, 0.0)


def _build(b: _Builder, root: _Root):
    """(frames, links, whether the free sign was used, root with its absorbers and
    solved turn and slide, base gauge)."""
    if root.F0 is not None:
        frames, links, _ = b.forward(root.F0, 0, False, 1.0)
        return frames, links, False, root, ()
    frames, links, used, absorbers, gauge, start = _place_root(
        b, root.m, root.sigma0, root.absorbers, root.start)
    return frames, links, used, replace(root, absorbers=absorbers, start=start), gauge


def _build_best(b: _Builder, F0, template, guide):
    """:func:`_build` from the given frame 0, or with frame 0 placed: if the placement
    uses the free common-normal sign, both signs are built and the arm nearer the
    template (all parameters) is kept; a sign whose placement fails is dropped."""
    if F0 is not None:
        return _build(b, _Root(F0))
    m = next((i for i in range(b.n) if b.rev[i]), b.n)
    m = 0 if m == b.n else m          # all prismatic: start from axis 1's given point
    built, error = [], None
    for sigma0 in (1.0, -1.0):
        try:
            c = _build(b, _Root(None, m, sigma0))
        except ValueError as e:
            error = e
            continue
        built.append(c)
        if not c[2]:                  # the sign was not used: the other gives the same
            break
    if not built:
        raise error
    return min(built, key=lambda c: _distance(_params(b, c[1], template), guide))


def _taken(links, root: _Root) -> set:
    """The (link, field)s taken from the template: the links' own and the absorbers."""
    kt, kd = root.absorbers if root.absorbers is not None else (None, None)
    taken = {(i, f) for i, L in enumerate(links) for f in L.free}
    if kt is not None:
        taken.add((kt, "theta_offset"))
    if kd is not None:
        taken.add(kd)
    return taken


def _dependents(b: _Builder, root: _Root, gauge, frames, links, taken) -> set:
    """The (link, field)s that move when one of the template values ``taken`` does, or
    frame 0 by its unabsorbed ``gauge``: the lines fix them only together with it.

    Also those of a link whose x is along an offset that such a change scales without
    turning (:func:`_radial`): that offset then vanishes for some value, where a = 0
    leaves x free (theta, and alpha, beta of a Hayati link, and what follows a turn of
    its frame)."""
    P0 = _params(b, links, None)
    out, singular = set(), set()
    for other, tol in _perturbed_builds(b, root, gauge, taken):
        moved = _moved(P0, _params(b, other[1], None), tol)
        out |= moved
        singular |= _radial(frames, links, other, moved)
    for j in sorted(singular):
        out |= {(j, "theta_offset")}
        if links[j].beta is not None:
            out |= {(j, "alpha"), (j, "beta")}
        twisted = _first_build([b.twisted(j, h) for h in (SENSITIVITY_STEP, -SENSITIVITY_STEP)],
                               root)
        if twisted is not None:
            out |= {(i, f) for i, f in _moved(P0, _params(b, twisted[1], None)) if i > j}
    return out


def _first_build(builders, root: _Root):
    """(frames, links) of the first of ``builders`` whose frame 0 can be placed, or None."""
    for builder in builders:
        try:
            return _build(builder, root)[:2]
        except ValueError:
            continue
    return None


def _perturbed_builds(b: _Builder, root: _Root, gauge, taken):
    """((frames, links), tol) with each template value in ``taken`` (but the last link's,
    which move nothing else) a step larger, or smaller if frame 0 cannot be placed so;
    then with frame 0 turned or slid by a step in its unabsorbed ``gauge``. ``tol``: the
    change that counts as moving with it, ``SENSITIVITY_TOL``, or half the step for the
    d of a link whose nearly parallel axes were built as parallel (``b.snapped``): their
    tilt phi couples the others to that d only weakly, by about phi."""
    for i, f in sorted(taken):
        if i < b.n - 1:
            other = _first_build([b.nudged(i, f, h) for h in (SENSITIVITY_STEP,
                                                              -SENSITIVITY_STEP)], root)
            if other is not None:
                weak = f == "d" and i in b.snapped
                yield other, 0.5 * SENSITIVITY_STEP if weak else SENSITIVITY_TOL
    phi, s = root.start
    for label, start in (("turn", (phi + SENSITIVITY_STEP, s)),
                         ("slide", (phi, s + SENSITIVITY_STEP))):
        if label in gauge:          # as is: no absorber to solve
            yield (_build(b, replace(root, start=start, absorbers=(None, None)))[:2],
                   SENSITIVITY_TOL)


def _radial(frames, links, other, moved) -> set:
    """Links j whose x is along an offset (``x_by_offset``) whose size a the build
    ``other`` changed without turning frame j+1 (by less than 1e-3 of the relative
    change of a)."""
    out = set()
    for j, L in enumerate(links[:-1]):
        if L.x_by_offset and (j, "a") in moved:
            turn = np.max(np.abs(other[0][j + 1][:3, :3] - frames[j + 1][:3, :3]))
            if turn < 1e-3 * abs(other[1][j].a - L.a) / abs(L.a):
                out.add(j)
    return out


def _moved(P0, P1, tol: float = SENSITIVITY_TOL) -> set:
    """The (link, field)s that differ (by more than ``tol``) between two (n, 5) tables of
    :func:`_params`."""
    D = np.nan_to_num(P1 - P0)
    D[:, [0, 3, 4]] = _wrap(D[:, [0, 3, 4]])
    return {(int(i), _FIELDS[c]) for i, c in zip(*np.nonzero(np.abs(D) > tol))}


def undetermined_by_lines(arm: Arm, *, base_known: bool = False,
                          last_known: bool = False) -> list[str]:
    """Names of ``arm``'s parameters that its joint axes alone do not determine.

    These are the parameters :func:`lines_to_arm` takes from the template (or sets by
    its zero rules) for an arm of this structure and those that move with them or with
    frame 0's unabsorbed turn or slide (``base_gauge``). The others come back exactly
    from the lines, whatever the template.
    ``base_known``: frame 0 is given (base2world), so link 1's theta_offset and d are
    fixed; ``last_known``: frame n is given (last2world). See the module docstring for
    the list of cases.
    """
    q = np.zeros(arm.n)
    lines = arm_to_lines(arm, q)
    res = lines_to_arm(lines, q, template=arm, hayati=[j.is_hayati for j in arm.joints],
                       base2world=np.eye(4) if base_known else None,
                       last2world=forward(arm, q)[0] if last_known else None)
    return list(res.undetermined)
