"""The curve-induced dynamical system (the paper's sections 4-B and 4-C).

    f(x) = k_TC ζ(s̃) PT_{π(x)→x}(γ'(s̃)) / T + k_NC log_x(π(x)),   ζ(s̃) = 1 − s̃^{k_g}

with π(x) = γ(s̃(x)) the closest point of the curve (Lie groups: body-frame algebra elements,
transport = left translation). T = ``duration`` (default 1: the phase advances one unit per
time unit, as a demo normalised to duration 1).

Projection. Before its start the curve is extended virtually by the geodesic tangent to
γ'(0) (the paper's stability analysis), over a phase interval [−s_ext, 0). s̃(x) is found by

1. a grid: the nearest of ``grid`` samples per segment (and on the extension), compared with
   the manifold's cheap ``proximity`` (ordered like the distance); ties go to the largest phase;
2. ``newton`` Newton steps on φ(s) = ½ d²(x, γ(s)) — or a cheaper function of the distance with
   the same minimisers (``Manifold.projection_objective``: −x·γ on spheres, −(q·q_γ)² on SO(3))
   — with exact derivatives (CasADi AD), each clamped to the bracket between the neighbouring
   grid samples, keeping the best iterate.

The whole evaluation is one fixed-operation-count CasADi graph. Its inputs are the query point
and a flat parameter vector (curve, extension, grid, gains; see :meth:`CurveDS.parameters`),
so one compiled function serves every curve with the same manifold and segment count: a
re-fitted curve needs no recompilation. ``ds(x)`` evaluates that function (compiled C when a
compiler is available, cached on disk; CasADi's VM otherwise) through preallocated buffers, one
set per thread: every call may come from several threads at once.

Points are checked where they enter (``ds(x)``, ``evaluate``, ``phase``, ``project``,
``lyapunov``, ``rollout``): a non-finite entry or a point more than ``point_tol`` off the manifold
(:data:`cdsm_casadi._layout.POINT_TOL`: unit norm, symmetry and a Cholesky factorisation) raises
``ValueError`` naming the manifold, the index in the batch and the defect, before any C runs;
``canonicalize=True`` projects points off by at most ``CANONICALIZE_TOL`` instead.
"""
from __future__ import annotations

import functools
import math
import threading
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ._build import BufferedFunction
from ._layout import POINT_TOL
from ._layout import from_cols as _from_cols
from ._layout import rollout_args as _rollout_args
from ._layout import to_cols as _to_cols
from ._ops import as_shape as _shape
from .curve import BezierCurve, _flat_size, curve_blocks
from .manifolds import Manifold
from ._layout import ROLLOUT_COUNTERS as COUNTERS


@dataclass(frozen=True)
class ProjectionSettings:
    """Grid density and Newton steps of the closest-point projection."""

    grid: int = 16          # samples per segment
    grid_extension: int = 8  # samples on the virtual extension before the start
    newton: int = 4         # clamped Newton steps after the grid
    #: "exact" second derivative of ½d² (forward-over-forward AD), "gauss-newton" (first step
    #: with ‖dr/ds‖² of the distance residual, then secant steps from the last two gradients:
    #: ~4× smaller graphs, superlinear), or "auto": Gauss–Newton/secant with two more steps on
    #: SPD(n), whose matrix logarithm makes exact second derivatives large, exact elsewhere.
    hessian: str = "auto"

    def __post_init__(self):
        if self.grid < 2 or self.grid_extension < 1 or self.newton < 0:
            raise ValueError(f"invalid projection settings {self}")
        if self.hessian not in ("auto", "exact", "gauss-newton"):
            raise ValueError(f"hessian must be 'auto', 'exact' or 'gauss-newton', got {self.hessian!r}")

    def resolved(self, manifold) -> tuple[str, int]:
        """(hessian mode, number of steps) for a manifold."""
        if self.hessian != "auto":
            return self.hessian, self.newton
        if not manifold.exact_projection_hessian:
            return "gauss-newton", self.newton + 2
        return "exact", self.newton


@dataclass(frozen=True)
class _Layout:
    """Sizes of the DS parameter vector for (manifold, J, settings)."""

    manifold: Manifold
    n_segments: int
    settings: ProjectionSettings
    phase_segments: int = 0    # > 0: a phase layer (PhaseCurve with that many segments)
    projection: Manifold | None = None   # metric of the projection (None: the curve's)

    @property
    def projection_manifold(self) -> Manifold:
        """The manifold whose proximity and objective the closest-point projection uses."""
        return self.manifold if self.projection is None else self.projection

    @property
    def n_ext_segments(self):
        return self.n_segments + 1

    @property
    def grid_phases_count(self):
        return self.settings.grid_extension + self.settings.grid * self.n_segments + 1

    @property
    def sizes(self):
        M, K = self.manifold, self.n_ext_segments
        npt, ntg = _flat_size(M.point_shape), _flat_size(M.tangent_shape)
        G = self.grid_phases_count
        Js = self.phase_segments
        return {"curve": K * (npt + 2 * ntg), "knots": K + 1, "grid_s": G,
                "grid_feat": G * self.n_features, "gains": 4,
                "phase": (3 * Js + 2) if Js else 0}

    @property
    def n_features(self):
        M = self.projection_manifold
        x = np.eye(M.point_shape[0]) if len(M.point_shape) == 2 else _unit(M)
        return int(np.asarray(M.proximity_features(x)).size)

    @property
    def size(self):
        return sum(self.sizes.values())

    def split(self, P):
        out, off = {}, 0
        for k, n in self.sizes.items():
            out[k] = P[off:off + n]
            off += n
        return out


