"""Euclidean space ℝⁿ: the flat reference case."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...core._ops import backend
from ...core.messages import show
from .base import Manifold, as_rng


@dataclass(frozen=True)
class Euclidean(Manifold):
    """ℝⁿ. Points and tangent vectors: ``(n,)`` arrays."""

    n: int = 2

    def __post_init__(self):
        if not isinstance(self.n, (int, np.integer)) or self.n < 1:
            raise ValueError(f"Euclidean(n): n must be a positive integer, got {show(self.n)}")

    @property
    def point_shape(self):
        return (self.n,)

    @property
    def tangent_shape(self):
        return (self.n,)

    @property
    def dim(self):
        return self.n

    @property
    def name(self):
        return f"Euclidean({self.n})"

    def exp(self, x, v):
        ops, (x, v) = backend(x, v)
        return x + v

    def log(self, x, y):
        ops, (x, y) = backend(x, y)
        return y - x

    def transport(self, x, y, v):
        ops, (x, y, v) = backend(x, y, v)
        return v + 0.0 * (x + y)

    def inner(self, x, u, v):
        ops, (x, u, v) = backend(x, u, v)
        return ops.dot(u, v)

    def random_point(self, rng=None, size=None):
        shape = () if size is None else ((size,) if np.isscalar(size) else tuple(size))
        return as_rng(rng).normal(size=shape + (self.n,))

    def random_tangent(self, x, rng=None, scale=1.0):
        x = np.asarray(x, dtype=float)
        return scale * as_rng(rng).normal(size=x.shape)
