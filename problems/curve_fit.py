"""The curve-fitting NLP of the paper's eq. (curve_fitting), built once per problem structure.

    min_z  Σ_k Σ_i ‖r(x_i^k, γ(s_i^k; z))‖²,      ‖r(x, y)‖² = d_M(x, y)²

Decision variables ``z`` live in tangent spaces around a nominal curve (the initial guess):

* δ ∈ ℝᵈ        first base point p₀ = exp_{p̄₀}(B₀ δ)   (absent when the start is fixed: p₀ = p̄₀)
* c₂ ∈ ℝᵈ       w₂,₀ = B₀ c₂
* c₃ⱼ ∈ ℝᵈ      w₃ⱼ = Bⱼ c₃ⱼ  (j = 0..J−1, or J−2 when the end point is fixed)

C⁰ and C¹ are imposed by construction through exp and its differential
(:func:`cdsm_casadi.curves.curve.chain_segments`), so they hold to machine precision and the NLP has
no equality constraints; a fixed end point x* is imposed the same way (w₃,J−1 = log_{p_{J−1}} x*).
The frames Bⱼ are constant on ℝⁿ, Lie algebras and Sym(n), and carried along the chain by
parallel transport on spheres.

Speed: samples are grouped by segment; a per-sample SX function returns the residual's
squared norm, its gradient and Gauss–Newton Hessian block in the segment's local parameters,
mapped over the samples with reduction, then pushed through the (small) Jacobian of the
chain. The data are NLP parameters, so one compiled problem serves every data set that fits
its per-segment capacities: each sample carries a weight (1 for data), and :meth:`CurveFitNLP.pack`
fills a segment's unused slots with weight-0 copies of a valid sample, which add exact zeros to
the objective, gradient and Hessian (the same iterates as an unpadded problem). ``fit_curve``
rounds the counts up to a coarse ladder (:func:`sample_capacity`), so the 26 LASA shapes share a
few compiled problems instead of one each.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from cdsm_casadi.core._layout import to_cols as _to_cols
from cdsm_casadi.core._ops import CA, as_shape as _shape, even_fn
from cdsm_casadi.core.messages import show
from cdsm_casadi.curves.curve import BezierCurve, next_segment
from cdsm_casadi.geometry import linalg as la
from cdsm_casadi.geometry.manifolds import SPD, Manifold


@dataclass
class CurveFitNLP:
    """The NLP and its handles. Build with :func:`build_curve_fit_nlp`."""

    manifold: Manifold
    n_segments: int
    counts: tuple[int, ...]
    end_fixed: bool
    c1: str
    n_z: int
    n_p: int
    z: ca.MX
    p: ca.MX
    f: ca.MX                       # objective expression (for exact-Hessian reference solves)
    fval: ca.Function              # (z, p) -> f
    grad: ca.Function              # (z, p) -> (f, ∇f)
    hess_gn: ca.Function           # (z, p) -> (f, ∇f, H_GN) (jacobians="closed-form": H_GN alone)
    chain: ca.Function             # (z, p) -> curve parameter vector
    layout: dict = field(default_factory=dict)
    start_fixed: bool = False

    # -- parameters ----------------------------------------------------------------------
    def pack(self, p0: np.ndarray, frame0: np.ndarray, x_end, t_local: list, x_data: list) -> np.ndarray:
        """Parameter vector from the nominal start, its frame (d, *tangent_shape), the fixed
        end point (or None), and per-segment local phases (n_j,) and data (n_j, *point_shape),
        n_j ≤ ``counts[j]``; the remaining slots of a segment get weight 0 (a copy of its last
        sample, or of p0 for an empty segment, so every term stays finite)."""
        M = self.manifold
        if len(t_local) != self.n_segments or len(x_data) != self.n_segments:
            raise ValueError(f"pack: {len(t_local)} phase and {len(x_data)} data blocks for "
                             f"{self.n_segments} segments")
        parts = [_to_cols(p0, M.point_shape), _frame_flat(frame0, M).ravel(order="F")]
        if self.end_fixed:
            parts.append(_to_cols(x_end, M.point_shape))
        for j, (t, x, cap) in enumerate(zip(t_local, x_data, self.counts)):
            t = np.asarray(t, dtype=float).ravel()
            n = t.size
            npt = parts[0].size                       # rows of xc: samples, flattened
            xc = _to_cols(x, M.point_shape).reshape(-1, npt) if np.size(x) else np.zeros((0, npt))
            if n > cap or xc.shape[0] != n:
                raise ValueError(f"pack: segment {j} has {n} phases and {xc.shape[0]} samples for "
                                 f"{cap} slots")
            pad_x = xc[-1] if n else parts[0]
            parts.append(np.concatenate([t, np.full(cap - n, t[-1] if n else 0.0)]))
            parts.append(np.concatenate([np.ones(n), np.zeros(cap - n)]))
            parts.append(np.vstack([xc, np.tile(pad_x, (cap - n, 1))]).ravel())
        out = np.concatenate(parts)
        if out.size != self.n_p:
            raise ValueError(f"parameter vector has {out.size} entries, NLP expects {self.n_p}")
        return out

    def curve(self, z, p, info=None) -> BezierCurve:
        return BezierCurve.from_vector(self.manifold, self.n_segments,
                                       np.array(self.chain(z, p)).ravel(), info=info)


def _frame_flat(frame, M):
    """(d, *tangent_shape) → (ntg, d): columns are the flattened basis vectors."""
    frame = np.asarray(frame, dtype=float)
    return _to_cols(frame, M.tangent_shape).T


def sample_capacity(n: int) -> int:
    """The slots of a segment with n samples: n rounded up to a multiple of max(8, 2^⌊log₂ n⌋/16),
    at most 1/16 more than n (8 for small n), so data sets of similar sizes share one NLP."""
    n = int(n)
    if n <= 0:
        return 0
    step = max(8, (1 << (n.bit_length() - 1)) // 16)
    return -(-n // step) * step


def _sample_terms(M: Manifold) -> tuple[ca.Function, ca.Function, ca.Function]:
    """Per-sample w·(r·r), w·(r·r, 2 Jᵀr) and w·(r·r, 2 Jᵀr, 2 JᵀJ) in θ = (p, w₂, w₃), with the
    sample's weight w (1 for data, 0 for the padding of :meth:`CurveFitNLP.pack`).

    r depends on w₂ and w₃ only through u = a w₂ + b w₃ (a = 2(1 − t)t, b = t²), so AD runs
    over (p, u) and J_θ = [J_p, a J_u, b J_u]: a third fewer directions than over θ.
    """
    npt, ntg = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape))
    th = ca.SX.sym("theta", npt + 2 * ntg)
    t, w = ca.SX.sym("t"), ca.SX.sym("w")
    x = ca.SX.sym("x", npt)
    p, u = ca.SX.sym("p", npt), ca.SX.sym("u", ntg)
    y = M.exp(_shape(p, M.point_shape), _shape(u, M.tangent_shape))
    r_pu = ca.vec(M.dist_residual(_shape(x, M.point_shape), y))
    residual = ca.Function("cf_residual", [p, u, x], [r_pu])
    local = ca.Function("cf_local", [p, u, x], [r_pu, ca.jacobian(r_pu, ca.vertcat(p, u))])
    a, b = 2 * (1 - t) * t, t * t
    u_t = a * th[npt:npt + ntg] + b * th[npt + ntg:]
    r, Jpu = local(th[:npt], u_t, x)
    Jr = ca.horzcat(Jpu[:, :npt], a * Jpu[:, npt:], b * Jpu[:, npt:])
    rr = ca.dot(r, r)
    g = 2 * ca.mtimes(Jr.T, r)
    f1 = ca.Function("cf_rr", [th, t, w, x], [w * ca.sumsqr(residual(th[:npt], u_t, x))])
    f2 = ca.Function("cf_rr_g", [th, t, w, x], [w * rr, w * g])
    f3 = ca.Function("cf_rr_g_h", [th, t, w, x], [w * rr, w * g, w * (2 * ca.mtimes(Jr.T, Jr))])
    return f1, f2, f3


#: sinh(x)/x by its Taylor series in x² below this x² (first dropped term x¹⁰/11! < 1e-17)
_SINHC_EPS = 0.02
_SINHC = [1.0, 1.0 / 6, 1.0 / 120, 1.0 / 5040, 1.0 / 362880]


def _sinhc_half(d):
    """sinh(d/2)/(d/2), Taylor-safe at d = 0."""
    return even_fn(CA, 0.25 * d * d, lambda q: ca.sinh(ca.sqrt(q)) / ca.sqrt(q), _SINHC, _SINHC_EPS)


def _spd_gauss_newton(M: SPD) -> ca.Function:
    """Per-sample w · 2 JᵀJ on SPD(n) in θ_sym = (p_ab, w₂_ab, w₃_ab), a ≤ b, in closed form: the
    Gauss–Newton Hessian of :func:`_sample_terms` (J the Jacobian of r = vec(log S) in θ) without
    differentiating the matrix functions, so its code stays small (SPD(6): ≈ 90k operations per
    sample where the automatic Jacobian of exp and log has 4.4M).

    With p = Lp Lpᵀ, X = Lp⁻¹ u Lp⁻ᵀ = V diag(λ) Vᵀ, y = exp_p(u) = F Fᵀ (F = Lp V e^{Λ/2}), Q = Vᵀ Lp⁻¹
    and a direction dp or du of the full coordinate (a, b) (sym(E_ab): the maps symmetrise their
    inputs), D̃ = Q sym(E_ab) Qᵀ, Daleckii–Krein for expm gives (dy = dp·expm(p⁻¹u) +
    p·Dexpm(p⁻¹u)[−p⁻¹ dp p⁻¹ u] for dp)

        F⁻¹ dy F⁻ᵀ = ψ ∘ D̃ (dp),   σ ∘ D̃ (du),   σ_kl = sinh(δ/2)/(δ/2),
        ψ_kl = cosh(δ/2) − ½(λ_k + λ_l) σ_kl,        δ = λ_k − λ_l.

    The residual's S = Lx⁻¹ y Lx⁻ᵀ = T̂ T̂ᵀ (T̂ = Lx⁻¹ F) = W diag(μ) Wᵀ; in its eigenbasis, with
    T = Wᵀ T̂, dS = T (F⁻¹ dy F⁻ᵀ) Tᵀ and D log(S)[dS] = Ψ ∘ (Wᵀ dS W), Ψ_kl = (ℓ_k − ℓ_l)/(μ_k − μ_l)
    = e^{−(ℓ_k+ℓ_l)/2} / (sinh(δ'/2)/(δ'/2)), ℓ = log μ, δ' = ℓ_k − ℓ_l. ‖r‖ is the Frobenius norm,
    which the orthogonal change of basis keeps. The eigen-decompositions are cyclic Jacobi sweeps
    (:func:`cdsm_casadi.geometry.linalg.eigh_sym`, values only); they enter the Hessian only, never the objective or its gradient.
    """
    n = M.n
    npt = n * n
    th = ca.SX.sym("theta", 3 * npt)
    t, w = ca.SX.sym("t"), ca.SX.sym("w")
    x = ca.SX.sym("x", npt)
    a, b = 2 * (1 - t) * t, t * t
    P = _shape(th[:npt], (n, n))
    U = _shape(a * th[npt:2 * npt] + b * th[2 * npt:], (n, n))
    Xd = _shape(x, (n, n))
    Lp = la.cholesky(0.5 * (P + P.T))
    lam, Vm = la.eigh_sym(la.whiten(Lp, U))
    Q = ca.mtimes(Vm.T, la.solve_lower(Lp, ca.SX.eye(n)))
    pairs = [(k, l) for k in range(n) for l in range(k, n)]      # the dim = n(n+1)/2 coordinates
    sig, psi = ca.SX(n, n), ca.SX(n, n)
    for k, l in pairs:
        s_kl = _sinhc_half(lam[k] - lam[l])
        sig[k, l] = sig[l, k] = s_kl
        psi[k, l] = psi[l, k] = ca.cosh(0.5 * (lam[k] - lam[l])) - 0.5 * (lam[k] + lam[l]) * s_kl
    That = la.solve_lower(la.cholesky(0.5 * (Xd + Xd.T)),
                          ca.mtimes(ca.mtimes(Lp, Vm), ca.diag(ca.exp(0.5 * lam))))
    mu, Wv = la.eigh_sym(ca.mtimes(That, That.T))
    T = ca.mtimes(Wv.T, That)
    ell = [ca.log(mu[k]) for k in range(n)]
    scale = []          # ω_kl Ψ_kl (ω = √2 off the diagonal: ‖c‖² = ‖matrix‖²_F)
    for k, l in pairs:
        om = 1.0 if k == l else np.sqrt(2.0)
        scale.append(om * ca.exp(-0.5 * (ell[k] + ell[l])) / _sinhc_half(ell[k] - ell[l]))
    cols = {"p": [], "u": []}
    for i, j in pairs:
        D = 0.5 * (ca.mtimes(Q[:, i], Q[:, j].T) + ca.mtimes(Q[:, j], Q[:, i].T))
        for kind, fac in (("p", psi), ("u", sig)):
            Md = ca.mtimes(ca.mtimes(T, fac * D), T.T)
            cols[kind].append(ca.vertcat(*[sc * Md[k, l] for sc, (k, l) in zip(scale, pairs)]))
    Cp, Cu = ca.horzcat(*cols["p"]), ca.horzcat(*cols["u"])
    Gpp, Gpu, Guu = ca.mtimes(Cp.T, Cp), ca.mtimes(Cp.T, Cu), ca.mtimes(Cu.T, Cu)
    H = ca.blockcat([[Gpp, a * Gpu, b * Gpu],
                     [a * Gpu.T, a * a * Guu, a * b * Guu],
                     [b * Gpu.T, a * b * Guu, b * b * Guu]])
    return ca.Function("cf_spd_gn", [th, t, w, x], [(2 * w) * H])


def _sym_selection(M: SPD) -> ca.DM:
    """The (3 dim, 3 n²) 0/1 matrix S with H_θ = Sᵀ H_sym S: the closed-form kernel's Hessian in
    the coordinates (p_ab, w₂_ab, w₃_ab), a ≤ b, on the full θ (column-major n × n blocks); the full
    coordinates (a, b) and (b, a) share one row."""
    n = M.n
    pairs = [(k, l) for k in range(n) for l in range(k, n)]
    idx = {pq: i for i, pq in enumerate(pairs)}
    S = ca.DM(3 * len(pairs), 3 * n * n)
    for blk in range(3):
        for j in range(n):
            for i in range(n):
                S[blk * len(pairs) + idx[(min(i, j), max(i, j))], blk * n * n + i + n * j] = 1.0
    return S


def _sample_gradient(M: Manifold) -> ca.Function:
    """Per-sample w·(r·r, ∇_θ r·r) by reverse-mode AD (one sweep, ≈ 3× the residual's cost)."""
    npt, ntg = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape))
    th = ca.SX.sym("theta", npt + 2 * ntg)
    t, w = ca.SX.sym("t"), ca.SX.sym("w")
    x = ca.SX.sym("x", npt)
    a, b = 2 * (1 - t) * t, t * t
    y = M.exp(_shape(th[:npt], M.point_shape),
              _shape(a * th[npt:npt + ntg] + b * th[npt + ntg:], M.tangent_shape))
    rr = ca.sumsqr(M.dist_residual(_shape(x, M.point_shape), y))
    return ca.Function("cf_rr_grad", [th, t, w, x], [w * rr, w * ca.gradient(rr, th)])


