"""Small dense matrix functions (n ≤ 6) for SPD(n), numeric and symbolic.

Every public function dispatches on its argument type:

* **numpy** ``(..., n, n)`` (leading batch axes allowed): LAPACK through ``np.linalg``
  (``cholesky``, ``solve``; ``eigh`` for expm; logm/sqrtm from the SVD of the Cholesky factor,
  ``S = L Lᵀ``, ``L = U Σ Wᵀ`` ⇒ ``S = U Σ² Uᵀ``, which resolves small eigenvalues to relative
  accuracy ~ε·√κ instead of ~ε·κ).  Accurate reference path.
* **CasADi** ``SX``/``MX``/``DM`` ``n × n``: plain smooth arithmetic, with a fixed number of
  operations, so CasADi can differentiate it (first and second order, correct at repeated
  eigenvalues) and generate C with no plugin.  Each function is built once per size as an SX
  ``Function`` and called: ``SX`` arguments get the expressions inlined, ``MX`` arguments one call
  node, ``DM`` arguments are evaluated numerically.

Symbolic algorithms (fixed counts, tuned and verified against ``scipy.linalg`` for n ≤ 6):

* ``cholesky``: the textbook column algorithm (reads the lower triangle).
* ``expm_sym(X)``, X symmetric: exact trace shift ``expm(X) = e^t expm(X − tI)``, t = tr X / n,
  then scaling and squaring with ``s = EXPM_SQUARINGS`` fixed: Taylor polynomial of degree
  ``EXPM_DEGREE`` of ``expm((X − tI)/2^s)`` (Paterson–Stockmeyer), then ``s`` squarings.
  Relative error ≲ 3e-13 for ``‖X − tI‖₂ ≤ 40`` (``EXPM_VALID_NORM``), which holds whenever
  the eigenvalue spread λ_max − λ_min ≤ 40 (results with κ up to e⁴⁰ ≈ 2e17); beyond it the
  truncation error grows quickly (≈1e-10 at 60).  Whitened tangents of κ = 1e4 matrices have
  spreads ≈ 2 ln 1e4 ≈ 18.
* ``sqrtm_spd(S)``: product-form Denman–Beavers iteration (Higham, *Functions of Matrices*,
  eq. 6.28) with Frobenius-norm scaling μ = (‖M⁻¹‖_F / ‖M‖_F)^{1/4}, inverses by Cholesky,
  products of the commuting iterates computed as symmetric matrices; fixed ``SQRTM_DB_ITERS``
  iterations, enough for κ(S) ≤ 1e8.  The first step uses X₀M₀⁻¹ = I exactly,
  X₁ = ½(μA + μ⁻¹I): this makes the iteration backward stable (‖X² − S‖/‖S‖ ~ 1e-15 at κ = 1e8,
  against ~1e-11 with the computed inverse).
* ``logm_spd(S)``: ``log S = (log c) I + log(S / c)`` with ``c = det(S)^{1/n}`` from the
  Cholesky diagonal, then ``LOGM_ROOTS`` square roots by the same Denman–Beavers iteration
  (``LOGM_DB_ITERS`` iterations each), then the Gregory series
  ``log A = 2 Σ z^{2m+1}/(2m+1)``, ``z = (A − I)(A + I)⁻¹`` (``LOGM_TERMS`` terms,
  Paterson–Stockmeyer in z²), times ``2^LOGM_ROOTS``.  Valid for κ(S) ≤ 1e8
  (``LOGM_VALID_COND``), which covers ``P^{-1/2} Q P^{-1/2}`` for κ(P), κ(Q) ≤ 1e4.
  Forward error vs a long-double reference: ~1e-13 at κ = 1e4, ~1e-10 at κ = 1e8 (as good as
  scipy's logm; the problem's own condition is ~κ·ε); backward error ‖expm(X) − S‖/‖S‖ ~ 1e-14.

Derivatives (first and second, checked against Daleckii–Krein formulas) are accurate to the same
level, including at repeated eigenvalues (S = I, 2I, diag(1, 1, 3)): everything is smooth
arithmetic (Cholesky with √ of positive pivots, log/exp of scalars, rational iterations).

The maps above use no eigen-decomposition: Jacobi sweeps give wrong automatic derivatives at
repeated eigenvalues.  Symmetric inputs are symmetrised ``(A + Aᵀ)/2`` first in the symbolic
path, so derivatives with respect to a full ``n × n`` symbol are symmetric.

For the DS projection (values and hand-written derivatives, no automatic derivative):

* ``eigh_sym(S)``: ``JACOBI_SWEEPS`` = 6 cyclic Jacobi sweeps (7.2k SX nodes at n = 6); logm
  from it within 1.4e-13 of scipy for κ ≤ 1e4 (6e-10 at 1e6, 3e-10 at 1e8, as the DB logm).
* ``log_path_derivatives(S, Ṡ)``: φ = ½‖log S‖², dφ/ds and ‖d log S/ds‖² along a path S(s),
  from one decomposition and the Daleckii–Krein divided differences: correct at repeated
  eigenvalues (checked against the derivative of ``logm_spd`` and finite differences).

Layer 1 (geometry).
"""
from __future__ import annotations

