"""probcal compare: do two calibrations of one arm agree within their uncertainty?"""
import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats

from probcal.analysis.comparison import compare_results
from probcal.arms import arm_yaml, builtin_arm
from probcal.calibration import calibrate
from probcal.cli import main
from probcal.dataset import load, write
from probcal.results import write_result
from probcal.simulate import simulate, simulate_holdout

SHIFT = 3e-3          # m, added to j3.a of the second arm's truth


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """sarcos5 open loop (ideal, two markers): A and B calibrated from two datasets of one
    truth (the second the first's held-out poses); C from the same seed on a nominal with
    j3.a moved by SHIFT, whose truth is then moved by exactly SHIFT."""
    root = tmp_path_factory.mktemp("compare")
    arm = builtin_arm("sarcos5")
    d1, d2 = simulate_holdout(arm, ["open-loop"], "ideal", 3, holdout=120, poses=120,
                              markers=2)
    names = arm.param_names
    shifted = arm.with_params(arm.params + SHIFT * (np.array(names) == "j3.a"))
    d3 = simulate(shifted, ["open-loop"], "ideal", 3, poses=120, markers=2)
    out = {}
    for key, ds in (("A", d1), ("B", d2), ("C", d3)):
        write(ds, root / f"D{key}")
        write_result(calibrate(load(root / f"D{key}")), root / key)
        out[key] = root / key
    out["root"] = root
    return out


def _independent_chi2(a, b, scaled=True):
    """d^T (Sa + Sb)^-1 d over the rows both estimate, read straight from the files."""
    pa, pb = (pd.read_csv(f / "parameters.csv").set_index("name") for f in (a, b))
    ca, cb = (pd.read_csv(f / "covariance.csv", index_col=0) for f in (a, b))
    both = [n for n in pa.index if not n.startswith(("tracker.", "marker."))
            and pa.loc[n, "identifiable"] and pb.loc[n, "identifiable"]]
    d = (pb.loc[both, "estimate"] - pa.loc[both, "estimate"]).to_numpy()
    fa, fb = (yaml.safe_load((f / "fit.yaml").read_text()) for f in (a, b))
    ka = fa["chi2"] / fa["dof"] if scaled else 1.0
    kb = fb["chi2"] / fb["dof"] if scaled else 1.0
    S = ka * ca.loc[both, both].to_numpy() + kb * cb.loc[both, both].to_numpy()
    return float(d @ np.linalg.solve(S, d)), len(both)


def test_two_calibrations_of_one_truth_agree_and_the_test_is_the_independent_one(results):
    c = compare_results(results["A"], results["B"])
    chi2, k = _independent_chi2(results["A"], results["B"])
    assert c.test["parameters"] == c.test["dof"] == k > 10
    assert c.test["chi2"] == pytest.approx(chi2, rel=1e-8)
    assert c.test["p_value"] == pytest.approx(stats.chi2.sf(chi2, k), rel=1e-8)
    assert c.test["p_value"] > 0.01
    z = c.table.loc[c.table["status"] == "compared", "z"]
    assert len(z) == k and np.all(np.abs(z) < 4)
    stated = compare_results(results["A"], results["B"], uncertainty="stated")
    assert stated.test["chi2"] == pytest.approx(
        _independent_chi2(results["A"], results["B"], scaled=False)[0], rel=1e-8)
    # B against A is A against B with the sign of every difference flipped
    back = compare_results(results["B"], results["A"])
    assert back.test["chi2"] == pytest.approx(c.test["chi2"], rel=1e-10)
    np.testing.assert_allclose(back.table["difference"], -c.table["difference"], atol=1e-15)
    # a result against itself: nothing differs
    same = compare_results(results["A"], results["A"])
    assert same.test["chi2"] == 0 and same.positions["frame0_position_max"] == 0
    assert same.positions["position_max"] < 1e-12


def _expected_against_monte_carlo(folder, postures: int):
    """The RMS gaps (aligned, frame 0) between a result and its own arm.yaml that its
    covariance alone gives (compare's linearization), and a Monte Carlo of the same: the
    DH parameters the positions depend on drawn from that (scaled) covariance."""
    from probcal.analysis import comparison as cmp
    b = cmp._read_side(folder, "scaled")
    exact = cmp._exact_side(folder / "arm.yaml")
    q = np.random.default_rng(4).uniform(-1.0, 1.0, size=(postures, b.arm.n))
    expected = cmp._expected_rms(exact, b, q)
    cov = b.covariance if b.position_covariance is None else b.position_covariance
    names = [n for n in cov.index if n in b.arm.param_names]
    idx = [b.arm.param_names.index(n) for n in names]
    draws = np.random.default_rng(5).multivariate_normal(
        np.zeros(len(names)), cov.loc[names, names].to_numpy(), size=300)
    sq = np.zeros(2)
    for d in draws:
        x = b.arm.params.copy()
        x[idx] += d
        aligned, raw, _ = cmp._gaps(b.arm, b.arm.with_params(x), q)
        sq += [np.mean(np.sum(aligned ** 2, 1)), np.mean(np.sum(raw ** 2, 1))]
    return expected, np.sqrt(sq / len(draws))


