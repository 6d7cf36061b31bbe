"""Command-line mistakes end in one line, exit 2, and never replace data of another kind:
a dataset is not overwritten by a result (or a result by a dataset), options are checked
before any work, and usage errors are one line too."""
import shutil
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from probcal.cli import main
from probcal.units import Units


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "30",
                 "--out", str(root / "D")]) == 0
    assert main(["calibrate", str(root / "D"), "--out", str(root / "R"), "--quiet"]) == 0
    return root


def run(argv) -> int:
    """main's exit status, argparse's usage errors (SystemExit) included."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def one_line_error(capsys, *phrases):
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err and "\n" not in err and "Traceback" not in err, err
    for phrase in phrases:
        assert phrase in err, err
    return err


def test_a_dataset_is_not_replaced_by_a_result_nor_a_result_by_a_dataset(folders, capsys):
    D, R = folders / "D", folders / "R"
    before_d, before_r = snapshot(D), snapshot(R)
    assert main(["calibrate", str(D), "--out", str(D)]) == 2
    one_line_error(capsys, f"{D}: is a dataset (it has poses.csv)")
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "5",
                 "--out", str(R)]) == 2
    one_line_error(capsys, f"{R}: is a calibration result (it has parameters.csv)")
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "5",
                 "--out", str(D), "--holdout", "3", "--holdout-out", str(R)]) == 2
    one_line_error(capsys, "is a calibration result")
    (folders / "afile").write_text("x")
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "5",
                 "--out", str(D), "--holdout", "3", "--holdout-out",
                 str(folders / "afile")]) == 2
    one_line_error(capsys, "exists and is not a folder")
    assert snapshot(D) == before_d and snapshot(R) == before_r     # nothing was written
    # a result replaces a result, a dataset a dataset
    assert main(["calibrate", str(D), "--out", str(R), "--quiet"]) == 0


@pytest.mark.parametrize("args, phrases", [
    (["--robust-k", "1"], ["--robust-k needs --robust"]),
    (["--robust", "huber", "--robust-k", "-1"], ["--robust-k", "finite number above 0"]),
    (["--robust", "cauchy", "--robust-k", "nan"], ["--robust-k", "finite number above 0"]),
    (["--methods", ""], ["--methods names no method"]),
    (["--methods", " , "], ["--methods names no method"]),
    (["--joint-sigma", "-0.1"], ["--joint-sigma must be positive, got -0.1"]),
    (["--joint-sigma", "abc"], ["--joint-sigma: 'abc' is not an angle"]),
    (["--max-iterations", "-5"], ["--max-iterations", "at least 1", "--help"]),
    (["--prior", "1mm"], ["--prior must be LENGTH,ANGLE"]),
    (["--no-such-option"], ["unrecognized arguments", "--help"]),
])
def test_calibrate_options_are_checked_first(folders, capsys, args, phrases):
    out = folders / "R-opt"
    assert run(["calibrate", str(folders / "D"), "--out", str(out)] + args) == 2
    one_line_error(capsys, *phrases)
    assert not out.exists()


def test_usage_errors_are_one_line(folders, capsys):
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--arm", "sarcos5", "--seed", "-1", "--out", str(folders / "x")])
    assert e.value.code == 2
    one_line_error(capsys, "--seed", "must be at least 0")
    with pytest.raises(SystemExit):
        main(["design", "--arm", "sarcos5", "--poses", "5", "--marker", "nan,0,0",
              "--out", str(folders / "p.csv")])
    one_line_error(capsys, "--marker", "three finite numbers")
    with pytest.raises(SystemExit):
        main(["nosuch"])
    one_line_error(capsys, "invalid choice: 'nosuch'")


def test_import_options_and_target(folders, capsys, tmp_path):
    import pandas as pd
    from probcal.dataset import load
    ds = load(folders / "D")
    wide = ds.poses[ds.arm.joint_names + ["x", "y", "z"]].rename(
        columns={"x": "x1", "y": "y1", "z": "z1"})
    wide.to_csv(tmp_path / "w.csv", index=False)
    base = ["import", "wide", str(tmp_path / "w.csv"), "--arm", str(folders / "D" / "arm.yaml")]
    assert main(base + ["--out", str(tmp_path / "ok")]) == 0
    capsys.readouterr()
    for extra, phrases in ((["--position-sigma", "-1"], ["--position-sigma must be positive"]),
                           (["--position-sigma", "0"], ["--position-sigma must be positive"]),
                           (["--joint-sigma", "1mm"], ["--joint-sigma: '1mm' is not an angle"]),
                           (["--tracker", " "], ["--tracker must be a name"]),
                           (["--markers", "p1=x1,y1,z1", "--marker-prefix", "q"],
                            ["--marker-prefix"])):
        assert main(base + ["--out", str(tmp_path / "bad")] + extra) == 2
        one_line_error(capsys, *phrases)
        assert not (tmp_path / "bad").exists()
    before = snapshot(folders / "R")
    assert main(base + ["--out", str(folders / "R")]) == 2
    one_line_error(capsys, "is a calibration result")
    assert snapshot(folders / "R") == before
    assert np.isfinite(pd.read_csv(tmp_path / "ok" / "poses.csv")["x"]).all()


def test_too_few_poses_say_what_is_wrong(tmp_path, capsys):
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "1",
                 "--out", str(tmp_path / "one")]) == 0
    assert main(["calibrate", str(tmp_path / "one"), "--out", str(tmp_path / "r")]) == 2
    err = one_line_error(capsys, str(tmp_path / "one" / "poses.csv"), "in 1 row",
                         "at least 3 poses")
    assert "mistyped" not in err
    d = tmp_path / "typo"
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "8",
                 "--out", str(d)]) == 0
    table = pd.read_csv(d / "poses.csv")
    table.loc[3, "tracker"] = "trakcer"
    table.to_csv(d / "poses.csv", index=False)
    assert main(["calibrate", str(d), "--out", str(tmp_path / "rt")]) == 2
    one_line_error(capsys, str(d / "poses.csv"), "tracker 'trakcer' sees marker",
                   "a mistyped name?")
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "3",
                 "--out", str(tmp_path / "three")]) == 0
    assert main(["calibrate", str(tmp_path / "three"), "--out", str(tmp_path / "r3")]) == 0
    assert "not testable: no degrees of freedom left" in capsys.readouterr().out
    shutil.rmtree(tmp_path / "r3")


def test_single_file_outputs_do_not_overwrite_a_folders_files(folders, capsys, tmp_path):
    D, R = folders / "D", folders / "R"
    before = snapshot(R)
    (tmp_path / "afile").write_text("x")
    for argv, phrases in (
            (["evaluate", str(R), str(D), "--out", str(R / "parameters.csv")],
             ["would overwrite the parameters.csv of the probcal result folder"]),
            (["evaluate", str(R), str(D), "--out", str(tmp_path / "afile" / "e.csv")],
             ["is a file"]),
            (["evaluate", str(R), str(D), "--out", str(tmp_path)], ["--out is a directory"]),
            (["report", str(R), "--out", str(R / "arm.yaml")], ["would overwrite the arm.yaml"]),
            (["report", str(R), "--out", str(tmp_path / "afile" / "r.html")], ["is a file"]),
            (["report", str(R), "--out", str(tmp_path / "r.html"), "--png",
              str(tmp_path / "afile")], ["--png must be a folder"]),
            (["report", str(R), "--out", str(tmp_path / "r.html"), "--png", str(R)],
             ["--png is a dataset or result folder"]),
            (["design", "--arm", "sarcos5", "--poses", "5", "--out", str(D / "poses.csv")],
             ["would overwrite the poses.csv"])):
        assert run(argv) == 2, argv
        one_line_error(capsys, *phrases)
    assert snapshot(R) == before


def test_a_folder_holding_other_files_than_its_kinds_is_never_replaced(folders, capsys,
                                                                        tmp_path):
    """A parent folder of datasets that also holds an arm.yaml (as the real-robot walkthrough's
    tiago/ does) is not replaced by a result or a dataset, nor is a result folder where a
    report was saved; the message names the files, and nothing is deleted."""
    D = folders / "D"
    parent = tmp_path / "robot"
    shutil.copytree(D, parent / "train")
    shutil.copy(D / "arm.yaml", parent / "arm.yaml")
    before = snapshot(parent)
    for argv in (["calibrate", str(parent / "train"), "--out", str(parent)],
                 ["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--poses", "5",
                  "--out", str(parent)]):
        assert run(argv) == 2, argv
        one_line_error(capsys, f"{parent}: holds train/", "refusing to replace the folder")
    assert snapshot(parent) == before
    R2 = tmp_path / "R2"
    assert main(["calibrate", str(D), "--out", str(R2), "--quiet"]) == 0
    (R2 / "report.html").write_text("<html></html>")
    assert run(["calibrate", str(D), "--out", str(R2), "--quiet"]) == 2
    one_line_error(capsys, "holds report.html, which probcal does not write in a result")
    assert (R2 / "report.html").is_file()
    (R2 / "report.html").unlink()
    assert main(["calibrate", str(D), "--out", str(R2), "--quiet"]) == 0   # its own files only


def test_from_urdf_does_not_overwrite_a_dataset_or_results_files(folders, capsys):
    from pathlib import Path
    urdf = Path(__file__).parents[1] / "datasets" / "tiago" / "tiago.urdf"
    D, R = folders / "D", folders / "R"
    before_d, before_r = snapshot(D), snapshot(R)
    base = ["model", "from-urdf", str(urdf), "--base", "base_footprint", "--tip",
            "wrist_ft_tool_link"]
    assert run(base + ["--out", str(R / "arm.yaml")]) == 2
    one_line_error(capsys, "--out would overwrite the arm.yaml of the probcal result folder")
    assert run(base + ["--out", str(folders / "new.yaml"), "--frames-out",
                       str(D / "frames.yaml")]) == 2
    one_line_error(capsys, "--frames-out would overwrite the frames.yaml of the probcal "
                           "dataset folder")
    assert snapshot(D) == before_d and snapshot(R) == before_r


def test_no_output_overwrites_a_deflection_result_or_a_datasets_truth(tmp_path, capsys):
    """Every single-file output refuses the files only some folders hold: a result's
    deflection.yaml and prediction_covariance.csv (even where the result has none yet),
    a simulated dataset's truth/ files."""
    from pathlib import Path
    urdf = Path(__file__).parents[1] / "datasets" / "tiago" / "tiago.urdf"
    D, R = tmp_path / "D", tmp_path / "R"
    assert main(["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--seed", "1",
                 "--markers", "3", "--poses", "30", "--out", str(D), "--tool-deflection",
                 "j2=0.02,0.002"]) == 0
    assert main(["calibrate", str(D), "--out", str(R), "--deflection", "j2", "--quiet"]) == 0
    capsys.readouterr()
    before_d, before_r = snapshot(D), snapshot(R)
    urdf_args = ["--urdf", str(urdf), "--base", "base_footprint", "--tip",
                 "wrist_ft_tool_link"]
    for target, what in ((R / "deflection.yaml", "deflection.yaml of the probcal result"),
                         (R / "prediction_covariance.csv", "prediction_covariance.csv"),
                         (D / "truth" / "arm.yaml", "truth/arm.yaml of the probcal dataset "
                                                    f"folder {D}"),
                         (D / "truth" / "deflection.yaml", "truth/deflection.yaml")):
        for argv in (["report", str(R), "--out", str(target), "--quiet"],
                     ["evaluate", str(R), str(D), "--out", str(target)],
                     ["design", "--arm", "sarcos5", "--poses", "5", "--out", str(target)],
                     ["model", "from-urdf", *urdf_args[1:], "--out", str(target)],
                     ["model", "to-urdf", str(R), *urdf_args, "--out", str(target)]):
            assert run(argv) == 2, argv
            one_line_error(capsys, f"would overwrite the {what}")
    assert snapshot(D) == before_d and snapshot(R) == before_r


