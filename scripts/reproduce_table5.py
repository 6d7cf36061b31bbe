#!/usr/bin/env python
"""Reproduce the seed paper's Sarcos experiment (Hollerbach et al. 1993, Tables 2-5).

Per seed, one simulated experiment on the built-in ``sarcos5`` arm with the ``sarcos1993``
profile (:mod:`probcal.simulate.profiles`): open loop with the Optotrak (``--poses``, 250),
CPA sweeps with the Bird, JMM at one well-conditioned clamped configuration with the joint
torque sensors and the FT 500/3000, RVDT joint sensors, and the systematic errors of
:mod:`probcal.sensors`. Each method is calibrated by its classic estimator
(:class:`~probcal.classic.open_loop.OpenLoopLSQ`, :func:`~probcal.classic.cpa.cpa_calibrate`,
:func:`~probcal.classic.jmm.jmm_calibrate`) and by the factor graph
(:func:`probcal.calibration.calibrate` with ``['open-loop']``, ``['cpa']``, ``['jmm']``), and
the three are fused in one graph (``fused``: :func:`probcal.calibration.calibrate`, which
scales the noise of a method inconsistent with its stated sigmas, :mod:`probcal.reweight`).

psi (Table 5, the issue's definition): :func:`probcal.analysis.metrics.psi_l` / ``psi_a``,
RMS errors against the simulated truth over the parameters the method's graph result
reports identifiable (the paper's n/a entries excluded); a method's classic and graph
estimates are scored over the same set. Endpoint psi:
:func:`probcal.analysis.metrics.endpoint_psi`, our reading of what the paper, which had no
truth, could measure (docs/methods.md): each method's DH parameters predict held-out
Optotrak poses (as many as open loop calibrates on, drawn the same way with the same
devices) after the tracker and marker frames are registered to them with the DH held;
the RMS position error (mm) and orientation error (deg). The Optotrak measures positions
and orientations (``Config.orientation``, the paper's abstract).

The graph's weights (``--stated``): by default sensors.yaml states the trackers' data-sheet
accuracy (:attr:`probcal.sensors.PointTracker.accuracy_sigma`: the systematic and random
parts in quadrature, Optotrak 0.084 mm, Bird 2.5 mm), as a lab that knows only the
specifications would; ``random`` keeps the profile's sensors.yaml (the random parts).

Written: ``--out`` (table5.csv, atomically), columns ``method, estimator, psi_l_mm,
psi_a_deg`` and ``endpoint_psi_l_mm, endpoint_psi_a_deg``, the means over seeds (``fused``
has only ``graph``); ``--plot`` a PNG of Table 5 (each seed a point, bars the means,
the paper's values as lines). Printed: a progress line per seed, Tables 2-4 (our DH estimates per
method, mean +- spread over seeds, beside the truth; the paper's values could not be
read), Table 5 in both measures beside the paper's numbers (as our issue quotes them), the
ranking verdicts, the other RVDT reading's Table 5 (``--compare``), and the error budget
in both measures.

Error budget. Each source below is switched off in turn (``marginal``: psi with all sources
minus psi with that one off, what removing it would buy) and switched on alone (``alone``:
psi with only that source and the manufacturing errors, the error it causes by itself;
independent sources add roughly in quadrature, so the quadrature sum of the ``alone`` rows
is printed against the all-on psi). ``alone`` is the budget proper; ``marginal`` shows what
is masked. Off means: a systematic part set to zero; a random part (and a quantization
step) scaled by ``RANDOM_OFF`` (1e-3). The stated sigmas (``sensors.yaml``, the graph's
weights) are those of the all-on devices in every run, so every run uses the same
estimator. Same seeds, same random streams: the runs are paired.

    python scripts/reproduce_table5.py [--seeds 10] [--out table5.csv]
        [--rvdt calibrated|literal] [--no-compare] [--budget both|alone|marginal|none]
        [--budget-seeds 5] [--sources LIST] [--poses N] [--cpa-points N]
        [--cpa-range F] [--jmm-torque NM] [--jmm-repeats N] [--stated accuracy|random]
        [--plot table5.png] [--jobs 1] [--strict]

Experiment options not given take the profile's defaults
(:data:`probcal.simulate.profiles.PROFILE_DEFAULTS`; sarcos1993: 250 poses, 30 points over
80 % of each joint's range, JMM +/-30 N m with 25 pairs per joint); the first line printed
shows the options used.

RVDT readings (``--rvdt``): ``calibrated`` is profile ``sarcos1993``, ``literal`` profile
``sarcos1993-literal`` (see :mod:`probcal.simulate.profiles` and docs/methods.md).

Exit status 0 (1 with ``--strict`` when a must-show verdict fails; 2 for bad arguments or
a calibration error, printed as one line).
"""
from __future__ import annotations

import os

