"""Phase modulation (the paper's sections 4-D and 6-C): re-time a motion without touching its path.

A phase curve s = γˢ(t), t ∈ [0, T], is a composite quadratic Bézier on ℝ≥0 with J_s segments
in normalised time τ = t/T:  σ(τ) with σ(0) = 0, σ(1) = 1, C¹, and dσ/dτ > 0 (no backward
motion along the spatial curve). Its derivative is linear on each segment, so positivity at
the segment ends is positivity everywhere: the NLP imposes it exactly with linear constraints.

The DS with a phase layer scales its propagation term by ds/dt = σ'(τ(s̃))/T, where τ(s̃)
inverts σ in closed form (one quadratic per segment).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class PhaseCurve:
    """σ(τ) = composite quadratic Bézier on [0, 1] (knot values ``p``, controls ``w2``, ``w3``),
    time-scaled by the duration ``T``: γˢ(t) = σ(t / T)."""

    w2: np.ndarray   # (J,)
    w3: np.ndarray   # (J,)
    T: float
    info: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        w2 = np.asarray(self.w2, dtype=float).ravel()
        w3 = np.asarray(self.w3, dtype=float).ravel()
        if w2.shape != w3.shape or w2.size < 1:
            raise ValueError("PhaseCurve: w2 and w3 must be non-empty and of equal length")
        if not (np.all(np.isfinite(w2)) and np.all(np.isfinite(w3)) and np.isfinite(self.T) and self.T > 0):
            raise ValueError("PhaseCurve: non-finite controls or non-positive duration")
        object.__setattr__(self, "w2", w2)
        object.__setattr__(self, "w3", w3)
        object.__setattr__(self, "T", float(self.T))

    @property
    def n_segments(self) -> int:
        return self.w2.size

    @property
    def knots(self) -> np.ndarray:
        """σ at the segment starts and at τ = 1: (J + 1,)."""
        return np.concatenate([[0.0], np.cumsum(self.w3)])

    @classmethod
    def identity(cls, n_segments: int = 10, T: float = 1.0) -> "PhaseCurve":
        """σ(τ) = τ: the demos' own timing stretched to T."""
        w3 = np.full(n_segments, 1.0 / n_segments)
        return cls(0.5 * w3, w3, T)

    def _locate(self, t):
        J = self.n_segments
        tau = np.clip(np.asarray(t, dtype=float) / self.T, 0.0, 1.0)
        j = np.minimum(np.floor(tau * J).astype(int), J - 1)
        return j, tau * J - j

    def __call__(self, t):
        """s = γˢ(t)."""
        j, u = self._locate(t)
        return self.knots[j] + 2 * (1 - u) * u * self.w2[j] + u * u * self.w3[j]

    def rate(self, t):
        """ds/dt = σ'(t/T) / T."""
        j, u = self._locate(t)
        J = self.n_segments
        return J * (2 * (1 - 2 * u) * self.w2[j] + 2 * u * self.w3[j]) / self.T

    def time_of(self, s):
        """t(s): the inverse of γˢ (closed form per segment)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
        k = self.knots
        j = np.clip(np.searchsorted(k, s, side="right") - 1, 0, self.n_segments - 1)
        u = _solve_local(s - k[j], self.w2[j], self.w3[j])
        return (j + u) / self.n_segments * self.T

    def rate_at_phase(self, s):
        """ds/dt at the time the phase reaches s."""
        return self.rate(self.time_of(s))

    def stretched(self, T: float) -> "PhaseCurve":
        """The same σ over another duration T (this curve itself when T is unchanged)."""
        if not (np.isfinite(T) and T > 0):
            raise ValueError(f"PhaseCurve.stretched: T must be positive and finite, got {T!r}")
        return self if float(T) == self.T else PhaseCurve(self.w2, self.w3, float(T), dict(self.info))

    def to_vector(self) -> np.ndarray:
        """[knots (J+1), w2 (J), w3 (J), T]: the DS parameter block of the phase layer."""
        return np.concatenate([self.knots, self.w2, self.w3, [self.T]])

    def save(self, path) -> Path:
        """Write JSON atomically (a temporary file in the same folder, renamed over ``path``)."""
        from ._io import atomic_write_json
        path = Path(path)
        atomic_write_json(path, {"format": "cdsm-phase-curve", "w2": self.w2.tolist(),
                                 "w3": self.w3.tolist(), "T": self.T}, allow_nan=False)
        return path

    @classmethod
    def load(cls, path) -> "PhaseCurve":
        """Read a file of :meth:`save`; raises ``CurveFileError`` (a ``ValueError``) naming the
        file and the bad or missing key."""
        from ._io import CurveFileError, check_format, get_number, get_numbers, load_json
        src, what = str(path), "a cdsm-phase-curve file"
        d = load_json(path, what)
        check_format(d, src, "cdsm-phase-curve")
        w2 = get_numbers(d, "w2", src, what)
        w3 = get_numbers(d, "w3", src, what, len(w2), "(one per segment, as in 'w2')")
        T = get_number(d, "T", src, what, positive=True)
        if not w2:
            raise CurveFileError(f"{src}: 'w2' is empty, expected at least one segment", src)
        return cls(w2, w3, T)


def _solve_local(ds, w2, w3, xp=np):
    """u ∈ [0, 1] with 2(1−u)u w2 + u² w3 = ds, i.e. A u² + B u − ds = 0 (A = w3 − 2w2, B = 2w2);
    the cancellation-free root 2 ds / (B + √(B² + 4 A ds))."""
    A, B = w3 - 2 * w2, 2 * w2
    disc = xp.sqrt(xp.maximum(B * B + 4 * A * ds, 0.0)) if xp is np else xp.sqrt(xp.fmax(B * B + 4 * A * ds, 0.0))
    den = B + disc
    if xp is np:
        return np.clip(np.where(den > 0, 2 * ds / np.where(den > 0, den, 1.0), 0.0), 0.0, 1.0)
    return xp.fmin(xp.fmax(xp.if_else(den > 0, 2 * ds / xp.if_else(den > 0, den, 1.0), 0.0), 0.0), 1.0)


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
    from cdsm_casadi.problems.phase_fit import build_phase_nlp, make_solver, solve
    if v_max is not None and not (np.isfinite(v_max) and v_max > 0):
        raise PhaseInfeasible(f"fit_phase: v_max must be positive and finite, got {v_max!r}")
    if a_max is not None and not (np.isfinite(a_max) and a_max > 0):
        raise PhaseInfeasible(f"fit_phase: a_max must be positive and finite, got {a_max!r}")
    if T is None and v_max is None:
        raise ValueError("fit_phase: give a speed limit (minimum time) or a duration T")
    if T is not None and not (np.isfinite(T) and T > 0):
        raise ValueError(f"fit_phase: T must be positive, got {T!r}")
    t_start = time.perf_counter()
    M, J = curve.manifold, int(n_segments)
    s_dense = np.linspace(0.0, 1.0, 4001)
    speed_dense = M.norm(curve(s_dense), curve.velocity(s_dense))
    if v_max is not None and T is not None:
        t_min = np.trapezoid(speed_dense, s_dense) / v_max      # traversal at the limit all along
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
        raise PhaseInfeasible(f"fit_phase: the timing's scale is {T0:.3g} s (v_max = {v_max!r}, T = {T!r}), "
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
        raise RuntimeError(f"fit_phase: IPOPT failed with status {status!r}")
    from cdsm_casadi.problems.phase_fit import chain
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
