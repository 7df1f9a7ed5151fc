"""The phase NLP (the paper's section 4-D): a composite quadratic Bézier σ(τ) on [0, 1] and a
duration T.

Variables: w₂,₀ and w₃,ⱼ (j = 0..J−1) of the 1-D chain (p₀ = 0, p_{j+1} = p_j + w₃ⱼ,
w₂,ⱼ₊₁ = w₃ⱼ − w₂ⱼ: C⁰ and C¹ by construction) and T (free) — or T fixed.
Constraints: σ(1) = Σ w₃ⱼ = 1; σ' ≥ ε at both ends of every segment (σ' is linear on a
segment, so this is σ' ≥ ε everywhere); ‖γ'(σ(τ_k))‖ σ'(τ_k) ≤ v̄ T at the collocation points;
optionally |d/dτ(‖γ'‖ σ')| ≤ ā T² there.
Objective: T (minimum time) or Σ_k (σ(τ_k) − σ_ref(τ_k))² (track a reference timing).

The spatial curve enters as parameters (its flat vector) together with v̄, ā and the reference,
so one built problem serves every curve with the same manifold and segment count.
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np

from cdsm_casadi.curves.curve import BezierCurve, symbolic_eval


def chain(J, w2_0, w3):
    """Knot values σ(j/J) and w₂ⱼ of the C¹ chain."""
    knots, w2 = [0.0], [w2_0]
    for j in range(J):
        knots.append(knots[j] + w3[j])
        if j < J - 1:
            w2.append(w3[j] - w2[j])
    return knots, w2


def build_phase_nlp(manifold, curve_segments, J, tau, fixed_T: bool, with_acc: bool, eps=1e-3):
    """NLP dict with parameters p = [curve vector, v̄, ā, T (fixed-T only), σ_ref(τ_k)...]."""
    M = manifold
    n_curve = BezierCurve.param_size(M, curve_segments)
    N = len(tau)
    x = ca.MX.sym("x", J + 1 + (0 if fixed_T else 1))
    p = ca.MX.sym("p", n_curve + 3 + N)
    theta, v_max, a_max, T_fix = p[:n_curve], p[n_curve], p[n_curve + 1], p[n_curve + 2]
    sig_ref = p[n_curve + 3:]
    w2_0, w3 = x[0], [x[1 + j] for j in range(J)]
    Tv = T_fix if fixed_T else x[J + 1]
    knots, w2 = chain(J, w2_0, w3)
    s_sym, th_sym = ca.SX.sym("s"), ca.SX.sym("theta", n_curve)
    xs, vs = symbolic_eval(M, curve_segments, s_sym, th_sym)
    c_expr = M.norm(xs, vs)
    speed = ca.Function("speed", [s_sym, th_sym], [c_expr, ca.jtimes(c_expr, s_sym, ca.DM(1.0))])
    sig, dsig, ddsig = [], [], []
    for tk in tau:
        j = min(int(np.floor(tk * J)), J - 1)
        u = tk * J - j
        sig.append(knots[j] + 2 * (1 - u) * u * w2[j] + u * u * w3[j])
        dsig.append(J * (2 * (1 - 2 * u) * w2[j] + 2 * u * w3[j]))
        ddsig.append(J * J * (2 * w3[j] - 4 * w2[j]))
    sig, dsig, ddsig = ca.horzcat(*sig), ca.horzcat(*dsig), ca.horzcat(*ddsig)
    c, dc = speed.map(N, "serial")(ca.fmin(ca.fmax(sig, 0.0), 1.0), ca.repmat(theta, 1, N))
    g = [knots[J]]
    lbg, ubg = [1.0], [1.0]
    ends = []
    for j in range(J):
        ends += [2 * J * w2[j], 2 * J * (w3[j] - w2[j])]
    g.append(ca.vertcat(*ends) - eps * Tv * 0 - eps)
    lbg += [0.0] * (2 * J)
    ubg += [np.inf] * (2 * J)
    g.append((c * dsig).T - v_max * Tv)
    lbg += [-np.inf] * N
    ubg += [0.0] * N
    if with_acc:
        acc = (dc * dsig * dsig + c * ddsig).T
        g += [acc - a_max * Tv * Tv, acc + a_max * Tv * Tv]
        lbg += [-np.inf] * N + [0.0] * N
        ubg += [0.0] * N + [np.inf] * N
    f = ca.sumsqr(sig.T - sig_ref) if fixed_T else Tv
    lbx = [-np.inf] * (J + 1) + ([] if fixed_T else [1e-6])
    return {"nlp": {"x": x, "p": p, "f": f, "g": ca.vertcat(*g)}, "lbg": lbg, "ubg": ubg,
            "lbx": lbx, "ubx": [np.inf] * len(lbx), "J": J, "fixed_T": fixed_T, "tau": np.asarray(tau),
            "n_curve": n_curve}


def make_solver(problem, ipopt_options=None):
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-9,
            "ipopt.constr_viol_tol": 1e-10, "ipopt.max_iter": 500, "expand": True,
            "ipopt.mu_strategy": "adaptive"}
    opts.update(ipopt_options or {})
    return ca.nlpsol("phase", "ipopt", problem["nlp"], opts)


def solve(problem, solver, curve_vec, v_max, a_max, T, sig_ref, x0):
    p = np.concatenate([curve_vec, [v_max if v_max is not None else 1e300,
                                    a_max if a_max is not None else 1e300, T if T is not None else 1.0],
                        sig_ref])
    t0 = time.perf_counter()
    sol = solver(x0=x0, p=p, lbg=problem["lbg"], ubg=problem["ubg"], lbx=problem["lbx"], ubx=problem["ubx"])
    st = solver.stats()
    return np.array(sol["x"]).ravel(), st, time.perf_counter() - t0
