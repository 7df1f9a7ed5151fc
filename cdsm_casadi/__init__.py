"""cdsm-casadi: curve-induced dynamical systems on manifolds, with CasADi and IPOPT.

Data flow::

    demos ─► manifolds ─► BezierCurve ─► fit_curve (IPOPT) ─► CurveDS ─► rollout / codegen

Public surface
--------------
Manifolds (``exp``, ``log``, ``dist``, ``sq_dist``, ``transport``, ``inner``, ``norm``,
``random_point``, ``random_tangent``, ``check_point``; base point first; numpy or CasADi):
    ``Euclidean(n)``, ``Sphere(n=2)``, ``SO3()``, ``SE3(length_scale)``, ``SPD(n)``
Curves:
    ``BezierCurve`` (composite quadratic Bézier on a manifold; ``curve(s)``, ``curve.velocity(s)``,
    ``save``/``load``), ``fit_curve(manifold, demos, n_segments, ...)``, ``FitError``
Dynamical system:
    ``CurveDS(curve, k_tc, k_nc, k_g)``: ``ds(x)``, ``ds.phase(x)``, ``ds.project(x)``,
    ``ds.rollout(x0, dt, n_steps)``, ``ds.lyapunov(x)``
Data:
    ``cdsm_casadi.datasets`` (LASA on S², the PUMA/LieFlows S² text format, synthetic demos)
"""
from . import datasets
from .curve import BezierCurve
from .ds import CurveDS, ProjectionSettings
from .fitting import FitError, fit_curve
from .manifolds import SE3, SO3, SPD, Euclidean, LieGroup, Manifold, Sphere

__version__ = "0.1.0"

__all__ = ["Manifold", "LieGroup", "Euclidean", "Sphere", "SO3", "SE3", "SPD",
           "BezierCurve", "fit_curve", "FitError", "CurveDS", "ProjectionSettings", "datasets"]