#: how :func:`build_curve_fit_nlp` differentiates the per-sample residual
JACOBIANS = ("inlined", "closed-form")


def build_curve_fit_nlp(manifold: Manifold, n_segments: int, counts, end_fixed: bool = False,
                        c1: str = "dexp", start_fixed: bool = False,
                        jacobians: str = "inlined") -> CurveFitNLP:
    """Build the fitting NLP for J = ``n_segments`` with ``counts[j]`` sample slots in segment j
    (each a phase, a weight and a point; :meth:`CurveFitNLP.pack` pads to them).

    jacobians : ``"inlined"`` (CasADi's automatic Jacobian of the inlined residual per sample,
        ∂θ/∂z by explicit Jacobians of the chain's steps) or ``"closed-form"`` (SPD(n) only, for
        the manifolds with ``symbolic_call_nodes`` whose automatic Jacobians are too large to
        compile: SPD(6) has 4.4M operations per sample, a 255 MB C file that gcc did not compile
        in 15 min). ``"closed-form"``: the gradient by one reverse sweep per sample, the same
        Gauss–Newton Hessian from :func:`_spd_gauss_newton` (Daleckii–Krein, no derivative of a
        matrix function), ∂θ/∂z by one forward sweep of the chain per decision variable (a loop
        over one small derivative function); ``hess_gn`` then returns the Hessian alone. The
        objective, gradient and Hessian are the same (to rounding), so are the iterates.
    """
    M, J = manifold, int(n_segments)
    counts = tuple(int(c) for c in counts)
    if len(counts) != J:
        raise ValueError(f"counts has {len(counts)} entries for {J} segments")
    if jacobians not in JACOBIANS:
        raise ValueError(f"jacobians must be one of {', '.join(JACOBIANS)}, got {show(jacobians)}")
    if jacobians == "closed-form":
        if not isinstance(M, SPD):
            raise ValueError(f"jacobians='closed-form' is for SPD(n), not {M.name}")
        return _build_closed_form_nlp(M, J, counts, end_fixed, c1, start_fixed)
    npt, ntg, d = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape)), M.dim
    n_free_w3 = J - 1 if end_fixed else J
    n_z = d * (1 + (0 if start_fixed else 1) + n_free_w3)

    # -- the chain: z, nominal → curve parameters θ (and ∂θ/∂z for the derivatives) ------
    n_nom = npt + ntg * d + (npt if end_fixed else 0)
    z = ca.MX.sym("z", n_z)
    nom = ca.MX.sym("nominal", n_nom)
    chain_theta = ca.Function("cf_chain", [z, nom], list(_chain(M, J, n_free_w3, c1, z, nom, False, start_fixed)))
    chain_jac = ca.Function("cf_chain_jac", [z, nom], list(_chain(M, J, n_free_w3, c1, z, nom, True, start_fixed)))

    # -- MX problem: per-segment reductions over samples ---------------------------------
    f1, f2, f3 = _sample_terms(M)
    z = ca.MX.sym("z", n_z)
    n_p = n_nom + sum(c * (2 + npt) for c in counts)
    p = ca.MX.sym("p", n_p)
    theta_f = chain_theta(z, p[:n_nom])          # objective only: no chain Jacobian
    theta_mx, G = chain_jac(z, p[:n_nom])
    f_val, f_grad, f_hess, f_grad_only = 0, 0, 0, 0
    off = n_nom
    idx_p = lambda j: list(range(j * npt, (j + 1) * npt))  # noqa: E731
    idx_w2 = lambda j: list(range(J * npt + j * ntg, J * npt + (j + 1) * ntg))  # noqa: E731
    idx_w3 = lambda j: list(range(J * (npt + ntg) + j * ntg, J * (npt + ntg) + (j + 1) * ntg))  # noqa: E731
    for j, n in enumerate(counts):
        t = ca.reshape(p[off:off + n], 1, n)
        off += n
        wt = ca.reshape(p[off:off + n], 1, n)
        off += n
        X = ca.reshape(p[off:off + n * npt], npt, n)
        off += n * npt
        if n == 0:
            continue
        idx = idx_p(j) + idx_w2(j) + idx_w3(j)
        th_j, G_j = theta_mx[idx], G[idx, :]
        m1 = f1.map(f"cf_rr_map{j}", "serial", n, [0], [0])
        m2 = f2.map(f"cf_rg_map{j}", "serial", n, [0], [0, 1])
        m3 = f3.map(f"cf_rgh_map{j}", "serial", n, [0], [0, 1, 2])
        f_val = f_val + m1(theta_f[idx], t, wt, X)
        _, g_only = m2(th_j, t, wt, X)
        f_grad_only = f_grad_only + ca.mtimes(G_j.T, g_only)
        rr, g, H = m3(th_j, t, wt, X)
        f_grad = f_grad + ca.mtimes(G_j.T, g)
        f_hess = f_hess + ca.mtimes(G_j.T, ca.mtimes(H, G_j))
    fval = ca.Function("cf_f", [z, p], [f_val])
    grad = ca.Function("cf_grad", [z, p], [f_val, f_grad_only])
    hess = ca.Function("cf_hess", [z, p], [f_val, f_grad, ca.triu(f_hess)])
    chain = ca.Function("cf_theta", [z, p], [theta_f])
    return CurveFitNLP(M, J, counts, end_fixed, c1, n_z, n_p, z, p, f_val, fval, grad, hess, chain,
                       layout={"n_nominal": n_nom}, start_fixed=start_fixed)


