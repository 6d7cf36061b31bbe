"""Reading a calibration result folder (probcal.results.load_result): a corrupt file is a
one-line error naming it (exit 2 from `probcal evaluate` and `probcal report`), never a
traceback or a silently wrong number; files a command can do without may be left out."""
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml

from probcal.arms import builtin_arm
from probcal.calibration import calibrate
from probcal.cli import main
from probcal.dataset import write
from probcal.errors import DatasetError
from probcal.results import load_result, write_result
from probcal.simulate import simulate


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A small sarcos5 open-loop + CPA dataset and its result folder, built once."""
    root = tmp_path_factory.mktemp("results_loading")
    ds = simulate(builtin_arm("sarcos5"), ["open-loop", "cpa"], "ideal", 3, poses=30,
                  cpa_points=8)
    write(ds, root / "sim")
    write_result(calibrate(ds), root / "res")
    return root


@pytest.fixture
def result(built, tmp_path):
    """A fresh copy of the good result folder, to corrupt."""
    return shutil.copytree(built / "res", tmp_path / "res")


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def evaluate(capsys, built, res):
    return run(capsys, "evaluate", res, built / "sim")


def report(capsys, built, res, *extra):
    return run(capsys, "report", res, "--out", res.parent / "r.html", "--quiet", *extra)


def assert_one_line_error(rc, err, file, *fragments):
    assert rc == 2, err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("probcal: error: ") and str(file) in lines[0], err
    for f in fragments:
        assert f in lines[0], err


# --- corruptions ------------------------------------------------------------------------
def edit_csv(file, edit, index_col=None):
    """Rewrite a CSV file through ``edit`` (a DataFrame of text -> the one to write, or
    None when it edited in place)."""
    df = pd.read_csv(file, index_col=index_col, dtype=str, keep_default_na=False)
    new = edit(df)
    (df if new is None else new).to_csv(file, index=index_col is not None)


def set_cell(column, value, row=3, index_col=None):
    def edit(df):
        df.loc[df.index[row], df.columns[column] if isinstance(column, int) else column] = value
    return lambda f: edit_csv(f, edit, index_col)


def keep_lines(n):
    def go(f):
        f.write_text("\n".join(f.read_text().splitlines()[:n]) + "\n")
    return go


def text(t):
    return lambda f: f.write_text(t)


def fit_key(key, value):
    def go(f):
        fit = yaml.safe_load(f.read_text())
        fit[key] = value
        f.write_text(yaml.safe_dump(fit))
    return go


def negative_diagonal(f):
    def edit(df):
        df.iloc[2, 2] = str(-abs(float(df.iloc[2, 2])))
    edit_csv(f, edit, 0)


def rename_first(f):
    def edit(df):
        name = df.index[0]
        return df.rename(index={name: "j9.a"}, columns={name: "j9.a"})
    edit_csv(f, edit, 0)


def drop_last(f):
    edit_csv(f, lambda df: df.drop(index=df.index[-1], columns=df.columns[-1]), 0)


def drop_column(name):
    return lambda f: edit_csv(f, lambda df: df.drop(columns=name))


CASES = {                   # id: (file, corruption, fragments of the message)
    "fit-chi2-text": ("fit.yaml", fit_key("chi2", "abc"), ["chi2", "'abc'"]),
    "fit-list": ("fit.yaml", text("- 1\n"), ["must be a mapping"]),
    "fit-empty": ("fit.yaml", text(""), ["empty"]),
    "fit-dof-fraction": ("fit.yaml", fit_key("dof", 2.5), ["dof"]),
    "fit-methods-string": ("fit.yaml", fit_key("methods", "open-loop"), ["methods"]),
    "fit-per-method-text": ("fit.yaml", fit_key("chi2_measurements_after", {"cpa": "x"}),
                            ["chi2_measurements_after.cpa"]),
    "fit-p-value-above-one": ("fit.yaml", fit_key("p_value", 2.0), ["p_value"]),
    "cov-empty": ("covariance.csv", text(""), ["empty"]),
    "cov-first-5-lines": ("covariance.csv", keep_lines(5), ["not square"]),
    "cov-text-cell": ("covariance.csv", set_cell(3, "abc", index_col=0), ["'abc'"]),
    "cov-nan-cell": ("covariance.csv", set_cell(3, "nan", index_col=0), ["NaN"]),
    "cov-empty-cell": ("covariance.csv", set_cell(3, "", index_col=0), ["empty"]),
    "cov-negative-diagonal": ("covariance.csv", negative_diagonal, ["negative"]),
    "cov-unknown-name": ("covariance.csv", rename_first, ["j9.a", "parameters.csv"]),
    "cov-lacks-a-parameter": ("covariance.csv", drop_last, ["has no row", "parameters.csv"]),
    "res-empty": ("residuals.csv", text(""), ["empty"]),
    "res-header-only": ("residuals.csv", keep_lines(1), ["no data rows"]),
    "res-nan-whitened": ("residuals.csv", set_cell("whitened", "nan"), ["whitened", "NaN"]),
    "res-empty-whitened": ("residuals.csv", set_cell("whitened", ""), ["whitened", "empty"]),
    "res-text-whitened": ("residuals.csv", set_cell("whitened", "abc"), ["whitened", "'abc'"]),
    "res-missing-column": ("residuals.csv", drop_column("kind"), ["missing column kind"]),
    "res-ragged-row": ("residuals.csv", lambda f: f.write_text(f.read_text() + "a,b,c,1,0,1,9\n"),
                       ["malformed CSV"]),
    "par-empty": ("parameters.csv", text(""), ["empty"]),
    "par-missing-std": ("parameters.csv", drop_column("std"), ["missing column std"]),
    "par-text-estimate": ("parameters.csv", set_cell("estimate", "abc", row=8),
                          ["estimate", "'abc'"]),
    "par-identifiable-without-std": ("parameters.csv", set_cell("std", "", row=8),
                                     ["std", "empty"]),
    "par-bad-identifiable": ("parameters.csv", set_cell("identifiable", "maybe"),
                             ["identifiable", "'maybe'"]),
    "par-unknown-name": ("parameters.csv", set_cell("name", "j9.d", row=8), ["'j9.d'"]),
    "par-repeated-name": ("parameters.csv", set_cell("name", "j3.d", row=8), ["j3.d"]),
    "par-estimate-not-arm-yaml": ("parameters.csv", set_cell("estimate", "0.123", row=8),
                                  ["estimate 0.123", "arm.yaml holds", "not of one result"]),
    "par-std-not-covariance": ("parameters.csv", set_cell("std", "5.0", row=8),
                               ["std 5", "covariance.csv's variance", "not of one result"]),
    "fit-units-not-arm-yaml": ("fit.yaml", fit_key("units", {"length": "mm", "angle": "rad"}),
                               ["units mm/rad differ from arm.yaml's"]),
    "arm-units-switched": ("fit.yaml", lambda f: (f.parent / "arm.yaml").write_text(
        (f.parent / "arm.yaml").read_text().replace("length: m", "length: mm")),
                           ["differ from arm.yaml's mm/"]),
    "fit-range-of-no-joint": ("fit.yaml", fit_key("joint_ranges", {"j9": [0, 1]}),
                              ["joint_ranges names 'j9'"]),
    "fit-range-reversed": ("fit.yaml", fit_key("joint_ranges", {"j1": [80, -80]}),
                           ["min <= max"]),
    "fit-ranges-text": ("fit.yaml", fit_key("joint_ranges", "wide"), ["joint_ranges must map"]),
    "arm-list": ("arm.yaml", text("- 1\n"), ["must be a mapping"]),
    "frames-empty": ("frames.yaml", text(""), ["empty"]),
    "frames-lacks-the-tracker": ("frames.yaml", fit_key("trackers", {}), ["tracker"]),
}


@pytest.mark.parametrize("command", ["evaluate", "report"])
@pytest.mark.parametrize("case", list(CASES))
def test_corrupt_file_is_a_one_line_error_naming_it(built, result, capsys, case, command):
    name, corrupt, fragments = CASES[case]
    corrupt(result / name)
    rc, _, err = (evaluate if command == "evaluate" else report)(capsys, built, result)
    assert_one_line_error(rc, err, result / name, *fragments)


def test_evaluate_without_frames_yaml_says_it_is_missing(built, result, capsys):
    (result / "frames.yaml").unlink()
    rc, _, err = evaluate(capsys, built, result)
    assert_one_line_error(rc, err, result / "frames.yaml", "missing from the result folder")
    assert "poses.csv" not in err


def test_report_with_the_dataset_needs_frames_yaml(built, result, capsys):
    (result / "frames.yaml").unlink()
    rc, _, err = report(capsys, built, result, "--dataset", built / "sim")
    assert_one_line_error(rc, err, result / "frames.yaml", "missing")


def test_report_with_the_dataset_names_a_tracker_frames_yaml_lacks(built, result, capsys):
    (result / "frames.yaml").write_text(
        (result / "frames.yaml").read_text().replace("tracker:", "other:", 1))
    pars = pd.read_csv(result / "parameters.csv")
    pars = pars[~pars["name"].str.startswith("tracker.")]
    pars.to_csv(result / "parameters.csv", index=False)
    cov = pd.read_csv(result / "covariance.csv", index_col=0)
    keep = [n for n in cov.index if not n.startswith("tracker.")]
    cov.loc[keep, keep].to_csv(result / "covariance.csv")
    rc, _, err = report(capsys, built, result, "--dataset", built / "sim")
    assert_one_line_error(rc, err, result / "frames.yaml", "tracker", "poses.csv")


# --- what may be left out ---------------------------------------------------------------
@pytest.mark.parametrize("name", ["residuals.csv", "covariance.csv", "fit.yaml", "frames.yaml"])
def test_report_without_the_dataset_works_without_optional_files(built, result, capsys, name):
    (result / name).unlink()
    rc, _, err = report(capsys, built, result)
    assert rc == 0, err
    assert (result.parent / "r.html").stat().st_size > 0


@pytest.mark.parametrize("name", ["residuals.csv", "covariance.csv", "fit.yaml"])
def test_evaluate_works_without_optional_files(built, result, capsys, name):
    (result / name).unlink()
    rc, out, err = evaluate(capsys, built, result)
    assert rc == 0, err
    if name != "residuals.csv":
        assert "no predicted uncertainty" in out


@pytest.mark.parametrize("name", ["arm.yaml", "parameters.csv"])
def test_required_file_missing(built, result, capsys, name):
    (result / name).unlink()
    rc, _, err = evaluate(capsys, built, result)
    assert_one_line_error(rc, err, result / name, "missing")


# --- the good folder --------------------------------------------------------------------
def test_good_result_loads_with_types_and_consistent_names(built):
    r = load_result(built / "res")
    p, cov, res = r["parameters"], r["covariance"], r["residuals"]
    assert list(p.columns) == ["name", "nominal", "estimate", "std", "identifiable"]
    assert p["identifiable"].dtype == bool
    assert all(np.issubdtype(p[c].dtype, np.floating) for c in ("nominal", "estimate", "std"))
    assert list(cov.index) == list(cov.columns) == p.loc[p["identifiable"], "name"].tolist()
    assert np.issubdtype(cov.to_numpy().dtype, np.floating)
    assert np.allclose(np.sqrt(np.diag(cov)), p.loc[p["identifiable"], "std"], rtol=1e-9)
    assert list(res.columns) == ["method", "batch", "kind", "measurement", "component",
                                 "whitened"]
    assert res["component"].dtype == np.int64 and np.isfinite(res["whitened"]).all()
    assert isinstance(r["fit"], dict) and r["frames"].trackers


def test_good_result_evaluates_and_reports(built, capsys, tmp_path):
    rc, out, err = evaluate(capsys, built, built / "res")
    assert rc == 0 and "within 1 / 2 / 3 sigma" in out, err
    rc, _, err = run(capsys, "report", built / "res", "--dataset", built / "sim", "--out",
                     tmp_path / "r.html", "--quiet")
    assert rc == 0, err


def test_load_result_without_frames_when_not_required(built, result):
    (result / "frames.yaml").unlink()
    with pytest.raises(DatasetError, match="frames.yaml"):
        load_result(result)
    assert not load_result(result, frames_required=False)["frames"].trackers