# many small dense problems: BLAS threads only contend (as in probcal.cli); set before
# numpy is imported, inherited by the worker processes; a user's setting is kept
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402
from multiprocessing import get_context  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from probcal.analysis.metrics import endpoint_psi, psi_a, psi_l  # noqa: E402
from probcal.arms import builtin_arm  # noqa: E402
from probcal.calibration import calibrate  # noqa: E402
from probcal.classic.cpa import cpa_calibrate  # noqa: E402
from probcal.classic.jmm import jmm_calibrate  # noqa: E402
from probcal.classic.open_loop import OpenLoopLSQ  # noqa: E402
from probcal.errors import CalibrationError, ProbcalError  # noqa: E402
from probcal.plots import save_png_atomic  # noqa: E402
from probcal.problem import (AXIS_TIE_LENGTH, AXIS_TIE_RATIO, initial_values,  # noqa: E402
                             measurements)
from probcal.simulate import experiment, simulate  # noqa: E402
from probcal.simulate.profiles import PROFILE_DEFAULTS  # noqa: E402
from probcal.sensors import AscensionBird, Optotrak3020  # noqa: E402
from probcal.solve import solve  # noqa: E402
from probcal.commands.args import positive_int  # noqa: E402
from probcal.dataset import write_csv_atomic  # noqa: E402

ARM = "sarcos5"
METHODS = ("open-loop", "cpa", "jmm")
ROWS = [("open-loop", "classic"), ("open-loop", "graph"), ("cpa", "classic"), ("cpa", "graph"),
        ("jmm", "classic"), ("jmm", "graph"), ("fused", "graph")]
#: Table 5 as our issue quotes it (the paper's tables could not be read): psi_l mm, psi_a deg
PAPER_TABLE5 = {"open-loop": (2.0, 0.3), "cpa": (45.0, 1.2), "jmm": (17.0, 0.4)}
PAPER_ORDER = ("open-loop", "jmm", "cpa")          # best to worst on psi_l
PROFILE = {"calibrated": "sarcos1993", "literal": "sarcos1993-literal"}
RANDOM_OFF = 1e-3
DEG = np.pi / 180.0
#: CPA axis ties of the fallback (graph_calibrate), relative to the circle point sigma
FALLBACK_TIE_RATIO = 10 * AXIS_TIE_RATIO


# --- error sources ----------------------------------------------------------------------
def _scale(t, k):
    return tuple(np.asarray(t, dtype=float) * k)


def _optotrak_systematic(d):
    d.pose_tracker.systematic = (0.0, 0.0, 0.0)
    d.pose_tracker.orientation_systematic = 0.0


def _optotrak_noise(d):
    d.pose_tracker.sample_sigma = _scale(d.pose_tracker.sample_sigma, RANDOM_OFF)
    d.pose_tracker.orientation_sample_sigma *= RANDOM_OFF


def _bird_systematic(d):
    d.circle_tracker.systematic = (0.0, 0.0, 0.0)
    d.circle_tracker.orientation_systematic = 0.0


def _bird_noise(d):
    d.circle_tracker.sample_sigma = _scale(d.circle_tracker.sample_sigma, RANDOM_OFF)
    d.circle_tracker.orientation_sample_sigma *= RANDOM_OFF


def _rvdt_linearity(d):
    d.joints.linearity = 0.0


def _rvdt_noise(d):
    d.joints.bits += 10                    # LSB (and the 2-bit noise, in LSB) / 1024


def _deflection(d):
    d.deflection.max_deflection = d.deflection.max_deflection * 0.0


def _torque_sensor(d):
    t = d.torques
    t.noise *= RANDOM_OFF
    t.resolution *= RANDOM_OFF
    t.offset = 0.0
    t.gain = 0.0


def _ft_coupling(d):
    d.ft.accuracy = 0.0
    d.ft.offset = 0.0


def _ft_noise(d):
    d.ft.noise *= RANDOM_OFF
    d.ft.resolution *= RANDOM_OFF


#: name -> (what it is, how to switch it off: a Devices edit or simulate() options)
SOURCES = {
    "optotrak-systematic": ("Optotrak distortion field (half of 0.1/0.1/0.15 mm)",
                            _optotrak_systematic),
    "optotrak-noise": ("Optotrak random part (200 samples averaged)", _optotrak_noise),
    "bird-systematic": ("Bird distortion field (2.5 mm, 0.5 deg)", _bird_systematic),
    "bird-noise": ("Bird random part (25 samples averaged)", _bird_noise),
    "rvdt-linearity": ("RVDT smooth linearity error", _rvdt_linearity),
    "rvdt-noise": ("RVDT 2-bit noise and 12-bit quantization", _rvdt_noise),
    "cpa-deflection": ("CPA stationary-joint servo deflection (<= 1 deg)", _deflection),
    "torque-sensor": ("joint torque sensors: noise, 1:2000 steps, offsets", _torque_sensor),
    "ft-coupling": ("F/T 1 % calibration/cross-coupling matrix", _ft_coupling),
    "ft-noise": ("F/T noise (0.05 % FS) and 12-bit steps", _ft_noise),
    "manufacturing": ("manufacturing errors of the arm (truth vs nominal)",
                      {"length_sigma": 0.0, "angle_sigma": 0.0, "offset_sigma": 0.0}),
}