def _build_closed_form_nlp(M: SPD, J: int, counts, end_fixed: bool, c1: str, start_fixed: bool) -> CurveFitNLP:
    """:func:`build_curve_fit_nlp` with ``jacobians="closed-form"`` (see there).

    The NLP functions are a small MX glue (:func:`closed_form_functions`) around five pieces, stored in
    ``layout["pieces"]`` for compiling on their own (two libraries that compile in parallel):
    ``cf_chain`` (z, nominal) → θ; ``cf_chain_dz`` (z, nominal, θ) → ∂θ/∂z; ``cf_samples_f``
    (θ, p) → f; ``cf_samples_g`` (θ, p) → (f, ∂f/∂θ); ``cf_samples_h`` (θ, p) → the per-segment
    Gauss–Newton Hessians in θ_sym (columns side by side).
    """
    npt, ntg, d = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape)), M.dim
    n_free_w3 = J - 1 if end_fixed else J
    n_z = d * (1 + (0 if start_fixed else 1) + n_free_w3)
    n_nom = npt + ntg * d + (npt if end_fixed else 0)
    n_p = n_nom + sum(c * (2 + npt) for c in counts)
    n_th = J * (npt + 2 * ntg)
    z = ca.MX.sym("z", n_z)
    nom = ca.MX.sym("nominal", n_nom)
    kernels = (_first_point(M), _segment_step(M, c1), _last_segment(M))     # one copy each in the C
    chain = ca.Function("cf_chain", [z, nom], list(_chain(M, J, n_free_w3, c1, z, nom, False, start_fixed, kernels)))
    theta = ca.MX.sym("theta", n_th)
    dz = ca.Function("cf_chain_dz", [z, nom, theta], [_chain_dz(M, J, n_free_w3, z, nom, start_fixed, kernels)])

    th = ca.SX.sym("theta", npt + 2 * ntg)
    t, w, x = ca.SX.sym("t"), ca.SX.sym("w"), ca.SX.sym("x", npt)
    u = (2 * (1 - t) * t) * th[npt:npt + ntg] + (t * t) * th[npt + ntg:]
    r = M.dist_residual(_shape(x, M.point_shape), M.exp(_shape(th[:npt], M.point_shape), _shape(u, M.tangent_shape)))
    f1 = ca.Function("cf_rr", [th, t, w, x], [w * ca.sumsqr(r)])
    f2 = _sample_gradient(M)
    f3 = _spd_gauss_newton(M)
    p = ca.MX.sym("p", n_p)
    f_val, g_th, hs = 0, [ca.MX(npt + 2 * ntg, 1)] * J, [ca.MX(3 * d, 3 * d)] * J
    off = n_nom
    for j, n in enumerate(counts):
        tj = ca.reshape(p[off:off + n], 1, n)
        wt = ca.reshape(p[off + n:off + 2 * n], 1, n)
        X = ca.reshape(p[off + 2 * n:off + 2 * n + n * npt], npt, n)
        off += n * (2 + npt)
        if n == 0:
            continue
        th_j = theta[_segment_index(M, J, j)]
        f_val = f_val + f1.map(f"cf_rr_map{j}", "serial", n, [0], [0])(th_j, tj, wt, X)
        g_th[j] = f2.map(f"cf_rg_map{j}", "serial", n, [0], [0, 1])(th_j, tj, wt, X)[1]
        hs[j] = f3.map(f"cf_gn_map{j}", "serial", n, [0], [0])(th_j, tj, wt, X)
    pieces = {
        "cf_chain": chain, "cf_chain_dz": dz,
        "cf_samples_f": ca.Function("cf_samples_f", [theta, p], [f_val]),
        "cf_samples_g": ca.Function("cf_samples_g", [theta, p], [f_val, _unsegment(M, J, g_th)]),
        "cf_samples_h": ca.Function("cf_samples_h", [theta, p], [ca.horzcat(*hs)]),
    }
    return closed_form_nlp(M, J, counts, end_fixed, c1, start_fixed, pieces)


