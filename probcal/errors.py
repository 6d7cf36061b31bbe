"""Errors that reach the user as one line: ``<file>: <what is wrong>``."""
from __future__ import annotations

from pathlib import Path


class ProbcalError(Exception):
    """A user-facing error; ``str(e)`` is a single line naming the file when there is one."""

    def __init__(self, file: str | Path | None, message: str):
        self.file = None if file is None else str(file)
        self.message = " ".join(str(message).split())
        super().__init__(self.message if self.file is None else f"{self.file}: {self.message}")

    def __reduce__(self):                   # picklable, so it crosses process pools (Dask)
        return (type(self), (self.file, self.message))


class DatasetError(ProbcalError):
    """A dataset file that is missing, malformed or inconsistent."""


class CalibrationError(ProbcalError):
    """Data that cannot be calibrated as asked (singular configuration, degenerate sweep, ...)."""


class ArgumentError(ProbcalError, ValueError):
    """A library argument outside what the function takes (also a ValueError, which
    callers may catch)."""
