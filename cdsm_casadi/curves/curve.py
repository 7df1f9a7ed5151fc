"""Composite quadratic Bézier curves on a manifold (the paper's section 4-A).

Segment j (0-based here) lives in the tangent space at its base point p_j with control points
w₁ = 0, w₂, w₃ and is mapped back by exp_{p_j} (Lie groups: p_j · Exp(·))::

    u_j(t) = 2(1 − t) t w₂ⱼ + t² w₃ⱼ,      γ_j(t) = exp_{p_j}(u_j(t)),   t ∈ [0, 1]

Global phase s ∈ [0, 1]: j = min(⌊sJ⌋, J − 1), t = sJ − j.  Continuity:
C⁰ p_{j+1} = exp_{p_j}(w₃ⱼ);  C¹ w₂,ⱼ₊₁ = d exp_{p_j}|_{w₃ⱼ}(w₃ⱼ − w₂ⱼ).

The C¹ condition uses the differential of exp, which is what makes dγ/ds continuous. The
paper writes it with parallel transport PT_{p_j→p_{j+1}}; the two agree on flat spaces and for
the component of w₃ − w₂ along w₃ (Gauss' lemma) but differ by curvature terms otherwise, so
the PT form leaves a kink of order ‖w₃‖·‖w₃ − w₂‖ on S², SO(3), SE(3) and SPD.
:func:`chain_segments` offers both (``c1="dexp"`` default, ``c1="transport"`` as the paper).

The flat parameter vector (see :meth:`BezierCurve.to_vector`) is the layout shared by the
fitting NLP and generated code: base points, then w₂, then w₃, each segment-major and
column-major (CasADi ``vec``) within a point.

Layer 2 (curves): imports geometry and :mod:`cdsm_casadi.curves.phase_curve` only.
"""
from __future__ import annotations

import dataclasses
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from ..core._io import (CurveFileError, atomic_write_json, check_format, get_int, get_key, get_number,
                  get_numbers, load_json)
from ..core._layout import from_cols as _from_cols
from ..core._layout import to_cols as _to_cols
from ..core._ops import is_casadi
from ..core.messages import show
from ..geometry.manifolds import SE3, SO3, SPD, Euclidean, Manifold, Sphere
from .phase_curve import PhaseCurve

_MANIFOLDS = {"Euclidean": Euclidean, "Sphere": Sphere, "SO3": SO3, "SE3": SE3, "SPD": SPD}


def flat_size(shape) -> int:
    return int(np.prod(shape))


def _sym(shape, name):
    return ca.SX.sym(name, *shape) if len(shape) == 2 else ca.SX.sym(name, shape[0])


def manifold_to_dict(m: Manifold) -> dict:
    d = {"type": type(m).__name__}
    d.update({f.name: getattr(m, f.name) for f in dataclasses.fields(m)})
    return d


def manifold_from_dict(d: dict, src=None, prefix: str = "manifold") -> Manifold:
    """The manifold of :func:`manifold_to_dict`'s ``d``. ``src`` (a file name) makes the errors
    :class:`CurveFileError` naming it and the key ``prefix``; without it they are ``ValueError``."""
    if src is None:
        if not isinstance(d, dict) or "type" not in d:
            raise ValueError(f"manifold must be a dict with a 'type' key, got {show(d)}")
        d = dict(d)
        kind = d.pop("type")
        if kind not in _MANIFOLDS:
            raise ValueError(f"unknown manifold type {show(kind)} (known: {sorted(_MANIFOLDS)})")
        return _MANIFOLDS[kind](**d)
    what = f"a manifold, one of {sorted(_MANIFOLDS)}"
    kind = get_key(d, "type", src, what, str, "a manifold name", prefix)
    if kind not in _MANIFOLDS:
        raise CurveFileError(f"{src}: '{prefix}.type' is {show(kind)}, an unknown manifold (expected one of "
                             f"{sorted(_MANIFOLDS)})", src)
    names = [f.name for f in dataclasses.fields(_MANIFOLDS[kind])]
    extra = sorted(set(d) - {"type", *names})
    if extra:
        raise CurveFileError(f"{src}: '{prefix}' has key(s) {extra} that {kind} does not take "
                             f"(expected {['type', *names]})", src)
    kw = {k: v for k, v in d.items() if k != "type"}
    for k, v in kw.items():
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise CurveFileError(f"{src}: '{prefix}.{k}' is {show(v)}, expected a number", src)
    try:
        return _MANIFOLDS[kind](**kw)
    except (TypeError, ValueError) as exc:
        raise CurveFileError(f"{src}: '{prefix}' {kw} is not a valid {kind} ({exc})", src) from None


