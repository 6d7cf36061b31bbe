"""Do two calibrations of one arm agree within their uncertainty?

:func:`compare_results` reads two result folders of the same arm (two sessions, two
methods, before and after a repair) and compares their geometry:

- every DH parameter (and joint deflection term) side by side: the difference B - A,
  its standard deviation ``sqrt(sigma_A^2 + sigma_B^2)`` and ``z`` (the two results are
  treated as independent: fitted to different measurements);
- one chi-square test over the parameters that both estimate,
  ``d^T (Sigma_A + Sigma_B)^-1 d`` with the full covariances, so correlated parameters
  are not counted twice; p small means the two geometries differ by more than their
  uncertainty;
- the last DH frame predicted by both at the same postures (a dataset's or a
  configurations file's, else random ones in the joint ranges both were calibrated over),
  after the rigid motion that best moves B's frame-n origins onto A's (a base
  registration, which every calibration with a tracker re-estimates), and in frame 0 as
  written: how far apart the two models are where the arm works, beside the RMS gap that
  the two covariances alone would give (linearized).

An arm.yaml in place of a result folder (a nominal model, a simulation's truth) is exact:
every parameter known, no covariance.

A parameter held (not determined by its fit's data, or by the model) or estimated only in
combination with held ones has no standard deviation of its own in that result, so its
difference has no ``z`` and it stays out of the test; the table says which it is.
The tracker and marker frames are left out: they place the sensors of one session.

A result with ``deflection.yaml`` is compared as the arm without load (moment ``m = 0``):
its arm.yaml is the arm at its own poses' mean deflection, which another set of poses
would move. Deflection terms are compared when both results model the same joint with the
same gravity and smoothing and load points within 1 % (each is placed from its result's
markers).

Angles: differences are wrapped to (-pi, pi]. SI inside; tables in A's units on output.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from probcal.analysis.consistency import wrap_angle
from probcal.errors import ArgumentError, CalibrationError, DatasetError
from probcal.model import kinematics as kin
from probcal.model.arm import Arm, joints_differ
from probcal.units import Units, shown_length

UNCERTAINTY = ("scaled", "stated")
DEFAULT_SAMPLES = 1000
#: load points this close (relative to their distance from the last frame's origin) are
#: the same load: the moment arms, and so the compliances, then differ by about as much
LOAD_POINT_TOL = 0.01
#: relative eigenvalue below which a direction of Sigma_A + Sigma_B counts as empty
RANK_TOL = 1e-10


@dataclass
class _Side:
    """One result folder, SI: the unloaded arm, values, covariance of the estimated ones."""

    path: Path
    arm: Arm                       # arm.yaml's geometry without load
    values: pd.Series              # name -> SI value (DH, then deflection terms)
    kinds: dict                    # name -> 'length' | 'angle' | 'compliance'
    status: dict                   # name -> 'estimated' | 'held' | 'combined' | 'exact'
    covariance: pd.DataFrame       # SI, over the estimated names
    variance_factor: float         # sqrt(chi2 / dof), NaN when fit.yaml does not say
    fit: dict
    deflection: object = None
    ranges: dict | None = None     # fit.yaml joint_ranges, SI
    #: covariance of the DH parameters the positions depend on (SI, scaled like
    #: ``covariance``): with the ``combined`` ones when prediction_covariance.csv has them
    position_covariance: pd.DataFrame | None = None


def _exact_side(path: Path) -> _Side:
    """An arm.yaml (a nominal model, a simulation's truth/arm.yaml): every parameter exact."""
    from probcal.dataset import load_arm

    arm = load_arm(path)
    names = arm.param_names
    return _Side(path=path, arm=arm, values=pd.Series(arm.params, index=names),
                 kinds=dict(zip(names, arm.param_kinds)), status=dict.fromkeys(names, "exact"),
                 covariance=pd.DataFrame(0.0, index=names, columns=names),
                 variance_factor=float("nan"), fit={})


def _read_side(path, uncertainty: str) -> _Side:
    from probcal.analysis.ranges import ranges_in_units
    from probcal.results import load_result

    if Path(path).is_file():
        if Path(path).suffix.lower() in (".yaml", ".yml"):
            return _exact_side(Path(path))
        raise DatasetError(path, "is a file: give a result folder or an arm.yaml")
    r = load_result(path, frames_required=False)
    arm, fit = r["arm"], r.get("fit") or {}
    path = Path(path)
    if "covariance" not in r:
        raise CalibrationError(path / "covariance.csv", "missing: the comparison needs "
                                                        "each result's covariance")
    u = arm.units
    kinds = dict(zip(arm.param_names, arm.param_kinds))
    deflection = r.get("deflection")
    if deflection is not None:
        kinds.update(zip(deflection.names(arm), deflection.kinds() * len(deflection.joints)))
    p = r["parameters"]
    p = p[p["name"].isin(kinds)]                 # DH and deflection rows, not the frames
    scale = np.array([u.scale(kinds[n]) for n in p["name"]])
    values = pd.Series(p["estimate"].to_numpy(float) * scale, index=p["name"].to_list())
    combined = set(fit.get("combined") or [])
    status = {n: "combined" if n in combined else "estimated" if ok else "held"
              for n, ok in zip(p["name"], p["identifiable"])}
    names = [n for n in values.index if status[n] == "estimated"]
    cov = r["covariance"]
    missing = [n for n in names if n not in cov.index]
    if missing:
        raise CalibrationError(path / "covariance.csv", f"has no row for the estimated "
                                                        f"{', '.join(missing)}")
    s = np.array([u.scale(kinds[n]) for n in names])
    cov = pd.DataFrame(cov.loc[names, names].to_numpy(float) * np.outer(s, s),
                       index=names, columns=names)
    full = r.get("prediction_covariance")
    pos_cov = None
    if combined and full is not None and combined <= set(full.index):
        pn = [n for n in full.index if n in kinds]         # DH and deflection terms
        ps = np.array([u.scale(kinds[n]) for n in pn])
        pos_cov = pd.DataFrame(full.loc[pn, pn].to_numpy(float) * np.outer(ps, ps),
                               index=pn, columns=pn)
    chi2, dof = fit.get("chi2"), fit.get("dof")
    s0 = float(np.sqrt(chi2 / dof)) if chi2 is not None and dof else float("nan")
    if uncertainty == "scaled":
        if not np.isfinite(s0):
            why = "no degrees of freedom (dof 0): s0 is unknown" if dof == 0 else \
                "gives no chi2 and dof to scale the covariance by"
            raise CalibrationError(path / "fit.yaml", f"{why}: compare with --uncertainty "
                                                      f"stated")
        cov = cov * s0 ** 2
        pos_cov = None if pos_cov is None else pos_cov * s0 ** 2
    ranges = fit.get("joint_ranges")
    side = _Side(path=path, arm=arm, values=values, kinds=kinds, status=status,
                 covariance=cov, variance_factor=s0, fit=fit, deflection=deflection,
                 ranges=None if ranges is None else ranges_in_units(ranges, arm, u,
                                                                    to_si=True),
                 position_covariance=pos_cov)
    if deflection is not None:
        _unload(side)
    return side


def _unload(side: _Side) -> None:
    """Move each deflecting joint's ``theta_offset`` from the poses' mean deflection to no
    load: ``theta_0 = theta - c mbar - b tbar`` (docs/format.md, deflection.yaml), with the
    covariances through the same linear map."""
    d, arm = side.deflection, side.arm
    terms = []
    for k, j in enumerate(d.joints):
        theta = f"{arm.joints[j].name}.theta_offset"
        c, b = d.names(arm)[2 * k:2 * k + 2]
        mbar, tbar = d.reference[2 * k:2 * k + 2]
        side.values[theta] -= (side.values[c] * mbar + side.values[b] * tbar)
        terms.append((theta, ((c, mbar), (b, tbar))))

    def mapped(cov: pd.DataFrame) -> pd.DataFrame:
        names = list(cov.index)
        M = np.eye(len(names))
        for theta, pairs in terms:
            if theta in names:
                for term, mean in pairs:
                    if term in names:
                        M[names.index(theta), names.index(term)] -= mean
        return pd.DataFrame(M @ cov.to_numpy() @ M.T, index=names, columns=names)

    side.covariance = mapped(side.covariance)
    if side.position_covariance is not None:
        side.position_covariance = mapped(side.position_covariance)
    side.arm = arm.with_params([side.values[n] for n in arm.param_names])


def _same_deflection(a: _Side, b: _Side, joint: str) -> bool:
    """Both model ``joint`` with the same gravity and smoothing, and load points (placed
    from each result's own markers) within :data:`LOAD_POINT_TOL` of each other."""
    da, db = a.deflection, b.deflection
    if da is None or db is None:
        return False
    ja = [a.arm.joints[j].name for j in da.joints]
    jb = [b.arm.joints[j].name for j in db.joints]
    gap = np.linalg.norm(da.load_point - db.load_point)
    return (joint in ja and joint in jb and np.allclose(da.gravity, db.gravity, atol=1e-9)
            and gap <= LOAD_POINT_TOL * max(np.linalg.norm(da.load_point), 1e-3)
            and np.isclose(da.smoothing, db.smoothing, rtol=1e-9))


@dataclass
class Comparison:
    """Two results compared (SI). ``table``: a row per parameter (name, kind, a, a_std,
    b, b_std, difference, difference_std, z, status); ``test``: the chi-square over the
    parameters both estimate; ``positions``: the last DH frame at the postures."""

    a: Path
    b: Path
    units: Units                   # A's, for output
    uncertainty: str
    table: pd.DataFrame
    test: dict
    positions: dict
    variance_factors: tuple
    notes: list = field(default_factory=list)
    exact: tuple = (False, False)  # A, B given as an arm.yaml (no covariance)
    arms: tuple = ()               # the two arms compared (SI, without load)
    postures: np.ndarray | None = None   # (N, n) the joint readings compared at (SI)

    def table_in_units(self) -> pd.DataFrame:
        """``table`` with values, standard deviations and differences in A's units."""
        out = self.table.copy()
        s = np.array([self.units.scale(k) for k in out["kind"]])
        for c in ("a", "a_std", "b", "b_std", "difference", "difference_std"):
            out[c] = out[c] / s
        out.insert(2, "unit", [self.units.name(k) for k in out["kind"]])
        return out.drop(columns="kind")

    def text(self) -> str:
        u, t, pos = self.units, self.test, self.positions
        lines = [f"comparison of {self.b} (B) against {self.a} (A): "
                 f"{self._uncertainty_label()}"]
        tab = self.table_in_units()

        def num(v, unit, digits=4):            # lengths of an arm in m shown in mm
            if not np.isfinite(v):
                return ""
            if unit == u.length:
                v, unit = shown_length(v, unit)
            return f"{v:.{digits}g} {unit}"

        head = ("parameter", "A", "B", "B - A", "std", "z")
        cells = [(r["name"], num(r["a"], r["unit"], 7), num(r["b"], r["unit"], 7),
                  num(r["difference"], r["unit"]), num(r["difference_std"], r["unit"]),
                  f"{r['z']:.2f}" if np.isfinite(r["z"]) else "",
                  "" if r["status"] == "compared" else r["status"]) for _, r in tab.iterrows()]
        w = [max([len(h)] + [len(c[k]) for c in cells]) for k, h in enumerate(head)]
        lines.append("  " + " ".join([f"{head[0]:<{w[0]}}"] + [f"{h:>{n}}" for h, n in
                                                               zip(head[1:], w[1:])]))
        for c in cells:
            lines.append(("  " + " ".join([f"{c[0]:<{w[0]}}"] + [f"{v:>{n}}" for v, n in
                                                                zip(c[1:6], w[1:])])
                          + (f"  {c[6]}" if c[6] else "")).rstrip())
        if t["dof"]:
            verdict = ("the two differ by more than their uncertainty" if t["p_value"] < 0.01
                       else "the two agree within their uncertainty")
            lines.append(f"chi-square over the {t['parameters']} parameters both estimate: "
                         f"{t['chi2']:.4g} on {t['dof']} dof (p = {t['p_value']:.3g}): "
                         f"{verdict}")
            if t.get("largest") and t["chi2"] > 0:
                lines.append(f"  largest |z|: {t['largest']} ({t['largest_z']:+.2f})")
        else:
            lines.append("no parameter is estimated by both: no test")
        if pos:
            def length(v):
                return f"{v / u.shown.length_scale:.4g} {u.shown.length}"

            def angle(v):
                return f"{v / u.angle_scale:.4g} {u.angle}"
            where = f"last DH frame over {pos['postures']} postures ({pos['source']})"
            if pos["aligned"]:
                lines.append(
                    f"{where}, B moved onto A by the best rigid motion "
                    f"({angle(pos['alignment_rotation'])}, "
                    f"{length(pos['alignment_translation'])}: a base registration): position "
                    f"difference RMS {length(pos['position_rms'])} (the two uncertainties "
                    f"alone: {length(pos['expected_position_rms'])}), max "
                    f"{length(pos['position_max'])}; orientation max "
                    f"{angle(pos['orientation_max'])}")
            else:
                lines.append(f"{where}: too few distinct postures (fewer than 3, or all on a "
                             f"line) to fit a rigid motion")
            lines.append(
                f"  in frame 0 as written: position RMS {length(pos['frame0_position_rms'])} "
                f"(the uncertainties alone: {length(pos['frame0_expected_position_rms'])}), "
                f"max {length(pos['frame0_position_max'])}; orientation max "
                f"{angle(pos['frame0_orientation_max'])}")
        lines.extend(f"note: {n}" for n in self.notes)
        return "\n".join(lines)

    def plot(self, path, title: str = "") -> Path:
        """PNG: ``z`` of every compared parameter (the 2 and 3 sigma lines), and the
        distribution of the last frame's aligned position gap over the postures beside
        the RMS the two covariances alone would give."""
        from matplotlib.figure import Figure      # no pyplot: the caller's backend stays

        from probcal.plots import save_png_atomic
        t = self.table[self.table["status"] == "compared"]
        fig = Figure(figsize=(11, max(4.0, 0.22 * len(t) + 1.5)))
        a1, a2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.1, 1]})
        y = np.arange(len(t))
        z = t["z"].to_numpy(float)
        a1.barh(y, z, color=np.where(np.abs(z) > 3, "tab:red", "tab:blue"))
        for k, ls in ((2, ":"), (3, "--")):
            for sign in (-1, 1):
                a1.axvline(sign * k, color="0.5", lw=0.8, ls=ls)
        a1.set_yticks(y, t["name"], fontsize=7)
        a1.invert_yaxis()
        a1.set_xlabel("z = (B - A) / std (red: beyond 3)")
        test = self.test
        a1.set_title("parameters both estimate" + (
            f": chi2 {test['chi2']:.3g} on {test['dof']} dof, p = {test['p_value']:.2g}"
            if test["dof"] else ""), fontsize=9)
        pos = self.positions
        if pos:
            gaps, raw, _ = _gaps(*self.arms, self.postures)
            g = 1e3 * np.linalg.norm(gaps if pos["aligned"] else raw, axis=1)
            a2.hist(g, bins=30, color="tab:blue", alpha=0.8)
            a2.axvline(1e3 * (pos["position_rms"] if pos["aligned"]
                              else pos["frame0_position_rms"]), color="k", lw=1.2,
                       label="RMS")
            a2.axvline(1e3 * (pos["expected_position_rms"] if pos["aligned"]
                              else pos["frame0_expected_position_rms"]), color="tab:orange",
                       lw=1.2, ls="--", label="RMS the two uncertainties alone give")
            a2.set_xlabel("last DH frame's position gap (mm), " + (
                "aligned" if pos["aligned"] else "frame 0"))
            a2.set_ylabel(f"postures (of {len(g)})")
            a2.legend(fontsize=8)
            apart = next((n for n in self.notes if n.startswith("not compared but "
                                                                 "different")), None)
            a2.set_title(pos["source"] + ("\nthe gap includes parameters not compared but "
                                          "different (the terminal names them)"
                                          if apart else ""), fontsize=8)
        fig.suptitle(title or f"{self.b} (B) against {self.a} (A)", fontsize=10)
        fig.tight_layout()
        return save_png_atomic(fig, path)

    def _uncertainty_label(self) -> str:
        s0 = [("exact (an arm.yaml)" if exact else f"{v:.3g}")
              for v, exact in zip(self.variance_factors, self.exact)]
        if self.uncertainty == "stated":
            return "uncertainty as each fit stated it" + "".join(
                f"; {side} exact (an arm.yaml)" for side, e in zip("AB", self.exact) if e)
        return (f"each covariance scaled by its fit's chi2/dof (s0 = sqrt(chi2/dof): "
                f"A {s0[0]}, B {s0[1]})")


