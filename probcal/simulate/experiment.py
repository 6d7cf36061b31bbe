"""The seed's experiment, simulated: ``simulate(arm, methods, profile, seed) -> Dataset``.

What is drawn (from independent streams of ``np.random.SeedSequence(seed)``, so the true
arm, frames and devices of a seed do not depend on which methods are asked for):
- the true arm: ``arm`` (the nominal, written as ``arm.yaml``) plus manufacturing errors
  (:mod:`probcal.simulate.truth`), written as ``truth/arm.yaml``;
- the true nuisance frames (``truth/frames.yaml``): one frame per tracker (open loop and CPA
  share it when the profile uses one tracker for both), markers ``m1..mK`` on the last link
  (the CPA marker is the Bird receiver ``bird_receiver`` in ``sarcos1993``), the F/T sensor frame
  ``ft_sensor = T_0n(q0) @ ft2last`` (true arm, clamped configuration);
- the devices' systematic errors (:mod:`probcal.simulate.profiles`, :mod:`probcal.sensors`),
  then each method's configurations and noise (:mod:`.open_loop`, :mod:`.cpa`, :mod:`.jmm`);
- with ``tool_deflection``, the open-loop poses' joints deflect under the tool's weight
  (:mod:`probcal.model.deflection`; load at the markers' centroid, gravity -z of frame 0),
  written as ``truth/deflection.yaml``.

The nominal ``frames.yaml`` holds rough guesses (``nominal_frames="rough"``: trackers
within ~5 cm and 3 deg, markers and the clamp within ~5 mm and 3 deg, the F/T frame
placed by the NOMINAL arm at the read clamped configuration) or nothing
(``nominal_frames="none"``). Without ``orientation`` the markers are point markers
(identity rotation, written without ``rpy``). docs/format.md's ``c`` of ``wrenches.csv`` is not
written anywhere: it is the gravity model's torques plus the torque sensors' offsets, and
a reader estimates it (e.g. as the mean of ``tau - J_F^T w`` over the rows).

:func:`simulate_holdout` adds held-out open-loop poses of the same truth, frames and
devices (new random configurations, from a stream of their own, so the calibration
dataset is the one :func:`simulate` writes without them).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from probcal.dataset import Dataset, Frames, default_sensors
from probcal.errors import ProbcalError
from probcal.model import kinematics as kin
from probcal.model.arm import Arm
from probcal.simulate import truth
from probcal.simulate.configurations import random_configurations, well_conditioned
from probcal.simulate.cpa import simulate_cpa
from probcal.simulate.jmm import simulate_jmm
from probcal.simulate.open_loop import simulate_open_loop
from probcal.simulate.profiles import PROFILE_DEFAULTS, PROFILES, make_devices, torque_full_scale
from probcal.units import Units

METHODS = ("open-loop", "cpa", "jmm")
DEG = np.pi / 180.0
# appended streams leave the earlier ones as they were (SeedSequence children by index)
_STREAMS = ("truth", "frames", "devices", "open-loop", "cpa", "jmm", "guess", "holdout")


@dataclass(frozen=True)
class Options:
    """Options of :func:`simulate` (SI)."""

    poses: int = 250                 # open loop: number of poses
    markers: int = 1                 # markers m1..mK on the last link
    orientation: bool = False        # also measure marker orientations (qw..qz)
    cpa_points: int = 30             # points per CPA sweep
    cpa_range: float = 0.8           # fraction of each joint's range swept
    jmm_repeats: int = 1             # repeats of the +/- trial pair per driven joint
    jmm_torque: float = 10.0         # trial torque of a revolute joint, N m
    jmm_force: float = 50.0          # trial force of a prismatic joint, N
    preload: float = 0.0             # fixture preload in null(J_F^T) (n < 6), N
    candidates: int = 2000           # random configurations searched for CPA home / JMM clamp
    link_mass: float = 2.0           # point mass per link of the gravity model, kg
    length_sigma: float = truth.LENGTH_SIGMA    # manufacturing error of a and d, m
    angle_sigma: float = truth.ANGLE_SIGMA      # of alpha and beta, rad
    offset_sigma: float = truth.OFFSET_SIGMA    # of theta_offset, rad
    nominal_frames: str = "rough"    # "rough" guesses in frames.yaml, or "none"
    units: Units | None = None       # file units (default: the arm's)
    sigmas: dict | None = None       # ideal profile: sensors.yaml sigmas (SI) to use
    tool_deflection: tuple = ()      # open loop: ((joint, compliance rad/m, backlash rad), ...)
    configurations: object = None    # open loop: (N, n) true configurations to measure
                                     # (SI; e.g. a probcal design plan) instead of random ones

    def check(self) -> "Options":
        def need(ok, what):
            if not ok:
                raise ProbcalError(None, f"simulate: {what}")
        for name in ("poses", "markers", "cpa_points", "jmm_repeats", "candidates"):
            v = getattr(self, name)
            need(isinstance(v, (int, np.integer)) and not isinstance(v, bool),
                 f"{name} must be an integer, got {v!r}")
        need(self.units is None or isinstance(self.units, Units),
             f"units must be a probcal.units.Units (e.g. Units('mm', 'deg')), got "
             f"{self.units!r}")
        need(self.poses >= 1, f"poses must be at least 1, got {self.poses}")
        need(self.markers >= 1, f"markers must be at least 1, got {self.markers}")
        need(self.cpa_points >= 3, f"cpa_points must be at least 3, got {self.cpa_points}")
        need(isinstance(self.cpa_range, (int, float, np.integer, np.floating))
             and not isinstance(self.cpa_range, bool) and 0.0 < self.cpa_range <= 1.0,
             f"cpa_range must be in (0, 1], got {self.cpa_range!r}")
        need(self.jmm_repeats >= 1, f"jmm_repeats must be at least 1, got {self.jmm_repeats}")
        for name in ("cpa_range", "jmm_torque", "jmm_force", "preload", "link_mass",
                     "length_sigma", "angle_sigma", "offset_sigma"):
            v = getattr(self, name)
            need(isinstance(v, (int, float, np.integer, np.floating))
                 and not isinstance(v, bool) and np.isfinite(v),
                 f"{name} must be a finite number, got {v!r}")
        need(self.jmm_torque > 0, f"jmm_torque must be > 0, got {self.jmm_torque}")
        need(self.jmm_force > 0, f"jmm_force must be > 0, got {self.jmm_force}")
        need(self.preload >= 0, f"preload must be >= 0, got {self.preload}")
        need(self.candidates >= 1, f"candidates must be at least 1, got {self.candidates}")
        need(self.link_mass >= 0, f"link_mass must be >= 0, got {self.link_mass}")
        need(min(self.length_sigma, self.angle_sigma, self.offset_sigma) >= 0,
             "manufacturing error sigmas must be >= 0")
        need(self.nominal_frames in ("rough", "none"),
             f"nominal_frames must be 'rough' or 'none', got {self.nominal_frames!r}")
        if self.sigmas is not None:
            from probcal.simulate.profiles import check_sigmas
            check_sigmas(self.sigmas)
        if self.configurations is not None:
            q = np.asarray(self.configurations, dtype=float)
            need(q.ndim == 2 and len(q) >= 1, "configurations must be an (N, n) array of "
                                              "at least one configuration")
            need(bool(np.all(np.isfinite(q))), "configurations must be finite numbers")
        return self


def _options(options: dict) -> Options:
    known = {f.name for f in fields(Options)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ProbcalError(None, f"simulate: unknown options {unknown} "
                                 f"(known: {', '.join(sorted(known))})")
    return Options(**options).check()


def parse_methods(methods) -> list[str]:
    """Method names in canonical order from a list or a comma-separated string."""
    if isinstance(methods, str):
        methods = methods.split(",")
    given = [m.strip().lower().replace("_", "-") for m in methods if m.strip()]
    given = ["open-loop" if m == "openloop" else m for m in given]
    bad = sorted(set(given) - set(METHODS))
    if bad or not given:
        raise ProbcalError(None, f"unknown method{'s' if len(bad) > 1 else ''} {', '.join(map(repr, bad))} (use any of: {', '.join(METHODS)})"
                           if bad else f"no method given (use any of: {', '.join(METHODS)})")
    return [m for m in METHODS if m in given]


def simulate(arm: Arm, methods=METHODS, profile: str = "ideal", seed: int = 0,
             **options) -> Dataset:
    """A synthetic docs/format.md dataset of ``methods`` on ``arm`` (the nominal model).

    ``profile``: one of ``PROFILES`` (:mod:`probcal.simulate.profiles`); ``options``: the
    fields of :class:`Options`, over the profile's ``PROFILE_DEFAULTS`` (e.g. sarcos1993's
    JMM trials), which apply to options not given. Returns a :class:`probcal.dataset.Dataset`
    (SI tables, ``truth_arm`` and ``truth_frames`` set); write it with
    :func:`probcal.dataset.write`. Raises ProbcalError for bad arguments.
    """
    return _simulate(arm, methods, profile, seed, 0, options)[0]


def simulate_holdout(arm: Arm, methods=METHODS, profile: str = "ideal", seed: int = 0,
                     holdout: int = 100, **options) -> tuple[Dataset, Dataset]:
    """``simulate(arm, methods, profile, seed, **options)`` and a second dataset of
    ``holdout`` further open-loop poses (pose ids following the first's) of the same true
    arm, frames and devices, for checking a calibration on poses it was not fitted to
    (``probcal evaluate``). Needs open-loop among ``methods``."""
    if holdout < 1:
        raise ProbcalError(None, f"simulate: holdout must be at least 1, got {holdout}")
    if "open-loop" not in parse_methods(methods):
        raise ProbcalError(None, "simulate: held-out poses are open-loop poses: add "
                                 "open-loop to the methods")
    return _simulate(arm, methods, profile, seed, holdout, options)


def _simulate(arm, methods, profile, seed, holdout: int, options: dict):
    from probcal.arms import resolve_arm
    arm = resolve_arm(arm)                    # a built-in name or arm.yaml path too
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ProbcalError(None, f"simulate: seed must be an integer >= 0, got {seed!r}")
    opts = _options({**PROFILE_DEFAULTS.get(profile, {}), **options})
    methods = parse_methods(methods)
    if profile not in PROFILES:
        raise ProbcalError(None, f"unknown profile {profile!r} (use one of: {', '.join(PROFILES)})")
    if opts.sigmas is not None and profile != "ideal":
        raise ProbcalError(None, f"simulate: sigmas apply to the ideal profile only "
                                 f"(profile {profile!r} states its devices' own)")
    nominal = arm if opts.units is None else arm.with_units(opts.units)
    rng = dict(zip(_STREAMS, map(np.random.default_rng,
                                 np.random.SeedSequence(seed).spawn(len(_STREAMS)))))
    true_arm = truth.perturb_arm(nominal, rng["truth"], opts.length_sigma,
                                 opts.angle_sigma, opts.offset_sigma)
    limits = nominal.limits()
    revolute = nominal.revolute_mask
    dev = make_devices(profile, nominal,
                       torque_full_scale(nominal, opts.jmm_torque, opts.jmm_force), opts.sigmas)
    for d in dev.all:
        d.draw_systematic(rng["devices"])

    # True nuisance frames, drawn in a fixed order whatever the methods.
    rf = rng["frames"]
    center = kin.forward(nominal, random_configurations(limits, 500, rf))[:, :3, 3].mean(axis=0)
    tracker_T = {dev.pose_tracker.name: truth.tracker_frame(rf, center)}
    circle_T = truth.tracker_frame(rf, center)
    tracker_T.setdefault(dev.circle_tracker.name, circle_T)
    axis = truth.last_axis(nominal)
    markers = {f"m{k + 1}": truth.tool_frame(rf, axis=axis) for k in range(opts.markers)}
    cpa_marker = truth.tool_frame(rf, axis=axis)
    ft2last = truth.tool_frame(rf)
    if not opts.orientation:
        for T in (*markers.values(), cpa_marker):
            T[:3, :3] = np.eye(3)
    circle_markers = markers if dev.circle_marker is None else {dev.circle_marker: cpa_marker}
    masses = np.full(nominal.n, opts.link_mass)
    tool_deflection = _tool_deflection(nominal, opts.tool_deflection, markers)

    tables, used_trackers, used_markers, sensor2base = {}, {}, {}, None
    planned = planned_configurations(nominal, opts.configurations)
    if "open-loop" in methods:
        name = dev.pose_tracker.name
        tables["poses"] = simulate_open_loop(
            true_arm, limits, tracker_T[name], markers, dev.pose_tracker, dev.joints,
            rng["open-loop"], poses=opts.poses, orientation=opts.orientation, tracker_name=name,
            deflection=tool_deflection, configurations=planned)
        if holdout:
            held = simulate_open_loop(
                true_arm, limits, tracker_T[name], markers, dev.pose_tracker, dev.joints,
                rng["holdout"], poses=holdout, orientation=opts.orientation,
                tracker_name=name, deflection=tool_deflection)
            held["pose"] += tables["poses"]["pose"].nunique()
        used_trackers[name] = tracker_T[name]
        used_markers.update(markers)
    elif planned is not None:
        raise ProbcalError(None, "simulate: configurations are open-loop poses: add open-loop "
                                 "to the methods")
    if "cpa" in methods:
        name = dev.circle_tracker.name
        first = next(iter(circle_markers.values()))
        home, _ = well_conditioned(nominal, first[:3, 3], rng["cpa"], opts.candidates)
        tables["circles"] = simulate_cpa(
            true_arm, limits, home, tracker_T[name], circle_markers, dev.circle_tracker,
            dev.joints, rng["cpa"], points=opts.cpa_points, sweep_range=opts.cpa_range,
            deflection=dev.deflection, masses=masses, orientation=opts.orientation,
            tracker_name=name)
        used_trackers[name] = tracker_T[name]
        used_markers.update(circle_markers)
    if "jmm" in methods:
        tables["wrenches"], sensor2base = simulate_jmm(
            true_arm, nominal, ft2last, dev.torques, dev.ft, dev.joints, rng["jmm"],
            magnitudes=np.where(revolute, opts.jmm_torque, opts.jmm_force), masses=masses,
            repeats=opts.jmm_repeats, preload=opts.preload, candidates=opts.candidates)

    points = set() if opts.orientation else set(used_markers)
    truth_frames = Frames(trackers=used_trackers, markers=used_markers, ft_sensor=sensor2base,
                          point_markers=points)
    if opts.nominal_frames == "none":
        frames = Frames()
    else:
        rg = rng["guess"]
        frames = Frames(
            trackers={k: truth.rough_guess(T, rg, 0.05, 3 * DEG) for k, T in used_trackers.items()},
            markers={k: truth.rough_guess(T, rg, 5e-3, 3 * DEG) for k, T in used_markers.items()},
            point_markers=set(points))
        for k in points:
            frames.markers[k][:3, :3] = np.eye(3)
        if sensor2base is not None:
            q0 = tables["wrenches"][nominal.joint_names].to_numpy()[:1]
            frames.ft_sensor = (kin.forward(nominal, q0)[0]
                                @ truth.rough_guess(ft2last, rg, 5e-3, 3 * DEG))

    stated = default_sensors()
    for section, sigmas in dev.stated().items():
        getattr(stated, section).update(sigmas)
    ds = Dataset(arm=nominal, frames=frames, sensors=stated, poses=tables.get("poses"),
                 circles=tables.get("circles"), wrenches=tables.get("wrenches"),
                 truth_arm=true_arm, truth_frames=truth_frames,
                 truth_deflection=tool_deflection if "open-loop" in methods else None)
    if not holdout:
        return ds, None
    name = dev.pose_tracker.name                  # the held-out poses' tracker and markers
    held_frames = Frames(trackers={name: frames.trackers[name]} if name in frames.trackers
                         else {}, markers={k: frames.markers[k] for k in markers
                                           if k in frames.markers},
                         point_markers={k for k in points if k in markers})
    held_truth = Frames(trackers={name: used_trackers[name]},
                        markers={k: used_markers[k] for k in markers},
                        point_markers={k for k in points if k in markers})
    return ds, Dataset(arm=nominal, frames=held_frames, sensors=stated, poses=held,
                       truth_arm=true_arm, truth_frames=held_truth,
                       truth_deflection=tool_deflection)


def planned_configurations(arm: Arm, configurations, file=None):
    """The (N, n) open-loop configurations asked for (SI), checked against the arm's size
    and joint limits; None for random ones. ``file``: the plan they were read from (its
    errors then name it and its row, the header being row 1)."""
    if configurations is None:
        return None
    q = np.asarray(configurations, dtype=float)
    if q.shape[1] != arm.n:
        raise ProbcalError(None, f"simulate: configurations have {q.shape[1]} joints, arm "
                                 f"{arm.name!r} has {arm.n}")
    lim = arm.limits()
    bad = np.argwhere((q < lim[:, 0] - 1e-12) | (q > lim[:, 1] + 1e-12))
    if len(bad):
        k, j = bad[0]
        joint = arm.joints[j]
        scale = arm.units.length_scale if joint.is_prismatic else arm.units.angle_scale
        unit = arm.units.length if joint.is_prismatic else arm.units.angle
        where = f"simulate: configuration {k + 1}" if file is None else f"row {k + 2}"
        raise ProbcalError(file, f"{where}: {joint.name} = "
                                 f"{q[k, j] / scale:.10g} {unit} is outside its limits "
                                 f"[{lim[j, 0] / scale:.10g}, {lim[j, 1] / scale:.10g}] {unit}")
    return q


def _tool_deflection(arm: Arm, terms, markers: dict):
    """The true joint deflection of ``terms`` ((joint, compliance, backlash), SI), the
    load at the centroid of the open-loop markers and gravity along -z of frame 0; None
    when there are none."""
    if not terms:
        return None
    from probcal.model.deflection import Deflection, deflection_joints
    values = {}
    for entry in terms:
        try:
            name, c, b = entry
            c, b = float(c), float(b)
        except (TypeError, ValueError):
            raise ProbcalError(None, f"simulate: tool_deflection entries are (joint, "
                                     f"compliance, backlash), got {entry!r}") from None
        j, = deflection_joints(arm, [name], what="simulate: tool_deflection")
        if not (np.isfinite(c) and np.isfinite(b)):
            raise ProbcalError(None, f"simulate: tool_deflection of {name} must be finite")
        values[j] = (c, b)
    order = sorted(values)
    load = np.mean([T[:3, 3] for T in markers.values()], axis=0)
    return Deflection(joints=tuple(order), load_point=load,
                      values=np.concatenate([values[j] for j in order]))
