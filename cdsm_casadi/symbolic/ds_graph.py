"""The DS as symbolic CasADi Functions (layer 3): the parameter layout, the closest-point
projection, the field and the Euler step on the manifold — factories only, no compiling, no
buffers.

Public interface (every factory is cached per layout and returns a ``casadi.Function``):

* :class:`ProjectionSettings`, :class:`DSLayout` — the sizes of the flat DS parameter vector P
  for (manifold, segments, settings, phase segments, projection manifold) and its ``split``;
* :func:`prepare_function` — (curve vector, gains, extension, phase) → P;
* :func:`ds_function` — (x, P) → (f(x), s̃(x), σ(x), π(x)), the projection and the field;
* :func:`step_function` — (x, P, dt) → (exp_x(dt f(x)), σ(x));
* :func:`ds_field` — f(x) from a phase and its projection (the warm rollout's final step);
* :func:`segment_newton`, :func:`segment_derivatives`, :func:`newton_derivatives`,
  :func:`segment_curve` — the projection objective on one segment (shared with
  :mod:`cdsm_casadi.symbolic.rollout`); :func:`segment_field` — φ and the field's inputs at
  one segment point (the MX graphs' last iterate);
* :func:`symbol_type` (SX or MX), :func:`renamed`, :func:`cse_function`,
  :func:`has_proximity_metric`.

What the projection needs of a manifold beyond its maps is this layer's own protocol,
:class:`~cdsm_casadi.symbolic.projection.ProjectionManifold`, met by the adapters of
:mod:`cdsm_casadi.symbolic.projection` (``DSLayout.projection_adapter``: the projection manifold's,
from :func:`~cdsm_casadi.symbolic.projection.projection_for`); the manifolds themselves carry maps only.

The layers above consume these factories: :mod:`cdsm_casadi.execution.runtime` compiles them in-process,
:mod:`cdsm_casadi.execution.codegen` writes them out as C, :mod:`cdsm_casadi.extensions.ds` wraps them in
:class:`~cdsm_casadi.extensions.ds.CurveDS`. The mathematics is described in :mod:`cdsm_casadi.extensions.ds`.
"""
from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..core._ops import as_shape as _shape
from ..core.messages import show
from ..curves.curve import BezierCurve, curve_blocks, flat_size
from ..curves.phase_curve import solve_local
from ..geometry.manifolds import Manifold
# ProjectionManifold and has_proximity_metric: re-exported, where they were first
from .projection import (ManifoldProjection, ProjectionManifold, closed_segment_derivatives,  # noqa: F401
                         has_proximity_metric, projection_for)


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
            raise ValueError(f"hessian must be 'auto', 'exact' or 'gauss-newton', got {show(self.hessian)}")

    def resolved(self, manifold) -> tuple[str, int]:
        """(hessian mode, number of steps) for a manifold."""
        if self.hessian != "auto":
            return self.hessian, self.newton
        if not projection_for(manifold).exact_projection_hessian:
            return "gauss-newton", self.newton + 2
        return "exact", self.newton


@dataclass(frozen=True)
class DSLayout:
    """Sizes of the DS parameter vector for (manifold, J, settings)."""

    manifold: Manifold
    n_segments: int
    settings: ProjectionSettings
    phase_segments: int = 0    # > 0: a phase layer (PhaseCurve with that many segments)
    projection: Manifold | None = None   # metric of the projection (None: the curve's)

    @property
    def projection_manifold(self) -> Manifold:
        """The manifold whose metric the closest-point projection uses."""
        return self.manifold if self.projection is None else self.projection

    @property
    def projection_adapter(self) -> ManifoldProjection:
        """The projection manifold's adapter: its proximity, features and objective."""
        return projection_for(self.projection_manifold)

    @property
    def n_ext_segments(self):
        return self.n_segments + 1

    @property
    def grid_phases_count(self):
        return self.settings.grid_extension + self.settings.grid * self.n_segments + 1

    @property
    def sizes(self):
        M, K = self.manifold, self.n_ext_segments
        npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
        G = self.grid_phases_count
        Js = self.phase_segments
        return {"curve": K * (npt + 2 * ntg), "knots": K + 1, "grid_s": G,
                "grid_feat": G * self.n_features, "gains": 4,
                "phase": (3 * Js + 2) if Js else 0}

    @property
    def n_features(self):
        M = self.projection_manifold
        x = np.eye(M.point_shape[0]) if len(M.point_shape) == 2 else _unit(M)
        return int(np.asarray(self.projection_adapter.proximity_features(x)).size)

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