def closed_form_nlp(M: SPD, J: int, counts, end_fixed: bool, c1: str, start_fixed: bool,
                    pieces: dict) -> CurveFitNLP:
    """The closed-form NLP around its ``pieces`` (symbolic, from :func:`_build_closed_form_nlp`, or
    compiled ones of the same names and signatures: a cached build loads without rebuilding)."""
    counts = tuple(int(c) for c in counts)
    npt, ntg, d = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape)), M.dim
    n_z = d * (1 + (0 if start_fixed else 1) + (J - 1 if end_fixed else J))
    n_nom = npt + ntg * d + (npt if end_fixed else 0)
    n_p = n_nom + sum(c * (2 + npt) for c in counts)
    fval, grad, hess, chain, grad_hess = closed_form_functions(M, J, n_z, n_p, n_nom, pieces)
    z, p = ca.MX.sym("z", n_z), ca.MX.sym("p", n_p)
    return CurveFitNLP(M, J, counts, end_fixed, c1, n_z, n_p, z, p, fval(z, p), fval, grad, hess, chain,
                       layout={"n_nominal": n_nom, "jacobians": "closed-form", "pieces": pieces,
                               "grad_hess": grad_hess},
                       start_fixed=start_fixed)


class _GradHessAtOnce:
    """∇f and the Gauss–Newton Hessian from one evaluation: IPOPT asks for both at every iterate,
    separately, and on SPD(6) each would spend half its time on the same ∂θ/∂z. The gradient call
    evaluates ``cf_grad_hess`` and keeps its H for a Hessian call at the same (z, p) in the same
    thread (``threading.local``: concurrent solves never see each other's); any other point is
    evaluated afresh."""

    def __init__(self, grad_hess: ca.Function):
        self.fun = grad_hess
        self.local = threading.local()

    def __call__(self, z, p):
        key = (z.tobytes(), p.tobytes())
        last = getattr(self.local, "last", None)
        if last is None or last[0] != key:
            f, g, H = self.fun(z, p)
            last = (key, (f, g, H))
            self.local.last = last
        return last[1]


