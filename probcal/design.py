"""Pose selection for open-loop calibration: choose K of N candidate configurations that
maximize an observability index (:mod:`probcal.analysis.observability`).

Candidates are random configurations uniform over the joint limits shrunk by 10 % (the
distribution :func:`probcal.simulate.experiment.simulate` draws its random poses from).
Every pose set is scored on the same scaled identification Jacobian: columns (the
identifiable DH parameters, tracker frame, marker) divided by their RMS norm per pose over
the candidates, at the nominal arm.

Two selections, both on the information matrix ``M = sum_i J_i^T J_i`` (J_i: pose i's
scaled k x L block, k = 3 for positions):

- ``greedy``: add, one at a time, the candidate that most increases the index. For O1
  (D-optimality) the gain of candidate c is ``log det(I_k + J_c M^-1 J_c^T)`` (the rank-k
  determinant lemma, all candidates at once), with ``M`` started at a tiny ridge
  ``ridge * I``. For O2..O5 the set is first grown by O1 until it determines every
  parameter (the others are 0 for any rank-deficient set, so they cannot rank candidates),
  then by the index itself (eigenvalues of ``M + J_c^T J_c`` for every c).
- ``exchange``: start from the greedy set and repeatedly make the single swap (one chosen
  pose out, one candidate in) that most increases the index, until no swap improves it by
  a relative ``tol`` (Fedorov's exchange; DETMAX-style excursions of length one). For O1
  all (chosen, candidate) swaps are scored at once by the determinant lemma for the
  rank-2k change; for O2..O5 by the eigenvalues after each swap.

Designs are local: they depend on the nominal arm and the marker guess. A chosen pose is
never chosen twice.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.linalg import solve_triangular

from probcal.analysis.observability import (INDICES, PoseJacobians, index_from_eigenvalues,
                                            marker_transform, observability_indices, pose_jacobians)
from probcal.dataset import (QUAT, Dataset, Sensors, beyond_limits, limits_text, read_text,
                             write_csv_atomic)
from probcal.errors import DatasetError, ProbcalError
from probcal.model.arm import Arm, joint_scales
from probcal.sensors import GaussianJoints, GaussianTracker
from probcal.simulate.configurations import random_configurations
from probcal.simulate.tracking import marker_table

METHODS = ("greedy", "exchange")


def candidate_configurations(arm: Arm, count: int, rng: np.random.Generator,
                             shrink: float = 0.1) -> np.ndarray:
    """(count, n) configurations uniform over the arm's limits shrunk by ``shrink``."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ProbcalError(None, f"count (--candidates) must be an integer of at least 1, got "
                                 f"{count!r}")
    return random_configurations(arm.limits(), count, rng, shrink)


# --- selection on scaled Jacobian blocks -------------------------------------------------
def _whitened_blocks(blocks: np.ndarray, M: np.ndarray) -> np.ndarray:
    """X_c = J_c C^-T with M = C C^T, so that J_a M^-1 J_b^T = X_a X_b^T: (N, k, L)."""
    N, k, L = blocks.shape
    C = np.linalg.cholesky(M)
    return solve_triangular(C, blocks.reshape(N * k, L).T, lower=True).T.reshape(N, k, L)


def _logdet_gains(blocks: np.ndarray, M: np.ndarray) -> np.ndarray:
    """log det(I_k + J_c M^-1 J_c^T) for every candidate block J_c (N, k, L)."""
    k = blocks.shape[1]
    X = _whitened_blocks(blocks, M)
    G = np.einsum("nil,njl->nij", X, X) + np.eye(k)
    return 2.0 * np.log(np.diagonal(np.linalg.cholesky(G), axis1=1, axis2=2)).sum(axis=1)


def _logdet(M: np.ndarray) -> float:
    return float(2.0 * np.log(np.diag(np.linalg.cholesky(M))).sum())


def _index_after_adding(name: str, blocks: np.ndarray, info: np.ndarray, M: np.ndarray,
                        m: int) -> np.ndarray:
    """Index ``name`` of ``M + J_c^T J_c`` for every candidate c (``info`` (N, L, L))."""
    return index_from_eigenvalues(name, np.linalg.eigvalsh(M[None] + info), m)


def _full_rank(M: np.ndarray, rel: float = 1e-10) -> bool:
    lam = np.linalg.eigvalsh(M)
    return bool(lam[0] > rel * max(lam[-1], 1e-300))


