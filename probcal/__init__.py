"""probcal: robot kinematic calibration with uncertainty (docs/index.md).

The library is in modules with one job each: ``probcal.dataset`` (read and write dataset
folders), ``probcal.calibration`` (``calibrate``), ``probcal.results`` (result folders),
``probcal.simulate``, ``probcal.selection``, ``probcal.analysis``, ``probcal.design``,
``probcal.batch``, ``probcal.online``; the command line is ``probcal.cli``. Importing
this package imports none of them.
"""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("probcal")
except PackageNotFoundError:            # run from a source tree that is not installed
    __version__ = "unknown"