def segment_onehot(s, knots, K):
    """(K, 1) indicator of the segment k with knots[k] <= s < knots[k+1] (the last includes its end)."""
    ge = [s >= knots[k] for k in range(1, K)]
    return ca.vertcat(*[(1 if k == 0 else ge[k - 1]) * (1 if k == K - 1 else 1 - ge[k]) for k in range(K)])


def eval_extended(M, K, params, knots, s):
    """(γ(s), dγ/ds) on the extended curve: K segments with knots (K+1,), s scalar (SX)."""
    Pm, W2, W3 = curve_blocks(M, K, params)
    s = ca.fmin(ca.fmax(s, knots[0]), knots[K])
    # segment k is active when knots[k] <= s < knots[k+1] (the last one includes its end)
    onehot = segment_onehot(s, knots, K)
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


def _newton_by_segment(layout: DSLayout, ssym, xs, curve, knots, Ps):
    """MX (s, x, P) → (φ, dφ/ds, d²φ/ds²) on the extended curve, the SX graph's Newton function
    (equal to rounding, ~1e-15): the segment containing s is selected in MX and the derivatives come from one SX
    Function on that segment (:func:`segment_newton`, also the warm
    rollout's), so generated C holds one inlined kernel with exact s-derivatives instead of
    generic forward derivatives of the matrix maps.  The clamp of s to the knots is applied
    here, with CasADi's derivative of it (½ where s is exactly at a bound).  Also returns
    (s, x, P) → (φ, [vec π; vec γ'; vec transport; vec log]) (:func:`segment_field`): the last
    iterate's check and the field's inputs in one SX call."""
    M, K = layout.manifold, layout.n_ext_segments
    Pm, W2, W3 = curve_blocks(M, K, curve)
    sc = ca.fmin(ca.fmax(ssym, knots[0]), knots[K])
    c = ca.jtimes(sc, ssym, ca.DM(1.0))
    onehot = segment_onehot(sc, knots, K)
    k0, k1 = ca.dot(onehot, knots[:K]), ca.dot(onehot, knots[1:])
    args = (xs, sc, ca.mtimes(Pm, onehot), ca.mtimes(W2, onehot), ca.mtimes(W3, onehot), k0, k1)
    phi, g, h = segment_newton(layout)(*args)
    newton = ca.Function("cdsm_newton", [ssym, xs, Ps], [phi, c * g, c * c * h])
    fphi, *fout = segment_field(layout)(*args)
    field = ca.Function("cdsm_field_at", [ssym, xs, Ps], [fphi, ca.vertcat(*[ca.vec(o) for o in fout])])
    return newton, field


#: Two projection iterates whose objectives differ by less than this many ulps of the larger
#: |φ| tie, and the later one is kept. The objectives (−cos d on Sⁿ, −cos²(θ/2) on SO(3), ½d²
#: elsewhere) are computed to a few ulps of |φ|; near the minimum φ(s) − φ(s*) = ½φ''(s − s*)²,
#: so a strict comparison of rounded values resolves the phase only to ≈ √(2·ulps·ε|φ|/φ'')
#: (≈ 1e-8 on the LASA S² curves: the old rule). Newton's later iterate is the more accurate
#: one where it converges, and an overshoot in a non-convex bracket raises φ by far more than
#: this, so with the tie rule the phase is Newton's fourth iterate: |s − s*| ≤ 2e-11 at 2,400
#: points 0.05 rad around 8 LASA S² curves (s* by brentq on the first-order condition), where
#: the strict rule gave up to 7e-9. Not guaranteed near the curve's end, where it comes to
#: rest: there φ'' ∝ |γ'|² is small and φ''' is not, Newton's constant |φ'''/2φ''| reaches ≈ 50
#: and four steps from the grid leave ≈ 1e-7 (LASA Angle at s ≈ 0.996: errors 3.6e-3, 9.9e-4,
#: 4.4e-5, 9.4e-8, then 4e-13 after a fifth step; up to 5e-7 on Sshape and Spoon). A fifth step
#: would cost ≈ 11 % more operations per query (4951 → 5480 on S²): not the default.
PHI_TIE_ULPS = 64


