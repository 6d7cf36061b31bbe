"""Natural mistakes of a Python caller get a one-line ProbcalError naming what is wrong,
or are understood (a folder path for a loaded dataset, a comma-separated methods string),
never a traceback from deep inside numpy, pandas or the package."""
import matplotlib
import pytest

from probcal.arms import builtin_arm
from probcal.batch import batch_calibrate, batch_simulate
from probcal.calibration import calibrate
from probcal.dataset import write
from probcal.errors import ProbcalError
from probcal.evaluation import evaluate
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
])
def test_mistakes_are_one_line_errors(folders, call, phrase):
    root, ds = folders
    with pytest.raises(ProbcalError) as e:
        call(ds, root)
    assert phrase in str(e.value) and "\n" not in str(e.value)
    assert not any((root / f"{n}").exists() for n in ("M1", "M2", "B1"))   # nothing written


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