import functools
import math
from typing import Sequence

import casadi as ca
import numpy as np

from ..core._ops import CA, even_fn, is_casadi

__all__ = [
    "cholesky", "solve_lower", "solve_upper", "spd_inv", "whiten", "logdet_spd",
    "expm_sym", "logm_spd", "sqrtm_spd", "eigh_sym", "log_path_derivatives",
    "EXPM_VALID_NORM", "LOGM_VALID_COND", "JACOBI_SWEEPS",
]

MAX_N = 6

# expm: (X − tI) / 2^s, Taylor degree m, s squarings (12 symmetric products in all).
EXPM_SQUARINGS = 5
EXPM_DEGREE = 18
EXPM_VALID_NORM = 40.0
# sqrtm / logm: Denman–Beavers iteration counts; root r of logm works on a matrix with condition
# κ^(1/2^r).  (7, 6, 5, 5) is the measured minimum for κ = 1e8; the third root has one spare.
SQRTM_DB_ITERS = 7
LOGM_ROOTS = 4
LOGM_DB_ITERS = (7, 6, 6, 5)
LOGM_TERMS = 20
LOGM_VALID_COND = 1e8
# Jacobi: cyclic sweeps of the symmetric eigen-decomposition (values only, see _sx_jacobi_eigh)
JACOBI_SWEEPS = 6


# ================================================================================================
# SX building blocks.  Triangular matrices are nested lists of SX scalars (None = 0); dense
# matrices are SX n × n.  Products of commuting symmetric matrices compute the upper triangle only.
# ================================================================================================
def _sx_sym(A):
    return 0.5 * (A + A.T)


def _mirror_upper(C):
    """Symmetric matrix from the upper triangle of C (the lower entries are never used)."""
    return ca.densify(ca.triu(C) + ca.triu(C, False).T)


def _sym_mul(A, B):
    """A B for commuting symmetric A, B (the product is symmetric): upper triangle only."""
    return _mirror_upper(ca.mtimes(A, B))


def _sym_congruence(G, X):
    """G X Gᵀ for symmetric X, upper triangle only."""
    return _mirror_upper(ca.mtimes(ca.mtimes(G, X), G.T))


def _to_sx(rows):
    n = len(rows)
    out = ca.SX(n, len(rows[0]))
    for i, r in enumerate(rows):
        for j, v in enumerate(r):
            if v is not None:
                out[i, j] = v
    return out


def _sx_chol(A):
    """Cholesky A = L Lᵀ from the lower triangle of A.

    Returns ``(L, dinv, logdet)``: L as nested lists (upper entries None), the reciprocal
    diagonal and log det A = Σ log(pivot).
    """
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    dinv = [None] * n
    logdet = 0
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = ca.sqrt(s)
        L[j][j] = d
        dinv[j] = 1.0 / d
        logdet = logdet + ca.log(s)
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * dinv[j]
    return L, dinv, logdet


