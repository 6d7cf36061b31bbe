"""probcal.batch: batch calibrate / simulate, resuming after a kill, Dask, the CLI."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from probcal.arms import builtin_arm
from probcal.batch import (CALIBRATE_COLUMNS, SUMMARY, SummaryLog, batch_calibrate,
                           batch_simulate, choice_texts, dataset_names, is_complete_result,
                           parse_seeds, read_summary, seed_folder, simulate_columns)
from probcal.cli import main
from probcal.dataset import write
from probcal.errors import ProbcalError
from probcal.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
PROBCAL = [sys.executable, "-m", "probcal.cli"]


def make_datasets(folder: Path, n: int, *, poses: int = 40, broken: bool = False) -> list[Path]:
    """``n`` small simulated open-loop datasets (sarcos5), ``ds0..``; with ``broken`` one
    more, ``bad``, whose arm.yaml is missing."""
    arm = builtin_arm("sarcos5")
    paths = []
    for k in range(n):
        p = folder / f"ds{k}"
        write(simulate(arm, ["open-loop"], "ideal", k, poses=poses), p)
        paths.append(p)
    if broken:
        p = folder / "bad"
        write(simulate(arm, ["open-loop"], "ideal", 99, poses=poses), p)
        (p / "arm.yaml").unlink()
        paths.append(p)
    return paths


def rows_of(out: Path) -> pd.DataFrame:
    return read_summary(out)


# --- the summary file -------------------------------------------------------------------
def test_summary_log_repairs_cut_line_and_duplicates(tmp_path):
    cols = ["seed", "status", "error", "x"]
    f = tmp_path / SUMMARY
    f.write_text("seed,status,error,x\n0,ok,,1.5\n1,error,boom,\n1,ok,,2.5\n2,ok\n3,ok,,0.2")
    log = SummaryLog(f, cols)
    rows = log.open()
    assert list(rows) == ["0", "1"]                      # 2: malformed, 3: cut short
    assert rows["1"]["status"] == "ok" and rows["1"]["x"] == "2.5"    # the last one wins
    assert log.dropped == 3                              # duplicate, malformed, cut line
    log.keep(rows.values())
    assert f.read_text() == "seed,status,error,x\n0,ok,,1.5\n1,ok,,2.5\n"
    log.append({"seed": 4, "status": "error", "error": 'a "quoted",\nmulti-line message',
                "x": float("nan")})
    log.close()
    again = SummaryLog(f, cols).open()
    assert again["4"]["error"] == 'a "quoted", multi-line message' and again["4"]["x"] == ""
    with pytest.raises(ProbcalError, match="not the summary of this kind"):
        SummaryLog(f, ["dataset", "status", "error", "x"]).open()


def test_parse_seeds_and_names(tmp_path):
    assert parse_seeds("0:4") == [0, 1, 2, 3]
    assert parse_seeds("2:10:3") == [2, 5, 8]
    assert parse_seeds("7") == [7] and parse_seeds("3,1,2") == [3, 1, 2]
    for bad in ("a:b", "5:5", "1,1", "-1:2", "1:2:3:4"):
        with pytest.raises(ProbcalError):
            parse_seeds(bad)
    (tmp_path / "a" / "x").mkdir(parents=True)
    (tmp_path / "b" / "x").mkdir(parents=True)
    assert list(dataset_names([tmp_path / "a" / "x"])) == ["x"]
    with pytest.raises(ProbcalError, match="same folder name 'x'"):
        dataset_names([tmp_path / "a" / "x", tmp_path / "b" / "x"])
    with pytest.raises(ProbcalError, match="given twice"):
        dataset_names([tmp_path / "a" / "x", tmp_path / "a" / "x"])


# --- batch calibrate ----------------------------------------------------------------------
def test_batch_calibrate_two_ok_one_error_in_process(tmp_path):
    data = make_datasets(tmp_path, 2, broken=True)
    out = tmp_path / "R"
    rep = batch_calibrate(data, out, workers=0, progress=False)
    assert (rep.total, rep.ran, rep.ok, rep.errors, rep.failed) == (3, 3, 2, 1, 1)
    df = rows_of(out).set_index("dataset")
    assert list(read_summary(out).columns) == CALIBRATE_COLUMNS
    assert sorted(df.index) == ["bad", "ds0", "ds1"]
    assert df.loc["bad", "status"] == "error"
    assert "arm.yaml" in df.loc["bad", "error"] and "\n" not in df.loc["bad", "error"]
    for name in ("ds0", "ds1"):
        r = df.loc[name]
        assert r.status == "ok" and r.methods == "open-loop"
        assert is_complete_result(out / name)
        assert r.dof > 0 and 0 <= r.p_value <= 1 and r.n_held > 0 and r.seconds > 0
        assert r.nees_dof > 0 and r.nees > 0 and r.psi_l > 0 and r.psi_a > 0   # truth/
    assert not (out / "bad").exists()
    # a re-run does nothing but retry the error row; the summary keeps one row each
    rep2 = batch_calibrate(data, out, workers=0, progress=False)
    assert (rep2.skipped, rep2.ran, rep2.errors) == (2, 1, 1)
    assert sorted(rows_of(out)["dataset"]) == ["bad", "ds0", "ds1"]
    rep3 = batch_calibrate(data, out, workers=0, progress=False, retry_errors=False)
    assert rep3.ran == 0 and rep3.skipped == 3
    # fixing the broken dataset and re-running completes the batch
    import shutil
    shutil.rmtree(data[2])
    write(simulate(builtin_arm("sarcos5"), ["open-loop"], "ideal", 99, poses=40), data[2])
    rep4 = batch_calibrate(data, out, workers=0, progress=False)
    assert (rep4.ran, rep4.ok, rep4.failed) == (1, 1, 0)
    assert (rows_of(out)["status"] == "ok").sum() == 3 and len(rows_of(out)) == 3
    # an incomplete result folder is redone
    (out / "ds0" / "covariance.csv").unlink()
    rep5 = batch_calibrate(data, out, workers=0, progress=False)
    assert rep5.ran == 1 and is_complete_result(out / "ds0") and len(rows_of(out)) == 3
    # and so is one whose files no longer read back (damaged since)
    (out / "ds1" / "fit.yaml").write_text("x: [\n")
    assert not is_complete_result(out / "ds1")
    rep6 = batch_calibrate(data, out, workers=0, progress=False)
    assert rep6.ran == 1 and is_complete_result(out / "ds1") and len(rows_of(out)) == 3
    # other settings in the same folder are refused
    with pytest.raises(ProbcalError, match="other settings.*robust"):
        batch_calibrate(data, out, workers=0, progress=False, robust="huber")


def test_batch_refuses_datasets_that_do_not_exist_before_running(tmp_path):
    data = make_datasets(tmp_path, 1, poses=20)
    with pytest.raises(ProbcalError, match=r"nope: dataset folder does not exist \(and 1 more"):
        batch_calibrate([*data, tmp_path / "nope", tmp_path / "nada"], tmp_path / "R",
                        workers=0, progress=False)
    assert not (tmp_path / "R").exists()


def test_batch_refuses_a_folder_that_is_not_a_batch(tmp_path):
    data = make_datasets(tmp_path, 1)
    with pytest.raises(ProbcalError, match="not a batch folder"):
        batch_calibrate(data, data[0], workers=0, progress=False)


def test_batch_calibrate_on_a_dask_local_cluster(tmp_path):
    data = make_datasets(tmp_path, 2, broken=True)
    out = tmp_path / "R"
    rep = batch_calibrate(data, out, workers=2, progress=False)
    assert rep.workers == 2
    df = rows_of(out).set_index("dataset")
    assert sorted(df.index) == ["bad", "ds0", "ds1"]
    assert df.loc["bad", "status"] == "error" and "arm.yaml" in df.loc["bad", "error"]
    assert (df.loc[["ds0", "ds1"], "status"] == "ok").all()
    assert is_complete_result(out / "ds0") and is_complete_result(out / "ds1")
    # the same numbers as in-process
    ref = tmp_path / "R0"
    batch_calibrate(data[:1], ref, workers=0, progress=False)
    assert rows_of(ref).set_index("dataset").loc["ds0", "chi2"] == df.loc["ds0", "chi2"]


def _data_rows(out: Path) -> int:
    f = out / SUMMARY
    return max(0, f.read_bytes().count(b"\n") - 1) if f.exists() else 0


def test_kill_and_resume_gives_every_row_once(tmp_path):
    data = make_datasets(tmp_path, 8, poses=150)
    out = tmp_path / "R"
    cmd = [*PROBCAL, "batch", "calibrate", *map(str, data), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while _data_rows(out) < 1:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no summary row appeared"
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)          # the client and its Dask workers
        proc.wait()
    at_kill = _data_rows(out)
    assert 1 <= at_kill < len(data), "the run was not killed mid-batch"
    done_before = set(rows_of(out)["dataset"])
    stamps = {n: (out / n / "fit.yaml").stat().st_mtime_ns for n in done_before}
    with open(out / SUMMARY, "ab") as f:              # as if killed in the middle of a write
        f.write(b"ds7,ok,,open-lo")
    (out / ".ds3.tmp-0123456789ab").mkdir(exist_ok=True)   # a result write cut short
    # resume in-process (the resume logic is the same for every executor; saves a cluster)
    r = subprocess.run([*cmd[:-1], "0"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"{len(done_before)} already done" in r.stdout and "repaired 1" in r.stdout
    df = rows_of(out)
    assert sorted(df["dataset"]) == sorted(p.name for p in data)        # each exactly once
    assert (df["status"] == "ok").all()
    assert (out / SUMMARY).read_bytes().endswith(b"\n")
    assert all(is_complete_result(out / p.name) for p in data)
    assert not [p.name for p in out.iterdir() if ".tmp-" in p.name or ".old-" in p.name]
    for n, t in stamps.items():                                          # not redone
        assert (out / n / "fit.yaml").stat().st_mtime_ns == t


@pytest.mark.parametrize("how", ["ctrl-c", "kill"])
def test_ctrl_c_on_a_dask_run_is_one_line(tmp_path, how):
    """Ctrl-C reaches the whole process group: the local Dask workers ignore it (they
    printed a KeyboardInterrupt traceback each) and the command says 'interrupted'.
    SIGTERM (kill PID) to the command alone: 'terminated', exit 143 (it died with -15,
    leaving its workers to be killed)."""
    out = tmp_path / "MC"
    proc = subprocess.Popen([*PROBCAL, "batch", "simulate", "--arm", "sarcos5", "--seeds",
                             "0:5000", "--poses", "60", "--out", str(out), "--workers", "2",
                             "--keep-results"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while _data_rows(out) < 20:                  # the workers are running tasks
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no summary rows appeared"
            time.sleep(0.05)
        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    err = err.decode()
    code, last = (130, "interrupted") if how == "ctrl-c" else (143, "terminated")
    assert proc.returncode == code, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == f"probcal: {last}"
    rerun = subprocess.run([*PROBCAL, "batch", "simulate", "--arm", "sarcos5", "--seeds",
                            "0:25", "--poses", "60", "--out", str(out), "--workers", "0",
                            "--keep-results", "--quiet"], cwd=ROOT, capture_output=True)
    assert rerun.returncode == 0, rerun.stderr.decode()
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]   # leftovers cleaned up


# --- batch simulate -------------------------------------------------------------------------
def test_batch_simulate_rows_resume_and_keep_results(tmp_path):
    arm = builtin_arm("sarcos5")
    out = tmp_path / "MC"
    rep = batch_simulate(arm, "open-loop", out, seeds=range(4), simulate_options={"poses": 40},
                         keep_results=True, workers=0, progress=False)
    assert (rep.ran, rep.ok) == (4, 4)
    df = rows_of(out)
    assert df["seed"].tolist() == [0, 1, 2, 3]
    assert (df["status"] == "ok").all() and (df["nees_dof"] > 0).all()
    assert (df["within_2sigma"] <= df["nees_dof"]).all()
    assert {"err.j2.a", "std.j2.a", "err.j1.theta_offset"} <= set(df.columns)
    assert df["std.j1.theta_offset"].isna().all()     # held (absorbed by the tracker)
    assert all(is_complete_result(seed_folder(out, s)) for s in range(4))
    # the summary's values are the in-memory calibration's
    from probcal.analysis.consistency import nees
    from probcal.calibration import calibrate
    ds = simulate(arm, ["open-loop"], "ideal", 2, poses=40)
    res = calibrate(ds)
    assert df.loc[2, "chi2"] == res.fit["chi2"]
    assert df.loc[2, "nees"] == pytest.approx(nees(res.parameters, res.covariance,
                                                   ds.truth_arm)[0], rel=1e-12)
    # more seeds: only the new ones run; a removed result folder is redone
    import shutil
    shutil.rmtree(seed_folder(out, 1))
    rep2 = batch_simulate(arm, "open-loop", out, seeds=range(6), simulate_options={"poses": 40},
                          keep_results=True, workers=0, progress=False)
    assert (rep2.skipped, rep2.ran) == (3, 3)
    assert sorted(rows_of(out)["seed"]) == list(range(6))
    with pytest.raises(ProbcalError, match="poses"):
        batch_simulate(arm, "open-loop", out, seeds=range(6), simulate_options={"poses": 50},
                       workers=0, progress=False)


def test_simulate_trial_failure_is_a_row(tmp_path):
    from probcal.batch import simulate_trial

    def broken(arm, methods, profile, seed, **kw):
        raise FloatingPointError(f"seed {seed} diverged\nbadly")

    row = simulate_trial(3, arm=builtin_arm("sarcos5"), methods=["open-loop"],
                         simulate_fn=broken)
    assert row["status"] == "error" and row["seed"] == 3
    assert row["error"] == "FloatingPointError: seed 3 diverged badly"


def test_cli_batch_calibrate_and_simulate(tmp_path, capsys):
    data = make_datasets(tmp_path, 1, broken=True)
    out = tmp_path / "R"
    code = main(["batch", "calibrate", *map(str, data), "--out", str(out), "--workers", "0",
                 "--quiet"])
    assert code == 1                                   # one dataset failed
    assert len(rows_of(out)) == 2 and capsys.readouterr().out == ""
    assert main(["batch", "calibrate", str(data[0]), str(data[0].parent / "x" / "ds0"),
                 "--out", str(tmp_path / "R2"), "--workers", "0"]) == 2
    assert "same folder name" in capsys.readouterr().err
    mc = tmp_path / "MC"
    code = main(["batch", "simulate", "--arm", "sarcos5", "--seeds", "0:3", "--poses", "40",
                 "--out", str(mc), "--workers", "0"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "nees_per_dof" in cap.out and "batch: 3 asked, 3 run (3 ok, 0 errors)" in cap.out
    assert "batch simulate: 3/3 done" in cap.err      # the progress line
    assert main(["batch", "simulate", "--arm", "sarcos5", "--seeds", "x", "--out", str(mc)]) == 2


def test_mc_speedup_script_smoke(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "mc_speedup.py"), "--trials", "6",
                        "--workers", "1,2", "--repeats", "2", "--poses", "40",
                        "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert "workers 1:" in r.stdout and "workers 2:" in r.stdout
    assert "speed-up 2 workers vs 1:" in r.stdout
    assert "identical results across worker counts: yes" in r.stdout
    for n, r in ((1, 0), (1, 1), (2, 0), (2, 1)):
        df = read_summary(tmp_path / f"workers-{n}" / f"run-{r}")
        assert sorted(df["seed"]) == list(range(6)) and (df["status"] == "ok").all()


def test_batch_calibrate_names_failures_and_refuses_what_it_cannot_do(tmp_path, capsys):
    """The failed datasets and why are printed (not only in summary.csv); an unknown
    --methods is a usage error before the folder records it; a different dataset under a
    name the folder already holds is refused, not skipped; an --out below a file is one
    line."""
    data = make_datasets(tmp_path, 1, broken=True)
    out = tmp_path / "R"
    assert main(["batch", "calibrate", *map(str, data), "--out", str(out), "--workers",
                 "0"]) == 1
    cap = capsys.readouterr()
    assert "  failed bad: " in cap.err and "arm.yaml" in cap.err      # failures: stderr
    assert "batch: 2 asked" in cap.out and "failed" not in cap.out
    assert main(["batch", "calibrate", *map(str, data), "--out", str(out), "--workers",
                 "0", "--quiet"]) == 1
    cap = capsys.readouterr()
    assert cap.out == "" and "  failed bad: " in cap.err              # even with --quiet
    assert main(["batch", "calibrate", str(data[0]), "--out", str(tmp_path / "M"),
                 "--methods", "bogus", "--workers", "0"]) == 2
    assert "unknown method 'bogus'" in capsys.readouterr().err
    assert not (tmp_path / "M").exists()
    other = make_datasets(tmp_path / "other", 1)                     # another "ds0"
    assert main(["batch", "calibrate", str(other[0]), "--out", str(out), "--workers",
                 "0"]) == 2
    err = capsys.readouterr().err
    assert "already holds 'ds0' calibrated from" in err and "\n" not in err.strip()
    (tmp_path / "afile").write_text("x")
    assert main(["batch", "calibrate", str(data[0]), "--out", str(tmp_path / "afile" / "sub"),
                 "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert "cannot create the batch folder" in err and "\n" not in err.strip()


# --- modelling choices ----------------------------------------------------------------------
def test_batch_calibrate_makes_each_choice_on_each_dataset_as_calibrate_does(tmp_path):
    from probcal.choices import Choices, calibrate_with
    from probcal.dataset import load
    from probcal.results import load_result
    data = make_datasets(tmp_path, 2, poses=30)
    out = tmp_path / "R"
    choices = {"model": "auto", "joint_sigma": "0.5mrad", "deflection": "j4", "folds": 3}
    rep = batch_calibrate(data, out, workers=0, progress=False, choices=choices)
    assert (rep.ok, rep.errors) == (2, 0)
    df = rows_of(out).set_index("dataset")
    assert list(df["deflection"]) == ["j4", "j4"]
    for path in data:
        direct = calibrate_with(load(path), Choices(model="auto", joint_sigma=5e-4,
                                                    deflection=("j4",), folds=3)).result
        batch = load_result(out / path.name)
        assert df.loc[path.name, "model"] == direct.fit["model"]["label"]
        assert batch["arm"].params == pytest.approx(direct.arm.params, abs=1e-12)
        assert batch["fit"]["model_selection"]["criterion"] == "cross-validation"
        assert batch["fit"]["joint_sigma"] == pytest.approx(
            0.5e-3 / batch["arm"].units.angle_scale)
        assert (out / path.name / "deflection.yaml").is_file()
    settings = (out / "batch.yaml").read_text()
    assert "choices" in settings and "joint_sigma: 0.5mrad" in settings


def test_the_same_choices_spelled_otherwise_are_the_same_settings(tmp_path):
    """batch.yaml records one spelling of each quantity: a rerun with --joint-sigma
    0.50mrad (or ' 5e-1 mrad') continues a folder made with 0.5mrad; 0.6mrad is refused."""
    data = make_datasets(tmp_path, 1, poses=20)
    out = tmp_path / "R"
    assert choice_texts(prior=" 1.0mm, 0.50 deg", joint_sigma="5e-1mrad") == \
        {"prior": "1mm,0.5deg", "joint_sigma": "0.5mrad"}
    batch_calibrate(data, out, workers=0, progress=False, choices={"joint_sigma": "0.5mrad"})
    again = batch_calibrate(data, out, workers=0, progress=False,
                            choices={"joint_sigma": "0.50mrad"})
    assert (again.skipped, again.ran) == (1, 0)
    with pytest.raises(ProbcalError, match="other settings"):
        batch_calibrate(data, out, workers=0, progress=False,
                        choices={"joint_sigma": "0.6mrad"})


def test_a_run_that_cannot_reach_its_scheduler_leaves_no_settings(tmp_path):
    """The folder's batch.yaml and summary are written once the run can start: a wrong
    --scheduler does not leave settings that refuse the corrected command's."""
    data = make_datasets(tmp_path, 1, poses=20)
    out = tmp_path / "R"
    with pytest.raises(ProbcalError, match="cannot connect to the Dask scheduler"):
        batch_calibrate(data, out, progress=False, scheduler="no-port",
                        choices={"joint_sigma": "0.5mrad"})
    assert not out.exists()                           # not even a folder with its .lock
    rep = batch_calibrate(data, out, workers=0, progress=False)
    assert rep.ok == 1


