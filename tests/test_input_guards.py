"""Inputs an outside audit found slipping through (twelfth session): each now ends in one
line that names the file or option, a non-zero exit, and leaves every folder as it was."""
import os
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml

from probcal.cli import main
from test_cli_errors import one_line_error, run, snapshot


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("guards")
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "30",
                 "--out", str(root / "D"), "--holdout", "10"]) == 0
    assert main(["calibrate", str(root / "D"), "--out", str(root / "R"), "--quiet"]) == 0
    return root


def test_outputs_never_replace_a_truth_folder_a_linked_folder_or_the_input_arm(
        folders, tmp_path, capsys):
    D = tmp_path / "D"
    shutil.copytree(folders / "D", D)
    before = snapshot(D)
    assert run(["calibrate", str(D), "--out", str(D / "truth"), "--quiet"]) == 2
    one_line_error(capsys, "is the truth/ folder of the dataset")
    link = tmp_path / "link"
    link.symlink_to(D)
    assert run(["calibrate", str(D), "--out", str(link), "--quiet"]) == 2
    one_line_error(capsys, "is a symbolic link")
    assert link.is_symlink() and snapshot(D) == before
    (tmp_path / "cases").mkdir()
    arm = tmp_path / "cases" / "sarcos.yaml"
    shutil.copy(D / "arm.yaml", arm)
    text = arm.read_bytes()
    assert run(["design", "--arm", str(arm), "--poses", "5", "--out", str(arm)]) == 2
    one_line_error(capsys, "--out is --arm, an input")
    assert arm.read_bytes() == text


@pytest.mark.parametrize("section,key,value", [("poses", "position_sigma", 1e160),
                                               ("wrenches", "torque_sigma", 1e300),
                                               ("joints", "sigma", 1e-300)])
def test_implausible_sigmas_name_the_key(folders, tmp_path, capsys, section, key, value):
    D = tmp_path / "D"
    shutil.copytree(folders / "D", D)
    sensors = yaml.safe_load((D / "sensors.yaml").read_text())
    sensors[section][key] = value
    (D / "sensors.yaml").write_text(yaml.safe_dump(sensors))
    assert run(["calibrate", str(D), "--out", str(tmp_path / "R"), "--quiet"]) == 2
    one_line_error(capsys, "sensors.yaml", f"{section}.{key}", "not a plausible sigma")
    assert not (tmp_path / "R").exists()


def test_files_that_cannot_be_read_or_are_folders(folders, tmp_path, capsys):
    D = tmp_path / "D"
    shutil.copytree(folders / "D", D)
    (D / "sensors.yaml").write_text("[" * 5000)           # too deep for the YAML reader
    assert run(["calibrate", str(D), "--out", str(tmp_path / "R"), "--quiet"]) == 2
    one_line_error(capsys, "sensors.yaml", "nested too deeply")
    R = tmp_path / "R1"
    shutil.copytree(folders / "R", R)
    (R / "residuals.csv").unlink()
    (R / "residuals.csv").mkdir()                          # not the file left out
    assert run(["evaluate", str(R), str(folders / "D-holdout")]) == 2
    one_line_error(capsys, "residuals.csv", "is not a file")
    D2 = tmp_path / "D2"
    shutil.copytree(folders / "D", D2)
    shutil.rmtree(D2 / "truth")
    (D2 / "truth").write_text("")
    assert run(["calibrate", str(D2), "--out", str(tmp_path / "R2"), "--quiet"]) == 2
    one_line_error(capsys, "truth", "is not a folder")


def test_a_covariance_with_a_negative_variance_direction_is_refused(folders, tmp_path,
                                                                    capsys):
    R = tmp_path / "R"
    shutil.copytree(folders / "R", R)
    cov = pd.read_csv(R / "covariance.csv", index_col=0)
    a, b = cov.index[:2]
    bound = np.sqrt(cov.at[a, a] * cov.at[b, b])
    cov.at[a, b] = cov.at[b, a] = 1.5 * bound            # a correlation of 1.5
    cov.to_csv(R / "covariance.csv")
    assert run(["evaluate", str(R), str(folders / "D-holdout")]) == 2
    one_line_error(capsys, "covariance.csv", "negative variance")