def _sx_solve_lower(L, dinv, B):
    """X with L X = B (forward substitution), B an SX n × m."""
    n, m = B.shape
    X = [[None] * m for _ in range(n)]
    for c in range(m):
        for i in range(n):
            t = B[i, c]
            for k in range(i):
                t = t - L[i][k] * X[k][c]
            X[i][c] = t * dinv[i]
    return _to_sx(X)


def _sx_solve_upper(U, dinv, B):
    """X with U X = B (back substitution), U nested lists (upper), B an SX n × m."""
    n, m = B.shape
    X = [[None] * m for _ in range(n)]
    for c in range(m):
        for i in reversed(range(n)):
            t = B[i, c]
            for k in range(i + 1, n):
                t = t - U[i][k] * X[k][c]
            X[i][c] = t * dinv[i]
    return _to_sx(X)


def _sx_tri_inv(L, dinv):
    """L⁻¹ (lower) as nested lists."""
    n = len(L)
    Li = [[None] * n for _ in range(n)]
    for i in range(n):
        Li[i][i] = dinv[i]
        for j in range(i):
            t = 0
            for k in range(j, i):
                t = t + L[i][k] * Li[k][j]
            Li[i][j] = -t * dinv[i]
    return Li


def _sx_inv_from_chol(L, dinv):
    """A⁻¹ = L⁻ᵀ L⁻¹ (symmetric, upper triangle computed)."""
    n = len(L)
    Li = _sx_tri_inv(L, dinv)
    out = ca.SX(n, n)
    for i in range(n):
        for j in range(i, n):
            t = 0
            for k in range(j, n):
                t = t + Li[k][i] * Li[k][j]
            out[i, j] = t
            out[j, i] = t
    return out


def _sx_whiten(L, dinv, A):
    """L⁻¹ A L⁻ᵀ for symmetric A, by two forward substitutions (upper triangle of the result)."""
    n = len(L)
    W = [[None] * n for _ in range(n)]          # W = L⁻¹ A
    for c in range(n):
        for i in range(n):
            t = A[i, c]
            for k in range(i):
                t = t - L[i][k] * W[k][c]
            W[i][c] = t * dinv[i]
    S = [[None] * n for _ in range(n)]          # L S = Wᵀ, upper triangle
    for j in range(n):
        for i in range(j + 1):
            t = W[j][i]
            for k in range(i):
                t = t - L[i][k] * S[k][j]
            S[i][j] = t * dinv[i]
    out = ca.SX(n, n)
    for i in range(n):
        for j in range(i, n):
            out[i, j] = S[i][j]
            out[j, i] = S[i][j]
    return out


def _sx_unwhiten(L, X):
    """L X Lᵀ for symmetric X (upper triangle)."""
    return _sym_congruence(_to_sx(L), X)


def _paterson_stockmeyer(W, coeffs: Sequence[float], I):
    """Σ_j coeffs[j] W^j for symmetric W with about 2√d symmetric products."""
    d = len(coeffs) - 1
    if d == 0:
        return coeffs[0] * I
    b = max(1, int(round(math.sqrt(d + 1))))
    pows = [I, W]
    for _ in range(2, b + 1):
        pows.append(_sym_mul(pows[-1], W))
    blocks = []
    for start in range(0, d + 1, b):
        blk = 0
        for l, c in enumerate(coeffs[start:start + b]):
            blk = blk + c * pows[l]
        blocks.append(blk)
    acc = blocks[-1]
    for blk in reversed(blocks[:-1]):
        acc = blk + _sym_mul(pows[b], acc)
    return acc