#: a Newton step of at most this size ends the projection's iteration in MX graphs (SPD(n ≥ 4)):
#: with superlinear (secant, order ≈ 1.6) or quadratic convergence the iterate is then within
#: ≪ 1e-12 of the fixed point, and the steps left would move it by less than rounding.  On
#: 74 seeded SPD(6) queries (44 of them in tests/data/spd6_ds_reference.npz) six steps from
#: the grid differ from five by ≤ 2e-11 in s, from four by ≤ 2e-7: most queries skip one or two.
NEWTON_CONVERGED = 1e-10


#: ... or where the error left after the last step Δₖ, predicted as Δₖ²/Δₖ₋₂, is at most this
#: (the steps contracting: Δₖ ≤ Δₖ₋₁/2 ≤ Δₖ₋₂/4).  Secant steps converge as
#: e_k ≈ C e_{k−1} e_{k−2}; with e_{k−1} ≈ Δₖ and C ≈ Δₖ/(Δₖ₋₁Δₖ₋₂) (the same relation one step
#: earlier) the error left is e_k ≈ Δₖ²/Δₖ₋₂.  Not a guarantee (C varies, the first step is
#: Gauss–Newton's): on the 15 SPD(6) bench queries the prediction is within a factor 3 of the
#: next step taken, which is ≤ 1e-10 where this ends the iteration; it skips the step that
#: would only confirm convergence (≈ 5 µs of 30 on SPD(6)).
NEWTON_PREDICTED = 1e-10


def phi_tie(a, b):
    """Rounding slack of a comparison between two projection objectives ``a``, ``b``."""
    return PHI_TIE_ULPS * np.finfo(float).eps * ca.fmax(ca.fabs(a), ca.fabs(b))


#: share of the virtual extension (nearest the start) over which a phase layer's rate ramps up
#: to 1/T (LASA S², 26 shapes: path distance 0.0453 with the ramp over the whole extension,
#: 0.0441 over its last quarter, 0.0440 over its last eighth; a target above 1/T lost success)
EXTENSION_RAMP = 0.25


def ds_field(layout: DSLayout, X, parts, s, pi, vel, maps=None):
    """f(x) from the extended phase s of x's projection π = γ(s) and the velocity γ'(s);
    ``maps``: the adapter's ``field_maps(X, π, γ'(s))`` where already computed."""
    M = layout.manifold
    k_tc, k_nc, k_g, inv_T = (parts["gains"][i] for i in range(4))
    s_tilde = ca.fmin(ca.fmax(s, 0.0), 1.0)
    zeta = 1 - s_tilde ** k_g
    prop, conv = projection_for(M).field_maps(X, pi, vel) if maps is None else maps
    if not layout.phase_segments:
        rate = inv_T
    else:
        # phase layer: ds/dt at s̃; on the virtual extension (s < 0) the rate ramps linearly
        # from its value at the start to max(that, 1/T) over the EXTENSION_RAMP share of the
        # extension nearest the start, so points behind the start are not held back by a slow
        # start (a demo's timing from rest) and f stays continuous at s = 0
        Js = layout.phase_segments
        rate0 = phase_rate(Js, parts["phase"], s_tilde)
        # the extension is ridden in the time of one segment's phase at least, however long it
        # is (J s_ext ≥ 1 is the factor; 1 for the default length 1/J: unchanged)
        far = ca.fmax(rate0, 1.0 / parts["phase"][3 * Js + 1]) * ca.fmax(1.0, -layout.n_segments * parts["knots"][0])
        behind = ca.fmin(ca.fmax(s / (EXTENSION_RAMP * parts["knots"][0]), 0.0), 1.0)   # knots[0] = −s_ext
        rate = rate0 + (far - rate0) * behind
    return k_tc * zeta * rate * prop + k_nc * conv


def symbol_type(layout: DSLayout):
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


def renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name (SX: a copy of its expressions; MX: its graph inlined one level)."""
    if f.is_a("SXFunction"):
        args = f.sx_in()
        return ca.Function(name, args, f.call(args), f.name_in(), f.name_out())
    args = f.mx_in()
    return ca.Function(name, args, f.call(args, True, False), f.name_in(), f.name_out())


@functools.lru_cache(maxsize=None)
def ds_function(layout: DSLayout) -> ca.Function:
    """Function (x, P) → (f(x), s̃(x), σ(x), π(x)); σ is the extended phase in [−s_ext, 1].

    SX, or MX with the matrix kernels as call nodes for large manifolds (:func:`symbol_type`)."""
    M, K, st = layout.manifold, layout.n_ext_segments, layout.settings
    Mp = layout.projection_manifold
    npt = flat_size(M.point_shape)
    sym = symbol_type(layout)
    xs = sym.sym("x", npt)
    Ps = sym.sym("P", layout.size)
    parts = layout.split(Ps)
    X = _shape(xs, M.point_shape)
    curve, knots = parts["curve"], parts["knots"]
    gs = parts["grid_s"]

    # 1. grid: nearest sample, ties → largest phase (scan with <=)
    s0 = grid_scan(layout)(xs, gs, parts["grid_feat"])
    # the bracket between the neighbouring samples, from the grid's two spacings (uniform on
    # the curve, uniform on the extension) rather than two more selects per sample
    spacing, h_ext = 1.0 / (st.grid * layout.n_segments), gs[1] - gs[0]
    lo = ca.if_else(s0 > 0, s0 - spacing, ca.fmax(s0 - h_ext, gs[0]))
    hi = ca.if_else(s0 >= 0, ca.fmin(s0 + spacing, 1.0), s0 + h_ext)

    # 2. clamped Newton on φ(s) = ½ d²(x, γ(s)) (or a cheaper function with the same minimisers)
    ssym = sym.sym("s")
    mode, n_steps = st.resolved(Mp)
    if sym is ca.SX:
        gam, _ = eval_extended(M, K, curve, knots, ssym)
        newton = ca.Function("cdsm_newton", [ssym, xs, Ps], list(newton_derivatives(layout, X, gam, ssym)))
        field_at = None
    else:
        newton, field_at = _newton_by_segment(layout, ssym, xs, curve, knots, Ps)

    def step(s, s_best, phi_best, s_prev, g_prev, d_prev, d_prev2, lo=lo, hi=hi):
        ph, g, h = newton(s, xs, Ps)
        if phi_best is None:
            phi_best = ph
        else:   # keep the best iterate: a Newton step in a non-convex bracket may overshoot;
            # a later iterate that ties with the best to rounding wins (see PHI_TIE_ULPS)
            better = ph <= phi_best + phi_tie(ph, phi_best)
            s_best = ca.if_else(better, s, s_best)
            phi_best = ca.if_else(better, ph, phi_best)
        if mode != "exact" and s_prev is not None:
            # secant curvature from the last two gradients (superlinear), Gauss–Newton's when
            # the secant is degenerate or not positive
            ds_ = s - s_prev
            ok = ca.fabs(ds_) > 1e-13
            sec = (g - g_prev) / ca.if_else(ok, ds_, 1.0)
            h = ca.if_else(ok * (sec > 0), sec, h)
        # positive curvature floor: the step goes downhill and is clamped to the bracket
        h_safe = ca.fmax(h, 1e-9 + 0 * h)
        # the sizes of the step before this one and of the one before that (0: none yet)
        d, d2 = (0 * s, 0 * s) if s_prev is None else (ca.fabs(s - s_prev), d_prev)
        return ca.fmin(ca.fmax(s - g / h_safe, lo), hi), s_best, phi_best, s, g, d, d2

    state = (s0, s0, None, None, None, None, None)
    if sym is ca.MX and n_steps > 2:
        # once converged (the last step moved s by ≤ NEWTON_CONVERGED, or the step after it
        # is predicted to: NEWTON_PREDICTED) the remaining steps are
        # skipped, in generated C by a branch: a conditional call of one step as a Function of
        # the iteration's state (MX graphs only; SX evaluates both sides of every if_else)
        # (the bracket is an argument, so that the grid scan behind it is not recomputed)
        z, b = ca.MX.sym("state", 7), ca.MX.sym("bracket", 2)
        stepped = ca.Function("cdsm_newton_step", [z, b, xs, Ps],
                              [ca.vertcat(*step(*ca.vertsplit(z), lo=b[0], hi=b[1]))])
        kept = ca.Function("cdsm_newton_kept", [z, b, xs, Ps], [z])
        skip = ca.Function.if_else("cdsm_newton_if", kept, stepped)
    for k in range(n_steps):
        if sym is ca.MX and k >= 2:
            last, d1, d2 = ca.fabs(state[0] - state[3]), state[5], state[6]
            predicted = (last * last <= NEWTON_PREDICTED * d2) * (2 * last <= d1) * (2 * d1 <= d2)
            done = ca.logic_or(last <= NEWTON_CONVERGED, predicted)
            state = tuple(ca.vertsplit(skip(done, ca.vertcat(*state), ca.vertcat(lo, hi), xs, Ps)))
        else:
            state = step(*state)
    s, s_best, phi_best = state[:3]
    maps = None
    if n_steps > 0 and field_at is not None:
        # MX: the last iterate's φ comes with π, γ' and the field maps at it (one SX call that
        # shares the segment point, the whitening and the eigen-decomposition: 21.6k instead
        # of 30.5k operations on SPD(6), ≈ 5 µs of 36); where an earlier iterate is better
        # (4 of 150 random SPD(6) queries) the field is recomputed there by a conditional call
        ph, out = field_at(s, xs, Ps)
        better = ph <= phi_best + phi_tie(ph, phi_best)
        b = ca.MX.sym("best", 1)
        o_in = ca.MX.sym("o", out.numel())
        kept = ca.Function("cdsm_field_kept", [o_in, b, xs, Ps], [o_in])
        redo = ca.Function("cdsm_field_redo", [o_in, b, xs, Ps], [field_at(b, xs, Ps)[1]])
        out = ca.Function.if_else("cdsm_field_if", kept, redo)(better, out, s_best, xs, Ps)
        s = ca.if_else(better, s, s_best)
        npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
        pi_v, vel_v, prop_v, conv_v = ca.vertsplit(out, np.cumsum([0, npt, ntg, ntg, ntg]).tolist())
        pi, vel = _shape(pi_v, M.point_shape), _shape(vel_v, M.tangent_shape)
        maps = (_shape(prop_v, M.tangent_shape), _shape(conv_v, M.tangent_shape))
    else:
        if n_steps > 0:
            ph = newton(s, xs, Ps)[0]
            s = ca.if_else(ph <= phi_best + phi_tie(ph, phi_best), s, s_best)
        pi, vel = eval_extended(M, K, curve, knots, s)
    s_tilde = ca.fmin(ca.fmax(s, 0.0), 1.0)
    f = ds_field(layout, X, parts, s, pi, vel, maps)
    # common-subexpression elimination: the unrolled Newton steps and the double-where
    # branches repeat many subexpressions (≈ 16 % fewer nodes on S²)
    outs = ca.vertsplit(ca.cse(ca.vertcat(ca.vec(f), s_tilde, s, ca.vec(pi))),
                        np.cumsum([0, f.numel(), 1, 1, pi.numel()]).tolist())
    return ca.Function("cdsm_ds", [xs, Ps], outs, ["x", "P"], ["f", "s", "sigma", "pi"])


@functools.lru_cache(maxsize=None)
def grid_scan(layout: DSLayout) -> ca.Function:
    """SX (x, grid phases, grid features) → the phase of the nearest grid sample by the
    adapter's proximity (ties → the largest phase: a scan with <=).  One Function, inlined into
    SX graphs and one call node in MX graphs (where per-sample MX operations and call nodes
    of the proximity cost more than its arithmetic)."""
    M, proj = layout.manifold, layout.projection_adapter
    G, nf = layout.grid_phases_count, layout.n_features
    xs, gs, gfv = ca.SX.sym("x", flat_size(M.point_shape)), ca.SX.sym("gs", G), ca.SX.sym("gf", nf * G)
    gf = ca.reshape(gfv, nf, G)
    fx = proj.proximity_features(_shape(xs, M.point_shape))
    best = proj.proximity_from_features(fx, gf[:, 0])
    s0 = gs[0]
    for k in range(1, G):
        dk = proj.proximity_from_features(fx, gf[:, k])
        take = dk <= best
        best = ca.if_else(take, dk, best)
        s0 = ca.if_else(take, gs[k], s0)
    return ca.Function("cdsm_grid_scan", [xs, gs, gfv], [s0], ["x", "grid_s", "grid_feat"], ["s0"])


def phase_rate(Js, ph, s):
    """ds/dt of the phase layer at phase s: σ'(τ(s))/T with τ(s) the closed-form inverse."""
    knots, w2, w3, T = ph[:Js + 1], ph[Js + 1:2 * Js + 1], ph[2 * Js + 1:3 * Js + 1], ph[3 * Js + 1]
    onehot = segment_onehot(s, knots, Js)
    k0, a, b = ca.dot(onehot, knots[:Js]), ca.dot(onehot, w2), ca.dot(onehot, w3)
    u = solve_local(s - k0, a, b, xp=ca)
    return Js * (2 * (1 - 2 * u) * a + 2 * u * b) / T


