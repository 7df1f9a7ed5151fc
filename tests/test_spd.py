"""SPD(n) and cdsm_casadi.geometry.linalg: numpy (LAPACK) path and CasADi SX path against scipy.

* linalg: expm/logm/sqrtm/Cholesky/inverse/triangular solves vs scipy for n = 2, 3, 6 and
  condition numbers 1, 1e2, 1e4 (logm/sqrtm also κ = 1e8), and at repeated eigenvalues.
* SPD maps vs the paper's formulas evaluated with scipy (P^{1/2} from sqrtm, distance from the
  generalised eigenvalues of (Q, P), transport with (Q P⁻¹)^{1/2}); special points (I, 2I,
  repeated diagonal entries, Q = P, V = 0); the Riemannian identities.
* derivatives: gradient and Hessian of sq_dist w.r.t. Q, Jacobian and Hessian of exp w.r.t. V,
  via CasADi ``jacobian``/``hessian`` vs central finite differences (Hessians: differences of
  closed-form first derivatives), at generic points and at Q = P, P = I, V = 0; a NaN
  regression at the identity.
* validation: every defect raises ``ValueError`` naming the manifold.

Every CasADi Function is built once per module (module-scoped cache), float64, seeded rng.
"""
from __future__ import annotations

import re
import zlib

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sla

from cdsm_casadi import SPD
from cdsm_casadi.geometry import linalg
from cdsm_casadi.geometry.manifolds import spd as spd_module

# -- tolerances ------------------------------------------------------------------------------
RTOL_SCIPY = 1e-10        # vs scipy, normwise relative (κ ≤ 1e4)
RTOL_SCIPY_1E8 = 1e-8     # logm/sqrtm at κ = 1e8 (the problem's own condition is ~κ·ε)
RTOL_IDENTITY = 1e-9      # exp∘log, log∘exp, dist = ‖log‖, symmetry, transport identities
RTOL_BACKEND = 1e-11      # numpy path vs SX path
RTOL_EXACT = 1e-12        # closed-form values at special points (I, 2I, Q = P, V = 0)
FD_STEP = 1e-6            # central differences of values (× λ_min of the perturbed point)
FD_RTOL = 1e-6            # CasADi first derivatives vs central differences
HESS_STEP = 1e-5          # differences of closed-form first derivatives (× λ_min, Hessians)
HESS_RTOL = 1e-6          # CasADi Hessians vs those differences
MAX_LOG_NODES = {3: 8_000, 6: 40_000}   # regression guard on the SX size of log

NS = (2, 3, 6)
KAPPAS = (1.0, 1e2, 1e4)
PATHS = ("numpy", "sx")
N_CASES = 3


# -- helpers ---------------------------------------------------------------------------------
def rng_for(*parts) -> np.random.Generator:
    """A generator seeded by the test's name and parameters (stable across runs)."""
    return np.random.default_rng(zlib.crc32("/".join(map(str, ("test_spd",) + parts)).encode()))


def sym(A):
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def rand_orth(rng, n):
    Q, R = np.linalg.qr(rng.normal(size=(n, n)))
    return Q * np.sign(np.diag(R))


def rand_spd(rng, n, kappa):
    """SPD with condition number exactly κ (eigenvalues between 1 and 1/κ), random scale."""
    if n == 1 or kappa == 1.0:
        lam = np.ones(n)
    else:
        u = np.concatenate([[0.0, 1.0], rng.uniform(0, 1, n - 2)])
        lam = kappa ** (-u)
    lam = lam * np.exp(rng.normal(scale=0.5))
    U = rand_orth(rng, n)
    return sym((U * lam) @ U.T)


def rand_sym(rng, n, norm2=None):
    X = sym(rng.normal(size=(n, n)))
    if norm2 is not None:
        X = X * (norm2 / np.linalg.norm(X, 2))
    return X


def rel_err(got, want, scale=None):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape, f"shape {got.shape} != {want.shape}"
    assert np.all(np.isfinite(got)), f"non-finite values in {got}"
    den = np.linalg.norm(want) if scale is None else max(np.linalg.norm(want), scale)
    return np.linalg.norm(got - want) / max(den, 1e-300)


def close(got, want, tol, what, scale=None):
    e = rel_err(got, want, scale)
    assert e <= tol, f"{what}: relative error {e:.3g} > {tol:g}"


# scipy references of the paper's formulas (section sec:spd)
def ref_exp(P, V):
    R = sla.sqrtm(P).real
    Ri = np.linalg.inv(R)
    return R @ sla.expm(sym(Ri @ V @ Ri)) @ R


def ref_log(P, Q):
    R = sla.sqrtm(P).real
    Ri = np.linalg.inv(R)
    return R @ sla.logm(sym(Ri @ Q @ Ri)).real @ R


def ref_dist(P, Q):
    w = sla.eigh(Q, P, eigvals_only=True)          # generalised eigenvalues = eig(P⁻¹Q)
    return np.sqrt(np.sum(np.log(w) ** 2))


def ref_transport(P, Q, V):
    R = sla.sqrtm(P).real
    Ri = np.linalg.inv(R)
    E = R @ sla.sqrtm(sym(Ri @ Q @ Ri)).real @ Ri   # = (Q P⁻¹)^{1/2}
    return E @ V @ E.T


def ref_inner(P, U, V):
    Pi = np.linalg.inv(P)
    return np.trace(Pi @ U @ Pi @ V)