def _sx_expm_sym(X, squarings=EXPM_SQUARINGS, degree=EXPM_DEGREE):
    """expm of a symmetric X: trace shift, Taylor of (X − tI)/2^s, s squarings, times e^t.

    The shift t = tr(X)/n is exact (e^t is a scalar) and centres the spectrum, so the valid range
    is a bound on ‖X − tI‖₂ (about the spread of the eigenvalues), not on ‖X‖₂.  Plain squaring
    (E ← E²) keeps every eigenvalue's relative accuracy, also for strongly negative ones.
    """
    n = X.shape[0]
    I = ca.SX.eye(n)
    t = ca.trace(X) / n
    Y = (X - t * I) * (0.5 ** squarings)
    E = _paterson_stockmeyer(Y, [1.0 / math.factorial(j) for j in range(degree + 1)], I)
    for _ in range(squarings):
        E = _sym_mul(E, E)
    return ca.exp(t) * E


def _sx_db_sqrt(A, iters):
    """A^{1/2} by the scaled product-form Denman–Beavers iteration (A SPD, symmetric SX)."""
    n = A.shape[0]
    I = ca.SX.eye(n)
    M = A
    X = A
    for k in range(iters):
        L, dinv, _ = _sx_chol(M)
        Minv = _sx_inv_from_chol(L, dinv)
        mu2 = ca.sqrt(ca.sqrt(ca.sumsqr(Minv) / ca.sumsqr(M)))     # μ² = (‖M⁻¹‖/‖M‖)^{1/2}
        mu = ca.sqrt(mu2)
        if k == 0:
            # X₀ M₀⁻¹ = I exactly: skipping the computed inverse here makes the iteration
            # backward stable (error ~ eps instead of eps·κ(A)).
            X = (0.5 * mu) * A + (0.5 / mu) * I
        else:
            X = (0.5 * mu) * X + (0.5 / mu) * _sym_mul(X, Minv)
        M = 0.5 * I + (0.25 * mu2) * M + (0.25 / mu2) * Minv
    return X


def _sx_logm_spd(S, roots=LOGM_ROOTS, iters=LOGM_DB_ITERS, terms=LOGM_TERMS):
    n = S.shape[0]
    I = ca.SX.eye(n)
    _, _, logdet = _sx_chol(S)
    logc = logdet / n
    A = S * ca.exp(-logc)
    for r in range(roots):
        A = _sx_db_sqrt(A, iters[r])
    Lp, dinv, _ = _sx_chol(A + I)
    z = _sym_mul(A - I, _sx_inv_from_chol(Lp, dinv))
    p = _paterson_stockmeyer(_sym_mul(z, z), [1.0 / (2 * m + 1) for m in range(terms)], I)
    return logc * I + (2.0 ** (roots + 1)) * _sym_mul(z, p)


def _sx_sqrtm_spd(S, iters=SQRTM_DB_ITERS):
    return _sx_db_sqrt(S, iters)


