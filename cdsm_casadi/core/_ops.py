"""Backend dispatch: one formula, evaluated by numpy or CasADi depending on the input type.

Every map in :mod:`cdsm_casadi.geometry.manifolds` is written once against the small namespace returned
by :func:`backend`.  Numpy inputs give numpy outputs and may carry leading batch axes
(points ``(..., n)``, matrices ``(..., n, n)``); CasADi ``SX``/``MX``/``DM`` inputs give outputs of
the same kind (vectors as ``(n, 1)`` columns, matrices ``(n, n)``), so the same code builds IPOPT
problems and generated C.

The Taylor-safe helper :func:`even_fn` is the *only* place where a removable singularity in
θ² is handled: it uses the double-where pattern, so the exact branch never sees a singular
argument and the value, gradient and Hessian stay finite at θ = 0 (CasADi ``if_else`` evaluates
both branches, casadi#1805).

Layer 0 (foundation): imports nothing of the package.
"""
from __future__ import annotations

from typing import Callable, Sequence

import casadi as ca
import numpy as np

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def is_casadi(x) -> bool:
    return isinstance(x, _CASADI_TYPES)


class _Numpy:
    """Numpy namespace: batched over leading axes, components along the last axis."""

    name = "numpy"
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    exp = staticmethod(np.exp)
    log = staticmethod(np.log)
    sqrt = staticmethod(np.sqrt)
    atan2 = staticmethod(np.arctan2)
    fmax = staticmethod(np.maximum)
    fmin = staticmethod(np.minimum)
    fabs = staticmethod(np.abs)

    @staticmethod
    def where(cond, a, b):
        return np.where(cond, a, b)

    @staticmethod
    def asarray(x):
        return np.asarray(x, dtype=float)

    @staticmethod
    def comps(x, n=None):
        n = x.shape[-1] if n is None else n
        return [x[..., i] for i in range(n)]

    @staticmethod
    def stack(cs: Sequence):
        return np.stack(np.broadcast_arrays(*cs), axis=-1)

    @staticmethod
    def concat(parts: Sequence):
        parts = [np.asarray(p, dtype=float) for p in parts]
        lead = np.broadcast_shapes(*[p.shape[:-1] for p in parts])
        return np.concatenate([np.broadcast_to(p, lead + p.shape[-1:]) for p in parts], axis=-1)

    @staticmethod
    def segment(x, start, stop):
        return x[..., start:stop]

    @staticmethod
    def dot(a, b):
        return np.sum(a * b, axis=-1)

    @staticmethod
    def scale(s, v):
        """Scalar field ``s`` (shape (...)) times vector field ``v`` (shape (..., n))."""
        return np.asarray(s)[..., None] * v

    @staticmethod
    def mscale(s, m):
        """Scalar field times matrix field (..., n, n)."""
        return np.asarray(s)[..., None, None] * m

    @staticmethod
    def T(m):
        return np.swapaxes(m, -1, -2)

    @staticmethod
    def eye(n, like=None):
        return np.eye(n)

    @staticmethod
    def trace(m):
        return np.trace(m, axis1=-2, axis2=-1)

    @staticmethod
    def matvec(m, v):
        return np.einsum("...ij,...j->...i", m, v)

    @staticmethod
    def sumsq(m):
        """Sum of squares over the trailing point axes (vector: last axis; matrix: last two)."""
        return np.sum(m * m, axis=tuple(range(-1, 0)))

    @staticmethod
    def all_finite(x) -> bool:
        return bool(np.all(np.isfinite(x)))


class _Casadi:
    """CasADi namespace: one point per call, vectors are (n, 1) columns."""

    name = "casadi"
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)
    exp = staticmethod(ca.exp)
    log = staticmethod(ca.log)
    sqrt = staticmethod(ca.sqrt)
    atan2 = staticmethod(ca.atan2)
    fmax = staticmethod(ca.fmax)
    fmin = staticmethod(ca.fmin)
    fabs = staticmethod(ca.fabs)

    @staticmethod
    def where(cond, a, b):
        return ca.if_else(cond, a, b)

    @staticmethod
    def asarray(x):
        return x

    @staticmethod
    def comps(x, n=None):
        n = x.shape[0] if n is None else n
        return [x[i] for i in range(n)]

    @staticmethod
    def stack(cs: Sequence):
        return ca.vertcat(*cs)

    @staticmethod
    def concat(parts: Sequence):
        return ca.vertcat(*parts)

    @staticmethod
    def segment(x, start, stop):
        return x[start:stop]

    @staticmethod
    def dot(a, b):
        return ca.dot(a, b)

    @staticmethod
    def scale(s, v):
        return s * v

    @staticmethod
    def mscale(s, m):
        return s * m

    @staticmethod
    def T(m):
        return m.T

    @staticmethod
    def eye(n, like=None):
        return ca.DM.eye(n)

    @staticmethod
    def trace(m):
        return ca.trace(m)

    @staticmethod
    def matvec(m, v):
        return ca.mtimes(m, v)

    @staticmethod
    def sumsq(m):
        return ca.sumsqr(m)

    @staticmethod
    def all_finite(x) -> bool:
        if isinstance(x, ca.DM):
            return bool(np.all(np.isfinite(np.array(x))))
        return True


NP = _Numpy()
CA = _Casadi()


def backend(*args):
    """Return ``(ops, converted_args)``: CasADi if any argument is a CasADi type, else numpy.

    Numpy arguments mixed with CasADi ones are converted to ``DM`` (vectors as columns).
    """
    if any(is_casadi(a) for a in args):
        out = []
        for a in args:
            if is_casadi(a):
                out.append(a)
            else:
                a = np.asarray(a, dtype=float)
                out.append(ca.DM(a.reshape(-1, 1) if a.ndim == 1 else a))
        return CA, out
    return NP, [np.asarray(a, dtype=float) for a in args]


def as_shape(v, shape):
    """A flat CasADi column as a manifold object of ``shape`` ((n,) stays a column, (n, n) a matrix)."""
    return ca.reshape(v, *shape) if len(shape) == 2 else v


def polyval(coeffs: Sequence[float], t):
    """Horner evaluation of ``sum_k coeffs[k] * t**k``."""
    acc = coeffs[-1] + 0 * t
    for c in reversed(coeffs[:-1]):
        acc = acc * t + c
    return acc


def even_fn(ops, t2, exact: Callable, series: Sequence[float], eps: float):
    """Evaluate an even function of θ given θ², Taylor-safe at θ = 0.

    ``exact(t2)`` is the closed form (called only with a safe argument), ``series`` are the
    Taylor coefficients in powers of θ² used where ``t2 < eps``.  Choose ``eps`` so the first
    dropped term is below machine precision.
    """
    small = t2 < eps
    t2_safe = ops.where(small, eps * 0 + 1.0, t2)
    return ops.where(small, polyval(series, t2), exact(t2_safe))
