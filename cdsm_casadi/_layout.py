"""Flat layouts of points and tangent vectors (numpy only: the ctypes evaluator imports it).

CasADi flattens matrices column-major (``vec``); these helpers do the same for batches of
numpy points ``(B, *shape)`` so arrays can be handed to generated code and back.
"""
from __future__ import annotations

import numpy as np


def to_cols(a, shape) -> np.ndarray:
    """(..., *shape) → (..., prod(shape)), column-major within each point."""
    a = np.asarray(a, dtype=float)
    lead = a.shape[:a.ndim - len(shape)]
    if len(shape) == 1:
        return np.ascontiguousarray(a.reshape(lead + (-1,)))
    return np.ascontiguousarray(np.swapaxes(a, -1, -2).reshape(lead + (-1,)))


def from_cols(c, shape) -> np.ndarray:
    """Inverse of :func:`to_cols`: (..., prod(shape)) → (..., *shape)."""
    c = np.asarray(c)
    lead = c.shape[:-1]
    if len(shape) == 1:
        return c.reshape(lead + tuple(shape))
    return np.swapaxes(c.reshape(lead + tuple(shape)[::-1]), -1, -2)
