"""Synthetic datasets of the seed's three experiments with known truth.

:func:`simulate` (in :mod:`probcal.simulate.experiment`) runs open loop, CPA and JMM on an
arm under a profile of devices (:mod:`probcal.simulate.profiles`) and returns a
:class:`probcal.dataset.Dataset` with ``truth_arm`` and ``truth_frames``.
"""
from probcal.simulate.experiment import (METHODS, Options, parse_methods, simulate,
                                         simulate_holdout)
from probcal.simulate.profiles import PROFILES

__all__ = ["METHODS", "Options", "PROFILES", "parse_methods", "simulate", "simulate_holdout"]
