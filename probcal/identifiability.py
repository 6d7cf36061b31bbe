"""Which DH parameters the data can determine.

Before solving, the whitened Jacobian of every factor at the initial estimate is
column-scaled (each column to unit norm) and the DH columns are visited in a fixed order
(joints base to tip, each joint's parameters in vector order) after all nuisance
columns (tracker, marker, circle, sensor frames, torque offsets, joint readings). A DH
column is *held* when what is left of it after projecting out every column already kept
is below ``tol`` (relative): the data cannot tell it from parameters already estimated.
This is a greedy pivoted QR with a fixed pivot order, so the choice is deterministic and
matches the seed paper's n/a entries: a tracker frame absorbs the first joint's
``theta_offset`` and ``d``, a marker absorbs the last link, ``d`` between parallel axes
and a prismatic axis's position are held.

A kept parameter that a held one's effect needs in order to be represented (its
least-squares coefficient above ``alias_tol``) absorbs that held parameter's deviation
from nominal: it is estimated (the calibrated model needs it) but reported as not
identifiable on its own, with no standard deviation. The same holds for the nuisance
columns named ``model_columns``, parameters of the model reported like DH ones (the
joint deflection terms): visited first, they can take the place of DH parameters that
are then held.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Identifiability:
    free: np.ndarray                  # (4n,) bool: estimated DH parameters
    residual_norms: np.ndarray        # (4n,) what was left of each scaled DH column
    nuisance_rank: int
    nuisance_dim: int
    singular_values: np.ndarray       # of the scaled Jacobian of kept columns
    tol: float
    aliases: dict = None              # kept index -> held indices it absorbs
    model_aliases: dict = None        # model nuisance column (or its name) -> held indices

    @property
    def separately_identifiable(self) -> np.ndarray:
        """Free parameters that do not absorb a held one (those get a standard deviation)."""
        ok = self.free.copy()
        for k in (self.aliases or {}):
            ok[k] = False
        return ok

    def expand(self, columns: np.ndarray, n_params: int) -> "Identifiability":
        """The same analysis over all ``n_params`` DH parameters, when only ``columns``
        were analysed (parameters no factor touches are held, with nothing left)."""
        free = np.zeros(n_params, dtype=bool)
        left = np.zeros(n_params)
        free[columns] = self.free
        left[columns] = self.residual_norms
        aliases = {int(columns[k]): [int(columns[h]) for h in hs]
                   for k, hs in (self.aliases or {}).items()}
        model_aliases = {k: [int(columns[h]) for h in hs]
                         for k, hs in (self.model_aliases or {}).items()}
        return Identifiability(free=free, residual_norms=left, nuisance_rank=self.nuisance_rank,
                               nuisance_dim=self.nuisance_dim,
                               singular_values=self.singular_values, tol=self.tol,
                               aliases=aliases, model_aliases=model_aliases)

    def reasons(self, param_names) -> dict[str, str]:
        out = {name: (f"not determined by this data: after the nuisance frames and earlier "
                      f"parameters only {rn:.1e} of its effect is left (tol {self.tol:.0e})")
               for name, rn, f in zip(param_names, self.residual_norms, self.free) if not f}
        for k, held in (self.aliases or {}).items():
            out[param_names[k]] = _combination(param_names, held)
        return out

    def model_reasons(self, param_names) -> dict[str, str]:
        """Why each of :attr:`model_aliases` (by name) has no standard deviation."""
        return {name: _combination(param_names, held)
                for name, held in (self.model_aliases or {}).items()}


def _combination(param_names, held) -> str:
    return (f"estimated only in combination with {', '.join(param_names[h] for h in held)} "
            f"(held at nominal), whose effect it absorbs: no standard deviation of its own")


def _unit_columns(A: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(A, axis=0)
    return A / np.where(norms > 0, norms, 1.0), norms


ROW_BLOCK = 2048   # rows per block in _r_factor


def _r_factor(A_nuisance: np.ndarray, A_dh: np.ndarray) -> np.ndarray:
    """The (K, K) R of the QR of ``[A_nuisance, A_dh]`` (m, K), m > K: the same Gram
    matrix. Row blocks one at a time (no (m, K) copy), each on the columns it touches
    (a factor's rows touch its own variables only), their R's stacked and reduced by
    one more QR (tall-skinny QR)."""
    m, k = A_nuisance.shape
    K = k + A_dh.shape[1]
    parts = []
    for i in range(0, m, ROW_BLOCK):
        B = np.hstack([A_nuisance[i:i + ROW_BLOCK], A_dh[i:i + ROW_BLOCK]])
        cols = np.flatnonzero(np.any(B != 0.0, axis=0))
        if not len(cols):
            continue
        Rb = np.linalg.qr(B[:, cols], mode="r")
        full = np.zeros((Rb.shape[0], K))
        full[:, cols] = Rb
        parts.append(full)
    if not parts:
        return np.zeros((K, K))
    S = np.vstack(parts)
    R = np.linalg.qr(S, mode="r") if S.shape[0] > K else S
    out = np.zeros((K, K))
    out[:R.shape[0]] = R
    return out


def find_identifiable(A_nuisance: np.ndarray, A_dh: np.ndarray, tol: float = 1e-7,
                      alias_tol: float = 1e-4, model_columns=()) -> Identifiability:
    """Greedy selection of identifiable DH columns, nuisance columns first.

    ``A_nuisance`` (m, k) and ``A_dh`` (m, 4n) are blocks of the whitened Jacobian;
    ``model_columns``: indices of nuisance columns checked for absorbing held DH ones.
    Everything below depends on the columns' inner products only, so a tall Jacobian is
    first replaced by the R of its QR (same Gram matrix, k + 4n rows).
    """
    k = A_nuisance.shape[1]
    if A_nuisance.shape[0] > 2 * (k + A_dh.shape[1]):
        R = _r_factor(A_nuisance, A_dh)
        A_nuisance, A_dh = R[:, :k], R[:, k:]
    Un, _ = _unit_columns(A_nuisance)
    if Un.shape[1]:
        Q, R = np.linalg.qr(Un)
        diag = np.abs(np.diag(R))
        keep = diag > tol * max(1.0, diag.max(initial=0.0))
        Q = Q[:, keep]
    else:
        Q = np.zeros((A_dh.shape[0], 0))
    nuisance_rank = Q.shape[1]
    Ud, norms = _unit_columns(A_dh)
    free = np.zeros(Ud.shape[1], dtype=bool)
    left = np.zeros(Ud.shape[1])
    basis = np.empty((Q.shape[0], Q.shape[1] + Ud.shape[1]))     # orthonormal columns
    basis[:, :Q.shape[1]] = Q
    r = Q.shape[1]
    for k in range(Ud.shape[1]):
        if norms[k] == 0.0:
            continue
        v = Ud[:, k].copy()
        B = basis[:, :r]
        for _ in range(2):                          # twice is enough (Kahan-Parlett)
            v -= B @ (B.T @ v)
        left[k] = np.linalg.norm(v)
        if left[k] > tol:
            free[k] = True
            basis[:, r] = v / left[k]
            r += 1
    kept = np.concatenate([Un, Ud[:, free]], axis=1)
    sv = np.linalg.svd(kept, compute_uv=False) if kept.size else np.zeros(0)
    # A held column that needs kept DH columns to be represented is absorbed by them
    # (d between parallel axes in standard DH, for example): their estimates then carry
    # the held parameter's error, so they are not identifiable on their own.
    aliases: dict[int, list[int]] = {}
    kept_dh = np.flatnonzero(free)
    held = [k for k in range(Ud.shape[1]) if not free[k] and norms[k] > 0]
    if held and len(kept_dh):
        coef, *_ = np.linalg.lstsq(kept, Ud[:, held], rcond=None)
        dh_coef = coef[Un.shape[1]:]
        for col, h in enumerate(held):
            for i in np.flatnonzero(np.abs(dh_coef[:, col]) > alias_tol):
                aliases.setdefault(int(kept_dh[i]), []).append(int(h))
    model_aliases: dict[int, list[int]] = {}
    model_columns = [int(c) for c in model_columns]
    if held and model_columns:
        # the held columns in the other nuisance columns (an orthonormal basis: frames may
        # be dependent among themselves), the model columns and the kept DH ones
        others = np.delete(Un, model_columns, axis=1)
        Qo = np.zeros((Un.shape[0], 0))
        if others.shape[1]:
            Qo, Ro = np.linalg.qr(others)
            d = np.abs(np.diag(Ro))
            Qo = Qo[:, d > tol * max(1.0, d.max(initial=0.0))]
        design = np.hstack([Qo, Un[:, model_columns], Ud[:, free]])
        coef, *_ = np.linalg.lstsq(design, Ud[:, held], rcond=None)
        mc = coef[Qo.shape[1]:Qo.shape[1] + len(model_columns)]
        for col, h in enumerate(held):
            for i in np.flatnonzero(np.abs(mc[:, col]) > alias_tol):
                model_aliases.setdefault(model_columns[i], []).append(int(h))
    return Identifiability(free=free, residual_norms=left, nuisance_rank=nuisance_rank,
                           nuisance_dim=A_nuisance.shape[1], singular_values=sv, tol=tol,
                           aliases=aliases, model_aliases=model_aliases)
