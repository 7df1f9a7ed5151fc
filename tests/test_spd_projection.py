"""The SPD DS kernels of the eigen-decomposition (Jacobi sweeps + Daleckii–Krein closed forms).

* ``linalg.eigh_sym`` (symbolic Jacobi sweeps) against ``scipy.linalg.eigh``, and logm/sqrtm
  built from it against ``scipy.linalg.logm``/``sqrtm``, for κ up to 1e4 and at repeated
  eigenvalues (I, 2I, clusters);
* ``linalg.log_path_derivatives`` (φ, dφ/ds, ‖d log S/ds‖²) of φ = ½‖log S(s)‖² against central
  finite differences of scipy's logm and against CasADi's derivative of the Denman–Beavers logm
  (``logm_spd``: smooth arithmetic, an independent code path), at S = I, Q = P, clusters;
* the SPD adapter's segment closed form against the Gauss–Newton model by automatic
  differentiation (:func:`cdsm_casadi.symbolic.ds_graph.newton_derivatives`), and its
  ``field_maps`` against the manifold's LAPACK maps;
* the SPD(6) DS against the outputs of the code before these kernels (``tests/data/
  spd6_ds_reference.npz``: 44 seeded queries on the curve, near it, 0.3 and 1.0 away, κ = 1e3
  around curve points and behind the start, made by the Denman–Beavers/forward-AD projection of
  commit 6af8b70) and against an independent projection (brentq on the first-order condition
  with the numpy maps).
"""
from __future__ import annotations

import json
import sys
import zlib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import brentq

import cdsm_casadi as cd
from cdsm_casadi.curves.curve import BezierCurve
from cdsm_casadi.geometry import linalg
from cdsm_casadi.symbolic import ds_graph as dg
from cdsm_casadi.symbolic.projection import projection_for

sys.path.insert(0, str(Path(__file__).parent))
from test_spd import rand_spd, rand_sym, rel_err, sym  # noqa: E402

# -- tolerances ------------------------------------------------------------------------------
# Jacobi sweeps are backward stable (S + E = U Λ Uᵀ, ‖E‖ ~ sweeps · n · ε ‖S‖); a function f(S)
# then carries the problem's own error ~ κ(S) · ε · (condition of f): ≲ 1e-12 · κ/1e4 for logm,
# so 1e-10 for κ ≤ 1e4 as for every scipy comparison of tests/test_spd.py
RTOL_SCIPY = 1e-10
FD_STEP = 1e-5            # central differences along S(s) (× λ_min(S)): error ~ step² + ε/step
FD_RTOL = 1e-7
RTOL_AD = 1e-10           # vs CasADi's derivative of the Denman–Beavers logm (both ~1e-13)
# the DS against the code before: the same iteration (the same φ, dφ/ds and Gauss–Newton
# curvature, computed another way to ~1e-13), so the same Newton iterates except where a
# comparison of two near-equal iterates (PHI_TIE_ULPS) goes the other way: then both are
# converged phases, apart by ≲ the Newton error of the last step (issue 25 asks for 1e-8)
RTOL_BEFORE = 1e-8
NS = (2, 3, 6)
KAPPAS = (1.0, 1e2, 1e4)
DATA = Path(__file__).parent / "data" / "spd6_ds_reference.npz"


def rng_for(*parts) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32("/".join(map(str, ("test_spd_projection",) + parts)).encode()))


