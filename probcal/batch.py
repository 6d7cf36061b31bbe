"""Many calibrations on Dask: a list of dataset folders, or Monte Carlo seeds of the simulator.

A batch writes into one folder ``RESULTS``::

    summary.csv          one row per dataset (or seed): the record of what is done
    batch.yaml           the run's settings; a re-run with other settings is refused
    <dataset name>/      batch calibrate: each dataset's result folder (probcal.results)
    results/seed-<n>/    batch simulate --keep-results: each seed's result folder
    .lock                held while a run is going on (one run per folder at a time)

Rules that make a batch safe to kill and re-run:

- Only the client process (the one that calls :func:`batch_calibrate` or
  :func:`batch_simulate`) writes ``summary.csv``: one CSV line per finished task,
  appended and flushed as the task finishes; the header is written once. Workers write
  only result folders, each atomically (complete or absent).
- ``summary.csv`` is the source of truth. On start, a last line cut short by a kill
  (no newline at its end) and lines with the wrong number of fields are dropped; a
  key (dataset or seed) seen twice keeps its last row; then the rows to redo are
  removed, the file is rewritten atomically, and only those are run. So every key
  appears at most once, and exactly once when a run completes. Leftovers of result
  writes cut short (``.<name>.tmp-*`` folders) are deleted.
- Done means: a row with status ``ok`` and, where the run keeps result folders, a
  complete result folder. Rows with status ``error`` are retried on every re-run
  (``retry_errors=False`` / ``--keep-errors`` keeps them).
- A failing dataset or seed becomes a row with status ``error`` and its one-line
  message; it never stops the batch.

Where tasks run: ``workers=0`` in this process without Dask (debugging); otherwise a
``dask.distributed.LocalCluster`` of ``workers`` processes with one thread each
(default: one per CPU), or an existing scheduler when ``scheduler`` is an address (its
workers must see the same file system paths). Tasks are chunks of ``chunk`` items, to
amortise Dask's few milliseconds of overhead per task over cheap trials.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np
import pandas as pd

from probcal.dataset import read_yaml, write_yaml_atomic
from probcal.errors import ProbcalError
from probcal.model.arm import Arm

SUMMARY = "summary.csv"
SETTINGS = "batch.yaml"
LOCK = ".lock"
RESULT_FILES = ("arm.yaml", "frames.yaml", "parameters.csv", "covariance.csv",
                "residuals.csv", "fit.yaml")
FIT_COLUMNS = ["methods", "chi2", "dof", "p_value", "n_estimated", "n_held", "seconds"]
SCORE_COLUMNS = ["nees", "nees_dof", "within_1sigma", "within_2sigma", "psi_l", "psi_a"]
CALIBRATE_COLUMNS = ["dataset", "status", "error", *FIT_COLUMNS, *SCORE_COLUMNS, "source",
                     "model", "deflection", "validation", "validation_rmse", "iteration_limit"]
SIMULATE_BASE_COLUMNS = ["seed", "status", "error", *FIT_COLUMNS, *SCORE_COLUMNS]


def simulate_columns(arm: Arm) -> list[str]:
    """Columns of a ``batch simulate`` summary: the base ones, then ``err.<p>`` and
    ``std.<p>`` (SI) for every DH parameter ``p`` of ``arm``, then ``iteration_limit``
    (last, so that an older summary is upgraded by appending it)."""
    return (SIMULATE_BASE_COLUMNS + [f"err.{n}" for n in arm.param_names]
            + [f"std.{n}" for n in arm.param_names] + ["iteration_limit"])


# ---------------------------------------------------------------------------------------
# summary.csv: append-only, one writer, repaired on open
def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else ("" if math.isnan(v) else repr(float(v)))
    return " ".join(str(v).split())           # one line, no stray whitespace


def _line(values: Sequence[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()


class SummaryLog:
    """``summary.csv`` of a batch: rows keyed by the first column, appended one per line.

    :meth:`open` repairs the file and returns the rows read (key -> {column: text});
    :meth:`keep` rewrites it atomically with only the given rows; :meth:`append` adds a
    row and flushes. Not safe for two writers: the batch holds a lock on its folder.
    """

    def __init__(self, path: str | Path, columns: Sequence[str]):
        self.path = Path(path)
        self.columns = list(columns)
        self.key = self.columns[0]
        self.dropped = 0                      # lines dropped by the last open()
        self.upgraded = False                 # its header lacked trailing columns
        self._file = None

    def open(self) -> dict[str, dict]:
        if self.path.exists() and not self.path.is_file():
            raise ProbcalError(self.path, "is not a file (a batch's summary is a CSV file); "
                                          "use another --out")
        if not self.path.exists() or self.path.stat().st_size == 0:
            return {}
        data = self.path.read_bytes()
        if not data.endswith(b"\n"):          # a line cut short by a kill
            data = data[:data.rfind(b"\n") + 1]
            self.dropped += 1
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise ProbcalError(self.path, "not a UTF-8 text file") from None
        lines = list(csv.reader(io.StringIO(text)))
        if not lines:
            return {}
        self.upgraded = lines[0] != self.columns and \
            self.columns[:len(lines[0])] == lines[0]      # an older probcal's fewer columns
        if self.upgraded:
            lines = [f + [""] * (len(self.columns) - len(lines[0])) if len(f) == len(lines[0])
                     else f for f in lines]
        elif lines[0] != self.columns:
            raise ProbcalError(self.path, f"is not the summary of this kind of batch (its "
                                          f"columns are {', '.join(lines[0][:6])}, ...; "
                                          f"expected {', '.join(self.columns[:6])}, ...); "
                                          f"use another --out")
        rows: dict[str, dict] = {}
        for fields in lines[1:]:
            if len(fields) != len(self.columns) or not fields[0]:
                self.dropped += 1
                continue
            row = dict(zip(self.columns, fields))
            if row[self.key] in rows:
                self.dropped += 1
                del rows[row[self.key]]       # keep the last one, in file order
            rows[row[self.key]] = row
        return rows

    def keep(self, rows: Iterable[dict]) -> None:
        """Rewrite the file (header and ``rows``) atomically."""
        text = _line(self.columns) + "".join(
            _line([_cell(r.get(c)) for c in self.columns]) for r in rows)
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def append(self, row: dict) -> None:
        if self._file is None:
            new = not self.path.exists() or self.path.stat().st_size == 0
            self._file = open(self.path, "a", encoding="utf-8", newline="")
            if new:
                self._file.write(_line(self.columns))
        self._file.write(_line([_cell(row.get(c)) for c in self.columns]))
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def read_summary(path: str | Path) -> pd.DataFrame:
    """A batch's ``summary.csv`` (or the batch folder) as a DataFrame; a line cut short
    by a kill is ignored. Empty cells are NaN."""
    path = Path(path)
    if path.is_dir():
        path = path / SUMMARY
    if not path.is_file():
        raise ProbcalError(path, "no batch summary here")
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        data = data[:data.rfind(b"\n") + 1]
    return pd.read_csv(io.BytesIO(data), keep_default_na=False, na_values=[""],
                       dtype={"dataset": str, "status": str, "error": str, "methods": str,
                              "source": str})


# ---------------------------------------------------------------------------------------
# Tasks (run on the workers; module-level so that workers import them by name)
def _message(e: BaseException) -> str:
    if isinstance(e, ProbcalError):
        return str(e)
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _fit_fields(result) -> dict:
    fit = result.fit
    return {"methods": "+".join(result.methods), "chi2": fit["chi2"], "dof": fit["dof"],
            "p_value": fit["p_value"], "n_estimated": fit["n_estimated"],
            "n_held": fit["n_held"], "iteration_limit": bool(fit.get("iteration_limit"))}


def is_complete_result(path: str | Path) -> bool:
    """True when ``path`` is a result folder holding every file write_result writes, its
    YAML files parse as mappings and its CSV files have a header: a file damaged since is
    redone on resume (about 2 ms a folder; probcal.results.load_result, which checks
    everything, takes 40)."""
    import yaml

    from probcal.dataset import read_header
    fast = getattr(yaml, "CSafeLoader", yaml.SafeLoader)      # libyaml when there
    path = Path(path)
    if not (path.is_dir() and all((path / f).is_file() for f in RESULT_FILES)):
        return False
    try:
        for f in sorted(path.iterdir()):
            if f.suffix == ".yaml":
                if not isinstance(yaml.load(f.read_bytes(), Loader=fast), dict):
                    return False
            elif f.suffix == ".csv":
                read_header(f)
    except (ProbcalError, OSError, yaml.YAMLError):
        return False
    return True


def calibrate_dataset(dataset: str, out: str | None, *, methods=None, robust=None,
                      robust_k=None, max_iterations: int = 100,
                      choices: dict | None = None, validation: str | None = None) -> dict:
    """Load, calibrate, write (when ``out``) and score one dataset: a summary row.

    ``choices``: the command line's texts of the modelling choices (:func:`choice_texts`),
    read in this dataset's units and made on the ``validation`` dataset when given, else
    by cross-validation on it (:func:`probcal.choices.calibrate_with`); with
    ``validation`` the row has the final fit's RMS marker error there
    (``validation_rmse``, mm). Never raises: a failure is a row with status ``error`` and
    a one-line message. NEES and psi are filled when the dataset has ``truth/arm.yaml``.
    """
    from probcal.analysis.consistency import comparable_truth, trial_scores
    from probcal.choices import calibrate_with
    from probcal.dataset import load
    from probcal.results import write_result

    t0 = time.perf_counter()
    row = {"dataset": Path(dataset).name, "source": str(dataset),
           "methods": "+".join(methods) if methods else None, "validation": validation}
    try:
        ds = load(dataset)
        valid = None if validation is None else load(validation)
        outcome = calibrate_with(ds, read_choices(choices or {}, ds.arm.units), methods,
                                 validation=valid, robust=robust, robust_k=robust_k,
                                 max_iterations=max_iterations)
        result = outcome.result
        if valid is not None:
            from probcal.selection import validation_score
            score = result.fit.get("validation") or validation_score(result, valid)
            row["validation_rmse"] = score["position_rmse"] * ds.arm.units.length_scale * 1e3
        if out is not None:
            write_result(result, out)
        row.update(_fit_fields(result))
        row["model"] = (result.fit.get("model") or {}).get("label", "full")
        tol = result.fit.get("dh_prior")
        if tol is not None:
            row["model"] += (f", prior {tol['length']:.6g} {tol['length_unit']} / "
                             f"{tol['angle']:.6g} {tol['angle_unit']}")
        if result.deflection is not None:
            row["deflection"] = "+".join(result.arm.joints[j].name
                                         for j in result.deflection.joints)
        if ds.truth_arm is not None:
            scores = trial_scores(result.parameters, result.covariance,
                                  comparable_truth(ds, result.deflection), result.arm)
            row.update({k: scores[k] for k in SCORE_COLUMNS})
        row["status"] = "ok"
    except Exception as e:                                   # noqa: BLE001 (a row, not a crash)
        row.update(status="error", error=_message(e))
    row["seconds"] = time.perf_counter() - t0
    return row


#: batch calibrate's modelling choices: option -> default (texts, as on the command line)
CHOICE_TEXTS = {"model": "full", "prior": None, "joint_sigma": None, "deflection": None,
                "gravity": None, "folds": None, "predictive_cv": False}


def choice_texts(validation: bool = False, **given) -> dict:
    """The choices that differ from :data:`CHOICE_TEXTS`' defaults (what batch.yaml
    records), their syntax and combination checked now, not once per dataset (a bare
    number's unit is each dataset's). ``validation``: the choices will be made on
    validation datasets (then --folds serves only --predictive-cv)."""
    unknown = sorted(set(given) - set(CHOICE_TEXTS))
    if unknown:
        raise ProbcalError(None, f"unknown choices {unknown} (known: "
                                 f"{', '.join(CHOICE_TEXTS)})")
    out = {k: v for k, v in given.items() if v is not None and v != CHOICE_TEXTS[k]}
    for k in ("prior", "joint_sigma"):
        if isinstance(out.get(k), str):
            out[k] = _canonical_quantities(out[k])
    from probcal.units import SI
    choices = read_choices(out, SI)
    choices.check()
    if "folds" in out:
        choices.check_folds(out["folds"], validation=validation)
        if out["folds"] < 2:
            raise ProbcalError(None, f"--folds must be at least 2, got {out['folds']}")
        if out["folds"] == 5:
            del out["folds"]                   # the default: batch.yaml records it as absent
    return out


def _canonical_quantities(text: str) -> str:
    """``" 0.50mrad"`` -> ``"0.5mrad"``, ``"1.0mm, 0.50deg"`` -> ``"1mm,0.5deg"``: one
    spelling of each quantity list, so that batch.yaml matches a rerun that writes the
    same values otherwise. A text that is not a quantity list is kept (parsed later)."""
    from probcal.importers import QUANTITY
    parts = []
    for part in text.split(","):
        m = QUANTITY.fullmatch(part)
        try:
            parts.append(f"{float(m.group(1)):.12g}{m.group(2)}")
        except (AttributeError, ValueError):
            return text
    return ",".join(parts)


def read_choices(texts: dict, units):
    """:class:`probcal.choices.Choices` from :func:`choice_texts`' mapping, bare numbers
    in ``units``."""
    from probcal import choices as ch
    t = {**CHOICE_TEXTS, **texts}
    if t["folds"] is not None and (isinstance(t["folds"], bool) or
                                   not isinstance(t["folds"], int)):
        raise ProbcalError(None, f"folds must be an integer, got {t['folds']!r}")
    if not isinstance(t["predictive_cv"], bool):
        raise ProbcalError(None, f"predictive_cv must be true or false, got "
                                 f"{t['predictive_cv']!r}")
    return ch.Choices(
        model=t["model"],
        prior=None if t["prior"] is None else ch.parse_prior(t["prior"], units),
        joint_sigma=None if t["joint_sigma"] is None else
        ch.parse_joint_sigma(t["joint_sigma"], units),
        deflection=None if t["deflection"] is None else ch.parse_deflection(t["deflection"]),
        gravity=None if t["gravity"] is None else ch.parse_gravity(t["gravity"]),
        folds=5 if t["folds"] is None else int(t["folds"]),
        predictive_cv=bool(t["predictive_cv"]))


def simulate_trial(seed: int, *, arm: Arm, methods, profile: str = "ideal",
                   simulate_options: dict | None = None, calibrate_options: dict | None = None,
                   keep: str | None = None, simulate_fn: Callable | None = None) -> dict:
    """Simulate seed ``seed``, calibrate it, score it against its truth: a summary row.

    ``simulate_fn(arm, methods, profile, seed, **simulate_options) -> Dataset`` defaults
    to :func:`probcal.simulate.simulate`. ``keep``: a folder to write the result to.
    Never raises (see :func:`calibrate_dataset`).
    """
    from probcal.analysis.consistency import comparable_truth, trial_scores
    from probcal.calibration import calibrate
    from probcal.results import write_result

    t0 = time.perf_counter()
    row = {"seed": int(seed), "methods": "+".join(methods)}
    try:
        if simulate_fn is None:
            from probcal.simulate import simulate as simulate_fn
        ds = simulate_fn(arm, methods, profile, int(seed), **(simulate_options or {}))
        result = calibrate(ds, **(calibrate_options or {}))
        if keep is not None:
            write_result(result, keep)
        row.update(_fit_fields(result))
        row.update(trial_scores(result.parameters, result.covariance,
                                comparable_truth(ds, result.deflection), result.arm))
        row["status"] = "ok"
    except Exception as e:                                   # noqa: BLE001
        row.update(status="error", error=_message(e))
    row["seconds"] = time.perf_counter() - t0
    return row


def _run_chunk(fn: Callable, items: list, kwargs: list[dict]) -> list[dict]:
    """Worker side: ``fn(item, **kw)`` for each item of a chunk."""
    return [fn(item, **kw) for item, kw in zip(items, kwargs)]


# ---------------------------------------------------------------------------------------
# Where tasks run
class _Serial:
    """In-process, in order: ``workers=0``."""

    n_workers = 0

    def run(self, fn, chunks) -> Iterator[tuple[int, object]]:
        for i, (items, kwargs) in enumerate(chunks):
            try:
                rows = _run_chunk(fn, items, kwargs)
            except Exception as e:                           # noqa: BLE001
                rows = e
            yield i, rows


class _Dask:
    """Chunks as Dask futures, collected with ``as_completed`` as they finish."""

    def __init__(self, client):
        self.client = client
        self.n_workers = len(client.nthreads())

    def run(self, fn, chunks) -> Iterator[tuple[int, object]]:
        from dask.distributed import as_completed
        index = {}
        futures = []
        for i, (items, kwargs) in enumerate(chunks):
            f = self.client.submit(_run_chunk, fn, items, kwargs, pure=False)
            index[f.key] = i
            futures.append(f)
        try:
            for batch in as_completed(futures).batches():
                for f in batch:
                    try:
                        rows = f.result()
                    except Exception as e:                   # noqa: BLE001 (worker died, ...)
                        rows = e
                    yield index[f.key], rows
        finally:
            self.client.cancel(futures)


def _quiet_local_cluster(LocalCluster, n_workers: int):
    """A quiet LocalCluster of single-threaded worker processes that ignore Ctrl-C: the signal
    goes to the whole process group, and workers that took it each printed a
    KeyboardInterrupt traceback while this process stopped them anyway. (A process
    started with SIGINT ignored keeps it ignored: Python installs its handler only over
    the default.)"""
    import logging
    import signal

    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        # dashboard_address ":0": any free port (the HTTP server starts anyway, and a
        # taken default port 8787 would print a warning). Logs below CRITICAL are
        # silenced: a task's failure reaches the summary as its row's error, and what
        # else the workers log at ERROR is shutdown noise (a heartbeat to a scheduler
        # that has just stopped, with a traceback, in about one run of four)
        return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                            dashboard_address=":0", silence_logs=logging.CRITICAL)
    finally:
        signal.signal(signal.SIGINT, old)


#: seconds to reach a Dask scheduler (its handshake included)
CONNECT_SECONDS = 20.0


def _connect(Client, scheduler: str):
    """A Client of ``scheduler``, or a one-line ProbcalError within
    :data:`CONNECT_SECONDS` (+5 s): ``Client(timeout=...)`` bounds the connection but not
    the handshake, so a server that waits for the client to speak (an HTTP server) hung the
    run, and one that sends bytes first (SSH) raised a MemoryError from its 'frame
    length'. The attempt runs in a daemon thread that is left behind if it hangs."""
    box: dict = {}

    def attempt():
        try:
            box["client"] = Client(scheduler, timeout=f"{CONNECT_SECONDS:g}s")
        except BaseException as e:                   # noqa: BLE001 - reported below
            box["error"] = e

    thread = threading.Thread(target=attempt, name="probcal-dask-connect", daemon=True)
    thread.start()
    thread.join(CONNECT_SECONDS + 5.0)
    if thread.is_alive():
        raise ProbcalError(None, f"cannot connect to the Dask scheduler at {scheduler!r}: "
                                 f"no answer within {CONNECT_SECONDS + 5.0:g} s (is a Dask "
                                 f"scheduler listening there?)")
    if "error" in box:
        e = box["error"]
        why = "it does not speak Dask's protocol" if isinstance(e, MemoryError) else \
            _message(e)
        raise ProbcalError(None, f"cannot connect to the Dask scheduler at {scheduler!r}: "
                                 f"{why}") from None
    return box["client"]


