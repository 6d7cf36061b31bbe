"""Joint deflection under the tool's weight: compliance and backlash (a non-geometric model).

A joint reading is not the link's angle when the joint gives under load. For revolute
joint j (1-based, axis z_{j-1} through o_{j-1}, frame 0 coordinates) the link angle is

    q_link_j = q'_j + c_j m_j(q') + b_j tanh(m_j(q') / s),   q'_j = q_j - dbar_j

- ``m_j(q') = z_{j-1} . ((p_load - o_{j-1}) x g)`` (m): the moment about the joint's axis
  of a unit force along gravity ``g`` (a unit vector in frame 0) at the load point
  ``p_load`` (fixed in the last frame n), with the arm at ``q'``; the weight of the hand and
  tool is lumped there. Positive when gravity turns the joint positively.
- ``c_j`` (rad/m) is the joint's compliance: its deflection per metre of that moment arm
  (the weight over the joint's stiffness);
- ``b_j`` (rad) is half its backlash: gravity holds the joint against one end of its free
  play or the other, by the sign of the moment; ``s`` (m, :data:`SMOOTHING`) smooths the
  switch where the moment changes sign.
- ``dbar_j = c_j mbar_j + b_j tbar_j`` is the mean deflection over the fitted poses:
  ``mbar_j`` and ``tbar_j`` (the ``reference``, fixed at the start of a calibration) are the
  means of ``m_j`` and of ``tanh(m_j / s)`` over them. It is a reparametrization, exact
  for every prediction: the arm's ``theta_offset`` of joint j is larger by ``dbar_j`` than
  without it, and the readings are reduced by it first. What it buys is the rigid part:
  the arm alone (arm.yaml without deflection.yaml) is the arm at the fitted poses' mean
  deflection rather than at none, a sensible rigid model for a reader who ignores the
  deflection. A model without a reference (a simulator's truth, an older
  deflection.yaml) has zeros and ``q' = q``, and so has a joint whose offset the
  calibration holds at nominal or pulls to it by a prior: there the reference would change
  what 'nominal' means (the arm at no deflection, as CAD and a simulator's truth give it),
  not only the parametrization.

Both enter the kinematics only through the joint readings and linearly: ``q_link = q +
D(q) e`` with ``e`` the deflection parameters (per modelled joint: compliance, then
backlash) and ``D`` (N, n, k) the regressor, whose columns are ``m_j(q') - mbar_j`` and
``tanh(m_j(q') / s) - tbar_j``. Within one solve ``D`` is fixed (computed at
that solve's starting geometry); probcal.calibration then solves again with ``D`` at the
estimate (the calibrated arm, the load point at the estimated markers' centroid) until the
load point settles, so that the fit and evaluation, which computes ``D`` at the
calibrated arm, use the same model.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.spatial import cross

#: m: moment arm over which backlash switches sides (tanh); chosen once, not tuned
SMOOTHING = 0.01
TERMS = ("compliance", "backlash")
#: default gravity in frame 0: -z (frame 0's z up, an arm standing on the floor)
DOWN = (0.0, 0.0, -1.0)


@dataclass(frozen=True)
class Deflection:
    """Which joints deflect, the load point and gravity, and the parameters (SI)."""

    joints: tuple                              # joint indices (0-based), revolute
    load_point: np.ndarray                     # (3,) in the last DH frame, m
    gravity: np.ndarray = field(default_factory=lambda: np.array(DOWN))   # (3,) unit, frame 0
    smoothing: float = SMOOTHING
    values: np.ndarray | None = None           # (2 k,) [c_j, b_j] per joint; None = zeros
    # (2 k,) bool: terms estimated; a held one stays at its value (0: not determined)
    free: np.ndarray | None = None
    held: dict = field(default_factory=dict)   # held term name -> why
    # (2 k,) [mbar_j, tbar_j] per joint: the means of the regressor's columns [m_j,
    # tanh(m_j / s)] over the fitted poses (the module docstring); None = zeros
    reference: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "gravity", unit_direction(self.gravity))
        object.__setattr__(self, "load_point", np.asarray(self.load_point, dtype=float))
        object.__setattr__(self, "joints", tuple(int(j) for j in self.joints))
        v = np.zeros(self.size) if self.values is None else np.asarray(self.values, float)
        if v.shape != (self.size,):
            raise ValueError(f"deflection values must be ({self.size},), got {v.shape}")
        object.__setattr__(self, "values", v)
        f = np.ones(self.size, dtype=bool) if self.free is None else \
            np.asarray(self.free, dtype=bool)
        if f.shape != (self.size,):
            raise ValueError(f"deflection free mask must be ({self.size},), got {f.shape}")
        object.__setattr__(self, "free", f)
        r = np.zeros(self.size) if self.reference is None else \
            np.asarray(self.reference, dtype=float)
        if r.shape != (self.size,) or not np.all(np.isfinite(r)):
            raise ValueError(f"deflection reference must be ({self.size},) finite, got {r!r}")
        object.__setattr__(self, "reference", r)

    @property
    def size(self) -> int:
        return len(TERMS) * len(self.joints)

    def names(self, arm: Arm) -> list[str]:
        """Parameter names, ``deflection.<joint>.compliance`` / ``.backlash``."""
        return [f"deflection.{arm.joints[j].name}.{t}" for j in self.joints for t in TERMS]

    @staticmethod
    def kinds() -> tuple:
        """Quantity kind per term (probcal.units): compliance is angle per length."""
        return ("compliance", "angle")

    def with_values(self, values) -> "Deflection":
        return replace(self, values=np.asarray(values, dtype=float))

    def regressor(self, arm: Arm, q) -> np.ndarray:
        """D (N, n, k): d q_link / d e at readings ``q`` (N, n) for ``arm``'s geometry (its
        offsets relative to this model's reference: the moment arms are evaluated at
        ``q`` minus the mean deflection)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        return self._columns(arm, q - self.mean_deflection(arm.n)) - \
            self._spread(arm.n, self.reference)

    def mean_deflection(self, n: int) -> np.ndarray:
        """(n,) the deflection that the reference takes out of the link angles, per joint
        (``compliance * mean_moment + backlash * mean_tanh``; 0 for other joints)."""
        return self._spread(n, self.reference) @ self.values

    def centred(self, arm: Arm, q, skip=()) -> "Deflection":
        """This model, taken to have no reference (``arm``'s offsets relative to none),
        with its reference at the means of its regressor's columns over the readings
        ``q`` (N, n), the poses about to be fitted; 0 for the joints in ``skip``."""
        cols = self._columns(arm, np.atleast_2d(np.asarray(q, dtype=float)))
        return replace(self, reference=np.array(
            [0.0 if j in skip else cols[:, j, 2 * i + t].mean()
             for i, j in enumerate(self.joints) for t in range(len(TERMS))]))

    def joint_shift(self, n: int, other: "Deflection") -> np.ndarray:
        """(n,) what to add to ``theta_offset`` to express this model's arm in ``other``'s
        reference (for the joints both model; the others unchanged): e.g. a simulator's
        truth, which has none, beside an estimate whose reference is the fitted poses'."""
        ref = self.reference.copy()
        for i, j in enumerate(self.joints):
            if j in other.joints:
                k = other.joints.index(j)
                ref[2 * i:2 * i + 2] = other.reference[2 * k:2 * k + 2]
        return self._spread(n, ref - self.reference) @ self.values

    def _columns(self, arm: Arm, q) -> np.ndarray:
        """The regressor's columns [m_j, tanh(m_j / s)] at readings ``q`` for ``arm``
        (taken as is), without the reference."""
        m = moment_arms(arm, q, self.load_point, self.gravity)
        D = np.zeros((m.shape[0], arm.n, self.size))
        for i, j in enumerate(self.joints):
            D[:, j, 2 * i] = m[:, j]
            D[:, j, 2 * i + 1] = np.tanh(m[:, j] / self.smoothing)
        return D

    def _spread(self, n: int, per_term) -> np.ndarray:
        """(n, k): ``per_term`` (k,) in its joint's row."""
        out = np.zeros((n, self.size))
        for i, j in enumerate(self.joints):
            out[j, 2 * i:2 * i + 2] = per_term[2 * i:2 * i + 2]
        return out

    def link_angles(self, arm: Arm, q, D: np.ndarray | None = None) -> np.ndarray:
        """q_link (N, n) = q + D e (``D`` from :meth:`regressor` when not given)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        D = self.regressor(arm, q) if D is None else D
        return q + D @ self.values


def unit_direction(v, what: str = "gravity") -> np.ndarray:
    """``v`` (3,) scaled to unit length, or a ValueError unless it is a finite, non-zero
    3-vector (scaled by its largest entry first: tiny or huge vectors do not underflow)."""
    try:
        g = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        g = np.zeros(0)
    big = np.max(np.abs(g)) if g.shape == (3,) else 0.0
    if not (np.isfinite(big) and big > 0):
        raise ValueError(f"{what} must be a finite, non-zero 3-vector, got {v!r}")
    g = g / big
    return g / np.linalg.norm(g)


def arm_in_reference(arm: Arm, model: Deflection, other: Deflection) -> Arm:
    """``arm`` (whose joint angles ``model`` deflects) with the joint offsets that predict
    the same under ``other``'s reference (:meth:`Deflection.joint_shift`)."""
    shift = model.joint_shift(arm.n, other)
    return replace(arm, joints=tuple(replace(j, theta_offset=j.theta_offset + s) if s else j
                                     for j, s in zip(arm.joints, shift)))


