"""Warm-started rollouts: the closest-point projection of step k+1 starts from step k's phase.

Along a rollout the phase moves by ≈ dt · ds/dt per step, so the full projection (grid scan
over every segment, then Newton from the best sample) is mostly wasted work. A rollout step
here is, in C:

1. *predict* the phase σ by extrapolating the phases of the last steps (quadratic from three,
   linear from two, constant from one);
2. *refine* it by Newton steps on the projection objective of the one segment that contains σ
   (no one-hot selection over segments; exact second derivatives, or Gauss–Newton where the
   DS's projection uses it), inside a window of one grid spacing around the prediction, until
   a step is ≤ ``NEWTON_TOL`` (exact steps: then the phase error is ≈ C · step²);
3. *check* that the result is global (every ``check_every`` steps, default every step): the
   proximities of x to all grid samples are computed (one cheap generated function) and the
   warm phase must lie in the bracket of the nearest sample — the bracket the full projection
   would refine (ties → largest phase, as there). The warm result is then the one the full
   projection finds, and where the nearest basin jumps (a curve that comes back near itself)
   the check fails and the step is redone by the full projection;
4. *fall back* to the full ("cold") projection when there is no history (the first step), when
   Newton leaves the window, meets non-positive curvature, or does not converge in
   ``NEWTON_MAX`` steps, or when the check fails. The phase history restarts there.

The per-step CasADi functions (built here, code-generated with the DS) are

    cold   (x, P, dt)                          → x_next, σ       full projection + step
    newton (x, s, p, w2, w3, k0, k1)           → dφ/ds, d²φ/ds²  on one segment
    final  (x, s, p, w2, w3, k0, k1, P, dt)    → x_next          f at phase s, then the step
    prox   (x, P)                              → (G,)            proximity to every grid sample

and :data:`DRIVER_C` is the C loop that strings them together. The same loop serves
``CurveDS.rollout`` (compiled into the DS's cached library) and the generated evaluator's
``NAME_rollout``.
"""
from __future__ import annotations

import functools
import itertools

import casadi as ca

from ._ops import as_shape as _shape
from .curve import _flat_size

#: Newton converged when a step moves the phase by at most this: exact steps converge
#: quadratically (phase error ≈ C · step²), Gauss–Newton steps (SPD) only linearly
NEWTON_TOL = {"exact": 1e-5, "gauss-newton": 1e-9}
#: at most this many Newton steps per warm projection before falling back to the full one
NEWTON_MAX = {"exact": 4, "gauss-newton": 8}


def _segment_curve(M, p, w2, w3, k0, k1, s):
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
        phi = Mp.projection_objective(X, gam)
        dphi = ca.jtimes(phi, s, ca.DM(1.0))
        return phi, dphi, ca.jtimes(dphi, s, ca.DM(1.0))
    r = ca.vec(Mp.dist_residual(X, gam))
    rd = ca.jtimes(r, s, ca.DM(1.0))
    return 0.5 * ca.dot(r, r), ca.dot(r, rd), ca.dot(rd, rd)


def _cse_function(name, ins, outs, names_in, names_out):
    outs = ca.vertsplit(ca.cse(ca.vertcat(*[ca.vec(o) for o in outs])),
                        [0] + list(itertools.accumulate(o.numel() for o in outs)))
    return ca.Function(name, ins, outs, names_in, names_out)


@functools.lru_cache(maxsize=None)
def segment_newton(layout) -> ca.Function:
    """SX (x, s, p, w2, w3, k0, k1) → (φ, dφ/ds, d²φ/ds²) on one segment (no clamping of s).

    The MX graphs of large manifolds (:func:`cdsm_casadi.ds._sym`) call it for every Newton
    step, of the full projection and of the warm start."""
    M = layout.manifold
    npt, ntg = _flat_size(M.point_shape), _flat_size(M.tangent_shape)
    xs, s = ca.SX.sym("x", npt), ca.SX.sym("s")
    p, w2, w3 = ca.SX.sym("p", npt), ca.SX.sym("w2", ntg), ca.SX.sym("w3", ntg)
    k0, k1 = ca.SX.sym("k0"), ca.SX.sym("k1")
    gam, _ = _segment_curve(M, p, w2, w3, k0, k1, s)
    out = newton_derivatives(layout, _shape(xs, M.point_shape), gam, s)
    return _cse_function("cdsm_segment_newton", [xs, s, p, w2, w3, k0, k1], list(out),
                         ["x", "s", "p", "w2", "w3", "k0", "k1"], ["phi", "g", "h"])


