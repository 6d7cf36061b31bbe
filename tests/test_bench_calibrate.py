"""Smoke test of scripts/bench_calibrate.py with tiny sizes (no timing is asserted)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_calibrate.py"
NUM = r"\d+\.\d+"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=300)


def test_bench_calibrate_tiny():
    r = run("--sizes", "40,80", "--repeats", "1", "--naive-max", "40")
    out = r.stdout
    # 1 only for a growth verdict (two tiny sizes: timing noise may exceed N^1.15);
    # the estimates' agreement is asserted below
    assert r.returncode == 0 or (r.returncode == 1 and "NOT linear" in out), out + r.stderr
    assert re.findall(r"^N=(\d+) ", out, re.M) == ["40", "80"], out
    for method in ("probcal", "scipy"):
        assert len(re.findall(rf"^  {method} +{NUM} s  \[{NUM}-{NUM}\]  cpu {NUM} s", out,
                              re.M)) == 2, out
    assert len(re.findall(rf"^  naive +{NUM} s  \[{NUM}-{NUM}\]  cpu {NUM} s  40 factors$",
                          out, re.M)) == 1, out
    assert re.search(r"^  naive +skipped \(N > --naive-max 40\)$", out, re.M), out
    ratios = re.findall(rf"^  ratio probcal/scipy: ({NUM})x \(cpu {NUM}x; target <= 1\.5: "
                        rf"(?:met|NOT met)\)$", out, re.M)
    assert len(ratios) == 2 and all(float(x) > 0 for x in ratios), out
    assert re.findall(rf"^  ratio naive/probcal: (?:({NUM})x \(cpu {NUM}x\)|skipped)$", out,
                      re.M) != [], out
    assert len(re.findall(rf"^  ratio naive/probcal: {NUM}x", out, re.M)) == 1, out
    assert len(re.findall(r"^  ratio naive/probcal: skipped$", out, re.M)) == 1, out
    # the three solve the same least squares: their estimates agree
    agree = re.findall(r"^  agreement (scipy|naive) vs probcal: max \|diff\|/std = (\S+) .*: "
                       r"(agree|DISAGREE)$", out, re.M)
    assert [a[0] for a in agree] == ["scipy", "naive", "scipy"], out
    assert all(a[2] == "agree" and float(a[1]) < 0.05 for a in agree), out
    phases = re.findall(rf"^  probcal phases \[s\]: (.*), rest -?{NUM} \(total ({NUM}); "
                        rf"calibrate {NUM} wall\)$", out, re.M)
    assert len(phases) == 2, out
    for parts, total in phases:
        names = [p.split()[0] for p in parts.split(", ")]
        assert {"identifiability", "optimize", "covariance"} <= set(names), out
        assert float(total) > 0
    rows = re.findall(rf"^ +(40|80) +{NUM} +{NUM} +{NUM} +{NUM} +{NUM} +{NUM}$", out, re.M)
    assert rows == ["40", "80"], out
    growth = rf"(linear|NOT linear) \(N\^-?{NUM} overall, N\^-?{NUM} the last step\)"
    assert re.search(rf"^time/N: +cpu {growth}; wall {growth}$", out, re.M), out
    assert re.search(rf"^memory/N: +{growth}$", out, re.M), out


def test_bench_calibrate_rejects_bad_sizes():
    r = run("--sizes", "40,abc")
    assert r.returncode == 2
    assert "--sizes" in r.stderr