@contextmanager
def executor(scheduler: str | None = None, workers: int | None = None):
    """Yield something with ``run(fn, chunks)`` yielding ``(chunk index, rows or
    exception)`` as chunks finish: in-process (``workers=0``), a new LocalCluster of
    ``workers`` single-threaded processes (default: one per CPU), or ``scheduler``."""
    if scheduler is not None and workers is not None:
        raise ProbcalError(None, "give either a scheduler address or a number of workers, "
                                 "not both")
    if workers is not None and workers < 0:
        raise ProbcalError(None, f"workers must be >= 0, got {workers}")
    if scheduler is None and workers == 0:
        yield _Serial()
        return
    from dask.distributed import Client, LocalCluster
    cluster = None
    try:
        if scheduler is not None:
            client = _connect(Client, scheduler)
        else:
            cluster = _quiet_local_cluster(LocalCluster, workers or os.cpu_count() or 1)
            client = Client(cluster)
        try:
            yield _Dask(client)
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


# ---------------------------------------------------------------------------------------
class Progress:
    """A one-line progress report on ``stream`` (stderr), updated as tasks finish: on a
    terminal rewritten in place, otherwise a line every 10 % or 30 s."""

    def __init__(self, total: int, label: str, stream=None, enabled: bool = True):
        self.total, self.label = total, label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled and total > 0
        self.done = self.errors = 0
        self.t0 = self._last = time.perf_counter()
        self._last_done = 0
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def text(self) -> str:
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else float("nan")
        eta_s = f", ~{eta:.0f} s left" if self.done and self.done < self.total else ""
        return (f"{self.label}: {self.done}/{self.total} done ({self.errors} error"
                f"{'' if self.errors == 1 else 's'}), {el:.1f} s{eta_s}")

    def update(self, status: str) -> None:
        self.done += 1
        self.errors += status != "ok"
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty:
            if now - self._last > 0.1 or self.done == self.total:
                self.stream.write("\r" + self.text() + "\033[K")
                self.stream.flush()
                self._last = now
        elif (self.done - self._last_done >= max(1, self.total // 10) or now - self._last > 30
              or self.done == self.total):
            self.stream.write(self.text() + "\n")
            self.stream.flush()
            self._last, self._last_done = now, self.done

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class BatchReport:
    """What a batch run did. ``ok``/``errors`` count this run's tasks; ``failed`` the
    rows with status error in the summary afterwards."""

    out: Path
    summary: Path
    total: int          # datasets or seeds asked for
    skipped: int        # already done
    ran: int
    ok: int
    errors: int
    failed: int
    repaired: int       # summary lines dropped on start (cut short, malformed, duplicate)
    seconds: float
    workers: int
    failures: list = field(default_factory=list)   # (key, error) of the summary's error rows
    at_limit: list = field(default_factory=list)   # keys of ok rows whose solve hit the limit

    def headline(self) -> str:
        """What ran, what was skipped, how long, where the summary is."""
        what = f"{self.ran} run ({self.ok} ok, {self.errors} error{'s' * (self.errors != 1)})"
        skip = f", {self.skipped} already done" if self.skipped else ""
        fix = f"; repaired {self.repaired} summary line(s)" if self.repaired else ""
        return (f"batch: {self.total} asked, {what}{skip} in {self.seconds:.1f} s{fix}; "
                f"summary {self.summary}")

    def problems(self, shown: int = 10) -> list[str]:
        """A line per failed row (the first ``shown``), and one naming the fits that
        stopped at the iteration limit."""
        lines = [f"  failed {key}: {error}" for key, error in self.failures[:shown]]
        if len(self.failures) > shown:
            lines.append(f"  ... and {len(self.failures) - shown} more (the summary's error "
                         f"column)")
        if self.at_limit:
            keys = ", ".join(self.at_limit[:shown]) + (", ..." if len(self.at_limit) > shown
                                                       else "")
            lines.append(f"  warning: {len(self.at_limit)} stopped at the iteration limit, so "
                         f"their estimates may not be the minimum (summary column "
                         f"iteration_limit; raise --max-iterations): {keys}")
        return lines

    def text(self, shown: int = 10) -> str:
        return "\n".join([self.headline(), *self.problems(shown)])


def _plain(x):
    return json.loads(json.dumps(x, default=lambda v: v.item() if hasattr(v, "item") else str(v)))


@contextmanager
def _locked(out: Path):
    """Hold the folder's lock (creating the folder); a run that holds the lock and fails
    with nothing written removes a folder it created (a scheduler it could not reach left
    one with only .lock); a run that did not get the lock touches nothing."""
    created = not out.exists()
    locked = False
    if out.exists() and not out.is_dir():
        raise ProbcalError(out, "exists and is not a folder")
    if out.is_dir() and not (out / SETTINGS).exists() and \
            any(p.name != LOCK for p in out.iterdir()):
        raise ProbcalError(out, f"folder exists, is not empty and has no {SETTINGS}: not a "
                                f"batch folder; use a new or empty --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        f = open(out / LOCK, "a+")
    except OSError as e:
        raise ProbcalError(out, f"cannot create the batch folder: {e.strerror or e}") from None
    try:
        try:
            import fcntl
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:                                  # not POSIX: no lock
            pass
        except OSError:
            raise ProbcalError(out, "another probcal batch is running in this folder") from None
        locked = True
        yield
    except BaseException:
        f.close()
        if locked and created and [p.name for p in out.iterdir()] == [LOCK]:
            try:
                (out / LOCK).unlink()
                out.rmdir()
            except OSError:
                pass
        raise
    finally:
        f.close()


def _setting_text(v) -> str:
    """A batch.yaml setting as the command line would say it: none, a, b, k=v."""
    if v is None:
        return "none"
    if isinstance(v, (list, tuple)):
        return ",".join(map(str, v)) or "none"
    if isinstance(v, dict):
        return ", ".join(f"{k}={_setting_text(x)}" for k, x in v.items()) or "none"
    return str(v)


def _check_settings(out: Path, kind: str, settings: dict) -> dict | None:
    """A ProbcalError when the folder's batch.yaml holds other settings; the mapping to
    write there when it has none yet (None when it has these)."""
    file = out / SETTINGS
    new = _plain({"kind": kind, "settings": settings})
    if file.exists():
        old = read_yaml(file)
        if old != new:
            diff = []
            if not isinstance(old, dict):
                raise ProbcalError(file, "is not a batch's settings (a mapping with kind and "
                                         "settings); use another --out")
            if old.get("kind") != kind:
                diff = [f"it holds a batch {old.get('kind')} run"]
            else:
                o, n = old.get("settings") or {}, new["settings"]
                diff = [f"{k} was {_setting_text(o.get(k))}, now {_setting_text(n.get(k))}"
                        for k in sorted(set(o) | set(n)) if o.get(k) != n.get(k)]
            raise ProbcalError(file, f"this folder holds a batch run with other settings "
                                     f"({'; '.join(diff)[:300]}); use another --out or the "
                                     f"same settings")
        return None
    return new


def _run(out: Path, kind: str, settings: dict, columns: list[str], keys: list[str],
         todo: Callable[[str], tuple[object, dict]], complete: Callable[[str, dict], bool],
         fn: Callable, *, scheduler, workers, chunk, retry_errors: bool,
         progress: bool, label: str) -> BatchReport:
    """The shared driver: lock, check settings, repair the summary, run what is not done."""
    t0 = time.perf_counter()
    if workers is not None and (isinstance(workers, bool) or not isinstance(
            workers, (int, np.integer)) or workers < 0):
        raise ProbcalError(None, f"workers must be an integer >= 0 (0: in this process), got "
                                 f"{workers!r}")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(
            chunk, (int, np.integer)) or chunk < 0):
        raise ProbcalError(None, f"chunk must be an integer >= 1 (or 0/None: chosen), got "
                                 f"{chunk!r}")
    with _locked(out):
        pending = _check_settings(out, kind, settings)
        _remove_leftovers(out)
        log = SummaryLog(out / SUMMARY, columns)
        rows = log.open()
        asked = set(keys)                # rows of datasets not asked for now are kept as is
        done = {k for k, r in rows.items()
                if k in asked and (r["status"] == "ok" or (r["status"] == "error"
                                                           and not retry_errors))
                and complete(k, r)}
        kept = [r for k, r in rows.items() if k in done or k not in asked]
        run_keys = [k for k in keys if k not in done]

        def settle():
            """The folder's settings and repaired summary, once the run can start (a run
            that cannot reach its scheduler leaves the folder as it was)."""
            if pending is not None:
                write_yaml_atomic(out / SETTINGS, pending)
            if log.dropped or log.upgraded or len(kept) != len(rows) or \
                    not log.path.exists():
                log.keep(kept)

        n_ok = n_err = 0
        bar = Progress(len(run_keys), label, enabled=progress)
        n_workers = 0
        try:
            if not run_keys:
                settle()
            else:
                with executor(scheduler, workers) as ex:
                    settle()
                    n_workers = ex.n_workers
                    size = chunk or _auto_chunk(len(run_keys), max(1, n_workers))
                    chunks, chunk_keys = [], []
                    for i in range(0, len(run_keys), size):
                        ks = run_keys[i:i + size]
                        pairs = [todo(k) for k in ks]
                        chunks.append(([p[0] for p in pairs], [p[1] for p in pairs]))
                        chunk_keys.append(ks)
                    for i, res in ex.run(fn, chunks):
                        if isinstance(res, BaseException):
                            res = [{columns[0]: k, "status": "error",
                                    "error": f"task failed: {_message(res)}"}
                                   for k in chunk_keys[i]]
                        for k, row in zip(chunk_keys[i], res):
                            row[columns[0]] = k              # the key asked for, as text
                            log.append(row)
                            ok = row.get("status") == "ok"
                            n_ok += ok
                            n_err += not ok
                            bar.update(row.get("status", "error"))
        finally:
            log.close()
            bar.close()
        final = SummaryLog(out / SUMMARY, columns).open()
        failures = [(str(k), str(r.get("error") or "error")) for k, r in final.items()
                    if r["status"] != "ok"]
        at_limit = [str(k) for k, r in final.items()
                    if r["status"] == "ok" and r.get("iteration_limit") == "true"]
    return BatchReport(out=out, summary=out / SUMMARY, total=len(keys),
                       skipped=len(keys) - len(run_keys), ran=n_ok + n_err, ok=n_ok,
                       errors=n_err, failed=len(failures), repaired=log.dropped,
                       seconds=time.perf_counter() - t0, workers=n_workers,
                       failures=failures, at_limit=at_limit)


def _remove_leftovers(out: Path) -> None:
    """Temporary files and folders of atomic writes that a killed run left behind
    (``.<name>.tmp-*``, ``.<name>.old-*``) in the batch folder and its results/."""
    import shutil
    for folder in (out, out / "results"):
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.name.startswith(".") and (".tmp-" in p.name or ".old-" in p.name):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)


