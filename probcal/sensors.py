"""Noise models of measuring devices, each with a random and a systematic part.

Every model is a dataclass of its parameters (SI: m, rad, N, N m) with
- ``random_sigma``: a dict of the ``sensors.yaml`` keys it answers for (SI), the standard
  deviation of its random part after averaging: what a dataset's ``sensors.yaml`` states;
- ``measure(true_values, rng)``: the reading of true values, systematic part plus random
  part. The systematic part belongs to one physical sensor: it is drawn once per instance
  from the Generator passed in (on the first ``measure`` or by ``draw_systematic(rng)``),
  kept in ``systematic_`` and reused by every later reading.

Numbers, unless marked otherwise, as the project brief quotes the seed paper (Hollerbach et
al. 1993, whose experimental section was not read: docs/seed_paper.md lists them as brief,
unverified); the makers' data sheets agree with the Optotrak 3020, Bird and F/T figures:
- Optotrak 3020: accuracy 0.1 mm in x, y and 0.15 mm in z (depth, the tracker frame's z);
  200 samples averaged per reading. The seed gives one figure per axis; we read it as the
  RMS error of one sample and split its variance evenly (our choice) between a random part
  (averaged down by sqrt(200)) and a systematic volumetric distortion (not averaged).
  Orientation (a rigid body of IREDs, optional) is derived as the position error over a
  10 cm body.
- Ascension Bird: 2.5 mm and 0.5 deg static accuracy (systematic distortion field), 25
  samples averaged; per-sample random noise 0.76 mm and 0.1 deg (Ascension's "static
  resolution" figures, 0.03 in and 0.1 deg).
- RVDT joint sensors: a 12-bit ADC over the joint range, 2 bits of noise (uniform over
  2**2 LSB: sigma 4/sqrt(12) LSB) plus rounding; a 2 % full-scale linearity error, a smooth
  function of angle fixed per sensor (Legendre P2..P4 in the normalized reading, so it is
  neither an offset nor a gain, scaled to a maximum of exactly 2 % of the range). That is
  the raw sensor read literally (profile ``sarcos1993-literal``); the ``sarcos1993``
  profile assumes calibrated sensors with a residual peak of 4 LSB (0.098 %), see
  :mod:`probcal.simulate.profiles` and docs/methods.md.
- Joint torque sensors: 1:2000 resolution, 0.1 % full-scale noise; systematic: an offset
  N(0, 0.1 % FS) per sensor (our choice; a constant offset is absorbed by docs/format.md's ``c``)
  and an optional gain error (default 0: no seed figure).
- Wrist F/T sensor, Assurance Technology FT 500/3000: 500 lbf and 3000 in-lbf full scale,
  1 % accuracy including cross-coupling: a fixed 6x6 matrix error per sensor, entries
  N(0, (1 %/3)^2) in full-scale units (so 1 % is a 3-sigma bound per coupling term);
  random noise 0.05 % FS and a 12-bit resolution (our choice: no seed figure).
- Stationary-joint deflection during CPA sweeps: up to 1 deg under PD control,
  proportional to the change of the joint's gravity load from the home configuration
  (a fixed compliance per joint; the largest deflection is U(0.5, 1) x 1 deg, our choice;
  1 mm for a prismatic joint).
- Modern: a laser tracker with 15 um + 6 um/m (per axis; split evenly between random and
  systematic as for the Optotrak; 0.01 deg per part for a 6-DOF probe, our choice; the
  makers state it as a maximum permissible error, about 2 sigma, so as an RMS it is about
  twice pessimistic),
  400,000-count encoders (rounding; systematic one-per-revolution eccentricity error of
  10 arcsec; linear joints 1 um counts and a 10 ppm scale error: our choices), a modern
  F/T sensor sized like an ATI Delta SI-660-60 (660/660/1980 N, 60 N m; 1 % coupling
  error; 0.02 % FS noise, 16-bit: our choices).
- Gaussian models (the ``ideal`` profile): exactly the stated sigma, nothing systematic.

Tracker distortion fields are smooth random vector fields, a sum of 4 plane waves with
wavelengths 0.5-1.5 x ``wavelength`` (1 m Optotrak, 0.5 m Bird, 2 m laser tracker; our
choice) scaled to the stated RMS per axis (the RMS over space and sensor instances).

Tracker models act in the tracker's own frame (positions (N, 3), rotations (N, 3, 3));
joint models on readings (N, n); wrench models on ``[fx, fy, fz, mx, my, mz]`` (N, 6).
Saturation at full scale is not modelled.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from probcal.spatial import so3_exp

DEG = np.pi / 180.0
ARCSEC = DEG / 3600.0
LBF = 4.4482216152605          # N
IN_LBF = 0.0254 * LBF          # N m
MM = 1e-3
UM = 1e-6


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _joint_sigmas(per_joint, prismatic) -> dict:
    """sensors.yaml ``joints`` keys: ``sigma`` (RMS over revolute joints) and
    ``prismatic_sigma`` (over prismatic ones), each only if such joints exist."""
    per_joint = np.broadcast_to(np.asarray(per_joint, dtype=float), np.shape(prismatic))
    out = {}
    if (~prismatic).any():
        out["sigma"] = _rms(per_joint[~prismatic])
    if prismatic.any():
        out["prismatic_sigma"] = _rms(per_joint[prismatic])
    return out


@dataclass
class _Device:
    """Shared lifetime of the systematic part: drawn once, then reused."""

    systematic_: dict | None = field(default=None, init=False, repr=False, compare=False)

    def draw_systematic(self, rng: np.random.Generator):
        """Draw this instance's systematic part from ``rng`` unless already drawn; returns self."""
        if self.systematic_ is None:
            self.systematic_ = self._draw(rng)
        return self

    def _draw(self, rng) -> dict:
        return {}

    def _sys(self, rng) -> dict:
        return self.draw_systematic(rng).systematic_


