"""Serial arm models: standard DH and Hayati links, revolute and prismatic joints.

Conventions (docs/format.md):
- Standard DH link ``A_j = Rz(theta_j) Tz(d_j) Tx(a_j) Rx(alpha_j)``; joint j moves about
  (or along) z_{j-1}. Revolute: ``theta_j = q_j + theta_offset_j``, ``d_j = d``.
  Prismatic: ``d_j = q_j + d``, ``theta_j = theta_offset_j``.
- Hayati link (a joint with ``beta``): ``A_j = Rz(theta_j) Tx(a_j) Rx(alpha_j) Ry(beta_j)``,
  no ``d``; revolute only.
- Inside probcal every length is metres and every angle radians; units are converted
  only when reading or writing files (see :mod:`probcal.units`).
- Parameter vector order: joints base to tip; per DH joint ``theta_offset, d, a, alpha``;
  per Hayati joint ``theta_offset, a, alpha, beta``. Names are ``<joint>.<field>``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Iterable, Sequence

import numpy as np

from probcal.units import SI, Units

#: the measurement files' own columns (docs/format.md), which no joint may be named
FILE_COLUMNS = ("pose", "sweep", "trial", "tracker", "marker", "x", "y", "z", "qw", "qx",
                "qy", "qz", "fx", "fy", "fz", "mx", "my", "mz")

DH_FIELDS = ("theta_offset", "d", "a", "alpha")
HAYATI_FIELDS = ("theta_offset", "a", "alpha", "beta")
FIELD_KIND = {"theta_offset": "angle", "d": "length", "a": "length", "alpha": "angle",
              "beta": "angle"}
JOINT_TYPES = ("revolute", "prismatic")


class ModelError(ValueError):
    """An arm description that is not a valid model."""


@dataclass(frozen=True)
class Joint:
    """One joint and the link it moves (SI units, radians).

    ``beta`` is None for a standard DH link and a float for a Hayati link.
    ``limits`` is ``(low, high)`` of the joint reading q (rad or m), or None.
    """

    name: str
    type: str = "revolute"
    a: float = 0.0
    d: float = 0.0
    alpha: float = 0.0
    theta_offset: float = 0.0
    beta: float | None = None
    limits: tuple[float, float] | None = None

    def __post_init__(self):
        if self.type not in JOINT_TYPES:
            raise ModelError(f"joint {self.name!r}: unknown type {self.type!r} "
                             f"(use revolute or prismatic)")
        if self.beta is not None and self.type == "prismatic":
            raise ModelError(f"joint {self.name!r}: a Hayati link (beta) must be revolute")
        if self.beta is not None and self.d != 0.0:
            raise ModelError(f"joint {self.name!r}: a Hayati link (beta) has no d")

    @property
    def is_hayati(self) -> bool:
        return self.beta is not None

    @property
    def is_prismatic(self) -> bool:
        return self.type == "prismatic"

    @property
    def fields(self) -> tuple[str, ...]:
        """Names of this joint's geometric parameters, in parameter-vector order."""
        return HAYATI_FIELDS if self.is_hayati else DH_FIELDS

    @property
    def params(self) -> np.ndarray:
        return np.array([getattr(self, f) for f in self.fields], dtype=float)

    def with_params(self, values: Sequence[float]) -> "Joint":
        return replace(self, **{f: float(v) for f, v in zip(self.fields, values)})