@functools.lru_cache(maxsize=None)
def prepare_function(layout: DSLayout) -> ca.Function:
    """SX Function (curve vector, gains (k_tc, k_nc, k_g, T), extension) → DS parameters P.

    Builds the extended curve (a geodesic segment tangent to γ'(0) before the start, of phase
    length ``extension`` — default 1/J when ≤ 0 — capped at half the injectivity radius), the
    grid phases and the grid samples' proximity features.
    """
    M, J, st = layout.manifold, layout.n_segments, layout.settings
    npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
    sym = symbol_type(layout)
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
    proj = layout.projection_adapter
    feats = [ca.vec(proj.proximity_features(eval_extended(M, K, curve, knots, gs[k])[0]))
             for k in range(gs.numel())]
    k_tc, k_nc, k_g, T = (gains[i] for i in range(4))
    P = ca.vertcat(curve, knots, gs, *feats, k_tc, k_nc, k_g, 1.0 / T, phase)
    if P.numel() != layout.size:
        raise RuntimeError("DS parameter layout mismatch")
    return ca.Function("cdsm_prepare", [theta, gains, ext_req, phase], [P],
                       ["curve", "gains", "extension", "phase"], ["P"])


@functools.lru_cache(maxsize=None)
def step_function(layout: DSLayout) -> ca.Function:
    """(x, P, dt) → (exp_x(dt f(x)), σ(x)) (Lie groups: x · Exp(dt ξ)); σ: the extended phase
    of the projection used (a rollout warm-starts the next step's projection from it)."""
    M = layout.manifold
    npt = flat_size(M.point_shape)
    sym = symbol_type(layout)
    xs, Ps, dt = sym.sym("x", npt), sym.sym("P", layout.size), sym.sym("dt")
    f, _, sigma, _ = ds_function(layout)(xs, Ps)
    X = _shape(xs, M.point_shape)
    xn = M.exp(X, _shape(dt * f, M.tangent_shape))
    return ca.Function("cdsm_step", [xs, Ps, dt], [ca.vec(xn), sigma], ["x", "P", "dt"], ["x_next", "sigma"])