# --------------------------------------------------------------------------------------
# Trackers: positions (and optionally orientations) in the tracker frame.

def _smooth_field(rng, modes: int, wavelength: float) -> dict:
    """A random smooth unit-RMS vector field on R^3: sum of ``modes`` plane waves."""
    direction = rng.normal(size=(modes, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    k = 2.0 * np.pi / (wavelength * rng.uniform(0.5, 1.5, size=modes))
    return {"kappa": direction * k[:, None], "phase": rng.uniform(0, 2 * np.pi, modes),
            # each mode's amplitude N(0, 2/modes): E|field_axis|^2 = 1
            "amp": rng.normal(scale=np.sqrt(2.0 / modes), size=(modes, 3))}


def _eval_field(f: dict, p: np.ndarray) -> np.ndarray:
    return np.sin(p @ f["kappa"].T + f["phase"]) @ f["amp"]


@dataclass
class PointTracker(_Device):
    """A tracker of marker positions (and orientations) in its own frame.

    Per axis (x, y, z of the tracker frame), at distance ``r`` from the tracker origin:
    systematic RMS ``systematic + systematic_per_m * r`` as a smooth distortion field
    (``modes`` plane waves of wavelength ~``wavelength``), random per-sample sigma
    ``sample_sigma + sample_sigma_per_m * r`` averaged over ``samples``. Orientation
    errors: rotation-vector field of RMS ``orientation_systematic`` and random
    ``orientation_sample_sigma / sqrt(samples)``, applied as ``R_meas = Exp(e) R``.
    ``random_sigma`` is the isotropic (RMS over axes) value at ``nominal_range``.
    """

    name: str = "tracker"
    systematic: tuple[float, float, float] = (0.0, 0.0, 0.0)
    systematic_per_m: float = 0.0
    sample_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sample_sigma_per_m: float = 0.0
    samples: int = 1
    orientation_systematic: float = 0.0
    orientation_sample_sigma: float = 0.0
    wavelength: float = 1.0
    modes: int = 4
    nominal_range: float = 2.5

    def _axis_sigmas(self, r, base, per_m) -> np.ndarray:
        return np.asarray(base, dtype=float) + per_m * np.asarray(r, dtype=float)[..., None]

    @property
    def random_sigma(self) -> dict:
        s = self._axis_sigmas(self.nominal_range, self.sample_sigma, self.sample_sigma_per_m)
        n = float(np.sqrt(self.samples))
        return {"position_sigma": _rms(s) / n,
                "orientation_sigma": float(self.orientation_sample_sigma) / n}

    @property
    def accuracy_sigma(self) -> dict:
        """The data-sheet view: the systematic and random parts in quadrature (isotropic,
        at ``nominal_range``), what a user who knows only the specification would state."""
        rnd = self.random_sigma
        sys = _rms(self._axis_sigmas(self.nominal_range, self.systematic,
                                     self.systematic_per_m))
        return {"position_sigma": float(np.hypot(sys, rnd["position_sigma"])),
                "orientation_sigma": float(np.hypot(self.orientation_systematic,
                                                    rnd["orientation_sigma"]))}

    def _draw(self, rng) -> dict:
        return {"position": _smooth_field(rng, self.modes, self.wavelength),
                "orientation": _smooth_field(rng, self.modes, self.wavelength)}

    def measure(self, p, rng: np.random.Generator) -> np.ndarray:
        """Measured positions (N, 3) of true positions ``p`` (N, 3), tracker frame."""
        p = np.asarray(p, dtype=float)
        sys = self._sys(rng)
        r = np.linalg.norm(p, axis=-1)
        s_sys = self._axis_sigmas(r, self.systematic, self.systematic_per_m)
        s_rnd = self._axis_sigmas(r, self.sample_sigma, self.sample_sigma_per_m)
        return (p + s_sys * _eval_field(sys["position"], p)
                + rng.normal(size=p.shape) * s_rnd / np.sqrt(self.samples))

    def measure_rotation(self, R, p, rng: np.random.Generator) -> np.ndarray:
        """Measured orientations (N, 3, 3) of true ``R`` (N, 3, 3) at positions ``p`` (N, 3)."""
        R = np.asarray(R, dtype=float)
        sys = self._sys(rng)
        e = (self.orientation_systematic * _eval_field(sys["orientation"], np.asarray(p))
             + rng.normal(size=R.shape[:-2] + (3,))
             * self.orientation_sample_sigma / np.sqrt(self.samples))
        return so3_exp(e) @ R


_OPTO = np.array([0.1, 0.1, 0.15]) * MM * np.sqrt(0.5)   # half of each axis' variance


@dataclass
class Optotrak3020(PointTracker):
    """Northern Digital Optotrak 3020 (seed: 0.1/0.1/0.15 mm, 200 samples averaged)."""

    name: str = "optotrak"
    systematic: tuple[float, float, float] = tuple(_OPTO)
    sample_sigma: tuple[float, float, float] = tuple(_OPTO)
    samples: int = 200
    orientation_systematic: float = float(_rms(_OPTO) / 0.1)
    orientation_sample_sigma: float = float(_rms(_OPTO) / 0.1)


@dataclass
class AscensionBird(PointTracker):
    """Ascension Bird (seed: 2.5 mm, 0.5 deg; 25 samples averaged)."""

    name: str = "bird"
    systematic: tuple[float, float, float] = (2.5 * MM,) * 3
    sample_sigma: tuple[float, float, float] = (0.0254 * 0.03,) * 3
    samples: int = 25
    orientation_systematic: float = 0.5 * DEG
    orientation_sample_sigma: float = 0.1 * DEG
    wavelength: float = 0.5


@dataclass
class LaserTracker(PointTracker):
    """A modern laser tracker: 15 um + 6 um/m per axis, split evenly random/systematic.

    Orientation (a 6-DOF probe) is given 0.01 deg per part (our choice).
    """

    name: str = "laser_tracker"
    systematic: tuple[float, float, float] = (15 * UM * np.sqrt(0.5),) * 3
    systematic_per_m: float = 6 * UM * np.sqrt(0.5)
    sample_sigma: tuple[float, float, float] = (15 * UM * np.sqrt(0.5),) * 3
    sample_sigma_per_m: float = 6 * UM * np.sqrt(0.5)
    orientation_systematic: float = 0.01 * DEG
    orientation_sample_sigma: float = 0.01 * DEG
    wavelength: float = 2.0


@dataclass
class GaussianTracker(_Device):
    """Isotropic Gaussian noise of exactly ``position_sigma`` / ``orientation_sigma``."""

    name: str = "tracker"
    position_sigma: float = 0.0
    orientation_sigma: float = 0.0

    @property
    def random_sigma(self) -> dict:
        return {"position_sigma": float(self.position_sigma),
                "orientation_sigma": float(self.orientation_sigma)}

    def measure(self, p, rng: np.random.Generator) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        return p + rng.normal(scale=self.position_sigma, size=p.shape)

    def measure_rotation(self, R, p, rng: np.random.Generator) -> np.ndarray:
        R = np.asarray(R, dtype=float)
        return so3_exp(rng.normal(scale=self.orientation_sigma, size=R.shape[:-2] + (3,))) @ R


# --------------------------------------------------------------------------------------
# Joint position sensors: readings (N, n) of true joint values (rad or m).

def _legendre_2_4(u: np.ndarray) -> np.ndarray:
    """P2, P3, P4 at u (...,) -> (..., 3): orthogonal to constants and lines on [-1, 1]."""
    return np.stack([(3 * u ** 2 - 1) / 2, (5 * u ** 3 - 3 * u) / 2,
                     (35 * u ** 4 - 30 * u ** 2 + 3) / 8], axis=-1)


@dataclass
class RVDT(_Device):
    """RVDT joint sensors read by a ``bits`` ADC spanning each joint's ``limits`` (n, 2).

    Reading = ``lo + lsb * clip(round((q + e(q) - lo) / lsb + noise))`` with noise uniform
    over ``2**noise_bits`` LSB (sigma ``2**noise_bits / sqrt(12)`` LSB) and the linearity
    error ``e(q) = linearity * span * g(u)``, ``u`` the reading normalized to [-1, 1] and
    ``g`` a random combination of Legendre P2..P4 with max |g| = 1, fixed per sensor.
    ``prismatic`` (n,) marks linear sensors (only to split ``random_sigma``).
    """

    limits: np.ndarray = field(default_factory=lambda: np.array([[-np.pi, np.pi]]))
    bits: int = 12
    noise_bits: int = 2
    linearity: float = 0.02
    prismatic: np.ndarray | None = None

    def __post_init__(self):
        self.limits = np.atleast_2d(np.asarray(self.limits, dtype=float))
        self.prismatic = (np.zeros(len(self.limits), dtype=bool) if self.prismatic is None
                          else np.asarray(self.prismatic, dtype=bool).reshape(len(self.limits)))

    @property
    def span(self) -> np.ndarray:
        return self.limits[:, 1] - self.limits[:, 0]

    @property
    def lsb(self) -> np.ndarray:
        return self.span / 2 ** self.bits

    @property
    def noise_lsb(self) -> float:
        return 2 ** self.noise_bits / np.sqrt(12.0)

    @property
    def random_sigma(self) -> dict:
        return _joint_sigmas(self.lsb * np.sqrt(self.noise_lsb ** 2 + 1 / 12), self.prismatic)

    def _draw(self, rng) -> dict:
        n = len(self.limits)
        coef = rng.normal(size=(n, 3))
        g = _legendre_2_4(np.linspace(-1, 1, 401))          # (401, 3)
        peak = np.abs(g @ coef.T).max(axis=0)                # (n,)
        return {"coef": coef / peak[:, None]}

    def linearity_error(self, q, rng: np.random.Generator) -> np.ndarray:
        """The systematic error e(q) (N, n) of this instance."""
        q = np.asarray(q, dtype=float)
        u = 2 * (q - self.limits[:, 0]) / self.span - 1
        g = np.einsum("...jk,jk->...j", _legendre_2_4(u), self._sys(rng)["coef"])
        return self.linearity * self.span * g

    def measure(self, q, rng: np.random.Generator) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        lo, lsb = self.limits[:, 0], self.lsb
        x = (q + self.linearity_error(q, rng) - lo) / lsb
        x = x + rng.uniform(-0.5, 0.5, size=q.shape) * 2 ** self.noise_bits
        counts = np.clip(np.round(x), 0, 2 ** self.bits - 1)
        return lo + counts * lsb


@dataclass
class Encoder(_Device):
    """Incremental/absolute encoders: ``counts`` per revolution (revolute joints) or
    ``linear_resolution`` m per count (prismatic joints, ``prismatic`` mask (n,)).

    Random part: rounding to a count (sigma ``lsb / sqrt(12)``). Systematic: a
    one-per-revolution eccentricity error ``eccentricity * sin(q + phi)`` (random phase per
    sensor) for revolute joints and a scale error ``N(0, scale_error) * q`` for prismatic.
    """

    prismatic: np.ndarray = field(default_factory=lambda: np.zeros(1, dtype=bool))
    counts: int = 400_000
    linear_resolution: float = 1 * UM
    eccentricity: float = 10 * ARCSEC
    scale_error: float = 10e-6

    def __post_init__(self):
        self.prismatic = np.atleast_1d(np.asarray(self.prismatic, dtype=bool))

    @property
    def lsb(self) -> np.ndarray:
        return np.where(self.prismatic, self.linear_resolution, 2 * np.pi / self.counts)

    @property
    def random_sigma(self) -> dict:
        return _joint_sigmas(self.lsb / np.sqrt(12.0), self.prismatic)

    def _draw(self, rng) -> dict:
        n = len(self.prismatic)
        return {"phase": rng.uniform(0, 2 * np.pi, n),
                "scale": rng.normal(scale=self.scale_error, size=n)}

    def measure(self, q, rng: np.random.Generator) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        s = self._sys(rng)
        err = np.where(self.prismatic, s["scale"] * q,
                       self.eccentricity * np.sin(q + s["phase"]))
        return np.round((q + err) / self.lsb) * self.lsb


@dataclass
class GaussianJoints(_Device):
    """Joint readings with Gaussian noise, nothing systematic: ``sigma`` (rad) on revolute
    joints, ``prismatic_sigma`` (m) on the joints marked in ``prismatic`` (n,)."""

    sigma: float = 0.0
    prismatic_sigma: float = 0.0
    prismatic: np.ndarray = field(default_factory=lambda: np.zeros(1, dtype=bool))

    def __post_init__(self):
        self.prismatic = np.atleast_1d(np.asarray(self.prismatic, dtype=bool))

    @property
    def sigmas(self) -> np.ndarray:
        """(n,) per-joint sigma."""
        return np.where(self.prismatic, self.prismatic_sigma, self.sigma)

    @property
    def random_sigma(self) -> dict:
        return _joint_sigmas(self.sigmas, self.prismatic)

    def measure(self, q, rng: np.random.Generator) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        return q + rng.normal(size=q.shape) * self.sigmas


# --------------------------------------------------------------------------------------
# Joint torque sensors: torques (N, n), N m (N for a prismatic joint).

@dataclass
class JointTorqueSensor(_Device):
    """Strain-gauge joint torque sensors of full scale ``full_scale`` (n,).

    Reading = quantize(``(1 + g) tau + b + noise``, ``resolution * FS``), noise
    N(0, ``noise * FS``); systematic offset ``b ~ N(0, offset * FS)`` and gain error
    ``g ~ N(0, gain)``, fixed per sensor.
    """

    full_scale: np.ndarray = field(default_factory=lambda: np.array([100.0]))
    resolution: float = 1 / 2000
    noise: float = 0.001
    offset: float = 0.001
    gain: float = 0.0

    def __post_init__(self):
        self.full_scale = np.atleast_1d(np.asarray(self.full_scale, dtype=float))

    @property
    def random_sigma(self) -> dict:
        return {"torque_sigma": _rms(self.full_scale * np.sqrt(
            self.noise ** 2 + self.resolution ** 2 / 12))}

    def _draw(self, rng) -> dict:
        n = len(self.full_scale)
        return {"offset": rng.normal(scale=self.offset, size=n) * self.full_scale,
                "gain": rng.normal(scale=self.gain, size=n)}

    def measure(self, tau, rng: np.random.Generator) -> np.ndarray:
        tau = np.asarray(tau, dtype=float)
        s = self._sys(rng)
        x = ((1 + s["gain"]) * tau + s["offset"]
             + rng.normal(size=tau.shape) * self.noise * self.full_scale)
        step = self.resolution * self.full_scale
        return np.round(x / step) * step


@dataclass
class GaussianTorques(_Device):
    """Joint torques with Gaussian noise ``sigma``, nothing systematic."""

    sigma: float = 0.0

    @property
    def random_sigma(self) -> dict:
        return {"torque_sigma": float(self.sigma)}

    def measure(self, tau, rng: np.random.Generator) -> np.ndarray:
        tau = np.asarray(tau, dtype=float)
        return tau + rng.normal(scale=self.sigma, size=tau.shape)


# --------------------------------------------------------------------------------------
# Wrist force/torque sensors: wrenches [f; m] (N, 6) in the sensor frame.

@dataclass
class ForceTorqueSensor(_Device):
    """A six-axis F/T sensor of full scale ``full_scale`` (6,) = forces (N), moments (N m).

    In full-scale units ``u = w / FS``: reading ``FS * ((I + E) u + o + noise)``,
    quantized to ``resolution * FS``; ``E`` (6x6, entries N(0, (accuracy/3)^2)) is the
    fixed calibration/cross-coupling error and ``o ~ N(0, offset)`` a fixed bias, both
    per sensor; noise N(0, ``noise``) per axis.
    """

    name: str = "ft"
    full_scale: np.ndarray = field(default_factory=lambda: np.ones(6))
    accuracy: float = 0.01
    noise: float = 0.0005
    resolution: float = 1 / 4096
    offset: float = 0.0

    def __post_init__(self):
        self.full_scale = np.asarray(self.full_scale, dtype=float).reshape(6)

    @property
    def random_sigma(self) -> dict:
        s = self.full_scale * np.sqrt(self.noise ** 2 + self.resolution ** 2 / 12)
        return {"force_sigma": _rms(s[:3]), "moment_sigma": _rms(s[3:])}

    def _draw(self, rng) -> dict:
        return {"coupling": rng.normal(scale=self.accuracy / 3, size=(6, 6)),
                "offset": rng.normal(scale=self.offset, size=6)}

    def measure(self, w, rng: np.random.Generator) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        s = self._sys(rng)
        u = w / self.full_scale
        u = u + u @ s["coupling"].T + s["offset"] + rng.normal(scale=self.noise, size=w.shape)
        return np.round(u / self.resolution) * self.resolution * self.full_scale


@dataclass
class FT500_3000(ForceTorqueSensor):
    """Assurance Technology FT 500/3000: 500 lbf and 3000 in-lbf full scale, 1 % accuracy."""

    name: str = "ft500_3000"
    full_scale: np.ndarray = field(
        default_factory=lambda: np.array([500 * LBF] * 3 + [3000 * IN_LBF] * 3))


@dataclass
class ModernFT(ForceTorqueSensor):
    """A modern F/T sensor sized like an ATI Delta SI-660-60 (our choice of numbers)."""

    name: str = "modern_ft"
    full_scale: np.ndarray = field(
        default_factory=lambda: np.array([660.0, 660.0, 1980.0, 60.0, 60.0, 60.0]))
    noise: float = 0.0002
    resolution: float = 1 / 65536


@dataclass
class GaussianWrench(_Device):
    """Wrenches with Gaussian noise ``force_sigma`` (N) and ``moment_sigma`` (N m)."""

    force_sigma: float = 0.0
    moment_sigma: float = 0.0

    @property
    def random_sigma(self) -> dict:
        return {"force_sigma": float(self.force_sigma),
                "moment_sigma": float(self.moment_sigma)}

    def measure(self, w, rng: np.random.Generator) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        s = np.array([self.force_sigma] * 3 + [self.moment_sigma] * 3)
        return w + rng.normal(size=w.shape) * s


# --------------------------------------------------------------------------------------
# CPA: stationary joints deflect under PD control as the gravity load changes.

@dataclass
class ServoDeflection(_Device):
    """Deflection of PD-servoed stationary joints: ``delta_j = k_j * dtau_j``.

    ``dtau`` (N, n) is the change of each joint's gravity torque from the home
    configuration (zero for the swept joint). The compliance ``k_j`` is set so that the
    largest deflection of joint j over the batch is ``u_j * max_deflection_j`` with
    ``u_j ~ U(0.5, 1)`` drawn once per instance: the seed's "up to 1 deg".
    ``max_deflection`` (n,): rad for revolute joints, m for prismatic ones.
    """

    max_deflection: np.ndarray = field(default_factory=lambda: np.array([1.0 * DEG]))

    def __post_init__(self):
        self.max_deflection = np.atleast_1d(np.asarray(self.max_deflection, dtype=float))

    @classmethod
    def for_joints(cls, prismatic, angle=1.0 * DEG, length=1.0 * MM) -> "ServoDeflection":
        return cls(max_deflection=np.where(np.asarray(prismatic, dtype=bool), length, angle))

    @property
    def random_sigma(self) -> dict:
        return {}

    def _draw(self, rng) -> dict:
        return {"fraction": rng.uniform(0.5, 1.0, size=len(self.max_deflection))}

    def measure(self, dtau, rng: np.random.Generator) -> np.ndarray:
        """Deflections (N, n) for gravity-torque changes ``dtau`` (N, n)."""
        dtau = np.asarray(dtau, dtype=float)
        peak = np.abs(dtau).max(axis=0)
        k = np.where(peak > 0, self._sys(rng)["fraction"] * self.max_deflection
                     / np.where(peak > 0, peak, 1.0), 0.0)
        return dtau * k