def _in_conventions_of(A: _Side, B: _Side) -> tuple[_Side, list]:
    """``B`` with the x axis of its frames 1..n-1 turned half a turn where A has it the
    other way, and the (joint, frame) pairs turned. Turning x_j is an exact equivalence
    (``A_j Rz(pi)``, ``Rz(-pi) A_j+1``: theta_j + pi, a_j, alpha_j (beta_j) negated,
    theta_j+1 - pi; frames 0 and n and every posture unchanged), so values and
    covariances map exactly. Link j is turned when that brings its theta_offset more than
    a quarter turn nearer A's and takes neither its a nor its alpha (beta) farther."""
    arm = B.arm
    values = B.values.copy()
    sign = pd.Series(1.0, index=values.index)
    turned = []
    for k in range(arm.n - 1):
        joint, nxt = arm.joints[k], arm.joints[k + 1]
        th = f"{joint.name}.theta_offset"
        if th not in values.index or th not in A.values.index:
            continue
        near = abs(wrap_angle(values[th] - A.values[th]))
        if not abs(wrap_angle(values[th] + np.pi - A.values[th])) < near - np.pi / 2:
            continue
        negated = [f"{joint.name}.{f}" for f in ("a", "alpha", "beta")
                   if f"{joint.name}.{f}" in values.index and f"{joint.name}.{f}" in A.values]
        if any(abs(wrap_angle(-values[n] - A.values[n])) > abs(wrap_angle(values[n] - A.values[n]))
               + 1e-12 for n in negated):
            continue
        values[th] = float(wrap_angle(values[th] + np.pi))
        values[negated] = -values[negated]
        sign[negated] *= -1.0
        values[f"{nxt.name}.theta_offset"] = float(wrap_angle(values[f"{nxt.name}.theta_offset"]
                                                              - np.pi))
        turned.append((joint.name, k + 1))
    if not turned:
        return B, []

    def mapped(cov):
        if cov is None:
            return None
        s = sign.reindex(cov.index).fillna(1.0).to_numpy()
        return pd.DataFrame(cov.to_numpy() * np.outer(s, s), index=cov.index,
                            columns=cov.columns)
    params = np.array([values.get(n, v) for n, v in zip(arm.param_names, arm.params)])
    side = replace(B, arm=arm.with_params(params), values=values,
                   covariance=mapped(B.covariance),
                   position_covariance=mapped(B.position_covariance))
    return side, turned