# -- the projection on one segment (shared with the warm rollout) ---------------------
def segment_curve(M, p, w2, w3, k0, k1, s):
    """(γ(s), dγ/ds) on one segment with base point p, controls w2, w3 and knots [k0, k1]."""
    length = k1 - k0
    t = (s - k0) / length
    u = 2 * (1 - t) * t * w2 + t * t * w3
    du = (2 * (1 - 2 * t) * w2 + 2 * t * w3) / length
    P = _shape(p, M.point_shape)
    return M.exp(P, _shape(u, M.tangent_shape)), M.dexp(P, _shape(u, M.tangent_shape), _shape(du, M.tangent_shape))


def newton_derivatives(layout, X, gam, s):
    """(φ, dφ/ds, d²φ/ds²) of the projection objective (or its Gauss–Newton model) at γ(s)."""
    Mp = layout.projection_manifold
    mode, _ = layout.settings.resolved(Mp)
    if mode == "exact":
        phi = layout.projection_adapter.projection_objective(X, gam)
        dphi = ca.jtimes(phi, s, ca.DM(1.0))
        return phi, dphi, ca.jtimes(dphi, s, ca.DM(1.0))
    r = ca.vec(Mp.dist_residual(X, gam))
    rd = ca.jtimes(r, s, ca.DM(1.0))
    return 0.5 * ca.dot(r, r), ca.dot(r, rd), ca.dot(rd, rd)


