"""Layer 2, curves: composite Bézier curves on a manifold and their fitting.

* ``curve`` — ``BezierCurve`` (evaluation, velocity, save/load, the C¹ chain);
* ``phase_curve`` — ``PhaseCurve``, a curve's timing and its closed-form inverse;
* ``fitting`` — ``fit_curve`` on the NLP factory ``cdsm_casadi.problems.curve_fit``;
* ``phase`` — ``fit_phase`` on ``cdsm_casadi.problems.phase_fit``.
"""