def test_a_server_that_is_no_dask_scheduler_is_one_line_in_bounded_time(monkeypatch):
    """From an outside audit: a server that sends bytes first (SSH) raised a MemoryError
    inside Dask, reported as 'not enough memory for this run'; one that waits for the
    client to speak (an HTTP server) hung the run (326 s until killed). Both are now a
    one-line ProbcalError within CONNECT_SECONDS + 5 s."""
    import socket
    import threading
    import time
    import probcal.batch as batch
    monkeypatch.setattr(batch, "CONNECT_SECONDS", 1.0)

    def serve(greeting):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.listen(4)
        held = []

        def loop():
            while True:
                c, _ = s.accept()
                held.append(c)
                if greeting:
                    c.sendall(greeting)
        threading.Thread(target=loop, daemon=True).start()
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"
    for greeting, match in ((b"SSH-2.0-OpenSSH_9.6\r\n" * 4, "it does not speak Dask's protocol"),
                            (b"", "no answer within 6 s")):
        address = serve(greeting)
        t0 = time.perf_counter()
        with pytest.raises(ProbcalError, match=f"cannot connect to the Dask scheduler at "
                                               f"'{address}': {match}"):
            with batch.executor(address):
                pass
        assert time.perf_counter() - t0 < 20


def test_batch_calibrate_checks_its_choices_before_running(tmp_path):
    data = make_datasets(tmp_path, 1, poses=20)
    for choices, msg in (({"joint_sigma": "0.5furlong"}, "--joint-sigma"),
                         ({"model": "flange", "prior": "1mm,0.5deg"}, "--prior has no effect"),
                         ({"gravity": "0,0,-1"}, "--gravity has no effect"),
                         ({"folds": 3}, "--folds has no effect"),
                         ({"model": "best"}, "unknown model")):
        with pytest.raises(ProbcalError, match=msg):
            batch_calibrate(data, tmp_path / "R", workers=0, progress=False, choices=choices)
        assert not (tmp_path / "R").exists()
    r = subprocess.run([*PROBCAL, "batch", "calibrate", str(data[0]), "--out",
                        str(tmp_path / "R"), "--workers", "0", "--joint-sigma", "-1"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "--joint-sigma must be positive" in r.stderr and not (tmp_path / "R").exists()


def test_a_summary_of_an_older_probcal_is_upgraded_not_refused(tmp_path):
    data = make_datasets(tmp_path, 2, poses=20)
    out = tmp_path / "R"
    batch_calibrate(data[:1], out, workers=0, progress=False)
    old = CALIBRATE_COLUMNS[:CALIBRATE_COLUMNS.index("source") + 1]   # before model, deflection
    df = read_summary(out)[old]
    (out / SUMMARY).write_text(df.to_csv(index=False))
    assert "choices" not in (out / "batch.yaml").read_text()   # no choices: as old folders
    rep = batch_calibrate(data, out, workers=0, progress=False)
    assert (rep.skipped, rep.ran) == (1, 1)                    # ds0 kept, ds1 run
    again = read_summary(out)
    assert list(again.columns) == CALIBRATE_COLUMNS
    assert pd.isna(again["model"].iloc[0]) and again["model"].iloc[1] == "full"


def test_batch_simulate_measures_one_plan_in_every_trial(tmp_path):
    """--configurations: every seed's truth measured at the same planned configurations
    (the design's Monte Carlo), each trial as simulate(configurations=...) calibrates it;
    batch.yaml records the plan, so a re-run with another plan is refused."""
    import numpy as np

    from probcal.calibration import calibrate
    from probcal.design import candidate_configurations, write_configurations
    arm = builtin_arm("sarcos5")
    q = candidate_configurations(arm, 15, np.random.default_rng(2))
    plan = tmp_path / "plan.csv"
    write_configurations(plan, arm, q)
    out = tmp_path / "MC"
    args = ["batch", "simulate", "--arm", "sarcos5", "--seeds", "0:4", "--workers", "0",
            "--quiet", "--out", str(out)]
    assert main(args + ["--configurations", str(plan)]) == 0
    df = rows_of(out)
    assert (df["status"] == "ok").all()
    for seed in (0, 3):
        direct = calibrate(simulate(arm, ["open-loop"], "ideal", seed, configurations=q))
        row = df[df["seed"] == seed].iloc[0]
        assert row["dof"] == direct.fit["dof"] and row["chi2"] == pytest.approx(direct.fit["chi2"])
    write_configurations(plan, arm, q[:10])
    assert main(args + ["--configurations", str(plan)]) == 2    # other settings: refused
    assert main(args[:-1] + [str(tmp_path / "MC2"), "--configurations", str(plan),
                             "--poses", "5"]) == 2
    assert not (tmp_path / "MC2").exists()


def test_monte_carlo_figure_of_the_summary(tmp_path, capsys):
    """batch simulate --plot: the figure of the normalized errors is written (PNG) from the
    whole summary; with too few trials it is a one-line error and an earlier figure stays."""
    import numpy as np

    from probcal.report.monte_carlo import normalized_errors
    summary = pd.DataFrame({"status": ["ok", "ok", "error"], "err.a": [0.2, -0.4, 9.0],
                            "std.a": [0.1, 0.2, 1.0], "err.b": [np.nan] * 3,
                            "std.b": [np.nan] * 3})
    z = normalized_errors(summary)
    assert list(z.columns) == ["a"] and z["a"].tolist() == pytest.approx([2.0, -2.0])
    out, png = tmp_path / "MC", tmp_path / "mc.png"
    args = ["batch", "simulate", "--arm", "sarcos5", "--poses", "20", "--workers", "0",
            "--quiet", "--out", str(out), "--plot", str(png)]
    assert main(args + ["--seeds", "0:6"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    before = png.read_bytes()
    assert main(args[:-3] + [str(tmp_path / "MC1"), "--plot", str(png), "--seeds", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "at least 2 trials" in err and "\n" not in err
    assert png.read_bytes() == before


def test_batch_refuses_choices_and_plans_that_no_dataset_or_seed_can_take(tmp_path):
    """Refused before anything runs (they failed once per dataset or seed, exit 1, and
    left a folder): too few folds, auto mixed with joint names, a plan beyond the joint
    limits or without open-loop; the default folds given explicitly resume as absent."""
    import numpy as np

    from probcal.design import write_configurations
    data = make_datasets(tmp_path, 1, poses=20)
    for choices, why in (({"model": "auto", "folds": 1}, "--folds must be at least 2"),
                         ({"deflection": "auto,j4"}, "auto or joint names, not both"),
                         ({"deflection": "j4,j4"}, "names j4 twice")):
        with pytest.raises(ProbcalError, match=why):
            batch_calibrate(data, tmp_path / "R", workers=0, progress=False, choices=choices)
        assert not (tmp_path / "R").exists()
    batch_calibrate(data, tmp_path / "R5", workers=0, progress=False,
                    choices={"model": "auto", "folds": 3})
    rep = batch_calibrate(data, tmp_path / "R6", workers=0, progress=False,
                          choices={"model": "auto"})
    again = batch_calibrate(data, tmp_path / "R6", workers=0, progress=False,
                            choices={"model": "auto", "folds": 5})
    assert (rep.ran, again.skipped) == (1, 1)
    arm = builtin_arm("sarcos5")
    plan = tmp_path / "plan.csv"
    write_configurations(plan, arm, np.radians([[0, 0, 0, 0, 95.0]]))
    base = ["batch", "simulate", "--arm", "sarcos5", "--seeds", "0:2", "--workers", "0",
            "--quiet", "--configurations", str(plan)]
    assert main(base + ["--out", str(tmp_path / "S1")]) == 2
    write_configurations(plan, arm, np.radians([[0, 0, 0, 0, 45.0]]))
    assert main(base + ["--out", str(tmp_path / "S2"), "--methods", "cpa"]) == 2
    assert not (tmp_path / "S1").exists() and not (tmp_path / "S2").exists()


def test_an_absolute_prior_is_recorded_in_fit_yaml_and_the_summary(tmp_path):
    import yaml
    data = make_datasets(tmp_path, 1, poses=20)
    batch_calibrate(data, tmp_path / "R", workers=0, progress=False,
                    choices={"prior": "0.5mm,0.2deg"})
    assert rows_of(tmp_path / "R")["model"].iloc[0] == "full, prior 0.0005 m / 0.2 deg"
    fit = yaml.safe_load((tmp_path / "R" / "ds0" / "fit.yaml").read_text())
    assert fit["dh_prior"] == {"length": pytest.approx(5e-4), "angle": pytest.approx(0.2),
                               "length_unit": "m", "angle_unit": "deg"}
    # the terminal's model line gives an arm in m its prior in mm (the files keep m)
    from types import SimpleNamespace

    from probcal.selection import model_line
    from probcal.units import Units
    line = model_line(SimpleNamespace(fit=fit), Units("m", "deg"))
    assert "with a prior of 0.5 mm / 0.2 deg" in line
    assert "model" not in fit or fit["model"]["name"] == "full"


def test_docs_list_the_summary_columns():
    """docs/batch.md's table names every batch calibrate column, in order; the simulate
    summary is the calibrate one with seed for dataset and without source, model,
    deflection and validation columns, as the page says."""
    import re
    from pathlib import Path
    from probcal.batch import SIMULATE_BASE_COLUMNS
    text = (Path(__file__).parents[1] / "docs" / "batch.md").read_text()
    table = text.split("`batch calibrate` columns:")[1].split("A summary written before")[0]
    documented = [n for row in re.findall(r"^\| (`[^|]+`) \|", table, re.M)
                  for n in re.findall(r"`([a-z_0-9]+)`", row)]
    assert documented == CALIBRATE_COLUMNS
    assert SIMULATE_BASE_COLUMNS == ["seed"] + [c for c in CALIBRATE_COLUMNS[1:]
                                               if c not in ("source", "model", "deflection",
                                                            "validation", "validation_rmse",
                                                            "iteration_limit")]
    columns = simulate_columns(builtin_arm("sarcos5"))
    assert columns[:len(SIMULATE_BASE_COLUMNS)] == SIMULATE_BASE_COLUMNS
    assert columns[-1] == "iteration_limit" and "`iteration_limit` last" in text


def test_batch_makes_the_choices_on_each_datasets_validation_data(tmp_path, capsys):
    """--validation PATTERN: every dataset chooses on its own validation dataset, as
    `probcal calibrate --validation` would, and the summary scores the fit there; bad
    patterns are refused before anything runs."""
    from probcal.choices import Choices, calibrate_with
    from probcal.dataset import load
    from probcal.results import load_result
    from probcal.selection import validation_score
    arm = builtin_arm("sarcos5")
    data = []
    for k in range(2):
        write(simulate(arm, ["open-loop"], "ideal", k, poses=30), tmp_path / f"ds{k}")
        write(simulate(arm, ["open-loop"], "ideal", 50 + k, poses=20), tmp_path / f"ds{k}-v")
        data.append(tmp_path / f"ds{k}")
    out = tmp_path / "R"
    rep = batch_calibrate(data, out, workers=0, progress=False, choices={"model": "auto"},
                          validation="{dataset}-v")
    assert (rep.ok, rep.errors) == (2, 0)
    df = rows_of(out).set_index("dataset")
    for path in data:
        valid = load(f"{path}-v")
        direct = calibrate_with(load(path), Choices(model="auto"), validation=valid).result
        batch = load_result(out / path.name)
        assert batch["fit"]["model_selection"]["criterion"] == "validation"
        assert df.loc[path.name, "model"] == direct.fit["model"]["label"]
        assert batch["arm"].params == pytest.approx(direct.arm.params, abs=1e-12)
        assert df.loc[path.name, "validation"] == str(tmp_path / f"{path.name}-v")
        want = validation_score(direct, valid)["position_rmse"] * 1e3       # m -> mm
        assert float(df.loc[path.name, "validation_rmse"]) == pytest.approx(want, rel=1e-9)
    assert "validation: '{dataset}-v'" in (out / "batch.yaml").read_text()
    # refused, one line, before a folder is made
    for pattern, why in (("{dataset}-nope", "validation dataset folder does not exist"),
                         ("{dataset}", "names the dataset itself"),
                         ("{path}-v", "use {dataset}")):
        assert main(["batch", "calibrate", *map(str, data), "--out", str(tmp_path / "X"),
                     "--workers", "0", "--validation", pattern]) == 2
        err = capsys.readouterr().err
        assert why in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "X").exists()
    assert main(["batch", "calibrate", *map(str, data), "--out", str(tmp_path / "X"),
                 "--workers", "0", "--validation", "{dataset}-v", "--model", "auto",
                 "--folds", "3"]) == 2
    assert "--folds has no effect" in capsys.readouterr().err
    # a resume with another pattern is another batch
    assert main(["batch", "calibrate", *map(str, data), "--out", str(out), "--workers", "0",
                 "--model", "auto", "--validation", f"{tmp_path}/{{name}}-v"]) == 2
    assert "other settings" in capsys.readouterr().err


def test_a_resume_with_fewer_datasets_keeps_the_others_rows(tmp_path):
    data = make_datasets(tmp_path, 2, poses=30)
    out = tmp_path / "R"
    assert batch_calibrate(data, out, workers=0, progress=False).ok == 2
    rep = batch_calibrate(data[:1], out, workers=0, progress=False)     # crashed before
    assert rep.errors == 0 and rep.failed == 0
    assert sorted(rows_of(out)["dataset"]) == ["ds0", "ds1"]


def test_a_validation_dataset_of_another_arm_is_an_error_row(tmp_path):
    """Without an auto choice the validation data are only scored; they must still be of
    the training arm (a puma560 set scored a sarcos5 fit at a metre before)."""
    data = make_datasets(tmp_path, 1, poses=30)
    write(simulate(builtin_arm("puma560"), ["open-loop"], "ideal", 3, poses=20),
          tmp_path / "ds0-v")
    rep = batch_calibrate(data, tmp_path / "R", workers=0, progress=False,
                          validation="{dataset}-v")
    assert (rep.ok, rep.errors) == (0, 1)
    row = rows_of(tmp_path / "R").iloc[0]
    assert "the validation arm is not the training arm" in row["error"]
    with pytest.raises(ProbcalError, match="nothing else"):
        batch_calibrate(data, tmp_path / "R2", workers=0, progress=False,
                        validation="{dataset.parent}")


def test_a_fit_stopped_at_the_iteration_limit_is_flagged_in_the_summary(tmp_path):
    """A user scanning a batch must see which estimates may not be minima: the summary's
    iteration_limit column and a warning line naming them (calibrate and simulate)."""
    data = make_datasets(tmp_path, 1, poses=20)
    short = batch_calibrate(data, tmp_path / "short", workers=0, progress=False,
                            max_iterations=1)
    full = batch_calibrate(data, tmp_path / "full", workers=0, progress=False)
    assert read_summary(tmp_path / "short")["iteration_limit"].tolist() == [True]
    assert read_summary(tmp_path / "full")["iteration_limit"].tolist() == [False]
    assert short.at_limit == ["ds0"] and "1 stopped at the iteration limit" in short.text()
    assert "ds0" in short.text().splitlines()[-1]
    assert full.at_limit == [] and "iteration limit" not in full.text()
    rep = batch_simulate(builtin_arm("sarcos5"), ["open-loop"], tmp_path / "MC", seeds=[0],
                         workers=0, progress=False,
                         calibrate_options={"max_iterations": 1},
                         simulate_options={"poses": 20})
    assert read_summary(tmp_path / "MC")["iteration_limit"].tolist() == [True]
    assert rep.at_limit == ["0"]


def test_a_run_that_loses_the_lock_race_leaves_the_winners_folder(tmp_path, monkeypatch):
    """Two runs on one new --out: the one that did not get the lock must not remove the
    folder (with its .lock) of the one that did (an outside review found the cleanup of
    a failed start did)."""
    import fcntl
    import pathlib
    import probcal.batch as batch
    out, held = tmp_path / "run", {}
    mkdir = pathlib.Path.mkdir

    def racing_mkdir(self, *args, **kwargs):
        mkdir(self, *args, **kwargs)
        if self == out and "f" not in held:         # the other run takes the lock first
            held["f"] = open(out / batch.LOCK, "a+")
            fcntl.flock(held["f"].fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    monkeypatch.setattr(pathlib.Path, "mkdir", racing_mkdir)
    with pytest.raises(ProbcalError, match="another probcal batch is running"):
        with batch._locked(out):
            pass
    assert (out / batch.LOCK).exists()
    held["f"].close()
