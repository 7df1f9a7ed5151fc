"""The manifold interface, stated once.

A manifold is a small immutable object describing a *space*; points and tangent vectors are
plain arrays (numpy with optional leading batch axes, or CasADi ``SX``/``MX``/``DM``).

Argument order, everywhere: base point first.

* ``exp(x, v)``        point reached from ``x`` along the geodesic with initial velocity ``v``
* ``log(x, y)``        tangent vector at ``x`` pointing to ``y`` (``exp(x, log(x, y)) == y``)
* ``dist(x, y)``       geodesic distance, ``norm(x, log(x, y))``
* ``sq_dist(x, y)``    its square: smooth at ``x == y``, use it in objectives
* ``transport(x, y, v)``  parallel transport of ``v`` in T_x to T_y along the geodesic x → y
* ``inner(x, u, v)``, ``norm(x, v)``

Lie groups represent tangent vectors in the body frame (left-trivialised Lie algebra):
``exp(x, v) = x · Exp(v)``, ``log(x, y) = Log(x⁻¹ y)`` and ``transport`` is the left translation,
which leaves body coordinates unchanged (the paper's section 4-C "parallel transport coincides
with group translation").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import casadi as ca

from ...core._layout import POINT_TOL, PointCheck, from_cols, point_defect, to_cols
from ...core._ops import backend, is_casadi
from ...core.messages import show


def as_rng(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


@dataclass(frozen=True)
class Manifold:
    """Base class. Subclasses set ``point_shape``, ``tangent_shape`` and ``dim``."""

    is_lie_group: ClassVar[bool] = False
    #: True where one numeric tangent basis is valid at every point (ℝⁿ, Lie algebras, Sym(n)).
    #: Embedded manifolds (spheres) set False and carry frames along curves by transport.
    constant_tangent_frame: ClassVar[bool] = True
    #: Distance below which exp/log are one-to-one (π on the unit sphere and for rotations).
    injectivity_radius: ClassVar[float] = float("inf")
    #: True where the inlined (SX) DS graph is too large to compile in practical time (SPD(n),
    #: n ≥ 4: ≈ 500k nodes at n = 6): the DS functions are then MX graphs whose matrix kernels
    #: are call nodes, emitted once each in generated C (see ``cdsm_casadi.extensions.ds._sym``).
    symbolic_call_nodes: ClassVar[bool] = False

    # -- sizes ---------------------------------------------------------------------------
    @property
    def point_shape(self) -> tuple[int, ...]:
        raise NotImplementedError

    @property
    def tangent_shape(self) -> tuple[int, ...]:
        raise NotImplementedError

    @property
    def dim(self) -> int:
        """Intrinsic dimension."""
        raise NotImplementedError

    @property
    def name(self) -> str:
        return type(self).__name__

    # -- maps ----------------------------------------------------------------------------
    def exp(self, x, v):
        raise NotImplementedError

    def log(self, x, y):
        raise NotImplementedError

    def transport(self, x, y, v):
        raise NotImplementedError

    def inner(self, x, u, v):
        raise NotImplementedError

    def norm(self, x, v):
        ops, (x, v) = backend(x, v)
        return ops.sqrt(self.inner(x, v, v))

    def sq_dist(self, x, y):
        ops, (x, y) = backend(x, y)
        v = self.log(x, y)
        return self.inner(x, v, v)

    def dist(self, x, y):
        """Geodesic distance. Its derivative is undefined at ``x == y``: optimise ``sq_dist``."""
        ops, (x, y) = backend(x, y)
        return ops.sqrt(ops.fmax(self.sq_dist(x, y), 0.0))

    def dist_residual(self, x, y):
        """A flat vector r (numpy ``(..., m)``, CasADi ``(m, 1)``) with ‖r‖² = sq_dist(x, y).

        Gauss–Newton fitting uses it. Default: the log map (valid when the metric is the
        ambient dot product of the tangent representation).
        """
        return self.log(x, y)

    def to_tangent(self, x, v):
        """Project an array of tangent shape onto T_x (identity where every such array is tangent)."""
        ops, (x, v) = backend(x, v)
        return v

    def tangent_basis(self, x) -> np.ndarray:
        """Numeric basis of T_x: ``(dim, *tangent_shape)`` (orthonormal in the ambient sense)."""
        d = int(np.prod(self.tangent_shape))
        return np.eye(d).reshape((d,) + tuple(self.tangent_shape))

    def ambient_to_tangent(self, x, xdot):
        """Tangent vector of a curve through ``x`` from the derivative of its point coordinates.

        Identity for manifolds whose tangent vectors are coordinate derivatives (ℝⁿ, Sⁿ, SPD);
        Lie groups return the body-frame velocity x⁻¹ẋ.
        """
        ops, (x, xdot) = backend(x, xdot)
        return xdot

    def dexp(self, x, v, w):
        """Directional derivative of ``exp_x`` at ``v`` along ``w``, as a tangent at exp_x(v).

        Exact, via CasADi forward-mode AD of the same formulas (Lie groups: body frame).
        """
        fun = _dexp_function(self)
        return _call(fun, self, [x, v, w], [self.point_shape, self.tangent_shape, self.tangent_shape],
                     self.tangent_shape)

    def canonicalize(self, demo: np.ndarray) -> np.ndarray:
        """Representation fix-up along a sampled sequence (quaternion sign continuity)."""
        return demo

    # -- sampling and validation --------------------------------------------------------
    def random_point(self, rng=None, size=None) -> np.ndarray:
        raise NotImplementedError

    def random_tangent(self, x, rng=None, scale: float = 1.0) -> np.ndarray:
        raise NotImplementedError

    @property
    def point_constraint(self) -> dict:
        """What makes an array of ``point_shape`` a point, beyond finiteness (JSON-able; the one
        description behind :meth:`check_point`, the entry checks of the DS and the evaluators, and
        the generated ``NAME_check_point``): ``{"kind": "none"}``, ``{"kind": "unit", "start": a,
        "stop": b, "what": "vector" | "quaternion"}`` (entries a..b−1 have unit norm) or
        ``{"kind": "spd", "n": n}`` (symmetric; the Cholesky factorisation of the symmetric part
        succeeds)."""
        return {"kind": "none"}

    def check_point(self, x, atol: float = POINT_TOL) -> np.ndarray:
        """Return ``x`` as a float array of shape ``(..., *point_shape)`` or raise ``ValueError``
        (naming the point's index over the leading axes and its defect; ``atol``: see
        :data:`cdsm_casadi.core._layout.POINT_TOL`)."""
        x = self._check_shape_finite(x, self.point_shape, "point")
        self._check_point_values(x, atol)
        return x

    def point_check(self, who: str, tol: float = POINT_TOL, canonicalize: bool = False) -> PointCheck:
        """The numpy check of points entering a call from Python (messages start with ``who``)."""
        return PointCheck(who, self.name, self.point_shape, self.point_constraint, tol, canonicalize)

    def check_tangent(self, x, v, atol: float = 1e-6) -> np.ndarray:
        v = self._check_shape_finite(v, self.tangent_shape, "tangent vector")
        return v

    def _check_point_values(self, x: np.ndarray, atol: float) -> None:
        msg = point_defect(self.name, self.point_constraint, x, atol)
        if msg is not None:
            raise ValueError(msg)

    def _check_shape_finite(self, x, shape, what) -> np.ndarray:
        if is_casadi(x):
            raise TypeError(f"{self.name}.check_point expects numeric input, got {type(x).__name__}")
        try:
            arr = np.asarray(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{self.name}: {what} is not numeric: {exc}") from None
        k = len(shape)
        if arr.ndim < k or arr.shape[arr.ndim - k:] != tuple(shape):
            raise ValueError(
                f"{self.name}: {what} must have trailing shape {tuple(shape)}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0]
            raise ValueError(f"{self.name}: {what} has a non-finite entry at index {show(tuple(bad))}")
        return arr

    # -- helpers ---------------------------------------------------------------------------
    def geodesic(self, x, y, t):
        """Point at fraction ``t`` of the geodesic from ``x`` to ``y``."""
        ops, (x, y) = backend(x, y)
        v = self.log(x, y)
        return self.exp(x, t * v)


_DEXP_CACHE: dict = {}


def _dexp_function(manifold):
    fun = _DEXP_CACHE.get(manifold)
    if fun is None:
        x = ca.SX.sym("x", int(np.prod(manifold.point_shape)))
        v = ca.SX.sym("v", int(np.prod(manifold.tangent_shape)))
        w = ca.SX.sym("w", v.numel())
        X = ca.reshape(x, *manifold.point_shape) if len(manifold.point_shape) == 2 else x
        V = ca.reshape(v, *manifold.tangent_shape) if len(manifold.tangent_shape) == 2 else v
        y = manifold.exp(X, V)
        ydot = ca.jtimes(ca.vec(y), v, w)
        Y = y
        Ydot = ca.reshape(ydot, *manifold.point_shape) if len(manifold.point_shape) == 2 else ydot
        out = ca.vec(manifold.ambient_to_tangent(Y, Ydot))
        fun = ca.Function(f"dexp_{type(manifold).__name__}", [x, v, w], [out])
        _DEXP_CACHE[manifold] = fun
    return fun


_MAP_CACHE: dict = {}


def _mapped(fun, B):
    """``fun.map(B)``, built once per (function, B): constructing a map costs ~0.1 ms."""
    key = (fun.name(), id(fun), B)
    m = _MAP_CACHE.get(key)
    if m is None:
        if len(_MAP_CACHE) > 256:
            _MAP_CACHE.clear()
        m = _MAP_CACHE[key] = fun.map(B)
    return m


def _call(fun, manifold, args, shapes, out_shape):
    """Evaluate a flat-vector CasADi function on manifold-shaped arguments of any backend."""
    if any(is_casadi(a) for a in args):
        flat = [ca.vec(a) if is_casadi(a) else ca.DM(np.asarray(a, float).reshape(-1, order="F"))
                for a in args]
        out = fun(*flat)
        return ca.reshape(out, *out_shape) if len(out_shape) == 2 else out
    arrs = [np.asarray(a, dtype=float) for a in args]
    lead = np.broadcast_shapes(*[a.shape[:a.ndim - len(s)] for a, s in zip(arrs, shapes)])
    B = int(np.prod(lead)) if lead else 1
    cols = [to_cols(np.broadcast_to(a, lead + tuple(s)).reshape((B,) + tuple(s)), s)
            for a, s in zip(arrs, shapes)]
    res = np.array(_mapped(fun, B)(*[c.T for c in cols])).T  # (B, m)
    return from_cols(res, out_shape).reshape(lead + tuple(out_shape))

@dataclass(frozen=True)
class LieGroup(Manifold):
    """A Lie group with body-frame (left-trivialised) tangent vectors.

    Subclasses implement ``compose``, ``inverse``, ``group_exp``, ``group_log``, ``identity``
    and the algebra metric ``inner_algebra``.
    """

    is_lie_group: ClassVar[bool] = True

    def compose(self, g, h):
        raise NotImplementedError

    def inverse(self, g):
        raise NotImplementedError

    def group_exp(self, xi):
        raise NotImplementedError

    def group_log(self, g):
        raise NotImplementedError

    def identity(self) -> np.ndarray:
        raise NotImplementedError

    def inner_algebra(self, u, v):
        raise NotImplementedError

    # Riemannian-style interface in terms of the group operations.
    def exp(self, x, v):
        ops, (x, v) = backend(x, v)
        return self.compose(x, self.group_exp(v))

    def log(self, x, y):
        ops, (x, y) = backend(x, y)
        return self.group_log(self.compose(self.inverse(x), y))

    def transport(self, x, y, v):
        """Left translation x → y: body-frame coordinates are unchanged."""
        ops, (x, y, v) = backend(x, y, v)
        if ops.name == "numpy":
            lead = np.broadcast_shapes(x.shape[:-1], y.shape[:-1], v.shape[:-1])
            return np.array(np.broadcast_to(v, lead + v.shape[-1:]))
        return v

    def inner(self, x, u, v):
        ops, (x, u, v) = backend(x, u, v)
        return self.inner_algebra(u, v)