def _auto_chunk(n: int, workers: int) -> int:
    """About 16 tasks per worker, at most 10 items per task."""
    return int(min(10, max(1, math.ceil(n / (16 * workers)))))


# ---------------------------------------------------------------------------------------
def validation_paths(pattern: str, names: dict[str, Path]) -> dict[str, Path]:
    """name -> absolute path of its validation dataset: ``pattern`` with ``{dataset}``
    replaced by the dataset folder's path and ``{name}`` by its name (a pattern with
    neither: one validation dataset for all). ProbcalError for an unknown placeholder, a
    folder that does not exist, or a dataset that would validate itself."""
    if not pattern.strip():
        raise ProbcalError(None, "--validation is empty: give a dataset folder or a pattern "
                                 "with {dataset} or {name}")
    out = {}
    for name, path in names.items():
        try:
            text = pattern.format(dataset=str(path), name=name)
        except (KeyError, IndexError, ValueError, AttributeError) as e:
            raise ProbcalError(None, f"--validation {pattern!r}: use {{dataset}} (the "
                                     f"dataset's path) or {{name}} (its folder name), "
                                     f"nothing else ({e})") from None
        v = Path(os.path.abspath(text))
        if v.resolve() == path.resolve():
            raise ProbcalError(path, f"--validation {pattern!r} names the dataset itself")
        if not v.is_dir():
            raise ProbcalError(v, f"validation dataset folder does not exist (--validation "
                                  f"{pattern!r} for {name})")
        out[name] = v
    return out


