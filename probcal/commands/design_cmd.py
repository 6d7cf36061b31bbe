"""``probcal design``: choose K calibration poses of an arm from random candidates."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from probcal.analysis.observability import INDICES
from probcal.arms import resolve_arm
from probcal.design import (METHODS, candidate_configurations, design_poses, memory_needed,
                            write_configurations)
from probcal.dataset import check_not_input, check_output_file
from probcal.errors import ProbcalError
from probcal.commands.args import nonnegative_int, positive_int

_EPILOG = """\
indices (larger is better; singular values s of the scaled identification Jacobian of m poses):
  O1  (s1 s2 ... sL)^(1/L) / sqrt(m)   Borm and Menq 1991 (D-optimality)
  O2  s_min / s_max                    Driels and Pathre 1990 (inverse condition number)
  O3  s_min                            Nahvi, Hollerbach and Hayward 1994 (E-optimality)
  O4  s_min^2 / s_max                  Nahvi and Hollerbach 1996 (noise amplification)
  O5  1 / sum(1 / s_i^2)               Sun and Hollerbach 2008 (A-optimality)

example:
  probcal design --arm sarcos5 --candidates 2000 --poses 20 --index O1 --seed 1 --out configurations.csv
"""


def _vector3(text: str) -> np.ndarray:
    try:
        v = np.array([float(p) for p in text.split(",")])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z numbers, got {text!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (three finite numbers), got {text!r}")
    return v


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "design", help="choose calibration poses that maximize an observability index",
        description="Draw random candidate configurations within the arm's joint limits\n"
                    "and choose the K that maximize an observability index of open-loop\n"
                    "calibration (tracker frame and marker estimated too). Writes the\n"
                    "chosen configurations (pose and joint columns, in the arm's units) and\n"
                    "prints the indices of the designed set against random sets of K.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arm", required=True, metavar="NAME|arm.yaml",
                   help="a built-in arm (see 'probcal arms') or an arm.yaml path")
    p.add_argument("--candidates", type=positive_int, default=2000, metavar="N",
                   help="random candidate configurations (default: 2000)")
    p.add_argument("--poses", type=positive_int, required=True, metavar="K",
                   help="number of poses to choose")
    p.add_argument("--index", choices=INDICES, default="O1", help="index to maximize (default O1)")
    p.add_argument("--method", choices=METHODS, default="greedy",
                   help="greedy additions, or greedy then best single swaps (default greedy)")
    p.add_argument("--seed", type=nonnegative_int, default=0,
                   help="random seed of the candidates (default 0)")
    p.add_argument("--marker", type=_vector3, default=None, metavar="X,Y,Z",
                   help="marker position in the last link frame, in the arm's length unit "
                        "(default: 0.1 m along the last joint's axis, 0.05 m off it)")
    p.add_argument("--random-sets", type=positive_int, default=20, metavar="R",
                   help="random sets of K poses to compare with (default 20)")
    p.add_argument("--out", required=True, metavar="FILE", help="CSV of the chosen configurations")
    p.set_defaults(func=run)


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux /proc/meminfo), or None."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _check_memory(arm, args, marker) -> None:
    """Refuse, in one line, a candidate count whose design would not fit in memory (the
    process would be killed without a word)."""
    free = _available_memory()
    if free is None or args.candidates <= 50_000:
        return
    need = memory_needed(arm, args.candidates, args.poses, index=args.index,
                         method=args.method, marker2last=marker)
    if need > 0.8 * free:
        fits = int(args.candidates * 0.8 * free / need)
        raise ProbcalError(None, f"--candidates {args.candidates} needs about "
                                 f"{need / 2**30:.1f} GiB, more than the "
                                 f"{free / 2**30:.1f} GiB available: use at most about "
                                 f"{fits} candidates")


def run(args) -> int:
    check_output_file(args.out)
    check_not_input(args.out, [("--arm", args.arm)])
    arm = resolve_arm(args.arm)
    rng = np.random.default_rng(args.seed)
    marker = None if args.marker is None else args.marker * arm.units.length_scale
    reach = sum(float(np.hypot(j.a, j.d)) for j in arm.joints)                  # SI
    if marker is not None and reach > 0 and np.linalg.norm(marker) > 3 * reach:
        raise ProbcalError(None, f"--marker {','.join(f'{v:g}' for v in args.marker)} lies "
                                 f"farther from the last link than 3 times the arm's reach "
                                 f"({reach / arm.units.length_scale:.4g} "
                                 f"{arm.units.length}): a wrong length unit?")
    _check_memory(arm, args, marker)
    candidates = candidate_configurations(arm, args.candidates, rng)
    design = design_poses(arm, args.poses, candidates, index=args.index, method=args.method,
                          marker2last=marker)
    try:
        write_configurations(args.out, arm, design.q)
    except OSError as e:
        raise ProbcalError(args.out, f"cannot write ({e.strerror or e})") from None
    random_sets = [design.indices_of(candidate_configurations(arm, args.poses, rng))
                   for _ in range(args.random_sets)]
    names = design.names
    n_dh = sum(1 for n in names if not n.startswith(("tracker.", "marker.")))
    print(f"{arm.name}: {args.poses} of {args.candidates} candidate configurations, "
          f"{args.method} {args.index}; {len(names)} estimated parameters "
          f"({n_dh} DH, tracker 6, marker {len(names) - n_dh - 6})")
    print(f"{'':24s}" + "".join(f"{k:>12s}" for k in INDICES))
    print(f"{'designed':24s}" + "".join(f"{design.indices()[k]:12.4g}" for k in INDICES))
    med = {k: float(np.median([r[k] for r in random_sets])) for k in INDICES}
    best = {k: float(np.max([r[k] for r in random_sets])) for k in INDICES}
    label = f"random (median of {args.random_sets})"
    print(f"{label:24s}" + "".join(f"{med[k]:12.4g}" for k in INDICES))
    print(f"{'random (best)':24s}" + "".join(f"{best[k]:12.4g}" for k in INDICES))
    print(f"wrote {args.out}")
    unlimited = [j.name for j in arm.joints if j.limits is None]
    if unlimited:
        print(f"note: arm.yaml gives no limits for {', '.join(unlimited)}: the candidates "
              f"span +-180 deg (revolute) or 0 to 0.5 m (prismatic) there; add limits: "
              f"[low, high] to keep the plan inside the robot's range")
    return 0