def test_the_expected_gap_is_the_covariances_own(results):
    """The RMS gap 'the two uncertainties alone' would give, against a Monte Carlo."""
    (expected, expected0), mc = _expected_against_monte_carlo(results["B"], 150)
    assert mc[0] == pytest.approx(expected, rel=0.12)
    assert mc[1] == pytest.approx(expected0, rel=0.12)
    assert expected < expected0
    # and two results of one truth are apart by about that much
    c = compare_results(results["A"], results["B"])
    pos = c.positions
    assert 0.3 < pos["position_rms"] / pos["expected_position_rms"] < 3


def test_a_moved_parameter_is_found_and_measured(results):
    c = compare_results(results["A"], results["C"])
    assert c.test["p_value"] < 1e-6 and c.test["largest"] == "j3.a"
    row = c.table.set_index("name").loc["j3.a"]
    assert row["status"] == "compared" and row["z"] > 10
    assert abs(row["difference"] - SHIFT) < 4 * row["difference_std"]
    assert c.positions["position_rms"] > 1e-3
    assert not any("rigid motion of the base" in n for n in c.notes)
    # held parameters are named and get no z
    held = c.table[c.table["status"] == "held in both"]
    assert len(held) and held["z"].isna().all() and held["difference_std"].isna().all()


def test_against_the_truth_and_between_two_arm_files(results):
    """An arm.yaml (a simulation's truth) is exact: the test is the result's own NEES; two
    arm.yaml files give the postures' difference, checked by an independent DH chain."""
    truth = results["root"] / "DA" / "truth" / "arm.yaml"
    c = compare_results(results["A"], truth)
    tab = c.table_in_units()                            # the files' units, as covariance.csv
    compared = tab[tab["status"] == "compared"]
    cov = pd.read_csv(results["A"] / "covariance.csv", index_col=0)
    fit = yaml.safe_load((results["A"] / "fit.yaml").read_text())
    n = compared["name"].to_list()
    d = compared["difference"].to_numpy()
    S = fit["chi2"] / fit["dof"] * cov.loc[n, n].to_numpy()
    assert c.test["chi2"] == pytest.approx(float(d @ np.linalg.solve(S, d)), rel=1e-8)
    assert c.test["p_value"] > 0.01
    np.testing.assert_allclose(compared["difference_std"], compared["a_std"], rtol=1e-12)

    nominal = results["root"] / "DA" / "arm.yaml"
    two = compare_results(nominal, truth, postures=results["root"] / "DA")
    assert two.test["dof"] == 0 and (two.table["status"] == "exact in both").all()
    q = pd.read_csv(results["root"] / "DA" / "poses.csv").drop_duplicates("pose")
    tables = []
    for f in (nominal, truth):
        arm = yaml.safe_load(f.read_text())
        assert arm["units"] == {"length": "m", "angle": "deg"}
        tables.append(arm["joints"])
    gaps = []
    for _, row in q.iterrows():
        p = [_dh_point(t, [row[j["name"]] for j in t]) for t in tables]
        gaps.append(np.linalg.norm(p[1] - p[0]))
    pos = two.positions
    assert pos["postures"] == len(q)
    assert pos["frame0_position_rms"] == pytest.approx(np.sqrt(np.mean(np.square(gaps))),
                                                       rel=1e-9)
    assert pos["frame0_position_max"] == pytest.approx(max(gaps), rel=1e-9)
    assert 0 < pos["position_rms"] <= pos["frame0_position_rms"]


