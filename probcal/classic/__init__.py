"""The seed paper's closed-form calibrations: circle point analysis and Jacobian measurement.

Each gives every joint's screw axis directly (no iteration over the arm model) and then
DH parameters via :func:`probcal.model.lines.lines_to_arm`; the factor-graph solvers use
them as initial values.

Limits of the closed forms (the graph, ``probcal.calibration.calibrate``, has none of them):
- axes that are nearly parallel (puma560's j2 and j3, 0.1 deg apart after manufacturing)
  are converted as skew lines, so their DH ``d`` follow the far-off common normal and are
  noise-dominated (an audit: +-0.22 m from JMM, +-1.6 mm from CPA) although the result
  lists them as determined; the graph holds one and marks the other combined;
- the 5-DOF JMM pseudoinverse is plain least squares in raw units, not weighted by the
  sensors' noise (docs/methods.md).
"""
from probcal.classic.cpa import (CPAResult, SweepFit, combine_axes, cpa_calibrate, fit_circle,
                                 fit_line, fit_sweep)
from probcal.classic.jmm import (JacobianFit, JMMResult, ScrewAxes, difference_trials,
                                 jacobian_from_velocities, jacobian_from_wrenches,
                                 jacobian_to_axes, jmm_calibrate)

__all__ = ["CPAResult", "SweepFit", "combine_axes", "cpa_calibrate", "fit_circle", "fit_line",
           "fit_sweep", "JacobianFit", "JMMResult", "ScrewAxes", "difference_trials",
           "jacobian_from_velocities", "jacobian_from_wrenches", "jacobian_to_axes",
           "jmm_calibrate"]
