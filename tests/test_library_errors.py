"""Natural mistakes of a Python caller get a one-line ProbcalError naming what is wrong,
or are understood (a folder path for a loaded dataset, a comma-separated methods string),
never a traceback from deep inside numpy, pandas or the package."""
from dataclasses import replace

import matplotlib
import numpy as np
import pytest

from probcal import selection

from probcal.arms import builtin_arm
from probcal.batch import batch_calibrate, batch_simulate
from probcal.calibration import calibrate
from probcal.analysis import prediction
from probcal.analysis.comparison import compare_results
from probcal.dataset import load, write
from probcal.design import candidate_configurations, write_configurations
from probcal.errors import ProbcalError
from probcal.evaluation import evaluate
from probcal.online import run_online
from probcal.results import write_result
from probcal.simulate import simulate


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("library")
    ds = simulate(builtin_arm("sarcos5"), ["open-loop", "cpa"], "ideal", 1, poses=20)
    write(ds, root / "D")
    write_result(calibrate(ds), root / "R")
    return root, ds


def test_paths_and_strings_are_understood(folders):
    root, ds = folders
    assert calibrate(str(root / "D"), "open-loop,cpa").methods == ["open-loop", "cpa"]
    assert calibrate(root / "D", ["cpa"]).methods == ["cpa"]
    ev = evaluate(root / "R", str(root / "D"))            # both as paths, as on the CLI
    assert ev.summary["all"]["n_position"] == len(ds.poses)
    assert simulate("sarcos5", "open-loop", poses=5).arm.name == "sarcos5"


@pytest.mark.parametrize("call, phrase", [
    (lambda ds, root: calibrate(ds, []), "no method asked for"),
    (lambda ds, root: calibrate(ds, robust="cauchyy"), "unknown robust kernel 'cauchyy'"),
    (lambda ds, root: calibrate(ds, robust="huber", robust_k="2"), "robust_k must be"),
    (lambda ds, root: calibrate(42), "expected a Dataset or a dataset folder path"),
    (lambda ds, root: evaluate(root / "R", ds, uncertainty="sigma"), "uncertainty must be"),
    (lambda ds, root: evaluate(object(), ds), "give its path"),
    (lambda ds, root: simulate("sarcos5", seed=-1), "seed must be an integer >= 0"),
    (lambda ds, root: simulate("sarcos5", poses=10.0), "poses must be an integer"),
    (lambda ds, root: simulate("sarcos5", units="mm,deg"), "units must be a probcal.units"),
    (lambda ds, root: simulate("sarcos5", sigmas={"joint": {"sigma": 0}}),
     "unknown sigmas section 'joint'"),
    (lambda ds, root: simulate("sarcos5", sigmas={"joints": {"sigam": 0}}),
     "unknown sigmas['joints'] key 'sigam'"),
    (lambda ds, root: batch_simulate(builtin_arm("sarcos5"), ["open-loop"], root / "M1",
                                     seeds=3), "seeds must be a list or range"),
    (lambda ds, root: batch_simulate(builtin_arm("sarcos5"), ["open-loop"], root / "M2",
                                     seeds=[0], calibrate_options={"robust": "x"}),
     "unknown robust kernel 'x'"),
    (lambda ds, root: batch_calibrate([root / "D"], root / "B1", robust="x"),
     "unknown robust kernel 'x'"),
    # an in-memory dataset is checked as a loaded one is (twelfth session's audit)
    (lambda ds, root: calibrate(replace(ds, poses=ds.poses.assign(x=np.nan))),
     "the poses table in memory): x is 'nan' at row 0"),
    (lambda ds, root: calibrate(replace(ds, poses=ds.poses.drop(columns="j3"))),
     "missing columns j3"),
    (lambda ds, root: calibrate(replace(ds, poses=ds.poses.iloc[:0])), "has no rows"),
    (lambda ds, root: calibrate(replace(ds, sensors=None)), "sensors is NoneType"),
    (lambda ds, root: calibrate(ds, max_iterations=-1), "max_iterations must be"),
    (lambda ds, root: calibrate(ds, dh_prior_sigma=[1e-3]), "dh_prior_sigma must be"),
    (lambda ds, root: calibrate(ds, hold=[True]), "hold must be a (20,) mask"),
    (lambda ds, root: calibrate(ds, start="R"), "start must be a probcal.solve.Result"),
    (lambda ds, root: calibrate(ds, deflection="j2", gravity=[0, 0, 0]),
     "gravity must be a finite, non-zero 3-vector"),
    (lambda ds, root: write(replace(ds, poses=ds.poses.assign(y=np.inf)), root / "W"),
     "cannot write: y is not a finite number at row 0"),
    (lambda ds, root: write_configurations(root / "D" / "poses.csv", ds.arm,
                                           ds.poses[ds.arm.joint_names].to_numpy()),
     "would overwrite the poses.csv"),
    (lambda ds, root: selection.predictive_variance_factor(
        simulate("puma560", "open-loop", poses=10), calibrate(ds)), "not the result's arm"),
    (lambda ds, root: compare_results(root / "R", root / "R", seed=-1), "seed (--seed) must"),
    (lambda ds, root: prediction.predict_result(root / "R", np.zeros((2, 3))),
     "readings q must be (N, 5)"),
    (lambda ds, root: prediction.predict_result(root / "R", np.full((2, 5), np.nan)),
     "with non-finite values"),
    (lambda ds, root: candidate_configurations(ds.arm, -5, np.random.default_rng(0)),
     "count (--candidates) must be"),
    (lambda ds, root: load(None), "a dataset folder path is needed"),
    (lambda ds, root: write_result(None, root / "W"), "write_result needs a probcal.solve"),
])
def test_mistakes_are_one_line_errors(folders, call, phrase):
    root, ds = folders
    with pytest.raises(ProbcalError) as e:
        call(ds, root)
    assert phrase in str(e.value) and "\n" not in str(e.value)
    assert not any((root / f"{n}").exists() for n in ("M1", "M2", "B1", "W"))   # none written


def test_paths_are_datasets_to_selection_and_online_and_one_name_is_one_joint(folders):
    root, ds = folders
    sel = selection.select_model(str(root / "D"), ["open-loop"], folds=3,
                                 rungs=("frames", "offsets"))
    assert sel.chosen.rung in ("frames", "offsets")
    est = run_online(root / "D", "ekf", chunk=10, warmup=10)
    assert est.estimate()[0] is not None
    one = calibrate(ds, "open-loop", deflection="j2")       # a name, not its letters
    assert one.deflection.names(ds.arm) == ["deflection.j2.compliance",
                                            "deflection.j2.backlash"]


def test_one_dataset_folder_as_a_string_is_one_dataset(folders, tmp_path):
    root, ds = folders
    rep = batch_calibrate(str(root / "D"), tmp_path / "B", workers=0, progress=False,
                          methods="open-loop")
    assert (rep.total, rep.ok) == (1, 1)


def test_plots_leave_the_callers_matplotlib_backend_alone(folders, tmp_path):
    root, ds = folders
    before = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        evaluate(root / "R", ds).plot(tmp_path / "ev.png")
        assert matplotlib.get_backend() == "svg"
        assert (tmp_path / "ev.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        matplotlib.use(before)