# ------------------------------------------------------------------------------------------------
# Jacobi eigen-decomposition and the closed-form derivatives of ½‖log S‖² along a path S(s)
# ------------------------------------------------------------------------------------------------
def _sx_jacobi_eigh(S, sweeps=None):
    """Eigen-decomposition ``S = U diag(w) Uᵀ`` of a symmetric SX matrix by cyclic Jacobi sweeps.

    Returns ``(w, U)``: a list of n SX scalars (unordered) and an SX n × n orthogonal matrix.
    A fixed number of sweeps (``JACOBI_SWEEPS``, each rotating every pair (p, q) once by the
    Golub–Van Loan ``sym.schur2`` angle): no branches, so the generated C has a fixed operation
    count.  Reads the upper triangle.  **Values only**: the automatic derivative of the sweeps is
    wrong at repeated eigenvalues (the rotation angles are not differentiable there); use the
    closed forms of :func:`_sx_log_path_derivatives` for derivatives.
    """
    n = S.shape[0]
    sweeps = JACOBI_SWEEPS if sweeps is None else sweeps
    a = [[S[min(i, j), max(i, j)] for j in range(n)] for i in range(n)]
    V = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    for _ in range(sweeps):
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = a[p][q]
                d = a[q][q] - a[p][p]
                # t = tan θ = sign(d)·2apq / (|d| + √(d² + 4apq²)), sign(0) = +1; 0 where
                # d = apq = 0 (the numerator is 0 there: only the denominator needs a guard)
                den = ca.fabs(d) + ca.sqrt(d * d + 4.0 * apq * apq)
                den = ca.if_else(den > 0, den, 1.0)
                t = ca.if_else(d < 0, -2.0, 2.0) * apq / den
                c = 1.0 / ca.sqrt(1.0 + t * t)
                s = t * c
                for k in range(n):
                    if k != p and k != q:
                        akp, akq = a[k][p], a[k][q]
                        a[k][p] = a[p][k] = c * akp - s * akq
                        a[k][q] = a[q][k] = s * akp + c * akq
                a[p][p] = a[p][p] - t * apq
                a[q][q] = a[q][q] + t * apq
                a[p][q] = a[q][p] = 0.0
                for k in range(n):
                    vkp, vkq = V[k][p], V[k][q]
                    V[k][p] = c * vkp - s * vkq
                    V[k][q] = s * vkp + c * vkq
    return [a[i][i] for i in range(n)], _to_sx(V)


#: atanh(√z)/√z = Σ z^k/(2k+1) below _ATANH_EPS (first dropped term < 1e-17 there)
_ATANH_EPS = 1e-2
_ATANH_SERIES = [1.0 / (2 * k + 1) for k in range(9)]


def _sx_log_divided_difference(a, b):
    """(log a − log b)/(a − b) for a, b > 0 (1/a at a = b): 2 atanh(z)/(z (a + b)),
    z = (a − b)/(a + b), with atanh(z)/z as a series in z² near 0 (one Taylor-safe helper)."""
    z = (a - b) / (a + b)
    r = even_fn(CA, z * z, lambda z2: ca.atanh(ca.sqrt(z2)) / ca.sqrt(z2), _ATANH_SERIES, _ATANH_EPS)
    return 2.0 * r / (a + b)


def _sx_log_path_derivatives(S, Sd, sweeps=None):
    """(φ, dφ/ds, ‖d log S/ds‖_F²) of φ = ½‖log S‖_F² along a path S(s) of SPD matrices.

    ``S``, ``Sd`` = dS/ds: symmetric SX n × n (upper triangles read).  With the Jacobi
    decomposition S = U diag(λ) Uᵀ (:func:`_sx_jacobi_eigh`), M = Uᵀ Ṡ U and ℓ = log λ:

    * φ = ½ Σ ℓᵢ², dφ/ds = Σ ℓᵢ Mᵢᵢ / λᵢ (= tr(log S · S⁻¹Ṡ));
    * d log S/ds = U (F ∘ M) Uᵀ (Daleckii–Krein), Fᵢⱼ = (ℓᵢ − ℓⱼ)/(λᵢ − λⱼ), Fᵢᵢ = 1/λᵢ, so
      ‖d log S/ds‖² = Σᵢⱼ Fᵢⱼ² Mᵢⱼ² (the Gauss–Newton curvature of φ).

    The three are symmetric functions of the eigen-pairs, continuous where eigenvalues coincide
    (F by a divided difference that is exact at λᵢ = λⱼ), so they are right also at S = I and at
    clusters, where differentiating the Jacobi sweeps is not.  Their accuracy is that of the
    decomposition (≲ 1e-13 relative for κ(S) ≤ 1e8, ``tests/test_linalg_eigh.py``).
    """
    n = S.shape[0]
    lam, U = _sx_jacobi_eigh(S, sweeps)
    Sds = _mirror_upper(Sd)
    M = ca.mtimes(ca.mtimes(U.T, Sds), U)
    ell = [ca.log(l) for l in lam]
    phi = 0.5 * sum(e * e for e in ell)
    g = sum(ell[i] * M[i, i] / lam[i] for i in range(n))
    h = sum((M[i, i] / lam[i]) ** 2 for i in range(n))
    for i in range(n):
        for j in range(i + 1, n):
            f = _sx_log_divided_difference(lam[i], lam[j])
            h = h + 2.0 * (f * M[i, j]) ** 2
    return phi, g, h