class _Piece(ca.Callback):
    """One output of :class:`_GradHessAtOnce` as a CasADi Function (no derivatives)."""

    def __init__(self, name, shared, n_z, n_p, which):
        ca.Callback.__init__(self)
        self.shared, self.n_z, self.n_p, self.which = shared, n_z, n_p, which
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return 2 if self.which == "grad" else 4

    def get_n_out(self):
        return 2 if self.which == "grad" else 1

    def get_name_in(self, i):
        return ("x", "p", "lam_f", "lam_g")[i]

    def get_name_out(self, i):
        return ("f", "grad_f_x")[i] if self.which == "grad" else "triu_hess_gamma_x_x"

    def get_sparsity_in(self, i):
        return [ca.Sparsity.dense(self.n_z, 1), ca.Sparsity.dense(self.n_p, 1),
                ca.Sparsity.dense(1, 1), ca.Sparsity(0, 1)][i]

    def get_sparsity_out(self, i):
        if self.which == "grad":
            return ca.Sparsity.dense(1, 1) if i == 0 else ca.Sparsity.dense(self.n_z, 1)
        return ca.Sparsity.upper(self.n_z)

    def eval(self, args):
        f, g, H = self.shared(np.asarray(args[0]).ravel(), np.asarray(args[1]).ravel())
        return [f, g] if self.which == "grad" else [float(args[2]) * H]


