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


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="probcal", description="Robot kinematic calibration with uncertainty.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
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
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(list(sys.argv[1:] if argv is None
                                                        else argv)))
    restore = _terminate_as_interrupt()
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()                  # a full disk shows here, not at exit
        return code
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
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as e:                    # e.g. the standard output on a full disk
        import os
        what = f"{e.filename}" if e.filename else "cannot write the standard output"
        print(f"probcal: error: {what}: {e.strerror or e}", file=sys.stderr)
        try:                                # drop what could not be written
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        return 2
    finally:
        restore()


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
