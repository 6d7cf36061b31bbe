"""Synthetic datasets of the seed's three experiments with known truth.

:func:`simulate` (in :mod:`probcal.simulate.experiment`) runs open loop, CPA and JMM on an
arm under a profile of devices (:mod:`probcal.simulate.profiles`) and returns a
:class:`probcal.dataset.Dataset` with ``truth_arm`` and ``truth_frames``.
"""
from probcal.simulate.profiles import PROFILES

__all__ = ["METHODS", "Options", "PROFILES", "parse_methods", "simulate", "simulate_holdout"]
_EXPERIMENT = {"METHODS", "Options", "parse_methods", "simulate", "simulate_holdout"}


def __getattr__(name):
    """The experiment's names on first use (PEP 562), so that importing the profiles (the
    command-line parser does) does not import the whole simulator."""
    if name in _EXPERIMENT:
        from probcal.simulate import experiment
        return getattr(experiment, name)
    raise AttributeError(f"module 'probcal.simulate' has no attribute {name!r}")