def moment_arms(arm: Arm, q, load_point, gravity) -> np.ndarray:
    """(N, n) signed moment arms (m) of a unit force along ``gravity`` (frame 0) at
    ``load_point`` (last frame) about each joint's axis; 0 for prismatic joints."""
    F = kin.frames(arm, np.atleast_2d(np.asarray(q, dtype=float)))
    T = F[:, -1]
    p = T[:, :3, :3] @ np.asarray(load_point, dtype=float) + T[:, :3, 3]      # (N, 3)
    z, o = F[:, :-1, :3, 2], F[:, :-1, :3, 3]                                  # (N, n, 3)
    g = np.broadcast_to(np.asarray(gravity, dtype=float), o.shape)
    m = np.sum(z * cross(p[:, None, :] - o, g), axis=-1)
    return np.where(arm.revolute_mask, m, 0.0)


#: a term is determined when its regressor column varies by this much over the poses:
#: compliance m (std of the moment arm), backlash (std of the tanh, which is 1 when the
#: moment's sign splits the poses in half)
MIN_SPREAD = {"compliance": 0.005, "backlash": 0.1}


def undetermined(model: Deflection, arm: Arm, D: np.ndarray) -> dict:
    """Term index -> why, for the terms the poses cannot determine (their regressor hardly
    varies: then they only shift the joint offset)."""
    out = {}
    cols = D.reshape(-1, arm.n, model.size)
    for i, j in enumerate(model.joints):
        for t, term in enumerate(TERMS):
            spread = float(np.std(cols[:, j, 2 * i + t]))
            if spread < MIN_SPREAD[term]:
                what = (f"the load's moment arm about its axis has a standard deviation of "
                        f"{1e3 * spread:.2g} mm over the poses, below 5 mm"
                        if term == "compliance" else
                        f"the load's moment about its axis hardly changes sign (std of "
                        f"tanh(m / s) {spread:.2g}, below 0.1)")
                out[2 * i + t] = f"{arm.joints[j].name} {term}: not determined by these poses ({what})"
    return out