def _unit(M):
    """A valid point of M for size queries."""
    x = np.zeros(M.point_shape)
    x.flat[0] = 1.0
    return x


def _segment_onehot(s, knots, K):
    """(K, 1) indicator of the segment k with knots[k] <= s < knots[k+1] (the last includes its end)."""
    ge = [s >= knots[k] for k in range(1, K)]
    return ca.vertcat(*[(1 if k == 0 else ge[k - 1]) * (1 if k == K - 1 else 1 - ge[k]) for k in range(K)])


def _eval_extended(M, K, params, knots, s):
    """(γ(s), dγ/ds) on the extended curve: K segments with knots (K+1,), s scalar (SX)."""
    Pm, W2, W3 = curve_blocks(M, K, params)
    s = ca.fmin(ca.fmax(s, knots[0]), knots[K])
    # segment k is active when knots[k] <= s < knots[k+1] (the last one includes its end)
    onehot = _segment_onehot(s, knots, K)
    k0 = ca.dot(onehot, knots[:K])
    length = ca.dot(onehot, knots[1:] - knots[:K])
    p, w2, w3 = ca.mtimes(Pm, onehot), ca.mtimes(W2, onehot), ca.mtimes(W3, onehot)
    t = (s - k0) / length
    u = 2 * (1 - t) * t * w2 + t * t * w3
    du = (2 * (1 - 2 * t) * w2 + 2 * t * w3) / length
    P = _shape(p, M.point_shape)
    x = M.exp(P, _shape(u, M.tangent_shape))
    v = M.dexp(P, _shape(u, M.tangent_shape), _shape(du, M.tangent_shape))
    return x, v


def _newton_by_segment(layout: _Layout, ssym, xs, curve, knots, Ps) -> ca.Function:
    """MX (s, x, P) → (φ, dφ/ds, d²φ/ds²) on the extended curve, the SX graph's Newton function
    (equal to rounding, ~1e-15): the segment containing s is selected in MX and the derivatives come from one SX
    Function on that segment (:func:`cdsm_casadi.rollout.segment_newton`, also the warm
    rollout's), so generated C holds one inlined kernel with exact s-derivatives instead of
    generic forward derivatives of the matrix maps.  The clamp of s to the knots is applied
    here, with CasADi's derivative of it (½ where s is exactly at a bound)."""
    from .rollout import segment_newton
    M, K = layout.manifold, layout.n_ext_segments
    Pm, W2, W3 = curve_blocks(M, K, curve)
    sc = ca.fmin(ca.fmax(ssym, knots[0]), knots[K])
    c = ca.jtimes(sc, ssym, ca.DM(1.0))
    onehot = _segment_onehot(sc, knots, K)
    k0, k1 = ca.dot(onehot, knots[:K]), ca.dot(onehot, knots[1:])
    phi, g, h = segment_newton(layout)(xs, sc, ca.mtimes(Pm, onehot), ca.mtimes(W2, onehot),
                                       ca.mtimes(W3, onehot), k0, k1)
    return ca.Function("cdsm_newton", [ssym, xs, Ps], [phi, c * g, c * c * h])


#: share of the virtual extension (nearest the start) over which a phase layer's rate ramps up
#: to 1/T (LASA S², 26 shapes: path distance 0.0453 with the ramp over the whole extension,
#: 0.0441 over its last quarter, 0.0440 over its last eighth; a target above 1/T lost success)
EXTENSION_RAMP = 0.25


def _ds_field(layout: _Layout, X, parts, s, pi, vel):
    """f(x) from the extended phase s of x's projection π = γ(s) and the velocity γ'(s)."""
    M = layout.manifold
    k_tc, k_nc, k_g, inv_T = (parts["gains"][i] for i in range(4))
    s_tilde = ca.fmin(ca.fmax(s, 0.0), 1.0)
    zeta = 1 - s_tilde ** k_g
    prop = M.transport(pi, X, vel)
    conv = M.log(X, pi)
    if not layout.phase_segments:
        rate = inv_T
    else:
        # phase layer: ds/dt at s̃; on the virtual extension (s < 0) the rate ramps linearly
        # from its value at the start to max(that, 1/T) over the EXTENSION_RAMP share of the
        # extension nearest the start, so points behind the start are not held back by a slow
        # start (a demo's timing from rest) and f stays continuous at s = 0
        Js = layout.phase_segments
        rate0 = _phase_rate(Js, parts["phase"], s_tilde)
        far = ca.fmax(rate0, 1.0 / parts["phase"][3 * Js + 1])
        behind = ca.fmin(ca.fmax(s / (EXTENSION_RAMP * parts["knots"][0]), 0.0), 1.0)   # knots[0] = −s_ext
        rate = rate0 + (far - rate0) * behind
    return k_tc * zeta * rate * prop + k_nc * conv