@contextlib.contextmanager
def sources_off(names):
    """Simulate with the named SOURCES switched off (patches the profile's device maker
    for the duration; the devices' random draws are unchanged, so runs stay paired)."""
    edits = [SOURCES[n][1] for n in names if callable(SOURCES[n][1])]
    original = experiment.make_devices

    def make_devices(*args, **kwargs):
        devices = original(*args, **kwargs)
        for edit in edits:
            edit(devices)
        return devices

    experiment.make_devices = make_devices
    try:
        yield
    finally:
        experiment.make_devices = original


def simulate_options(names) -> dict:
    out = {}
    for n in names:
        if isinstance(SOURCES[n][1], dict):
            out.update(SOURCES[n][1])
    return out


# --- one seed ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Config:
    """Experiment options; None: the profile's default (``PROFILE_DEFAULTS``, then
    :class:`probcal.simulate.experiment.Options`)."""

    rvdt: str = "calibrated"
    poses: int | None = None
    cpa_points: int | None = None
    cpa_range: float | None = None
    jmm_torque: float | None = None
    jmm_repeats: int | None = None
    orientation: bool = True          # the Optotrak measures endpoint orientation too
    stated: str = "accuracy"          # trackers' sensors.yaml sigmas: "accuracy" or "random"

    def options(self) -> dict:
        """The options given (not None), passed to simulate() over the profile's defaults."""
        given = {"poses": self.poses, "cpa_points": self.cpa_points,
                 "cpa_range": self.cpa_range, "jmm_torque": self.jmm_torque,
                 "jmm_repeats": self.jmm_repeats, "orientation": self.orientation}
        return {k: v for k, v in given.items() if v is not None}

    def effective(self) -> dict:
        """Every option as simulate() will use it (given, else profile default, else Options')."""
        base = {k: getattr(experiment.Options(), k) for k in
                ("poses", "cpa_points", "cpa_range", "jmm_torque", "jmm_repeats",
                 "orientation")}
        return {**base, **PROFILE_DEFAULTS.get(PROFILE[self.rvdt], {}), **self.options()}


def simulate_seed(cfg: Config, seed: int, off=()):
    """The seed's dataset with the ``off`` sources switched off, and the held-out Optotrak
    poses that score it: (dataset, held-out poses). The experiment draws twice the open-loop
    poses; the first half is the dataset's ``poses.csv`` (what open loop calibrates on),
    the second, drawn the same way with the same devices, scores every method
    (``endpoint_psi``). Its ``sensors`` (the stated sigmas, which weight the graph) stay
    those of the devices with every source on: the estimator is the same in every run of
    the budget, only the errors change."""
    arm = builtin_arm(ARM)
    n_poses = cfg.effective()["poses"]
    opts = {**cfg.options(), "poses": 2 * n_poses}
    with sources_off(off):
        ds = simulate(arm, METHODS, PROFILE[cfg.rvdt], seed, **{**opts, **simulate_options(off)})
    if off:
        ds.sensors = simulate(arm, METHODS, PROFILE[cfg.rvdt], seed, **opts).sensors
    if cfg.stated == "accuracy":
        ds.sensors.poses.update(Optotrak3020().accuracy_sigma)
        ds.sensors.circles.update(AscensionBird().accuracy_sigma)
    held = ds.poses["pose"].to_numpy() >= n_poses
    heldout = ds.poses.loc[held].reset_index(drop=True)
    ds.poses = ds.poses.loc[~held].reset_index(drop=True)
    return ds, heldout


def _nominal(ds) -> dict:
    return {"trackers": ds.frames.trackers, "markers": ds.frames.markers,
            "ft_sensor": ds.frames.ft_sensor}


def _stalled(result) -> bool:
    """LM accepted no step: the result is its initial values (on noisy data, a failure)."""
    return result.fit["iterations"] == 0


def _measurements(ds, methods, fallback: bool):
    if not fallback:
        return measurements(ds, methods)
    tie = FALLBACK_TIE_RATIO * ds.sensors.circles["position_sigma"]
    return measurements(ds, methods, axis_sigma_direction=tie / AXIS_TIE_LENGTH,
                        axis_sigma_position=tie)


def graph_calibrate(ds, methods):
    """:func:`probcal.calibration.calibrate`; when it fails with CPA data, the same solve
    with CPA axis ties ``FALLBACK_TIE_RATIO`` of the point sigma, still near-constraints.
    Two failures seen with the default ties (``AXIS_TIE_RATIO``): the covariance step
    ("covariance cannot be computed"), and LM stalling at its initial values (0 iterations,
    chi2/dof ~1e7: the estimate is the nominal arm, whose psi is only the manufacturing
    errors', so scoring it would flatter the graph). Where both converge, psi agrees to
    1e-9; stalled, the fallback agrees with the classic CPA. Returns (Result, fell_back)."""
    try:
        result = calibrate(ds, methods)
        if not (_stalled(result) and "cpa" in methods):
            return result, False
    except CalibrationError as e:
        if "covariance cannot be computed" not in str(e):
            raise
    meas = _measurements(ds, methods, True)
    return solve(meas, initial_values(ds, meas), nominal_frames=_nominal(ds)), True