def undetermined_terms(model: Deflection, arm: Arm, D: np.ndarray) -> list[str]:
    """The messages of :func:`undetermined`, in term order."""
    return [msg for _, msg in sorted(undetermined(model, arm, D).items())]


def with_determined_terms(model: Deflection, arm: Arm, D: np.ndarray, file=None) -> Deflection:
    """``model`` with the terms the poses cannot determine held at 0 (and why); a joint
    none of whose terms is determined is a CalibrationError naming it."""
    from probcal.errors import CalibrationError
    bad = undetermined(model, arm, D)
    for i, j in enumerate(model.joints):
        if 2 * i in bad and 2 * i + 1 in bad:
            raise CalibrationError(file, f"{bad[2 * i]}; and its backlash neither: "
                                         f"{arm.joints[j].name} cannot be modelled from these "
                                         f"poses")
    if not bad:
        return model
    free = model.free.copy()
    free[list(bad)] = False
    values = model.values.copy()
    values[list(bad)] = 0.0
    names = model.names(arm)
    return replace(model, free=free, values=values,
                   held={names[k]: msg for k, msg in bad.items()})


def deflection_joints(arm: Arm, names, file=None, what: str = "--deflection") -> tuple:
    """Joint indices for ``names`` (revolute joints of ``arm``), in chain order; errors
    name the option ``what``."""
    from probcal.errors import CalibrationError
    out = []
    for name in [names] if isinstance(names, str) else names:     # one name, or several
        if name not in arm.joint_names:
            raise CalibrationError(file, f"{what} names {name!r}, not a joint of "
                                         f"{arm.name} ({', '.join(arm.joint_names)})")
        j = arm.joint_index(name)
        if not arm.joints[j].type == "revolute":
            raise CalibrationError(file, f"{what}: {name} is {arm.joints[j].type}; "
                                         f"only revolute joints deflect in this model")
        out.append(j)
    return tuple(sorted(set(out)))


def corrected_poses(deflection, arm: Arm, poses):
    """A poses table (docs/format.md columns) with its joint readings replaced by the link
    angles of ``deflection`` (the table itself when ``deflection`` is None)."""
    if deflection is None:
        return poses
    out = poses.copy()
    names = list(arm.joint_names)
    out[names] = deflection.link_angles(arm, poses[names].to_numpy(float))
    return out


