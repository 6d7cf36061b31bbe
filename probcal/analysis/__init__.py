"""Analysis of calibration results: accuracy metrics (psi_l, psi_a, held-out errors)."""

__all__ = ["error_summary", "heldout_errors", "parameter_errors", "psi_a", "psi_l"]


def __getattr__(name):
    """The metrics on first use (PEP 562): importing a submodule such as
    ``probcal.analysis.observability`` (the command-line parser does) stays light."""
    if name in __all__:
        from probcal.analysis import metrics
        return getattr(metrics, name)
    raise AttributeError(f"module 'probcal.analysis' has no attribute {name!r}")