def classic_calibrate(ds, method):
    """(calibrated arm, open-loop position residual RMS in m or None)."""
    if method == "open-loop":
        fit = OpenLoopLSQ().fit(ds.arm, ds.poses, ds.sensors)
        return fit.arm_, fit.result_.rms_position
    if method == "cpa":
        return cpa_calibrate(ds).arm, None
    return jmm_calibrate(ds).arm, None


def run_seed(cfg: Config, seed: int, off=(), classic: bool = True) -> dict:
    """psi of every (method, estimator) of one seed, and what Tables 2-4 need (SI)."""
    t0 = time.perf_counter()
    ds, heldout = simulate_seed(cfg, seed, off)
    truth = ds.truth_arm
    out = {"seed": seed, "truth": truth.params, "psi": {}, "endpoint": {}, "params": {},
           "determined": {},
           "rms": {}, "chi2_dof": {}, "fallbacks": 0, "scales": {},
           "pose_sigma": ds.sensors.poses["position_sigma"]}

    def score(key, arm, determined):
        out["psi"][key] = (psi_l(truth, arm, determined), psi_a(truth, arm, determined))
        out["endpoint"][key] = endpoint_psi(arm, heldout, ds.sensors)
        out["params"][key] = arm.params

    for method in (*METHODS, "fused"):
        result, fell_back = graph_calibrate(ds, list(METHODS) if method == "fused" else [method])
        out["fallbacks"] += fell_back
        p = result.parameters
        determined = p.loc[p["identifiable"].astype(bool), "name"].tolist()
        out["determined"][method] = [n for n in determined if n in truth.param_names]
        score((method, "graph"), result.arm, out["determined"][method])
        out["chi2_dof"][method] = result.fit["chi2"] / max(result.fit["dof"], 1)
        if method == "open-loop":
            out["rms"][("open-loop", "graph")] = result.fit["position_rms_after"]["open-loop"]
        if classic and method != "fused":
            arm, rms = classic_calibrate(ds, method)
            score((method, "classic"), arm, out["determined"][method])
            if rms is not None:
                out["rms"][(method, "classic")] = rms
        if method == "fused":
            out["scales"] = dict(result.fit.get("noise_scale") or {})
    out["seconds"] = time.perf_counter() - t0
    return out


def _run_one(args):
    cfg, seed, off, classic = args
    try:
        return run_seed(cfg, seed, off, classic)
    except ProbcalError as e:        # returned, not raised: it does not pickle across processes
        return {"error": (e.file, f"seed {seed}, sources off {list(off)}: {e.message}")}


def run_many(cfg: Config, seeds, off=(), classic=True, pool=None, label=None) -> list[dict]:
    """run_seed over seeds (in the process ``pool`` if given), a progress line per seed if
    labelled."""
    tasks = [(cfg, s, tuple(off), classic) for s in seeds]
    results = []

    def report(r, k):
        if label is None:
            return
        psi = r["psi"]
        parts = "  ".join(f"{m} {psi[(m, 'graph')][0]:.3g}" + (
            f"/{psi[(m, 'classic')][0]:.3g}" if (m, "classic") in psi else "")
            for m in (*METHODS, "fused"))
        print(f"  {label} seed {r['seed']} ({k}/{len(tasks)}, {r['seconds']:.1f} s): psi_l mm "
              f"graph/classic: {parts}", flush=True)

    for k, r in enumerate(map(_run_one, tasks) if pool is None else pool.map(_run_one, tasks), 1):
        if "error" in r:
            raise ProbcalError(*r["error"])
        results.append(r)
        report(r, k)
    return results


# --- tables -----------------------------------------------------------------------------
def psi_table(results, field: str = "psi") -> pd.DataFrame:
    """Per (method, estimator): mean and sd over seeds of psi_l (mm) and psi_a (deg);
    ``field`` 'psi' (parameter errors against the truth) or 'endpoint' (endpoint_psi)."""
    rows = []
    for method, est in ROWS:
        v = np.array([r[field][(method, est)] for r in results if (method, est) in r[field]])
        if not len(v):
            continue
        sd = v.std(axis=0, ddof=1) if len(v) > 1 else np.full(2, np.nan)
        rows.append({"method": method, "estimator": est, "psi_l_mm": v[:, 0].mean(),
                     "psi_a_deg": v[:, 1].mean(), "psi_l_sd": sd[0], "psi_a_sd": sd[1],
                     "n": len(v)})
    return pd.DataFrame(rows)