def _rows(a: _Side, b: _Side) -> tuple[pd.DataFrame, list]:
    notes = []
    rows = []
    for name in a.values.index:
        if name not in b.values.index:
            continue
        kind = a.kinds[name]
        sa, sb = a.status[name], b.status[name]
        va, vb = float(a.values[name]), float(b.values[name])
        d = vb - va
        if kind == "angle":
            d = float(wrap_angle(d))
        d += 0.0                                         # no -0
        known = ("estimated", "exact")
        std_a = np.sqrt(a.covariance.at[name, name]) if sa in known else np.nan
        std_b = np.sqrt(b.covariance.at[name, name]) if sb in known else np.nan
        if name.startswith("deflection.") and not _same_deflection(
                a, b, name.split(".", 1)[1].rsplit(".", 1)[0]):
            status = "not comparable: the deflection models differ (gravity, load point " \
                     "or smoothing)"
        elif sa == sb == "exact":
            status = "exact in both"
        elif sa in known and sb in known:
            status = "compared"
        else:
            what = {"held": "held", "combined": "estimated only in combination"}
            if sa == sb:
                status = f"{what[sa]} in both"
            else:
                status = "; ".join(f"{what[s]} in {side}" for side, s in (("A", sa), ("B", sb))
                                   if s not in known)
        compared = status == "compared"
        sd = float(np.hypot(std_a, std_b)) if compared else np.nan
        rows.append({"name": name, "kind": kind, "a": va, "a_std": std_a, "b": vb,
                     "b_std": std_b, "difference": d, "difference_std": sd,
                     "z": d / sd if compared and sd > 0 else np.nan, "status": status})
    only = [n for n in b.values.index if n not in a.values.index]
    only += [n for n in a.values.index if n not in b.values.index]
    if only:
        notes.append(f"in one result only (deflection terms): {', '.join(only)}")
    held_apart = [r["name"] for r in rows if r["status"] not in ("compared", "exact in both")
                  and abs(r["difference"]) > 1e-12]
    if held_apart:
        notes.append(f"not compared but different: {', '.join(held_apart)} (the "
                     f"postures' difference includes them)")
    return pd.DataFrame(rows), notes