def select_poses(blocks: np.ndarray, K: int, index: str = "O1", method: str = "greedy", *,
                 ridge: float = 1e-8, tol: float = 1e-9, max_swaps: int = 500,
                 file=None, names=None) -> np.ndarray:
    """Indices (K,) into the candidates whose scaled Jacobian blocks are ``blocks`` (N, k, L).

    See the module docstring for ``greedy`` and ``exchange``. Raises ProbcalError (naming
    ``file``) when K is out of range or the candidates cannot determine every parameter.
    """
    if index not in INDICES:
        raise ProbcalError(file, f"unknown observability index {index!r} "
                                 f"(use {', '.join(INDICES)})")
    if method not in METHODS:
        raise ProbcalError(file, f"unknown selection method {method!r} (use {', '.join(METHODS)})")
    blocks = np.asarray(blocks, dtype=float)
    N, k, L = blocks.shape
    check_pose_count(K, N, k, L, file)
    info = np.einsum("nkl,nkm->nlm", blocks, blocks)                      # (N, L, L)
    M = np.zeros((L, L))
    ridge_I = ridge * np.eye(L)
    chosen: list[int] = []
    free = np.ones(N, dtype=bool)
    for _ in range(K):
        if index == "O1" or not _full_rank(M):
            gain = _logdet_gains(blocks, M + ridge_I)
        else:
            gain = _index_after_adding(index, blocks, info, M, len(chosen) + 1)
        gain = np.where(free, gain, -np.inf)
        c = int(np.argmax(gain))
        chosen.append(c)
        free[c] = False
        M += info[c]
    if not _full_rank(M):
        lam, V = np.linalg.eigh(M)
        ratio = lam[0] / max(lam[-1], 1e-300)
        hopeless = ratio < 1e-12                   # round-off: no pose can determine it
        how = "no pose of this arm determines" if hopeless else \
            "these candidates hardly determine"
        weakest = "" if names is None else (
            f": the weakest direction (relative eigenvalue {ratio:.2g}) is mostly "
            f"{' and '.join(np.asarray(names)[np.argsort(-np.abs(V[:, 0]))[:2]])}, which {how}")
        advice = ("design cannot choose poses for it (calibrate holds such parameters at "
                  "nominal)" if hopeless else "more candidates or poses may help")
        raise ProbcalError(file, f"no {K} of the {N} candidates determine all {L} "
                                 f"parameters{weakest}; {advice}")
    if method == "exchange":
        chosen = _exchange(blocks, info, chosen, index, ridge_I, tol, max_swaps)
    return np.array(chosen, dtype=int)