def _sx_eig_fn(lam, U, fn):
    """U diag(fn(λ)) Uᵀ (symmetric, upper triangle computed)."""
    D = ca.diag(ca.vertcat(*[fn(l) for l in lam]))
    return _mirror_upper(ca.mtimes(ca.mtimes(U, D), U.T))


# ================================================================================================
# Cached kernels and dispatch
# ================================================================================================
def _check_n(n: int) -> None:
    if n < 1 or n > MAX_N:
        raise ValueError(f"cdsm_casadi.geometry.linalg: symbolic matrix functions support 1 ≤ n ≤ {MAX_N}, "
                         f"got n = {n}")


def _square_casadi(A, what="matrix") -> int:
    if A.shape[0] != A.shape[1]:
        raise ValueError(f"cdsm_casadi.geometry.linalg: {what} must be square, got shape {A.shape}")
    _check_n(A.shape[0])
    return A.shape[0]


def _square_numpy(A, what="matrix") -> np.ndarray:
    A = np.asarray(A, dtype=float)
    if A.ndim < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"cdsm_casadi.geometry.linalg: {what} must have trailing shape (n, n), "
                         f"got {A.shape}")
    return A


@functools.lru_cache(maxsize=None)
def _kernel(name: str, n: int, m: int = 0) -> ca.Function:
    A = ca.SX.sym("A", n, n)
    if name in ("solve_lower", "solve_upper"):
        B = ca.SX.sym("B", n, m)
        if name == "solve_lower":
            L = [[A[i, j] if j <= i else None for j in range(n)] for i in range(n)]
            dinv = [1.0 / A[i, i] for i in range(n)]
            out = _sx_solve_lower(L, dinv, B)
        else:
            U = [[A[i, j] if j >= i else None for j in range(n)] for i in range(n)]
            dinv = [1.0 / A[i, i] for i in range(n)]
            out = _sx_solve_upper(U, dinv, B)
        return ca.Function(f"{name}_{n}x{m}", [A, B], [out], ["A", "B"], ["X"])
    if name == "log_path_derivatives":
        B = ca.SX.sym("Sd", n, n)
        out = _sx_log_path_derivatives(_sx_sym(A), _sx_sym(B))
        return ca.Function(f"log_path_derivatives_{n}", [A, B], list(out), ["S", "Sd"],
                           ["phi", "g", "h"])
    if name == "whiten":
        B = ca.SX.sym("B", n, n)
        L = [[A[i, j] if j <= i else None for j in range(n)] for i in range(n)]
        dinv = [1.0 / A[i, i] for i in range(n)]
        return ca.Function(f"{name}_{n}", [A, B], [_sx_whiten(L, dinv, _sx_sym(B))],
                           ["L", "B"], ["S"])
    As = _sx_sym(A)
    if name == "cholesky":
        L, _, _ = _sx_chol(A)
        out = _to_sx(L)
    elif name == "spd_inv":
        L, dinv, _ = _sx_chol(As)
        out = _sx_inv_from_chol(L, dinv)
    elif name == "logdet_spd":
        out = _sx_chol(As)[2]
    elif name == "expm_sym":
        out = _sx_expm_sym(As)
    elif name == "logm_spd":
        out = _sx_logm_spd(As)
    elif name == "sqrtm_spd":
        out = _sx_sqrtm_spd(As)
    elif name == "eigh_sym":
        w, U = _sx_jacobi_eigh(As)
        return ca.Function(f"{name}_{n}", [A], [ca.vertcat(*w), U], ["A"], ["w", "U"])
    else:  # pragma: no cover - internal
        raise KeyError(name)
    return ca.Function(f"{name}_{n}", [A], [out], ["A"], ["out"])