def test_option_values_and_names_that_cannot_work(folders, tmp_path, capsys):
    R = str(folders / "R")
    assert run(["compare", R, R, "--seed", "-1"]) == 2
    one_line_error(capsys, "--seed", "at least 0")
    assert run(["simulate", "--arm", "sarcos5", "--methods", "jmm", "--jmm-torque", "inf",
                "--out", str(tmp_path / "J")]) == 2
    one_line_error(capsys, "--jmm-torque must be a finite number")
    assert not (tmp_path / "J").exists()
    arm = yaml.safe_load((folders / "D" / "arm.yaml").read_text())
    arm["joints"][0]["name"] = "x"                         # a column of poses.csv
    (tmp_path / "x.yaml").write_text(yaml.safe_dump(arm))
    assert run(["simulate", "--arm", str(tmp_path / "x.yaml"), "--poses", "5",
                "--out", str(tmp_path / "X")]) == 2
    one_line_error(capsys, "'x' would be a column")
    arm = yaml.safe_load((folders / "D" / "arm.yaml").read_text())
    arm["joints"][1]["d"] = "0.5"                          # a quoted number
    (tmp_path / "q.yaml").write_text(yaml.safe_dump(arm))
    assert run(["design", "--arm", str(tmp_path / "q.yaml"), "--poses", "5",
                "--out", str(tmp_path / "plan.csv")]) == 2
    one_line_error(capsys, "d is not a number")


def test_a_batch_whose_summary_is_a_folder(folders, tmp_path, capsys):
    out = tmp_path / "B"
    assert run(["batch", "calibrate", str(folders / "D"), "--out", str(out), "--quiet"]) == 0
    (out / "summary.csv").unlink()
    (out / "summary.csv").mkdir()                          # then resumed
    assert run(["batch", "calibrate", str(folders / "D"), "--out", str(out), "--quiet"]) == 2
    one_line_error(capsys, "summary.csv", "is not a file")


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_standard_output_is_one_line():
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    for buffered in (True, False):              # the flush at the end, or a print itself
        with open("/dev/full", "w") as full:
            done = subprocess.run([sys.executable, "-m", "probcal", "arms", "puma560"],
                                  stdout=full, stderr=subprocess.PIPE, text=True,
                                  timeout=120,
                                  env=env if buffered else {**env, "PYTHONUNBUFFERED": "1"})
        assert done.returncode == 2
        assert done.stderr.strip().count("\n") == 0 and "No space left" in done.stderr


def test_predictive_cv_without_degrees_of_freedom_is_refused(tmp_path, capsys):
    D = tmp_path / "D"
    assert main(["simulate", "--arm", "puma560", "--methods", "open-loop", "--poses", "6",
                 "--out", str(D)]) == 0
    capsys.readouterr()
    assert run(["calibrate", str(D), "--out", str(tmp_path / "R"), "--predictive-cv",
                "--quiet"]) == 2
    one_line_error(capsys, "no degrees of freedom")
    assert not (tmp_path / "R").exists()


def test_radians_imported_as_degrees_are_warned_of(tmp_path, capsys):
    from probcal.arms import builtin_arm, arm_yaml
    arm = builtin_arm("puma560")
    (tmp_path / "arm.yaml").write_text(arm_yaml("puma560"))
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.5, 1.5, (20, arm.n))                 # radians
    wide = pd.DataFrame(q, columns=arm.joint_names)
    wide[["x1", "y1", "z1"]] = rng.uniform(-0.5, 0.5, (20, 3))
    wide.to_csv(tmp_path / "wide.csv", index=False)
    assert main(["import", "wide", str(tmp_path / "wide.csv"), "--arm",
                 str(tmp_path / "arm.yaml"), "--out", str(tmp_path / "D"),
                 "--angle-unit", "deg"]) == 0
    err = capsys.readouterr().err
    assert "within +-3.14 deg" in err and "--angle-unit rad" in err


def test_a_plan_just_past_a_limit_is_predicted_one_far_past_it_refused(folders, tmp_path,
                                                                      capsys):
    from probcal.dataset import load
    from probcal.design import write_configurations
    arm = load(folders / "D").arm
    lim = arm.limits()
    q = np.tile(lim.mean(axis=1), (2, 1))
    q[0, 0] = lim[0, 1] + 0.01 * (lim[0, 1] - lim[0, 0])  # a real reading past the limit
    write_configurations(tmp_path / "near.csv", arm, q)
    assert run(["predict", str(folders / "R"), str(tmp_path / "near.csv")]) == 0
    capsys.readouterr()
    q[0, 0] = lim[0, 1] + 0.2 * (lim[0, 1] - lim[0, 0])   # a wrong unit, more likely
    write_configurations(tmp_path / "far.csv", arm, q)
    assert run(["predict", str(folders / "R"), str(tmp_path / "far.csv")]) == 2
    one_line_error(capsys, "outside the limits")


