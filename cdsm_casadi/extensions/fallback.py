"""What the ctypes evaluators need of CasADi: the in-process CasADi evaluator, the API of
:mod:`cdsm_casadi.evaluators.evaluator` where a generated library is missing (no compiler when it was
generated), and the parameters of new curves for a generated multi-curve evaluator.

Layer: extensions. :class:`CasadiEvaluator` rebuilds the DS (:class:`~cdsm_casadi.extensions.ds.CurveDS`,
and :class:`~cdsm_casadi.extensions.damping.VariableDampingDS` for a library with variable damping) from
the manifest and evaluates it in CasADi's virtual machine; :func:`multi_parameters` is the
CasADi part of :meth:`cdsm_casadi.evaluators.multi_evaluator.MultiEvaluator.set_curves` (bundles, far
curves, every slot's DS parameters). The ctypes evaluators reach both through their registry
(:data:`cdsm_casadi.evaluators.evaluator.FALLBACK_ENTRY_POINTS`, :func:`~cdsm_casadi.evaluators.evaluator.register_fallback`),
not by importing them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..curves.curve import BezierCurve, manifold_from_dict
from ..curves.phase_curve import PhaseCurve
from ..evaluators.evaluator import EvaluatorMismatch, check_curve, curve_document, next_phase, point_check
from ..symbolic.multi_graph import pruning_bounds, score_coefficients
from .damping import VariableDampingDS, schedule_from_dict
from .ds import CurveDS, ProjectionSettings
from .grouping import far_curves, resolve_bundles


def _projection_manifold(manifest: dict):
    d = manifest.get("projection_manifold")
    return None if d is None else manifold_from_dict(d)


def _phase_curve(vec):
    """PhaseCurve from its to_vector() (the fallback's copy of what prepare reads)."""
    ph = np.asarray(vec, dtype=float).ravel()
    Js = (len(ph) - 2) // 3
    return PhaseCurve(ph[Js + 1:2 * Js + 1], ph[2 * Js + 1:3 * Js + 1], ph[-1])


class CasadiEvaluator:
    """The same API on the in-process CasADi function (the no-compiler fallback)."""

    def __init__(self, directory, manifest: dict, canonicalize: bool = False, point_tol: float | None = None):
        self.directory, self.manifest = Path(directory), manifest
        self._point_kw = {"canonicalize": canonicalize,
                          "point_tol": point_check(manifest, point_tol, canonicalize).tol}
        curve = BezierCurve.from_dict(manifest["curve"])
        g = manifest["gains"]
        ph = manifest.get("phase")
        phase = _phase_curve(ph) if ph else None
        # with a phase layer its T is the duration (CurveDS takes one or the other)
        self._ds = CurveDS(curve, g["k_tc"], g["k_nc"], g["k_g"], g["duration"] if phase is None else 1.0,
                           ProjectionSettings(**manifest["projection"]),
                           extension=manifest.get("extension"), phase=phase, compile=False,
                           projection_manifold=_projection_manifold(manifest), **self._point_kw)
        self.point_shape = tuple(manifest["point_shape"])
        self.tangent_shape = tuple(manifest["tangent_shape"])
        self._vds = None
        if manifest.get("damping"):
            d = manifest["damping"]
            self._vds = VariableDampingDS(self._ds, schedule_from_dict(d["schedule"]), d["threshold"], compile=False)

    @property
    def _top(self):
        return self._vds if self._vds is not None else self._ds

    def set_damping(self, schedule=None, threshold=None):
        if self._vds is None:
            raise AttributeError("evaluator: this library has no variable damping")
        sch = self._vds.schedule
        if schedule is not None:
            if not hasattr(schedule, "to_dict"):
                raise EvaluatorMismatch("the CasADi fallback needs a schedule object, not a parameter vector")
            if schedule.to_dict().get("kind") != sch.to_dict().get("kind"):
                raise EvaluatorMismatch(f"schedule is {schedule.to_dict().get('kind')}, the library was built "
                                        f"for {sch.to_dict().get('kind')}")
            sch = schedule_from_dict(schedule.to_dict())
        thr = self._vds.threshold if threshold is None else threshold
        self._vds = VariableDampingDS(self._ds, sch, thr, compile=False)

    def damping(self, x):
        if self._vds is None:
            raise AttributeError("evaluator: this library has no variable damping")
        e = self._vds.evaluate(x)
        return {k: e[k] for k in ("D", "Df", "f", "dist", "s", "pi")}

    def set_curve(self, curve, **kw):
        src, doc = curve_document(curve)
        vec = check_curve(self.manifest, doc, src)
        c = BezierCurve.from_vector(self._ds.manifold, self.manifest["n_segments"], vec)
        g = {k: kw.get(k) or getattr(self._ds, k) for k in ("k_tc", "k_nc", "k_g", "duration")}
        ext = kw.get("extension") if kw.get("extension") is not None else self._ds.extension_request
        phase = kw.get("phase")
        if phase is None and self._ds.phase_curve is not None:
            if self.manifest.get("phase_source") == "timing":     # follow the new curve's timing
                phase = next_phase(self.manifest, doc, kw.get("duration") or self._ds.phase_curve.T)
            else:
                phase = self._ds.phase_curve
        if phase is not None and not hasattr(phase, "to_vector"):
            phase = _phase_curve(phase)
        if phase is not None:
            g["duration"] = 1.0     # the phase curve's T carries the duration
        self._ds = CurveDS(c, **g, projection=self._ds.layout.settings, compile=False, extension=ext,
                           phase=phase, projection_manifold=self._ds.projection_manifold, **self._point_kw)
        if self._vds is not None:
            self._vds = VariableDampingDS(self._ds, self._vds.schedule, self._vds.threshold, compile=False)

    def f(self, x):
        return self._top(x)

    __call__ = f

    def evaluate(self, x):
        e = self._top.evaluate(x)
        return {"f": e["Df"] if self._vds is not None else e["f"], "s": e["s"], "pi": e["pi"]}

    def phase(self, x):
        return self._ds.phase(x)

    def project(self, x):
        return self._ds.project(x)

    def f_batch(self, X):
        return self._top(np.asarray(X, dtype=float))

    def rollout(self, x0, dt, n_steps, **kw):
        return self._top.rollout(x0, dt, n_steps, **kw) if self._vds is None else self._top.rollout(x0, dt, n_steps)

    @property
    def params(self):
        return self._ds.param_vector.copy()


def multi_parameters(manifest: dict, curves: list, bundles="auto") -> tuple[np.ndarray, np.ndarray]:
    """(P, C) of a generated multi-curve evaluator (its manifest) for new curves (as many as it
    has; the evaluator checks that): the stacked DS parameters of the curves and of the far
    curves refitted to their bundles, and the coefficients C (score, goal slot, pruning bounds). Raises
    ``ValueError`` where the curves do not fit the library (manifold, goal, the number of
    bundles of several curves, segments and phase layers)."""
    man = manifest
    n_curves, n_far = int(man["n_curves"]), int(man["n_far"])
    point_shape = list(man["manifold"]["point_shape"])
    mo = man["multi_options"]
    for i, c in enumerate(curves):
        if not isinstance(c, BezierCurve) or c.manifold.name != man["manifold"]["name"] or \
                list(c.manifold.point_shape) != point_shape:
            raise ValueError(f"MultiEvaluator.set_curves: curve {i} is not a BezierCurve on "
                             f"{man['manifold']['name']}")
    goal = np.asarray(curves[0].end_point, dtype=float)
    M = curves[0].manifold
    for i, c in enumerate(curves):
        if not float(M.dist(goal, c.end_point)) <= 1e-6:
            raise ValueError(f"MultiEvaluator.set_curves: curve {i} does not end at curve 0's goal")
    b = resolve_bundles(M, curves, bundles)
    fb = [g for g in b if len(g) > 1] if n_far else []
    if len(fb) != n_far:
        raise ValueError(f"MultiEvaluator.set_curves: the new curves form {len(fb)} bundles of several "
                         f"curves, compiled for {n_far} far curves")
    slots = list(curves) + far_curves(M, curves, fb, int(mo["far_segments"]))
    dso = dict(man["ds_options"])
    proj = ProjectionSettings(**dso.pop("projection"))
    params, layouts = [], []
    for i, (c, slot) in enumerate(zip(slots, man["curves"])):
        opts = {**dso, "extension": slot["extension"]} if slot.get("extension") is not None else dso
        ds = CurveDS(c, k_tc=mo["k_tc"], k_nc=mo["k_nc"], k_g=mo["k_g"], projection=proj,
                     compile=False, **opts)
        if (c.n_segments, ds.layout.phase_segments) != (slot["n_segments"], slot["phase_segments"]):
            raise ValueError(f"MultiEvaluator.set_curves: slot {i} gets {c.n_segments} segments and a "
                             f"{ds.layout.phase_segments}-segment phase layer, compiled for "
                             f"{slot['n_segments']} and {slot['phase_segments']}")
        params.append(ds.parameters())
        layouts.append(ds.layout)
    Cf = np.vstack([score_coefficients(n_curves, n_far, mo["eps"], mo["reach"], mo["far_discount"]),
                    pruning_bounds(M, layouts, params)])
    return np.concatenate(params), Cf