def test_plots_are_checked_before_the_work(folders, capsys, tmp_path):
    D, R = folders / "D", folders / "R"
    (tmp_path / "afile").write_text("x")
    mc = ["batch", "simulate", "--arm", "sarcos5", "--methods", "open-loop", "--seeds", "0:2",
          "--poses", "20", "--workers", "0", "--quiet", "--out", str(tmp_path / "MC")]
    for argv, phrases in (
            (mc + ["--plot", str(tmp_path / "MC" / "summary.csv")], ["ending in .png"]),
            (mc + ["--plot", str(tmp_path / "afile" / "x.png")], ["is a file, not a folder"]),
            (["evaluate", str(R), str(D), "--out", str(tmp_path / "e.png"), "--plot",
              str(tmp_path / "e.png")], ["--plot and --out are the same file"]),
            (["evaluate", str(R), str(D), "--plot", str(tmp_path / "e.txt")],
             ["ending in .png"])):
        assert run(argv) == 2, argv
        one_line_error(capsys, *phrases)
    assert not (tmp_path / "MC").exists()                 # no seed ran
    assert run(mc + ["--plot", str(tmp_path / "new" / "mc.png")]) == 0
    assert (tmp_path / "new" / "mc.png").stat().st_size > 0   # its folder made


@pytest.mark.parametrize("argv, phrases", [
    (["simulate", "--arm", "sarcos5", "--methods", "open-loop", "--jmm-repeats", "3"],
     ["--jmm-repeats: JMM options, but --methods has no jmm"]),
    (["simulate", "--arm", "puma560", "--methods", "jmm", "--preload", "5"],
     ["--preload", "puma560 has 6"]),
    (["simulate", "--arm", "sarcos5", "--methods", "cpa", "--poses", "9"],
     ["--poses: the open-loop poses"]),
    (["simulate", "--arm", "sarcos5", "--methods", "jmm", "--cpa-points", "9"],
     ["--cpa-points: a CPA option"]),
])
def test_options_without_effect_are_refused(tmp_path, capsys, argv, phrases):
    assert run(argv + ["--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys, *phrases)
    assert not (tmp_path / "x").exists()


def test_no_wrench_span_without_a_five_joint_jmm_is_refused(folders, capsys, tmp_path):
    D = folders / "D"                                     # sarcos5, open loop only
    assert run(["calibrate", str(D), "--out", str(tmp_path / "R"), "--no-wrench-span"]) == 2
    one_line_error(capsys, "--no-wrench-span has no effect here", "open-loop, 5 joints")
    assert not (tmp_path / "R").exists()


def test_prior_with_a_rung_that_ignores_it(folders, capsys):
    assert run(["calibrate", str(folders / "D"), "--out", str(folders / "Rp"), "--model",
                "offsets", "--prior", "1,0.5"]) == 2
    one_line_error(capsys, "--prior has no effect with --model offsets")


@pytest.mark.parametrize("extra", [[], ["--model", "flange"],
                                   ["--model", "auto", "--validation", "VAL"]])
def test_folds_without_cross_validation_is_refused(folders, capsys, extra):
    extra = [str(folders / "D") if e == "VAL" else e for e in extra]
    assert run(["calibrate", str(folders / "D"), "--out", str(folders / "Rf"), "--folds", "3"]
               + extra) == 2
    one_line_error(capsys, "--folds has no effect here")
    assert not (folders / "Rf").exists()


@pytest.mark.parametrize("value, phrase", [("SELF", "names the dataset itself"),
                                           ("", "--validation is empty")])
def test_validation_must_be_other_poses(folders, capsys, value, phrase):
    """Scoring the choices on the poses fitted would always prefer the largest model;
    an empty --validation is not the current folder."""
    value = str(folders / "." / "D") if value == "SELF" else value
    for argv in (["calibrate", str(folders / "D"), "--out", str(folders / "Rv")],
                 ["batch", "calibrate", str(folders / "D"), "--out", str(folders / "Bv")]):
        assert run(argv + ["--model", "auto", "--validation", value]) == 2, argv
        one_line_error(capsys, phrase)
    assert not (folders / "Rv").exists() and not (folders / "Bv" / "summary.csv").exists()


def test_a_result_given_as_the_dataset_says_so(folders, capsys):
    assert run(["calibrate", str(folders / "R"), "--out", str(folders / "Rr")]) == 2
    one_line_error(capsys, "is a calibration result, not a dataset")
    assert not (folders / "Rr").exists()


def test_evaluate_with_the_arguments_swapped_says_so(folders, capsys):
    assert run(["evaluate", str(folders / "D"), str(folders / "R")]) == 2
    one_line_error(capsys, "the order is probcal evaluate RESULT DATASET")


def test_output_files_through_links_and_never_over_pipes_or_long_names(tmp_path, capsys):
    """An atomic write renames a temporary file over the target: through a symbolic link
    it must replace the link's target (the link stays), and a named pipe or a name too
    long for the file system is one line, not a replaced pipe or a traceback."""
    import os
    target, link = tmp_path / "target.csv", tmp_path / "link.csv"
    target.write_text("old\n")
    link.symlink_to(target.name)
    base = ["design", "--arm", "sarcos5", "--poses", "10", "--candidates", "200", "--out"]
    assert main(base + [str(link)]) == 0
    assert link.is_symlink() and target.read_text().startswith("pose,")
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    assert main(base + [str(fifo)]) == 2
    assert "not a regular file" in capsys.readouterr().err
    assert fifo.is_fifo()
    assert main(base + [str(tmp_path / ("x" * 300 + ".csv"))]) == 2
    err = capsys.readouterr().err
    assert "too long" in err and "Traceback" not in err


def test_negative_number_lists_as_option_values(tmp_path, capsys):
    """argparse reads '-0.05,0,0.1' as an option; --marker -0.05,0,0.1 must still work, and
    --seeds -1:3 reach the seeds check."""
    assert main(["design", "--arm", "sarcos5", "--poses", "10", "--candidates", "200",
                 "--marker", "-0.05,0,0.1", "--out", str(tmp_path / "o.csv")]) == 0
    assert main(["batch", "simulate", "--arm", "sarcos5", "--seeds", "-1:3", "--out",
                 str(tmp_path / "mc")]) == 2
    assert "seeds must be >= 0" in capsys.readouterr().err


def test_design_says_when_arm_yaml_gives_no_joint_limits(tmp_path, capsys):
    (tmp_path / "arm.yaml").write_text(
        "name: r3\nunits: {length: m, angle: deg}\njoints:\n"
        "  - {name: j1, type: revolute, a: 0.3, d: 0.1, alpha: 90, theta_offset: 0}\n"
        "  - {name: j2, type: revolute, a: 0.3, d: 0.0, alpha: 0, theta_offset: 0, "
        "limits: [-90, 90]}\n"
        "  - {name: j3, type: revolute, a: 0.2, d: 0.05, alpha: -90, theta_offset: 0}\n")
    assert main(["design", "--arm", str(tmp_path / "arm.yaml"), "--poses", "12",
                 "--candidates", "300", "--out", str(tmp_path / "o.csv")]) == 0
    out = capsys.readouterr().out
    assert "no limits for j1, j3" in out


def test_a_command_first_loads_its_parser_alone_anything_else_all(capsys):
    """`probcal calibrate ...` builds calibrate's parser only (start-up); an option before
    the command (`probcal -h calibrate`) still gets the top-level help listing every
    command, and an unknown command the full list of choices."""
    from probcal.cli import COMMANDS, build_parser, main
    only = build_parser("calibrate")
    sub = next(a for a in only._actions if a.dest == "command")
    assert list(sub.choices) == ["calibrate"]
    with pytest.raises(SystemExit):
        main(["-h", "calibrate"])
    out = capsys.readouterr().out
    assert all(c in out for c in COMMANDS)
    with pytest.raises(SystemExit):
        main(["nosuch"])
    err = capsys.readouterr().err
    assert "invalid choice: 'nosuch'" in err and all(f"'{c}'" in err for c in COMMANDS)


def test_sensor_frames_the_poses_cannot_determine_are_named_in_one_line(tmp_path, capsys):
    """j1 never moves and the others turn the last link only about parallel axes (Hayati
    j2 beside j3, then a slide): shifting the tracker along that direction and the marker
    back changes no pose. LM could not leave its start ('could not improve on the initial
    values; check the nominal model, units', which misled); now one line names the frames."""
    from probcal.dataset import write
    from probcal.model.arm import Arm, Joint
    from probcal.simulate import simulate
    arm = Arm("slide4", (Joint("j1", a=0.05, d=0.3, alpha=np.pi / 2, limits=(-2.5, 2.5)),
                         Joint("j2", a=0.4, alpha=0.0, beta=0.0, limits=(-2.0, 2.0)),
                         Joint("j3", a=0.3, d=0.02, alpha=np.pi / 2, limits=(-2.0, 2.0)),
                         Joint("sl", type="prismatic", d=0.1, limits=(0.0, 0.25))))
    rng = np.random.default_rng(3)
    q = np.column_stack([np.zeros(40), rng.uniform(-1.5, 1.5, (40, 2)),
                         rng.uniform(0.0, 0.25, 40)])
    write(simulate(arm, ["open-loop"], "ideal", 3, configurations=q), tmp_path / "D")
    assert run(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "R")]) == 2
    one_line_error(capsys, "do not determine the sensor frames", "marker.m1",
                   "did a joint never move?")
    assert not (tmp_path / "R").exists()
    q[:, 0] = rng.uniform(-1.5, 1.5, 40)            # j1 moving: the frames are determined
    write(simulate(arm, ["open-loop"], "ideal", 3, configurations=q), tmp_path / "D2")
    assert run(["calibrate", str(tmp_path / "D2"), "--out", str(tmp_path / "R2"),
                "--quiet"]) == 0