def _call(name, A, *more, m=0):
    n = _square_casadi(A)
    args = [A] + [b if is_casadi(b) else ca.DM(np.asarray(b, dtype=float)) for b in more]
    return _kernel(name, n, m)(*args)


def _as_casadi(A, B):
    """If either argument is CasADi, convert the other to DM."""
    if is_casadi(A) or is_casadi(B):
        conv = [x if is_casadi(x) else ca.DM(np.asarray(x, dtype=float)) for x in (A, B)]
        return True, conv
    return False, (A, B)


def _np_sym(A):
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def _np_eig_fn(S, fn):
    w, U = np.linalg.eigh(_np_sym(S))
    return _np_sym((U * fn(w)[..., None, :]) @ np.swapaxes(U, -1, -2))


def _np_chol_svd(S):
    """``(U, σ)`` with ``S = U diag(σ²) Uᵀ`` from the SVD of the Cholesky factor of S.

    The eigenvalues σ² come out with relative accuracy ~ε·√κ(S) instead of ~ε·κ(S) for
    ``eigh(S)``; logm/sqrtm of ill-conditioned S (κ ≳ 1e6) are measurably more accurate.
    Raises ``numpy.linalg.LinAlgError`` (a ``ValueError``) if S is not positive definite.
    """
    U, sig, _ = np.linalg.svd(np.linalg.cholesky(_np_sym(S)))
    return U, sig


def _np_svd_fn(U, sig, fn):
    return _np_sym((U * fn(sig)[..., None, :]) @ np.swapaxes(U, -1, -2))


# ================================================================================================
# Public functions
# ================================================================================================
def cholesky(A):
    """Lower-triangular L with A = L Lᵀ (reads the lower triangle of A)."""
    if is_casadi(A):
        return _call("cholesky", A)
    A = _square_numpy(A)
    return np.linalg.cholesky(A)


def solve_lower(L, B):
    """X with L X = B, L lower triangular ``(n, n)``, B ``(n, m)`` (numpy: batched)."""
    cas, (L, B) = _as_casadi(L, B)
    if cas:
        if B.shape[0] != L.shape[0]:
            raise ValueError(f"solve_lower: shapes {L.shape} and {B.shape} do not match")
        return _call("solve_lower", L, B, m=B.shape[1])
    L = _square_numpy(L)
    return np.linalg.solve(np.tril(L), np.asarray(B, dtype=float))


def solve_upper(U, B):
    """X with U X = B, U upper triangular ``(n, n)``, B ``(n, m)`` (numpy: batched)."""
    cas, (U, B) = _as_casadi(U, B)
    if cas:
        if B.shape[0] != U.shape[0]:
            raise ValueError(f"solve_upper: shapes {U.shape} and {B.shape} do not match")
        return _call("solve_upper", U, B, m=B.shape[1])
    U = _square_numpy(U)
    return np.linalg.solve(np.triu(U), np.asarray(B, dtype=float))


def whiten(L, B):
    """L⁻¹ B L⁻ᵀ for lower-triangular L and symmetric B (the result is symmetric)."""
    cas, (L, B) = _as_casadi(L, B)
    if cas:
        return _call("whiten", L, B)
    L = np.tril(_square_numpy(L))
    W = np.linalg.solve(L, _np_sym(np.asarray(B, dtype=float)))
    return _np_sym(np.linalg.solve(L, np.swapaxes(W, -1, -2)))


def spd_inv(A):
    """Inverse of an SPD matrix via Cholesky (symmetric result)."""
    if is_casadi(A):
        return _call("spd_inv", A)
    A = _square_numpy(A)
    Li = np.linalg.inv(np.linalg.cholesky(_np_sym(A)))
    return np.swapaxes(Li, -1, -2) @ Li