def _sym(layout: _Layout):
    """The symbol type of a layout's DS functions.

    ``ca.SX`` (every kernel inlined: the fastest code) by default; ``ca.MX`` where the manifold
    says its inlined graph is too large to compile (``Manifold.symbolic_call_nodes``: SPD(n ≥ 4)).
    In an MX graph every matrix kernel (the SX Functions behind the SPD maps: exp, log,
    transport, log-det; dexp) and the per-step Newton function are call nodes, and generated C
    contains each of them once. No derivative of a call node is taken: the Newton derivatives
    come from one SX Function on a segment (:func:`_newton_by_segment`), since CasADi's generic
    forward derivative of the matrix logarithm alone would be ≈ 70k lines of C (gcc -O1 on
    SPD(6): 53 s with it, 18 s without). The algorithm is the SX graph's; values agree to
    rounding (≤ 2e-14 on SPD(6) test points) except where rounding decides between two
    near-equal Newton iterates (seen once: 1e-9 near the start).
    """
    M, Mp = layout.manifold, layout.projection_manifold
    return ca.MX if (M.symbolic_call_nodes or Mp.symbolic_call_nodes) else ca.SX


def _renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name (SX: a copy of its expressions; MX: its graph inlined one level)."""
    if f.is_a("SXFunction"):
        args = f.sx_in()
        return ca.Function(name, args, f.call(args), f.name_in(), f.name_out())
    args = f.mx_in()
    return ca.Function(name, args, f.call(args, True, False), f.name_in(), f.name_out())


@functools.lru_cache(maxsize=None)
def _ds_function(layout: _Layout) -> ca.Function:
    """Function (x, P) → (f(x), s̃(x), σ(x), π(x)); σ is the extended phase in [−s_ext, 1].

    SX, or MX with the matrix kernels as call nodes for large manifolds (:func:`_sym`)."""
    from .rollout import newton_derivatives
    M, K, st = layout.manifold, layout.n_ext_segments, layout.settings
    Mp = layout.projection_manifold
    npt = _flat_size(M.point_shape)
    sym = _sym(layout)
    xs = sym.sym("x", npt)
    Ps = sym.sym("P", layout.size)
    parts = layout.split(Ps)
    X = _shape(xs, M.point_shape)
    curve, knots = parts["curve"], parts["knots"]
    G = layout.grid_phases_count
    gs = parts["grid_s"]
    nf = layout.n_features
    gf = ca.reshape(parts["grid_feat"], nf, G)
    fx = Mp.proximity_features(X)

    # 1. grid: nearest sample, ties → largest phase (scan with <=)
    best = Mp.proximity_from_features(fx, gf[:, 0])
    s0 = gs[0]
    for k in range(1, G):
        dk = Mp.proximity_from_features(fx, gf[:, k])
        take = dk <= best
        best = ca.if_else(take, dk, best)
        s0 = ca.if_else(take, gs[k], s0)
    # the bracket between the neighbouring samples, from the grid's two spacings (uniform on
    # the curve, uniform on the extension) rather than two more selects per sample
    spacing, h_ext = 1.0 / (st.grid * layout.n_segments), gs[1] - gs[0]
    lo = ca.if_else(s0 > 0, s0 - spacing, ca.fmax(s0 - h_ext, gs[0]))
    hi = ca.if_else(s0 >= 0, ca.fmin(s0 + spacing, 1.0), s0 + h_ext)

    # 2. clamped Newton on φ(s) = ½ d²(x, γ(s)) (or a cheaper function with the same minimisers)
    ssym = sym.sym("s")
    mode, n_steps = st.resolved(Mp)
    if sym is ca.SX:
        gam, _ = _eval_extended(M, K, curve, knots, ssym)
        newton = ca.Function("cdsm_newton", [ssym, xs, Ps], list(newton_derivatives(layout, X, gam, ssym)))
    else:
        newton = _newton_by_segment(layout, ssym, xs, curve, knots, Ps)
    s = s0
    s_best, phi_best = s0, None
    s_prev = g_prev = None
    for _ in range(n_steps):
        ph, g, h = newton(s, xs, Ps)
        if phi_best is None:
            phi_best = ph
        else:   # keep the best iterate: a Newton step in a non-convex bracket may overshoot
            better = ph < phi_best
            s_best = ca.if_else(better, s, s_best)
            phi_best = ca.if_else(better, ph, phi_best)
        if mode != "exact" and s_prev is not None:
            # secant curvature from the last two gradients (superlinear), Gauss–Newton's when
            # the secant is degenerate or not positive
            ds_ = s - s_prev
            ok = ca.fabs(ds_) > 1e-13
            sec = (g - g_prev) / ca.if_else(ok, ds_, 1.0)
            h = ca.if_else(ok * (sec > 0), sec, h)
        s_prev, g_prev = s, g
        # positive curvature floor: the step goes downhill and is clamped to the bracket
        h_safe = ca.fmax(h, 1e-9 + 0 * h)
        s = ca.fmin(ca.fmax(s - g / h_safe, lo), hi)
    if n_steps > 0:
        ph = newton(s, xs, Ps)[0]
        s = ca.if_else(ph <= phi_best, s, s_best)

    pi, vel = _eval_extended(M, K, curve, knots, s)
    s_tilde = ca.fmin(ca.fmax(s, 0.0), 1.0)
    f = _ds_field(layout, X, parts, s, pi, vel)
    # common-subexpression elimination: the unrolled Newton steps and the double-where
    # branches repeat many subexpressions (≈ 16 % fewer nodes on S²)
    outs = ca.vertsplit(ca.cse(ca.vertcat(ca.vec(f), s_tilde, s, ca.vec(pi))),
                        np.cumsum([0, f.numel(), 1, 1, pi.numel()]).tolist())
    return ca.Function("cdsm_ds", [xs, Ps], outs, ["x", "P"], ["f", "s", "sigma", "pi"])


def _phase_rate(Js, ph, s):
    """ds/dt of the phase layer at phase s: σ'(τ(s))/T with τ(s) the closed-form inverse."""
    from .phase import _solve_local
    knots, w2, w3, T = ph[:Js + 1], ph[Js + 1:2 * Js + 1], ph[2 * Js + 1:3 * Js + 1], ph[3 * Js + 1]
    onehot = _segment_onehot(s, knots, Js)
    k0, a, b = ca.dot(onehot, knots[:Js]), ca.dot(onehot, w2), ca.dot(onehot, w3)
    u = _solve_local(s - k0, a, b, xp=ca)
    return Js * (2 * (1 - 2 * u) * a + 2 * u * b) / T


