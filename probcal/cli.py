"""The ``probcal`` command: parse, call the library, print. No logic of its own.

Each subcommand lives in :mod:`probcal.commands` as a module with ``register(subparsers)``
(which sets ``func`` on its parser) and a ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import re
import sys

from probcal.errors import ProbcalError

COMMANDS = ("arms", "simulate", "calibrate", "evaluate", "predict", "compare", "model", "import",
            "batch", "design", "report")


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (the subcommands' parsers are of this class too)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand; ``only``: of that one alone (a known command name:
    the others' modules, and what they import, are not loaded)."""
    parser = _Parser(
        prog="probcal", description="Robot kinematic calibration with uncertainty.")
    from probcal import __version__
    parser.add_argument("--version", action="version", version=f"probcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in ((only,) if only in COMMANDS else COMMANDS):
        try:
            module = importlib.import_module(f"probcal.commands.{name.replace('-', '_')}_cmd")
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("probcal.commands."):
                continue  # command not installed in this build
            raise
        module.register(sub)
    return parser


_NEGATIVE = re.compile(r"^-\.?\d")


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--opt -0.05,0,0.1`` -> ``--opt=-0.05,0,0.1``: argparse reads a value that starts
    with '-' and is not a plain number (a list, a range such as ``-1:3``) as an option."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if (a.startswith("--") and "=" not in a and i + 1 < len(argv)
                and _NEGATIVE.match(argv[i + 1])):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv=None) -> int:
    # probcal's linear algebra is many small dense problems: BLAS threads only contend
    # (measured 30x slower under load). Respect a user's explicit setting.
    import os
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    # the command's module alone when it comes first; anything else (an option before it,
    # '--', an unknown name, --help) gets every command's parser
    parser = build_parser(argv[0] if argv and argv[0] in COMMANDS else None)
    args = parser.parse_args(_join_negative_values(argv))
    restore = _terminate_as_interrupt()
    try:
        code = _run(args)
    finally:
        restore()
    return _flushed(code)


def _run(args) -> int:
    """The command's exit status; probcal's errors and interruptions as one line."""
    import errno
    try:
        return int(args.func(args) or 0)
    except Terminated:
        print("probcal: terminated", file=sys.stderr)
        return 143
    except ProbcalError as e:
        print(f"probcal: error: {e}", file=sys.stderr)
        return 2
    except MemoryError:
        print("probcal: error: not enough memory for this run (fewer poses, candidates or "
              "seeds per run)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("probcal: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:                 # output piped into a command that stopped reading
        _drop_stdout()
        return 0
    except OSError as e:
        if e.filename:
            what = f"{e.filename}: "
        elif e.errno in (errno.ENOSPC, errno.EIO, getattr(errno, "EDQUOT", errno.ENOSPC)):
            what = "cannot write the standard output: "      # a print on a full disk
            _drop_stdout()
        else:
            what = ""
        print(f"probcal: error: {what}{e.strerror or e}", file=sys.stderr)
        return 2


def _flushed(code: int) -> int:
    """``code`` once the standard output is written out: a full disk is one line and exit
    2 (not a report from the interpreter at exit), a closed pipe is quiet."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _drop_stdout()
    except OSError as e:
        print(f"probcal: error: cannot write the standard output: {e.strerror or e}",
              file=sys.stderr)
        _drop_stdout()
        return 2
    return code


def _drop_stdout() -> None:
    """Point the standard output at /dev/null: what could not be written is dropped, so
    the interpreter's own flush at exit does not fail again."""
    import os
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass


class Terminated(BaseException):
    """SIGTERM, raised where the process is, so that cleanups run as for Ctrl-C (atomic
    writes remove their temporary files, a batch stops its workers)."""


def _terminate_as_interrupt():
    """Make SIGTERM raise :class:`Terminated` in the main thread; returns the undo."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise Terminated()

    old = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":
    sys.exit(main())
