#!/usr/bin/env python
"""Scaling of calibration with the number of measurements, per method and fused.

``scripts/bench_calibrate.py`` measures open loop against baselines; this script checks
the project's rule that time and memory grow linearly with the measurements for the
other methods and their fusion. Each case simulates (``probcal.simulate``, profile
``ideal``, one seed) the same arm at growing sizes, then times ``calibrate`` (best of
``--repeats`` CPU times, ``time.process_time``, the least disturbed by machine load) and
measures its peak memory (tracemalloc: Python and numpy allocations, GTSAM's C++ memory
is not counted). Cases (N: rows of the measurement tables):

- ``cpa``: puma560, circle point analysis alone (N = 6 sweeps x ``cpa_points``);
- ``jmm5``: sarcos5, the Jacobian measurement alone, 5 joints (the wrench-span model,
  a latent lambda per trial; N = trials);
- ``jmm7``: iiwa14, JMM alone, 7 joints;
- ``jmm7-robust``: the same with a Huber kernel (each trial's true wrench found by an
  inner Newton solve, docs/methods.md);
- ``fused``: puma560, open loop + CPA + JMM in one graph;
- ``deflection``: puma560, open loop (3 markers) whose j2 and j3 deflect under the tool's
  weight, calibrated with ``deflection=["j2", "j3"]`` (docs/deflection.md).

Printed per case and size: N, CPU and wall seconds, CPU per measurement, peak memory and
peak per measurement, iterations, and ``result.fit['seconds']`` phases; then the
exponents ``b`` of ``cpu ~ N^b`` and ``peak ~ N^b``, fitted over every size and over the
last step alone, and a verdict: 'linear' when both are at most 1.15
(benchtools.growth_text, as bench_calibrate.py; the fit over every size alone hid a JMM
tail of N^1.2-1.5). Found by this measurement and fixed: a full SVD in the circle fit
(its points x points U; 3.2 GB at 20000 points), a JMM gauge prior so loose that GTSAM's
marginals failed and the dense fallback grew as K^3, and a JMM factor and variable per
8 trials (GTSAM copies every value into each Python factor call: K^2), kept with a robust
kernel until that too was profiled (jmm7-robust). Peak memory is
tracemalloc's (Python and numpy; GTSAM's C++ memory is not counted).

    python scripts/bench_scaling.py [--cases cpa,jmm5,jmm7,jmm7-robust,fused,deflection]
                                    [--scales 1,2,4,8] [--repeats 2] [--seed 0]

Exit status 0, or 1 when a case is not linear.
"""
from __future__ import annotations

import argparse
import sys
import time


from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.simulate import simulate
from benchtools import growth_text, peak_memory

ALL = ["open-loop", "cpa", "jmm"]
DEFLECTION = (("j2", 0.02, 0.002), ("j3", -0.012, 0.0015))
CASES = {  # name: (arm, methods, simulate options at scale k[, calibrate options])
    "cpa": ("puma560", ["cpa"], lambda k: {"cpa_points": 160 * k}),
    "jmm5": ("sarcos5", ["jmm"], lambda k: {"jmm_repeats": 10 * k}),
    "jmm7": ("iiwa14", ["jmm"], lambda k: {"jmm_repeats": 10 * k}),
    "jmm7-robust": ("iiwa14", ["jmm"], lambda k: {"jmm_repeats": 10 * k}, {"robust": "huber"}),
    "fused": ("puma560", ALL, lambda k: {"poses": 200 * k, "cpa_points": 40 * k,
                                         "jmm_repeats": 4 * k}),
    "deflection": ("puma560", ["open-loop"], lambda k: {"poses": 100 * k, "markers": 3,
                                                        "tool_deflection": DEFLECTION},
                   {"deflection": ["j2", "j3"]}),
}


def measurements(ds) -> int:
    return sum(len(t) for t in (ds.poses, ds.circles, ds.wrenches) if t is not None)


def run_case(name: str, scales, repeats: int, seed: int) -> bool:
    arm_name, methods, options, *rest = CASES[name]
    extra = rest[0] if rest else {}
    arm = builtin_arm(arm_name)
    calibrate(simulate(arm, methods, "ideal", seed, **options(1)), methods, **extra)  # warm-up
    print(f"{name}: {arm_name}, {' + '.join(methods)}")
    print(f"  {'N':>6} {'cpu s':>7} {'wall s':>7} {'cpu/N ms':>8} {'peak MiB':>8} "
          f"{'peak/N kB':>9} {'it':>3}  phases (s)")
    sizes, cpus, peaks = [], [], []
    for k in scales:
        ds = simulate(arm, methods, "ideal", seed, **options(k))
        n = measurements(ds)
        cpu, wall = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            result = calibrate(ds, methods, **extra)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        peak = peak_memory(lambda: calibrate(ds, methods, **extra))
        phases = " ".join(f"{p} {v:.3f}" for p, v in result.fit["seconds"].items()
                          if p != "total")
        print(f"  {n:>6} {min(cpu):>7.3f} {min(wall):>7.3f} {1e3 * min(cpu) / n:>8.3f} "
              f"{peak / 2 ** 20:>8.2f} {peak / n / 1e3:>9.2f} {result.fit['iterations']:>3}  "
              f"{phases}", flush=True)
        sizes.append(n)
        cpus.append(min(cpu))
        peaks.append(peak)
    (cpu_text, cpu_ok), (mem_text, mem_ok) = growth_text(sizes, cpus), growth_text(sizes, peaks)
    print(f"  cpu: {cpu_text}; peak memory: {mem_text}\n")
    return cpu_ok and mem_ok


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    if len(values) < 2 or min(values) < 1:
        raise argparse.ArgumentTypeError("need at least two scales, each 1 or more")
    if any(b <= a for a, b in zip(values, values[1:])):
        raise argparse.ArgumentTypeError(f"scales must increase, got {text!r}")
    return values


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(CASES),
                    help=f"comma-separated subset of {', '.join(CASES)} (default all)")
    ap.add_argument("--scales", type=_int_list, default=[1, 2, 4, 8],
                    help="size multipliers (default 1,2,4,8)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timings per size, the fastest kept (default 3: a loaded machine's "
                         "noise otherwise reads as growth)")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    args = ap.parse_args(argv)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown or not cases:
        ap.error(f"--cases: unknown {unknown} (use {', '.join(CASES)})")
    ok = [run_case(c, args.scales, max(args.repeats, 1), args.seed) for c in cases]
    return 0 if all(ok) else 1


if __name__ == "__main__":
    sys.exit(main())
