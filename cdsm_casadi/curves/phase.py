"""Phase modulation (the paper's sections 4-D and 6-C): re-time a motion without touching its path.

A phase curve s = γˢ(t), t ∈ [0, T], is a composite quadratic Bézier on ℝ≥0 with J_s segments
in normalised time τ = t/T:  σ(τ) with σ(0) = 0, σ(1) = 1, C¹, and dσ/dτ > 0 (no backward
motion along the spatial curve). Its derivative is linear on each segment, so positivity at
the segment ends is positivity everywhere: the NLP imposes it exactly with linear constraints.

The DS with a phase layer scales its propagation term by ds/dt = σ'(τ(s̃))/T, where τ(s̃)
inverts σ in closed form (one quadratic per segment).

Layer: curves. :class:`PhaseCurve` itself lives in :mod:`cdsm_casadi.curves.phase_curve` (the curve's
timing needs it without the NLP); this module solves the phase NLP of
:mod:`cdsm_casadi.problems.phase_fit` (the problem factory) with IPOPT.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.integrate import trapezoid   # numpy's own is np.trapz before 2.0, np.trapezoid after

from ..core.messages import show
from .phase_curve import PhaseCurve, solve_local  # noqa: F401 (re-exported: the timing's home is phase_curve)
from ..problems.phase_fit import build_phase_nlp, chain, make_solver, solve


#: durations (s) the phase NLP is posed for: outside, IPOPT's scaling breaks down (NaN steps)
T_RANGE = (1e-6, 1e6)


class PhaseInfeasible(ValueError):
    """The requested timing cannot be met (bad limit, or the path cannot satisfy it)."""


_SOLVERS: dict = {}


def fit_phase(curve, v_max: float | None = None, n_segments: int = 10, T: float | None = None,
              a_max: float | None = None, reference: PhaseCurve | None = None, eps: float = 1e-3,
              collocation: int = 12, check: int = 10000, ipopt_options=None) -> PhaseCurve:
    """Re-time ``curve`` (a BezierCurve) by a phase NLP solved with IPOPT.

    Minimises the duration T (``T=None``) or, with T given, tracks ``reference`` (default: the
    uniform timing σ(τ) = τ), subject to the speed limit ‖dx/dt‖ = ‖γ'(s)‖_M ds/dt ≤ v_max (the
    manifold's metric at x(t)), the optional tangential acceleration limit
    |d/dt(‖γ'‖ ds/dt)| ≤ a_max, and dσ/dτ ≥ eps everywhere (no backward motion). The limits are
    imposed at ``collocation`` points per phase segment and then checked at ``check`` times.

    Minimum time is homogeneous in T (σ does not depend on v_max, T scales with 1/v_max), so the
    collocation gap is closed exactly: T is stretched by the densely measured max speed / v_max.
    ``info["collocation_gap"]`` reports that stretch, ``info["max_violation_rel"]`` the final check.

    Raises PhaseInfeasible (v_max ≤ 0; a fixed T too short for the limit; IPOPT infeasible) and
    RuntimeError when IPOPT fails otherwise.
    """
    if v_max is not None and not (np.isfinite(v_max) and v_max > 0):
        raise PhaseInfeasible(f"fit_phase: v_max must be positive and finite, got {show(v_max)}")
    if a_max is not None and not (np.isfinite(a_max) and a_max > 0):
        raise PhaseInfeasible(f"fit_phase: a_max must be positive and finite, got {show(a_max)}")
    if T is None and v_max is None:
        raise ValueError("fit_phase: give a speed limit (minimum time) or a duration T")
    if T is not None and not (np.isfinite(T) and T > 0):
        raise ValueError(f"fit_phase: T must be positive, got {show(T)}")
    t_start = time.perf_counter()
    M, J = curve.manifold, int(n_segments)
    s_dense = np.linspace(0.0, 1.0, 4001)
    speed_dense = M.norm(curve(s_dense), curve.velocity(s_dense))
    if v_max is not None and T is not None:
        t_min = trapezoid(speed_dense, s_dense) / v_max      # traversal at the limit all along
        if t_min > T * (1 + 1e-9):
            raise PhaseInfeasible(f"fit_phase: the path is {t_min * v_max:.4g} long; at v_max = {v_max:g} it "
                                  f"needs at least {t_min:.4g} s, more than T = {T:g} s")
    tau = ((np.arange(J)[:, None] + (np.arange(collocation) + 0.5)[None, :] / collocation) / J).ravel()
    key = (M, curve.n_segments, J, collocation, T is not None, a_max is not None, eps,
           tuple(sorted((ipopt_options or {}).items())))
    t_build = 0.0
    if key not in _SOLVERS:
        t0 = time.perf_counter()
        prob = build_phase_nlp(M, curve.n_segments, J, tau, T is not None, a_max is not None, eps)
        _SOLVERS[key] = (prob, make_solver(prob, ipopt_options))
        t_build = time.perf_counter() - t0
    prob, solver = _SOLVERS[key]
    ref = reference or PhaseCurve.identity(J, T or 1.0)
    sig_ref = ref(tau * ref.T)
    if T is not None and v_max is not None and v_max * T > 1e6 * float(speed_dense.max()):
        v_max = None      # a limit a million times above the path's speed cannot bind (and breaks scaling)
    T0 = T if T is not None else (float(speed_dense.max()) / v_max if v_max else 1.0)
    if not (T_RANGE[0] <= T0 <= T_RANGE[1]):
        raise PhaseInfeasible(f"fit_phase: the timing's scale is {T0:.3g} s (v_max = {show(v_max)}, T = {show(T)}), "
                              f"outside the range the phase NLP solves well ({T_RANGE[0]:g} to {T_RANGE[1]:g} s): "
                              "express the limit in other units")
    x0 = np.concatenate([[0.5 / J], np.full(J, 1.0 / J), [] if T is not None else [T0]])
    if T is None and a_max is not None and v_max is not None:
        # start from the speed-limited timing, stretched until it meets the acceleration limit
        # (the acceleration of a fixed σ scales with 1/T²): from the uniform timing IPOPT can
        # cycle on the non-smooth limit (seen on AMD EPYC for LASA Sine, fine on Intel Xeon)
        ph0 = fit_phase(curve, v_max=v_max, n_segments=J, eps=eps, collocation=collocation, check=check,
                        ipopt_options=ipopt_options)
        t_c = tau * ph0.T
        h = 1e-5 * ph0.T
        sp = lambda t: M.norm(curve(ph0(t)), curve.velocity(ph0(t))) * ph0.rate(t)  # noqa: E731
        acc = float(np.max(np.abs(sp(t_c + h) - sp(t_c - h)) / (2 * h)))
        stretch = max(1.0, np.sqrt(acc / a_max)) * 1.01
        x0 = np.concatenate([[ph0.w2[0]], ph0.w3, [ph0.T * stretch]])
    # no speed limit: a finite one a thousand times above the path's speed (inactive; the NLP's
    # default 1e300 made IPOPT's step computation fail)
    v_arg = v_max if v_max is not None else 1e3 * float(speed_dense.max()) / T0
    xv, st, t_solve = solve(prob, solver, curve.to_vector(), v_arg, a_max, T, sig_ref, x0)
    status = st.get("return_status", "unknown")
    if status in ("Infeasible_Problem_Detected", "Restoration_Failed", "Local_Infeasibility"):
        raise PhaseInfeasible(f"fit_phase: IPOPT reports {status}: the timing constraints cannot be met")
    if not st.get("success", False):
        raise RuntimeError(f"fit_phase: IPOPT failed with status {show(status)}")
    w3 = xv[1:J + 1]
    _, w2 = chain(J, xv[0], list(w3))
    T_opt = float(xv[J + 1]) if T is None else float(T)
    ph = PhaseCurve(np.array(w2, dtype=float), w3, T_opt)
    gap = 0.0
    if v_max is not None and T is None:
        ratio = _max_speed(curve, ph, check) / v_max
        gap = ratio - 1.0
        ph = PhaseCurve(ph.w2, ph.w3, T_opt * ratio)
    viol = _violation(curve, ph, v_max, check, offset=0.5)   # checked between the scaling samples
    if T is not None and v_max is not None and viol > 1e-6:
        raise PhaseInfeasible(f"fit_phase: with T = {T:g} fixed the speed limit is exceeded by {viol:.2e} "
                              "(relative) between collocation points; raise collocation or free T")
    ph.info.update({"status": status, "iterations": int(st.get("iter_count", -1)), "time_build": t_build,
                    "time_solve": t_solve, "time_total": time.perf_counter() - t_start,
                    "collocation_gap": gap, "max_violation_rel": viol, "T_collocated": T_opt})
    return ph


def _max_speed(curve, ph: PhaseCurve, n, offset=0.0):
    """Max of ‖dx/dt‖ over a dense time grid plus the times of every curve and phase joint
    (the speed is only piecewise smooth: its peaks sit at kinks or at stationary points)."""
    t = np.clip((np.arange(n) + offset) * ph.T / (n - 1), 0.0, ph.T)
    joints = np.concatenate([ph.time_of(np.arange(curve.n_segments + 1) / curve.n_segments),
                             np.arange(ph.n_segments + 1) / ph.n_segments * ph.T])
    t = np.concatenate([t, joints, np.clip(joints - 1e-12 * ph.T, 0, ph.T)])
    s = ph(t)
    return float(np.max(curve.manifold.norm(curve(s), curve.velocity(s)) * ph.rate(t)))


def _violation(curve, ph: PhaseCurve, v_max, n, offset=0.0):
    """Largest relative excess of ‖dx/dt‖ over v_max on a dense time grid (0 if none)."""
    if v_max is None:
        return 0.0
    return max(_max_speed(curve, ph, n, offset) / v_max - 1.0, 0.0)