@functools.lru_cache(maxsize=None)
def warm_functions(layout) -> dict:
    """{'newton', 'final', 'prox'} Functions of a DS layout (see the module docstring; SX or MX
    as the DS's, :func:`cdsm_casadi.ds._sym`)."""
    from .ds import _ds_field, _sym
    M, Mp = layout.manifold, layout.projection_manifold
    npt, ntg = _flat_size(M.point_shape), _flat_size(M.tangent_shape)
    sym = _sym(layout)          # SX, or MX with the matrix kernels as call nodes (SPD(n ≥ 4))
    xs, s = sym.sym("x", npt), sym.sym("s")
    p, w2, w3 = sym.sym("p", npt), sym.sym("w2", ntg), sym.sym("w3", ntg)
    k0, k1 = sym.sym("k0"), sym.sym("k1")
    Ps, dt = sym.sym("P", layout.size), sym.sym("dt")
    X = _shape(xs, M.point_shape)
    seg_in, seg_names = [xs, s, p, w2, w3, k0, k1], ["x", "s", "p", "w2", "w3", "k0", "k1"]

    gam, vel = _segment_curve(M, p, w2, w3, k0, k1, s)
    if sym is ca.SX:
        _, dphi, ddphi = newton_derivatives(layout, X, gam, s)
        newton = _cse_function("cdsm_warm_newton", seg_in, [dphi, ddphi], seg_names, ["g", "h"])
    else:   # the full projection's kernel, shared in generated C
        newton = ca.Function("cdsm_warm_newton", seg_in, segment_newton(layout)(*seg_in)[1:], seg_names, ["g", "h"])

    f = _ds_field(layout, X, layout.split(Ps), s, gam, vel)
    xn = M.exp(X, _shape(dt * f, M.tangent_shape))
    final = _cse_function("cdsm_warm_final", seg_in + [Ps, dt], [xn], seg_names + ["P", "dt"], ["x_next"])

    parts = layout.split(Ps)
    G, nf = layout.grid_phases_count, layout.n_features
    gf = ca.reshape(parts["grid_feat"], nf, G)
    fx = Mp.proximity_features(X)
    prox = ca.vertcat(*[Mp.proximity_from_features(fx, gf[:, k]) for k in range(G)])
    prox = _cse_function("cdsm_warm_prox", [xs, Ps], [prox], ["x", "P"], ["prox"])
    return {"newton": newton, "final": final, "prox": prox}


def driver_constants(layout) -> dict:
    """Sizes and offsets into P that the C driver is specialised for."""
    M = layout.manifold
    npt, ntg, K = _flat_size(M.point_shape), _flat_size(M.tangent_shape), layout.n_ext_segments
    off_knots = K * (npt + 2 * ntg)
    mode, _ = layout.settings.resolved(layout.projection_manifold)
    return dict(NPT=npt, NTG=ntg, K=K, G=layout.grid_phases_count, OFF_W2=K * npt,
                OFF_W3=K * (npt + ntg), OFF_KNOTS=off_knots, OFF_GS=off_knots + K + 1,
                NEWTON_TOL=repr(NEWTON_TOL[mode]), NEWTON_MAX=NEWTON_MAX[mode])