def test_a_turn_of_the_whole_arm_about_its_base_is_a_registration_not_a_difference(tmp_path):
    """j1's theta_offset turns the whole chain about z0: in frame 0 the last frame moves by
    decimetres, after the best rigid motion (the registration) not at all."""
    nominal = yaml.safe_load(arm_yaml("sarcos5"))
    (tmp_path / "a.yaml").write_text(yaml.safe_dump(nominal))
    nominal["joints"][0]["theta_offset"] = nominal["joints"][0].get("theta_offset", 0) + 5.0
    (tmp_path / "b.yaml").write_text(yaml.safe_dump(nominal))
    c = compare_results(tmp_path / "a.yaml", tmp_path / "b.yaml", samples=200, seed=1)
    pos = c.positions
    assert pos["frame0_position_rms"] > 0.01
    assert pos["position_rms"] < 1e-9 and pos["orientation_max"] < 1e-9
    assert np.degrees(pos["alignment_rotation"]) == pytest.approx(5.0, rel=1e-9)
    assert any("rigid motion of the base (5 deg)" in n for n in c.notes)
    row = c.table.set_index("name").loc["j1.theta_offset"]
    assert np.degrees(row["difference"]) == pytest.approx(5.0) and row["status"] == \
        "exact in both"


def _dh_point(joints, q_deg):
    """Origin of the last frame: standard DH, T = prod Rz(q + theta) Tz(d) Tx(a) Rx(alpha)."""
    T = np.eye(4)
    for j, q in zip(joints, q_deg):
        th, al = np.radians(q + j["theta_offset"]), np.radians(j["alpha"])
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, j["a"] * ct],
                          [st, ct * ca, -ct * sa, j["a"] * st],
                          [0, sa, ca, j["d"]], [0, 0, 0, 1]])
    return T[:3, 3]


def test_deflection_results_are_compared_without_load(tmp_path):
    """Two datasets of one deflecting truth, with postures of different mean load: their
    arm.yaml files differ by the mean deflection, the arms without load agree."""
    arm = builtin_arm("puma560")
    opts = dict(poses=80, markers=2, tool_deflection=(("j2", 0.02, 0.002),))
    d1, d2 = simulate_holdout(arm, ["open-loop"], "ideal", 5, holdout=80, **opts)
    for key, ds in (("A", d1), ("B", d2)):
        write(ds, tmp_path / f"D{key}")
        write_result(calibrate(load(tmp_path / f"D{key}"), deflection=["j2"]), tmp_path / key)
    c = compare_results(tmp_path / "A", tmp_path / "B")
    assert c.test["p_value"] > 0.01
    rows = c.table.set_index("name")
    assert rows.loc["deflection.j2.compliance", "status"] == "compared"
    # the unloaded offset, from the files: theta - c mbar - b tbar
    written = {}
    for key in ("A", "B"):
        d = yaml.safe_load((tmp_path / key / "deflection.yaml").read_text())["joints"]["j2"]
        a = {j["name"]: j for j in yaml.safe_load((tmp_path / key / "arm.yaml").read_text())
             ["joints"]}
        col = "a" if key == "A" else "b"
        # all in the result's units: compliance angle per length, moment a length
        expected = a["j2"]["theta_offset"] - (d["compliance"] * d["mean_moment"]
                                              + d["backlash"] * d["mean_tanh"])
        got = c.table_in_units().set_index("name").loc["j2.theta_offset", col]
        assert got == pytest.approx(expected, abs=1e-9)
        written[key] = a["j2"]["theta_offset"]
    # as written, the two offsets would differ by many sigma
    assert abs(written["B"] - written["A"]) > 5 * np.degrees(
        rows.loc["j2.theta_offset", "difference_std"])
    assert abs(rows.loc["j2.theta_offset", "z"]) < 4
    assert any("without load" in n for n in c.notes)