def dataset_names(datasets: Sequence[str | Path]) -> dict[str, Path]:
    """name (the folder's name) -> absolute path; ProbcalError if two share a name."""
    out: dict[str, Path] = {}
    for d in datasets:
        p = Path(os.path.abspath(d))
        name = p.name
        if not name or name in (SUMMARY, SETTINGS, LOCK, "results") or name.startswith("."):
            raise ProbcalError(d, f"cannot name a result folder {name!r} after this dataset")
        if name in out:
            if out[name] == p:
                raise ProbcalError(d, "given twice")
            raise ProbcalError(d, f"has the same folder name {name!r} as {out[name]}; result "
                                  f"folders are named after dataset folders, so rename one")
        out[name] = p
    return out


def batch_calibrate(datasets: Sequence[str | Path], out: str | Path, *, methods=None,
                    robust: str | None = None, robust_k: float | None = None,
                    max_iterations: int = 100, choices: dict | None = None,
                    validation: str | None = None, scheduler: str | None = None,
                    workers: int | None = None, chunk: int | None = 1,
                    retry_errors: bool = True, progress: bool = True) -> BatchReport:
    """Calibrate every dataset folder into ``out/<folder name>``; summary in
    ``out/summary.csv`` (columns :data:`CALIBRATE_COLUMNS`). ``choices``: the modelling
    choices as the command line's texts (keys of :data:`CHOICE_TEXTS`: model, prior,
    joint_sigma, deflection, gravity, folds, predictive_cv), each made on every dataset
    by cross-validation over its poses, or on its ``validation`` dataset: a pattern
    (:func:`validation_paths`, e.g. ``"{dataset}-holdout"``). See the module doc."""
    out = Path(out)
    if isinstance(datasets, (str, Path)):
        datasets = [datasets]            # one folder, not its path's characters
    names = dataset_names(datasets)
    missing = [p for p in names.values() if not p.exists()]
    if missing:                      # a typo: refused before the folder or Dask is touched
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise ProbcalError(missing[0], f"dataset folder does not exist{more}")
    files = [p for p in names.values() if not p.is_dir()]
    if files:
        raise ProbcalError(files[0], "is a file, not a dataset folder")
    from probcal.graph import METHODS, method_names
    methods = (method_names(methods) or None) if methods else None
    unknown = [m for m in methods or [] if m not in METHODS]
    if unknown:                      # before the folder records them as its settings
        raise ProbcalError(None, f"unknown method {', '.join(map(repr, unknown))} (use any "
                                 f"of {', '.join(METHODS)})")
    from probcal.calibration import check_robust
    check_robust(robust, robust_k)       # before the folder records them
    choices = choice_texts(validation=validation is not None, **(choices or {}))
    valid = {} if validation is None else validation_paths(validation, names)
    settings = {"methods": methods, "robust": robust, "robust_k": robust_k,
                "max_iterations": int(max_iterations)}
    if choices:                      # absent when none: older batch folders still match
        settings["choices"] = choices
    if validation is not None:       # likewise
        settings["validation"] = validation
    kwargs = {"methods": methods, "robust": robust, "robust_k": robust_k,
              "max_iterations": int(max_iterations), "choices": choices}

    def todo(name):
        v = {"validation": str(valid[name])} if name in valid else {}
        return str(names[name]), {"out": str((out / name).resolve()), **kwargs, **v}

    def complete(name, row):
        source = row.get("source")
        if source and Path(str(source)) != names[name]:
            raise ProbcalError(out / SUMMARY, f"already holds {name!r} calibrated from "
                                              f"{source}, not from {names[name]} (result "
                                              f"folders are named after dataset folders): "
                                              f"use another --out")
        return row["status"] != "ok" or is_complete_result(out / name)

    return _run(out, "calibrate", settings, CALIBRATE_COLUMNS, list(names), todo, complete,
                calibrate_dataset, scheduler=scheduler, workers=workers, chunk=chunk,
                retry_errors=retry_errors, progress=progress, label="batch calibrate")


