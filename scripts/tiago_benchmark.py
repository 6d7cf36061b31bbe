#!/usr/bin/env python
"""The TIAGo + Qualisys held-out benchmark, run as a user would, against FIGAROH.

Data: datasets/tiago/ (real PAL TIAGo, Qualisys rigid body with points p1..p4 on the
hand; README there: the protocol and FIGAROH's published numbers). Steps, all through
the ``probcal`` command line in a work folder:

1. ``probcal model from-urdf datasets/tiago/tiago.urdf --base base_footprint
   --tip wrist_ft_tool_link --units mm,deg --frames-out ... --tracker qualisys
   --markers p1 p2 p3 p4``;
2. ``probcal import wide <session>.csv --tracker qualisys --position-sigma 0.2mm`` for
   the training, validation and both confirmation sessions (markers p1..p4: every
   ``x<k>, y<k>, z<k>`` group);
3. ``probcal calibrate train --model M`` on the training session only, for every rung
   (frames, offsets, full, prior with its tolerance chosen by cross-validation) and
   ``--model auto`` chosen by 5-fold cross-validation (the default) and by the validation
   session (``--validation``, with ``--predictive-cv``: the cross-validated factor of the
   predicted covariance, whose folds are in that run's wall time), then with
   ``--joint-sigma auto`` and with ``--deflection auto`` as well. The confirmation
   sessions are never given to probcal.

Scoring is independent of probcal: plain numpy forward kinematics of the result folder's
``arm.yaml`` and ``frames.yaml`` (FORMAT.md: ``T = base2tracker(qualisys) A_1 ... A_n
marker2last(p1)``; with ``--deflection``, the readings first moved by the folder's
``deflection.yaml``, docs/deflection.md) against point 1 (BL = x1, y1, z1) of the four CSV files as shipped:
the norm RMSE in mm, beside FIGAROH's (registration only, joint offsets, full parameters).
Times: probcal's solve (fit.yaml ``seconds.with_selection``: the model selection, the
joint-sigma search with ``--joint-sigma auto``, and the final fit; or ``seconds.total``
for a plain calibration) and
the wall time of the ``probcal calibrate`` process (Python start-up and imports included).

Then the predicted uncertainty of point 1 at every held-out pose (probcal.analysis.
prediction: parameter covariance plus measurement noise, as stated, scaled by the fit's
variance factor, and scaled by the cross-validated factor as well) against the actual
errors: the share within 1, 2, 3 sigma (Mahalanobis against chi-square(3), and per
axis), per session and per posture group (repeated / new / out of range of the training
joint ranges), and a PNG plot. Beside them, model-free, how
far each held-out session's p1 moved from the training session's at the repeated
postures (the floor of any calibration there).

    python scripts/tiago_benchmark.py [--work DIR] [--plot FILE.png] [--models ...]
                                      [--joint-sigma 0.001deg] [--position-sigma 0.2mm]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "datasets" / "tiago"
SESSIONS = {            # name -> (file, role)
    "train": ("qualisys_2021-11-30_static_postures.csv", "training"),
    "validation": ("qualisys_2021-11-26_static_postures.csv", "validation"),
    "confirm-1403": ("qualisys_2021-11-30-1403_static_postures.csv", "confirmation"),
    "confirm-1504": ("qualisys_2021-11-30-1504_static_postures.csv", "confirmation"),
}
FIGAROH = {             # published norm RMSE of BL, mm (datasets/tiago/README.md)
    "FIGAROH registration only (9)": (3.37, 4.87, 4.58, 4.22),
    "FIGAROH joint_offset (14)": (2.88, 4.23, 4.09, 3.83),
    "FIGAROH full_params (31)": (1.64, 3.07, 2.83, 2.44),
}
MUST = FIGAROH["FIGAROH full_params (31)"][1:]
MODELS = ("frames", "offsets", "flange", "full", "prior", "auto", "auto-validation",
          "auto-validation-js", "auto-validation-js-deflection")
LABELS = {"auto": "auto (5-fold CV)", "auto-validation": "auto (--validation)",
          "auto-validation-js": "auto (--validation, --joint-sigma auto)",
          "auto-validation-js-deflection": "auto (... --deflection auto)"}


# --- independent forward kinematics (plain numpy from the YAML numbers; FORMAT.md) ---
def _rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def _link(j, qj, L, A):
    """DH (or Hayati) transform of one arm.yaml joint at reading qj (file units)."""
    th, a, al = j["theta_offset"] * A, j["a"] * L, j["alpha"] * A
    d = j.get("d", 0.0) * L
    if j["type"] == "revolute":
        th += qj * A
    else:
        d += qj * L
    ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
    M = np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                  [0, sa, ca, d], [0, 0, 0, 1.0]])
    if j.get("beta") is not None:                 # Hayati: Rz Tx Rx Ry, no d
        b = j["beta"] * A
        Ry = np.array([[np.cos(b), 0, np.sin(b), 0], [0, 1, 0, 0],
                       [-np.sin(b), 0, np.cos(b), 0], [0, 0, 0, 1.0]])
        M = M @ Ry
    return M


def _deflected(arm, deflection, q, L, A):
    """Readings (file units) moved by deflection.yaml (docs/deflection.md): the readings
    less each joint's mean deflection (compliance mean_moment + backlash mean_tanh, 0
    when the file has no means), then joint j's angle + compliance m + backlash
    tanh(m / smoothing), m = z_{j-1} . ((p - o_{j-1}) x g) at those angles, with p the
    load point on the last frame and g gravity, in frame 0."""
    Ld, Ad = ({"m": 1.0, "mm": 1e-3}[deflection["units"]["length"]],
              {"rad": 1.0, "deg": np.pi / 180}[deflection["units"]["angle"]])
    terms = [deflection["joints"].get(j["name"]) for j in arm["joints"]]
    out = np.array(q, float)
    for k, t in enumerate(terms):
        if t is not None:
            out[k] -= (t["compliance"] * t.get("mean_moment", 0.0)
                       + t["backlash"] * t.get("mean_tanh", 0.0)) * Ad / A
    T, axes = np.eye(4), []
    for j, qj in zip(arm["joints"], out):
        axes.append((T[:3, 2].copy(), T[:3, 3].copy()))
        T = T @ _link(j, qj, L, A)
    p = T[:3, :3] @ (np.array(deflection["load_point"], float) * Ld) + T[:3, 3]
    g = np.array(deflection["gravity"], float)
    g = g / np.linalg.norm(g)
    moved = out.copy()
    for k, t in enumerate(terms):
        if t is None:
            continue
        z, o = axes[k]
        m = float(z @ np.cross(p - o, g))
        dq = t["compliance"] * Ad / Ld * m + t["backlash"] * Ad * np.tanh(
            m / (deflection["smoothing"] * Ld))
        moved[k] += dq / A
    return moved


def independent_p1(result: Path, csv: Path, tracker="qualisys", marker="p1",
                   rigid: bool = False) -> np.ndarray:
    """(N, 3) predicted minus measured point 1 (m) of a session CSV, from the result's
    arm.yaml and frames.yaml only: T = base2tracker A_1 ... A_n marker2last (and, when the
    folder has a deflection.yaml and not ``rigid``, the readings moved by it first)."""
    arm = yaml.safe_load((result / "arm.yaml").read_text())
    frames = yaml.safe_load((result / "frames.yaml").read_text())
    defl_file = result / "deflection.yaml"
    deflection = yaml.safe_load(defl_file.read_text()) \
        if defl_file.is_file() and not rigid else None
    L = {"m": 1.0, "mm": 1e-3}[arm["units"]["length"]]
    A = {"rad": 1.0, "deg": np.pi / 180}[arm["units"]["angle"]]

    def pose(d):
        T = np.eye(4)
        T[:3, 3] = np.array(d["xyz"], float) * L
        if "rpy" in d:
            T[:3, :3] = _rpy(*(np.array(d["rpy"], float) * A))
        return T

    base2tracker, marker2last = pose(frames["trackers"][tracker]), pose(frames["markers"][marker])
    df = pd.read_csv(csv)
    out = []
    for _, row in df.iterrows():
        # the CSV's joints are in SI (m, rad); arm.yaml's in its own units
        q = np.array([float(row[j["name"]]) / (A if j["type"] == "revolute" else L)
                      for j in arm["joints"]])
        if deflection is not None:
            q = _deflected(arm, deflection, q, L, A)
        T = base2tracker.copy()
        for j, qj in zip(arm["joints"], q):
            T = T @ _link(j, qj, L, A)
        p = (T @ marker2last)[:3, 3]
        out.append(p - row[["x1", "y1", "z1"]].to_numpy(float))
    return np.array(out)


def rmse_mm(e: np.ndarray) -> float:
    return float(1e3 * np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


# --- the command line path --------------------------------------------------------------
def probcal(*args, cwd: Path) -> tuple[str, float]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "probcal.cli", *map(str, args)], cwd=cwd,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"probcal {' '.join(map(str, args))} failed:\n{r.stderr}")
    return r.stdout, wall


def prepare(work: Path, position_sigma: str, joint_sigma: str | None) -> None:
    probcal("model", "from-urdf", DATA / "tiago.urdf", "--base", "base_footprint", "--tip",
            "wrist_ft_tool_link", "--out", "tiago/arm.yaml", "--units", "mm,deg",
            "--frames-out", "tiago/frames.yaml", "--tracker", "qualisys", "--markers",
            "p1", "p2", "p3", "p4", cwd=work)
    for name, (csv, _) in SESSIONS.items():
        extra = ["--joint-sigma", joint_sigma] if joint_sigma else []
        probcal("import", "wide", DATA / csv, "--arm", "tiago/arm.yaml", "--frames",
                "tiago/frames.yaml", "--out", f"tiago/{name}", "--tracker", "qualisys",
                "--position-sigma", position_sigma, *extra, cwd=work)


def calibrate(work: Path, model: str) -> dict:
    out = f"tiago/result-{model}"
    args = ["calibrate", "tiago/train", "--out", out]
    if model.startswith("auto-validation"):
        args += ["--model", "auto", "--validation", "tiago/validation", "--predictive-cv"]
        if "-js" in model:
            args += ["--joint-sigma", "auto"]
        if model.endswith("-deflection"):
            args += ["--deflection", "auto"]
    else:
        args += ["--model", model]
    stdout, wall = probcal(*args, cwd=work)
    fit = yaml.safe_load((work / out / "fit.yaml").read_text())
    label = fit.get("model", {}).get("label", model)
    chosen = (fit.get("deflection_selection") or {}).get("chosen")
    if chosen:
        label += " + deflection " + ", ".join(j.replace("_joint", "") for j in chosen)
    return {"model": model, "label": label, "path": work / out, "wall": wall,
            "solve": float(fit["seconds"].get("with_selection", fit["seconds"]["total"])),
            "dh": _dh_estimated(work / out),
            "stdout": stdout}


def _dh_estimated(result: Path) -> int:
    p = pd.read_csv(result / "parameters.csv")
    frame = p["name"].str.startswith(("tracker.", "marker.", "ft_sensor.", "deflection."))
    return int((~frame & p["identifiable"].astype(str).str.lower().eq("true")).sum())


def score(result: Path, rigid: bool = False) -> tuple[float, ...]:
    """Norm RMSE of p1 (mm) on the four sessions; ``rigid``: arm.yaml and frames.yaml
    alone, without a deflection.yaml (the issue's outside check)."""
    return tuple(rmse_mm(independent_p1(result, DATA / csv, rigid=rigid))
                 for csv, _ in SESSIONS.values())


def group_scores(result: Path) -> dict:
    """Norm RMSE of p1 (mm) per held-out session and posture group (repeated / new / out
    of range of the training joint ranges, as the upstream protocol defines them)."""
    from probcal.analysis.prediction import posture_groups
    train = pd.read_csv(DATA / SESSIONS["train"][0])
    joints = [c for c in train.columns if c.endswith("_joint")]
    out = {}
    for name in ("validation", "confirm-1403", "confirm-1504"):
        csv = DATA / SESSIONS[name][0]
        g = posture_groups(train[joints].to_numpy(float),
                           pd.read_csv(csv)[joints].to_numpy(float))
        e = independent_p1(result, csv)
        out[name] = {k: rmse_mm(e[g == k]) for k in ("repeated", "new", "out of range")}
    return out


def session_repeatability() -> str:
    """Model-free: p1 measured at the held-out sessions' repeated postures minus p1 at the
    same training posture (probcal.analysis.prediction.repeat_differences)."""
    from probcal.analysis.prediction import repeat_differences
    train = pd.read_csv(DATA / SESSIONS["train"][0])
    joints = [c for c in train.columns if c.endswith("_joint")]
    p1 = ["x1", "y1", "z1"]
    lines = ["session repeatability, model-free: p1 at each repeated posture minus p1 at the "
             "same training posture (tracker frame, mm)",
             f"  {'session':<13} {'n':>3} {'mean shift x, y, z':>22} {'|shift|':>8} "
             f"{'RMS':>6}"]
    for name in ("validation", "confirm-1403", "confirm-1504"):
        df = pd.read_csv(DATA / SESSIONS[name][0])
        r = repeat_differences(train[joints].to_numpy(float), train[p1].to_numpy(float),
                               df[joints].to_numpy(float), df[p1].to_numpy(float))
        sh = 1e3 * r["shift"]          # the CSVs are in m
        lines.append(f"  {name:<13} {len(r['rows']):>3} {sh[0]:>7.2f}{sh[1]:>7.2f}{sh[2]:>7.2f}"
                     f"  {np.linalg.norm(sh):>8.2f} {1e3 * r['rms']:>6.2f}")
    lines.append("  (RMS: what a model reproducing the training session exactly would score at "
                 "these postures; the mean shift no calibration on the training session can "
                 "know)")
    return "\n".join(lines)


# --- predicted uncertainty against held-out errors ---------------------------------------
def honesty(result: Path, work: Path, plot: Path | None) -> str:
    from probcal.analysis import prediction as pr
    from probcal.dataset import load

    from probcal.selection import with_joint_sigma

    model = pr.load_result_model(result)
    train = load(work / "tiago" / "train")
    if model.fit.get("joint_sigma") is not None:        # the noise the fit was made with
        train = with_joint_sigma(train, model.fit["joint_sigma"] * train.arm.units.angle_scale)
    tq = train.poses.drop_duplicates("pose")[train.arm.joint_names].to_numpy(float)
    s0 = model.variance_factor
    k = (model.fit.get("predictive_variance") or {}).get("factor")
    scalings = [("stated", 1.0), ("x s0", s0)] + ([("x s0 k", s0 * k)] if k else [])
    js = train.sensors.joints["sigma"] / train.arm.units.angle_scale
    lines = [f"predicted 1-sigma of p1 against held-out errors ({result.name}; variance "
             f"factor s0 = sqrt(chi2/dof) = {s0:.2f}"
             + (f", cross-validated factor k = {k:.2f} (calibrate --predictive-cv)" if k else "")
             + "; noise: position "
             f"{train.sensors.poses['position_sigma'] * 1e3:.3g} mm, joints {js:.3g} "
             f"{train.arm.units.angle})",
             f"  {'session':<13} {'group':<13} {'n':>3}  {'noise':<8} {'RMSE':>6} "
             f"{'pred. sigma':>11}  {'3-D share within 1/2/3 sigma':<30} "
             f"{'per axis x,y,z within 1 sigma':<30}"]
    tables = {}
    for name in ("validation", "confirm-1403", "confirm-1504"):
        ds = load(work / "tiago" / name)
        p1 = ds.poses[ds.poses["marker"] == "p1"].reset_index(drop=True)
        groups = pr.posture_groups(tq, p1[train.arm.joint_names].to_numpy(float))
        for label, vf in scalings:
            t = pr.predict_positions(model, p1, sensors=train.sensors, variance_factor=vf)
            if label == scalings[-1][0]:
                tables[name] = t
            for g in ("all", "repeated", "new", "out of range"):
                sel = t if g == "all" else t[groups == g]
                if not len(sel):
                    continue
                c = pr.coverage(sel)
                m = c["mahalanobis"]
                ax = c["per_axis"]
                err = 1e3 * np.sqrt(np.mean(sel["ex"] ** 2 + sel["ey"] ** 2 + sel["ez"] ** 2))
                sig = 1e3 * np.sqrt(np.mean(3 * sel["sigma"] ** 2))
                lines.append(f"  {name:<13} {g:<13} {c['n']:>3}  {label:<8} {err:>6.2f} "
                             f"{sig:>11.2f}  {100 * m[1]:>5.0f}% {100 * m[2]:>5.0f}% "
                             f"{100 * m[3]:>5.0f}%{'':<12} "
                             f"{100 * ax['x'][1]:>5.0f}% {100 * ax['y'][1]:>5.0f}% "
                             f"{100 * ax['z'][1]:>5.0f}%")
    lines.append("  (a right covariance: 68 / 95 / 99.7 %; 'pred. sigma' is sqrt(mean trace C), "
                 "the predicted RMS error norm)")
    if plot is not None:
        pr.plot_coverage(tables, plot, title=f"TIAGo p1, {result.name}, covariance "
                                             f"{scalings[-1][0].replace('x ', 'x (') + ')^2'}")
        lines.append(f"  plot written to {plot}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", help="work folder (default: a temporary one)")
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS,
                    metavar="MODEL", help=f"results to fit and score, of {', '.join(MODELS)} "
                                          f"(default all)")
    ap.add_argument("--position-sigma", default="0.2mm",
                    help="import --position-sigma (default 0.2mm: the Qualisys noise)")
    ap.add_argument("--joint-sigma", help="import --joint-sigma (default: the documented "
                                          "default, 0.001 deg)")
    ap.add_argument("--plot", metavar="FILE.png",
                    help="PNGs of predicted against actual errors, one per validation-chosen "
                         "result (or the last model): FILE-<model>.png")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work) if args.work else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        print("tiago_benchmark: importing the four sessions ...", file=sys.stderr, flush=True)
        prepare(work, args.position_sigma, args.joint_sigma)
        runs = []
        for k, m in enumerate(args.models):             # progress on stderr; tables on stdout
            print(f"tiago_benchmark: calibrating {k + 1} of {len(args.models)}: {m} ...",
                  file=sys.stderr, flush=True)
            runs.append(calibrate(work, m))
        print(f"TIAGo held-out benchmark: norm RMSE of point 1 (BL), mm, independent FK of "
              f"the result's arm.yaml + frames.yaml; fitted on training only (markers "
              f"p1..p4, --position-sigma {args.position_sigma}"
              f"{', --joint-sigma ' + args.joint_sigma if args.joint_sigma else ''})")
        head = (f"  {'model':<58} {'DH':>3} {'train':>6} {'valid.':>6} {'c-1403':>6} "
                f"{'c-1504':>6}   {'solve s':>7} {'wall s':>6}")
        print(head)
        for name, vals in FIGAROH.items():
            print(f"  {name:<58} {'':>3} " + " ".join(f"{v:>6.2f}" for v in vals))
        for r in runs:
            r["rmse"] = score(r["path"])
            label = r["label"] if r["model"] not in LABELS else \
                f"{LABELS[r['model']]} -> {r['label']}"
            beats = all(v <= m + 5e-3 for v, m in zip(r["rmse"][1:], MUST))
            print(f"  {label:<58} {r['dh']:>3} " + " ".join(f"{v:>6.2f}" for v in r["rmse"])
                  + f"   {r['solve']:>7.2f} {r['wall']:>6.2f}"
                  + ("   <= FIGAROH full on all held-out" if beats else ""))
            if (r["path"] / "deflection.yaml").is_file():
                alone = score(r["path"], rigid=True)
                print(f"  {'  its arm.yaml + frames.yaml alone (no deflection.yaml)':<58} "
                      f"{'':>3} " + " ".join(f"{v:>6.2f}" for v in alone))
        print("\nper posture group, norm RMSE of p1 (mm): repeated / new / out of range "
              "(FIGAROH full_params, its parameter set refitted in plain numpy, which "
              "reproduces its published per-session numbers: 2.34/2.84/5.31, 2.03/2.75/5.01, "
              "1.91/2.64/3.77; docs/tiago.md)")
        print(f"  {'model':<58} {'validation':>17} {'confirm-1403':>17} {'confirm-1504':>17}")
        for r in runs:
            gs = group_scores(r["path"])
            cells = ["/".join(f"{gs[n][k]:.2f}" for k in ("repeated", "new", "out of range"))
                     for n in ("validation", "confirm-1403", "confirm-1504")]
            label = r["label"] if r["model"] not in LABELS else \
                f"{LABELS[r['model']]} -> {r['label']}"
            print(f"  {label:<58} " + " ".join(f"{c:>17}" for c in cells))
        print()
        print(session_repeatability())
        for r in runs:
            if r["model"].startswith("auto"):
                table = r["stdout"].split("probcal calibrate:")[0].rstrip()
                print(f"\n{r['model']}: {table}")
        picks = [r for r in runs if r["model"].startswith("auto-validation")] or runs[-1:]
        for pick in picks:
            plot = None
            if args.plot:                  # one figure per result, named after it
                plot = Path(args.plot).with_name(f"{Path(args.plot).stem}-{pick['model']}.png")
            print()
            print(honesty(pick["path"], work, plot))
    return 0


if __name__ == "__main__":
    sys.exit(main())
