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
    against the grid at every step: :mod:`cdsm_casadi.symbolic.rollout`), ``ds.lyapunov(x)``,
    ``ds.generate(directory, name)``; ``register_projection(manifold_cls, adapter_cls)``: what
    the projection needs of a manifold of yours (default: from its ``sq_dist``;
    :mod:`cdsm_casadi.symbolic.projection`)
Several curves (one goal; multimodal demos, each demo from its own start):
    ``group_demos(manifold, demos, n_groups=None)`` (discrete Fréchet, average linkage),
    ``fit_curves(manifold, demos, n_segments, groups="each" | list | "auto")``,
    ``select_curves(...)`` (the same, fewer curves where they reproduce the demos better),
    ``MultiCurveDS(curves, k_tc, k_nc, k_g)``: ``f``, ``evaluate`` (weights, phases),
    ``rollout``, ``lyapunov``, ``generate`` (C + ``MultiEvaluator`` with ``set_curves``)
Timing:
    ``fit_phase(curve, v_max=...)`` → ``PhaseCurve`` (re-time without changing the path);
    ``CurveDS(curve, phase=...)``
Variable damping (``cdsm_casadi.extensions.damping``):
    ``damping_matrices(curve, demos, d)`` (phase-indexed D_s from the demos' covariance),
    ``fit_damping_curve(s, D)`` → ``LogEuclideanSPDCurve``, ``LinearDiagonalDamping(n, 0.5, 2)``,
    ``VariableDampingDS(ds, schedule, threshold)``: x ↦ D(x) f(x), D = I on the curve
Passive control (``cdsm_casadi.extensions.passive``):
    ``PassiveController(ds, lambda1, lambda2, tank_max, tank_init)``: ``step(x, xdot, dt, tank)``
    → (wrench, ``TankState``, info); an energy tank (passivity of F_ext ↦ ẋ) and an energy budget
    (default ``ISO_UPPER_ARM_ENERGY`` = 1.5 J, ISO/TS 15066 upper arm); ``passive_step_function``,
    ``compiled_step`` (the tick in C)
Tracker guard (``cdsm_casadi.extensions.tracking``):
    ``TrackerGuard(TrackerSettings())``: camera keypoints → gated, filtered, rate-limited
    keypoints and a speed scale ρ (slow to a stop on a timeout, smooth resume);
    ``TwistBlend``: the desired twist continuous across curve jumps
Energy budget of a velocity-controlled robot (``cdsm_casadi.extensions.budget``):
    ``VelocityBudget(energy_max, human_mass)``: ``scale(twist, distance, inertia)`` → ρ ∈ (0, 1],
    the relative kinetic energy ½ μ |v|² of ρ ξ capped near the person (ISO/TS 15066 upper arm)
Human-aware timing (``cdsm_casadi.extensions.timing``):
    ``HumanAwareTiming(SeparationMonitor(SeparationSettings()))``: ``update(t, separation,
    robot_speed, v_h)`` → σ ∈ [0, 1] (ISO/TS 15066 speed and separation monitoring, C¹ profile);
    ẋ = σ f(x): the same path, re-timed; ``timed_rollout``
Deployment:
    ``load_evaluator(directory)`` (ctypes + numpy only: ``f``, ``f_batch``, ``rollout``,
    ``set_curve``)
Data:
    ``cdsm_casadi.frontends.datasets`` (LASA on S², the PUMA/LieFlows S² text format, synthetic demos)

Names are imported on first use, so ``load_evaluator`` works without CasADi installed.

Layers, one folder each (each imports only from those below it; docs/layout.md,
tests/test_layers.py)::

    7 frontends/   cli, skill (skill_common, skill_kinds), recordings, rosbag, report, plotting,
                   datasets, bench/; and sim, problems' scripts
    6 extensions/  ds (CurveDS), damping, passive, tracking, budget, timing, obstacles, fallback,
                   grouping, multi
    5 evaluators/  evaluator, multi_evaluator (ctypes + numpy)
    4 execution/   runtime, multi_runtime (in-process)  |  codegen, multi_codegen (C)
                                                          — neither side imports the other
    3 symbolic/    projection, ds_graph, rollout, multi_graph, multi_rollout
                                                          — CasADi Function factories
    2 curves/      phase_curve, curve, fitting, phase; problems.curve_fit / phase_fit
    1 geometry/    manifolds/, linalg
    0 core/        _ops, _layout, _io, messages, debris, checksum, progress, codegen_util, _build

One import path per module: ``cdsm_casadi.<folder>.<module>`` (``from
cdsm_casadi.extensions.ds import CurveDS``, ``python -m cdsm_casadi.frontends.cli``), and the
names below on the package itself (``cd.CurveDS``), imported on first use. The flat paths of
before the folders (``cdsm_casadi.ds``, ...) were never released and do not import.
"""
from __future__ import annotations

import importlib

from .core.messages import show

__version__ = "0.1.0"

#: module → its folder (layer), lowest layer first (the package's names below are looked up here)
LAYOUT = {
    "core": ("_ops", "_io", "_layout", "messages", "debris", "checksum", "progress", "codegen_util", "_build"),
    "geometry": ("linalg", "manifolds"),
    "curves": ("phase_curve", "curve", "fitting", "phase"),
    "symbolic": ("projection", "ds_graph", "rollout", "multi_graph", "multi_rollout"),
    "execution": ("runtime", "codegen", "multi_runtime", "multi_codegen"),
    "evaluators": ("evaluator", "multi_evaluator"),
    "extensions": ("ds", "damping", "passive", "tracking", "budget", "fallback", "grouping", "multi", "timing",
                   "obstacles"),
    "frontends": ("datasets", "plotting", "recordings", "rosbag", "report", "skill_common", "skill_kinds", "skill",
                  "cli", "bench"),
}
_PATH = {m: f"{folder}.{m}" for folder, mods in LAYOUT.items() for m in mods}

_NAMES = {
    "Manifold": "manifolds", "LieGroup": "manifolds", "Euclidean": "manifolds", "Sphere": "manifolds",
    "SO3": "manifolds", "SE3": "manifolds", "SPD": "manifolds",
    "BezierCurve": "curve", "fit_curve": "fitting", "FitError": "fitting",
    "CurveFileError": "_io", "MissingFileError": "_io",
    "CurveDS": "ds", "ProjectionSettings": "ds", "register_projection": "projection",
    "load_evaluator": "evaluator", "EvaluatorMismatch": "evaluator", "params_crc32": "checksum",
    "PhaseCurve": "phase", "fit_phase": "phase", "PhaseInfeasible": "phase",
    "VariableDampingDS": "damping", "LinearDiagonalDamping": "damping", "LogEuclideanSPDCurve": "damping",
    "fit_damping_curve": "damping", "damping_matrices": "damping",
    "PassiveController": "passive", "TankState": "passive", "ISO_UPPER_ARM_ENERGY": "passive",
    "TrackerGuard": "tracking", "TrackerSettings": "tracking", "TwistBlend": "tracking",
    "VelocityBudget": "budget",
    "ObstacleDS": "obstacles", "Ball": "obstacles", "Ellipsoid": "obstacles", "Box": "obstacles",
    "Capsule": "obstacles", "CapsuleUnion": "obstacles", "GeodesicDisc": "obstacles", "ToolAxisCone": "obstacles",
    "SeparationSettings": "timing", "SeparationMonitor": "timing", "HumanAwareTiming": "timing",
    "MultiCurveDS": "multi", "fit_curves": "multi", "select_curves": "multi", "group_demos": "grouping",
    "load_skill": "skill", "fit_skill": "skill", "read_recordings": "recordings",
}
#: the layers' folders, and the datasets (``cd.datasets.lasa_s2(...)``), as attributes
_PACKAGES = tuple(LAYOUT) + ("datasets",)

__all__ = sorted(_NAMES) + ["datasets"]


def __getattr__(name):
    if name in _NAMES:
        value = getattr(importlib.import_module(f".{_PATH[_NAMES[name]]}", __name__), name)
        globals()[name] = value
        return value
    if name in _PACKAGES:
        return importlib.import_module(f".{_PATH.get(name, name)}", __name__)
    raise AttributeError(f"module 'cdsm_casadi' has no attribute {show(name)}")


def __dir__():
    return sorted(set(globals()) | set(_NAMES) | set(_PACKAGES))