def to_dict(model: Deflection, arm: Arm, units) -> dict:
    """deflection.yaml's mapping in ``units`` (probcal.units.Units; docs/format.md)."""
    L, A = units.length_scale, units.angle_scale
    joints = {}
    for i, j in enumerate(model.joints):
        c, b = model.values[2 * i:2 * i + 2]
        rm, rt = model.reference[2 * i:2 * i + 2]
        joints[arm.joints[j].name] = {"compliance": float(c / (A / L)), "backlash": float(b / A),
                                      "mean_moment": float(rm / L), "mean_tanh": float(rt)}
    return {"units": units.to_dict(),
            "model": MODEL_TEXT,
            "gravity": [float(v) for v in model.gravity],
            "load_point": [float(v / L) for v in model.load_point],
            "smoothing": float(model.smoothing / L),
            "joints": joints}


MODEL_TEXT = ("q_link = q' + compliance * m + backlash * tanh(m / smoothing), q' = q - "
              "(compliance * mean_moment + backlash * mean_tanh), m the moment arm at q' of a "
              "unit force along gravity at load_point about the joint's axis (the means, over "
              "the fitted poses, 0 when absent)")
#: m: a load point or smoothing beyond this is not an arm's (a wrong unit, most likely)
MAX_LENGTH = 100.0
#: per joint: the two terms, and optionally the reference (0 when absent: older files)
JOINT_KEYS = TERMS + ("mean_moment", "mean_tanh")
KEYS = ("units", "model", "gravity", "load_point", "smoothing", "joints")


def from_dict(data, arm: Arm, file=None) -> Deflection:
    """The Deflection of a deflection.yaml mapping (its ``units``), or a DatasetError
    naming what is wrong. Numbers must be YAML numbers (not booleans or strings); units
    must name both a length and an angle unit."""
    from probcal.dataset import _number, _vector3
    from probcal.errors import DatasetError
    from probcal.units import Units, UnitError

    def fail(msg):
        raise DatasetError(file, msg)

    if not isinstance(data, dict):
        fail("must be a mapping with units, gravity, load_point, smoothing and joints")
    missing = [k for k in KEYS if k not in data and k != "model"]
    if missing:
        fail(f"has no {', '.join(missing)}")
    extra = sorted(str(k) for k in data if k not in KEYS)
    if extra:
        fail(f"unknown keys {extra} (use {', '.join(KEYS)})")
    u = data["units"]
    if not isinstance(u, dict) or set(u) != {"length", "angle"}:
        fail(f"units must give exactly length and angle, like {{length: mm, angle: deg}}, "
             f"got {u!r}")
    try:
        units = Units.from_dict(u)
    except UnitError as e:
        fail(str(e))
    L, A = units.length_scale, units.angle_scale
    gravity = _vector3(data["gravity"], file, "gravity")
    if not np.any(gravity):
        fail("gravity must not be zero")
    load = _vector3(data["load_point"], file, "load_point") * L
    if not np.linalg.norm(load) <= MAX_LENGTH:
        fail(f"load_point is {np.linalg.norm(load):.3g} m from the last frame, beyond "
             f"{MAX_LENGTH:g} m: a wrong unit?")
    smoothing = _number(data["smoothing"], file, "smoothing")
    if not 0 < smoothing * L <= MAX_LENGTH:
        fail(f"smoothing must be above 0 and at most {MAX_LENGTH:g} m, got {smoothing!r}")
    joints = data["joints"]
    if not isinstance(joints, dict) or not joints:
        fail("joints must map each deflecting joint to its compliance and backlash")
    values = {}
    for name, terms in joints.items():
        if name not in arm.joint_names:
            fail(f"names joint {name!r}, not a joint of {arm.name}")
        j = arm.joint_index(name)
        if arm.joints[j].type != "revolute":
            fail(f"{name} is {arm.joints[j].type}; only revolute joints deflect")
        if not isinstance(terms, dict) or not set(TERMS) <= set(terms) <= set(JOINT_KEYS):
            fail(f"{name} must have compliance and backlash (and optionally mean_moment and "
                 f"mean_tanh), nothing else")
        c = _number(terms["compliance"], file, f"{name}.compliance")
        b = _number(terms["backlash"], file, f"{name}.backlash")
        rm = _number(terms.get("mean_moment", 0.0), file, f"{name}.mean_moment")
        rt = _number(terms.get("mean_tanh", 0.0), file, f"{name}.mean_tanh")
        if not abs(rt) <= 1:
            fail(f"{name}.mean_tanh must be within -1 ... 1 (a mean of tanh), got {rt!r}")
        values[j] = ((c * A / L, b * A), (rm * L, rt))
    order = sorted(values)
    return Deflection(joints=tuple(order), load_point=load, gravity=gravity,
                      smoothing=smoothing * L,
                      values=np.concatenate([values[j][0] for j in order]),
                      reference=np.concatenate([values[j][1] for j in order]))