def _pm(mean, sd, fmt="{:.3g}"):
    return fmt.format(mean) + ("" if not np.isfinite(sd) else " +- " + fmt.format(sd))


def print_table5(table: pd.DataFrame, results, title: str, endpoint: bool = False):
    print(f"\n{title}")
    print(f"  {'method':<10} {'estimator':<9} {'psi_l mm (mean +- sd)':>22} "
          f"{'psi_a deg':>18}   {'paper psi_l':>11} {'psi_a':>6}")
    for _, r in table.iterrows():
        ref = PAPER_TABLE5.get(r.method)
        ptxt = f"{ref[0]:>11g} {ref[1]:>6g}" if ref else f"{'-':>11} {'-':>6}"
        print(f"  {r.method:<10} {r.estimator:<9} {_pm(r.psi_l_mm, r.psi_l_sd):>22} "
              f"{_pm(r.psi_a_deg, r.psi_a_sd):>18}   {ptxt}")
    rms = {k: np.mean([x["rms"][k] for x in results]) * 1e3
           for k in (("open-loop", "classic"), ("open-loop", "graph"))}
    print(f"  open-loop marker position residual RMS: classic {rms[('open-loop', 'classic')]:.3g}"
          f" mm, graph {rms[('open-loop', 'graph')]:.3g} mm (the Optotrak's stated sigma "
          f"{1e3 * results[0]['pose_sigma']:.2g} mm per axis)")
    chi = {m: np.mean([x["chi2_dof"][m] for x in results])
           for m in (*METHODS, "fused")}
    print("  graph chi2/dof: " + ", ".join(f"{m} {v:.3g}" for m, v in chi.items()))
    scales = {m: [x["scales"].get(m, 1.0) for x in results] for m in METHODS}
    print("  fused: calibrate scales the noise of a method inconsistent with its stated "
          "sigmas (probcal.reweight); scale of the stated sigmas, median [min, max] over "
          "seeds: " + ", ".join(
              f"{m} {np.median(v):.3g} [{min(v):.3g}, {max(v):.3g}]" for m, v in scales.items()))
    n_fb = sum(x["fallbacks"] for x in results)
    if n_fb:
        print(f"  note: {n_fb} of {(len(METHODS) + 1) * len(results)} graph calibrations with CPA data failed "
              f"with the default CPA axis ties (covariance step, or LM stalled at its initial "
              f"values) and were solved again with ties {FALLBACK_TIE_RATIO:g} of the point sigma")
    print("  paper: Table 5 as our issue quotes it (the paper's tables were not readable)")
    if endpoint:
        print("  endpoint psi: endpoint errors of each method's DH on held-out Optotrak poses "
              "(as many as open loop calibrates on, drawn alike), the tracker and marker frames "
              "registered to them by least squares with the DH held "
              "(probcal.analysis.metrics.endpoint_psi; our reading of what the paper, which "
              "had no truth, could measure)")
    else:
        print("  psi: RMS errors against the simulated truth of the DH parameters the method "
              "determines (probcal.analysis.metrics.psi_l / psi_a; the issue's definition)")


def print_parameter_tables(results, first_table: int = 2):
    """Tables 2-4: per method, our DH estimates (mean +- sd over seeds) beside the truth."""
    arm = builtin_arm(ARM)
    names, kinds = arm.param_names, arm.param_kinds
    scale = np.array([1e3 if k == "length" else 1 / DEG for k in kinds])
    truth = np.array([r["truth"] for r in results]) * scale
    nominal = arm.params * scale

    def ms(x):
        sd = x.std(axis=0, ddof=1) if len(x) > 1 else np.full(x.shape[1], np.nan)
        return x.mean(axis=0), sd

    print("\nTables 2-4: the paper's per-method parameter tables; their values and which table "
          "holds which method could not be read. Ours: DH estimates (mm, deg), mean +- sd over "
          f"{len(results)} seed(s); 'err' is the RMS over seeds of estimate - truth; the "
          "parameters the method does not determine (n/a) are left out.")
    for k, method in enumerate(METHODS):
        det = set(results[0]["determined"][method])
        print(f"\n  Table {first_table + k} (ours): {method}")
        print(f"    {'param':<16} {'nominal':>8} {'true':>18} {'classic':>18} {'graph':>18} "
              f"{'err classic':>11} {'err graph':>10}")
        t_m, t_s = ms(truth)
        cols = {}
        for est in ("classic", "graph"):
            est_v = np.array([r["params"][(method, est)] for r in results]) * scale
            d = est_v - truth
            ang = np.array([kk == "angle" for kk in kinds])
            d[:, ang] = (d[:, ang] + 180.0) % 360.0 - 180.0
            cols[est] = (*ms(est_v), np.sqrt(np.mean(d ** 2, axis=0)))
        for i, n in enumerate(names):
            if n not in det:
                continue
            print(f"    {n:<16} {nominal[i]:>8.4g} {_pm(t_m[i], t_s[i], '{:.4g}'):>18} "
                  f"{_pm(cols['classic'][0][i], cols['classic'][1][i], '{:.4g}'):>18} "
                  f"{_pm(cols['graph'][0][i], cols['graph'][1][i], '{:.4g}'):>18} "
                  f"{cols['classic'][2][i]:>11.3g} {cols['graph'][2][i]:>10.3g}")


