"""Fit a composite Bézier curve to demonstrations on a manifold with IPOPT.

``fit_curve`` validates the demos, makes an initial guess by linear least squares in one
tangent space (as the paper), then solves the manifold NLP of :mod:`cdsm_casadi.problems.curve_fit` (its factory).
Solvers are cached per problem structure, so the second shape with the same sample layout
costs only the solve.

Layer 2 (curves): the NLP comes from its factory, :mod:`cdsm_casadi.problems.curve_fit`; this module validates, initialises, solves and checks.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np
from scipy.optimize import lsq_linear

from ..core._build import cache_dir, compile_cached
from ..core._io import atomic_write_bytes
from ..core.codegen_util import CompilerNotFoundError
from ..core.messages import show
from ..geometry.manifolds import SPD, Manifold
from .curve import BezierCurve
from .phase_curve import PhaseCurve
# the fitting NLP's factory (rockit's split: the problem there, its solution here)
from ..problems import curve_fit as nlp_factory
from ..problems.curve_fit import JACOBIANS, build_curve_fit_nlp, closed_form_nlp, make_solver, sample_capacity


class FitError(RuntimeError):
    """IPOPT did not converge. Carries ``status``, ``residual`` (mean geodesic), ``iterations``."""

    def __init__(self, message, status=None, residual=None, iterations=None, curve=None):
        super().__init__(message)
        self.status = status
        self.residual = residual
        self.iterations = iterations
        self.curve = curve


# -- validation -------------------------------------------------------------------------------
def validate_demos(manifold: Manifold, demos, phases=None, atol: float = 1e-6):
    """Checked float copies of the demos (representation fixed up) and their phases."""
    if demos is None or (hasattr(demos, "__len__") and len(demos) == 0):
        raise ValueError("fit_curve: no demonstrations given (K = 0)")
    if isinstance(demos, np.ndarray) and demos.ndim == 1 + len(manifold.point_shape):
        demos = [demos]
    out = []
    for k, demo in enumerate(demos):
        try:
            arr = np.asarray(demo, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"fit_curve: demo {k} is not numeric: {exc}") from None
        if arr.ndim != 1 + len(manifold.point_shape) or arr.shape[1:] != tuple(manifold.point_shape):
            raise ValueError(f"fit_curve: demo {k} must have shape (I, {', '.join(map(str, manifold.point_shape))}) "
                             f"for {manifold.name}, got {arr.shape}")
        if arr.shape[0] < 3:
            raise ValueError(f"fit_curve: demo {k} has {arr.shape[0]} samples; need at least 3")
        bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
        if bad.any():
            raise ValueError(f"fit_curve: demo {k}, sample {int(np.argmax(bad))} is not finite (NaN or inf)")
        try:
            manifold.check_point(arr, atol=atol)
        except ValueError:
            for i in range(arr.shape[0]):  # error path only: find and name the first bad sample
                try:
                    manifold.check_point(arr[i], atol=atol)
                except ValueError as exc:
                    raise ValueError(f"fit_curve: demo {k}, sample {i} is not on {manifold.name}: "
                                     f"{exc}") from None
            raise
        out.append(manifold.canonicalize(arr))
    if phases is None:
        ph = [np.linspace(0.0, 1.0, d.shape[0]) for d in out]
    else:
        if len(phases) != len(out):
            raise ValueError(f"fit_curve: {len(phases)} phase arrays for {len(out)} demos")
        ph = []
        for k, (s, d) in enumerate(zip(phases, out)):
            s = np.asarray(s, dtype=float).ravel()
            if s.shape[0] != d.shape[0]:
                raise ValueError(f"fit_curve: phases of demo {k} have {s.shape[0]} entries for {d.shape[0]} samples")
            if not np.all(np.isfinite(s)) or s.min() < 0 or s.max() > 1:
                raise ValueError(f"fit_curve: phases of demo {k} must be finite and within [0, 1]")
            ph.append(s)
    return out, ph


# -- geometry helpers ---------------------------------------------------------------------
def karcher_mean(manifold: Manifold, points: np.ndarray, iters: int = 30, tol: float = 1e-12):
    """Fréchet (Karcher) mean of (N, *point_shape) points by fixed-point iteration."""
    m = points[0]
    for _ in range(iters):
        v = np.mean(manifold.log(m, points), axis=0)
        m = manifold.exp(m, v)
        if float(manifold.norm(m, manifold.to_tangent(m, v))) < tol:
            break
    return m


def _coords(manifold, basis, v):
    """Coordinates of tangent vectors v (..., *tangent_shape) in a basis (d, *tangent_shape)."""
    k = len(manifold.tangent_shape)
    axes = tuple(range(-k, 0))
    return np.stack([np.sum(v * b, axis=axes) for b in basis], axis=-1)


def _bezier_design(J, s):
    """Rows giving u(s) as a linear map of the Euclidean chain parameters [P₀, W₂, W₃,₀..W₃,J−1]."""
    n_par = J + 2
    cp = np.zeros((J, n_par))
    cw2 = np.zeros((J, n_par))
    cw3 = np.zeros((J, n_par))
    cp[0, 0], cw2[0, 1] = 1.0, 1.0
    for j in range(J):
        cw3[j, 2 + j] = 1.0
        if j + 1 < J:
            cp[j + 1] = cp[j] + cw3[j]
            cw2[j + 1] = cw3[j] - cw2[j]
    j = np.minimum(np.floor(s * J).astype(int), J - 1)
    t = (s * J - j)[:, None]
    return cp[j] + 2 * (1 - t) * t * cw2[j] + t * t * cw3[j]


def initial_guess(manifold: Manifold, demos, phases, n_segments: int, x_end=None, x_start=None):
    """Least-squares composite Bézier in the tangent space at the data's Karcher mean.

    Returns (p̄₀, frame₀ (d, *tangent_shape), z₀).
    """
    M, J = manifold, n_segments
    allx = np.concatenate(demos, axis=0)
    sub = allx[:: max(1, allx.shape[0] // 400)]
    ref = karcher_mean(M, sub)
    B = M.tangent_basis(ref)
    s = np.concatenate(phases)
    U = _coords(M, B, M.log(ref, allx))                     # (N, d)
    A = _bezier_design(J, s)                                 # (N, J + 2)
    rows, vals = [], []
    for s_fix, x_fix in ((1.0, x_end), (0.0, x_start)):
        if x_fix is not None:
            rows.append(_bezier_design(J, np.array([s_fix])))
            vals.append(_coords(M, B, M.log(ref, x_fix))[None, :])
    if rows:   # equality-constrained least squares through the KKT system
        C, c = np.vstack(rows), np.vstack(vals)
        n, m = A.shape[1], C.shape[0]
        K = np.block([[A.T @ A, C.T], [C, np.zeros((m, m))]])
        theta = np.linalg.lstsq(K, np.vstack([A.T @ U, c]), rcond=None)[0][:n]
    else:
        theta = np.linalg.lstsq(A, U, rcond=None)[0]        # (J + 2, d)
    v0 = np.tensordot(theta[0], B, axes=(0, 0))
    p0 = M.exp(ref, v0) if x_start is None else np.array(x_start, dtype=float)
    frame0 = B if M.constant_tangent_frame else np.stack([M.transport(ref, p0, b) for b in B])
    n_w3 = J - 1 if x_end is not None else J
    z0 = np.concatenate([np.zeros(0 if x_start is not None else M.dim), theta[1],
                         theta[2:2 + n_w3].ravel()])
    return p0, frame0, z0


#: a demo rests at its start when covering the trim's fraction of its path (to the first sample
#: past it) takes more than this many times that fraction of its phase (its mean speed there is
#: below half its mean speed)
REST_SLOWDOWN = 2.0


def trim_leading_rest(manifold: Manifold, demos, phases, fraction: float):
    """Drop leading samples until each demo that rests at its start has covered ``fraction``
    of its path length.

    A demo rests when reaching that fraction of its path takes more than ``REST_SLOWDOWN`` ×
    ``fraction`` of its phase; a demo that starts moving is kept whole. The last sample before
    that point is kept (the demo still starts where it rested), and each trimmed demo's phases
    are re-normalised to [0, 1] over what is kept.
    """
    if not (0.0 <= fraction < 0.5):
        raise ValueError(f"fit_curve: trim_rest must be in [0, 0.5), got {show(fraction)}")
    out_x, out_s = [], []
    for d, s in zip(demos, phases):
        cum = np.concatenate([[0.0], np.cumsum(manifold.dist(d[:-1], d[1:]))])
        first = int(np.argmax(cum >= fraction * cum[-1])) if cum[-1] > 0 else 0
        covered = cum[first] / cum[-1] if cum[-1] > 0 else 1.0      # ≥ fraction (sampling)
        if s[first] - s[0] <= REST_SLOWDOWN * covered * (s[-1] - s[0]):
            first = 0                         # moving from the start: nothing to trim
        first = max(first - 1, 0)
        if d.shape[0] - first < 3:
            first = max(d.shape[0] - 3, 0)
        s_kept = s[first:]
        span = s_kept[-1] - s_kept[0]
        out_x.append(d[first:])
        out_s.append((s_kept - s_kept[0]) / span if span > 0 else s_kept)
    return out_x, out_s


#: floor of the timing curve's phase rate, relative to the mean rate 1/T (see fit_timing)
TIMING_MIN_RATE = 0.35
#: timings closer than this to uniform phase (max |σ(τ) − τ|) are dropped: no phase layer; with
#: ``timing="pace"``: demos whose rest takes less than this share of their duration get none
TIMING_UNIFORM_TOL = 0.01
#: segments of the timing curve
TIMING_SEGMENTS = 10


def _phase_from_rates(r, T: float = 1.0) -> PhaseCurve:
    """The C¹ composite quadratic phase curve on len(r) − 1 equal segments whose σ' takes the
    values r at the knots (σ' is linear on each segment): w₂ⱼ = rⱼ / 2J, w₃ⱼ = (rⱼ + rⱼ₊₁) / 2J."""
    J = r.size - 1
    return PhaseCurve(r[:-1] / (2 * J), (r[:-1] + r[1:]) / (2 * J), float(T))


def _timing_design(tau, J):
    """Rows giving σ(τ) as a linear map of the knot rates r_0..r_J: σ is linear in r, so column
    k is the phase curve of the k-th unit rate vector evaluated at τ."""
    return np.stack([_phase_from_rates(np.eye(J + 1)[k])(tau) for k in range(J + 1)], axis=1)


def fit_timing(tau, s, n_segments: int = 10, min_rate: float = TIMING_MIN_RATE, T: float = 1.0):
    """The demos' timing as a :class:`~cdsm_casadi.curves.phase.PhaseCurve`: s = σ(t/T) fitted by
    bounded linear least squares to pairs (τ_i normalised time, s_i phase on the curve).

    σ is parameterised by its rates at the J + 1 knots (σ' linear per segment, C¹), each at
    least ``min_rate`` (a strictly increasing phase: the DS never stops on the curve), with
    σ(1) = 1. The rates and (w₂, w₃) of the phase curve are exact linear maps of each other.
    """
    tau = np.asarray(tau, dtype=float).ravel()
    s = np.asarray(s, dtype=float).ravel()
    J = int(n_segments)
    if tau.shape != s.shape or tau.size < 2 or J < 1:
        raise ValueError("fit_timing: need matching (τ, s) arrays of at least 2 samples and n_segments ≥ 1")
    if not (np.all(np.isfinite(tau)) and np.all(np.isfinite(s))) or tau.min() < 0 or tau.max() > 1:
        raise ValueError("fit_timing: τ must be finite and within [0, 1], s finite")
    if not (0 < min_rate < 1):
        raise ValueError(f"fit_timing: min_rate must be in (0, 1), got {show(min_rate)}")
    A = _timing_design(tau, J)
    e = _timing_design(np.ones(1), J)[0]          # σ(1) as a linear map of the rates
    # the same least squares on a (J + 1)-row factor of A: ‖A r − s‖² = ‖R r − R⁻ᵀAᵀs‖² + const
    # with AᵀA = RᵀR (bounded least squares on 7000 rows: 0.1 s; on 12 rows: 1 ms; the normal
    # equations of this well-conditioned design rather than a QR of A, which multithreaded
    # BLAS makes 20 ms on a busy machine)
    R = np.linalg.cholesky(A.T @ A + 1e-12 * np.eye(J + 1)).T
    c = np.linalg.solve(R.T, A.T @ s)
    W = 1e3 * np.sqrt(tau.size)          # σ(1) = 1 as a heavily weighted row (met to ~1e-6, then scaled)
    res = lsq_linear(np.vstack([R, W * e]), np.concatenate([c, [W]]), bounds=(min_rate, np.inf))
    # σ(1) = 1 exactly without giving up the floor: dividing by e·x (= 1 only to ~1e-6) would
    # scale a rate at its floor to min_rate·(1 ∓ 1e-6), 1e-9 below min_rate (seen). Instead the
    # excess over the floor is scaled: e·r = min_rate·(e·1) + (1 − min_rate·(e·1)) = 1, with e·1 =
    # σ(1) at unit rates = 1 (so the factor is > 0), and min_rate + a non-negative number is ≥
    # min_rate in floating point
    x = np.maximum(res.x, min_rate)
    excess = x - min_rate
    r = min_rate + excess * ((1.0 - min_rate * float(e.sum())) / float(e @ excess))
    ph = _phase_from_rates(r, T)
    ph.info.update({"source": "demos", "min_rate": float(min_rate),
                    "residual_rms": float(np.sqrt(np.mean((A @ r - s) ** 2)))})
    return ph


def _pace_timing(X_full, S_full, X_kept, S_kept, n_segments):
    """``timing="pace"``: the timing of trimmed demos (None when they hardly rest): the uniform phase σ(τ) = τ over
    the share of the demos' duration they spend moving, ``T`` = mean over demos of the phase
    (normalised time) left after the rest, so a DS of ``duration`` = the demos' duration covers
    the curve in T × duration, at the moving demos' own pace.

    The trim re-normalises each demo's kept phases linearly over its kept samples, so on the
    curve the demos' timing is uniform; what the trim removes is the rest alone. The rest
    happened at one spot, behind the curve's start, and a phase-indexed rate cannot wait at a
    point: the earlier timing (σ fitted with the rest samples at phase 0, its rate floored at
    ``TIMING_MIN_RATE``) spread the rest over the first part of the curve, where the DS then
    crawled at 0.35 × the mean rate (issue 24: 0.4–0.5 s late leaving the start of the example
    recordings). A start from rest now leaves at the pace the demos move at there."""
    moving = []
    for xf, sf, xk, sk in zip(X_full, S_full, X_kept, S_kept):
        n_rest = xf.shape[0] - xk.shape[0]
        moving.append(float(sf[-1] - sf[n_rest]) if n_rest else float(sf[-1] - sf[0]))
    share = float(np.mean(moving))
    if not (0.0 < share <= 1.0 - TIMING_UNIFORM_TOL):
        return None
    ph = PhaseCurve.identity(n_segments, T=share)
    ph.info.update({"source": "demos", "moving_share": share})
    return ph


def _demo_timing(X_full, S_full, X_kept, S_kept, n_segments):
    """The timing curve of trimmed demos (None when it is uniform to TIMING_UNIFORM_TOL): each
    sample's original phase τ against its phase on the trimmed curve (0 for the rest samples)."""
    tau, s = [], []
    for xf, sf, xk, sk in zip(X_full, S_full, X_kept, S_kept):
        n_rest = xf.shape[0] - xk.shape[0]
        tau.append(sf)
        s.append(np.concatenate([np.zeros(n_rest), sk]))
    tau, s = np.concatenate(tau), np.concatenate(s)
    if np.max(np.abs(s - tau)) <= TIMING_UNIFORM_TOL:
        return None
    ph = fit_timing(tau, s, n_segments)
    grid = np.linspace(0.0, 1.0, 201)
    if np.max(np.abs(ph(grid) - grid)) <= TIMING_UNIFORM_TOL:
        return None
    return ph


def _fixed_point(M, spec, candidates, what, atol):
    """None, a point, or "mean" (Karcher mean of the candidates) → point or None."""
    if spec is None:
        return None
    if isinstance(spec, str):
        if spec != "mean":
            raise ValueError(f"fit_curve: {what} must be None, a point or 'mean', got {show(spec)}")
        return karcher_mean(M, np.stack(candidates))
    try:
        return M.check_point(spec, atol=atol)
    except ValueError as exc:
        raise ValueError(f"fit_curve: {what} point is not on {M.name}: {exc}") from None


# -- the solver cache ------------------------------------------------------------------------
_CACHE: dict = {}


def default_jacobians(manifold: Manifold) -> str:
    """``fit_curve``'s ``jacobians="auto"``: ``"closed-form"`` on SPD(n) where its inlined graphs
    are too large to compile (``symbolic_call_nodes``: n ≥ 4), else ``"inlined"``."""
    return "closed-form" if isinstance(manifold, SPD) and manifold.symbolic_call_nodes else "inlined"


#: the closed-form NLP's libraries, compiled side by side: {library: (pieces, gcc flags)}.
#: Flags per library by measured benefit (SPD(6), J = 4, fixed end; compile times as gcc's CPU
#: seconds, which a busy machine does not distort; evaluation on a busy 2-core machine, load 6):
#: chain (220k lines): -O0 5.5 s / -O1 ≈ 25 s to compile; samples (231k lines): -O0 5.3 s / -O1
#: 15 s, and its gradient + Hessian evaluation 98 ms / 43 ms a Gauss–Newton iteration. At 4–5
#: iterations a fit, -O1 saves ≈ 0.1 s a solve (quiet machine) for ≈ 10 s more of a first fit
CLOSED_FORM_LIBS = {
    "curve_fit_chain": (("cf_chain", "cf_chain_dz"), ("-O0",)),
    "curve_fit_samples": (("cf_samples_f", "cf_samples_g", "cf_samples_h"), ("-O0",)),
}


def _closed_form_sources() -> list[Path]:
    """The files the closed-form NLP's code is generated from (their bytes key its index)."""
    geometry = Path(inspect.getsourcefile(SPD)).resolve().parents[1]
    files = sorted(geometry.rglob("*.py"))
    files += [Path(inspect.getsourcefile(m)).resolve() for m in (nlp_factory, BezierCurve)]
    files.append(Path(inspect.getsourcefile(compile_cached)).resolve().with_name("_ops.py"))
    return files


def _closed_form_index(M, J, counts, end_fixed, start_fixed, c1) -> Path:
    """The index file of a closed-form NLP's compiled libraries: keyed by the problem's structure,
    the compiler flags, CasADi's version and the bytes of the sources its code comes from, so a
    later process loads the libraries without building the NLP (SPD(6): seconds of graph
    construction and code generation) and any change to those sources builds anew."""
    h = hashlib.sha256(repr((M, J, tuple(counts), end_fixed, start_fixed, c1, CLOSED_FORM_LIBS,
                             ca.__version__)).encode())
    for f in _closed_form_sources():
        h.update(f.read_bytes())
    return cache_dir() / f"curve_fit_closed_{h.hexdigest()[:20]}.json"


def _closed_form_problem(M, J, counts, end_fixed, start_fixed, c1):
    """The closed-form NLP with its pieces compiled (two libraries compiled side by side, or
    loaded through the index of an earlier build)."""
    index = _closed_form_index(M, J, counts, end_fixed, start_fixed, c1)
    libs = None
    try:
        libs = json.loads(index.read_text())["libraries"]
        if not all(Path(lib).is_file() for lib in libs.values()):
            libs = None
    except (OSError, ValueError, KeyError, TypeError):
        libs = None
    if libs is None:
        nlp = build_curve_fit_nlp(M, J, counts, end_fixed=end_fixed, c1=c1, start_fixed=start_fixed,
                                  jacobians="closed-form")
        pieces = nlp.layout["pieces"]
        with ThreadPoolExecutor(max_workers=len(CLOSED_FORM_LIBS)) as pool:
            built = pool.map(lambda kv: compile_cached([pieces[k] for k in kv[1][0]], kv[0], flags=kv[1][1]),
                             CLOSED_FORM_LIBS.items())
            libs = {name: b["_library"] for name, b in zip(CLOSED_FORM_LIBS, built)}
        atomic_write_bytes(index, json.dumps({"libraries": libs}).encode())
    ext = {k: ca.external(k, libs[lib]) for lib, (names, _) in CLOSED_FORM_LIBS.items() for k in names}
    return closed_form_nlp(M, J, counts, end_fixed, c1, start_fixed, ext)


def _get_problem(manifold, J, counts, end_fixed, start_fixed, c1, hessian, compile_c, ipopt_options,
                 jacobians="inlined"):
    key = (manifold, J, tuple(counts), end_fixed, start_fixed, c1, hessian, compile_c,
           tuple(sorted((ipopt_options or {}).items())), jacobians)
    entry = _CACHE.get(key)
    if entry is not None:
        return entry, 0.0
    t0 = time.perf_counter()
    nlp = None
    if compile_c and hessian == "gauss-newton" and jacobians == "closed-form":
        try:
            nlp = _closed_form_problem(manifold, J, counts, end_fixed, start_fixed, c1)
        except CompilerNotFoundError:
            warnings.warn("no C compiler: the fitting NLP runs in CasADi's virtual machine (slower)")
    if nlp is None:
        nlp = build_curve_fit_nlp(manifold, J, counts, end_fixed=end_fixed, c1=c1, start_fixed=start_fixed,
                                  jacobians=jacobians)
    compiled = None
    if compile_c and hessian == "gauss-newton" and jacobians == "inlined":
        try:
            # nlpsol sets up (and, with calc_lam_p off, never calls) a gradient of f; casadi.external
            # finds the reverse derivative by its name adj1_cf_f in the same library.
            adj = nlp.fval.reverse(1)
            args = adj.mx_in()
            adj = ca.Function("adj1_cf_f", args, adj.call(args), adj.name_in(), adj.name_out())
            compiled = compile_cached([nlp.fval, adj, nlp.grad, nlp.hess_gn], "curve_fit")
            compiled.pop("_library")
        except CompilerNotFoundError:
            warnings.warn("no C compiler: the fitting NLP runs in CasADi's virtual machine (slower)")
    solver = make_solver(nlp, hessian=hessian, options=ipopt_options, compiled=compiled)
    entry = (nlp, solver, threading.Lock())   # one solve at a time per solver (see fit_curve)
    _CACHE[key] = entry
    return entry, time.perf_counter() - t0


def fit_curve(manifold: Manifold, demos: Sequence[np.ndarray], n_segments: int = 6, phases=None,
              end=None, start=None, trim_rest: float = 0.01, timing: bool | str = True, c1: str = "dexp",
              hessian: str = "gauss-newton", compile: bool = True, jacobians: str = "auto",
              ipopt_options: dict | None = None, atol: float = 1e-6) -> BezierCurve:
    """Fit a composite quadratic Bézier curve with J = ``n_segments`` segments to demos.

    Parameters
    ----------
    manifold : the space of the demos (``Sphere()``, ``SO3()``, ``SE3(L)``, ``SPD(n)``, ...)
    demos : list of K arrays (I_k, *point_shape); lengths may differ
    phases : optional list of K arrays (I_k,) in [0, 1]; default: uniform per demo
    end : None (free end), a point, or ``"mean"`` (Karcher mean of the demos' last samples):
        the curve then satisfies γ(1) = end exactly
    start : the same for γ(0) (``"mean"``: Karcher mean of the demos' first samples). Fixing
        the start keeps a demo that begins at rest from folding the first segment into a hook
    trim_rest : drop each demo's leading samples until it has covered this fraction of its
        path length (default 0.01; 0: every sample, the paper's fit). Why on by default:
        recorded demos start at rest and pile many samples on one spot; a time-parameterised
        quadratic segment then bends into a tiny hook there (its speed passes near zero), and
        points on the hook's convex side project onto its tip for a long time: the DS stalls
        (LASA JShape, all samples: 2 of 7 random starts end ≥ 0.2 rad from the goal). The
        trim only drops what a resting demo does before it has moved 1 % of its path; demos that
        start moving (covering 1 % of the path in at most 2 % of the phase: ``REST_SLOWDOWN``)
        keep every sample. Phases are re-normalised over the kept samples.
    timing : keep the demos' own timing, which the trim removes from the curve's phase
        (default True): the curve's ``timing`` becomes a :class:`~cdsm_casadi.curves.phase.PhaseCurve`
        σ(t) fitted to each sample's time against its phase on the trimmed curve (the rest
        samples at phase 0; :func:`fit_timing`), with a rate floor of ``TIMING_MIN_RATE`` × the
        mean rate, so the DS starts slowly from a demo's start as the demo does but never stops
        on the curve. ``CurveDS`` uses it as its phase layer by default. None when the timing is
        uniform to 1 % of the phase (no trim, or demos that never rest). ``"pace"`` (issue 24):
        the uniform σ over ``T`` = the demos' mean share of their duration spent moving, so a
        ``CurveDS`` of ``duration`` = the demos' duration runs the curve in T × duration and a
        start from rest leaves at the moving demos' pace instead of crawling through the rest
        that the default spreads over the curve's start (it does not wait the rest out: worse
        time-aligned figures on LASA, docs/timing.md, "Starts from rest"). False: no timing
    c1 : ``"dexp"`` (exact C¹, default) or ``"transport"`` (the paper's form)
    hessian : ``"gauss-newton"`` (fast) or ``"exact"`` (reference)
    compile : compile the NLP functions to C (cached on disk) for speed
    jacobians : how the Gauss–Newton NLP differentiates each sample's residual: ``"auto"``
        (default: :func:`default_jacobians`, ``"closed-form"`` on SPD(n ≥ 4)), ``"inlined"``
        (CasADi's automatic Jacobians of the inlined maps) or ``"closed-form"`` (SPD(n): the same
        Gauss–Newton Hessian from Daleckii–Krein formulas and the gradient by one reverse sweep,
        so the same iterates, with code small enough to compile: a first SPD(6) fit in ≈ 20 s on a
        busy 2-core machine (11 CPU s) where the inlined Jacobians' 255 MB of C did not compile in
        15 min, and a repeat in a new process < 1 s (the libraries found through an index);
        :func:`cdsm_casadi.problems.curve_fit.build_curve_fit_nlp`)

    Returns
    -------
    BezierCurve with ``info`` = {status, iterations, objective, residual_mean, residual_rms,
    time_total, time_build, time_solve}

    Raises
    ------
    ValueError for bad demos (K = 0, < 3 samples, NaN, off-manifold point: demo and sample
    named); FitError when IPOPT fails (status, residual attached).
    """
    t_start = time.perf_counter()
    M = manifold
    J = int(n_segments)
    if J < 1:
        raise ValueError(f"fit_curve: n_segments must be ≥ 1, got {n_segments}")
    if timing not in (True, False, "pace"):
        raise ValueError(f"fit_curve: timing must be True, False or 'pace', got {show(timing)}")
    if jacobians == "auto":
        jacobians = default_jacobians(M)
    if jacobians not in JACOBIANS:
        raise ValueError(f"fit_curve: jacobians must be 'auto', {', '.join(map(repr, JACOBIANS))}, "
                         f"got {show(jacobians)}")
    if jacobians == "closed-form" and not isinstance(M, SPD):
        raise ValueError(f"fit_curve: jacobians='closed-form' is for SPD(n), not {M.name}")
    X, S = validate_demos(M, demos, phases, atol=atol)
    demo_timing = None
    if trim_rest:
        X_full, S_full = X, S
        X, S = trim_leading_rest(M, X, S, trim_rest)
        if timing:
            make = _pace_timing if timing == "pace" else _demo_timing
            demo_timing = make(X_full, S_full, X, S, TIMING_SEGMENTS)
    x_end = _fixed_point(M, end, [d[-1] for d in X], "end", atol)
    x_start = _fixed_point(M, start, [d[0] for d in X], "start", atol)
    s_all = np.concatenate(S)
    x_all = np.concatenate(X, axis=0)
    seg = np.minimum(np.floor(s_all * J).astype(int), J - 1)
    t_all = s_all * J - seg
    order = np.argsort(seg, kind="stable")
    counts = np.bincount(seg, minlength=J)
    t_loc, x_loc, start = [], [], 0
    for j in range(J):
        sel = order[start:start + counts[j]]
        t_loc.append(t_all[sel])
        x_loc.append(x_all[sel])
        start += counts[j]

    # slots rounded up (weight-0 padding in pack): similar data sets share one compiled NLP
    slots = [sample_capacity(c) for c in counts]
    (nlp, solver, lock), t_build = _get_problem(M, J, slots, x_end is not None, x_start is not None, c1,
                                                hessian, compile, ipopt_options, jacobians)
    p0, frame0, z0 = initial_guess(M, X, S, J, x_end, x_start)
    P = nlp.pack(p0, frame0, x_end, t_loc, x_loc)
    # the cached solver is shared by every fit of this problem structure, and concurrent calls of
    # one nlpsol crash (seen: segfaults and heap corruption with three threads fitting S² demos):
    # its solves are serialised, and its stats read before another solve starts
    with lock:
        t0 = time.perf_counter()
        sol = solver(x0=z0, p=P)
        t_solve = time.perf_counter() - t0
        stats = solver.stats()
    z = np.array(sol["x"]).ravel()
    status = stats.get("return_status", "unknown")
    iters = int(stats.get("iter_count", -1))
    curve = nlp.curve(z, P)
    d = M.dist(curve(s_all), x_all)
    info = {"status": status, "iterations": iters, "objective": float(sol["f"]),
            "residual_mean": float(np.mean(d)), "residual_rms": float(np.sqrt(np.mean(d * d))),
            "n_samples": int(s_all.size), "time_build": t_build, "time_solve": t_solve,
            "time_total": time.perf_counter() - t_start}
    curve.info.update(info)
    if demo_timing is not None:
        curve = curve.with_timing(demo_timing)
    ok = stats.get("success", False) or status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    if not ok or not np.all(np.isfinite(curve.to_vector())):
        raise FitError(f"fit_curve: IPOPT failed on {M.name} with status {show(status)} after {iters} "
                       f"iterations (mean residual {info['residual_mean']:.3g})",
                       status=status, residual=info["residual_mean"], iterations=iters, curve=curve)
    return curve