def special_spd(n, which):
    """Matrices with repeated eigenvalues: I, 2I, two clusters, one cluster of 1 ± 1e-9."""
    if which == "I":
        return np.eye(n)
    if which == "2I":
        return 2.0 * np.eye(n)
    lam = {"clusters": np.r_[np.ones(n // 2), 3.0 * np.ones(n - n // 2)],
           "near": 1.0 + 1e-9 * np.arange(n)}[which]
    Q = np.linalg.qr(rng_for("special", n, which).normal(size=(n, n)))[0]
    return sym((Q * lam) @ Q.T)


SPECIAL = ("I", "2I", "clusters", "near")


@pytest.fixture(scope="module")
def kernels():
    """SX Functions of the symbolic kernels, built once per n."""
    out = {}
    for n in NS:
        S, Sd = ca.SX.sym("S", n, n), ca.SX.sym("Sd", n, n)
        w, U = linalg.eigh_sym(S)
        lam, V = linalg._sx_jacobi_eigh(S)
        out[n] = {
            "eigh": ca.Function("eigh", [S], [w, U]),
            "logm": ca.Function("logm", [S], [linalg._sx_eig_fn(lam, V, ca.log)]),
            "sqrtm": ca.Function("sqrtm", [S], [linalg._sx_eig_fn(lam, V, ca.sqrt)]),
            "path": ca.Function("path", [S, Sd], list(linalg.log_path_derivatives(S, Sd))),
        }
        # the reference derivative: CasADi's forward derivative of the Denman–Beavers logm
        s = ca.SX.sym("s")
        L = linalg.logm_spd(S + s * Sd)
        Ld = ca.jtimes(ca.vec(L), s, ca.DM(1.0))
        out[n]["db"] = ca.Function("db", [S, Sd, s], [0.5 * ca.sumsqr(L), ca.dot(ca.vec(L), Ld), ca.sumsqr(Ld)])
    return out


def cases(n, kappa, k=3):
    rng = rng_for("cases", n, kappa)
    return [rand_spd(rng, n, kappa) for _ in range(k)]


# -- eigen-decomposition and the functions built on it -----------------------------------------
@pytest.mark.parametrize("n", NS)
@pytest.mark.parametrize("kappa", KAPPAS)
def test_jacobi_eigh_vs_scipy(kernels, n, kappa):
    for S in cases(n, kappa):
        w, U = (np.array(v) for v in kernels[n]["eigh"](S))
        w = w.ravel()
        assert np.allclose(U.T @ U, np.eye(n), rtol=0, atol=1e-13)
        want = sla.eigh(S, eigvals_only=True)
        assert np.max(np.abs(np.sort(w) - want)) <= RTOL_SCIPY * np.max(want)
        assert rel_err((U * w) @ U.T, S) <= RTOL_SCIPY
        assert rel_err(kernels[n]["logm"](S), sla.logm(S).real, scale=1.0) <= RTOL_SCIPY
        assert rel_err(kernels[n]["sqrtm"](S), sla.sqrtm(S).real) <= RTOL_SCIPY


@pytest.mark.parametrize("n", NS)
@pytest.mark.parametrize("which", SPECIAL)
def test_jacobi_at_repeated_eigenvalues(kernels, n, which):
    S = special_spd(n, which)
    w, U = (np.array(v) for v in kernels[n]["eigh"](S))
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(U))
    assert rel_err((U * w.ravel()) @ U.T, S) <= 1e-14 * n
    assert rel_err(kernels[n]["logm"](S), sla.logm(S).real, scale=1.0) <= RTOL_SCIPY


def test_eigh_sym_numpy_and_validation():
    S = cases(3, 1e2, 1)[0]
    w, U = linalg.eigh_sym(S)
    assert rel_err((U * w) @ U.T, S) <= 1e-14
    with pytest.raises(ValueError, match="square"):
        linalg.eigh_sym(ca.SX.sym("A", 2, 3))
    with pytest.raises(ValueError, match="1 ≤ n ≤ 6"):
        linalg.eigh_sym(ca.SX.sym("A", 7, 7))
    with pytest.raises(ValueError, match="positive definite"):
        linalg.log_path_derivatives(-np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="do not match"):
        linalg.log_path_derivatives(ca.DM.eye(2), ca.DM.eye(3))


# -- φ, dφ/ds, ‖d log S/ds‖² along a path ------------------------------------------------------
def fd_reference(S, Sd):
    """(φ, dφ/ds, ‖dL/ds‖²) by scipy's logm and central differences along S + s·Sd."""
    h = FD_STEP * np.min(np.linalg.eigvalsh(S)) / max(np.linalg.norm(Sd, 2), 1.0)

    def L(s):
        return sla.logm(S + s * Sd).real

    Ld = (L(h) - L(-h)) / (2 * h)
    phi = lambda s: 0.5 * np.sum(L(s) ** 2)  # noqa: E731
    return phi(0.0), (phi(h) - phi(-h)) / (2 * h), np.sum(Ld ** 2)


def path_points(n):
    rng = rng_for("path", n)
    pts = [(w, special_spd(n, w)) for w in SPECIAL]
    pts += [(f"κ={k:g}", rand_spd(rng, n, k)) for k in KAPPAS]
    return [(name, S, rand_sym(rng, n)) for name, S in pts]


@pytest.mark.parametrize("n", NS)
def test_log_path_derivatives(kernels, n):
    """Symbolic (Jacobi) and numpy (eigh) closed forms against finite differences of scipy's
    logm and against CasADi's derivative of the Denman–Beavers logm, also where eigenvalues
    repeat (S = I: Q = P in the whitened frame; clusters; 1 ± 1e-9)."""
    for name, S, Sd in path_points(n):
        got = [float(v) for v in kernels[n]["path"](S, Sd)]
        npy = [float(v) for v in linalg.log_path_derivatives(S, Sd)]
        ad = [float(v) for v in kernels[n]["db"](S, Sd, 0.0)]
        fd = fd_reference(S, Sd)
        scale = max(1.0, abs(fd[1]))
        for k, what in enumerate(("φ", "dφ/ds", "‖dL/ds‖²")):
            tol_fd = RTOL_SCIPY if k == 0 else FD_RTOL
            sc = max(1.0, abs(fd[k])) if k != 1 else scale
            if name != "κ=10000":   # central differences lose ~κ·step² there (6e-7 seen)
                assert abs(got[k] - fd[k]) <= tol_fd * sc, (name, what, got[k], fd[k])
            assert abs(got[k] - ad[k]) <= RTOL_AD * sc, (name, what, got[k], ad[k])
            assert abs(npy[k] - ad[k]) <= RTOL_AD * sc, (name, what, npy[k], ad[k])


def test_plain_jacobi_derivative_is_wrong_at_identity(kernels):
    """Why the closed forms: CasADi's derivative through the sweeps at S = I is finite but wrong
    (so the test above could fail)."""
    n = 3
    S, Sd, s = ca.SX.sym("S", n, n), ca.SX.sym("Sd", n, n), ca.SX.sym("s")
    lam, V = linalg._sx_jacobi_eigh(S + s * Sd)
    L = linalg._sx_eig_fn(lam, V, ca.log)
    f = ca.Function("f", [S, Sd, s], [ca.sumsqr(ca.jtimes(ca.vec(L), s, ca.DM(1.0)))])
    Sd0 = rand_sym(rng_for("wrong"), n)
    wrong = float(f(np.eye(n), Sd0, 0.0))
    want = float(kernels[n]["path"](np.eye(n), Sd0)[2])         # ‖Sd‖² at S = I
    assert abs(want - np.sum(Sd0 ** 2)) <= 1e-12 * want
    assert abs(wrong - want) > 1e-3 * want


# -- the adapter's closed forms ----------------------------------------------------------------
@pytest.fixture(scope="module")
def spd6_curve():
    """The curve of the stored reference (a random_curve(SPD(6), J=3, scale=0.3, seed=6))."""
    ref = np.load(DATA)
    return BezierCurve.from_dict(json.loads(str(ref["curve"]))), ref


@pytest.mark.parametrize("n", (2, 3, 6))
def test_segment_closed_form_vs_automatic_derivatives(n):
    """SPDProjection.projection_segment_derivatives against the Gauss–Newton model by forward
    AD through the manifold's exp and the Denman–Beavers logm (newton_derivatives), at x on
    the segment (S = I), near and far."""
    from test_ds import random_curve
    M = cd.SPD(n)
    curve = random_curve(M, J=1, scale=0.5, seed=n)
    layout = cd.CurveDS(curve, compile=False).layout
    npt = n * n
    xs, s = ca.SX.sym("x", npt), ca.SX.sym("s")
    p, w2, w3 = (ca.SX.sym(k, npt) for k in ("p", "w2", "w3"))
    X = ca.reshape(xs, n, n)
    closed = ca.Function("c", [xs, s, p, w2, w3], list(
        projection_for(M).projection_segment_derivatives(xs, p, w2, w3, s, 1.0)))
    gam, _ = dg.segment_curve(M, p, w2, w3, 0.0, 1.0, s)
    r = ca.vec(M.dist_residual(X, gam))
    rd = ca.jtimes(r, s, ca.DM(1.0))
    ad = ca.Function("a", [xs, s, p, w2, w3], [0.5 * ca.dot(r, r), ca.dot(r, rd), ca.dot(rd, rd)])
    P0, W2, W3 = (np.asarray(a[0], float).T.ravel() for a in (curve.base_points, curve.w2, curve.w3))
    rng = rng_for("segment", n)
    for t in (0.0, 0.3, 0.8, 1.0):
        base = curve(t)
        for x in (base, M.exp(base, M.random_tangent(base, rng, 0.1)),
                  M.exp(base, M.random_tangent(base, rng, 1.0))):
            for st in (t, min(t + 0.05, 1.0)):          # st = t: x on the curve at s (S = I)
                args = (x.T.ravel(), st, P0, W2, W3)
                got, want = [float(v) for v in closed(*args)], [float(v) for v in ad(*args)]
                sc = max(1.0, abs(want[2]))
                assert np.allclose(got, want, rtol=0, atol=RTOL_AD * sc), (t, st, got, want)


@pytest.mark.parametrize("n", (2, 6))
def test_field_maps_vs_manifold_maps(n):
    M = cd.SPD(n)
    adapter = projection_for(M)
    X, Pi, V = (ca.SX.sym(k, n, n) for k in ("X", "pi", "V"))
    f = ca.Function("f", [X, Pi, V], list(adapter.field_maps(X, Pi, V)))
    rng = rng_for("field", n)
    for kappa in KAPPAS:
        x = rand_spd(rng, n, kappa)
        for pi in (x, special_spd(n, "clusters"), M.exp(x, M.random_tangent(x, rng, 0.5))):
            v = M.random_tangent(pi, rng)
            tr, lg = (np.array(a) for a in f(x, pi, v))
            assert rel_err(tr, M.transport(pi, x, v)) <= RTOL_SCIPY
            assert rel_err(lg, M.log(x, pi), scale=np.linalg.norm(x)) <= RTOL_SCIPY
    # numpy inputs: the manifold's maps
    x = rand_spd(rng, n, 10.0)
    tr, lg = adapter.field_maps(x, x, np.eye(n))
    assert rel_err(tr, np.eye(n)) <= 1e-13 and np.linalg.norm(lg) <= 1e-13


# -- the SPD(6) DS against the code before and against an independent projection -------------
def brentq_phase(curve, x, s_near, half_width=0.05):
    M = curve.manifold

    def g(s):
        p = curve(s)
        return float(M.inner(p, M.log(p, x), curve.velocity(s)))

    lo, hi = max(s_near - half_width, 0.0), min(s_near + half_width, 1.0)
    if g(lo) * g(hi) > 0:
        return None
    return brentq(g, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)


def test_spd6_ds_matches_the_code_before(spd6_curve):
    curve, ref = spd6_curve
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0, compile=False)
    e = ds.evaluate(ref["x"])
    for k in range(len(ref["x"])):
        for key in ("f", "pi"):
            err = np.linalg.norm(e[key][k] - ref[key][k]) / max(np.linalg.norm(ref[key][k]), 1.0)
            assert err <= RTOL_BEFORE, (k, str(ref["group"][k]), key, err)
        assert abs(e["sigma"][k] - ref["sigma"][k]) <= RTOL_BEFORE, (k, str(ref["group"][k]))
    # both against an independent projection where the curve's first-order condition has a
    # root near the phase: the new phase no farther from it than the code before's (+ 1e-10)
    checked = 0
    for k in range(len(ref["x"])):
        s = e["sigma"][k]
        if not 0.02 < s < 0.98:
            continue
        sb = brentq_phase(curve, ref["x"][k], s)
        if sb is None:
            continue
        checked += 1
        assert abs(s - sb) <= abs(ref["sigma"][k] - sb) + 1e-10, (k, s, ref["sigma"][k], sb)
    assert checked >= 20