def parse_seeds(text: str) -> list[int]:
    """Seeds from ``A:B`` (A..B-1, as a Python range), ``A:B:STEP``, ``N`` or ``a,b,c``."""
    try:
        if ":" in text:
            parts = [int(p) for p in text.split(":")]
            if len(parts) not in (2, 3):
                raise ValueError
            seeds = list(range(*parts))
        else:
            seeds = [int(p) for p in text.split(",")]           # an empty item: an error
    except ValueError:
        raise ProbcalError(None, f"seeds must be A:B, A:B:STEP or a comma-separated list of "
                                 f"integers, got {text!r}") from None
    if not seeds:
        raise ProbcalError(None, f"no seeds in {text!r}")
    if len(set(seeds)) != len(seeds):
        raise ProbcalError(None, f"seeds repeat in {text!r}")
    if min(seeds) < 0:
        raise ProbcalError(None, f"seeds must be >= 0, got {min(seeds)}")
    return seeds


def _check_options(simulate_options: dict, calibrate_options: dict) -> None:
    import inspect

    from probcal.calibration import calibrate
    from probcal.simulate import Options
    known = set(Options.__dataclass_fields__)
    unknown = sorted(set(simulate_options) - known)
    if unknown:
        raise ProbcalError(None, f"unknown simulate options {unknown} (known: "
                                 f"{', '.join(sorted(known))})")
    Options(**simulate_options).check()
    params = inspect.signature(calibrate).parameters
    allowed = {k for k, v in params.items() if v.kind == v.KEYWORD_ONLY}
    unknown = sorted(set(calibrate_options) - allowed)
    if unknown:
        raise ProbcalError(None, f"unknown calibrate options {unknown} (known: "
                                 f"{', '.join(sorted(allowed))})")
    from probcal.calibration import check_robust
    check_robust(calibrate_options.get("robust"), calibrate_options.get("robust_k"))