def check_pose_count(K: int, N: int, rows: int, params: int, file=None) -> None:
    """ProbcalError unless ``K`` poses of ``rows`` rows each can determine ``params``
    parameters and ``N`` candidates hold ``K`` poses."""
    need = -(-params // rows)
    if K < need:
        raise ProbcalError(file, f"{K} pose{'s' * (K != 1)} cannot determine {params} "
                                 f"parameters ({rows} rows per pose): choose at least {need} "
                                 f"(--poses)")
    if K > N:
        raise ProbcalError(file, f"cannot choose {K} poses from {N} candidates: give at "
                                 f"least {K} candidates")


def _objective(index: str, M: np.ndarray, ridge_I: np.ndarray, m: int) -> float:
    if index == "O1":
        return _logdet(M + ridge_I)
    return float(index_from_eigenvalues(index, np.linalg.eigvalsh(M), m))


def _swap_logdet_gains(blocks: np.ndarray, M: np.ndarray, chosen) -> np.ndarray:
    """log det(M - J_i^T J_i + J_c^T J_c) - log det(M) for every chosen i and candidate c:
    (N, K), by the determinant lemma for the rank-2k change ``A S A^T``
    (``A = [J_c^T J_i^T]``, ``S = diag(I, -I)``): ``det(I_2k + S A^T M^-1 A)``."""
    X = _whitened_blocks(blocks, M)
    Xi = X[list(chosen)]
    k = blocks.shape[1]
    I = np.eye(k)
    Gcc = np.einsum("nal,nbl->nab", X, X)
    Gii = np.einsum("mal,mbl->mab", Xi, Xi)
    Gci = np.einsum("nal,mbl->nmab", X, Xi)
    N, K = Gci.shape[:2]
    D = np.empty((N, K, 2 * k, 2 * k))
    D[..., :k, :k] = (I + Gcc)[:, None]
    D[..., :k, k:] = Gci
    D[..., k:, :k] = -np.swapaxes(Gci, -1, -2)
    D[..., k:, k:] = (I - Gii)[None]
    sign, logdet = np.linalg.slogdet(D)
    return np.where(sign > 0, logdet, -np.inf)


def _exchange(blocks, info, chosen, index, ridge_I, tol, max_swaps) -> list[int]:
    chosen = list(chosen)
    K = len(chosen)
    M = info[chosen].sum(axis=0)
    current = _objective(index, M, ridge_I, K)
    for _ in range(max_swaps):
        free = np.ones(len(blocks), dtype=bool)
        free[chosen] = False
        if index == "O1":                                    # (N, K) at once
            value = current + _swap_logdet_gains(blocks, M + ridge_I, chosen)
            value[~free] = -np.inf
            c, pos = np.unravel_index(int(np.argmax(value)), value.shape)
            best, swap = float(value[c, pos]), (int(pos), int(c))
        else:
            best, swap = current, None
            for pos, i in enumerate(chosen):
                value = _index_after_adding(index, blocks, info, M - info[i], K)
                value = np.where(free, value, -np.inf)
                c = int(np.argmax(value))
                if value[c] > best:
                    best, swap = float(value[c]), (pos, c)
        if swap is None or best - current <= tol * max(abs(current), 1e-300):
            break
        pos, c = swap
        M = M - info[chosen[pos]] + info[c]
        chosen[pos] = c
        current = _objective(index, M, ridge_I, K)
    return chosen


# --- the design of an arm ----------------------------------------------------------------
@dataclass
class Design:
    """K chosen configurations and how they were scored.

    ``q`` (K, n) the chosen configurations (SI), ``chosen`` (K,) their rows in
    ``candidates`` (N, n); ``jacobians`` the candidates' unscaled blocks and ``scale`` (L,)
    the column scale every pose set is scored with.
    """

    arm: Arm
    q: np.ndarray
    chosen: np.ndarray
    candidates: np.ndarray
    index: str
    method: str
    jacobians: PoseJacobians
    scale: np.ndarray
    marker2last: np.ndarray
    sensors: Sensors | None = None
    orientation: bool = False

    @property
    def names(self) -> list:
        return self.jacobians.names

    def indices(self) -> dict[str, float]:
        """O1..O5 of the chosen set."""
        return observability_indices(self.jacobians.blocks[self.chosen] / self.scale)

    def indices_of(self, q) -> dict[str, float]:
        """O1..O5 of any configurations ``q`` (K, n), same parameters and column scale."""
        J = pose_jacobians(self.arm, q, self.marker2last, sensors=self.sensors,
                           free=self.jacobians.free, orientation=self.orientation)
        return observability_indices(J.blocks / self.scale)


def design_poses(arm: Arm, K: int, candidates, *, index: str = "O1", method: str = "greedy",
                 marker2last=None, sensors: Sensors | None = None, orientation: bool = False,
                 file=None) -> Design:
    """Choose ``K`` of the ``candidates`` (N, n) configurations of ``arm`` (the nominal
    model) by ``index`` and ``method``; ``marker2last``, ``sensors`` and ``orientation``
    (marker orientations measured too) as in
    :func:`probcal.analysis.observability.pose_jacobians`."""
    candidates = np.atleast_2d(np.asarray(candidates, dtype=float))
    J = pose_jacobians(arm, candidates, marker2last, sensors=sensors, orientation=orientation)
    scale = J.column_scale()
    chosen = select_poses(J.blocks / scale, K, index, method, file=file, names=J.names)
    M = marker_transform(marker2last, arm)
    return Design(arm=arm, q=candidates[chosen].copy(), chosen=chosen, candidates=candidates,
                  index=index, method=method, jacobians=J, scale=scale, marker2last=M,
                  sensors=sensors, orientation=orientation)


def memory_needed(arm: Arm, count: int, K: int, *, index: str = "O1",
                  method: str = "greedy", marker2last=None, sensors: Sensors | None = None,
                  orientation: bool = False, pilot: int = 400) -> int:
    """Peak bytes :func:`design_poses` of ``count`` candidates allocates, measured on a
    pilot of ``pilot`` candidates (tracemalloc) and scaled: it grows linearly with the
    number of candidates (their Jacobian blocks and the selection's work on them)."""
    import tracemalloc

    n = min(int(count), int(pilot))
    if n >= count:
        return 0                                      # as cheap as the pilot itself
    q = candidate_configurations(arm, n, np.random.default_rng(0))
    pilot_blocks = pose_jacobians(arm, q, marker2last, sensors=sensors,
                                  orientation=orientation).blocks
    check_pose_count(K, count, *pilot_blocks.shape[1:])      # K itself, not the pilot's
    started = not tracemalloc.is_tracing()
    if started:
        tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        design_poses(arm, min(K, n), q, index=index, method=method, marker2last=marker2last,
                     sensors=sensors, orientation=orientation)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        if started:
            tracemalloc.stop()
    return int(peak * count / n)


# --- configurations files ----------------------------------------------------------------
def configurations_table(arm: Arm, q) -> pd.DataFrame:
    """``pose`` and the joint columns, in the arm's units (``arm.units``)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    cols = {"pose": np.arange(len(q))}
    cols.update({name: q[:, j] / s for j, (name, s) in
                 enumerate(zip(arm.joint_names, joint_scales(arm)))})
    return pd.DataFrame(cols)


def write_configurations(path, arm: Arm, q) -> None:
    """Write configurations ``q`` (K, n, SI) as a CSV in the arm's units, atomically;
    never over a dataset's or result's own files (a DatasetError)."""
    from probcal.dataset import check_output_file
    check_output_file(path, "the configurations file")
    write_csv_atomic(path, configurations_table(arm, q))


def read_configurations(path, arm: Arm) -> np.ndarray:
    """Configurations (K, n, SI) from a CSV written by :func:`write_configurations`: one
    row per configuration, in order, one column per joint of ``arm`` in its units and
    optionally ``pose`` (its ids are not used here: :func:`read_configurations_with_ids`);
    any other column, a row of another length than the header, a missing or non-numeric
    value is a DatasetError naming the file."""
    return read_configurations_with_ids(path, arm)[0]


def read_configurations_with_ids(path, arm: Arm) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_configurations` and an id per configuration: the ``pose`` column's
    (as text), else the row order from 0. Both from the same parsed rows, so blank or
    all-empty lines cannot shift one against the other."""
    import csv

    import io

    path = Path(path)
    try:
        rows = list(csv.reader(io.StringIO(read_text(path), newline="")))
    except csv.Error as e:
        raise DatasetError(path, f"not a readable CSV ({e})") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise DatasetError(path, "empty file")
    header = [c.strip() for c in rows[0]]
    repeated = sorted({c for c in header if header.count(c) > 1})
    if repeated:
        raise DatasetError(path, f"repeated columns {repeated}")
    missing = [n for n in arm.joint_names if n not in header]
    extra = [c for c in header if c not in arm.joint_names and c != "pose"]
    if missing:
        raise DatasetError(path, f"missing joint columns {missing} of arm {arm.name!r}"
                           + (f" (it has {extra}, which are not)" if extra else ""))
    if extra:
        raise DatasetError(path, f"columns {extra} are not joints of arm {arm.name!r} (a "
                                 f"plan has pose and {', '.join(arm.joint_names)})")
    if len(rows) == 1:
        raise DatasetError(path, "no configurations (a header and no rows)")
    for r, fields in enumerate(rows[1:], start=2):
        if len(fields) != len(header):
            raise DatasetError(path, f"row {r} has {len(fields)} fields, the header "
                                     f"{len(header)}")
    cols = [header.index(n) for n in arm.joint_names]
    q = np.empty((len(rows) - 1, arm.n))
    for r, fields in enumerate(rows[1:]):
        for j, c in enumerate(cols):
            try:
                q[r, j] = float(fields[c])
            except ValueError:
                q[r, j] = np.nan
            if not np.isfinite(q[r, j]):
                raise DatasetError(path, f"row {r + 2}, column {arm.joint_names[j]}: not a "
                                         f"number ({fields[c]!r})")
    if "pose" in header:
        text = pd.Series([f[header.index("pose")].strip() for f in rows[1:]])
        number = pd.to_numeric(text, errors="coerce")
        ids = (number if number.notna().all() else text).to_numpy()
    else:
        ids = np.arange(len(q))
    return q * joint_scales(arm), ids


def read_postures(path, arm: Arm, whose: str = "the result's arm"
                  ) -> tuple[np.ndarray, str, np.ndarray]:
    """Joint readings (K, n, SI) from a dataset folder (its poses.csv, one row per pose)
    or a configurations CSV (:func:`read_configurations`), a few words on the source, and
    an id per configuration (the dataset's pose ids; the CSV's row order from 0). A
    dataset of another arm than ``arm`` (``whose``, for the message), or without poses,
    or a CSV reading beyond the joint limits by more than
    :data:`probcal.dataset.LIMIT_MARGIN` of the joint's range (as a dataset's readings may:
    beyond that, a wrong unit most likely), is a DatasetError naming the file."""
    from probcal.dataset import load

    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "does not exist (give a dataset folder or a configurations "
                                 "CSV)")
    if path.is_dir():
        return dataset_postures(load(path), arm, whose)
    q, ids = read_configurations_with_ids(path, arm)
    hit = beyond_limits(q, arm)
    if hit is not None:
        k, j = hit
        raise DatasetError(path, f"row {k + 2}: {limits_text(arm, j, q[k, j], arm.units)}; "
                                 f"the file is read in the arm's units, {arm.units.length} "
                                 f"and {arm.units.angle}")
    return q, f"the configurations of {path}", ids