def _sym_seeds(n: int) -> tuple[ca.DM, ca.DM]:
    """(n², dim) seeds ½(E_ab + E_ba) (E_aa on the diagonal), a ≤ b, column-major, and the (dim, n²)
    S summing the rows (a, b) and (b, a): for f of sym(X) only, ∂f[dX] = (∂f[seeds]) S dX."""
    pairs = [(a, b) for a in range(n) for b in range(a, n)]
    seeds, S = ca.DM(n * n, len(pairs)), ca.DM(len(pairs), n * n)
    for q, (a, b) in enumerate(pairs):
        for i, j in {(a, b), (b, a)}:
            seeds[i + n * j, q] = 1.0 if a == b else 0.5
            S[q, i + n * j] = 1.0
    return seeds, S


def _chain_dz(M: SPD, J, n_free_w3, z, nom, start_fixed, kernels):
    """∂θ/∂z of :func:`_chain` on SPD(n), step by step: each step's forward derivative on the seeds
    of its own inputs (p_j, w₂ⱼ by the dim symmetric directions: the maps read sym(·); c₃ⱼ by unit
    seeds), mapped over the seeds, then the chain rule as matrix products. 2 dim + (J − 1)·3 dim
    sweeps of one step (J = 4, SPD(6): 231) against n_z sweeps of the whole chain (504)."""
    npt, ntg, d = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape)), M.dim
    n_z = z.numel()
    seeds, S = _sym_seeds(M.n)
    first, step, last = kernels
    p0n, B0, xe = nom[:npt], nom[npt:npt + ntg * d], nom[npt + ntg * d:]
    o = 0 if start_fixed else d
    delta = ca.MX(d, 1) if start_fixed else z[:d]

    def sweeps(f, ins, seed_blocks, name):
        """f's forward derivative at ins along the given input seeds (None: zero), side by side."""
        outs = f.call(ins)
        k = max(b.shape[1] for b in seed_blocks if b is not None)
        fwd = f.forward(1).map(name, "serial", k, list(range(len(ins) + len(outs)))
                               + [len(ins) + len(outs) + i for i, b in enumerate(seed_blocks) if b is None], [])
        args = list(ins) + list(outs) + [b if b is not None else ca.DM(ins[i].numel(), 1)
                                         for i, b in enumerate(seed_blocks)]
        return outs, fwd.call(args)

    def in_z(block, a):             # a (rows × k) derivative block on z[a : a + k]
        return ca.horzcat(ca.MX(block.shape[0], a), block, ca.MX(block.shape[0], n_z - a - block.shape[1]))

    k0 = o + d                      # (δ, c₂) = z[:k0]
    seed_first = [None, None, ca.DM.eye(k0)[:d, :] if not start_fixed else None, ca.DM.eye(k0)[o:, :]]
    (p, w2, B), (dp, dw2, _) = sweeps(first, [p0n, B0, delta, z[o:o + d]], seed_first, "cf_first_dz")
    Dp, Dw2 = in_z(dp, 0), in_z(dw2, 0)
    eye3 = ca.DM.eye(3 * d)
    Dps, Dw2s, Dw3s = [], [], []
    for j in range(J):
        Dps.append(Dp)
        Dw2s.append(Dw2)
        if j < n_free_w3:
            a = o + d + j * d
            (w3, pn, w2n, B), (jw3, jpn, jw2n, _) = sweeps(
                step, [p, w2, B, z[a:a + d]],
                [ca.mtimes(seeds, eye3[:d, :]), ca.mtimes(seeds, eye3[d:2 * d, :]), None, eye3[2 * d:, :]],
                f"cf_step_dz{j}")
            Din = ca.vertcat(ca.mtimes(S, Dp), ca.mtimes(S, Dw2))
            Dw3, Dp, Dw2 = (ca.mtimes(Jo[:, :2 * d], Din) + in_z(Jo[:, 2 * d:], a) for Jo in (jw3, jpn, jw2n))
            p, w2 = pn, w2n
        else:  # fixed end point (last segment only): w₃ = log_{p} x*
            (w3,), (jw3,) = sweeps(last, [p, xe], [seeds, None], "cf_last_dz")
            Dw3 = ca.mtimes(jw3, ca.mtimes(S, Dp))
        Dw3s.append(Dw3)
    return ca.vertcat(*Dps, *Dw2s, *Dw3s)


def _segment_index(M, J, j):
    """Indices of segment j's (p_j, w₂ⱼ, w₃ⱼ) in the curve vector θ."""
    npt, ntg = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape))
    return (list(range(j * npt, (j + 1) * npt)) + list(range(J * npt + j * ntg, J * npt + (j + 1) * ntg))
            + list(range(J * (npt + ntg) + j * ntg, J * (npt + ntg) + (j + 1) * ntg)))


def _unsegment(M, J, blocks):
    """Per-segment (p_j, w₂ⱼ, w₃ⱼ) blocks back in the curve vector's order."""
    npt, ntg = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape))
    return ca.vertcat(*[b[:npt] for b in blocks], *[b[npt:npt + ntg] for b in blocks],
                      *[b[npt + ntg:] for b in blocks])