@functools.lru_cache(maxsize=None)
def _prepare_function(layout: _Layout) -> ca.Function:
    """SX Function (curve vector, gains (k_tc, k_nc, k_g, T), extension) → DS parameters P.

    Builds the extended curve (a geodesic segment tangent to γ'(0) before the start, of phase
    length ``extension`` — default 1/J when ≤ 0 — capped at half the injectivity radius), the
    grid phases and the grid samples' proximity features.
    """
    M, J, st = layout.manifold, layout.n_segments, layout.settings
    npt, ntg = _flat_size(M.point_shape), _flat_size(M.tangent_shape)
    sym = _sym(layout)
    theta = sym.sym("curve", BezierCurve.param_size(M, J))
    gains = sym.sym("gains", 4)
    ext_req = sym.sym("extension")
    phase = sym.sym("phase", layout.sizes["phase"])
    a, b = J * npt, J * (npt + ntg)
    Pm, W2, _ = curve_blocks(M, J, theta)
    p0 = _shape(Pm[:, 0], M.point_shape)
    v0 = _shape(2.0 * J * W2[:, 0], M.tangent_shape)      # γ'(0): d exp at 0 is the identity
    s_ext = ca.if_else(ext_req > 0, ext_req, 1.0 / J)
    if np.isfinite(M.injectivity_radius):
        speed = M.norm(p0, v0)
        s_ext = ca.fmin(s_ext, 0.5 * M.injectivity_radius / ca.fmax(speed, 1e-12))
    p_ext = M.exp(p0, -s_ext * v0)
    w3_ext = ca.vec(M.log(p_ext, p0))
    curve = ca.vertcat(ca.vec(p_ext), theta[:a], 0.5 * w3_ext, theta[a:b], w3_ext, theta[b:])
    knots = ca.vertcat(-s_ext, ca.DM(np.arange(J + 1) / J))
    gs = ca.vertcat(-s_ext + s_ext * ca.DM(np.arange(st.grid_extension) / st.grid_extension),
                    ca.DM(np.linspace(0.0, 1.0, st.grid * J + 1)))
    K = J + 1
    Mp = layout.projection_manifold
    feats = [ca.vec(Mp.proximity_features(_eval_extended(M, K, curve, knots, gs[k])[0]))
             for k in range(gs.numel())]
    k_tc, k_nc, k_g, T = (gains[i] for i in range(4))
    P = ca.vertcat(curve, knots, gs, *feats, k_tc, k_nc, k_g, 1.0 / T, phase)
    if P.numel() != layout.size:
        raise RuntimeError("DS parameter layout mismatch")
    return ca.Function("cdsm_prepare", [theta, gains, ext_req, phase], [P],
                       ["curve", "gains", "extension", "phase"], ["P"])


@functools.lru_cache(maxsize=None)
def _step_function(layout: _Layout) -> ca.Function:
    """(x, P, dt) → (exp_x(dt f(x)), σ(x)) (Lie groups: x · Exp(dt ξ)); σ: the extended phase
    of the projection used (a rollout warm-starts the next step's projection from it)."""
    M = layout.manifold
    npt = _flat_size(M.point_shape)
    sym = _sym(layout)
    xs, Ps, dt = sym.sym("x", npt), sym.sym("P", layout.size), sym.sym("dt")
    f, _, sigma, _ = _ds_function(layout)(xs, Ps)
    X = _shape(xs, M.point_shape)
    xn = M.exp(X, _shape(dt * f, M.tangent_shape))
    return ca.Function("cdsm_step", [xs, Ps, dt], [ca.vec(xn), sigma], ["x", "P", "dt"], ["x_next", "sigma"])


# -- compiled evaluators ------------------------------------------------------------------
BATCH = 8        # points per call of the batch function (inputs are padded)
BLOCK = 25       # rollout steps per call of the rollout function


