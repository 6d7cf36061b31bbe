"""Argument types shared by the subcommands (argparse ``type=`` callables)."""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from probcal.units import UnitError, Units


def _int_at_least(text: str, low: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"must be at least {low}, got {v}")
    return v


def positive_int(text: str) -> int:
    """An integer of at least 1."""
    return _int_at_least(text, 1)


def nonnegative_int(text: str) -> int:
    """An integer of at least 0 (a random seed)."""
    return _int_at_least(text, 0)


def units(text: str) -> Units:
    """``LENGTH,ANGLE`` such as ``mm,deg``."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected LENGTH,ANGLE such as mm,deg, got {text!r}")
    try:
        return Units(*parts)
    except UnitError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def positive_float(text: str) -> float:
    """A finite number above 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number above 0, got {text!r}")
    return v


def plan(args, arm):
    """``--configurations CSV`` (with ``--poses`` refused beside it) -> the plan's
    configurations (SI), read and checked against ``arm``'s limits; None when not given."""
    if args.configurations is None:
        return None
    from probcal.design import read_configurations
    from probcal.errors import ProbcalError
    from probcal.simulate.experiment import planned_configurations
    if args.poses is not None:
        raise ProbcalError(None, "--poses and --configurations: give one (the plan's rows "
                                 "are the poses)")
    q = planned_configurations(arm, read_configurations(args.configurations, arm),
                               file=args.configurations)
    from probcal.design import unit_hint
    hint = unit_hint(q, arm, args.configurations)
    if hint:
        import sys
        print(f"note: {hint}", file=sys.stderr)
    return q


def check_outputs(out, plot, inputs=()) -> None:
    """Before any work: ``--out`` (a CSV) and ``--plot`` (a PNG) may be written, are not
    one file, and overwrite none of the command's ``inputs`` ((name, path) pairs) nor a
    result's or dataset's own files; a DatasetError otherwise."""
    from probcal.dataset import check_not_input, check_output_file, check_png_target

    if plot:
        check_png_target(plot, "--plot", {"--out": out})
        check_not_input(plot, inputs, "--plot")
    if out:
        check_output_file(out)
        check_not_input(out, inputs)


def note_inside_folders(*paths) -> None:
    """On stderr, for each written path inside a probcal result or dataset folder: a
    later 'calibrate --out' or 'simulate --out' there refuses to replace the folder."""
    from probcal.dataset import folder_kind

    for path in paths:
        if not path:
            continue
        folder = Path(path).absolute().parent
        kind = folder_kind(folder)
        if kind is None:
            continue
        again = (f"'probcal calibrate --out {folder}'" if kind == "result" else
                 f"a new dataset written to {folder}")
        print(f"note: {path} is inside the probcal folder {folder}: {again} then refuses "
              f"to replace the folder (keep outputs beside it)", file=sys.stderr)


def print_and_write(outcome, out, plot) -> int:
    """Print ``outcome.text()``, write ``outcome.table_in_units()`` to ``out`` and
    ``outcome.plot`` to ``plot`` when given (atomically), saying so; 0."""
    from probcal.dataset import write_csv_atomic

    print(outcome.text())
    if out:
        write_csv_atomic(out, outcome.table_in_units())
        print(f"wrote {out}")
    if plot:
        outcome.plot(plot)
        print(f"wrote {plot}")
    note_inside_folders(out, plot)
    return 0
