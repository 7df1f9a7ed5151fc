"""cdsm-casadi: curve-induced dynamical systems on manifolds, with CasADi and IPOPT.

Data flow::

    demos ─► manifolds ─► BezierCurve ─► fit_curve (IPOPT) ─► CurveDS ─► rollout / metrics
                                                                      └─► generate ─► C library
                                                                            └─► load_evaluator (ctypes)

Public surface
--------------
Manifolds (``exp``, ``log``, ``dist``, ``sq_dist``, ``transport``, ``inner``, ``norm``,
``random_point``, ``random_tangent``, ``check_point``; base point first; numpy or CasADi):
    ``Euclidean(n)``, ``Sphere(n=2)``, ``SO3()``, ``SE3(length_scale)``, ``SPD(n)``
Curves:
    ``BezierCurve`` (composite quadratic Bézier on a manifold; ``curve(s)``, ``curve.velocity(s)``,
    ``save``/``load``), ``fit_curve(manifold, demos, n_segments, ...)``, ``FitError``
Files:
    every ``save`` is atomic (temporary file in the same folder, then a rename); every ``load``
    raises ``CurveFileError`` (a ``ValueError``; ``MissingFileError`` for a missing file, also a
    ``FileNotFoundError``) naming the file, the key or line, and what was expected
Dynamical system:
    ``CurveDS(curve, k_tc, k_nc, k_g, projection_manifold=None)``: ``ds(x)``, ``ds.phase(x)``,
    ``ds.project(x)``, ``ds.rollout(x0, dt, n_steps)`` (warm-started projections, checked
    against the grid at every step: :mod:`cdsm_casadi.rollout`), ``ds.lyapunov(x)``,
    ``ds.generate(directory, name)``; ``register_projection(manifold_cls, adapter_cls)``: what
    the projection needs of a manifold of yours (default: from its ``sq_dist``;
    :mod:`cdsm_casadi.projection`)
Several curves (one goal; multimodal demos, each demo from its own start):
    ``group_demos(manifold, demos, n_groups=None)`` (discrete Fréchet, average linkage),
    ``fit_curves(manifold, demos, n_segments, groups="each" | list | "auto")``,
    ``MultiCurveDS(curves, k_tc, k_nc, k_g)``: ``f``, ``evaluate`` (weights, phases),
    ``rollout``, ``lyapunov``, ``generate`` (C + ``MultiEvaluator`` with ``set_curves``)
Timing:
    ``fit_phase(curve, v_max=...)`` → ``PhaseCurve`` (re-time without changing the path);
    ``CurveDS(curve, phase=...)``
Variable damping (``cdsm_casadi.damping``):
    ``damping_matrices(curve, demos, d)`` (phase-indexed D_s from the demos' covariance),
    ``fit_damping_curve(s, D)`` → ``LogEuclideanSPDCurve``, ``LinearDiagonalDamping(n, 0.5, 2)``,
    ``VariableDampingDS(ds, schedule, threshold)``: x ↦ D(x) f(x), D = I on the curve
Deployment:
    ``load_evaluator(directory)`` (ctypes + numpy only: ``f``, ``f_batch``, ``rollout``,
    ``set_curve``)
Data:
    ``cdsm_casadi.datasets`` (LASA on S², the PUMA/LieFlows S² text format, synthetic demos)

Names are imported on first use, so ``load_evaluator`` works without CasADi installed.

Layers (each imports only from those below it; README "What is where", tests/test_layers.py)::

    7 front ends   cli, skill, recordings, report, plotting, datasets, bench, sim, problems' scripts
    6 extensions   ds (CurveDS), damping, fallback, grouping, multi
    5 evaluator    evaluator, multi_evaluator (ctypes + numpy)
    4 execution    runtime, multi_runtime (in-process)  |  codegen, multi_codegen (C)
                                                          — neither side imports the other
    3 symbolic DS  projection, ds_graph, rollout, multi_graph, multi_rollout
                                                          — CasADi Function factories
    2 curves       phase_curve, curve, problems.curve_fit / phase_fit, fitting, phase
    1 geometry     manifolds, linalg
    0 foundation   _ops, _layout, _io, codegen_util, _build
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_NAMES = {
    "Manifold": "manifolds", "LieGroup": "manifolds", "Euclidean": "manifolds", "Sphere": "manifolds",
    "SO3": "manifolds", "SE3": "manifolds", "SPD": "manifolds",
    "BezierCurve": "curve", "fit_curve": "fitting", "FitError": "fitting",
    "CurveFileError": "_io", "MissingFileError": "_io",
    "CurveDS": "ds", "ProjectionSettings": "ds", "register_projection": "projection",
    "load_evaluator": "evaluator", "EvaluatorMismatch": "evaluator",
    "PhaseCurve": "phase", "fit_phase": "phase", "PhaseInfeasible": "phase",
    "VariableDampingDS": "damping", "LinearDiagonalDamping": "damping", "LogEuclideanSPDCurve": "damping",
    "fit_damping_curve": "damping", "damping_matrices": "damping",
    "MultiCurveDS": "multi", "fit_curves": "multi", "group_demos": "grouping",
    "load_skill": "skill", "fit_skill": "skill", "read_recordings": "recordings",
}
_MODULES = ("datasets", "manifolds", "curve", "fitting", "ds", "codegen", "evaluator", "plotting", "linalg",
            "phase", "damping", "multi", "grouping", "phase_curve", "ds_graph", "rollout", "runtime", "fallback",
            "projection")

__all__ = sorted(_NAMES) + ["datasets"]


def __getattr__(name):
    if name in _NAMES:
        value = getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'cdsm_casadi' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_NAMES) | set(_MODULES))