def _test(table: pd.DataFrame, a: _Side, b: _Side) -> dict:
    """The chi-square of the compared rows' differences under ``Sigma_A + Sigma_B``, on
    the directions that sum has (eigenvalues above :data:`RANK_TOL` of the largest)."""
    names = table.loc[table["status"] == "compared", "name"].to_list()
    if not names:
        return {"parameters": 0, "dof": 0, "chi2": np.nan, "p_value": np.nan}
    d = table.set_index("name").loc[names, "difference"].to_numpy(float)
    S = a.covariance.loc[names, names].to_numpy() + b.covariance.loc[names, names].to_numpy()
    # scale to unit diagonal, so lengths and angles weigh alike in the rank decision
    s = np.sqrt(np.diag(S))
    w, V = np.linalg.eigh(S / np.outer(s, s))
    keep = w > RANK_TOL * w.max()
    y = (V[:, keep].T @ (d / s)) / np.sqrt(w[keep])
    chi2, dof = float(y @ y), int(keep.sum())
    z = table.set_index("name").loc[names, "z"].abs()
    return {"parameters": len(names), "dof": dof, "chi2": chi2,
            "p_value": float(stats.chi2.sf(chi2, dof)),
            "largest": str(z.idxmax()), "largest_z": float(
                table.set_index("name").at[z.idxmax(), "z"])}