def closed_form_functions(M: SPD, J: int, n_z: int, n_p: int, n_nom: int, pieces: dict):
    """(``cf_f``, ``cf_grad``, ``cf_hess``, ``cf_theta``, ``cf_grad_hess``: f, ∇f and H from one
    ∂θ/∂z) of the closed-form NLP as MX glue around
    its ``pieces`` (the symbolic ones of :func:`_build_closed_form_nlp`, or compiled ones with the same
    names and signatures): ∇f = (∂θ/∂z)ᵀ ∂f/∂θ, H = Σⱼ (S ∂θⱼ/∂z)ᵀ Hⱼ (S ∂θⱼ/∂z) with S the
    full-to-symmetric coordinates (:func:`_sym_selection`)."""
    z, p = ca.MX.sym("z", n_z), ca.MX.sym("p", n_p)
    theta = pieces["cf_chain"](z, p[:n_nom])
    G = pieces["cf_chain_dz"](z, p[:n_nom], theta)
    f, g_th = pieces["cf_samples_g"].call([theta, p])
    hs = pieces["cf_samples_h"](theta, p)
    Sel = _sym_selection(M)
    k = Sel.shape[0]
    H = 0
    for j in range(J):
        Gj = ca.mtimes(Sel, G[_segment_index(M, J, j), :])
        H = H + ca.mtimes(Gj.T, ca.mtimes(hs[:, j * k:(j + 1) * k], Gj))
    return (ca.Function("cf_f", [z, p], [pieces["cf_samples_f"](theta, p)]),
            ca.Function("cf_grad", [z, p], [f, ca.mtimes(G.T, g_th)]),
            ca.Function("cf_hess", [z, p], [ca.triu(H)]),
            ca.Function("cf_theta", [z, p], [theta]),
            ca.Function("cf_grad_hess", [z, p], [f, ca.mtimes(G.T, g_th), ca.triu(H)]))


def _chain(M, J, n_free_w3, c1, z, nom, with_jac, start_fixed=False, kernels=None):
    """θ = (p_j, w₂ⱼ, w₃ⱼ)_j from z and the nominal (p̄₀, B̄₀[, x*]); with ∂θ/∂z if asked.

    One SX function (plus its local Jacobian) per kind of step, called J times from an MX
    graph; ∂θ/∂z is propagated by explicit chain-rule products, so the generated code stays
    the size of one step whatever J is.
    """
    npt, ntg, d = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape)), M.dim
    n_z = z.numel()
    wrap = _with_jacobian if with_jac else (lambda f: f)
    kernels = kernels or (_first_point(M), _segment_step(M, c1), _last_segment(M))
    first, step, last = (wrap(f) for f in kernels)
    p0n, B0, xe = nom[:npt], nom[npt:npt + ntg * d], nom[npt + ntg * d:]
    eye = ca.MX.eye(n_z)
    Dz = lambda a, b: eye[a:b, :]  # noqa: E731  (∂ z[a:b] / ∂z)
    o = 0 if start_fixed else d           # z = [δ (free start only), c₂, c₃,₀, ...]
    delta = ca.MX(d, 1) if start_fixed else z[:d]
    outs = first.call([p0n, B0, delta, z[o:o + d]])
    p_j, w2_j, B_j = outs[:3]
    if with_jac:
        D_delta = ca.MX(d, n_z) if start_fixed else Dz(0, d)
        D_out = ca.mtimes(outs[3], ca.vertcat(ca.MX(npt + ntg * d, n_z), D_delta, Dz(o, o + d)))
        Dp, Dw2, DB = D_out[:npt, :], D_out[npt:npt + ntg, :], D_out[npt + ntg:, :]
    ps, w2s, w3s, Dps, Dw2s, Dw3s = [], [], [], [], [], []
    for j in range(J):
        ps.append(p_j)
        w2s.append(w2_j)
        if with_jac:
            Dps.append(Dp)
            Dw2s.append(Dw2)
        if j < n_free_w3:
            a = o + d + j * d
            outs = step.call([p_j, w2_j, B_j, z[a:a + d]])
            w3_j, p_j, w2_j, B_j = outs[:4]
            if with_jac:
                D_out = ca.mtimes(outs[4], ca.vertcat(Dp, Dw2, DB, Dz(a, a + d)))
                Dw3 = D_out[:ntg, :]
                Dp, Dw2, DB = (D_out[ntg:ntg + npt, :], D_out[ntg + npt:2 * ntg + npt, :],
                               D_out[2 * ntg + npt:, :])
        else:  # fixed end point (last segment only): w₃ = log_{p} x*
            outs = last.call([p_j, xe])
            w3_j = outs[0]
            if with_jac:
                Dw3 = ca.mtimes(outs[1][:, :npt], Dp)
        w3s.append(w3_j)
        if with_jac:
            Dw3s.append(Dw3)
    theta = ca.vertcat(*ps, *w2s, *w3s)
    return (theta, ca.vertcat(*Dps, *Dw2s, *Dw3s)) if with_jac else (theta,)


def _with_jacobian(f: ca.Function) -> ca.Function:
    """f's outputs plus the Jacobian of all (vectorised) outputs w.r.t. all inputs."""
    ins = f.sx_in()
    outs = f.call(ins)
    jac = ca.jacobian(ca.vertcat(*[ca.vec(o) for o in outs]), ca.vertcat(*[ca.vec(i) for i in ins]))
    return ca.Function(f.name() + "_jac", ins, [*outs, jac])