def seed_folder(out: str | Path, seed: int) -> Path:
    """Where ``--keep-results`` writes seed ``seed``'s result."""
    return Path(out) / "results" / f"seed-{int(seed):06d}"


def batch_simulate(arm: Arm, methods, out: str | Path, *, profile: str = "ideal",
                   seeds: Iterable[int] = range(100), simulate_options: dict | None = None,
                   calibrate_options: dict | None = None, keep_results: bool = False,
                   scheduler: str | None = None, workers: int | None = None,
                   chunk: int | None = None, retry_errors: bool = True,
                   progress: bool = True) -> BatchReport:
    """Monte Carlo: for each seed simulate (:func:`probcal.simulate.simulate`), calibrate,
    score against the truth; one row per seed in ``out/summary.csv`` (columns
    :func:`simulate_columns`). ``simulate_options``: :class:`probcal.simulate.Options`
    fields (e.g. ``poses``); ``calibrate_options``: keywords of
    :func:`probcal.calibration.calibrate` (robust, robust_k, max_iterations).
    ``chunk`` None: automatic. See the module doc for resuming."""
    from probcal.simulate import PROFILES, parse_methods
    out = Path(out)
    methods = parse_methods(methods)
    if profile not in PROFILES:
        raise ProbcalError(None, f"unknown profile {profile!r} (use one of: {', '.join(PROFILES)})")
    if isinstance(seeds, (int, np.integer)) or isinstance(seeds, str):
        raise ProbcalError(None, f"seeds must be a list or range of integers (parse_seeds "
                                 f"reads '0:100'), got {seeds!r}")
    bad = [s for s in seeds if isinstance(s, bool) or not isinstance(s, (int, np.integer))
           or s < 0]
    if bad:
        raise ProbcalError(None, f"seeds must be integers >= 0, got {bad[0]!r}")
    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds):
        raise ProbcalError(None, "seeds repeat")
    simulate_options = dict(simulate_options or {})
    calibrate_options = dict(calibrate_options or {})
    _check_options(simulate_options, calibrate_options)   # fail now, not once per seed
    if simulate_options.get("configurations") is not None:
        from probcal.simulate.experiment import planned_configurations
        if "open-loop" not in methods:
            raise ProbcalError(None, "configurations are open-loop poses, but the methods "
                                     "have no open-loop")
        planned_configurations(arm, simulate_options["configurations"])
    settings = {"arm": arm.to_dict(), "methods": methods, "profile": profile,
                "simulate_options": {k: (v.to_dict() if hasattr(v, "to_dict") else
                                         np.asarray(v).tolist() if k == "configurations"
                                         else v)
                                     for k, v in sorted(simulate_options.items())},
                "calibrate_options": dict(sorted(calibrate_options.items()))}
    kw = {"arm": arm, "methods": methods, "profile": profile,
          "simulate_options": simulate_options, "calibrate_options": calibrate_options}

    def todo(key):
        seed = int(key)
        return seed, {**kw, "keep": str(seed_folder(out, seed).resolve()) if keep_results else None}

    def complete(key, row):
        return row["status"] != "ok" or not keep_results or is_complete_result(
            seed_folder(out, int(key)))

    return _run(out, "simulate", settings, simulate_columns(arm), [str(s) for s in seeds],
                todo, complete, simulate_trial, scheduler=scheduler, workers=workers,
                chunk=chunk, retry_errors=retry_errors, progress=progress,
                label="batch simulate")