def _postures(a: _Side, b: _Side, postures, samples: int, seed: int) -> tuple[np.ndarray, str]:
    """(N, n) SI joint readings and where they come from."""
    arm = a.arm
    if postures is not None:
        from probcal.design import read_postures
        return read_postures(postures, arm, "A's arm")[:2]
    if samples < 1:
        raise ArgumentError(None, f"samples (--samples) must be at least 1, got {samples}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ArgumentError(None, f"seed (--seed) must be an integer >= 0, got {seed!r}")
    lim = arm.limits()
    source = "random in the joint limits"
    # a result fitted at one configuration (JMM: one clamped pose) has ranges of zero
    # width: random postures there would all be that one posture
    sides = [(name, r) for name, r in (("A", a.ranges), ("B", b.ranges)) if r and all(
        n in r and r[n][1] > r[n][0] for n in arm.joint_names)]
    if sides:
        lo = np.max([[r[n][0] for n in arm.joint_names] for _, r in sides], axis=0)
        hi = np.min([[r[n][1] for n in arm.joint_names] for _, r in sides], axis=0)
        if np.all(lo <= hi):
            lim = np.column_stack([lo, hi])
            source = ("random in the joint ranges both were calibrated over" if len(sides) == 2
                      else f"random in the joint ranges of {sides[0][0]}")
    rng = np.random.default_rng(seed)
    return rng.uniform(lim[:, 0], lim[:, 1], size=(samples, arm.n)), f"{source}, seed {seed}"


def _rigid_fit(p: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising ``sum |R p_i + t - target_i|^2`` (Kabsch: SVD, no reflection)."""
    cp, ct = p.mean(axis=0), target.mean(axis=0)
    U, _, Vt = np.linalg.svd((p - cp).T @ (target - ct))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, ct - R @ cp


def _turn(R: np.ndarray) -> np.ndarray:
    """Rotation angle of rotation matrices (..., 3, 3): atan2(sin, cos), exact near 0."""
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.arctan2(0.5 * np.linalg.norm(v, axis=-1),
                      0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0))


def _angles(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Rotation angle of ``Ra^T Rb`` per posture, (N, 3, 3) each."""
    return _turn(np.einsum("nji,njk->nik", Ra, Rb))


def _gaps(arm_a: Arm, arm_b: Arm, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
    """B's frame-n origins minus A's at ``q`` (N, 3): after the best rigid motion of B's
    onto A's, and in frame 0; with the frames and that motion (R, t)."""
    Ta, Tb = kin.forward(arm_a, q), kin.forward(arm_b, q)
    pa, pb = Ta[:, :3, 3], Tb[:, :3, 3]
    if _alignable(pb):
        R, t = _rigid_fit(pb, pa)
    else:                       # one posture, two, or all on a line: no rotation is fixed
        R, t = np.eye(3), np.zeros(3)
    return pb @ R.T + t - pa, pb - pa, (Ta, Tb, R, t)


def _alignable(p: np.ndarray) -> bool:
    """At least 3 points, not all on one line: a rigid motion onto them is determined."""
    if len(p) < 3:
        return False
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return bool(sv[1] > 1e-9 * max(sv[0], 1e-12))


def _expected_rms(a: _Side, b: _Side, q: np.ndarray, step: float = 1e-6) -> tuple:
    """RMS of the aligned and of the frame-0 gap expected from the two covariances alone
    (the same arm measured twice): ``sqrt(tr(J_A^T J_A Sigma_A + J_B^T J_B Sigma_B) / N)``,
    the gaps' Jacobians by central differences of the DH parameters (SI)."""
    total = np.zeros(2)
    for side, other, first in ((a, b, True), (b, a, False)):
        cov = side.covariance if side.position_covariance is None else \
            side.position_covariance
        names = [n for n in cov.index if n in side.arm.param_names]
        if not names:
            continue
        base = side.arm.params
        cols = []
        for n in names:
            k = side.arm.param_names.index(n)
            g = []
            for h in (step, -step):
                x = base.copy()
                x[k] += h
                moved = side.arm.with_params(x)
                pair = (moved, other.arm) if first else (other.arm, moved)
                g.append(np.concatenate([v.ravel() for v in _gaps(*pair, q)[:2]]))
            cols.append((g[0] - g[1]) / (2 * step))
        J = np.array(cols).T                         # (2 * 3N, k): aligned rows, frame 0
        C = cov.loc[names, names].to_numpy()
        m = 3 * len(q)
        for i, rows in enumerate((slice(0, m), slice(m, 2 * m))):
            Ji = J[rows]
            total[i] += float(np.sum((Ji.T @ Ji) * C))
    return tuple(np.sqrt(total / len(q)))


def _position_differences(a: _Side, b: _Side, q: np.ndarray) -> dict:
    """The last DH frame of both at ``q``: in frame 0 as written, and after moving B's
    frame-n origins onto A's by the one rigid motion that fits best (what re-registering
    the base does; a base rotation that the data hardly determine, such as the torso
    tilt's direction, moves frame 0 a lot and the arm's shape not at all); with the RMS
    that the two covariances alone would give."""
    aligned, raw, (Ta, Tb, R, t) = _gaps(a.arm, b.arm, q)
    gap, raw = np.linalg.norm(aligned, axis=1), np.linalg.norm(raw, axis=1)
    expected, expected0 = _expected_rms(a, b, q)
    return {"postures": int(len(q)), "position_rms": float(np.sqrt(np.mean(gap ** 2))),
            "position_max": float(gap.max()), "expected_position_rms": float(expected),
            "orientation_max": float(_angles(Ta[:, :3, :3], R @ Tb[:, :3, :3]).max()),
            "frame0_position_rms": float(np.sqrt(np.mean(raw ** 2))),
            "frame0_position_max": float(raw.max()),
            "frame0_expected_position_rms": float(expected0),
            "frame0_orientation_max": float(_angles(Ta[:, :3, :3], Tb[:, :3, :3]).max()),
            "alignment_rotation": float(_turn(R)), "alignment_translation":
                float(np.linalg.norm(t)), "worst_posture": int(np.argmax(gap)),
            "aligned": _alignable(Tb[:, :3, 3])}


def compare_results(a, b, *, uncertainty: str = "scaled", postures=None,
                    samples: int = DEFAULT_SAMPLES, seed: int = 0) -> Comparison:
    """Compare result folder ``b`` against ``a`` (module docstring). ``uncertainty``:
    'scaled' (each covariance times its fit's ``chi2 / dof``) or 'stated'; ``postures``:
    a dataset folder (its poses.csv) or a configurations CSV (``probcal design``'s) to
    compare the last DH frame at, else ``samples`` random postures (``seed``)."""
    _check_uncertainty(uncertainty)
    out = _compare(_read_side(a, uncertainty), _read_side(b, uncertainty), uncertainty,
                   postures, samples, seed)
    if Path(a).resolve() == Path(b).resolve():
        out.notes.insert(0, "A and B are the same result: it agrees with itself; compare "
                            "two calibrations")
    return out


def _check_uncertainty(uncertainty: str) -> None:
    if uncertainty not in UNCERTAINTY:
        raise ArgumentError(None, f"uncertainty must be one of {', '.join(UNCERTAINTY)}, "
                                  f"got {uncertainty!r}")


def _compare(A: _Side, B: _Side, uncertainty: str, postures, samples: int,
             seed: int) -> Comparison:
    """:func:`compare_results` of two sides already read."""
    b_arm = B.path if B.path.is_file() else B.path / "arm.yaml"
    differ = joints_differ(A.arm, B.arm)
    if differ:
        raise DatasetError(b_arm, f"not the arm of {A.path}: {differ}")
    for ja, jb in zip(A.arm.joints, B.arm.joints):
        if ja.fields != jb.fields:
            raise DatasetError(b_arm, f"joint {jb.name!r} has parameters "
                                                    f"{', '.join(jb.fields)}, in {A.path} "
                                                    f"{', '.join(ja.fields)} (DH against "
                                                    f"Hayati): not comparable")
    B, turned = _in_conventions_of(A, B)
    table, notes = _rows(A, B)
    if turned:
        notes.insert(0, f"B writes the x axis of {', '.join(f'{n} (frame {k})' for n, k in turned)} "
                        f"half a turn from A's: the same arm in another DH convention "
                        f"(theta_offset +180 deg, a and alpha negated, the next theta_offset "
                        f"-180 deg); B is compared in A's convention")
    one_held = [n for n in table["name"] if {A.status[n], B.status[n]} == {"held", "estimated"}]
    if one_held and (table["status"] == "compared").any():
        notes.append(f"the two models differ: {', '.join(one_held)} held in one, estimated "
                     f"in the other; the parameters both estimate then absorb the held "
                     f"values, so the test compares the two models as well as the arm")
    exact = [all(v == "exact" for v in x.status.values()) for x in (A, B)]
    if (A.deflection is None) != (B.deflection is None) and not any(exact):
        side = "A" if B.deflection is None else "B"
        notes.append(f"only {side} models deflection: the other's theta_offset of each "
                     f"deflecting joint includes its own poses' mean deflection, compared "
                     f"here with {side}'s without load")
    for side, s in (("A", A), ("B", B)):
        if s.deflection is not None:
            notes.append(f"{side} has deflection.yaml: compared as the arm without load")
        if s.fit.get("robust") and uncertainty == "scaled":
            notes.append(f"{side} was fitted with the {s.fit['robust']} kernel: its chi2 is "
                         f"the robust cost, so its s0 understates the residuals' scatter")
    q, source = _postures(A, B, postures, samples, seed)
    if postures is not None and not Path(postures).is_dir():
        from probcal.design import unit_hint
        hint = unit_hint(q, A.arm, postures)
        if hint:
            notes.insert(0, hint)
    positions = _position_differences(A, B, q)
    positions["source"] = source
    test = _test(table, A, B)
    if positions["aligned"] and positions["position_rms"] < \
            0.1 * positions["frame0_position_rms"]:
        u = A.arm.units
        text = (f"most of the difference in frame 0 is a rigid motion of the base "
                f"({positions['alignment_rotation'] / u.angle_scale:.3g} {u.angle}), which a "
                f"tracker registration absorbs; the positions after the alignment do not "
                f"depend on it")
        flipped = table[(table["status"] == "compared") & (table["kind"] == "angle")
                        & (table["difference"].abs() > np.pi / 2)]["name"].to_list()
        if flipped:
            text += (f". {', '.join(flipped)} "
                     f"{'differs' if len(flipped) == 1 else 'differ'} by more than a quarter "
                     f"turn: where the "
                     f"first two axes are nearly parallel, a near-zero alpha of the other "
                     f"sign with the next theta_offset half a turn away is the same arm "
                     f"written another way, so the test's verdict on them says nothing "
                     f"about the arm")
        notes.append(text)
    return Comparison(a=A.path, b=B.path, units=A.arm.units, uncertainty=uncertainty,
                      table=table, test=test, positions=positions,
                      variance_factors=(A.variance_factor, B.variance_factor), notes=notes,
                      exact=tuple(exact), arms=(A.arm, B.arm), postures=q)


@dataclass
class Pairs:
    """Every pair of several results compared (:func:`compare_many`): ``table`` has a row
    per pair (a, b, parameters, dof, chi2, p_value, largest, largest_z, position_rms,
    expected_position_rms, aligned; lengths SI)."""

    paths: list
    table: pd.DataFrame
    units: Units
    uncertainty: str
    exact: tuple = ()              # per path: an arm.yaml (no covariance)
    notes: list = field(default_factory=list)

    def table_in_units(self) -> pd.DataFrame:
        """``table`` with its lengths in the first result's unit (column ``unit``)."""
        out = self.table.copy()
        for c in ("position_rms", "expected_position_rms", "frame0_position_rms"):
            out[c] = out[c] / self.units.length_scale
        out["unit"] = self.units.length
        return out

    def text(self) -> str:
        u = self.units
        names = [str(p) for p in self.paths]
        label = {str(p): f"R{k + 1}" for k, p in enumerate(self.paths)}
        how = ("scaled by each fit's chi2/dof" if self.uncertainty == "scaled"
               else "as stated")
        lines = [f"comparison of {len(names)} results, every pair (the covariances {how}):"]
        exact = self.exact or (False,) * len(names)
        lines.extend(f"  {label[n]} {n}" + (" (an arm.yaml: exact)" if e else "")
                     for n, e in zip(names, exact))
        lines.append(f"  {'pair':<9} {'chi2':>9} {'dof':>4} {'p':>9}  {'largest z':<32} "
                     f"{'aligned RMS':>13} {'expected':>11}")
        for _, r in self.table.iterrows():
            pair = f"{label[r['a']]}-{label[r['b']]}"
            z = f"{r['largest']} ({r['largest_z']:+.2f})" if isinstance(r["largest"], str) \
                else ""
            shown = u.shown
            rms = (f"{r['position_rms'] / shown.length_scale:.4g} {shown.length}"
                   if r["aligned"] else "n/a")
            exp = (f"{r['expected_position_rms'] / shown.length_scale:.4g} {shown.length}"
                   if r["aligned"] else "")
            p = f"{r['p_value']:.3g}" if r["dof"] else ""
            chi2 = f"{r['chi2']:.4g}" if r["dof"] else "no test"
            lines.append(f"  {pair:<9} {chi2:>9} {int(r['dof']):>4} {p:>9}  {z:<32} "
                         f"{rms:>13} {exp:>11}")
        k = len(names)
        lines.append("p-values (below 0.01: the two differ by more than their uncertainty):")
        lines.append("        " + "".join(f"{label[n]:>9}" for n in names))
        P = np.full((k, k), np.nan)
        for _, r in self.table.iterrows():
            i, j = names.index(r["a"]), names.index(r["b"])
            P[i, j] = P[j, i] = r["p_value"]
        for i, n in enumerate(names):
            lines.append(f"  {label[n]:<6}" + "".join(
                f"{'-':>9}" if i == j else f"{P[i, j]:>9.2g}" if np.isfinite(P[i, j])
                else f"{'':>9}" for j in range(k)))
        lines.extend(f"note: {x}" for x in self.notes)
        return "\n".join(lines)

    def plot(self, path, title: str = "") -> Path:
        """PNG: the matrix of the pairs' p-values (log10), each cell with its aligned RMS
        gap."""
        from matplotlib.figure import Figure      # no pyplot: the caller's backend stays

        from probcal.plots import save_png_atomic
        names = [str(p) for p in self.paths]
        k = len(names)
        L = np.full((k, k), np.nan)
        G = np.full((k, k), np.nan)
        for _, r in self.table.iterrows():
            i, j = names.index(r["a"]), names.index(r["b"])
            if r["dof"]:
                L[i, j] = L[j, i] = np.log10(max(r["p_value"], 1e-300))
            if r["aligned"]:
                G[i, j] = G[j, i] = 1e3 * r["position_rms"]
        fig = Figure(figsize=(1.2 * k + 3.5, 1.0 * k + 2.0))
        ax = fig.subplots()
        im = ax.imshow(np.clip(L, -10, 0), cmap="RdYlGn", vmin=-10, vmax=0)
        for i in range(k):
            for j in range(k):
                if i != j and np.isfinite(L[i, j]):
                    ax.text(j, i, f"p {10 ** L[i, j]:.1g}" + (
                        f"\n{G[i, j]:.2g} mm" if np.isfinite(G[i, j]) else ""),
                        ha="center", va="center", fontsize=7)
        labels = [f"R{n + 1}" for n in range(k)]
        ax.set_xticks(range(k), labels)
        ax.set_yticks(range(k), labels)
        fig.colorbar(im, ax=ax, label="log10 p of the chi-square test (clipped at -10)")
        ax.set_title("every pair: p, and the last frame's aligned RMS gap", fontsize=9)
        fig.suptitle(title or "; ".join(f"R{n + 1} {p}" for n, p in enumerate(names)),
                     fontsize=7)
        fig.tight_layout()
        return save_png_atomic(fig, path)


def compare_many(paths, *, uncertainty: str = "scaled", postures=None,
                 samples: int = DEFAULT_SAMPLES, seed: int = 0) -> Pairs:
    """:func:`compare_results` for every pair ``(paths[i], paths[j])``, ``i < j``: which
    of several calibrations (sessions, methods) agree with which."""
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise ArgumentError(None, f"compare needs at least two results, got {len(paths)}")
    seen = {}
    for p in paths:
        if p.resolve() in seen:
            raise ArgumentError(None, f"{p} is given twice (as {seen[p.resolve()]} too): "
                                      f"each result once")
        seen[p.resolve()] = p
    _check_uncertainty(uncertainty)
    sides = [_read_side(p, uncertainty) for p in paths]       # each folder read once
    rows, units, exact, notes = [], None, [False] * len(paths), []
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            c = _compare(sides[i], sides[j], uncertainty, postures, samples, seed)
            units = units or c.units
            exact[i], exact[j] = c.exact
            notes.extend(n for n in c.notes if n.startswith("every revolute reading")
                         and n not in notes)
            notes.extend(f"{paths[j]} against {paths[i]}: {n}" for n in c.notes
                         if n.startswith("B writes the x axis"))
            t, pos = c.test, c.positions
            rows.append({"a": str(paths[i]), "b": str(paths[j]),
                         "parameters": t["parameters"], "dof": t["dof"], "chi2": t["chi2"],
                         "p_value": t["p_value"], "largest": t.get("largest"),
                         "largest_z": t.get("largest_z", np.nan),
                         "position_rms": pos["position_rms"],
                         "expected_position_rms": pos["expected_position_rms"],
                         "frame0_position_rms": pos["frame0_position_rms"],
                         "aligned": pos["aligned"]})
    return Pairs(paths=paths, table=pd.DataFrame(rows), units=units, uncertainty=uncertainty,
                 exact=tuple(exact), notes=notes)