def _first_point(M):
    """(p̄₀, B̄₀, δ, c₂) → (p₀, w₂,₀, B₀): the first base point and its frame."""
    npt, ntg, d = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape)), M.dim
    p0n, B0v = ca.SX.sym("p0n", npt), ca.SX.sym("B0", ntg * d)
    B0 = ca.reshape(B0v, ntg, d)
    delta, c2 = ca.SX.sym("delta", d), ca.SX.sym("c2", d)
    P0 = _shape(p0n, M.point_shape)
    p0 = M.exp(P0, M.to_tangent(P0, _shape(ca.mtimes(B0, delta), M.tangent_shape)))
    B = B0 if M.constant_tangent_frame else _transport_frame(M, P0, p0, B0)
    w2 = M.to_tangent(p0, _shape(ca.mtimes(B, c2), M.tangent_shape))
    return ca.Function("cf_first", [p0n, B0v, delta, c2], [ca.vec(p0), ca.vec(w2), ca.vec(B)])


def _segment_step(M, c1):
    """(p_j, w₂ⱼ, B_j, c₃ⱼ) → (w₃ⱼ, p_{j+1}, w₂,ⱼ₊₁, B_{j+1}) by C⁰/C¹ (and frame transport)."""
    npt, ntg, d = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape)), M.dim
    p, w2 = ca.SX.sym("p", npt), ca.SX.sym("w2", ntg)
    Bv, c3 = ca.SX.sym("B", ntg * d), ca.SX.sym("c3", d)
    B = ca.reshape(Bv, ntg, d)
    P, W2 = _shape(p, M.point_shape), _shape(w2, M.tangent_shape)
    w3 = M.to_tangent(P, _shape(ca.mtimes(B, c3), M.tangent_shape))
    pn, w2n = next_segment(M, P, W2, w3, c1)
    Bn = B if M.constant_tangent_frame else _transport_frame(M, P, pn, B)
    return ca.Function("cf_step", [p, w2, Bv, c3], [ca.vec(w3), ca.vec(pn), ca.vec(w2n), ca.vec(Bn)])


def _last_segment(M):
    """(p_{J−1}, x*) → w₃ = log_{p_{J−1}} x*: the fixed end point."""
    npt = int(np.prod(M.point_shape))
    p, xe = ca.SX.sym("p", npt), ca.SX.sym("x_end", npt)
    w3 = M.log(_shape(p, M.point_shape), _shape(xe, M.point_shape))
    return ca.Function("cf_last", [p, xe], [ca.vec(w3)])


def _transport_frame(M, x, y, B):
    """Transport each column of the flat frame B (ntg, d) from T_x to T_y."""
    cols = [ca.vec(M.transport(x, y, _shape(B[:, k], M.tangent_shape))) for k in range(B.shape[1])]
    return ca.horzcat(*cols)


def default_solver_options(print_level: int = 0) -> dict:
    """IPOPT options for the fit (override any of them through ``fit_curve(ipopt_options=...)``)."""
    return {
        "print_time": False,
        "calc_lam_p": False,
        "ipopt.print_level": print_level,
        "ipopt.sb": "yes",
        "ipopt.tol": 1e-10,
        "ipopt.acceptable_tol": 1e-8,
        "ipopt.max_iter": 200,
    }


def make_solver(nlp: CurveFitNLP, hessian: str = "gauss-newton", options: dict | None = None,
                compiled: dict | None = None) -> ca.Function:
    """An IPOPT ``nlpsol`` for the NLP.

    hessian : "gauss-newton" (2 JᵀJ through the chain; the fast default) or "exact" (CasADi's
        exact Hessian of the objective; the slow reference).
    compiled : optional ``{name: Function}`` replacing ``cf_f``, ``cf_grad``, ``cf_hess`` with
        compiled versions (see :func:`cdsm_casadi.core._build.compile_cached`).
    """
    opts = default_solver_options()
    opts.update(options or {})
    funcs = {"cf_f": nlp.fval, "cf_grad": nlp.grad, "cf_hess": nlp.hess_gn}
    funcs.update(compiled or {})
    z = ca.MX.sym("z", nlp.n_z)
    p = ca.MX.sym("p", nlp.n_p)
    if hessian == "exact":
        f = nlp.fval(z, p)
        return ca.nlpsol("curve_fit_exact", "ipopt", {"x": z, "p": p, "f": f}, opts)
    if hessian != "gauss-newton":
        raise ValueError(f"hessian must be 'gauss-newton' or 'exact', got {show(hessian)}")
    f = funcs["cf_f"](z, p)
    fg = funcs["cf_grad"](z, p)
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", 0, 1)
    H = funcs["cf_hess"].call([z, p])[-1]          # (f, ∇f, H), or H alone (closed-form)
    if nlp.layout.get("jacobians") == "closed-form":
        # no reverse derivative of f (nlpsol's nlp_grad, which calc_lam_p off never calls): its
        # pieces have none (compiled, it would be every kernel's reverse sweep: SPD(6), 160k more
        # lines of C), and setting it up through finite differences took 4 s
        opts["no_nlp_grad"] = True
        # ∇f and H of one iterate from one ∂θ/∂z (the callbacks live in the NLP's layout: a
        # Callback must outlive the solver that calls it)
        shared = _GradHessAtOnce(nlp.layout["grad_hess"])
        nlp.layout["callbacks"] = (_Piece("grad_f", shared, nlp.n_z, nlp.n_p, "grad"),
                                   _Piece("hess_lag", shared, nlp.n_z, nlp.n_p, "hess"))
        opts["grad_f"], opts["hess_lag"] = nlp.layout["callbacks"]
        return ca.nlpsol("curve_fit_gn", "ipopt", {"x": z, "p": p, "f": f}, opts)
    opts["grad_f"] = ca.Function("grad_f", [z, p], [fg[0], fg[1]], ["x", "p"], ["f", "grad_f_x"])
    opts["hess_lag"] = ca.Function("hess_lag", [z, p, lam_f, lam_g], [lam_f * H],
                                   ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    return ca.nlpsol("curve_fit_gn", "ipopt", {"x": z, "p": p, "f": f}, opts)
