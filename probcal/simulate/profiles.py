"""Simulation profiles: which devices measure, and what ``sensors.yaml`` says of them.

- ``ideal``: Gaussian noise of exactly the stated sigmas (``IDEAL_SIGMAS`` unless given),
  nothing systematic. One tracker (``tracker``) serves open loop and CPA.
- ``sarcos1993``: the seed's devices with their systematic errors (see
  :mod:`probcal.sensors`): Optotrak 3020 for open loop (tracker ``optotrak``), Ascension
  Bird for CPA (tracker ``bird``, its receiver ``bird_receiver`` as the marker), RVDT joint
  sensors (12-bit, 2 bits of noise; linearity: see below), joint torque sensors, the
  FT 500/3000 and the CPA servo deflection (<= 1 deg). ``sensors.yaml`` states the random
  parts only.
- ``sarcos1993-literal``: the same, with the RVDT linearity read literally.
- ``modern``: a laser tracker (``laser_tracker``) for open loop and CPA, 400,000-count
  encoders, joint torque sensors (1:65536 resolution, 0.05 % FS noise: our choice), a
  modern F/T sensor; no servo deflection (a stiff modern position servo).
  ``sensors.yaml`` states the random parts only.

The RVDT linearity, an assumption (docs/methods.md). The project brief quotes the seed as
giving the RVDTs a 2 % full-scale linearity (unverified: docs/seed_paper.md). Read literally (full scale = the joint's range, the error a smooth
P2..P4 curve of that peak, nothing calibrated: ``sarcos1993-literal``), a 180 deg joint is
off by up to 3.6 deg (0.7-1.6 deg RMS): open-loop marker residuals of about 15 mm RMS on
sarcos5 with a 0.1 mm Optotrak and, from the reading at the clamped configuration alone,
about 0.6 deg of JMM psi_a, more than the seed's total for JMM (0.4 deg, as our issue
quotes it); open loop stays the most accurate method all the same. We read the
2 % as the raw sensor's bound, and assume that the joint sensors were calibrated, as any
lab with a 0.1 mm Optotrak would do: a per-joint fit of the reading against a reference
removes the smooth error down to what the reading itself can resolve, its noise band.
``sarcos1993`` keeps the same smooth shape with a peak of ``RVDT_CALIBRATED_LINEARITY``
= 2**2 LSB of 2**12 (0.098 % of the range: 0.18 deg on a 180 deg joint, about 0.05 deg
RMS, the size of the random reading noise).

Experiment defaults (``PROFILE_DEFAULTS``), assumptions of what a 1993 lab would do,
stated, not fitted to the seed's Table 5 (whose trial loads, averaging and sweep ranges
could not be read). :func:`probcal.simulate.simulate` applies them under the user's
options (an explicit option wins). ``sarcos1993`` and ``sarcos1993-literal``:

- ``jmm_torque`` 30 N m: trial torques sized to the Sarcos arm's hydraulic joints (tens of
  N m, well inside a human-scale hydraulic arm's capacity) instead of the generic 10 N m,
  which loads the FT 500/3000 to about 1 % of its 2224 N range, where its 0.05 % FS noise
  is 2-5 % of the signal. The joint torque sensors' full scale stays ten times the trial
  torque (:func:`torque_full_scale`).
- ``jmm_repeats`` 25: 25 repetitions of each joint's +/- trial pair. The seed averaged its
  trackers (Optotrak 200 samples, Bird 25); a static clamped trial can be read as often as
  wished, and 25 readings per trial matches the Bird's averaging. Each repetition is one
  row of ``wrenches.csv`` with the per-reading sigmas of ``sensors.yaml`` (so the stated
  noise stays right), statistically the same as averaging 25 readings per trial.
- ``cpa_range`` 0.8 (the generic default, kept and stated): each joint swept over 80 % of
  the range in ``arm.yaml``, 10 % short of each limit (a hydraulic servo is not driven
  into its stops); nothing readable says the setup restricted the sweeps further.

Every profile uses the same manufacturing errors and nuisance frames
(:mod:`probcal.simulate.truth`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from probcal import sensors as S
from probcal.model.arm import Arm

PROFILES = ("ideal", "sarcos1993", "sarcos1993-literal", "modern")
DEG = np.pi / 180.0

_SARCOS1993_DEFAULTS = {"jmm_torque": 30.0, "jmm_repeats": 25, "cpa_range": 0.8}
#: per-profile defaults of :class:`probcal.simulate.experiment.Options` (module docstring)
PROFILE_DEFAULTS = {"ideal": {}, "sarcos1993": dict(_SARCOS1993_DEFAULTS),
                    "sarcos1993-literal": dict(_SARCOS1993_DEFAULTS), "modern": {}}

#: sarcos1993 RVDT linearity after the assumed joint-sensor calibration: peak error as a
#: fraction of the range, the ADC's noise band (2**noise_bits of 2**bits LSB)
RVDT_CALIBRATED_LINEARITY = 2 ** 2 / 2 ** 12

#: the ideal profile's stated (and simulated) sigmas, SI
IDEAL_SIGMAS = {
    "poses": {"position_sigma": 0.1e-3, "orientation_sigma": 0.01 * DEG},
    "circles": {"position_sigma": 0.1e-3, "orientation_sigma": 0.01 * DEG},
    "wrenches": {"torque_sigma": 0.05, "force_sigma": 0.5, "moment_sigma": 0.05},
    "joints": {"sigma": 0.002 * DEG, "prismatic_sigma": 2e-6},
}


@dataclass
class Devices:
    """The devices of one simulated experiment (each one physical instance)."""

    profile: str
    pose_tracker: object
    circle_tracker: object
    joints: object
    torques: object
    ft: object
    deflection: object | None = None
    circle_marker: str | None = None    # the CPA marker's own name, None: the open-loop markers

    @property
    def all(self) -> list:
        """Distinct device instances, in a fixed order (for drawing systematic parts)."""
        out = []
        for d in (self.pose_tracker, self.circle_tracker, self.joints, self.torques,
                  self.ft, self.deflection):
            if d is not None and not any(d is o for o in out):
                out.append(d)
        return out

    def stated(self) -> dict:
        """The ``sensors.yaml`` mapping (SI) of these devices' random parts (``joints``
        has ``sigma`` only with revolute joints, ``prismatic_sigma`` only with prismatic)."""
        return {"poses": self.pose_tracker.random_sigma,
                "circles": self.circle_tracker.random_sigma,
                "wrenches": {**self.torques.random_sigma, **self.ft.random_sigma},
                "joints": self.joints.random_sigma}


def torque_full_scale(arm: Arm, torque: float, force: float) -> np.ndarray:
    """Joint torque sensor full scales (n,): ten times the JMM trial torque (N m) or force (N)."""
    return 10.0 * np.where(arm.revolute_mask, torque, force)


def check_sigmas(sigmas: dict) -> None:
    """``sigmas`` has IDEAL_SIGMAS' sections and keys only, each a number >= 0 (a typo
    would otherwise keep the default noise without a word)."""
    from probcal.errors import ProbcalError
    if not isinstance(sigmas, dict):
        raise ProbcalError(None, f"simulate: sigmas must be a mapping like "
                                 f"{{'poses': {{'position_sigma': 1e-4}}}}, got {sigmas!r}")
    for section, values in sigmas.items():
        if section not in IDEAL_SIGMAS:
            raise ProbcalError(None, f"simulate: unknown sigmas section {section!r} (use "
                                     f"{', '.join(IDEAL_SIGMAS)})")
        if not isinstance(values, dict):
            raise ProbcalError(None, f"simulate: sigmas[{section!r}] must be a mapping of "
                                     f"{', '.join(IDEAL_SIGMAS[section])}")
        for key, v in values.items():
            if key not in IDEAL_SIGMAS[section]:
                raise ProbcalError(None, f"simulate: unknown sigmas[{section!r}] key {key!r} "
                                         f"(use {', '.join(IDEAL_SIGMAS[section])})")
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or \
                    not (np.isfinite(v) and v >= 0):
                raise ProbcalError(None, f"simulate: sigmas[{section!r}][{key!r}] must be a "
                                         f"number >= 0, got {v!r}")


def make_devices(profile: str, arm: Arm, full_scale, sigmas: dict | None = None) -> Devices:
    """The devices of ``profile`` for ``arm``; ``sigmas`` overrides the ideal profile's
    ``IDEAL_SIGMAS`` (same layout, SI; missing keys keep their defaults)."""
    if profile == "ideal":
        check_sigmas(sigmas or {})
        s = {k: {**v, **((sigmas or {}).get(k) or {})} for k, v in IDEAL_SIGMAS.items()}
        w = s["wrenches"]
        return Devices(profile, S.GaussianTracker(name="tracker", **s["poses"]),
                       S.GaussianTracker(name="tracker", **s["circles"]),
                       S.GaussianJoints(**s["joints"], prismatic=~arm.revolute_mask),
                       S.GaussianTorques(w["torque_sigma"]),
                       S.GaussianWrench(w["force_sigma"], w["moment_sigma"]))
    if profile in ("sarcos1993", "sarcos1993-literal"):
        linearity = 0.02 if profile == "sarcos1993-literal" else RVDT_CALIBRATED_LINEARITY
        rvdt = S.RVDT(arm.limits(), linearity=linearity, prismatic=~arm.revolute_mask)
        return Devices(profile, S.Optotrak3020(), S.AscensionBird(), rvdt,
                       S.JointTorqueSensor(full_scale), S.FT500_3000(),
                       S.ServoDeflection.for_joints(~arm.revolute_mask),
                       circle_marker="bird_receiver")
    if profile == "modern":
        tracker = S.LaserTracker()
        return Devices(profile, tracker, tracker, S.Encoder(~arm.revolute_mask),
                       S.JointTorqueSensor(full_scale, resolution=1 / 65536, noise=0.0005),
                       S.ModernFT())
    raise ValueError(f"unknown profile {profile!r} (use one of: {', '.join(PROFILES)})")