def curve_from_file_dict(d, src, prefix: str = "") -> "BezierCurve":
    """A :class:`BezierCurve` from a dict read from the file ``src``, every key checked:
    errors are :class:`CurveFileError` naming ``src`` and the key (under ``prefix``, for a curve
    nested in another document)."""
    what = "a cdsm-bezier-curve file" if not prefix else f"a cdsm-bezier-curve under '{prefix}'"
    key = lambda k: f"{prefix}.{k}" if prefix else k  # noqa: E731
    check_format(d, src, "cdsm-bezier-curve", prefix=prefix)
    version = d.get("version", 1)
    if version != 1 or isinstance(version, bool):
        raise CurveFileError(f"{src}: '{key('version')}' is {show(version)}, expected 1 (the version this "
                             f"library reads)", src)
    M = manifold_from_dict(get_key(d, "manifold", src, what, dict, "an object", prefix), src, key("manifold"))
    J = get_int(d, "n_segments", src, what, minimum=1, prefix=prefix)
    n = BezierCurve.param_size(M, J)
    params = get_numbers(d, "params", src, what, n, f"for {M.name} with {J} segments", prefix=prefix)
    try:
        curve = BezierCurve.from_vector(M, J, params)
    except ValueError as exc:
        raise CurveFileError(f"{src}: '{key('params')}' are not a curve on {M.name} ({exc})", src) from None
    if d.get("timing") is None:
        return curve
    t = get_key(d, "timing", src, what, dict, "an object {w2, w3, T}", prefix)
    tk = key("timing")
    w2 = get_numbers(t, "w2", src, what, prefix=tk)
    w3 = get_numbers(t, "w3", src, what, len(w2), "(as many as 'w2')", prefix=tk)
    T = get_number(t, "T", src, what, positive=True, prefix=tk)
    try:
        return curve.with_timing(PhaseCurve(w2, w3, T))
    except ValueError as exc:
        raise CurveFileError(f"{src}: '{tk}' is not a phase curve ({exc})", src) from None