def test_cli_prints_writes_the_table_and_refuses_bad_input(results, tmp_path, capsys):
    a, b = str(results["A"]), str(results["C"])
    out = tmp_path / "cmp.csv"
    assert main(["compare", a, b, "--out", str(out), "--samples", "50", "--seed", "2"]) == 0
    text = capsys.readouterr().out
    assert "the two differ by more than their uncertainty" in text and "j3.a" in text
    assert "over 50 postures" in text and "held in both" in text
    # an arm in m prints its lengths in mm (the shift, 3 mm); the CSV keeps m (below)
    row = next(line.split() for line in text.splitlines() if line.startswith("  j3.a "))
    assert row[2] == row[4] == row[6] == row[8] == "mm"
    assert float(row[5]) == pytest.approx(SHIFT * 1e3, abs=0.1)
    df = pd.read_csv(out)
    assert {"name", "unit", "a", "a_std", "b", "b_std", "difference", "difference_std", "z",
            "status"} <= set(df.columns)
    png = tmp_path / "cmp.png"
    assert main(["compare", a, b, "--plot", str(png), "--samples", "50"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    capsys.readouterr()
    assert df.set_index("name").loc["j3.a", "unit"] == "m"

    def error(*argv):
        assert main(["compare", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "Traceback" not in err
        return err

    assert err_of_missing_b(a, capsys) == "probcal compare: error: the following arguments " \
        "are required: B (see probcal compare --help)"
    other = tmp_path / "puma"
    ds = simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 0, poses=30)
    write_result(calibrate(ds), other)
    assert "not the arm of" in error(a, str(other))
    assert "result folder does not exist" in error(a, str(tmp_path / "nothing"))
    assert "give a result folder or an arm.yaml" in error(a, str(results["A"] /
                                                                 "parameters.csv"))
    assert "overwrite" in error(a, b, "--out", str(results["A"] / "parameters.csv"))
    assert "ending in .png" in error(a, b, "--plot", str(tmp_path / "x.jpg"))
    assert "not with --postures" in error(a, b, "--postures", str(results["root"] / "DA"),
                                          "--samples", "5")
    write(ds, tmp_path / "puma-data")
    assert "not A's arm" in error(a, b, "--postures", str(tmp_path / "puma-data"))
    (results["root"] / "nocov").mkdir()
    for f in ("arm.yaml", "parameters.csv", "frames.yaml", "fit.yaml"):
        (results["root"] / "nocov" / f).write_bytes((results["A"] / f).read_bytes())
    assert "covariance.csv" in error(a, str(results["root"] / "nocov"))


def err_of_missing_b(a, capsys) -> str:
    """probcal compare A alone: B is required, C (more results) is not."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main(["compare", a])
    assert stop.value.code == 2
    return capsys.readouterr().err.strip()


def test_one_configuration_ranges_and_too_few_postures(results, tmp_path):
    """A JMM fit's joint ranges have zero width (one clamped configuration): random
    postures come from the other result's ranges. Fewer than 3 postures fix no rigid
    motion: the positions are compared in frame 0 only, and the text says so."""
    from probcal.analysis import comparison as cmp
    a, b = cmp._read_side(results["A"], "scaled"), cmp._read_side(results["B"], "scaled")
    b.ranges = {n: [0.1, 0.1] for n in b.arm.joint_names}
    q, source = cmp._postures(a, b, None, 200, 0)
    assert "joint ranges of A" in source and np.ptp(q, axis=0).min() > 0.1
    two = compare_results(results["A"], results["C"], samples=2)
    assert not two.positions["aligned"] and two.positions["alignment_rotation"] == 0
    assert "too few distinct postures" in two.text()
    assert not any("rigid motion of the base" in n for n in two.notes)


def test_notes_when_the_models_differ(results, tmp_path):
    """Held in one and estimated in the other, or deflection in one only: the test then
    compares models too, and a note says so."""
    from probcal.selection import calibrate_model
    r, _ = calibrate_model(load(results["root"] / "DB"), "offsets")
    write_result(r, tmp_path / "B-offsets")
    c = compare_results(results["A"], tmp_path / "B-offsets")
    assert any("the two models differ" in n and "j3.a" in n for n in c.notes)
    assert not any("the two models differ" in n for n in
                   compare_results(results["A"], results["B"]).notes)


def test_inputs_are_never_overwritten_and_plans_are_read_in_the_arms_units(results, tmp_path,
                                                                            capsys):
    import shutil
    from probcal.design import write_configurations
    arm_copy = tmp_path / "nominal.yaml"
    shutil.copy(results["root"] / "DA" / "arm.yaml", arm_copy)
    before = arm_copy.read_bytes()
    plan = tmp_path / "plan.csv"
    arm = load(results["root"] / "DA").arm
    write_configurations(plan, arm, np.random.default_rng(0).uniform(-1, 1, (5, arm.n)))
    for argv in ([str(results["A"]), str(arm_copy), "--out", str(arm_copy)],
                 [str(results["A"]), str(results["B"]), "--postures", str(plan), "--out",
                  str(plan)]):
        assert main(["compare", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert "an input of this command" in err and "\n" not in err
    assert arm_copy.read_bytes() == before and plan.stat().st_size > 0
    # the plan is in the arm's units (deg); its numbers read as degrees once more (a plan
    # of an arm in rad given to one in deg, say) are beyond the limits: refused
    assert yaml.safe_load(arm_copy.read_text())["units"]["angle"] == "deg"
    assert main(["compare", str(results["A"]), str(results["B"]), "--postures",
                 str(plan)]) == 0
    capsys.readouterr()
    raw = pd.read_csv(plan)
    raw[arm.joint_names] = np.degrees(raw[arm.joint_names])
    raw.to_csv(tmp_path / "plan-deg.csv", index=False)
    assert main(["compare", str(results["A"]), str(results["B"]), "--postures",
                 str(tmp_path / "plan-deg.csv")]) == 2
    err = capsys.readouterr().err
    assert "outside the limits" in err and "read in the arm's units" in err


def test_python_dash_m_probcal_is_the_command():
    import subprocess
    import sys
    run = subprocess.run([sys.executable, "-m", "probcal", "compare", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and "usage: probcal compare" in run.stdout


def test_every_pair_of_several_results(results, tmp_path, capsys):
    from probcal.analysis.comparison import compare_many
    paths = [results["A"], results["B"], results["C"]]
    pairs = compare_many(paths, samples=100)
    t = pairs.table.set_index(["a", "b"])
    assert len(t) == 3
    for a, b in ((0, 1), (0, 2), (1, 2)):
        one = compare_results(paths[a], paths[b], samples=100)
        row = t.loc[(str(paths[a]), str(paths[b]))]
        assert row["chi2"] == pytest.approx(one.test["chi2"], rel=1e-12)
        assert row["position_rms"] == pytest.approx(one.positions["position_rms"], rel=1e-12)
    assert t.loc[(str(paths[0]), str(paths[1])), "p_value"] > 0.01
    assert t.loc[(str(paths[0]), str(paths[2])), "p_value"] < 1e-6
    out, png = tmp_path / "pairs.csv", tmp_path / "pairs.png"
    assert main(["compare", *map(str, paths), "--samples", "100", "--out", str(out),
                 "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "R1-R3" in text and "p-values" in text
    df = pd.read_csv(out)
    assert len(df) == 3 and (df["unit"] == "m").all()
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_the_expected_gap_counts_the_parameters_estimated_in_combination(tmp_path):
    """puma560: j2.d is estimated only in combination (covariance.csv leaves it out,
    prediction_covariance.csv keeps it). The RMS the covariance alone gives must be the
    full covariance's, as a Monte Carlo over prediction_covariance.csv's DH block says."""
    from probcal.analysis import comparison as cmp
    ds = simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 3, poses=120)
    r = calibrate(ds)
    assert r.fit["combined"]
    write_result(r, tmp_path / "R")
    assert cmp._read_side(tmp_path / "R", "scaled").position_covariance is not None
    (expected, expected0), mc = _expected_against_monte_carlo(tmp_path / "R", 100)
    assert mc[0] == pytest.approx(expected, rel=0.12)
    assert mc[1] == pytest.approx(expected0, rel=0.12)


def _turned(arm, k):
    """``arm`` with frame k's x axis turned half a turn (joint k's theta_offset + pi, its a
    and alpha negated, joint k+1's theta_offset - pi): the same kinematics."""
    p = dict(zip(arm.param_names, arm.params))
    j, n = arm.joints[k - 1].name, arm.joints[k].name
    p[f"{j}.theta_offset"] += np.pi
    p[f"{j}.a"], p[f"{j}.alpha"] = -p[f"{j}.a"], -p[f"{j}.alpha"]
    p[f"{n}.theta_offset"] -= np.pi
    return arm.with_params(np.array([p[x] for x in arm.param_names]))


def test_another_dh_convention_of_the_same_arm_is_compared_in_a_s(results, tmp_path, capsys):
    """From an outside audit: B in a convention with frame 3's x turned half a turn (the
    same arm, every posture equal) read chi-square 1.4e10 on 14 dof, 'differ', largest z
    -58362, with no note. B is now mapped exactly into A's convention (values and
    covariance) with a note; the test is the unturned one's. The same folder twice is
    refused in the several-results mode and noted in the two-results one."""
    from probcal.dataset import load_arm, write_yaml_atomic
    from probcal.model import kinematics as kin
    truth = load_arm(results["root"] / "DA" / "truth" / "arm.yaml")
    turned = _turned(truth, 3)
    q = np.random.default_rng(0).uniform(-1, 1, (20, truth.n))
    assert np.allclose(kin.forward(turned, q), kin.forward(truth, q), atol=1e-12)
    write_yaml_atomic(tmp_path / "turned.yaml", turned.to_dict(truth.units))
    plain = compare_results(results["A"], results["root"] / "DA" / "truth" / "arm.yaml")
    c = compare_results(results["A"], tmp_path / "turned.yaml")
    assert c.test["chi2"] == pytest.approx(plain.test["chi2"], rel=1e-9)
    assert c.test["p_value"] > 0.001
    assert any("x axis of j3 (frame 3) half a turn" in n for n in c.notes)
    assert not any("half a turn" in n for n in plain.notes)
    assert main(["compare", str(results["A"]), str(results["B"]), str(results["A"])]) == 2
    err = capsys.readouterr().err.strip()
    assert "is given twice" in err and "\n" not in err
    same = compare_results(results["A"], results["A"])
    assert same.notes[0].startswith("A and B are the same result")
