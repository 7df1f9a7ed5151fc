"""Symmetric positive definite matrices SPD(n) (n ≤ 6) with the affine-invariant metric.

Points are ``(n, n)`` SPD matrices, tangent vectors ``(n, n)`` symmetric matrices (numpy inputs
may carry leading batch axes ``(..., n, n)``; CasADi inputs are ``n × n``).  With the Cholesky
factor ``P = L Lᵀ`` and the whitened matrix ``S = L⁻¹ Q L⁻ᵀ`` (same eigenvalues as ``P⁻¹Q``):

* ``exp(P, V)      = L expm(L⁻¹ V L⁻ᵀ) Lᵀ``
* ``log(P, Q)      = L logm(S) Lᵀ``
* ``inner(P, U, V) = tr(P⁻¹ U P⁻¹ V) = ⟨L⁻¹UL⁻ᵀ, L⁻¹VL⁻ᵀ⟩_F``
* ``dist(P, Q)     = ‖logm(S)‖_F``, ``sq_dist`` its square, ``dist_residual = vec(logm(S))``
* ``transport(P, Q, V) = E V Eᵀ``, ``E = (Q P⁻¹)^{1/2} = L S^{1/2} L⁻¹``

These are exact for the affine-invariant metric (no ``P^{1/2}`` needed: the formulas are
invariant under ``L → L R`` for orthogonal R).  The numpy path uses LAPACK: Cholesky, ``eigh``
of the whitened tangent for ``exp``, and for ``log``/``dist``/``transport`` the SVD of the
Cholesky factor of S, ``chol(S) = U Σ Wᵀ`` (``S = U Σ² Uᵀ``; more accurate than ``eigh(S)``
when κ(S) is large).  The CasADi path uses the smooth fixed-operation-count functions of :mod:`cdsm_casadi.geometry.linalg`
(each map is one SX ``Function`` per n, inlined for SX, one call node for MX, evaluated for DM),
so values, gradients and Hessians are finite and correct also at ``Q = P``, ``P = I``, ``V = 0``.

Symbolic validity (see :mod:`cdsm_casadi.geometry.linalg`): ``log``/``dist``/``transport`` for
κ(P⁻¹Q) ≤ 1e8 (e.g. κ(P), κ(Q) ≤ 1e4), ``exp`` for ``‖X − (tr X / n) I‖₂ ≤ 40`` with
``X = L⁻¹VL⁻ᵀ`` (true whenever the eigenvalue spread of X is ≤ 40).
Inputs are symmetrised ``(A + Aᵀ)/2`` inside the symbolic maps, so derivatives with respect to a
full ``n × n`` symbol are symmetric matrices.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ...core._ops import backend
from ...core.messages import show
from .. import linalg as la
from .base import Manifold, as_rng

MAX_N = la.MAX_N


# -- symbolic maps, one SX Function per (map, n) -------------------------------------------------
def _sx_prep(P):
    L, dinv, _ = la._sx_chol(P)
    return L, dinv


@functools.lru_cache(maxsize=None)
def _map(name: str, n: int) -> ca.Function:
    P = ca.SX.sym("P", n, n)
    A = ca.SX.sym("A", n, n)
    B = ca.SX.sym("B", n, n)
    Ps, As, Bs = la._sx_sym(P), la._sx_sym(A), la._sx_sym(B)
    L, dinv = _sx_prep(Ps)
    if name == "exp":
        out = la._sx_unwhiten(L, la._sx_expm_sym(la._sx_whiten(L, dinv, As)))
        return ca.Function(f"spd{n}_exp", [P, A], [out], ["P", "V"], ["Q"])
    if name == "inner":
        out = ca.dot(la._sx_whiten(L, dinv, As), la._sx_whiten(L, dinv, Bs))
        return ca.Function(f"spd{n}_inner", [P, A, B], [out], ["P", "U", "V"], ["ip"])
    if name == "transport":
        H = la._sx_sqrtm_spd(la._sx_whiten(L, dinv, As))
        Vt = la._sx_whiten(L, dinv, Bs)
        out = la._sx_unwhiten(L, la._sym_congruence(H, Vt))
        return ca.Function(f"spd{n}_transport", [P, A, B], [out], ["P", "Q", "V"], ["W"])
    logS = la._sx_logm_spd(la._sx_whiten(L, dinv, As))
    if name == "log":
        out = la._sx_unwhiten(L, logS)
        names = ["V"]
    elif name == "sq_dist":
        out = ca.sumsqr(logS)
        names = ["d2"]
    elif name == "dist":
        out = ca.sqrt(ca.fmax(ca.sumsqr(logS), 0.0))
        names = ["d"]
    elif name == "dist_residual":
        out = ca.vec(logS)
        names = ["r"]
    else:  # pragma: no cover - internal
        raise KeyError(name)
    return ca.Function(f"spd{n}_{name}", [P, A], [out], ["P", "Q"], names)


# -- numpy helpers (batched) ---------------------------------------------------------------------
def _sym(A):
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def _eig_apply(S, fn):
    w, U = np.linalg.eigh(_sym(S))
    return _sym((U * fn(w)[..., None, :]) @ np.swapaxes(U, -1, -2))


def _congruence(G, X):
    return _sym(G @ X @ np.swapaxes(G, -1, -2))


@dataclass(frozen=True)
class SPD(Manifold):
    """Symmetric positive definite ``n × n`` matrices, affine-invariant metric (default n = 2)."""

    n: int = 2

    def __post_init__(self):
        if (not isinstance(self.n, (int, np.integer)) or isinstance(self.n, bool)
                or not 1 <= self.n <= MAX_N):
            raise ValueError(f"SPD(n): n must be an integer in 1..{MAX_N}, got {show(self.n)}")

    @property
    def symbolic_call_nodes(self):
        """n ≥ 4: DS graphs with the matrix kernels as call nodes (SX inlined: 93k nodes at
        n = 3, ≈ 500k at n = 6, which gcc does not compile in practical time)."""
        return self.n >= 4

    @property
    def point_shape(self):
        return (self.n, self.n)

    @property
    def tangent_shape(self):
        return (self.n, self.n)

    @property
    def dim(self):
        return self.n * (self.n + 1) // 2

    @property
    def name(self):
        return f"SPD({self.n})"

    # -- internal ------------------------------------------------------------------------------
    def _np_args(self, *args):
        n = self.n
        for a in args:
            if a.ndim < 2 or a.shape[-2:] != (n, n):
                raise ValueError(f"{self.name}: expected trailing shape ({n}, {n}), got {a.shape}")
        return args

    def _np_chol(self, P):
        try:
            return np.linalg.cholesky(_sym(P))
        except np.linalg.LinAlgError:
            raise ValueError(f"{self.name}: base point is not positive definite "
                             f"(Cholesky failed); use check_point for details") from None

    def _np_whitened(self, P, Q):
        L = self._np_chol(P)
        return L, la.whiten(L, Q)

    def _np_factor_svd(self, P, Q):
        """``(L, U, σ)`` with ``P = L Lᵀ`` and ``S = L⁻¹QL⁻ᵀ = U diag(σ²) Uᵀ``.

        σ are the singular values of the Cholesky factor of S: small eigenvalues of S come out
        with relative accuracy ~ε·√κ(S) rather than ~ε·κ(S) for ``eigh(S)``.  Measured against a
        long-double reference, log for κ(P) = κ(Q) = 1e4 (κ(S) ~ 1e7): ≤ 4e-11 (``eigh``: 2e-10;
        the SVD of L⁻¹L_Q instead: 1e-10 when κ(Q) ≫ κ(S)).
        """
        L = self._np_chol(P)
        try:
            U, sig = la._np_chol_svd(la.whiten(L, Q))
        except np.linalg.LinAlgError:
            raise ValueError(f"{self.name}: second point is not positive definite "
                             f"(Cholesky of L⁻¹QL⁻ᵀ failed); use check_point for details") from None
        return L, U, sig

    def _np_log_whitened(self, P, Q):
        """``(L, log S)`` with S = L⁻¹QL⁻ᵀ."""
        L, U, sig = self._np_factor_svd(P, Q)
        return L, _sym((U * (2.0 * np.log(sig))[..., None, :]) @ np.swapaxes(U, -1, -2))

    def _ca_call(self, name, *args):
        n = self.n
        for a in args:
            if a.shape != (n, n):
                raise ValueError(f"{self.name}: expected a {n}x{n} CasADi matrix, got {a.shape}")
        return _map(name, n)(*args)

    # -- maps ----------------------------------------------------------------------------------
    def exp(self, x, v):
        ops, (x, v) = backend(x, v)
        if ops.name != "numpy":
            return self._ca_call("exp", x, v)
        x, v = self._np_args(x, v)
        L, X = self._np_whitened(x, v)
        return _congruence(L, _eig_apply(X, np.exp))

    def log(self, x, y):
        ops, (x, y) = backend(x, y)
        if ops.name != "numpy":
            return self._ca_call("log", x, y)
        x, y = self._np_args(x, y)
        L, logS = self._np_log_whitened(x, y)
        return _congruence(L, logS)

    def sq_dist(self, x, y):
        ops, (x, y) = backend(x, y)
        if ops.name != "numpy":
            return self._ca_call("sq_dist", x, y)
        x, y = self._np_args(x, y)
        _, _, sig = self._np_factor_svd(x, y)
        return np.sum((2.0 * np.log(sig)) ** 2, axis=-1)

    def dist(self, x, y):
        """‖logm(L⁻¹QL⁻ᵀ)‖_F. Its derivative is undefined at ``x == y``: optimise ``sq_dist``."""
        ops, (x, y) = backend(x, y)
        if ops.name != "numpy":
            return self._ca_call("dist", x, y)
        return np.sqrt(self.sq_dist(x, y))

    def dist_residual(self, x, y):
        """vec(logm(L⁻¹QL⁻ᵀ)): numpy ``(..., n*n)``, CasADi ``(n*n, 1)``; ‖r‖² = sq_dist."""
        ops, (x, y) = backend(x, y)
        if ops.name != "numpy":
            return self._ca_call("dist_residual", x, y)
        x, y = self._np_args(x, y)
        _, logS = self._np_log_whitened(x, y)
        return logS.reshape(logS.shape[:-2] + (self.n * self.n,))

    def transport(self, x, y, v):
        """Parallel transport along the geodesic: E V Eᵀ, E = (Q P⁻¹)^{1/2} = L S^{1/2} L⁻¹."""
        ops, (x, y, v) = backend(x, y, v)
        if ops.name != "numpy":
            return self._ca_call("transport", x, y, v)
        x, y, v = self._np_args(x, y, v)
        L, U, sig = self._np_factor_svd(x, y)
        H = _sym((U * sig[..., None, :]) @ np.swapaxes(U, -1, -2))      # S^{1/2}
        return _congruence(L, _congruence(H, la.whiten(L, v)))

    def inner(self, x, u, v):
        ops, (x, u, v) = backend(x, u, v)
        if ops.name != "numpy":
            return self._ca_call("inner", x, u, v)
        x, u, v = self._np_args(x, u, v)
        L = self._np_chol(x)
        return np.sum(la.whiten(L, u) * la.whiten(L, v), axis=(-2, -1))

    def to_tangent(self, x, v):
        """Symmetric part (V + Vᵀ)/2 (the orthogonal projection onto symmetric matrices)."""
        ops, (x, v) = backend(x, v)
        return 0.5 * (v + ops.T(v))

    def tangent_basis(self, x=None) -> np.ndarray:
        """Basis ``(dim, n, n)`` of symmetric matrices: E_ii, then (E_ij + E_ji)/√2 for i < j.

        It is orthonormal for the Frobenius product (the metric at the identity); ``x`` is
        accepted for interface symmetry and not used.
        """
        n = self.n
        out = []
        for i in range(n):
            e = np.zeros((n, n))
            e[i, i] = 1.0
            out.append(e)
        for i in range(n):
            for j in range(i + 1, n):
                e = np.zeros((n, n))
                e[i, j] = e[j, i] = 1.0 / np.sqrt(2.0)
                out.append(e)
        return np.stack(out)

    # -- sampling and validation ---------------------------------------------------------------
    def random_point(self, rng=None, size=None):
        """Random SPD matrices ``U diag(e^u) Uᵀ``, U Haar-orthogonal, u ~ U(−1, 1): κ ≤ e² ≈ 7.4."""
        rng = as_rng(rng)
        shape = () if size is None else ((size,) if np.isscalar(size) else tuple(size))
        G = rng.normal(size=shape + (self.n, self.n))
        U, R = np.linalg.qr(G)
        U = U * np.sign(np.diagonal(R, axis1=-2, axis2=-1))[..., None, :]
        lam = np.exp(rng.uniform(-1.0, 1.0, size=shape + (self.n,)))
        return _sym((U * lam[..., None, :]) @ np.swapaxes(U, -1, -2))

    def random_tangent(self, x, rng=None, scale=1.0):
        """Random symmetric ``scale · L G Lᵀ``, G = (A + Aᵀ)/2 with A standard normal.

        Isotropic Gaussian in the metric at ``x`` (standard normal coordinates in an orthonormal
        basis of T_x), so ``norm(x, v)`` is about ``scale · √dim``.
        """
        x = np.asarray(x, dtype=float)
        self._np_args(x)
        A = as_rng(rng).normal(size=x.shape)
        return scale * _congruence(self._np_chol(x), _sym(A))

    @property
    def point_constraint(self):
        return {"kind": "spd", "n": self.n}

    def check_tangent(self, x, v, atol=1e-6):
        v = super().check_tangent(x, v, atol)
        asym = np.linalg.norm(v - np.swapaxes(v, -1, -2), axis=(-2, -1))
        scale = np.maximum(1.0, np.linalg.norm(v, axis=(-2, -1)))
        if np.any(asym > atol * scale):
            raise ValueError(f"{self.name}: tangent vector is not symmetric "
                             f"(max ‖V − Vᵀ‖_F = {np.max(asym):.3g})")
        return v