def dataset_postures(ds: Dataset, arm: Arm, whose: str = "the result's arm"
                     ) -> tuple[np.ndarray, str, np.ndarray]:
    """:func:`read_postures` of a loaded dataset: its poses' readings, one row per pose."""
    from probcal.model.arm import joints_differ

    path = Path(ds.path) if ds.path is not None else Path("dataset")
    if ds.poses is None:
        raise DatasetError(path, "has no poses.csv to take the postures from")
    differ = joints_differ(arm, ds.arm)
    if differ:
        raise DatasetError(path / "arm.yaml", f"not {whose}: {differ}")
    first = ds.poses.drop_duplicates("pose")
    return first[arm.joint_names].to_numpy(float), f"the poses of {path}", \
        first["pose"].to_numpy()


def unit_hint(q, arm: Arm, path, read_in: str = "the arm's unit",
              angle_unit: str | None = None, fix: str = "convert it") -> str | None:
    """A note when a file of joint readings ``q`` (SI) read in degrees (``angle_unit``,
    default the arm's; ``read_in`` says where that unit comes from) looks like radians:
    every revolute reading within +-pi degrees. Else None."""
    rev = np.asarray(q)[:, arm.revolute_mask]
    if (angle_unit or arm.units.angle) != "deg" or rev.size == 0 or len(rev) < 2 or \
            np.abs(rev).max() > np.radians(np.pi) or np.abs(rev).max() == 0:
        return None
    return (f"every revolute reading of {path} lies within +-3.14 deg, in which it is read "
            f"({read_in}): if the file is in rad, {fix}")