def test_mistakes_found_by_an_audit_of_bad_input_are_one_line(folders, tmp_path, capsys):
    """Each said something misleading, or nothing: a dataset whose arm.yaml says m for mm
    numbers evaluated (RMSE 7.7e5 mm), ';'-separated poses.csv ('missing columns'), a tracker
    named 'nan' (accepted, then refused by calibrate), all poses at one configuration
    ('another length unit?'), joint readings in rad in a deg dataset ('check the nominal
    model'), --folds 1 after a progress line, simulate's field names for its options, a
    100 m design marker."""
    D, R = folders / "D", folders / "R"
    wrong = tmp_path / "wrong_unit"
    shutil.copytree(D, wrong)
    shutil.rmtree(wrong / "truth")
    text = (wrong / "arm.yaml").read_text()
    assert "length: m" in text
    (wrong / "arm.yaml").write_text(text.replace("length: m", "length: mm"))
    assert run(["evaluate", str(R), str(wrong)]) == 2
    one_line_error(capsys, "arm.yaml", "times as long", "another length unit")
    semi = tmp_path / "semi"
    shutil.copytree(D, semi)
    (semi / "poses.csv").write_text((semi / "poses.csv").read_text().replace(",", ";"))
    assert run(["calibrate", str(semi), "--out", str(tmp_path / "r1")]) == 2
    one_line_error(capsys, "poses.csv", "seems separated by ';'")
    from probcal.dataset import load, write
    ds = load(D)
    still = ds.poses.copy()
    names = ds.arm.joint_names
    still[names] = still[names].iloc[0].to_numpy()
    xyz = still[["x", "y", "z"]]
    still[["x", "y", "z"]] = xyz.iloc[0].to_numpy() + np.random.default_rng(1).normal(
        0.0, 1e-4, xyz.shape)                    # one configuration, measured 30 times
    write(replace(ds, poses=still), tmp_path / "still")
    assert run(["calibrate", str(tmp_path / "still"), "--out", str(tmp_path / "r2")]) == 2
    one_line_error(capsys, "poses.csv", "the arm barely moved", "nothing to calibrate from")
    rad = tmp_path / "rad"
    write(replace(ds, arm=ds.arm.with_units(Units("m", "deg"))), rad)
    poses = pd.read_csv(rad / "poses.csv")
    poses[names] = np.radians(poses[names])                  # rad numbers in a deg file
    poses.to_csv(rad / "poses.csv", index=False)
    assert run(["calibrate", str(rad), "--out", str(tmp_path / "r3")]) == 2
    one_line_error(capsys, "readings in rad in a deg dataset?")
    assert run(["calibrate", str(D), "--out", str(tmp_path / "r4"), "--model", "auto",
                "--folds", "1"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "--folds must be between 2" in captured.err
    assert run(["simulate", "--arm", "sarcos5", "--methods", "cpa", "--cpa-points", "2",
                "--out", str(tmp_path / "s")]) == 2
    one_line_error(capsys, "--cpa-points must be at least 3")
    assert run(["design", "--arm", "sarcos5", "--poses", "10", "--marker", "100,50,0",
                "--out", str(tmp_path / "c.csv")]) == 2
    one_line_error(capsys, "--marker 100,50,0", "a wrong length unit?")


def test_a_prismatic_joint_without_its_sigma_gets_a_note(tmp_path, capsys):
    """FORMAT.md's sensors.yaml has one joints.sigma; probcal reads it as the revolute
    joints' (an angle) and gave a prismatic joint the default 0.001 mm without a word
    (an outside FORMAT.md audit). calibrate now says so; with prismatic_sigma it does not."""
    from probcal.dataset import load, write
    from probcal.model.arm import Arm, Joint
    from probcal.simulate import simulate
    arm = Arm("rpr", (Joint("j1", a=0.3, alpha=np.pi / 2, limits=(-2.0, 2.0)),
                      Joint("j2", type="prismatic", d=0.1, alpha=-np.pi / 2, limits=(0.0, 0.3)),
                      Joint("j3", a=0.2, limits=(-2.0, 2.0))))
    write(simulate(arm, ["open-loop"], "ideal", 1, poses=40), tmp_path / "D")
    text = (tmp_path / "D" / "sensors.yaml").read_text()
    assert "prismatic_sigma" in text
    run(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "R1")])
    assert "prismatic_sigma" not in capsys.readouterr().err
    sensors = load(tmp_path / "D").sensors.to_dict(arm.units)
    del sensors["joints"]["prismatic_sigma"]
    import yaml
    (tmp_path / "D" / "sensors.yaml").write_text(yaml.safe_dump(sensors))
    run(["calibrate", str(tmp_path / "D"), "--out", str(tmp_path / "R2")])
    err = capsys.readouterr().err
    assert "no joints.prismatic_sigma: j2 reads with the default" in err
