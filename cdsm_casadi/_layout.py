"""Flat layouts of points and tangent vectors, and the rollout arguments' checks (numpy only: the
ctypes evaluator imports it).

CasADi flattens matrices column-major (``vec``); these helpers do the same for batches of
numpy points ``(B, *shape)`` so arrays can be handed to generated code and back.
"""
from __future__ import annotations

import numpy as np

#: the warm-started rollout loop's counters, in the order of its C ``stats`` array
#: (:mod:`cdsm_casadi.rollout`)
ROLLOUT_COUNTERS = ("cold", "warm", "newton", "rejected", "full_checks")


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


def rollout_args(who: str, dt, n_steps, check_every=1) -> tuple[float, int, int]:
    """(dt, n_steps, check_every) of a rollout, checked: dt > 0 finite, n_steps ≥ 0, check_every ≥ 0."""
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"{who}: dt must be positive, got {dt!r}")
    n = int(n_steps)
    if n < 0:
        raise ValueError(f"{who}: n_steps must be ≥ 0")
    k = int(check_every)
    if k < 0:
        raise ValueError(f"{who}: check_every must be ≥ 0 (0: never check)")
    return float(dt), n, k