def special_cases(n):
    """(P, Q, V) with repeated eigenvalues: P = I, Q = 2I, repeated diagonals, Q = P, V = 0."""
    rep = np.diag([1.0] * (n - n // 2) + [3.0] * (n // 2))
    rep2 = np.diag([0.5] * (n // 2) + [2.0] * (n - n // 2))
    I = np.eye(n)
    return [
        (I, 2.0 * I, np.zeros((n, n))),
        (I, I, np.zeros((n, n))),
        (rep, rep, np.eye(n)),
        (rep, rep2, rep2),
        (I, rep, np.diag([1.0] * (n - 1) + [-2.0])),
        (2.0 * I, rep, 0.5 * I),
    ]


# -- module-scoped CasADi Functions ----------------------------------------------------------
class SXCache:
    """One SX Function per (kind, n), built on first use and kept for the module."""

    def __init__(self):
        self._f = {}

    def get(self, key, build):
        if key not in self._f:
            self._f[key] = build()
        return self._f[key]

    def maps(self, n) -> ca.Function:
        def build():
            m = SPD(n)
            P, Q, V, W = (ca.SX.sym(s, n, n) for s in "PQVW")
            outs = [m.exp(P, V), m.log(P, Q), m.dist(P, Q), m.sq_dist(P, Q),
                    m.transport(P, Q, V), m.inner(P, V, W), m.dist_residual(P, Q), m.norm(P, V)]
            return ca.Function(f"spd{n}_maps", [P, Q, V, W], outs, list("PQVW"),
                               ["exp", "log", "dist", "sq_dist", "transport", "inner",
                                "dist_residual", "norm"])
        return self.get(("maps", n), build)

    def linalg(self, n) -> ca.Function:
        def build():
            A, B = ca.SX.sym("A", n, n), ca.SX.sym("B", n, n)
            L = linalg.cholesky(A)
            outs = [linalg.logm_spd(A), linalg.sqrtm_spd(A), L,
                    linalg.spd_inv(A), linalg.logdet_spd(A), linalg.solve_lower(L, B),
                    linalg.solve_upper(L.T, B), linalg.whiten(L, B)]
            return ca.Function(f"linalg{n}", [A, B], outs, ["A", "B"],
                               ["logm", "sqrtm", "chol", "inv", "logdet", "solve_lower",
                                "solve_upper", "whiten"])
        return self.get(("linalg", n), build)

    def expm(self, n) -> ca.Function:
        def build():
            X = ca.SX.sym("X", n, n)
            return ca.Function(f"expm{n}", [X], [linalg.expm_sym(X)])
        return self.get(("expm", n), build)

    def sq_dist_derivs(self, n) -> ca.Function:
        """(P, Q0, q) → (d², ∇_q d², ∇²_q d²) with Q = Q0 + Σ q_i B_i (B the tangent basis)."""
        def build():
            m = SPD(n)
            B = m.tangent_basis()
            P, Q0 = ca.SX.sym("P", n, n), ca.SX.sym("Q0", n, n)
            q = ca.SX.sym("q", len(B))
            Q = Q0 + sum(q[i] * ca.DM(B[i]) for i in range(len(B)))
            e = m.sq_dist(P, Q)
            H, g = ca.hessian(e, q)
            J = ca.jacobian(ca.vec(m.log(P, Q)), q)
            Jt = ca.jacobian(ca.vec(m.transport(P, Q, ca.DM(B[0]))), q)
            return ca.Function(f"d2_{n}", [P, Q0, q], [e, g, H, J, Jt])
        return self.get(("d2", n), build)

    def exp_derivs(self, n) -> ca.Function:
        """(P, V0, v, W) → (⟨W, exp⟩, ∇_v, ∇²_v, ∂vec(exp)/∂v) with V = V0 + Σ v_i B_i."""
        def build():
            m = SPD(n)
            B = m.tangent_basis()
            P, V0, W = ca.SX.sym("P", n, n), ca.SX.sym("V0", n, n), ca.SX.sym("W", n, n)
            v = ca.SX.sym("v", len(B))
            V = V0 + sum(v[i] * ca.DM(B[i]) for i in range(len(B)))
            E = m.exp(P, V)
            s = ca.dot(W, E)
            H, g = ca.hessian(s, v)
            return ca.Function(f"dexp_{n}", [P, V0, v, W], [s, g, H, ca.jacobian(ca.vec(E), v)])
        return self.get(("dexp", n), build)


@pytest.fixture(scope="module")
def sx():
    return SXCache()


def dm(a):
    return ca.DM(np.asarray(a, dtype=float))


def npa(x):
    return np.array(x, dtype=float)


class Path:
    """The numpy path or the SX path of SPD(n), numpy in and numpy out."""

    def __init__(self, kind, n, cache: SXCache):
        self.kind, self.n, self.m, self.cache = kind, n, SPD(n), cache

    def maps(self, P, Q, V, W=None):
        W = V if W is None else W
        if self.kind == "numpy":
            m = self.m
            return dict(exp=m.exp(P, V), log=m.log(P, Q), dist=m.dist(P, Q),
                        sq_dist=m.sq_dist(P, Q), transport=m.transport(P, Q, V),
                        inner=m.inner(P, V, W), dist_residual=m.dist_residual(P, Q),
                        norm=m.norm(P, V))
        out = self.cache.maps(self.n).call(dict(P=dm(P), Q=dm(Q), V=dm(V), W=dm(W)))
        res = {k: npa(v) for k, v in out.items()}
        for k in ("dist", "sq_dist", "inner", "norm"):
            res[k] = res[k].item()
        res["dist_residual"] = res["dist_residual"].ravel()
        return res

    def expm(self, X):
        if self.kind == "numpy":
            return linalg.expm_sym(X)
        return npa(self.cache.expm(self.n)(dm(X)))

    def linalg(self, A, B=None):
        B = np.eye(self.n) if B is None else B
        if self.kind == "numpy":
            L = linalg.cholesky(A)
            return dict(logm=linalg.logm_spd(A), sqrtm=linalg.sqrtm_spd(A),
                        chol=L, inv=linalg.spd_inv(A), logdet=float(linalg.logdet_spd(A)),
                        solve_lower=linalg.solve_lower(L, B),
                        solve_upper=linalg.solve_upper(L.T, B),
                        whiten=linalg.whiten(L, B))
        out = self.cache.linalg(self.n).call(dict(A=dm(A), B=dm(B)))
        res = {k: npa(v) for k, v in out.items()}
        res["logdet"] = res["logdet"].item()
        return res


@pytest.fixture(params=PATHS)
def path_kind(request):
    return request.param


# ============================================================================================
# linalg vs scipy
# ============================================================================================
@pytest.mark.parametrize("kappa", KAPPAS + (1e8,))
@pytest.mark.parametrize("n", NS)
def test_linalg_matrix_functions_vs_scipy(sx, path_kind, n, kappa):
    path = Path(path_kind, n, sx)
    rng = rng_for("linalg", n, kappa)
    tol = RTOL_SCIPY if kappa <= 1e4 else RTOL_SCIPY_1E8
    for _ in range(N_CASES):
        S = rand_spd(rng, n, kappa)
        B = rng.normal(size=(n, n))
        r = path.linalg(S, sym(B))
        X = sla.logm(S).real
        close(r["logm"], X, tol, f"logm κ={kappa:g}", scale=1.0)
        close(r["sqrtm"], sla.sqrtm(S).real, tol, f"sqrtm κ={kappa:g}")
        if kappa > 1e4:
            continue
        close(r["chol"], np.linalg.cholesky(S), RTOL_SCIPY, "cholesky")
        close(r["inv"], np.linalg.inv(S), RTOL_SCIPY, "spd_inv")
        close(r["logdet"], np.linalg.slogdet(S)[1], RTOL_SCIPY, "logdet", scale=1.0)
        L = np.linalg.cholesky(S)
        close(r["solve_lower"], sla.solve_triangular(L, sym(B), lower=True), RTOL_SCIPY,
              "solve_lower")
        close(r["solve_upper"], sla.solve_triangular(L.T, sym(B), lower=False), RTOL_SCIPY,
              "solve_upper")
        Li = np.linalg.inv(L)
        close(r["whiten"], Li @ sym(B) @ Li.T, RTOL_SCIPY, "whiten")
        # expm on the log of a κ-conditioned matrix (eigenvalue spread ln κ), plus wider spreads
        close(path.expm(X), sla.expm(X), RTOL_SCIPY, f"expm(logm S) κ={kappa:g}")
    for norm2 in (1e-8, 1.0, 9.2, 20.0, 0.9 * linalg.EXPM_VALID_NORM):
        X = rand_sym(rng, n, norm2)
        close(path.expm(X), sla.expm(X), RTOL_SCIPY, f"expm ‖X‖₂={norm2:g}")
    # a trace shift is exact: strongly negative definite X keeps its relative accuracy
    X = rand_sym(rng, n, 10.0) - 30.0 * np.eye(n)
    close(path.expm(X), sla.expm(X), RTOL_SCIPY, "expm of a negative definite X")


@pytest.mark.parametrize("n", NS)
def test_linalg_repeated_eigenvalues(sx, path_kind, n):
    path = Path(path_kind, n, sx)
    I = np.eye(n)
    rep = np.diag([1.0] * (n - n // 2) + [3.0] * (n // 2))
    U = rand_orth(rng_for("rep", n), n)
    for S in (I, 2.0 * I, 1e-3 * I, rep, U @ rep @ U.T):
        r = path.linalg(S)
        close(r["logm"], sla.logm(S).real, RTOL_EXACT * 10, "logm, repeated eigenvalues", scale=1.0)
        close(r["sqrtm"], sla.sqrtm(S).real, RTOL_EXACT * 10, "sqrtm, repeated eigenvalues")
    for X in (0.0 * I, I, -2.0 * I, np.diag(np.log(np.diag(rep)))):
        close(path.expm(X), sla.expm(X), RTOL_EXACT * 10, "expm, repeated eigenvalues")
    np.testing.assert_array_equal(path.linalg(I)["logm"], np.zeros((n, n)))


def test_linalg_numpy_batched_and_casadi_types():
    rng = rng_for("linalg-batch")
    S = np.stack([rand_spd(rng, 3, 1e2) for _ in range(4)]).reshape(2, 2, 3, 3)
    for fn, ref in ((linalg.logm_spd, lambda a: sla.logm(a).real),
                    (linalg.sqrtm_spd, lambda a: sla.sqrtm(a).real),
                    (linalg.expm_sym, sla.expm)):
        got = fn(S)
        assert got.shape == S.shape
        for idx in np.ndindex(2, 2):
            close(got[idx], ref(S[idx]), RTOL_SCIPY, f"{fn.__name__} batched {idx}")
        # DM in → DM out, MX in → MX out, same numbers
        d = fn(ca.DM(S[0, 0]))
        assert isinstance(d, ca.DM)
        close(npa(d), got[0, 0], RTOL_BACKEND, f"{fn.__name__} DM")
        A = ca.MX.sym("A", 3, 3)
        e = fn(A)
        assert isinstance(e, ca.MX)
        close(npa(ca.Function("f", [A], [e])(S[1, 1])), got[1, 1], RTOL_BACKEND,
              f"{fn.__name__} MX")


def test_linalg_rejects_bad_sizes():
    with pytest.raises(ValueError, match="1 ≤ n ≤ 6"):
        linalg.logm_spd(ca.SX.sym("A", 7, 7))
    with pytest.raises(ValueError, match="square"):
        linalg.expm_sym(ca.SX.sym("A", 2, 3))
    with pytest.raises(ValueError, match=r"\(n, n\)"):
        linalg.sqrtm_spd(np.ones((2, 3)))
    with pytest.raises(ValueError, match="do not match"):
        linalg.solve_lower(ca.SX.sym("L", 3, 3), ca.SX.sym("B", 2, 1))


def test_symbolic_sizes_are_bounded():
    for n, cap in MAX_LOG_NODES.items():
        f = spd_module._map("log", n)
        assert f.n_nodes() < cap, f"SPD({n}) log has {f.n_nodes()} SX nodes (cap {cap})"


# ============================================================================================
# SPD maps vs the paper's formulas (scipy)
# ============================================================================================
@pytest.mark.parametrize("kappa", KAPPAS)
@pytest.mark.parametrize("n", NS)
def test_maps_vs_scipy(sx, path_kind, n, kappa):
    """κ(P) = κ and κ(P⁻¹Q) = κ (Q = L S Lᵀ, κ(S) = κ): the matrices expm/logm/sqrtm act on."""
    path = Path(path_kind, n, sx)
    m = path.m
    rng = rng_for("maps", n, kappa)
    for i in range(N_CASES):
        P = rand_spd(rng, n, kappa)
        L = np.linalg.cholesky(P)
        Q = sym(L @ rand_spd(rng, n, kappa) @ L.T)
        # whitened tangents of moderate size and one with ‖L⁻¹VL⁻ᵀ‖₂ = 20
        V = L @ rand_sym(rng, n, 20.0 if i == 0 else 2.0) @ L.T
        W = m.random_tangent(P, rng)
        r = path.maps(P, Q, V, W)
        sc = np.linalg.norm(P)
        close(r["exp"], ref_exp(P, V), RTOL_SCIPY, f"exp κ={kappa:g}")
        close(r["log"], ref_log(P, Q), RTOL_SCIPY, f"log κ={kappa:g}", scale=sc)
        d = ref_dist(P, Q)
        close(r["dist"], d, RTOL_SCIPY, f"dist vs generalised eigenvalues κ={kappa:g}", scale=1.0)
        close(r["sq_dist"], d * d, RTOL_SCIPY, "sq_dist", scale=1.0)
        close(np.sum(r["dist_residual"] ** 2), d * d, RTOL_SCIPY, "‖dist_residual‖²", scale=1.0)
        close(r["transport"], ref_transport(P, Q, V), RTOL_SCIPY, f"transport κ={kappa:g}",
              scale=np.linalg.norm(V))
        close(r["inner"], ref_inner(P, V, W), RTOL_SCIPY, "inner", scale=1.0)
        close(r["norm"], np.sqrt(ref_inner(P, V, V)), RTOL_SCIPY, "norm", scale=1.0)


@pytest.mark.filterwarnings("ignore:logm result may be inaccurate")
@pytest.mark.parametrize("n", NS)
def test_maps_ill_conditioned_pairs(sx, n):
    """Independent P, Q with κ(P) = κ(Q) = 1e4, so κ(P⁻¹Q) reaches ~1e7.

    The problem itself is then sensitive (~κ(P⁻¹Q)·ε): scipy's formula with P^{1/2} drifts by up to
    ~2e-10, while both of our paths (Cholesky whitening; SVD of L⁻¹L_Q / Denman–Beavers) agree
    with each other, and with a long-double reference, to ~1e-12.
    """
    a, b = Path("numpy", n, sx), Path("sx", n, sx)
    rng = rng_for("ill", n)
    for _ in range(N_CASES):
        P, Q = rand_spd(rng, n, 1e4), rand_spd(rng, n, 1e4)
        V = a.m.random_tangent(P, rng)
        ra, rb = a.maps(P, Q, V), b.maps(P, Q, V)
        sc = np.linalg.norm(P)
        for k in ("exp", "log", "dist", "transport"):
            close(rb[k], ra[k], RTOL_SCIPY, f"SX vs numpy {k}, κ(P) = κ(Q) = 1e4",
                  scale=1.0 if k == "dist" else sc)
        for r in (ra, rb):
            close(r["log"], ref_log(P, Q), RTOL_SCIPY_1E8, "log vs scipy", scale=sc)
            close(r["dist"], ref_dist(P, Q), RTOL_SCIPY_1E8, "dist vs scipy", scale=1.0)
            close(r["transport"], ref_transport(P, Q, V), RTOL_SCIPY_1E8, "transport vs scipy",
                  scale=np.linalg.norm(V))
            close(r["exp"], ref_exp(P, V), RTOL_SCIPY, "exp vs scipy")


@pytest.mark.parametrize("n", NS)
def test_maps_at_special_points(sx, path_kind, n):
    path = Path(path_kind, n, sx)
    for P, Q, V in special_cases(n):
        r = path.maps(P, Q, V)
        sc = np.linalg.norm(P)
        close(r["exp"], ref_exp(P, V), RTOL_EXACT * 10, "exp at a special point")
        close(r["log"], ref_log(P, Q), RTOL_EXACT * 10, "log at a special point", scale=sc)
        close(r["dist"], ref_dist(P, Q), RTOL_EXACT * 10, "dist at a special point", scale=1.0)
        close(r["transport"], ref_transport(P, Q, V), RTOL_EXACT * 10, "transport, special",
              scale=max(np.linalg.norm(V), 1.0))
    I = np.eye(n)
    r = path.maps(I, 2.0 * I, np.zeros((n, n)))
    close(r["log"], np.log(2.0) * I, RTOL_EXACT, "log(I, 2I) = (ln 2) I")
    close(r["dist"], np.sqrt(n) * np.log(2.0), RTOL_EXACT, "dist(I, 2I) = √n ln 2")
    close(r["exp"], I, RTOL_EXACT, "exp(I, 0) = I")
    P = special_cases(n)[2][0]
    r = path.maps(P, P, np.zeros((n, n)), I)
    assert np.max(np.abs(r["log"])) <= RTOL_EXACT, "log(P, P) = 0"
    assert r["dist"] <= RTOL_EXACT and r["sq_dist"] <= RTOL_EXACT ** 2
    close(r["exp"], P, RTOL_EXACT, "exp(P, 0) = P")
    r = path.maps(P, P, I)
    close(r["transport"], I, RTOL_EXACT, "transport P → P is the identity")


@pytest.mark.parametrize("kappa", KAPPAS)
@pytest.mark.parametrize("n", NS)
def test_numpy_path_matches_sx_path(sx, n, kappa):
    rng = rng_for("backend", n, kappa)
    a, b = Path("numpy", n, sx), Path("sx", n, sx)
    for _ in range(N_CASES):
        P, Q = rand_spd(rng, n, kappa), rand_spd(rng, n, kappa)
        V, W = a.m.random_tangent(P, rng), a.m.random_tangent(P, rng)
        ra, rb = a.maps(P, Q, V, W), b.maps(P, Q, V, W)
        for k in ra:
            sc = 1.0 if np.ndim(ra[k]) == 0 else np.linalg.norm(P)
            close(rb[k], ra[k], RTOL_BACKEND * max(1.0, kappa ** 0.5), f"SX vs numpy {k}", scale=sc)


# ============================================================================================
# Riemannian identities
# ============================================================================================
@pytest.mark.parametrize("kappa", KAPPAS)
@pytest.mark.parametrize("n", NS)
def test_riemannian_identities(sx, path_kind, n, kappa):
    path = Path(path_kind, n, sx)
    m = path.m
    rng = rng_for("identities", n, kappa)
    cases = [(rand_spd(rng, n, kappa), rand_spd(rng, n, kappa)) for _ in range(N_CASES)]
    cases += [(P, Q) for P, Q, _ in special_cases(n)]
    for P, Q in cases:
        W = m.random_tangent(P, rng)
        r = path.maps(P, Q, W)
        V = r["log"]
        sc = np.linalg.norm(P)
        back = path.maps(P, Q, V)
        close(back["exp"], Q, RTOL_IDENTITY, "exp(P, log(P, Q)) = Q")
        close(path.maps(P, r["exp"], W)["log"], W, RTOL_IDENTITY, "log(P, exp(P, W)) = W", scale=sc)
        close(back["norm"], r["dist"], RTOL_IDENTITY, "dist = ‖log‖", scale=1.0)
        rq = path.maps(Q, P, np.zeros((n, n)))
        close(rq["dist"], r["dist"], RTOL_IDENTITY, "dist symmetric", scale=1.0)
        close(rq["sq_dist"], r["sq_dist"], RTOL_IDENTITY, "sq_dist symmetric", scale=1.0)
        # transport: an isometry T_P → T_Q, and P_{P→Q}(log_P Q) = −log_Q P
        U = m.random_tangent(P, rng)
        tw, tu = path.maps(P, Q, W)["transport"], path.maps(P, Q, U)["transport"]
        ip_q = path.maps(Q, Q, tw, tu)["inner"]
        ip_p = path.maps(P, P, W, U)["inner"]
        close(ip_q, ip_p, RTOL_IDENTITY, "⟨PW, PU⟩_Q = ⟨W, U⟩_P", scale=1.0)
        close(path.maps(Q, Q, tw)["norm"], path.maps(P, P, W)["norm"], RTOL_IDENTITY, "‖PW‖")
        np.testing.assert_allclose(tw, tw.T, atol=1e-12 * np.linalg.norm(tw))
        close(back["transport"], -rq["log"], RTOL_IDENTITY, "P(log_P Q) = −log_Q P",
              scale=np.linalg.norm(Q) + sc)


def test_numpy_batching_and_broadcasting():
    m = SPD(3)
    rng = rng_for("batch")
    P = m.random_point(rng, size=(2, 3))
    Q = m.random_point(rng, size=(2, 3))
    V = m.random_tangent(P, rng)
    assert P.shape == (2, 3, 3, 3) and V.shape == P.shape
    out = {"exp": m.exp(P, V), "log": m.log(P, Q), "dist": m.dist(P, Q),
           "transport": m.transport(P, Q, V), "inner": m.inner(P, V, V),
           "dist_residual": m.dist_residual(P, Q)}
    assert out["dist"].shape == (2, 3) and out["dist_residual"].shape == (2, 3, 9)
    for idx in np.ndindex(2, 3):
        close(out["exp"][idx], m.exp(P[idx], V[idx]), 1e-14, "batched exp")
        close(out["log"][idx], m.log(P[idx], Q[idx]), 1e-14, "batched log")
        close(out["dist"][idx], m.dist(P[idx], Q[idx]), 1e-14, "batched dist")
        close(out["transport"][idx], m.transport(P[idx], Q[idx], V[idx]), 1e-14, "transport")
        close(out["inner"][idx], m.inner(P[idx], V[idx], V[idx]), 1e-14, "batched inner")
    # one base point against a batch of tangents
    got = m.exp(P[0, 0], V[1])
    for j in range(3):
        close(got[j], m.exp(P[0, 0], V[1, j]), 1e-14, "broadcast exp")
    np.testing.assert_allclose(m.to_tangent(P, V + 0.3 * np.swapaxes(V, -1, -2)), 1.3 * V,
                               rtol=1e-14)


def test_casadi_types_and_mixing():
    m = SPD(2)
    rng = rng_for("types")
    P, Q = m.random_point(rng), m.random_point(rng)
    V = m.random_tangent(P, rng)
    # DM in → DM out
    d = m.log(ca.DM(P), ca.DM(Q))
    assert isinstance(d, ca.DM)
    close(npa(d), m.log(P, Q), RTOL_BACKEND, "DM log", scale=1.0)
    # numpy mixed with SX → SX
    Qs = ca.SX.sym("Q", 2, 2)
    e = m.sq_dist(P, Qs)
    assert isinstance(e, ca.SX)
    close(npa(ca.Function("f", [Qs], [e])(Q)).item(), m.sq_dist(P, Q), RTOL_BACKEND, "mixed SX")
    # MX: one call node per map, derivatives through it
    Pm, Vm = ca.MX.sym("P", 2, 2), ca.MX.sym("V", 2, 2)
    E = m.exp(Pm, Vm)
    assert isinstance(E, ca.MX)
    f = ca.Function("f", [Pm, Vm], [E, ca.jacobian(ca.vec(E), Vm)])
    Ev, J = f(P, V)
    close(npa(Ev), m.exp(P, V), RTOL_BACKEND, "MX exp")
    Ps, Vs = ca.SX.sym("P", 2, 2), ca.SX.sym("V", 2, 2)
    Es = m.exp(Ps, Vs)
    Js = ca.Function("g", [Ps, Vs], [ca.jacobian(ca.vec(Es), Vs)])(P, V)
    close(npa(J), npa(Js), RTOL_BACKEND, "MX vs SX Jacobian")
    assert npa(m.to_tangent(P, ca.DM([[1.0, 2.0], [0.0, 1.0]]))).tolist() == [[1, 1], [1, 1]]


# ============================================================================================
# derivatives
# ============================================================================================
def central(f, x, dirs, h):
    """Central differences (f(x + h d) − f(x − h d)) / 2h, stacked over the directions d."""
    return np.array([(np.asarray(f(x + h * d)) - np.asarray(f(x - h * d))) / (2 * h) for d in dirs])


def grad_sq_dist(P, Q):
    """Closed-form Euclidean gradient of d²(P, Q) w.r.t. Q: 2 L⁻ᵀ S⁻¹ log(S) L⁻¹."""
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    S = sym(Li @ Q @ Li.T)
    w, U = np.linalg.eigh(S)
    return sym(Li.T @ ((U * (2.0 * np.log(w) / w)) @ U.T) @ Li)


def expm_frechet_sym(X, E):
    """Fréchet derivative of expm at a symmetric X along E (Daleckii–Krein, eigh-based)."""
    x, U = np.linalg.eigh(X)
    d = x[:, None] - x[None, :]
    small = np.abs(d) < 1e-8
    dd = np.where(small, 1.0, d)
    F = np.exp(x[None, :]) * np.where(small, 1.0 + d / 2, np.expm1(dd) / dd)
    return U @ (F * (U.T @ E @ U)) @ U.T


def dexp_dir(P, V, E, frechet=expm_frechet_sym):
    """Directional derivative of exp_P at V along E: L Dexpm(X)[L⁻¹EL⁻ᵀ] Lᵀ."""
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    return L @ frechet(sym(Li @ V @ Li.T), sym(Li @ E @ Li.T)) @ L.T


def test_expm_frechet_reference_matches_scipy():
    """The Daleckii–Krein reference used below agrees with scipy.linalg.expm_frechet."""
    rng = rng_for("frechet")
    for X in (rand_sym(rng, 3, 5.0), np.zeros((3, 3)), np.diag([1.0, 1.0, -2.0])):
        E = rand_sym(rng, 3)
        close(expm_frechet_sym(X, E), sla.expm_frechet(X, E, compute_expm=False), 1e-12,
              "Daleckii–Krein vs expm_frechet")


def gram(P, B):
    Pi = np.linalg.inv(P)
    return np.array([[np.trace(Pi @ a @ Pi @ b) for b in B] for a in B])


def sq_dist_points(n):
    rng = rng_for("sqd-points", n)
    m = SPD(n)
    P, Q = m.random_point(rng), m.random_point(rng)
    P2, Q2 = rand_spd(rng, n, 1e2), rand_spd(rng, n, 1e2)
    I = np.eye(n)
    return {"generic": (P, Q), "generic-k100": (P2, Q2), "Q=P": (P, P.copy()),
            "P=I,Q=I": (I, I.copy()), "P=I": (I, Q), "P=I,Q=2I": (I, 2.0 * I),
            "repeated": (np.diag([1.0] * (n - 1) + [4.0]), 2.0 * I)}


@pytest.mark.parametrize("n", NS)
@pytest.mark.parametrize("at", ["generic", "generic-k100", "Q=P", "P=I,Q=I", "P=I", "P=I,Q=2I",
                                "repeated"])
def test_sq_dist_gradient_and_hessian(sx, n, at):
    m = SPD(n)
    B = m.tangent_basis()
    P, Q = sq_dist_points(n)[at]
    f = sx.sq_dist_derivs(n)
    val, g, H, J, Jt = (npa(o) for o in f(dm(P), dm(Q), np.zeros(len(B))))
    for name, arr in (("value", val), ("gradient", g), ("Hessian", H), ("∂log/∂Q", J),
                      ("∂transport/∂Q", Jt)):
        assert np.all(np.isfinite(arr)), f"{name} not finite at {at}"
    g = g.ravel()
    close(val.item(), m.sq_dist(P, Q), RTOL_BACKEND, "value", scale=1.0)
    # gradient vs central differences of the numpy values, and vs the closed form
    lam = np.linalg.eigvalsh(Q)[0]          # steps relative to the smallest eigenvalue of Q
    fd = central(lambda Qx: m.sq_dist(P, Qx), Q, B, FD_STEP * lam)
    close(g, fd, FD_RTOL, f"∇ sq_dist vs differences at {at}", scale=1.0)
    G = grad_sq_dist(P, Q)
    close(g, [np.sum(G * b) for b in B], RTOL_BACKEND * 100, f"∇ sq_dist vs closed form at {at}",
          scale=1.0)
    # Hessian vs central differences of the closed-form gradient
    Hfd = central(lambda Qx: np.einsum("aij,ij->a", B, grad_sq_dist(P, Qx)), Q, B,
                  HESS_STEP * lam).T
    close(H, Hfd, HESS_RTOL, f"∇² sq_dist vs differences at {at}", scale=1.0)
    np.testing.assert_allclose(H, H.T, atol=1e-10 * max(1.0, np.abs(H).max()))
    # ∂log_P(Q)/∂Q and ∂transport/∂Q vs differences
    Jfd = central(lambda Qx: m.log(P, Qx).ravel(order="F"), Q, B, FD_STEP * lam).T
    close(J, Jfd, FD_RTOL, f"∂log/∂Q at {at}", scale=1.0)
    Jtfd = central(lambda Qx: m.transport(P, Qx, B[0]).ravel(order="F"), Q, B, FD_STEP * lam).T
    close(Jt, Jtfd, FD_RTOL, f"∂transport/∂Q at {at}", scale=1.0)
    if at in ("Q=P", "P=I,Q=I"):
        # at Q = P: value 0, gradient 0, Hessian twice the metric, ∂log_P/∂Q the identity
        assert abs(val.item()) <= 1e-20
        assert np.max(np.abs(g)) <= 1e-12
        close(H, 2.0 * gram(P, B), RTOL_EXACT * 100, f"∇² sq_dist = 2·metric at {at}")
        close(J, np.stack([b.ravel(order="F") for b in B], axis=1), RTOL_EXACT * 100,
              "∂log_P(Q)/∂Q = id at Q = P")
    if at == "P=I,Q=I":
        close(H, 2.0 * np.eye(len(B)), RTOL_EXACT * 100, "∇² sq_dist(I, I) = 2 I")


def exp_points(n):
    rng = rng_for("exp-points", n)
    m = SPD(n)
    P = m.random_point(rng)
    I = np.eye(n)
    return {"generic": (P, m.random_tangent(P, rng)), "V=0": (P, np.zeros((n, n))),
            "P=I,V=0": (I, np.zeros((n, n))), "P=I,V=I": (I, I.copy()),
            "P=I,V=repeated": (I, np.diag([0.5] * (n - 1) + [-1.0])),
            "k100": (rand_spd(rng, n, 1e2), None)}


@pytest.mark.parametrize("n", NS)
@pytest.mark.parametrize("at", ["generic", "V=0", "P=I,V=0", "P=I,V=I", "P=I,V=repeated", "k100"])
def test_exp_jacobian_and_hessian(sx, n, at):
    m = SPD(n)
    B = m.tangent_basis()
    rng = rng_for("exp-deriv", n, at)
    P, V = exp_points(n)[at]
    if V is None:
        V = m.random_tangent(P, rng)
    Wt = rand_sym(rng, n)
    f = sx.exp_derivs(n)
    s, g, H, J = (npa(o) for o in f(dm(P), dm(V), np.zeros(len(B)), dm(Wt)))
    for name, arr in (("value", s), ("gradient", g), ("Hessian", H), ("Jacobian", J)):
        assert np.all(np.isfinite(arr)), f"exp {name} not finite at {at}"
    sc = np.linalg.norm(m.exp(P, V))
    lam = np.linalg.eigvalsh(P)[0]          # steps relative to the smallest eigenvalue of P
    Jfd = central(lambda Vx: m.exp(P, Vx).ravel(order="F"), V, B, FD_STEP * lam).T
    close(J, Jfd, FD_RTOL, f"∂exp/∂V vs differences at {at}", scale=sc)
    Jcf = np.stack([dexp_dir(P, V, b).ravel(order="F") for b in B], axis=1)
    close(J, Jcf, RTOL_SCIPY, f"∂exp/∂V vs the Fréchet derivative at {at}", scale=sc)
    close(g.ravel(), [np.sum(Wt * dexp_dir(P, V, b)) for b in B], RTOL_SCIPY, "∇⟨W, exp⟩",
          scale=sc)

    def grad(Vx):
        return np.array([np.sum(Wt * dexp_dir(P, Vx, b)) for b in B])

    Hfd = central(grad, V, B, HESS_STEP * lam).T
    close(H, Hfd, HESS_RTOL, f"∇²⟨W, exp⟩ vs differences at {at}", scale=sc)
    if at == "P=I,V=0":
        # exp(I, V) = expm(V): the second derivative is the symmetrised product
        Hx = np.array([[np.sum(Wt * (bi @ bj + bj @ bi)) / 2 for bj in B] for bi in B])
        close(H, Hx, RTOL_EXACT * 100, "∇²⟨W, expm(V)⟩ at V = 0")
        close(J, np.stack([b.ravel(order="F") for b in B], axis=1), RTOL_EXACT * 100,
              "∂exp/∂V = id at V = 0")


@pytest.mark.parametrize("n", NS)
def test_no_nan_at_identity(sx, n):
    """Regression: no value, gradient or Hessian is NaN at P = Q = I, V = 0 (repeated eigenvalues).

    Also at P = Q = 2I and along I → 2I."""
    I = np.eye(n)
    Z = np.zeros((n, n))
    f = sx.maps(n)
    for P, Q, V in ((I, I, Z), (2.0 * I, 2.0 * I, Z), (I, 2.0 * I, I)):
        outs = f(dm(P), dm(Q), dm(V), dm(I))
        for name, o in zip(f.name_out(), outs):
            assert np.all(np.isfinite(npa(o))), f"SPD({n}) {name} not finite at the identity"
    # forward and reverse directional derivatives of every map w.r.t. all arguments, along dense
    # random directions (a NaN anywhere in a Jacobian shows up); dist and norm excluded: √ at 0
    def build():
        P, Q, V, W = (ca.SX.sym(s, n, n) for s in "PQVW")
        outs = [ca.vec(e) for k, e in zip(f.name_out(), f(P, Q, V, W)) if k not in ("dist", "norm")]
        e = ca.vertcat(*outs)
        x = ca.vertcat(*[ca.vec(a) for a in (P, Q, V, W)])
        dx, de = ca.SX.sym("dx", x.numel()), ca.SX.sym("de", e.numel())
        return ca.Function("dirs", [P, Q, V, W, dx, de],
                           [ca.jtimes(e, x, dx), ca.jtimes(e, x, de, True)])
    dirs = sx.get(("nan-dirs", n), build)
    rng = rng_for("nan", n)
    fwd, rev = dirs(dm(I), dm(I), dm(Z), dm(I), rng.normal(size=dirs.size1_in(4)),
                    rng.normal(size=dirs.size1_in(5)))
    assert np.all(np.isfinite(npa(fwd))), f"SPD({n}): a forward derivative is not finite at I"
    assert np.all(np.isfinite(npa(rev))), f"SPD({n}): a reverse derivative is not finite at I"
    B = SPD(n).tangent_basis()
    val, g, H, _, _ = (npa(o) for o in sx.sq_dist_derivs(n)(dm(I), dm(I), np.zeros(len(B))))
    assert np.all(np.isfinite(H)) and np.all(np.isfinite(g)) and val.item() == 0.0
    close(H, 2.0 * np.eye(len(B)), RTOL_EXACT * 100, "∇² sq_dist at the identity")
    s, g, H, J = (npa(o) for o in sx.exp_derivs(n)(dm(I), dm(Z), np.zeros(len(B)), dm(I)))
    assert all(np.all(np.isfinite(a)) for a in (s, g, H, J))


# ============================================================================================
# sampling, basis, validation
# ============================================================================================
@pytest.mark.parametrize("n", NS)
def test_sampling_and_tangent_basis(n):
    m = SPD(n)
    rng = rng_for("sampling", n)
    P = m.random_point(rng, size=5)
    assert P.shape == (5, n, n)
    m.check_point(P)
    w = np.linalg.eigvalsh(P)
    assert np.all(w[:, -1] / w[:, 0] <= np.e ** 2 + 1e-9), "random_point is well conditioned"
    assert m.random_point(rng).shape == (n, n)
    V = m.random_tangent(P, rng, scale=0.5)
    assert V.shape == P.shape
    m.check_tangent(P, V)
    B = m.tangent_basis(P[0])
    assert B.shape == (m.dim, n, n) and m.dim == n * (n + 1) // 2
    # Gram matrix of the basis: each entry a sum of n² products of O(1) entries, ≤ n²·ε each way
    # (rtol=0: the default rtol of 1e-7 would loosen the diagonal)
    np.testing.assert_allclose(np.einsum("aij,bij->ab", B, B), np.eye(m.dim), rtol=0, atol=4 * n * n * 2.3e-16)
    np.testing.assert_array_equal(B, np.swapaxes(B, -1, -2))
    # isotropic in the metric: E‖v‖² = scale² · dim
    Vs = m.random_tangent(np.broadcast_to(P[0], (4000, n, n)), rng)
    mean = np.mean(m.inner(P[0], Vs, Vs))
    assert abs(mean / m.dim - 1.0) < 0.1


def _esc(s):
    return re.escape(s)


def test_constructor_and_check_point_validation():
    for bad in (0, 7, -1, 2.5, True, "3"):
        with pytest.raises(ValueError, match=r"SPD\(n\)"):
            SPD(bad)
    m = SPD(3)
    name = _esc(m.name)
    good = m.random_point(rng_for("valid"))
    np.testing.assert_array_equal(m.check_point(good), good)
    with pytest.raises(ValueError, match=name + ".*trailing shape"):
        m.check_point(np.eye(2))
    nan = good.copy()
    nan[1, 2] = np.nan
    with pytest.raises(ValueError, match=name + ".*non-finite"):
        m.check_point(nan)
    asym = good.copy()
    asym[0, 1] += 1e-3
    with pytest.raises(ValueError, match=name + ".*not symmetric"):
        m.check_point(asym)
    m.check_point(good + 1e-9 * np.triu(np.ones((3, 3)), 1))   # within the relative tolerance
    indef = np.diag([1.0, 2.0, -0.5])
    with pytest.raises(ValueError,
                       match=name + ".*not positive definite.*smallest eigenvalue -0.5"):
        m.check_point(indef)
    batch = np.stack([good, good, np.diag([1.0, 0.0, 1.0])])
    with pytest.raises(ValueError, match=r"point \(2,\).*smallest eigenvalue"):
        m.check_point(batch)
    with pytest.raises(ValueError, match=name + ".*not symmetric"):
        m.check_tangent(good, np.triu(np.ones((3, 3))))
    with pytest.raises(TypeError):
        m.check_point(ca.DM(good))


def test_maps_reject_bad_input():
    m = SPD(3)
    P = np.eye(3)
    with pytest.raises(ValueError, match=_esc("SPD(3)")):
        m.exp(np.eye(2), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=_esc("SPD(3)")):
        m.log(ca.SX.sym("P", 2, 2), ca.SX.sym("Q", 2, 2))
    with pytest.raises(ValueError, match="not positive definite"):
        m.log(np.diag([1.0, -1.0, 1.0]), P)
    with pytest.raises(ValueError, match=_esc("SPD(3)")):
        m.random_tangent(np.eye(2))
