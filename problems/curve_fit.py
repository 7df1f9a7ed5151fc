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

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from cdsm_casadi.core._layout import to_cols as _to_cols
from cdsm_casadi.core._ops import as_shape as _shape
from cdsm_casadi.core.messages import show
from cdsm_casadi.curves.curve import BezierCurve, next_segment
from cdsm_casadi.geometry.manifolds import Manifold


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
    hess_gn: ca.Function           # (z, p) -> (f, ∇f, H_GN)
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


def build_curve_fit_nlp(manifold: Manifold, n_segments: int, counts, end_fixed: bool = False,
                        c1: str = "dexp", start_fixed: bool = False) -> CurveFitNLP:
    """Build the fitting NLP for J = ``n_segments`` with ``counts[j]`` sample slots in segment j
    (each a phase, a weight and a point; :meth:`CurveFitNLP.pack` pads to them)."""
    M, J = manifold, int(n_segments)
    counts = tuple(int(c) for c in counts)
    if len(counts) != J:
        raise ValueError(f"counts has {len(counts)} entries for {J} segments")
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


def _chain(M, J, n_free_w3, c1, z, nom, with_jac, start_fixed=False):
    """θ = (p_j, w₂ⱼ, w₃ⱼ)_j from z and the nominal (p̄₀, B̄₀[, x*]); with ∂θ/∂z if asked.

    One SX function (plus its local Jacobian) per kind of step, called J times from an MX
    graph; ∂θ/∂z is propagated by explicit chain-rule products, so the generated code stays
    the size of one step whatever J is.
    """
    npt, ntg, d = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape)), M.dim
    n_z = z.numel()
    wrap = _with_jacobian if with_jac else (lambda f: f)
    first, step, last = wrap(_first_point(M)), wrap(_segment_step(M, c1)), wrap(_last_segment(M))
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
    H = funcs["cf_hess"](z, p)[2]
    opts["grad_f"] = ca.Function("grad_f", [z, p], [fg[0], fg[1]], ["x", "p"], ["f", "grad_f_x"])
    opts["hess_lag"] = ca.Function("hess_lag", [z, p, lam_f, lam_g], [lam_f * H],
                                   ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    return ca.nlpsol("curve_fit_gn", "ipopt", {"x": z, "p": p, "f": f}, opts)
