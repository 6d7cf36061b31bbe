"""Smoke tests of the benchmark scripts with tiny sizes (no timing is asserted)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPTS / "bench_kinematics.py"), *args],
                          capture_output=True, text=True, timeout=120)


def test_bench_kinematics_tiny():
    r = run("--poses", "200", "--sizes", "100,200", "--repeats", "1")
    assert r.returncode == 0, r.stderr            # memory is linear; time only reported
    out = r.stdout
    m = re.search(r"^ratio per-pose/batched: (\d+(?:\.\d+)?)x", out, re.M)
    assert m, out
    assert float(m.group(1)) > 0
    assert re.search(r"^batched +N=200: ", out, re.M) and re.search(r"^per-pose +N=200: ", out,
                                                                     re.M)
    rows = re.findall(r"^ +(100|200) +\d+\.\d+ +\d+\.\d+ +\d+\.\d+ +\d+$", out, re.M)
    assert rows == ["100", "200"], out
    growth = r"\(N\^-?\d+\.\d+ overall, N\^-?\d+\.\d+ the last step\)"
    assert re.search(rf"^time: +(?:NOT )?linear {growth}", out, re.M), out
    assert re.search(rf"^memory: +linear {growth}$", out, re.M), out


def test_bench_kinematics_rejects_bad_sizes():
    for sizes in ("10,abc", "200,100"):
        r = run("--sizes", sizes)
        assert r.returncode == 2
        assert "--sizes" in r.stderr and "Traceback" not in r.stderr


def test_bench_scaling_tiny():
    """Two sizes of the 5-joint JMM case: the table and the exponents are printed, and
    peak memory (tracemalloc: deterministic, unlike time) grows linearly; the K^2 memory
    of the dense covariance fallback it once took gave an exponent of 1.8."""
    r = subprocess.run([sys.executable, str(SCRIPTS / "bench_scaling.py"), "--cases", "jmm5",
                        "--scales", "1,2", "--repeats", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, 1), r.stderr
    out = r.stdout
    assert out.startswith("jmm5: sarcos5, jmm"), out
    rows = re.findall(r"^ +(\d+) +\d+\.\d+ +\d+\.\d+ +\d+\.\d+ +\d+\.\d+ +\d+\.\d+ +\d+  ", out,
                      re.M)
    assert rows == ["100", "200"], out
    growth = r"\(N\^-?\d+\.\d+ overall, N\^-?\d+\.\d+ the last step\)"
    assert re.search(rf"^  cpu: (?:NOT )?linear {growth}; peak memory: linear {growth}$", out,
                     re.M), out


def test_deflection_consistency_tiny():
    """Two seeds: the NEES line, the z table and the chi-square count are printed."""
    r = subprocess.run([sys.executable, str(SCRIPTS / "deflection_consistency.py"),
                        "--seeds", "2", "--poses", "30"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert re.search(r"mean NEES \d+\.\d+ on 4 \(99 % interval", r.stdout), r.stdout
    assert len(re.findall(r"^  deflection\.j[23]\.(compliance|backlash) ", r.stdout, re.M)) == 4
    assert re.search(r"passed: \d/2 with the deflection, 0/2 fitted rigid", r.stdout), r.stdout
    assert "seed 2/2" in r.stderr


def test_bench_online_tiny():
    """A short stream: both runs and the ratios are printed, and the folded run's final
    estimate is the unfolded one (no timing is asserted: the exit status may say the cost
    grew on a noisy machine)."""
    r = subprocess.run([sys.executable, str(SCRIPTS / "bench_online.py"), "--poses", "200"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, 1), r.stderr
    out = r.stdout
    for label in ("folded (window 10)", "unfolded (window None)"):
        assert re.search(rf"^  {re.escape(label)} +per update +\d+\.\d+ ms first 10 %", out,
                         re.M), out
    assert re.search(r"^ratio unfolded/folded: last updates x\d+\.\d+, total x\d+\.\d+$", out,
                     re.M), out
    m = re.search(r"^final estimates apart: (\S+) batch std", out, re.M)
    assert m and float(m.group(1)) < 1e-3, out