def segment_derivatives(layout, X, p, w2, w3, k0, k1, s):
    """(φ, dφ/ds, d²φ/ds²) of the projection objective on one segment at phase s.

    The adapter's closed form where it has one
    (:func:`~cdsm_casadi.symbolic.projection.closed_segment_derivatives`: the sphere's, about half the
    operations of forward differentiation) and the projection uses the exact Hessian on the
    DS's own manifold; :func:`newton_derivatives` of the segment otherwise. The two agree to
    rounding (tests/test_rollout.py)."""
    M, Mp = layout.manifold, layout.projection_manifold
    mode, _ = layout.settings.resolved(Mp)
    closed = closed_segment_derivatives(M) \
        if Mp == M and mode == layout.projection_adapter.closed_segment_mode else None
    if closed is not None:
        inv_len = 1 / (k1 - k0)
        return closed(ca.vec(X), p, w2, w3, (s - k0) * inv_len, inv_len)
    gam, _ = segment_curve(M, p, w2, w3, k0, k1, s)
    return newton_derivatives(layout, X, gam, s)


def cse_function(name, ins, outs, names_in, names_out):
    outs = ca.vertsplit(ca.cse(ca.vertcat(*[ca.vec(o) for o in outs])),
                        [0] + list(itertools.accumulate(o.numel() for o in outs)))
    return ca.Function(name, ins, outs, names_in, names_out)


@functools.lru_cache(maxsize=None)
def segment_field(layout) -> ca.Function:
    """SX (x, s, p, w2, w3, k0, k1) → (φ, π, γ', transport(π, x, γ'), log(x, π)) on one segment
    at s (no clamping): :func:`segment_newton`'s φ and the field's inputs at π = γ(s).

    The curve point is built as :func:`segment_derivatives` builds it (t = (s − k0)/(k1 − k0)
    as a product with the reciprocal length), so CSE shares it and whatever the adapter's φ
    and ``field_maps`` have in common (SPD: the Cholesky factor of x, the whitened π and its
    Jacobi eigen-decomposition; φ then costs 13 operations more than the field alone, 21.6k
    on SPD(6), where apart they cost 8.9k + 21.6k)."""
    M = layout.manifold
    npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
    xs, s = ca.SX.sym("x", npt), ca.SX.sym("s")
    p, w2, w3 = ca.SX.sym("p", npt), ca.SX.sym("w2", ntg), ca.SX.sym("w3", ntg)
    k0, k1 = ca.SX.sym("k0"), ca.SX.sym("k1")
    X = _shape(xs, M.point_shape)
    phi = segment_derivatives(layout, X, p, w2, w3, k0, k1, s)[0]
    inv_len = 1 / (k1 - k0)
    t = (s - k0) * inv_len
    u = 2 * (1 - t) * t * w2 + t * t * w3
    du = (2 * (1 - 2 * t) * w2 + 2 * t * w3) * inv_len
    P, U, dU = _shape(p, M.point_shape), _shape(u, M.tangent_shape), _shape(du, M.tangent_shape)
    pi, vel = M.exp(P, U), _shape(M.dexp(P, U, dU), M.tangent_shape)
    prop, conv = projection_for(M).field_maps(X, pi, vel)
    return cse_function("cdsm_segment_field", [xs, s, p, w2, w3, k0, k1], [phi, pi, vel, prop, conv],
                        ["x", "s", "p", "w2", "w3", "k0", "k1"], ["phi", "pi", "vel", "transport", "log"])


@functools.lru_cache(maxsize=None)
def segment_newton(layout) -> ca.Function:
    """SX (x, s, p, w2, w3, k0, k1) → (φ, dφ/ds, d²φ/ds²) on one segment (no clamping of s).

    The MX graphs of large manifolds (:func:`symbol_type`) call it for every Newton
    step, of the full projection and of the warm start."""
    M = layout.manifold
    npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
    xs, s = ca.SX.sym("x", npt), ca.SX.sym("s")
    p, w2, w3 = ca.SX.sym("p", npt), ca.SX.sym("w2", ntg), ca.SX.sym("w3", ntg)
    k0, k1 = ca.SX.sym("k0"), ca.SX.sym("k1")
    out = segment_derivatives(layout, _shape(xs, M.point_shape), p, w2, w3, k0, k1, s)
    return cse_function("cdsm_segment_newton", [xs, s, p, w2, w3, k0, k1], list(out),
                         ["x", "s", "p", "w2", "w3", "k0", "k1"], ["phi", "g", "h"])
