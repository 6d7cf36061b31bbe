"""The seed paper's closed-form calibrations: circle point analysis and Jacobian measurement.

Each gives every joint's screw axis directly (no iteration over the arm model) and then
DH parameters via :func:`probcal.model.lines.lines_to_arm`; the factor-graph solvers use
them as initial values.

Limits of the closed forms (the graph, ``probcal.calibration.calibrate``, has none of them):
- a DH link whose nominal axes are parallel (puma560's j2 and j3; ``nominally_parallel``)
  is converted as parallel while the fitted axes are within 2 deg of it (``lines_to_arm``'s
  ``parallel`` and ``hayati_angle``): its d is the nominal's and, with the next d, listed
  undetermined (only their sum is fixed). The skew common normal of axes 1 deg apart (the
  1993 CPA's servo deflection) lies tens of metres away. The tilt is kept only about the
  common x, so the next axis is reproduced to about its angle times its distance from
  that normal;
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