#: C source of the rollout loop. ``{D}``: prefix of the driver's own symbols; ``{F}``: prefix of
#: the CasADi functions it calls ({F}newton, {F}final, {F}prox; the full step is ``{COLD}``); sizes from
#: :func:`driver_constants`. All scratch memory comes from the caller's work arrays.
DRIVER_C = r"""
/* warm-started rollout loop (cdsm_casadi.rollout) */
#include <math.h>
#include <string.h>

int {COLD}(const double** arg, double** res, long long* iw, double* w, int mem);
int {F}newton(const double** arg, double** res, long long* iw, double* w, int mem);
int {F}final(const double** arg, double** res, long long* iw, double* w, int mem);
int {F}prox(const double** arg, double** res, long long* iw, double* w, int mem);
int {COLD}_work(long long* a, long long* r, long long* i, long long* w);
int {F}newton_work(long long* a, long long* r, long long* i, long long* w);
int {F}final_work(long long* a, long long* r, long long* i, long long* w);
int {F}prox_work(long long* a, long long* r, long long* i, long long* w);

#define {D}NPT {NPT}
#define {D}K {K}
#define {D}G {G}

static void {D}grow(long long* a, long long b) {{ if (b > *a) *a = b; }}

/* w entries the CasADi functions need; the driver's scratch (G + 2 doubles) follows them */
static long long {D}fun_w(void) {{
  long long a, r, i, w, m = 0;
  {COLD}_work(&a, &r, &i, &w); {D}grow(&m, w);
  {F}newton_work(&a, &r, &i, &w); {D}grow(&m, w);
  {F}final_work(&a, &r, &i, &w); {D}grow(&m, w);
  {F}prox_work(&a, &r, &i, &w); {D}grow(&m, w);
  return m;
}}

/* sizes of the work arrays for {D}rollout (at least 9 arg and 2 res pointers) */
void {D}work_sizes(long long* n_arg, long long* n_res, long long* n_iw, long long* n_w) {{
  long long a = 9, r = 2, i = 0, w = 0, sa, sr, si, sw;
  {COLD}_work(&sa, &sr, &si, &sw); {D}grow(&a, sa); {D}grow(&r, sr); {D}grow(&i, si);
  {F}newton_work(&sa, &sr, &si, &sw); {D}grow(&a, sa); {D}grow(&r, sr); {D}grow(&i, si);
  {F}final_work(&sa, &sr, &si, &sw); {D}grow(&a, sa); {D}grow(&r, sr); {D}grow(&i, si);
  {F}prox_work(&sa, &sr, &si, &sw); {D}grow(&a, sa); {D}grow(&r, sr); {D}grow(&i, si);
  w = {D}fun_w() + {D}G + 2;
  *n_arg = a; *n_res = r; *n_iw = i; *n_w = w;
}}

/* segment k with knots[k] <= s < knots[k+1] (the last includes its end), as the DS graph */
static int {D}segment(const double* knots, double s) {{
  int k = 0;
  while (k < {D}K - 1 && s >= knots[k + 1]) ++k;
  return k;
}}

static void {D}seg_args(const double** arg, const double* P, int k) {{
  arg[2] = P + (long long)k * {NPT};
  arg[3] = P + {OFF_W2} + (long long)k * {NTG};
  arg[4] = P + {OFF_W3} + (long long)k * {NTG};
  arg[5] = P + {OFF_KNOTS} + k;
  arg[6] = P + {OFF_KNOTS} + k + 1;
}}

/* Newton from the prediction s inside [s - win, s + win] ∩ [smin, smax]; 1: converged (*s set),
 * 0: give up (left the window, curvature <= 0, no convergence). */
static int {D}warm_newton(const double* x, const double* P, double* s, double win, double* gh,
                          const double** arg, double** res, long long* iw, double* w, long long* n_evals) {{
  const double* knots = P + {OFF_KNOTS};
  double smin = knots[0], smax = knots[{K}];
  double sc = *s < smin ? smin : *s > smax ? smax : *s, lo = sc - win, hi = sc + win, sn;
  int it;
  if (lo < smin) lo = smin;
  if (hi > smax) hi = smax;
  for (it = 0; it < {NEWTON_MAX}; ++it) {{
    arg[0] = x; arg[1] = &sc; {D}seg_args(arg, P, {D}segment(knots, sc));
    res[0] = gh; res[1] = gh + 1;
    if ({F}newton(arg, res, iw, w, 0)) return 0;
    if (n_evals) ++*n_evals;
    if (!(gh[1] > 0.0)) return 0;                 /* not a strict local model (or NaN) */
    sn = sc - gh[0] / gh[1];
    if (sn < lo) {{
      if (lo > smin) return 0;                    /* the minimum left the window */
      if (sc <= smin) {{ *s = smin; return 1; }}  /* at the start, pushing outwards: done */
      sn = smin;
    }} else if (sn > hi) {{
      if (hi < smax) return 0;
      if (sc >= smax) {{ *s = smax; return 1; }}  /* at the goal, pushing outwards: done */
      sn = smax;
    }}
    if (fabs(sn - sc) <= {NEWTON_TOL}) {{ *s = sn; return 1; }}
    sc = sn;
  }}
  return 0;
}}

/* smallest of p[0..n-1] (HUGE_VAL when n <= 0): four running minima, no loop-carried chain */
static double {D}min_of(const double* p, int n) {{
  double m0 = HUGE_VAL, m1 = HUGE_VAL, m2 = HUGE_VAL, m3 = HUGE_VAL;
  int i;
  for (i = 0; i + 4 <= n; i += 4) {{
    m0 = p[i] < m0 ? p[i] : m0; m1 = p[i + 1] < m1 ? p[i + 1] : m1;
    m2 = p[i + 2] < m2 ? p[i + 2] : m2; m3 = p[i + 3] < m3 ? p[i + 3] : m3;
  }}
  for (; i < n; ++i) m0 = p[i] < m0 ? p[i] : m0;
  m0 = m1 < m0 ? m1 : m0; m2 = m3 < m2 ? m3 : m2;
  return m2 < m0 ? m2 : m0;
}}

/* The full projection picks the nearest grid sample i* (ties -> largest index) and refines in
 * the bracket [gs[i*-1], gs[i*+1]]: is s in that bracket? With N = {{i : gs[i-1] <= s <= gs[i+1]}}
 * (a contiguous run of at most 4 samples around s) and m its smallest proximity, i* is in N
 * exactly when no sample below N is closer than m and none above N is as close: two min
 * reductions instead of an arg-min. */
static int {D}global_check(const double* x, const double* P, double s, double* prox,
                           const double** arg, double** res, long long* iw, double* w) {{
  const double* gs = P + {OFF_GS};
  double m = 0.0, below, above;
  int a = 0, b = {D}G - 1, c, i, i0 = -1, i1 = -1;
  arg[0] = x; arg[1] = P; res[0] = prox;
  if ({F}prox(arg, res, iw, w, 0)) return 0;
  while (b - a > 1) {{ c = (a + b) / 2; if (gs[c] <= s) a = c; else b = c; }}   /* gs[a] <= s <= gs[a+1] */
  for (i = a > 0 ? a - 1 : 0; i <= a + 2 && i < {D}G; ++i) {{
    if (gs[i > 0 ? i - 1 : 0] <= s && s <= gs[i < {D}G - 1 ? i + 1 : {D}G - 1]) {{
      if (i0 < 0 || prox[i] <= m) m = prox[i];
      if (i0 < 0) i0 = i;
      i1 = i;
    }}
  }}
  if (i0 < 0) return 0;
  below = {D}min_of(prox, i0);
  above = {D}min_of(prox + i1 + 1, {D}G - i1 - 1);
  return !(below < m) && !(above <= m);
}}

/* n steps from x0 into X ((n + 1) * NPT, X[0] = x0); sigma (n doubles, may be NULL) receives the
 * extended phase used at each step. check_every: < 0 full projection at every step; 0 warm
 * starts never checked (diagnostics); k >= 1 global check every k-th warm step.
 * stats (may be NULL, 4 counters, accumulated): full projections, warm steps, Newton
 * evaluations, warm attempts rejected. Returns 0 on success. */
int {D}rollout(const double* x0, const double* P, double dt, int n, int check_every, double* X,
               double* sigma, long long* stats, const double** arg, double** res, long long* iw, double* w) {{
  double* scratch = w + {D}fun_w();
  double* gh = scratch + {D}G;
  const double* gs = P + {OFF_GS};
  double win = gs[1] - gs[0], h = gs[{G} - 1] - gs[{G} - 2];
  double hist[3] = {{0.0, 0.0, 0.0}}, s = 0.0;
  int k, nh = 0, ok;
  if (h > win) win = h;
  memcpy(X, x0, sizeof(double) * {NPT});
  for (k = 0; k < n; ++k) {{
    const double* xk = X + (long long)k * {NPT};
    double* xn = X + (long long)(k + 1) * {NPT};
    ok = 0;
    if (check_every >= 0 && nh > 0) {{
      s = nh >= 3 ? 3.0 * hist[0] - 3.0 * hist[1] + hist[2] : nh == 2 ? 2.0 * hist[0] - hist[1] : hist[0];
      ok = {D}warm_newton(xk, P, &s, win, gh, arg, res, iw, w, stats ? stats + 2 : 0);
      if (ok && check_every > 0 && k % check_every == 0)
        ok = {D}global_check(xk, P, s, scratch, arg, res, iw, w);
      if (ok) {{
        arg[0] = xk; arg[1] = &s; {D}seg_args(arg, P, {D}segment(P + {OFF_KNOTS}, s)); arg[7] = P; arg[8] = &dt;
        res[0] = xn;
        if ({F}final(arg, res, iw, w, 0)) return 1;
        if (stats) ++stats[1];
      }} else if (stats) ++stats[3];
    }}
    if (!ok) {{
      arg[0] = xk; arg[1] = P; arg[2] = &dt; res[0] = xn; res[1] = &s;
      if ({COLD}(arg, res, iw, w, 0)) return 1;
      if (stats) ++stats[0];
      nh = 0;                                     /* a new basin: the history is void */
    }}
    hist[2] = hist[1]; hist[1] = hist[0]; hist[0] = s;
    if (nh < 3) ++nh;
    if (sigma) sigma[k] = s;
  }}
  return 0;
}}

/* B starts (X0: B * NPT) into X (B * (n + 1) * NPT), one after the other */
int {D}rollout_batch(int B, const double* X0, const double* P, double dt, int n, int check_every, double* X,
                     long long* stats, const double** arg, double** res, long long* iw, double* w) {{
  int b;
  for (b = 0; b < B; ++b)
    if ({D}rollout(X0 + (long long)b * {NPT}, P, dt, n, check_every, X + (long long)b * (n + 1) * {NPT},
                   0, stats, arg, res, iw, w)) return 1;
  return 0;
}}
"""


def driver_source(layout, driver_prefix: str, function_prefix: str, cold_name: str | None = None) -> str:
    """The C rollout loop for a layout, with its symbols prefixed; ``cold_name``: the full step
    function (x, P, dt) → (x_next, σ) (default ``function_prefix + "cold"``)."""
    return DRIVER_C.format(D=driver_prefix, F=function_prefix, COLD=cold_name or function_prefix + "cold",
                           **driver_constants(layout))