# --- measuring chosen configurations with a simulated truth ------------------------------
def measure_configurations(dataset: Dataset, q, rng: np.random.Generator, *,
                           arm: Arm | None = None, tracker: str | None = None,
                           noise: bool = True) -> pd.DataFrame:
    """A ``poses`` table (SI) of the true arm at configurations ``q`` (N, n).

    Uses ``dataset.truth_arm`` (or ``arm``, e.g. a changed truth) and ``dataset.truth_frames``:
    the tracker and markers of ``dataset.poses`` (or its single tracker and every marker when
    it has no poses), orientations when ``dataset.poses`` has them. Noise: Gaussian with the
    dataset's stated sigmas (``sensors.poses`` and ``sensors.joints``), the ideal profile's
    exact model (for other profiles only their stated random part); ``noise=False`` gives
    exact positions and readings.
    """
    true_arm = dataset.truth_arm if arm is None else arm
    frames = dataset.truth_frames
    if true_arm is None or frames is None:
        raise ProbcalError(dataset.path, "measuring configurations needs the dataset's truth "
                                         "(a simulated dataset)")
    poses = dataset.poses
    if tracker is None:
        names = sorted(set(poses["tracker"])) if poses is not None else sorted(frames.trackers)
        if len(names) != 1:
            raise ProbcalError(dataset.path, f"several trackers {names}: name one")
        tracker = names[0]
    markers = (list(dict.fromkeys(poses["marker"])) if poses is not None
               else sorted(frames.markers))
    orientation = poses is not None and all(c in poses.columns for c in QUAT)
    s = dataset.sensors
    scale = 1.0 if noise else 0.0
    trk = GaussianTracker(name=tracker, position_sigma=scale * s.poses["position_sigma"],
                          orientation_sigma=scale * s.poses["orientation_sigma"])
    joints = GaussianJoints(sigma=scale * s.joints["sigma"],
                            prismatic_sigma=scale * s.joints["prismatic_sigma"],
                            prismatic=~true_arm.revolute_mask)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    readings = joints.measure(q, rng)
    return marker_table(true_arm, q, readings, frames.trackers[tracker],
                        {m: frames.markers[m] for m in markers}, trk, rng, orientation, tracker)


def with_poses(dataset: Dataset, poses: pd.DataFrame) -> Dataset:
    """A copy of an open-loop ``dataset`` holding ``poses`` instead (other methods dropped)."""
    return replace(dataset, poses=poses, circles=None, wrenches=None, path=None)