@dataclass(frozen=True)
class Arm:
    """A serial chain ``T_0n(q) = A_1 ... A_n`` (frame 0: base, frame n: last link)."""

    name: str
    joints: tuple[Joint, ...]
    units: Units = SI  # the units its files are written in; values here are always SI

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple(self.joints))
        if not self.joints:
            raise ModelError(f"arm {self.name!r} has no joints")
        names = [j.name for j in self.joints]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ModelError(f"arm {self.name!r}: duplicate joint names {sorted(dup)}")
        taken = [n for n in names if n in FILE_COLUMNS or n[:4] == "tau_" and n[4:] in names]
        if taken:
            raise ModelError(f"arm {self.name!r}: joint name{'s' * (len(taken) > 1)} "
                             f"{', '.join(map(repr, taken))} would be a column of the dataset "
                             f"files, which have {', '.join(FILE_COLUMNS)} and tau_<joint>: "
                             f"rename {'them' if len(taken) > 1 else 'it'}")

    # --- sizes and names -------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def param_names(self) -> list[str]:
        """Stable names of the geometric parameters, e.g. ``j2.theta_offset``."""
        return [f"{j.name}.{f}" for j in self.joints for f in j.fields]

    @property
    def param_kinds(self) -> list[str]:
        """'length' or 'angle' for each parameter, in vector order."""
        return [FIELD_KIND[f] for j in self.joints for f in j.fields]

    @property
    def n_params(self) -> int:
        return 4 * self.n

    @property
    def params(self) -> np.ndarray:
        """The parameter vector (SI), ``4 n`` long, in :attr:`param_names` order."""
        return np.concatenate([j.params for j in self.joints])

    def with_params(self, values: Sequence[float]) -> "Arm":
        """A copy with the parameter vector replaced (SI, :attr:`param_names` order)."""
        values = np.asarray(values, dtype=float)
        if values.shape != (self.n_params,):
            raise ModelError(f"expected {self.n_params} parameters, got {values.shape}")
        joints = tuple(j.with_params(values[4 * i:4 * i + 4]) for i, j in enumerate(self.joints))
        return replace(self, joints=joints)

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise ModelError(f"unknown joint {name!r} (arm {self.name!r} has "
                             f"{', '.join(self.joint_names)})") from None

    @property
    def revolute_mask(self) -> np.ndarray:
        return np.array([not j.is_prismatic for j in self.joints])

    @property
    def hayati_mask(self) -> np.ndarray:
        return np.array([j.is_hayati for j in self.joints])

    def limits(self) -> np.ndarray:
        """(n, 2) joint limits (rad or m): the model's, else +-pi revolute, [0, 0.5] m prismatic."""
        out = []
        for j in self.joints:
            if j.limits is not None:
                out.append(j.limits)
            else:
                out.append((0.0, 0.5) if j.is_prismatic else (-np.pi, np.pi))
        return np.array(out, dtype=float)

    # --- conversion to and from the docs/format.md mapping --------------------------------
    @classmethod
    def from_dict(cls, data: dict) -> "Arm":
        """Read the ``arm.yaml`` mapping (in its own units) into an SI model.

        Raises ModelError (or UnitError) with a message naming the joint and key.
        """
        if not isinstance(data, dict):
            raise ModelError("arm.yaml must be a mapping with name, units and joints")
        extra = sorted(set(data) - {"name", "units", "joints"})
        if extra and "units" not in data:    # a misspelt key (unit:) would read as m, rad
            raise ModelError(f"unknown keys {extra} and no units (arm.yaml has name, units, "
                             f"joints)")
        units = Units.from_dict(data.get("units"))
        raw = data.get("joints")
        if not isinstance(raw, list) or not raw:
            raise ModelError("'joints' must be a non-empty list")
        L, A = units.length_scale, units.angle_scale
        joints = []
        for i, jd in enumerate(raw):
            if not isinstance(jd, dict) or "name" not in jd:
                raise ModelError(f"joint {i + 1} must be a mapping with a 'name'")
            if not isinstance(jd["name"], (str, int)) or isinstance(jd["name"], bool):
                raise ModelError(f"joint {i + 1}: name must be a text, got {jd['name']!r}")
            name = str(jd["name"])
            known = {"name", "type", "a", "d", "alpha", "theta_offset", "beta", "limits"}
            extra = set(jd) - known
            if extra:
                raise ModelError(f"joint {name!r}: unknown keys {sorted(extra)}")
            jtype = str(jd.get("type", "revolute"))
            if "beta" in jd and "d" in jd:
                raise ModelError(f"joint {name!r}: a Hayati link (beta) has no d")

            def num(key, scale, default=0.0):
                v = jd.get(key, default)
                if isinstance(v, (bool, str)):
                    raise ModelError(f"joint {name!r}: {key} is not a number ({v!r})")
                try:
                    v = float(v)
                except (TypeError, ValueError):
                    raise ModelError(f"joint {name!r}: {key} is not a number ({v!r})") from None
                if not np.isfinite(v):
                    raise ModelError(f"joint {name!r}: {key} is not finite ({v!r})")
                return v * scale

            limits = None
            if jd.get("limits") is not None:
                lim = jd["limits"]
                qs = L if jtype == "prismatic" else A
                if not isinstance(lim, (list, tuple)) or len(lim) != 2 or \
                        any(isinstance(v, (bool, str)) for v in lim):
                    raise ModelError(f"joint {name!r}: limits must be [low, high], got {lim!r}")
                try:
                    lo, hi = (float(lim[0]) * qs, float(lim[1]) * qs)
                except (TypeError, ValueError):
                    raise ModelError(f"joint {name!r}: limits must be [low, high], got "
                                     f"{lim!r}") from None
                if not lo < hi:
                    raise ModelError(f"joint {name!r}: limits must have low < high")
                limits = (lo, hi)
            joints.append(Joint(
                name=name, type=jtype, a=num("a", L), d=num("d", L), alpha=num("alpha", A),
                theta_offset=num("theta_offset", A),
                beta=num("beta", A) if "beta" in jd else None, limits=limits))
        arm_name = data.get("name", "arm")
        if not isinstance(arm_name, (str, int)) or isinstance(arm_name, bool):
            raise ModelError(f"name must be a text, got {arm_name!r}")
        return cls(name=str(arm_name), joints=tuple(joints), units=units)

    def to_dict(self, units: Units | None = None) -> dict:
        """The ``arm.yaml`` mapping in ``units`` (default: the arm's own)."""
        units = units or self.units
        L, A = units.length_scale, units.angle_scale
        joints = []
        for j in self.joints:
            jd = {"name": j.name, "type": j.type, "a": j.a / L}
            if not j.is_hayati:
                jd["d"] = j.d / L
            jd["alpha"] = j.alpha / A
            jd["theta_offset"] = j.theta_offset / A
            if j.is_hayati:
                jd["beta"] = j.beta / A
            if j.limits is not None:
                qs = L if j.is_prismatic else A
                jd["limits"] = [j.limits[0] / qs, j.limits[1] / qs]
            joints.append({k: (float(v) if isinstance(v, (float, np.floating)) else v)
                           for k, v in jd.items()})
        return {"name": self.name, "units": units.to_dict(), "joints": joints}

    def with_units(self, units: Units) -> "Arm":
        return replace(self, units=units)


