"""What the closest-point projection needs of a manifold (layer 3, the symbolic DS).

A manifold (:mod:`cdsm_casadi.geometry.manifolds`) describes a space by its maps only. The DS's
closest-point projection asks more of it: a cheap quantity ordered like the distance for the
grid scan, the features that let the grid samples' part of it be precomputed, a metric of that
quantity for the warm rollout's bounded check, the Newton objective, and whether its exact
second derivative is affordable. That is this layer's own protocol,
:class:`ProjectionManifold`, and a manifold meets it through an *adapter*:

* :class:`ManifoldProjection` — the default, derived from the maps alone (``sq_dist``): what a
  user's manifold with no adapter of its own gets;
* :class:`SphereProjection` (−x·y, the chordal metric, the closed-form Newton derivatives),
  :class:`SO3Projection` (−|q·q'|), :class:`SE3Projection` (a product-metric stand-in),
  :class:`SPDProjection` (the Stein divergence; Gauss–Newton steps and the field's maps from
  one Jacobi eigen-decomposition with Daleckii–Krein derivatives);
* :func:`register_projection` (manifold class → adapter class; a subclass inherits its base's
  adapter) and :func:`projection_for` (the adapter of a manifold instance, cached);
* :func:`has_proximity_metric`, :func:`closed_segment_derivatives` — which of an adapter's
  hooks still describe the functions they were derived from.

An adapter wraps one manifold instance (``adapter.manifold``) and is immutable and hashable like
it. ``tests/test_layers.py`` checks that the manifolds define none of these hooks.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from ..core._ops import backend, polyval
from ..core.messages import show
from ..geometry import linalg as la
from ..geometry.manifolds import SE3, SO3, SPD, Manifold, Sphere

#: the hooks a :class:`ProjectionManifold` has beyond the manifold's maps (none of them is
#: defined in :mod:`cdsm_casadi.geometry.manifolds`)
HOOKS = ("proximity", "proximity_features", "proximity_metric", "proximity_from_features",
         "projection_objective", "projection_segment_derivatives", "exact_projection_hessian",
         "field_maps")


@runtime_checkable
class ProjectionManifold(Protocol):
    """The projection protocol: a manifold as the closest-point projection sees it.

    ``manifold`` gives the maps (``exp``, ``log``, ``dexp``, ``transport``, ``norm``,
    ``sq_dist``, ``dist_residual`` for the Gauss–Newton model, the shapes,
    ``injectivity_radius``, ``symbolic_call_nodes``); the rest is the projection's own. An
    adapter may also have the closed form ``projection_segment_derivatives(x, p, w2, w3, t,
    inv_len)`` → (φ, dφ/ds, d²φ/ds²) on one segment (see :class:`SphereProjection`; the third
    is the Gauss–Newton curvature where ``closed_segment_mode`` is "gauss-newton", see
    :class:`SPDProjection`), and ``field_maps(x, π, v)`` → (transport(π, x, v), log(x, π)).
    """

    manifold: Manifold
    #: exact second derivatives of the objective are affordable (else Gauss–Newton/secant steps)
    exact_projection_hessian: bool

    def proximity(self, x, y):
        """A cheap quantity ordered like ``dist(x, y)`` (smaller is closer)."""

    def proximity_features(self, x):
        """Features of a point from which :meth:`proximity_from_features` compares two points."""

    def proximity_from_features(self, fx, fy):
        """The proximity of the two points behind two feature vectors (the grid scan's comparison)."""

    def proximity_metric(self, p):
        """The distance as a function of a proximity value, or None (the bounded warm check)."""

    def projection_objective(self, x, y):
        """A function of d(x, y) with the same minimisers as ½ d² (the Newton objective)."""


@dataclass(frozen=True)
class ManifoldProjection:
    """The projection hooks derived from a manifold's maps: proximity ``sq_dist``, objective
    ½ ``sq_dist``, the point itself as its features, the geodesic distance as the metric.

    Subclass it for a cheaper closed form and :func:`register_projection` the subclass."""

    manifold: Manifold
    #: False where exact second derivatives of the distance are very large graphs (SPD's matrix
    #: logarithm): the DS projection then takes Gauss–Newton/secant steps instead.
    exact_projection_hessian = True
    #: the Newton mode whose third derivative ``projection_segment_derivatives`` gives, where an
    #: adapter has that closed form ("exact": d²φ/ds²; "gauss-newton": the Gauss–Newton model's)
    closed_segment_mode = "exact"

    def proximity(self, x, y):
        """A cheap quantity ordered like ``dist(x, y)`` (smaller is closer).

        Used to pick the nearest of many curve samples; default ``sq_dist``.
        """
        return self.manifold.sq_dist(x, y)

    def projection_objective(self, x, y):
        """A smooth function of y, strictly increasing in dist(x, y), minimised by the projection's
        Newton steps (same minimisers as ½ d², cheaper where one exists). Default ½ sq_dist."""
        ops, (x, y) = backend(x, y)
        return 0.5 * self.manifold.sq_dist(x, y)

    def proximity_features(self, x):
        """Features of a point for the nearest-sample search: a flat vector (numpy ``(..., m)``,
        CasADi ``(m, 1)``). Curve samples' features are precomputed once; a query computes its
        own once, then :meth:`proximity_from_features` compares it with every sample."""
        ops, (x,) = backend(x)
        if ops.name == "casadi":
            return ca.vec(x)
        k = len(self.manifold.point_shape)
        return x.reshape(x.shape[:x.ndim - k] + (-1,)) if k == 1 else \
            np.swapaxes(x, -1, -2).reshape(x.shape[:x.ndim - k] + (-1,))

    def proximity_metric(self, p):
        """A function of :meth:`proximity_from_features`' value that is a metric (it obeys the
        triangle inequality) and grows with it, or ``None`` when none is known.

        Warm-started rollouts use it to bound the proximities of far curve samples from an
        earlier query point instead of recomputing them (:mod:`cdsm_casadi.symbolic.rollout`); ``None``
        makes them recompute every sample at every check. Default: √(sq_dist), the geodesic
        distance, where the proximity is the default one (``sq_dist``); ``None`` for a subclass
        that redefines the proximity without redefining this.
        """
        if type(self).proximity is ManifoldProjection.proximity and \
                type(self).proximity_from_features is ManifoldProjection.proximity_from_features:
            ops, (p,) = backend(p)
            return ops.sqrt(ops.fabs(p))
        return None

    def field_maps(self, x, pi, v):
        """(transport(π, x, v), log(x, π)): the two maps of the DS field at a query x with
        projection π and curve velocity v ∈ T_π (:func:`~cdsm_casadi.symbolic.ds_graph.ds_field`).
        Default: the manifold's own maps; an adapter may compute both at once."""
        M = self.manifold
        return M.transport(pi, x, v), M.log(x, pi)

    def proximity_from_features(self, fx, fy):
        """Default: :meth:`proximity` of the points the features are."""
        ops, (fx, fy) = backend(fx, fy)
        shape = self.manifold.point_shape
        if len(shape) == 2 and ops.name == "casadi":
            fx, fy = ca.reshape(fx, *shape), ca.reshape(fy, *shape)
        elif len(shape) == 2:
            fx = np.swapaxes(fx.reshape(fx.shape[:-1] + shape[::-1]), -1, -2)
            fy = np.swapaxes(fy.reshape(fy.shape[:-1] + shape[::-1]), -1, -2)
        return self.proximity(fx, fy)


# C(z) = cos√z, S(z) = sin√z/√z = Σ (−z)^k/(2k+1)! and S', S'' as Taylor series in z, used by
# SphereProjection.projection_segment_derivatives where z = θ² < _EPS_SEG (first dropped terms
# < 1e-18 there)
_EPS_SEG = 1e-1
_COS_Z = [(-1) ** k / math.factorial(2 * k) for k in range(9)]
_SINC_Z = [(-1) ** k / math.factorial(2 * k + 1) for k in range(9)]
_DSINC_Z = [(-1) ** k * k / math.factorial(2 * k + 1) for k in range(1, 11)]
_DDSINC_Z = [(-1) ** k * k * (k - 1) / math.factorial(2 * k + 1) for k in range(2, 14)]


@dataclass(frozen=True)
class SphereProjection(ManifoldProjection):
    """Sⁿ: proximity −x·y, objective −x·y = −cos d, the chordal metric, and the Newton step's
    derivatives on one segment in closed form."""

    def projection_objective(self, x, y):
        """−x·y = −cos d(x, y): smooth, same minimisers as d², no arccos/log (short of the antipode)."""
        ops, (x, y) = backend(x, y)
        return -ops.dot(x, y)

    def projection_segment_derivatives(self, x, p, w2, w3, t, inv_len):
        """(φ, dφ/ds, d²φ/ds²) of φ = −x·exp_p(u), u = 2(1−t)t w2 + t² w3, t = (s − k0) · inv_len,
        in closed form: with z = u·u, C = cos√z, S = sin√z/√z, φ = −(x·p) C(z) − (x·u) S(z),
        and C' = −S/2, S' = (C − S)/2z, S'' = −(S/2 + 3S')/2z (Taylor series at small z).
        The same values as forward differentiation of :meth:`projection_objective` through
        the sphere's ``exp``, at about half the operations (the warm rollout's Newton step)."""
        ops, (x, p, w2, w3, t) = backend(x, p, w2, w3, t)
        u = 2 * (1 - t) * t * w2 + t * t * w3
        ut = 2 * (1 - 2 * t) * w2 + 2 * t * w3
        utt = 2 * w3 - 4 * w2
        z = ops.dot(u, u)
        zt, ztt = 2 * ops.dot(u, ut), 2 * (ops.dot(ut, ut) + ops.dot(u, utt))
        a, b, bt, btt = ops.dot(x, p), ops.dot(x, u), ops.dot(x, ut), ops.dot(x, utt)
        # one safe argument for the four closed forms: one sqrt, sin and cos
        small = z < _EPS_SEG
        zs = ops.where(small, 1.0 + 0 * z, z)
        q = ops.sqrt(zs)
        cq, sq = ops.cos(q), ops.sin(q) / q
        dq = (cq - sq) / (2 * zs)
        C = ops.where(small, polyval(_COS_Z, z), cq)
        S = ops.where(small, polyval(_SINC_Z, z), sq)
        d1 = ops.where(small, polyval(_DSINC_Z, z), dq)                                # S'
        d2 = ops.where(small, polyval(_DDSINC_Z, z), -(0.5 * sq + 3 * dq) / (2 * zs))  # S''
        c1, c2 = -0.5 * S, -0.5 * d1                # C', C''
        phi = -(a * C + b * S)
        phi_t = -(a * c1 * zt + bt * S + b * d1 * zt)
        phi_tt = -(a * (c2 * zt * zt + c1 * ztt) + btt * S + 2 * bt * d1 * zt + b * (d2 * zt * zt + d1 * ztt))
        return phi, phi_t * inv_len, phi_tt * inv_len * inv_len

    def proximity(self, x, y):
        """−x·y: ordered like the geodesic distance arccos(x·y)."""
        ops, (x, y) = backend(x, y)
        return -ops.dot(x, y)

    def proximity_metric(self, p):
        """‖x − y‖ = √(2 + 2p) for p = −x·y: the chordal distance."""
        ops, (p,) = backend(p)
        return ops.sqrt(ops.fabs(2.0 + 2.0 * p))


@dataclass(frozen=True)
class SO3Projection(ManifoldProjection):
    """SO(3) as unit quaternions: proximity −|q·q'|, objective −(q·q')², the chordal metric."""

    def projection_objective(self, x, y):
        """−(q·q')² = −cos²(θ/2): smooth, sign-invariant, same minimisers as the rotation angle."""
        ops, (x, y) = backend(x, y)
        d = ops.dot(x, y)
        return -d * d

    def proximity(self, x, y):
        """−|q·q'|: ordered like the rotation angle 2 arccos|q·q'|."""
        ops, (x, y) = backend(x, y)
        return -ops.fabs(ops.dot(x, y))

    def proximity_metric(self, p):
        """min(‖q − q'‖, ‖q + q'‖) = √(2 + 2p) for p = −|q·q'|: the chordal distance of
        rotations (a metric: ±q is a quotient by an isometry)."""
        ops, (p,) = backend(p)
        return ops.sqrt(ops.fabs(2.0 + 2.0 * p))


@dataclass(frozen=True)
class SE3Projection(ManifoldProjection):
    """SE(3): a product-metric stand-in for the screw distance as the proximity; the Newton
    steps minimise the exact screw distance (the default objective)."""

    def proximity(self, x, y):
        """8 L_c² (1 − |q·q'|) + ‖t − t'‖²: ≈ the squared screw distance for nearby poses.

        A product-metric stand-in (no log, no V⁻¹) that picks the nearest curve sample's basin;
        the DS's Newton steps then minimise the exact screw distance.
        """
        ops, (x, y) = backend(x, y)
        qd = ops.fabs(ops.dot(ops.segment(x, 0, 4), ops.segment(y, 0, 4)))
        dt = ops.segment(x, 4, 7) - ops.segment(y, 4, 7)
        return 8.0 * self.manifold.length_scale ** 2 * (1.0 - qd) + ops.dot(dt, dt)

    def proximity_metric(self, p):
        """√p = ‖(2 L_c c_q, t − t')‖ with c_q the chordal distance of the rotations: the ℓ²
        product of two metrics, itself a metric."""
        ops, (p,) = backend(p)
        return ops.sqrt(ops.fabs(p))


@dataclass(frozen=True)
class SPDProjection(ManifoldProjection):
    """SPD(n), nearest-sample search by the Stein (Jensen–Bregman log-det) divergence
    S(X, Y) = log det((X + Y)/2) − ½ log det X − ½ log det Y ≈ d²(X, Y)/8 for nearby X, Y.

    One Cholesky per comparison instead of a matrix logarithm; it orders curve samples like the
    affine-invariant distance closely enough to pick the basin, and the DS's Newton steps then
    minimise the exact distance, by Gauss–Newton/secant steps (the matrix logarithm makes exact
    second derivatives large)."""

    exact_projection_hessian = False
    #: the third output of :meth:`projection_segment_derivatives` is the Gauss–Newton curvature
    closed_segment_mode = "gauss-newton"

    def projection_segment_derivatives(self, x, p, w2, w3, t, inv_len):
        """(φ, dφ/ds, ‖dr/ds‖²) of φ = ½‖r‖², r = vec(log S), S = L⁻¹γ(s)L⁻ᵀ (X = L Lᵀ), on one
        segment γ(s) = exp_p(u(t)), u = 2(1−t)t w2 + t² w3, t = (s − k0) · inv_len: the
        Gauss–Newton model of :func:`~cdsm_casadi.symbolic.ds_graph.newton_derivatives` in closed
        form.  One Jacobi eigen-decomposition of S and the Daleckii–Krein formulas
        (:func:`cdsm_casadi.geometry.linalg.log_path_derivatives`) replace the matrix logarithm
        and its forward derivative: ≈ 8× fewer operations on SPD(6) (70k → 9k SX nodes per
        Newton evaluation), the same values to ≈ 1e-13 for κ(S) ≤ 1e4 (1e-9 at κ(S) = 1e6)."""
        M = self.manifold
        n = M.n
        X, P = ca.reshape(x, n, n), ca.reshape(p, n, n)
        u = 2 * (1 - t) * t * w2 + t * t * w3
        du = (2 * (1 - 2 * t) * w2 + 2 * t * w3) * inv_len
        U, dU = ca.reshape(u, n, n), ca.reshape(du, n, n)
        gam, gam_dot = M.exp(P, U), ca.reshape(M.dexp(P, U, dU), n, n)
        L = la.cholesky(X)
        return la.log_path_derivatives(la.whiten(L, gam), la.whiten(L, gam_dot))

    def field_maps(self, x, pi, v):
        """(transport(π, X, V), log(X, π)) from one eigen-decomposition S = L⁻¹πL⁻ᵀ = U Λ Uᵀ
        (X = L Lᵀ from X's lower triangle, Jacobi sweeps): log(X, π) = L U log Λ Uᵀ Lᵀ and, as
        (X π⁻¹)^{1/2} = L S^{-1/2} L⁻¹, transport = L S^{-1/2} (L⁻¹VL⁻ᵀ) S^{-1/2} Lᵀ, the manifold's maps to
        ≈ 1e-13 for κ(S) ≤ 1e4 (31k → 9k operations on SPD(6)).  Values only: the Jacobi sweeps
        have wrong automatic derivatives where eigenvalues repeat (x = π), and the DS graphs
        take no derivative of the field.  numpy inputs: the manifold's maps."""
        ops, (x, pi, v) = backend(x, pi, v)
        if ops.name == "numpy":
            return super().field_maps(x, pi, v)
        return _spd_field_function(self.manifold.n)(x, pi, v)

    def proximity_features(self, x):
        """(vec(X), log det X): features for :meth:`proximity_from_features`."""
        ops, (x,) = backend(x)
        if ops.name == "casadi":
            return ca.vertcat(ca.vec(x), la.logdet_spd(x))
        flat = np.swapaxes(x, -1, -2).reshape(x.shape[:-2] + (-1,))
        return np.concatenate([flat, la.logdet_spd(x)[..., None]], axis=-1)

    def proximity_from_features(self, fx, fy):
        """Stein divergence of the matrices behind two feature vectors."""
        ops, (fx, fy) = backend(fx, fy)
        n = self.manifold.n
        m = n * n
        if ops.name == "casadi":
            mid = ca.reshape(0.5 * (fx[:m] + fy[:m]), n, n)
            return la.logdet_spd(mid) - 0.5 * (fx[m] + fy[m])
        mid = np.swapaxes((0.5 * (fx[..., :m] + fy[..., :m])).reshape(fx.shape[:-1] + (n, n)), -1, -2)
        return la.logdet_spd(mid) - 0.5 * (fx[..., m] + fy[..., m])

    def proximity_metric(self, p):
        """√S: the square root of the Stein divergence is a metric (S. Sra, "Positive definite
        matrices and the S-divergence", Proc. AMS 2016)."""
        ops, (p,) = backend(p)
        return ops.sqrt(ops.fabs(p))


@functools.lru_cache(maxsize=None)
def _spd_field_function(n: int) -> ca.Function:
    """SX (X, π, V) → (transport(π, X, V), log(X, π)) on SPD(n) (see SPDProjection.field_maps)."""
    X, Pi, V = (ca.SX.sym(k, n, n) for k in ("X", "pi", "V"))
    # X's lower triangle, as projection_segment_derivatives reads it: on one segment point the
    # two build the same Cholesky, whitening and Jacobi sweeps, which CSE then shares
    # (:func:`~cdsm_casadi.symbolic.ds_graph.segment_field`)
    L = la.cholesky(X)
    w, U = la.eigh_sym(la.whiten(L, Pi))            # L⁻¹ π L⁻ᵀ = U diag(w) Uᵀ

    def eig_fn(fn):
        return ca.mtimes([U, ca.diag(ca.vertcat(*[fn(w[k]) for k in range(n)])), U.T])

    conv = ca.mtimes([L, eig_fn(ca.log), L.T])
    root_inv = eig_fn(lambda lam: 1.0 / ca.sqrt(lam))
    prop = ca.mtimes([L, root_inv, la.whiten(L, V), root_inv, L.T])
    conv, prop = 0.5 * (conv + conv.T), 0.5 * (prop + prop.T)
    return ca.Function(f"spd{n}_field_maps", [X, Pi, V], [prop, conv], ["X", "pi", "V"],
                       ["transport", "log"])


# -- the registry ---------------------------------------------------------------------------
_ADAPTERS: dict[type, type] = {}


def register_projection(manifold_cls: type, adapter_cls: type) -> None:
    """Use ``adapter_cls`` (a :class:`ManifoldProjection` subclass) for the manifolds of
    ``manifold_cls`` and of its subclasses that have no adapter of their own."""
    if not (isinstance(manifold_cls, type) and issubclass(manifold_cls, Manifold)):
        raise TypeError(f"register_projection: {show(manifold_cls)} is not a Manifold class")
    if not (isinstance(adapter_cls, type) and issubclass(adapter_cls, ManifoldProjection)):
        raise TypeError(f"register_projection: {show(adapter_cls)} is not a ManifoldProjection class")
    _ADAPTERS[manifold_cls] = adapter_cls
    projection_for.cache_clear()


def registered_class(manifold) -> type | None:
    """The class in the manifold's MRO whose adapter it gets (None: the default adapter)."""
    return next((c for c in type(manifold).__mro__ if c in _ADAPTERS), None)


@functools.lru_cache(maxsize=None)
def projection_for(manifold: Manifold) -> ManifoldProjection:
    """The projection adapter of a manifold: that of the nearest class in its MRO registered with
    :func:`register_projection`, else :class:`ManifoldProjection` (from the maps)."""
    if not isinstance(manifold, Manifold):
        raise TypeError(f"projection_for: expected a Manifold, got {type(manifold).__name__}")
    return _ADAPTERS.get(registered_class(manifold), ManifoldProjection)(manifold)


for _m, _a in ((Sphere, SphereProjection), (SO3, SO3Projection), (SE3, SE3Projection),
               (SPD, SPDProjection)):
    register_projection(_m, _a)


# -- which hooks still describe the functions they were derived from ------------------------
def _home(obj, name):
    """The class in obj's MRO that defines ``name`` (None if none does)."""
    return next((c for c in type(obj).__mro__ if name in c.__dict__), None)


def _owns(obj, name, depends_on) -> bool:
    """Whether obj defines ``name`` and no class below the one defining it redefines any of
    ``depends_on`` (so a closed form still describes the functions it was derived from)."""
    h = _home(obj, name)
    return h is not None and all(issubclass(h, _home(obj, d)) for d in depends_on)


def has_proximity_metric(manifold: Manifold) -> bool:
    """Whether the adapter's ``proximity_metric`` is known to belong to its proximity: it
    returns something, and no adapter class below the one that defines it redefines the
    proximity (an adapter subclassing SphereProjection with its own proximity inherits a metric
    of another function)."""
    a = projection_for(manifold)
    if not _owns(a, "proximity_metric", ("proximity", "proximity_from_features")):
        return False
    try:
        return a.proximity_metric(ca.SX.sym("p")) is not None
    except NotImplementedError:
        return False


def closed_segment_derivatives(manifold: Manifold):
    """The adapter's ``projection_segment_derivatives`` where it still describes the objective
    and the manifold's ``exp`` it was derived from (no adapter class below the one defining it
    redefines ``projection_objective``; the manifold redefines no ``exp`` below the class the
    adapter is registered for), else None."""
    a = projection_for(manifold)
    base = registered_class(manifold)
    if base is None or not _owns(a, "projection_segment_derivatives", ("projection_objective",)):
        return None
    if not issubclass(base, _home(manifold, "exp")):
        return None
    return a.projection_segment_derivatives
