"""cdsm-casadi: curve-induced dynamical systems on manifolds, with CasADi and IPOPT.

Data flow::

    demos ─► manifolds ─► BezierCurve ─► fit_curve (IPOPT) ─► CurveDS ─► rollout / codegen

Public surface
--------------
Manifolds: ``Euclidean``, ``Sphere``, ``SO3``, ``SE3``, ``SPD`` (all share ``exp``, ``log``,
``dist``, ``sq_dist``, ``transport``, ``inner``, ``norm``, ``random_point``, ``random_tangent``,
``check_point``; base point first).
"""
from .manifolds import SE3, SO3, Euclidean, LieGroup, Manifold, Sphere

__version__ = "0.1.0"

__all__ = ["Manifold", "LieGroup", "Euclidean", "Sphere", "SO3", "SE3"]