def joint_scales(arm: Arm, units: Units | None = None) -> np.ndarray:
    """(n,) SI per unit of each joint reading in ``units`` (default the arm's): the length
    unit for prismatic joints, the angle unit for revolute ones."""
    u = units or arm.units
    return np.array([u.length_scale if j.is_prismatic else u.angle_scale for j in arm.joints])


#: two models of one arm whose link lengths differ by this factor or more are in two
#: length units (m and mm: 1000), not two calibrations
SIZE_RATIO = 20.0


def joints_differ(arm: Arm, other: Arm) -> str | None:
    """How ``other``'s joints differ from ``arm``'s (names, order, types, or a size
    :data:`SIZE_RATIO` times another: a wrong length unit), or None."""
    if [j.name for j in other.joints] != [j.name for j in arm.joints]:
        return (f"joints ({', '.join(other.joint_names)}) are not "
                f"({', '.join(arm.joint_names)})")
    for a, b in zip(arm.joints, other.joints):
        if a.type != b.type:
            return f"joint {b.name!r} is {b.type}, not {a.type}"
    ratio = size_ratio(arm, other)
    if not 1.0 / SIZE_RATIO < ratio < SIZE_RATIO:
        size = link_size(arm)
        return (f"its links are {ratio:.3g} times as long "
                f"({ratio * size / other.units.length_scale:.4g} {other.units.length} against "
                f"{size / other.units.length_scale:.4g}): numbers in another length unit "
                f"than its arm.yaml says?")
    return None


def link_size(arm: Arm) -> float:
    """sum(|a| + |d|) over the joints (SI): the arm's scale."""
    return float(sum(abs(j.a) + abs(j.d) for j in arm.joints))


def size_ratio(arm: Arm, other: Arm) -> float:
    """``other``'s :func:`link_size` over ``arm``'s (1 when either is 0)."""
    a, b = link_size(arm), link_size(other)
    return b / a if a > 0 and b > 0 else 1.0


def param_scale(arm: Arm, units: Units) -> np.ndarray:
    """Per-parameter factor from SI to ``units`` (divide SI values by the scale)."""
    return np.array([units.scale(k) for k in arm.param_kinds])


def select_joints(arm: Arm, names: Iterable[str]) -> list[int]:
    """Indices of the named joints, with a clear error for an unknown one."""
    return [arm.joint_index(n) for n in names]