class _Driver:
    """The compiled warm-started rollout loop (:mod:`cdsm_casadi.rollout`) through ctypes; a
    batch over several threads is split in C (POSIX threads), one set of work arrays each."""

    def __init__(self, lib_path: str, threads: int):
        import ctypes as C
        self._C = C
        lib = C.CDLL(lib_path)
        self._batch = lib.cdsm_drv_rollout_batch
        self._batch.restype = C.c_int
        vp = C.c_void_p      # every pointer goes in as an address (int): the cheapest ctypes call
        self._batch.argtypes = [C.c_int, vp, vp, C.c_double, C.c_int, C.c_int, vp, vp, vp, vp, vp, vp]
        self._batch_threads = lib.cdsm_drv_rollout_batch_threads
        self._batch_threads.restype = C.c_int
        self._batch_threads.argtypes = [C.c_int] + self._batch.argtypes
        sizes = [C.c_longlong() for _ in range(4)]
        lib.cdsm_drv_work_sizes(*[C.byref(v) for v in sizes])
        self._sizes = tuple(max(int(v.value), 1) for v in sizes)
        self._lib = lib        # keep the library loaded with the handles
        self._work = [self._new_work() for _ in range(max(1, threads))]
        self._tables = {}
        self._lock = threading.Lock()    # one call at a time: the work arrays are shared

    def _new_work(self):
        """(addresses of arg, res, iw, w; the buffers themselves, kept alive with them)"""
        C = self._C
        n_arg, n_res, n_iw, n_w = self._sizes
        bufs = (C.c_void_p * n_arg)(), (C.c_void_p * n_res)(), np.zeros(n_iw, dtype=np.int64), np.zeros(n_w)
        return (C.addressof(bufs[0]), C.addressof(bufs[1]), bufs[2].ctypes.data, bufs[3].ctypes.data), bufs

    def _addr(self, a):
        """Data address of a C-contiguous array (``from_buffer`` is ~3× cheaper than ``.ctypes``,
        for writable, non-empty arrays)."""
        if a.flags.writeable and a.nbytes:
            return self._C.addressof(self._C.c_char.from_buffer(a))
        return a.ctypes.data

    def _run(self, work, X0, P, dt, n, check_every, X, stats):
        (arg, res, iw, w), _ = work
        A = self._addr
        return self._batch(X0.shape[0], A(X0), A(P), dt, n, check_every, A(X), A(stats), arg, res, iw, w)

    def rollout(self, X0, P, dt, n, check_every, X, stats, threads=1):
        """B starts X0 (B, npt) into X (B, n + 1, npt); stats (len(COUNTERS),) accumulated. 0 on success."""
        with self._lock:
            return self._rollout(X0, P, dt, n, check_every, X, stats, threads)

    def _rollout(self, X0, P, dt, n, check_every, X, stats, threads):
        B = X0.shape[0]
        threads = max(1, min(int(threads), B, 64))
        if threads == 1:
            return self._run(self._work[0], X0, P, dt, n, check_every, X, stats)
        while len(self._work) < threads:
            self._work.append(self._new_work())
        if threads not in self._tables:     # arg, res, iw, w of each thread: four C arrays of pointers
            C = self._C
            tabs = [(C.c_void_p * threads)(*[w[0][k] for w in self._work[:threads]]) for k in range(4)]
            self._tables[threads] = (tabs, [C.addressof(t) for t in tabs])
        A = self._addr
        return self._batch_threads(threads, B, A(X0), A(P), dt, n, check_every, A(X), A(stats),
                                   *self._tables[threads][1])


@functools.lru_cache(maxsize=None)
def _compiled(layout: _Layout, compile_c: bool):
    """{'single', 'batch', 'step_block'} Functions for a layout (compiled and cached on disk),
    plus 'driver': the path of the library with the warm-started rollout loop (None in the VM)."""
    from .rollout import driver_source, threads_source, warm_functions, warm_names
    ds = _ds_function(layout)
    step = _step_function(layout)
    npt = _flat_size(layout.manifold.point_shape)
    xs = ca.MX.sym("X", npt, BATCH)
    Ps = ca.MX.sym("P", layout.size)
    outs = ds.map("cdsm_ds_map", "serial", BATCH, [1], []).call([xs, Ps])
    batch = ca.Function("cdsm_ds_batch", [xs, Ps], outs, ["X", "P"], ["F", "S", "SIGMA", "PI"])
    dt = ca.MX.sym("dt")
    x1 = ca.MX.sym("x0", npt)
    traj, xk = [], x1
    for _ in range(BLOCK):          # BLOCK call nodes of one step function: P and dt shared
        xk = step(xk, Ps, dt)[0]
        traj.append(xk)
    roll1 = ca.Function("cdsm_roll1", [x1, Ps, dt], [ca.horzcat(*traj)])
    blocks = roll1.map("cdsm_roll_map", "serial", BATCH, [1, 2], [])
    step_block = ca.Function("cdsm_rollout_block", [xs, Ps, dt], [blocks(xs, Ps, dt)],
                             ["X0", "P", "dt"], ["X"])
    funcs = {"single": ds, "batch": batch, "step_block": step_block}
    if not compile_c:
        return {**funcs, "driver": None}
    from ._build import compile_cached
    from .codegen_util import CompilerNotFoundError
    warm = warm_functions(layout)
    drv = [_renamed(step, "cdsm_drv_cold")] + [_renamed(warm[k], f"cdsm_drv_{k}") for k in warm_names(layout)]
    try:
        # gcc -O2 on the largest graphs (SPD) costs minutes for little gain: -O1 there;
        # -Bsymbolic: the loop calls this library's functions even where another DS library
        # with the same symbol names is loaded
        # (MX graphs of SPD(n ≥ 4): ≈ 130k lines of kernels, gcc -O1 18 s, -O3 30 s for SPD(6));
        # -fno-semantic-interposition: the loop's calls of the step kernels in the same file
        # are direct (S² 7 × 200 rollout 0.39 → 0.35 ms, same code otherwise)
        flags = ("-O3", "-fno-semantic-interposition", "-fno-math-errno") if ds.is_a("SXFunction") and ds.n_nodes() < 50_000 else ("-O1",)
        lib = compile_cached(list(funcs.values()) + drv, f"cdsm_ds_{type(layout.manifold).__name__}",
                             flags=flags + ("-pthread", "-Wl,-Bsymbolic"),
                             extra_source=driver_source(layout, "cdsm_drv_", "cdsm_drv_")
                             + threads_source(layout, "cdsm_drv_"))
    except CompilerNotFoundError:
        warnings.warn("no C compiler found: the DS is evaluated by CasADi's virtual machine "
                      "(slower); install gcc for compiled evaluation")
        return {**funcs, "driver": None}
    path = lib.pop("_library")
    return {**{k: lib[f.name()] for k, f in funcs.items()}, "driver": path}