@dataclass(frozen=True, eq=False)
class BezierCurve:
    """A composite quadratic Bézier curve on ``manifold`` with J = ``n_segments`` segments.

    Attributes
    ----------
    base_points : (J, *point_shape) array, the p_j
    w2, w3 : (J, *tangent_shape) arrays, control points in T_{p_j}
    info : fit diagnostics (not part of the curve's identity)
    timing : optional :class:`~cdsm_casadi.curves.phase.PhaseCurve`, the demos' own timing along the
        curve (set by ``fit_curve`` when it trims the demos' rest at the start); ``CurveDS``
        uses it as its phase layer by default. Saved with the curve.
    """

    manifold: Manifold
    base_points: np.ndarray
    w2: np.ndarray
    w3: np.ndarray
    info: dict = field(default_factory=dict, compare=False, repr=False)
    timing: PhaseCurve | None = field(default=None, repr=False)

    def __post_init__(self):
        M = self.manifold
        if self.timing is not None and not isinstance(self.timing, PhaseCurve):
            raise ValueError(f"BezierCurve: timing must be a PhaseCurve or None, got {type(self.timing).__name__}")
        bp = np.asarray(self.base_points, dtype=float)
        w2 = np.asarray(self.w2, dtype=float)
        w3 = np.asarray(self.w3, dtype=float)
        if bp.ndim != 1 + len(M.point_shape) or bp.shape[1:] != tuple(M.point_shape):
            raise ValueError(f"BezierCurve: base_points must be (J, {M.point_shape}), got {bp.shape}")
        J = bp.shape[0]
        if J < 1:
            raise ValueError("BezierCurve: need at least one segment")
        for name, w in (("w2", w2), ("w3", w3)):
            if w.shape != (J,) + tuple(M.tangent_shape):
                raise ValueError(f"BezierCurve: {name} must be {(J,) + tuple(M.tangent_shape)}, got {w.shape}")
            if not np.all(np.isfinite(w)):
                raise ValueError(f"BezierCurve: {name} has non-finite entries")
        M.check_point(bp)
        object.__setattr__(self, "base_points", bp)
        object.__setattr__(self, "w2", w2)
        object.__setattr__(self, "w3", w3)

    def with_timing(self, timing: PhaseCurve | None) -> "BezierCurve":
        """The same curve with another timing (None: uniform phase)."""
        return dataclasses.replace(self, timing=timing, info=dict(self.info))

    # -- structure -------------------------------------------------------------------------
    @property
    def n_segments(self) -> int:
        return self.base_points.shape[0]

    @property
    def segments(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per segment (p_j, w₂ⱼ, w₃ⱼ)."""
        return [(self.base_points[j], self.w2[j], self.w3[j]) for j in range(self.n_segments)]

    @property
    def end_point(self) -> np.ndarray:
        return self.manifold.exp(self.base_points[-1], self.w3[-1])

    @property
    def start_point(self) -> np.ndarray:
        return self.base_points[0].copy()

    # -- flat parameter vector ---------------------------------------------------------
    @staticmethod
    def param_size(manifold: Manifold, n_segments: int) -> int:
        return n_segments * (flat_size(manifold.point_shape) + 2 * flat_size(manifold.tangent_shape))

    def to_vector(self) -> np.ndarray:
        M = self.manifold
        return np.concatenate([_to_cols(self.base_points, M.point_shape).ravel(),
                               _to_cols(self.w2, M.tangent_shape).ravel(),
                               _to_cols(self.w3, M.tangent_shape).ravel()])

    @classmethod
    def from_vector(cls, manifold: Manifold, n_segments: int, vec, info=None) -> "BezierCurve":
        vec = np.asarray(vec, dtype=float).ravel()
        J, npt, ntg = n_segments, flat_size(manifold.point_shape), flat_size(manifold.tangent_shape)
        if vec.size != cls.param_size(manifold, J):
            raise ValueError(f"BezierCurve.from_vector: expected {cls.param_size(manifold, J)} "
                             f"parameters for {J} segments on {manifold.name}, got {vec.size}")
        a, b = J * npt, J * (npt + ntg)
        return cls(manifold,
                   _from_cols(vec[:a].reshape(J, npt), manifold.point_shape),
                   _from_cols(vec[a:b].reshape(J, ntg), manifold.tangent_shape),
                   _from_cols(vec[b:].reshape(J, ntg), manifold.tangent_shape),
                   info=dict(info or {}))

    # -- evaluation ----------------------------------------------------------------------
    def _locate(self, s):
        J = self.n_segments
        s = np.asarray(s, dtype=float)
        if not np.all(np.isfinite(s)):
            raise ValueError("BezierCurve: phase s has non-finite entries")
        s = np.clip(s, 0.0, 1.0)
        j = np.minimum(np.floor(s * J).astype(int), J - 1)
        return s, j, s * J - j

    def __call__(self, s):
        """γ(s). numpy s of any shape → (*s.shape, *point_shape); CasADi scalar s → symbolic point."""
        if is_casadi(s):
            return self.symbolic(s)[0]
        s, j, t = self._locate(s)
        u = self._u(j, t)
        return self.manifold.exp(self.base_points[j], u)

    def velocity(self, s):
        """dγ/ds at γ(s), in T_{γ(s)} (Lie groups: body frame); right derivative at joints."""
        if is_casadi(s):
            return self.symbolic(s)[1]
        s, j, t = self._locate(s)
        J = self.n_segments
        tt = t[..., None] if len(self.manifold.tangent_shape) == 1 else t[..., None, None]
        du = J * (2.0 * (1.0 - 2.0 * tt) * self.w2[j] + 2.0 * tt * self.w3[j])
        return self.manifold.dexp(self.base_points[j], self._u(j, t), du)

    def _u(self, j, t):
        tt = t[..., None] if len(self.manifold.tangent_shape) == 1 else t[..., None, None]
        return 2.0 * (1.0 - tt) * tt * self.w2[j] + tt * tt * self.w3[j]

    def symbolic(self, s, params=None):
        """(γ(s), dγ/ds) as CasADi expressions of a scalar phase ``s``.

        ``params`` (the flat vector layout of :meth:`to_vector`, e.g. an ``SX``/``MX`` symbol)
        replaces this curve's numbers, so a generated function can take a re-fitted curve.
        """
        return symbolic_eval(self.manifold, self.n_segments, s,
                             self.to_vector() if params is None else params)

    # -- persistence ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"format": "cdsm-bezier-curve", "version": 1,
                "manifold": manifold_to_dict(self.manifold), "n_segments": self.n_segments,
                "params": self.to_vector().tolist(),
                "timing": None if self.timing is None else {
                    "w2": self.timing.w2.tolist(), "w3": self.timing.w3.tolist(), "T": self.timing.T}}

    def save(self, path) -> Path:
        """Write JSON (floats round-trip exactly through ``repr``), atomically: a temporary file
        in the same folder renamed over ``path``, so a failed save leaves the old file intact."""
        path = Path(path)
        atomic_write_json(path, self.to_dict(), allow_nan=False)
        return path

    @classmethod
    def from_dict(cls, d: dict) -> "BezierCurve":
        """The curve of :meth:`to_dict`; raises ``ValueError`` (:class:`CurveFileError`) naming
        the bad or missing key."""
        return curve_from_file_dict(d, "BezierCurve.from_dict")

    @classmethod
    def load(cls, path) -> "BezierCurve":
        """Read a file written by :meth:`save`. Raises :class:`CurveFileError` (a ``ValueError``;
        ``MissingFileError``, also a ``FileNotFoundError``, for a missing file) naming the file and
        the key or line that is wrong, and what was expected."""
        return curve_from_file_dict(load_json(path, "a cdsm-bezier-curve file"), os.fspath(path))


def next_segment(manifold: Manifold, p, w2, w3, c1: str = "dexp"):
    """(p_{j+1}, w₂,ⱼ₊₁) from segment j's (p_j, w₂ⱼ, w₃ⱼ) by the C⁰ and C¹ conditions."""
    pn = manifold.exp(p, w3)
    if c1 == "dexp":
        return pn, manifold.dexp(p, w3, w3 - w2)
    if c1 == "transport":
        return pn, manifold.transport(p, pn, w3 - w2)
    raise ValueError(f"c1 must be 'dexp' or 'transport', got {show(c1)}")


def chain_segments(manifold: Manifold, p0, w2_0, w3s, c1: str = "dexp"):
    """Base points and w₂ of all segments from p₀, w₂,₀ and the w₃ⱼ, continuous by construction.

    Works on numpy or CasADi inputs; returns lists (p_j), (w₂ⱼ).
    """
    ps, w2s = [p0], [w2_0]
    for j in range(len(w3s) - 1):
        pn, w2n = next_segment(manifold, ps[j], w2s[j], w3s[j], c1)
        ps.append(pn)
        w2s.append(w2n)
    return ps, w2s


def curve_blocks(manifold: Manifold, n_segments: int, params):
    """(P (npt, J), W2 (ntg, J), W3 (ntg, J)): the columns p_j, w₂ⱼ, w₃ⱼ of a flat CasADi curve
    vector (the :meth:`BezierCurve.to_vector` layout)."""
    J = n_segments
    npt, ntg = flat_size(manifold.point_shape), flat_size(manifold.tangent_shape)
    a, b = J * npt, J * (npt + ntg)
    return (ca.reshape(params[:a], npt, J), ca.reshape(params[a:b], ntg, J),
            ca.reshape(params[b:], ntg, J))


def symbolic_eval(manifold: Manifold, n_segments: int, s, params):
    """(γ(s), dγ/ds) for a CasADi phase ``s`` and flat curve parameters ``params``.

    The segment is selected by one-hot weights (linear in the parameters), so the graph has
    one exp and one derivative regardless of J; s is clamped to [0, 1].
    """
    M, J = manifold, n_segments
    if not is_casadi(params):
        params = ca.DM(np.asarray(params, dtype=float).ravel())
    s = ca.fmin(ca.fmax(s, 0.0), 1.0)
    P, W2, W3 = curve_blocks(M, J, params)
    sj = s * J
    idx = ca.fmin(ca.floor(sj), J - 1)
    onehot = ca.vertcat(*[idx == j for j in range(J)])
    p, w2, w3 = ca.mtimes(P, onehot), ca.mtimes(W2, onehot), ca.mtimes(W3, onehot)
    t = sj - idx
    u = 2 * (1 - t) * t * w2 + t * t * w3
    du = J * (2 * (1 - 2 * t) * w2 + 2 * t * w3)
    shp = lambda v, sh: ca.reshape(v, *sh) if len(sh) == 2 else v  # noqa: E731
    x = M.exp(shp(p, M.point_shape), shp(u, M.tangent_shape))
    v = M.dexp(shp(p, M.point_shape), shp(u, M.tangent_shape), shp(du, M.tangent_shape))
    return x, v