def logdet_spd(A):
    """log det of an SPD matrix from its Cholesky factor."""
    if is_casadi(A):
        return _call("logdet_spd", A)
    A = _square_numpy(A)
    L = np.linalg.cholesky(_np_sym(A))
    return 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def expm_sym(X):
    """Matrix exponential of a symmetric matrix (symbolic: valid for ‖X‖₂ ≤ EXPM_VALID_NORM)."""
    if is_casadi(X):
        return _call("expm_sym", X)
    return _np_eig_fn(_square_numpy(X), np.exp)


def logm_spd(S):
    """Principal matrix logarithm of an SPD matrix (symbolic: valid for κ(S) ≤ LOGM_VALID_COND)."""
    if is_casadi(S):
        return _call("logm_spd", S)
    U, sig = _np_chol_svd(_square_numpy(S))
    return _np_svd_fn(U, sig, lambda s: 2.0 * np.log(s))


def log_path_derivatives(S, Sd):
    """(φ, dφ/ds, ‖d log S/ds‖_F²) of φ = ½‖log S‖_F² along a path of SPD matrices S(s).

    ``S`` ``(n, n)`` SPD, ``Sd`` ``(n, n)`` symmetric: S(s) and dS/ds (numpy: leading batch axes
    allowed; CasADi: n × n, three scalars out).  Closed forms from the eigen-decomposition
    S = U diag(λ) Uᵀ (symbolic: Jacobi sweeps, values only; numpy: ``eigh``) with the
    Daleckii–Krein divided differences (see :func:`_sx_log_path_derivatives`): correct also at
    repeated eigenvalues.  Symbolic accuracy ≲ 1e-13 relative for κ(S) ≤ 1e4 (≈ 1e-9 at 1e6).
    """
    if is_casadi(S) or is_casadi(Sd):
        cas, (S, Sd) = _as_casadi(S, Sd)
        if S.shape != Sd.shape:
            raise ValueError(f"log_path_derivatives: shapes {S.shape} and {Sd.shape} do not match")
        return _call("log_path_derivatives", S, Sd)
    S, Sd = _square_numpy(S), _np_sym(_square_numpy(Sd, "Sd"))
    if S.shape != Sd.shape:
        raise ValueError(f"log_path_derivatives: shapes {S.shape} and {Sd.shape} do not match")
    lam, U = np.linalg.eigh(_np_sym(S))
    if np.any(lam <= 0):
        raise ValueError("log_path_derivatives: S is not positive definite")
    M = np.swapaxes(U, -1, -2) @ Sd @ U
    ell = np.log(lam)
    a, b = lam[..., :, None], lam[..., None, :]
    z = (a - b) / (a + b)
    small = np.abs(z) < 1e-8
    zs = np.where(small, 0.5, z)
    F = np.where(small, 1.0, np.arctanh(zs) / zs) * 2.0 / (a + b)
    phi = 0.5 * np.sum(ell ** 2, axis=-1)
    g = np.sum(ell * np.diagonal(M, axis1=-2, axis2=-1) / lam, axis=-1)
    return phi, g, np.sum((F * M) ** 2, axis=(-2, -1))


def eigh_sym(S):
    """Eigenvalues and eigenvectors ``(w, U)`` of a symmetric matrix, ``S = U diag(w) Uᵀ``.

    numpy: ``np.linalg.eigh`` (ascending w, batched).  CasADi (n × n): ``JACOBI_SWEEPS`` cyclic
    Jacobi sweeps, w as an n × 1 column in no particular order; **values only** (the automatic
    derivative of the sweeps is wrong at repeated eigenvalues).
    """
    if is_casadi(S):
        return _call("eigh_sym", S)
    return np.linalg.eigh(_np_sym(_square_numpy(S)))


def sqrtm_spd(S):
    """Principal (SPD) square root of an SPD matrix (symbolic: valid for κ(S) ≤ 1e8)."""
    if is_casadi(S):
        return _call("sqrtm_spd", S)
    U, sig = _np_chol_svd(_square_numpy(S))
    return _np_svd_fn(U, sig, lambda s: s)