# --- verdicts ---------------------------------------------------------------------------
def verdicts(table: pd.DataFrame, results, field: str = "psi") -> list[tuple[str, bool]]:
    """The must-show checks on ``field`` ('psi' parameters, 'endpoint'): the paper's ranking
    on psi_l (per estimator: each neighbouring pair of the paper's order paired over seeds,
    reproduced when every worse-minus-better mean is above 2 standard errors, NOT when one
    is below -2, otherwise not resolved by these seeds; a check fails only when NOT) and
    graph no worse than classic per method (paired over seeds: mean difference <= 2
    standard errors)."""
    out = []
    label = "psi_l" if field == "psi" else "endpoint psi_l"
    mean = {(r.method, r.estimator): r.psi_l_mm for _, r in table.iterrows()}
    for est in ("classic", "graph"):
        order = sorted(METHODS, key=lambda m: mean[(m, est)])
        text = " < ".join(f"{m} {mean[(m, est)]:.3g}" for m in order)
        pairs = []
        for better, worse in zip(PAPER_ORDER, PAPER_ORDER[1:]):
            d = np.array([r[field][(worse, est)][0] - r[field][(better, est)][0]
                          for r in results])
            se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("inf")
            pairs.append((f"{worse} - {better} {d.mean():+.3g} +- {se:.2g} mm",
                          d.mean() > 2 * se, d.mean() < -2 * se))
        reversed_ = any(p[2] for p in pairs)
        verdict = ("reproduced" if all(p[1] for p in pairs) else "NOT reproduced"
                   if reversed_ else f"not resolved by {len(results)} seed(s)")
        # --strict fails on a ranking the seeds reverse, not on one they cannot resolve
        out.append((f"ranking on {label} ({est}): {text} mm; paper: "
                    f"{' < '.join(PAPER_ORDER)}: {verdict} (paired: "
                    f"{'; '.join(p[0] for p in pairs)})", not reversed_))
    for m in METHODS:
        for k, unit in ((0, "psi_l mm"), (1, "psi_a deg")):
            d = np.array([r[field][(m, "graph")][k] - r[field][(m, "classic")][k]
                          for r in results])
            se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0
            ok = d.mean() <= 2 * se + 1e-12
            what = unit if field == "psi" else "endpoint " + unit
            out.append((f"{m}: graph - classic {what} = {d.mean():+.3g} (paired SE {se:.2g}): "
                        f"{'no worse' if ok else 'WORSE'}", ok))
    return out


# --- figure -----------------------------------------------------------------------------
MARKERS = {"classic": "o", "graph": "s"}


