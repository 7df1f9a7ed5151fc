"""The unit sphere Sⁿ ⊂ ℝⁿ⁺¹ (default S²) with the round metric.

Tangent vectors at ``x`` are ambient ``(n+1,)`` vectors orthogonal to ``x``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ...core._ops import backend, even_fn
from ...core.messages import show
from .base import Manifold, as_rng

# Taylor coefficients in θ², used where θ² < EPS (first dropped term < 1e-17).
EPS = 1e-2
_COS = [1.0, -1 / 2, 1 / 24, -1 / 720, 1 / 40320, -1 / 3628800, 1 / 479001600]
_SINC = [1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800, 1 / 6227020800]
# Smallest squared chord |y - (x·y)x|² treated as non-zero at the antipode (cut locus).
_TINY = 1e-300


def cos_sqrt(ops, t2):
    """cos(θ) from θ²."""
    return even_fn(ops, t2, lambda t: ops.cos(ops.sqrt(t)), _COS, EPS)


def sinc_sqrt(ops, t2):
    """sin(θ)/θ from θ²."""
    return even_fn(ops, t2, lambda t: ops.sin(ops.sqrt(t)) / ops.sqrt(t), _SINC, EPS)


def atan2_over_r(ops, r2, c):
    """atan2(r, c) / r from r² and c, finite with finite derivatives at r = 0 when c > 0.

    Near r = 0 with c > 0 the Taylor series of atan(r/c)/r in (r/c)² is used. For c ≤ 0 and
    r → 0 (the antipode of a sphere, or a rotation by π) the value is large but finite.
    """
    q = r2 / (c * c + _TINY)
    small = (q < EPS) * (c > 0)
    r2_safe = ops.where(small, 1.0 + 0 * r2, ops.fmax(r2, _TINY))
    c_safe = ops.where(small, 1.0 + 0 * c, c)
    q_safe = ops.where(small, q, 0 * q)
    # atan(z)/z = 1 - z²/3 + z⁴/5 - ..., z² = q, then divide by c.
    series = 0.0
    for k in reversed(range(9)):
        series = series * q_safe + (-1) ** k / (2 * k + 1)
    c_ser = ops.where(small, c, 1.0 + 0 * c)
    r = ops.sqrt(r2_safe)
    return ops.where(small, series / c_ser, ops.atan2(r, c_safe) / r)


@dataclass(frozen=True)
class Sphere(Manifold):
    """The unit sphere Sⁿ embedded in ℝⁿ⁺¹ (``Sphere()`` is S²)."""

    n: int = 2
    constant_tangent_frame: ClassVar[bool] = False
    injectivity_radius: ClassVar[float] = float(np.pi)

    def __post_init__(self):
        if not isinstance(self.n, (int, np.integer)) or self.n < 1:
            raise ValueError(f"Sphere(n): n must be a positive integer, got {show(self.n)}")

    @property
    def point_shape(self):
        return (self.n + 1,)

    @property
    def tangent_shape(self):
        return (self.n + 1,)

    @property
    def dim(self):
        return self.n

    @property
    def name(self):
        return f"Sphere({self.n})"

    def exp(self, x, v):
        ops, (x, v) = backend(x, v)
        t2 = ops.dot(v, v)
        return ops.scale(cos_sqrt(ops, t2), x) + ops.scale(sinc_sqrt(ops, t2), v)

    def log(self, x, y):
        """Tangent at ``x`` towards ``y``; at the antipode (cut locus) it returns 0."""
        ops, (x, y) = backend(x, y)
        c = ops.dot(x, y)
        u = y - ops.scale(c, x)
        return ops.scale(atan2_over_r(ops, ops.dot(u, u), c), u)

    def transport(self, x, y, v):
        """Parallel transport along the minimising geodesic: v − (y·v)/(1 + x·y) (x + y).

        1 + x·y is evaluated as ½‖x + y‖² (equal on the sphere, no cancellation near the
        antipode) and v is first projected onto T_x, so rounding-level normal components are
        not amplified. Undefined at the antipode; there the denominator is clamped so the
        result stays finite.
        """
        ops, (x, y, v) = backend(x, y, v)
        v = v - ops.scale(ops.dot(x, v), x)
        xy = x + y
        den = ops.fmax(0.5 * ops.dot(xy, xy), 1e-12)
        return v - ops.scale(ops.dot(y, v) / den, xy)

    def inner(self, x, u, v):
        ops, (x, u, v) = backend(x, u, v)
        return ops.dot(u, v)

    def sq_dist(self, x, y):
        ops, (x, y) = backend(x, y)
        c = ops.dot(x, y)
        u = y - ops.scale(c, x)
        r2 = ops.dot(u, u)
        # θ² = r² (atan2(r, c)/r)²: smooth at r = 0 (c > 0), unlike atan2(r, c)² with r = √r².
        return r2 * atan2_over_r(ops, r2, c) ** 2

    def to_tangent(self, x, v):
        """Orthogonal projection of an ambient vector onto T_x."""
        ops, (x, v) = backend(x, v)
        return v - ops.scale(ops.dot(x, v), x)

    def tangent_basis(self, x):
        """Orthonormal basis (n, n+1) of T_x (numeric x)."""
        x = np.asarray(x, dtype=float).reshape(-1)
        # Complete x to an orthonormal basis of ℝⁿ⁺¹; the last n columns of Q span T_x.
        q, _ = np.linalg.qr(np.column_stack([x, np.eye(self.n + 1)]))
        basis = q[:, 1:self.n + 1].T
        return basis

    def random_point(self, rng=None, size=None):
        shape = () if size is None else ((size,) if np.isscalar(size) else tuple(size))
        p = as_rng(rng).normal(size=shape + (self.n + 1,))
        return p / np.linalg.norm(p, axis=-1, keepdims=True)

    def random_tangent(self, x, rng=None, scale=1.0):
        x = np.asarray(x, dtype=float)
        v = as_rng(rng).normal(size=x.shape)
        v = v - np.sum(v * x, axis=-1, keepdims=True) * x
        return scale * v

    @property
    def point_constraint(self):
        return {"kind": "unit", "start": 0, "stop": self.n + 1, "what": "vector"}

    def check_tangent(self, x, v, atol=1e-6):
        v = super().check_tangent(x, v, atol)
        x = np.asarray(x, dtype=float)
        off = np.abs(np.sum(x * v, axis=-1))
        if np.any(off > atol * np.maximum(1.0, np.linalg.norm(v, axis=-1))):
            raise ValueError(f"{self.name}: tangent vector is not orthogonal to its base point "
                             f"(max |x·v| = {off.max():.3g})")
        return v