def test_batch_options_are_checked_as_calibrate_checks_them(folders, tmp_path, capsys):
    D = str(folders / "D")
    assert run(["batch", "calibrate", D, "--out", str(tmp_path / "B"), "--robust-k", "2"]) == 2
    one_line_error(capsys, "--robust-k", "give --robust")
    assert run(["batch", "simulate", "--arm", "sarcos5", "--seeds", "1,,2",
                "--out", str(tmp_path / "M")]) == 2
    one_line_error(capsys, "seeds must be")
    assert run(["batch", "calibrate", str(folders / "D" / "poses.csv"),
                "--out", str(tmp_path / "B")]) == 2
    one_line_error(capsys, "is a file, not a dataset folder")
    assert not (tmp_path / "B").exists() and not (tmp_path / "M").exists()


def test_a_written_nan_is_a_missing_value_to_import(tmp_path, capsys):
    from probcal.arms import arm_yaml, builtin_arm
    arm = builtin_arm("puma560")
    (tmp_path / "arm.yaml").write_text(arm_yaml("puma560"))
    rng = np.random.default_rng(1)
    wide = pd.DataFrame(np.degrees(rng.uniform(-1.5, 1.5, (20, arm.n))),
                        columns=arm.joint_names)
    wide[["x1", "y1", "z1"]] = rng.uniform(-0.5, 0.5, (20, 3))
    wide["x1"] = wide["x1"].astype(object)
    wide.loc[4, "x1"] = "nan"
    wide.to_csv(tmp_path / "wide.csv", index=False)
    argv = ["import", "wide", str(tmp_path / "wide.csv"), "--arm", str(tmp_path / "arm.yaml"),
            "--angle-unit", "deg", "--out", str(tmp_path / "D")]
    assert run(argv) == 2
    one_line_error(capsys, "missing marker coordinate", "--skip-nan")
    assert run(argv + ["--skip-nan"]) == 0
    assert "dropped 1 marker reading" in capsys.readouterr().out


def test_to_urdf_notes_a_chain_the_result_was_not_converted_from(tmp_path, capsys):
    from pathlib import Path
    urdf = Path(__file__).resolve().parents[1] / "datasets" / "tiago" / "tiago.urdf"
    arm = tmp_path / "arm.yaml"
    assert main(["model", "from-urdf", str(urdf), "--base", "base_footprint", "--tip",
                 "wrist_ft_tool_link", "--out", str(arm)]) == 0
    assert main(["simulate", "--arm", str(arm), "--methods", "open-loop", "--poses", "40",
                 "--out", str(tmp_path / "D")]) == 0
    assert main(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "R"),
                 "--quiet"]) == 0
    capsys.readouterr()
    assert run(["model", "to-urdf", str(tmp_path / "R"), "--urdf", str(urdf), "--base",
                "base_footprint", "--tip", "arm_7_link", "--out", str(tmp_path / "x.urdf")]) == 0
    err = capsys.readouterr().err
    assert "note: RESULT's nominal arm_7_joint.d" in err and "another URDF, --base or --tip" in err
    assert run(["model", "to-urdf", str(tmp_path / "R"), "--urdf", str(urdf), "--base",
                "base_footprint", "--tip", "wrist_ft_tool_link", "--out",
                str(tmp_path / "y.urdf")]) == 0
    assert "RESULT's nominal" not in capsys.readouterr().err


SCARA = """name: scara
units: {length: mm, angle: deg}
joints:
- {name: j1, a: 300, limits: [-150, 150]}
- {name: j2, a: 250, alpha: 180, limits: [-140, 140]}
- {name: j3, type: prismatic, limits: [0, 200]}
- {name: j4, limits: [-360, 360]}
"""


def test_an_undetermined_direction_is_named(tmp_path, capsys):
    (tmp_path / "scara.yaml").write_text(SCARA)
    assert main(["simulate", "--arm", str(tmp_path / "scara.yaml"), "--methods", "cpa",
                 "--out", str(tmp_path / "D")]) == 0
    capsys.readouterr()
    assert run(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "R")]) == 2
    err = one_line_error(capsys, "undetermined (mostly ")
    names = err.split("(mostly ")[1].rstrip(")").split(", ")
    assert len(names) == 3 and all(n.startswith(("j", "tracker.", "circle.")) for n in names)