def plot_table5(results, path, title: str = "") -> Path:
    """PNG: psi_l and psi_a per method (parameter psi above, endpoint psi below), each seed
    a point, the mean a bar, classic and graph side by side, the paper's Table 5 (as our
    issue quotes it) a black line; log scale. Written to a temporary file, then renamed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = (*METHODS, "fused")
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    for row, (field, name) in enumerate((("psi", "parameter psi"),
                                         ("endpoint", "endpoint psi (held-out poses)"))):
        for col, (k, unit) in enumerate(((0, "psi_l (mm)"), (1, "psi_a (deg)"))):
            ax = axes[row, col]
            for i, m in enumerate(methods):
                for j, est in enumerate(("classic", "graph")):
                    v = np.array([r[field][(m, est)][k] for r in results
                                  if (m, est) in r[field]])
                    if not len(v):
                        continue
                    x = i + (j - 0.5) * 0.36
                    color = f"C{j}"
                    ax.hlines(v.mean(), x - 0.15, x + 0.15, color=color, lw=2.5,
                              label=f"{est} (mean)" if i == 0 else None)   # log axis: no bars
                    jitter = np.linspace(-0.08, 0.08, len(v)) if len(v) > 1 else [0.0]
                    ax.scatter(x + np.asarray(jitter), v, s=10, color=color,
                               marker=MARKERS[est], zorder=3)
                ref = PAPER_TABLE5.get(m)
                if ref:
                    ax.hlines(ref[k], i - 0.42, i + 0.42, color="k", lw=2,
                              label="paper (issue's quote)" if i == 0 else None)
            ax.set_yscale("log")
            ax.set_xticks(range(len(methods)), methods)
            ax.set_ylabel(unit)
            ax.set_title(name, fontsize=10)
            ax.grid(axis="y", which="both", alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="upper left")
    fig.suptitle(title or f"Table 5 over {len(results)} seed(s): each point a seed, the short "
                          f"lines the means")
    fig.tight_layout()
    return save_png_atomic(fig, path)


# --- error budget -----------------------------------------------------------------------
def budget(cfg, seeds, sources, modes, pool, base_results):
    """{mode: {source: psi_table}} for modes 'alone' and/or 'marginal'."""
    out = {}
    all_sources = list(SOURCES)
    measurement = [s for s in all_sources if s != "manufacturing"]
    out["fallbacks"] = [0, 0]                 # (graph calibrations that fell back, all)
    for mode in modes:
        out[mode] = {}
        for s in sources:
            if mode == "marginal":
                off = [s]
            else:   # alone: this source and the manufacturing errors; manufacturing alone: no
                off = [x for x in measurement if x != s]   # measurement error at all
            t = time.perf_counter()
            res = run_many(cfg, seeds, off, True, pool)
            out[mode][s] = {f: psi_table(res, f) for f in ("psi", "endpoint")}
            out["fallbacks"][0] += sum(r["fallbacks"] for r in res)
            out["fallbacks"][1] += (len(METHODS) + 1) * len(res)
            print(f"  budget {mode:<8} {s:<20} done ({time.perf_counter() - t:.0f} s)", flush=True)
    out["all"] = {f: psi_table(base_results, f) for f in ("psi", "endpoint")}
    return out


def print_budget(b, sources, n_seeds):
    cols = [(m, e) for m, e in ROWS]
    head = "".join(f"{(m[:4] + ' ' + e[0]):>10}" for m, e in cols)
    print(f"\nError budget over {n_seeds} seed(s) (columns: method, c = classic, g = graph).")
    for field, name in (("psi", "psi"), ("endpoint", "endpoint psi")):
        all_t = b["all"][field].set_index(["method", "estimator"])
        for metric, unit in (("psi_l_mm", "_l mm"), ("psi_a_deg", "_a deg")):
            for mode in ("alone", "marginal"):
                if mode not in b:
                    continue
                what = ("with only this source (and the manufacturing errors) on"
                        if mode == "alone" else "all on minus this source off")
                print(f"\n  {name}{unit}, {mode}: {what}")
                print(f"    {'source':<20}{head}")
                print(f"    {'all sources on':<20}" + "".join(
                    f"{all_t.loc[c, metric]:>10.3g}" for c in cols))
                sq = np.zeros(len(cols))
                for s in sources:
                    t = b[mode][s][field].set_index(["method", "estimator"])
                    vals = np.array([t.loc[c, metric] for c in cols])
                    if mode == "marginal":
                        vals = np.array([all_t.loc[c, metric] for c in cols]) - vals
                    elif s != "manufacturing":
                        sq += vals ** 2
                    print(f"    {s:<20}" + "".join(f"{v:>10.3g}" for v in vals))
                if mode == "alone":
                    print(f"    {'quadrature sum':<20}" + "".join(f"{np.sqrt(v):>10.3g}"
                                                               for v in sq))
    print("\n  sources: " + "; ".join(f"{s}: {SOURCES[s][0]}" for s in sources))
    print(f"  off = systematic part zero, random part and steps x {RANDOM_OFF:g}, stated sigmas "
          "unchanged (the same estimator throughout); 'manufacturing' alone = no measurement "
          "error (the floor)")
    if b["fallbacks"][0]:
        print(f"  note: {b['fallbacks'][0]} of {b['fallbacks'][1]} graph calibrations of the "
              f"budget were solved again with CPA axis ties {FALLBACK_TIE_RATIO:g} of the "
              f"point sigma (the default ones failed: covariance, or LM stalled)")


# --- main -------------------------------------------------------------------------------
def _sources(text):
    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in names if s not in SOURCES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown sources {bad} (use any of: "
                                         f"{', '.join(SOURCES)})")
    return names


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=positive_int, default=10, help="seeds 0..N-1 (default 10)")
    p.add_argument("--out", default="table5.csv", help="CSV to write (default table5.csv)")
    p.add_argument("--rvdt", choices=tuple(PROFILE), default="calibrated",
                   help="RVDT linearity model: calibrated (profile sarcos1993, default) or "
                        "literal (sarcos1993-literal, 2 %% of the joint range)")
    p.add_argument("--compare", action=argparse.BooleanOptionalAction, default=True,
                   help="also print Table 5 with the other RVDT reading (default on)")
    p.add_argument("--budget", choices=("both", "alone", "marginal", "none"), default="both",
                   help="error budget: each source alone, its marginal share, both "
                        "(default) or none")
    p.add_argument("--budget-seeds", type=positive_int, default=5,
                   help="seeds of the error budget, the first of --seeds (default 5)")
    p.add_argument("--sources", type=_sources, default=list(SOURCES), metavar="LIST",
                   help="error sources of the budget (default all: " + ", ".join(SOURCES) + ")")
    p.add_argument("--poses", type=positive_int, default=None,
                   help="open-loop poses (default: the profile's, 250)")
    p.add_argument("--cpa-points", type=positive_int, default=None,
                   help="points per CPA sweep (default: the profile's, 30)")
    p.add_argument("--cpa-range", type=float, default=None,
                   help="fraction of each joint's range swept (default: the profile's, 0.8)")
    p.add_argument("--jmm-torque", type=float, default=None,
                   help="JMM trial torque, N m (default: the profile's, 30 for sarcos1993)")
    p.add_argument("--jmm-repeats", type=positive_int, default=None,
                   help="JMM +/- pairs per joint (default: the profile's, 25 for sarcos1993)")
    p.add_argument("--stated", choices=("accuracy", "random"), default="accuracy",
                   help="the trackers' sigmas in sensors.yaml (the graph's weights): their "
                        "data-sheet accuracy, systematic and random parts in quadrature "
                        "(default), or the random part only (the profile's own sensors.yaml)")
    p.add_argument("--plot", default=None, metavar="PNG",
                   help="also write a figure of Table 5 (per seed and mean, both measures)")
    p.add_argument("--jobs", type=positive_int, default=1, help="worker processes (default 1)")
    p.add_argument("--strict", action="store_true", help="exit 1 if a must-show check fails")
    return p.parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    cfg = Config(rvdt=a.rvdt, poses=a.poses, cpa_points=a.cpa_points, cpa_range=a.cpa_range,
                 jmm_torque=a.jmm_torque, jmm_repeats=a.jmm_repeats, stated=a.stated)
    seeds = list(range(a.seeds))
    t0 = time.perf_counter()
    # spawn: workers start clean, with no threads inherited from GTSAM or BLAS
    pool = (ProcessPoolExecutor(max_workers=a.jobs, mp_context=get_context("spawn"))
            if a.jobs > 1 else None)
    try:
        print(f"reproduce_table5: arm {ARM}, profile {PROFILE[cfg.rvdt]} (RVDT {cfg.rvdt}), "
              f"{a.seeds} seed(s), options {cfg.effective()} (given: {cfg.options() or 'none'}), "
              f"tracker sigmas stated: {cfg.stated}", flush=True)
        results = run_many(cfg, seeds, pool=pool, label="main")
        table = psi_table(results)
        etable = psi_table(results, "endpoint")
        csv = table[["method", "estimator", "psi_l_mm", "psi_a_deg"]].assign(
            endpoint_psi_l_mm=etable["psi_l_mm"].to_numpy(),
            endpoint_psi_a_deg=etable["psi_a_deg"].to_numpy())
        write_csv_atomic(a.out, csv)
        if a.plot:
            plot_table5(results, a.plot, f"Table 5, {ARM}, profile {PROFILE[cfg.rvdt]}, "
                                         f"{a.seeds} seed(s): each point a seed, bars the means")
        print_parameter_tables(results)
        print_table5(table, results, f"Table 5 (RVDT {cfg.rvdt}): psi over {a.seeds} seed(s)")
        print_table5(etable, results, f"Table 5 on the endpoint measure (RVDT {cfg.rvdt}), "
                     f"{a.seeds} seed(s)", endpoint=True)
        checks = verdicts(table, results) + verdicts(etable, results, "endpoint")
        print("\nmust-show checks (psi, then endpoint psi):")
        for text, _ in checks:
            print(f"  {text}")
        if a.compare:
            other = replace(cfg, rvdt="literal" if cfg.rvdt == "calibrated" else "calibrated")
            print(f"\nthe other RVDT reading ({other.rvdt}, profile {PROFILE[other.rvdt]}):",
                  flush=True)
            res_o = run_many(other, seeds, pool=pool, label=other.rvdt)
            tab_o, etab_o = psi_table(res_o), psi_table(res_o, "endpoint")
            print_table5(tab_o, res_o, f"Table 5 (RVDT {other.rvdt}): psi over {a.seeds} seed(s)")
            print_table5(etab_o, res_o, f"Table 5 on the endpoint measure (RVDT {other.rvdt})",
                         endpoint=True)
            for text, _ in verdicts(tab_o, res_o)[:2] + verdicts(etab_o, res_o, "endpoint")[:2]:
                print(f"  {text}")
        if a.budget != "none":
            k = min(a.budget_seeds, a.seeds)
            modes = ("alone", "marginal") if a.budget == "both" else (a.budget,)
            print(f"\nerror budget ({', '.join(modes)}; {len(a.sources)} source(s), {k} seed(s)):",
                  flush=True)
            b = budget(cfg, seeds[:k], a.sources, modes, pool, results[:k])
            print_budget(b, a.sources, k)
    except ProbcalError as e:
        print(f"reproduce_table5: error: {e}", file=sys.stderr)
        return 2
    finally:
        if pool is not None:
            pool.shutdown()
    print(f"\nwrote {a.out}" + (f" and {a.plot}" if a.plot else "")
          + f" ({time.perf_counter() - t0:.0f} s)")
    failed = [t for t, ok in checks if not ok]
    return 1 if (a.strict and failed) else 0


if __name__ == "__main__":
    sys.exit(main())