def _check_projection_manifold(M: Manifold, Mp) -> Manifold:
    """The projection's manifold: ``M`` itself by default, else one of the same type and shapes."""
    if Mp is None:
        return M
    if not isinstance(Mp, Manifold):
        raise ValueError(f"CurveDS: projection_manifold must be a Manifold, got {type(Mp).__name__}")
    if type(Mp) is not type(M) or tuple(Mp.point_shape) != tuple(M.point_shape) \
            or tuple(Mp.tangent_shape) != tuple(M.tangent_shape):
        raise ValueError(f"CurveDS: projection_manifold {Mp.name} is not of the curve's manifold type "
                         f"and shape ({M.name}, points {tuple(M.point_shape)})")
    return Mp


class CurveDS:
    """The dynamical system induced by a curve γ on its manifold.

    Parameters
    ----------
    curve : BezierCurve (γ(1) is the goal x*)
    k_tc, k_nc : propagation and convergence gains (> 0)
    k_g : goal exponent of ζ(s̃) = 1 − s̃^{k_g} (> 0)
    duration : time to traverse the curve on it (phase rate 1/T)
    phase : ``"auto"`` (default): the curve's own ``timing`` (the demos' timing that
        :func:`~cdsm_casadi.fitting.fit_curve` keeps when it trims their rest at the start),
        stretched to ``duration``; none when the curve has no timing. A PhaseCurve
        (:func:`cdsm_casadi.phase.fit_phase`, e.g. a speed limit) replaces it; ``None`` gives the
        paper's uniform rate 1/duration. With a phase layer the propagation term is scaled by
        its ds/dt at the current phase (on the virtual extension: ramped from the rate at the
        start up to at least 1/T over the quarter of the extension nearest the start, so a slow
        start never holds back points behind it)
    projection : ProjectionSettings
    compile : evaluate compiled C (default) or CasADi's VM
    projection_manifold : optional manifold of the same type and point shape as
        ``curve.manifold`` whose metric the closest-point projection uses (grid proximity and
        Newton objective), e.g. ``SE3(length_scale=0.01)`` for a curve on ``SE3(0.1)``; log,
        distance, transport and the Lyapunov function stay on ``curve.manifold``
    point_tol : how far off the manifold a query point may be (default 1e-6: | ‖x‖ − 1 | for unit
        vectors and quaternions, relative asymmetry for SPD; :data:`cdsm_casadi._layout.POINT_TOL`)
    canonicalize : project query points that are more than ``point_tol`` but at most 1e-2 off
        the manifold (re-normalise, symmetrise) instead of raising ``ValueError``

    Every call may come from several threads at once (per-thread buffers; the compiled rollout
    loop takes a lock).
    """

    def __init__(self, curve: BezierCurve, k_tc: float = 1.0, k_nc: float = 3.0, k_g: float = 8.0,
                 duration: float = 1.0, projection: ProjectionSettings = ProjectionSettings(),
                 extension: float | None = None, phase="auto", compile: bool = True,
                 projection_manifold: Manifold | None = None, point_tol: float = POINT_TOL,
                 canonicalize: bool = False):
        for name, val in (("k_tc", k_tc), ("k_nc", k_nc), ("k_g", k_g), ("duration", duration)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"CurveDS: {name} must be positive and finite, got {val!r}")
        self.curve = curve
        self.manifold = curve.manifold
        self.k_tc, self.k_nc, self.k_g, self.duration = float(k_tc), float(k_nc), float(k_g), float(duration)
        if extension is not None and not (np.isfinite(extension) and extension > 0):
            raise ValueError(f"CurveDS: extension must be a positive phase length, got {extension!r}")
        self._extension = extension
        #: where the phase layer comes from: "timing" (the curve's own, phase="auto"), "given"
        #: (a PhaseCurve passed in) or None (no phase layer); generated evaluators' set_curve
        #: follows a new curve's timing only for "timing"
        self.phase_source = None
        if isinstance(phase, str):
            if phase != "auto":
                raise ValueError(f"CurveDS: phase must be 'auto', None or a PhaseCurve, got {phase!r}")
            timing = getattr(curve, "timing", None)
            phase = None if timing is None else timing.stretched(self.duration)
            self.phase_source = None if phase is None else "timing"
        elif phase is not None:
            if duration != 1.0:
                raise ValueError("CurveDS: give either duration or a phase curve (its T sets the timing)")
            self.phase_source = "given"
        self.phase_curve = phase
        self.projection_manifold = _check_projection_manifold(self.manifold, projection_manifold)
        self.layout = _Layout(self.manifold, curve.n_segments, projection,
                              phase.n_segments if phase is not None else 0,
                              None if self.projection_manifold == self.manifold else self.projection_manifold)
        self._check = self.manifold.point_check("CurveDS", point_tol, canonicalize)
        self._pshape = tuple(self.manifold.point_shape)
        self._vshape = self._pshape if len(self._pshape) == 1 else None   # ds(x)'s fast path
        self._params = self.parameters()
        self._funcs = _compiled(self.layout, compile)
        self._driver = _Driver(self._funcs["driver"], 1) if self._funcs["driver"] else None
        # P stays in the buffers (input 1 of each function)
        self._single, self._batch, self._block = (BufferedFunction(self._funcs[k], {1: self._params})
                                                  for k in ("single", "batch", "step_block"))

    @property
    def point_tol(self) -> float:
        return self._check.tol

    @property
    def canonicalize(self) -> bool:
        return self._check.canonicalize

    # -- parameters ---------------------------------------------------------------------
    def extension(self):
        """(p_ext, s_ext): start and phase length of the virtual geodesic before γ(0).

        Default length: one segment (1/J of the phase), and at most half the injectivity
        radius. Points behind it project onto its first point; a longer extension would make
        them ride it at the curve's initial phase rate before reaching the curve.
        """
        M, npt = self.manifold, _flat_size(self.manifold.point_shape)
        parts = self.layout.split(self._params)
        p_ext = _from_cols(parts["curve"][:npt][None], M.point_shape)[0]
        return p_ext, float(-parts["knots"][0])

    def parameters(self) -> np.ndarray:
        """The flat parameter vector of the DS graph for this curve and these gains.

        Computed by the same CasADi function that generated code exports as ``prepare``, so a
        curve re-fitted elsewhere gives bit-identical parameters in C.
        """
        prep = _prepare_function(self.layout)
        gains = [self.k_tc, self.k_nc, self.k_g, self.duration]
        ext = -1.0 if self._extension is None else self._extension
        ph = self.phase_curve.to_vector() if self.phase_curve is not None else np.zeros(0)
        vec = np.array(prep(self.curve.to_vector(), gains, ext, ph)).ravel()
        if not np.all(np.isfinite(vec)):
            raise ValueError("CurveDS: the curve gives non-finite DS parameters (degenerate curve?)")
        return vec

    # -- evaluation ---------------------------------------------------------------------
    def _as_points(self, x, check=None):
        """(checked (B, *point_shape) batch, whether x was one point); see :class:`CurveDS`.
        ``check``: another PointCheck (a wrapper's, with its own name in the messages)."""
        check = check or self._check
        x = np.asarray(x, dtype=float)
        sh = self._pshape
        single = x.shape == sh
        xb = x[None] if single else x
        if xb.ndim != 1 + len(sh) or xb.shape[1:] != sh:
            raise ValueError(f"{check.who}: x must have shape {sh} or (B, {sh}) for {self.manifold.name}, "
                             f"got {x.shape}")
        return check.check(xb, single), single

    def evaluate(self, x):
        """dict(f, s, sigma, pi) for x of shape point_shape or (B, *point_shape)."""
        return self._evaluate(*self._as_points(x))

    def _evaluate(self, xb, single):
        M = self.manifold
        B = xb.shape[0]
        cols = _to_cols(xb, M.point_shape)
        if single:
            f, s, sig, pi = self._single(cols[0])
            out = {"f": f.copy()[None], "s": s.copy(), "sigma": sig.copy(), "pi": pi.copy()[None]}
        else:
            parts = {"f": [], "s": [], "sigma": [], "pi": []}
            pad = (-B) % BATCH
            cols = np.concatenate([cols, np.repeat(cols[-1:], pad, axis=0)]) if pad else cols
            for i in range(0, cols.shape[0], BATCH):
                f, s, sig, pi = self._batch(cols[i:i + BATCH].ravel())
                parts["f"].append(f.reshape(BATCH, -1).copy())
                parts["s"].append(s.copy())
                parts["sigma"].append(sig.copy())
                parts["pi"].append(pi.reshape(BATCH, -1).copy())
            out = {k: np.concatenate(v)[:B] for k, v in parts.items()}
        out["f"] = _from_cols(out["f"], M.tangent_shape)
        out["pi"] = _from_cols(out["pi"], M.point_shape)
        if not np.all(np.isfinite(out["f"])):
            raise FloatingPointError("CurveDS: non-finite velocity (please report: input "
                                     f"{xb[~np.isfinite(out['f'].reshape(B, -1)).any(1)][0]})")
        if single:
            return {"f": out["f"][0], "s": float(out["s"][0]), "sigma": float(out["sigma"][0]),
                    "pi": out["pi"][0]}
        return out

    def __call__(self, x):
        """f(x): tangent vector at x (Lie groups: body frame)."""
        x = np.asarray(x, dtype=float)
        if x.shape == self._vshape:         # fast path: one point of a vector point shape
            x = self._check.vector(x)
            f = self._single(x)[0]
            if not math.isfinite(sum(f.tolist())) and not np.isfinite(f).all():   # (the sum may overflow)
                raise FloatingPointError(f"CurveDS: non-finite velocity at {x}")
            return f.copy()
        return self.evaluate(x)["f"]

    def phase(self, x):
        """s̃(x) ∈ [0, 1]."""
        return self.evaluate(x)["s"]

    def project(self, x):
        """π(x) = γ(s̃(x)) (on the virtual extension for points before the start)."""
        return self.evaluate(x)["pi"]

    def lyapunov(self, x):
        """V(x) = k_NC ½ d²(x, π(x)) + k_TC ½ (1 − s̃(x))² (the paper's Lyapunov candidate)."""
        xb, single = self._as_points(x)
        e = self._evaluate(xb, single)
        d2 = self.manifold.sq_dist(xb[0] if single else xb, e["pi"])
        return self.k_nc * 0.5 * d2 + self.k_tc * 0.5 * (1.0 - np.asarray(e["sigma"])) ** 2

    #: threads for batch rollouts in compiled C (each start is independent; one set of work
    #: arrays per thread); 1: the calling thread only
    rollout_threads: int = 1

    def rollout(self, x0, dt: float, n_steps: int, warm_start: bool = True, check_every: int = 1,
                return_stats: bool = False):
        """Forward simulation x_{k+1} = exp_{x_k}(dt f(x_k)).

        x0 of shape point_shape → (n_steps+1, *point_shape); (B, *point_shape) →
        (B, n_steps+1, *point_shape).

        With compiled C the whole batch is one call of the rollout loop of
        :mod:`cdsm_casadi.rollout`: each step's projection is warm-started from the previous
        phases and, every ``check_every`` steps (default: every step), checked against the grid
        of the full projection, which takes over wherever the warm result is not in the basin
        the full projection would pick. ``warm_start=False`` runs the full projection at every
        step (the reference); ``check_every=0`` never checks (diagnostics only: it can stay in
        a wrong basin). ``return_stats`` also returns the loop's counters (dict: ``cold``
        full projections, ``warm`` warm steps, ``newton`` Newton evaluations, ``rejected``
        warm attempts that fell back). A batch of at least 1000 steps in total is
        spread over :attr:`rollout_threads` threads. Without a compiler (CasADi's VM) every
        step runs the full projection.
        """
        dt, n_steps, check_every = _rollout_args("CurveDS.rollout", dt, n_steps, check_every)
        M = self.manifold
        xb, single = self._as_points(x0)
        B = xb.shape[0]
        npt = _flat_size(M.point_shape)
        traj = np.empty((B, n_steps + 1, npt))
        cols = _to_cols(xb, M.point_shape)
        counters = np.zeros(len(COUNTERS), dtype=np.int64)
        if self._driver is not None:
            threads = self.rollout_threads if B * n_steps >= 1000 else 1
            if self._driver.rollout(cols, self._params, float(dt), n_steps, check_every if warm_start else -1,
                                    traj, counters, threads) != 0:
                raise RuntimeError("CurveDS.rollout: the compiled rollout failed")
        else:
            self._rollout_blocks(cols, float(dt), n_steps, traj)
            counters[0] = B * n_steps
        if not np.isfinite(traj.sum()):     # NaN / ±inf anywhere propagate into the sum
            raise FloatingPointError("CurveDS.rollout: non-finite state")
        out = _from_cols(traj.reshape(B * (n_steps + 1), npt), M.point_shape)
        out = out.reshape((B, n_steps + 1) + tuple(M.point_shape))
        out = out[0] if single else out
        if return_stats:
            return out, dict(zip(COUNTERS, map(int, counters)))
        return out

    def _rollout_blocks(self, cols, dt, n_steps, traj):
        """Rollout by the block-step Function (full projection at every step; CasADi's VM)."""
        B, npt = cols.shape
        traj[:, 0] = cols
        for b0 in range(0, B, BATCH):
            nb = min(BATCH, B - b0)
            cur = np.concatenate([cols[b0:b0 + nb], np.repeat(cols[b0 + nb - 1:b0 + nb], BATCH - nb, 0)])
            done = 0
            while done < n_steps:
                (X,) = self._block(cur.ravel(), None, dt)
                # layout: for each of BATCH starts, BLOCK steps of npt (column-major blocks)
                X = X.reshape(BATCH, BLOCK, npt)
                take = min(BLOCK, n_steps - done)
                traj[b0:b0 + nb, done + 1:done + 1 + take] = X[:nb, :take]
                cur = X[:, BLOCK - 1].copy()
                done += take

    # -- code generation ----------------------------------------------------------------
    def generate(self, directory, name: str = "cdsm_ds", flags=("-O3",), werror: bool = False):
        """Write and compile a C evaluator of this DS (see :mod:`cdsm_casadi.codegen`); returns
        an evaluator loaded from it (ctypes; the CasADi fallback when there is no compiler)."""
        from .codegen import generate
        from .evaluator import load_evaluator
        out = generate(self, directory, name=name, flags=flags, werror=werror)
        return load_evaluator(out)

    # -- symbolic ---------------------------------------------------------------------------
    def function(self) -> ca.Function:
        """The SX Function (x, P) → (f, s̃, σ, π); pass :meth:`parameters` as P."""
        return _ds_function(self.layout)
