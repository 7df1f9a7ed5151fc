"""Warm-started rollouts: the closest-point projection of step k+1 starts from step k's phase.

Along a rollout the phase moves by ≈ dt · ds/dt per step, so the full projection (grid scan
over every segment, then Newton from the best sample) is mostly wasted work. A rollout step
here is, in C:

1. *predict* the phase σ by extrapolating the phases of the last steps (quadratic from three,
   linear from two, constant from one);
2. *refine* it by Newton steps on the projection objective of the one segment that contains σ
   (no one-hot selection over segments; exact second derivatives, or Gauss–Newton where the
   DS's projection uses it), inside a window of one grid spacing around the prediction, until
   a step is ≤ ``NEWTON_TOL`` and lands on the segment whose model made it (exact steps: then
   the phase error is ≈ C · step²); at an end of the curve with the objective falling outwards
   (past the goal its curvature is often ≤ 0) that end is the answer;
3. *check* that the result is global (every ``check_every`` steps, default every step): the
   proximities of x to all grid samples are computed (one cheap generated function) and the
   warm phase must lie in the bracket of the nearest sample — the bracket the full projection
   would refine (ties → largest phase, as there). The warm result is then the one the full
   projection finds, and where the nearest basin jumps (a curve that comes back near itself)
   the check fails and the step is redone by the full projection. Where the projection
   manifold's proximity is a function of a metric (its adapter's ``proximity_metric``,
   :mod:`cdsm_casadi.symbolic.projection`: S², SO(3),
   SE(3), ℝⁿ, SPD), only a window of ``BOUND_WINDOW`` samples around σ is recomputed; the
   others are bounded from below by the triangle inequality from the last point x_ref where
   all were computed, d(x, g) ≥ d(x_ref, g) − d(x, x_ref), and all are recomputed (x_ref := x)
   only when that bound cannot exclude them. The decision is the full check's, bit for bit;
   a 7 × 200 S² batch recomputes the whole grid at ≈ 7 % of its steps;
4. *fall back* to the full ("cold") projection when there is no history (the first step), when
   Newton leaves the window, meets non-positive curvature, or does not converge in
   ``NEWTON_MAX`` steps, or when the check fails. The phase history restarts there.

The per-step CasADi functions (built here, code-generated with the DS) are

    cold   (x, P, dt)                          → x_next, σ       full projection + step
    newton (x, s, p, w2, w3, k0, k1)           → dφ/ds, d²φ/ds²  on one segment
    final  (x, s, p, w2, w3, k0, k1, P, dt)    → x_next          f at phase s, then the step
    prox   (x, P)                              → (G,)            proximity to every grid sample
    proxwin (x, GF)                            → (W,)            ... to W consecutive samples
    bound  (x, x_ref, m, p_far)                → metric(p_far) − d(x, x_ref) − metric(m)

and :data:`DRIVER_C` is the C loop that strings them together. The same loop serves
``CurveDS.rollout`` (compiled into the DS's cached library) and the generated evaluator's
``NAME_rollout``.

Layer 3 (symbolic DS): Function factories and C source text only; compiled in-process by :mod:`cdsm_casadi.execution.runtime` and written out by :mod:`cdsm_casadi.execution.codegen`.
"""
from __future__ import annotations

import functools

import casadi as ca

from ..core._ops import as_shape as _shape
from ..curves.curve import flat_size
# the projection on one segment is the DS graph's (re-exported here, where it was first)
from .ds_graph import (cse_function, ds_field, has_proximity_metric, newton_derivatives,  # noqa: F401
                       segment_curve, segment_derivatives, segment_newton, symbol_type)

#: Newton converged when a step moves the phase by at most this: exact steps converge
#: quadratically (phase error ≈ C · step²), Gauss–Newton steps (SPD) only linearly
NEWTON_TOL = {"exact": 3e-5, "gauss-newton": 1e-9}
#: at most this many Newton steps per warm projection before falling back to the full one
NEWTON_MAX = {"exact": 4, "gauss-newton": 8}


@functools.lru_cache(maxsize=None)
def warm_functions(layout) -> dict:
    """{'newton', 'final', 'prox'} Functions of a DS layout (see the module docstring; SX or MX
    as the DS's, :func:`cdsm_casadi.symbolic.ds_graph.symbol_type`)."""
    M, Mp = layout.manifold, layout.projection_adapter
    npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
    sym = symbol_type(layout)          # SX, or MX with the matrix kernels as call nodes (SPD(n ≥ 4))
    xs, s = sym.sym("x", npt), sym.sym("s")
    p, w2, w3 = sym.sym("p", npt), sym.sym("w2", ntg), sym.sym("w3", ntg)
    k0, k1 = sym.sym("k0"), sym.sym("k1")
    Ps, dt = sym.sym("P", layout.size), sym.sym("dt")
    X = _shape(xs, M.point_shape)
    seg_in, seg_names = [xs, s, p, w2, w3, k0, k1], ["x", "s", "p", "w2", "w3", "k0", "k1"]

    gam, vel = segment_curve(M, p, w2, w3, k0, k1, s)
    if sym is ca.SX:
        _, dphi, ddphi = segment_derivatives(layout, X, p, w2, w3, k0, k1, s)
        newton = cse_function("cdsm_warm_newton", seg_in, [dphi, ddphi], seg_names, ["g", "h"])
    else:   # the full projection's kernel, shared in generated C
        newton = ca.Function("cdsm_warm_newton", seg_in, segment_newton(layout)(*seg_in)[1:], seg_names, ["g", "h"])

    f = ds_field(layout, X, layout.split(Ps), s, gam, vel)
    xn = M.exp(X, _shape(dt * f, M.tangent_shape))
    final = cse_function("cdsm_warm_final", seg_in + [Ps, dt], [xn], seg_names + ["P", "dt"], ["x_next"])

    parts = layout.split(Ps)
    G, nf = layout.grid_phases_count, layout.n_features
    gf = ca.reshape(parts["grid_feat"], nf, G)
    fx = Mp.proximity_features(X)
    prox = ca.vertcat(*[Mp.proximity_from_features(fx, gf[:, k]) for k in range(G)])
    prox = cse_function("cdsm_warm_prox", [xs, Ps], [prox], ["x", "P"], ["prox"])
    out = {"newton": newton, "final": final, "prox": prox}
    W = bound_window(layout)
    if W:       # the bounded check's kernels (see DRIVER_C's global_check)
        gw = sym.sym("GF", nf * W)
        gwm = ca.reshape(gw, nf, W)
        pw = ca.vertcat(*[Mp.proximity_from_features(fx, gwm[:, k]) for k in range(W)])
        out["proxwin"] = cse_function("cdsm_warm_proxwin", [xs, gw], [pw], ["x", "GF"], ["prox"])
        ys, pm, pf = sym.sym("y", npt), sym.sym("m"), sym.sym("pfar")
        r = Mp.proximity_metric(Mp.proximity_from_features(fx, Mp.proximity_features(_shape(ys, M.point_shape))))
        margin = Mp.proximity_metric(pf) - r - Mp.proximity_metric(pm)
        out["bound"] = cse_function("cdsm_warm_bound", [xs, ys, pm, pf], [margin],
                                     ["x", "xref", "m", "pfar"], ["margin"])
    return out


@functools.lru_cache(maxsize=None)
def phase_field(layout) -> ca.Function:
    """(x, s, p, w2, w3, k0, k1, P) → (f, d²): the DS's field at x for a given extended phase s
    of x's projection onto the segment (p, w2, w3, [k0, k1]) — the field :func:`warm_functions`'
    ``final`` steps along — and d²(x, γ(s)). For callers that project themselves (the warm
    multi-curve rollout, :mod:`cdsm_casadi.symbolic.multi_rollout`); SX or MX as the DS's."""
    M = layout.manifold
    npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
    sym = symbol_type(layout)
    xs, s = sym.sym("x", npt), sym.sym("s")
    p, w2, w3 = sym.sym("p", npt), sym.sym("w2", ntg), sym.sym("w3", ntg)
    k0, k1 = sym.sym("k0"), sym.sym("k1")
    Ps = sym.sym("P", layout.size)
    X = _shape(xs, M.point_shape)
    gam, vel = segment_curve(M, p, w2, w3, k0, k1, s)
    f = ds_field(layout, X, layout.split(Ps), s, gam, vel)
    d2 = ca.fmax(M.sq_dist(X, gam), 0)
    return cse_function("cdsm_phase_field", [xs, s, p, w2, w3, k0, k1, Ps], [ca.vec(f), d2],
                         ["x", "s", "p", "w2", "w3", "k0", "k1", "P"], ["f", "d2"])


#: names of :func:`warm_functions`' Functions, in the order the C driver declares them
def warm_names(layout) -> tuple:
    return ("newton", "final", "prox") + (("proxwin", "bound") if bound_window(layout) else ())


#: grid samples whose proximities the bounded check recomputes at every step (around the
#: warm phase); the others are bounded from the last full check (see DRIVER_C)
BOUND_WINDOW = 24
#: the bound must clear the bracket's metric value by this much (rounding of the metrics)
BOUND_SLACK = 1e-6


def bound_window(layout) -> int:
    """The bounded check's window (0: the projection manifold has no proximity metric, or the
    grid is too small for a window to pay: every check recomputes every sample)."""
    Mp = layout.projection_manifold
    G = layout.grid_phases_count
    if G < 2 * BOUND_WINDOW:
        return 0
    return BOUND_WINDOW if has_proximity_metric(Mp) else 0


def driver_constants(layout) -> dict:
    """Sizes and offsets into P that the C driver is specialised for."""
    M = layout.manifold
    npt, ntg, K = flat_size(M.point_shape), flat_size(M.tangent_shape), layout.n_ext_segments
    off_knots = K * (npt + 2 * ntg)
    mode, _ = layout.settings.resolved(layout.projection_manifold)
    G = layout.grid_phases_count
    return dict(NPT=npt, NTG=ntg, K=K, G=G, OFF_W2=K * npt,
                OFF_W3=K * (npt + ntg), OFF_KNOTS=off_knots, OFF_GS=off_knots + K + 1,
                OFF_GF=off_knots + K + 1 + G, NF=layout.n_features,
                BOUND=1 if bound_window(layout) else 0, W=bound_window(layout) or 1,
                SLACK=repr(BOUND_SLACK),
                NEWTON_TOL=repr(NEWTON_TOL[mode]), NEWTON_MAX=NEWTON_MAX[mode])


#: C source of the rollout loop. ``{D}``: prefix of the driver's own symbols; ``{F}``: prefix of
#: the CasADi functions it calls ({F}newton, {F}final, {F}prox; the full step is ``{COLD}``); sizes from
#: :func:`driver_constants`. All scratch memory comes from the caller's work arrays.
DRIVER_C = r"""
/* warm-started rollout loop (cdsm_casadi.symbolic.rollout) */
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
#define {D}W {W}
#define {D}BOUND {BOUND}
{BOUND_DECLS}#define {D}NB (({D}G + 7) / 8)
/* the driver's scratch after the functions' w: prox[G], gh[2], pre[NB], suf[NB], xref[NPT], pw[W] */
#define {D}SCRATCH ({D}G + 2 + 2 * {D}NB + {D}NPT + {D}W)

static void {D}grow(long long* a, long long b) {{ if (b > *a) *a = b; }}

/* w entries the CasADi functions need; the driver's scratch ({D}SCRATCH doubles) follows them */
static long long {D}fun_w(void) {{
  long long a, r, i, w, m = 0;
  {COLD}_work(&a, &r, &i, &w); {D}grow(&m, w);
  {F}newton_work(&a, &r, &i, &w); {D}grow(&m, w);
  {F}final_work(&a, &r, &i, &w); {D}grow(&m, w);
  {F}prox_work(&a, &r, &i, &w); {D}grow(&m, w);
{BOUND_GROW_W}  return m;
}}

/* sizes of the work arrays for {D}rollout (at least 9 arg and 2 res pointers) */
void {D}work_sizes(long long* n_arg, long long* n_res, long long* n_iw, long long* n_w) {{
  long long a = 9, r = 2, i = 0, w = 0, sa, sr, si, sw;
  {COLD}_work(&sa, &sr, &si, &sw); {D}grow(&a, sa); {D}grow(&r, sr); {D}grow(&i, si);
  {F}newton_work(&sa, &sr, &si, &sw); {D}grow(&a, sa); {D}grow(&r, sr); {D}grow(&i, si);
  {F}final_work(&sa, &sr, &si, &sw); {D}grow(&a, sa); {D}grow(&r, sr); {D}grow(&i, si);
  {F}prox_work(&sa, &sr, &si, &sw); {D}grow(&a, sa); {D}grow(&r, sr); {D}grow(&i, si);
{BOUND_GROW_ARI}  w = {D}fun_w() + {D}SCRATCH;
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
    int seg = {D}segment(knots, sc);
    arg[0] = x; arg[1] = &sc; {D}seg_args(arg, P, seg);
    res[0] = gh; res[1] = gh + 1;
    if ({F}newton(arg, res, iw, w, 0)) return 0;
    if (n_evals) ++*n_evals;
    /* at an end of the curve with the objective falling outwards, that end is a strict local
     * minimum on [smin, smax] whatever the curvature (past the goal it is often <= 0) */
    if (sc >= smax && gh[0] < 0.0) {{ *s = smax; return 1; }}
    if (sc <= smin && gh[0] > 0.0) {{ *s = smin; return 1; }}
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
    /* converged, on the segment whose model gave the step (one that crossed a knot came from
     * the other segment's model: one more step) */
    if (fabs(sn - sc) <= {NEWTON_TOL} && {D}segment(knots, sn) == seg) {{ *s = sn; return 1; }}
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
 * reductions instead of an arg-min.
 *
 * Bounded form (BOUND: the proximity has a metric d = metric(prox), increasing in prox, with a
 * triangle inequality): the last full check, at x_ref, left prox[] (the proximities to x_ref)
 * and pre[b] / suf[b], their smallest over the blocks of 8 samples <= b / >= b. At x, only the W
 * samples of a window around s are recomputed; every sample j outside it has d(x, g_j) >=
 * d(x_ref, g_j) - d(x, x_ref) >= metric(pfar) - d(x, x_ref), pfar the smallest far proximity to
 * x_ref (whole blocks from pre / suf, the partial blocks at the window's edges from prox), so when that clears
 * metric(m) by SLACK no far sample can be as close as the bracket and the answer is the full
 * check's. Otherwise (or with no x_ref yet) the full check runs and x_ref becomes x. A window
 * sample closer than the bracket is a failure either way. *n_full counts the full checks. With
 * mu (may be NULL; BOUND only, else left as it is), a passed check also returns by how much (metric) every
 * sample outside the bracket is farther than the bracket's nearest, bounded from below: while x
 * moves by less than mu / 2 and s stays in its grid cell the check's answer cannot change.
 * fresh: prox[] (scratch[0..G)) holds x's proximities to every grid sample already (a caller
 * that has just computed them to restart from the nearest sample): the full check without
 * recomputing them. */
static int {D}in_bracket(const double* gs, double s, const double* prox, int off, int n, int a,
                         double* m, int* i0, int* i1) {{
  int i;
  *i0 = *i1 = -1;
  for (i = a > 0 ? a - 1 : 0; i <= a + 2 && i < {D}G; ++i) {{
    if (gs[i > 0 ? i - 1 : 0] <= s && s <= gs[i < {D}G - 1 ? i + 1 : {D}G - 1]) {{
      if (i < off || i >= off + n) return 0;     /* not in the window: cannot decide here */
      if (*i0 < 0 || prox[i - off] <= *m) *m = prox[i - off];
      if (*i0 < 0) *i0 = i;
      *i1 = i;
    }}
  }}
  return *i0 >= 0;
}}

/* a with gs[a] <= s <= gs[a + 1] (0 <= a <= G - 2), walking from *hint (the last step's a): the
 * phase moves by about a grid spacing per step at most, so this is a step or two, not a search */
static int {D}grid_cell(const double* gs, double s, int* hint) {{
  int a = *hint;
  if (a < 0 || a > {D}G - 2) a = 0;
  while (a > 0 && gs[a] > s) --a;
  while (a < {D}G - 2 && gs[a + 1] <= s) ++a;
  return *hint = a;
}}

#if {D}BOUND
/* smallest of prox[j] over j < w0 and j >= w1 (HUGE_VAL if none): whole blocks of 8 from the
 * block prefix / suffix minima, the partial blocks by a scan */
static double {D}far_min(const double* prox, const double* pre, const double* suf, int w0, int w1) {{
  double m = HUGE_VAL, v;
  int b0 = w0 / 8, b1 = (w1 + 7) / 8, e1 = 8 * b1 < {D}G ? 8 * b1 : {D}G;
  if (b0 > 0) m = pre[b0 - 1];
  v = {D}min_of(prox + 8 * b0, w0 - 8 * b0); if (v < m) m = v;
  if (w1 < {D}G) {{
    v = {D}min_of(prox + w1, e1 - w1); if (v < m) m = v;
    if (b1 < {D}NB && suf[b1] < m) m = suf[b1];
  }}
  return m;
}}

/* metric(pout) - metric(m): how much nearer than every sample outside the bracket x is to the
 * bracket's nearest (the bound kernel with x_ref = x; HUGE_VAL without such a sample) */
static double {D}metric_gap(const double* x, double m, double pout, const double** arg, double** res, long long* iw,
                            double* w) {{
  double g;
  if (pout == HUGE_VAL) return HUGE_VAL;
  arg[0] = x; arg[1] = x; arg[2] = &m; arg[3] = &pout; res[0] = &g;
  if ({F}bound(arg, res, iw, w, 0)) return 0.0;
  return g == g ? g : 0.0;
}}
#endif

static inline int {D}global_check_core(const double* x, const double* P, double s, double* scratch,
                                       int* have_ref, int* cell, long long* n_full, double* mu, int fresh,
                                       const double** arg, double** res, long long* iw, double* w) {{
  const double* gs = P + {OFF_GS};
  double* prox = scratch;
  double m = 0.0, below, above;
  int a = {D}grid_cell(gs, s, cell), i, i0, i1, ok;
#if {D}BOUND
  double* pre = scratch + {D}G + 2;
  double* suf = pre + {D}NB;
  double* xref = suf + {D}NB;
  double* pw = xref + {D}NPT;
  if (*have_ref && !fresh) {{
    int w0 = a - {D}W / 2 + 1;
    double pfar, margin;
    if (w0 > {D}G - {D}W) w0 = {D}G - {D}W;
    if (w0 < 0) w0 = 0;
    arg[0] = x; arg[1] = P + {OFF_GF} + (long long)w0 * {NF}; res[0] = pw;
    if ({F}proxwin(arg, res, iw, w, 0)) return 0;
    if ({D}in_bracket(gs, s, pw, w0, {D}W, a, &m, &i0, &i1)) {{
      below = {D}min_of(pw, i0 - w0);
      above = {D}min_of(pw + (i1 - w0) + 1, w0 + {D}W - i1 - 1);
      if (below < m || above <= m) return 0;
      pfar = {D}far_min(prox, pre, suf, w0, w0 + {D}W);
      margin = HUGE_VAL;                         /* the window is the whole grid */
      if (pfar != HUGE_VAL) {{
        arg[0] = x; arg[1] = xref; arg[2] = &m; arg[3] = &pfar; res[0] = &margin;
        if ({F}bound(arg, res, iw, w, 0)) return 0;
      }}
      if (margin > {SLACK}) {{                   /* NaN: not proven, the full check runs */
        if (mu) {{ *mu = {D}metric_gap(x, m, below < above ? below : above, arg, res, iw, w);
                  if (margin < *mu) *mu = margin; }}
        return 1;
      }}
    }}
  }}
#endif
  if (n_full) ++*n_full;
  if (!fresh) {{                                 /* fresh: prox[] holds x's proximities already */
    arg[0] = x; arg[1] = P; res[0] = prox;
    if ({F}prox(arg, res, iw, w, 0)) return 0;
  }}
  ok = {D}in_bracket(gs, s, prox, 0, {D}G, a, &m, &i0, &i1);
  if (ok) {{
    below = {D}min_of(prox, i0);
    above = {D}min_of(prox + i1 + 1, {D}G - i1 - 1);
    ok = !(below < m) && !(above <= m);
#if {D}BOUND
    if (ok && mu) *mu = {D}metric_gap(x, m, below < above ? below : above, arg, res, iw, w);
#endif
  }}
#if {D}BOUND
  for (i = 0; i < {D}NB; ++i) {{
    int n8 = {D}G - 8 * i < 8 ? {D}G - 8 * i : 8;
    pre[i] = suf[i] = {D}min_of(prox + 8 * i, n8);
  }}
  for (i = 1; i < {D}NB; ++i) if (pre[i - 1] < pre[i]) pre[i] = pre[i - 1];
  for (i = {D}NB - 2; i >= 0; --i) if (suf[i + 1] < suf[i]) suf[i] = suf[i + 1];
  memcpy(xref, x, sizeof(double) * {D}NPT);
  *have_ref = 1;
#else
  (void)have_ref;
#endif
  return ok;
}}

/* the check (fresh = 0; the single-curve loop's) and its fresh form (prox[] already x's): two
 * specialised copies of the core, so neither pays for the other's branch */
static int {D}global_check(const double* x, const double* P, double s, double* scratch, int* have_ref,
                           int* cell, long long* n_full, double* mu, const double** arg, double** res, long long* iw,
                           double* w) {{
  return {D}global_check_core(x, P, s, scratch, have_ref, cell, n_full, mu, 0, arg, res, iw, w);
}}

static inline int {D}global_check_fresh(const double* x, const double* P, double s, double* scratch, int* have_ref,
                                        int* cell, long long* n_full, double* mu, const double** arg, double** res,
                                        long long* iw, double* w) {{
  return {D}global_check_core(x, P, s, scratch, have_ref, cell, n_full, mu, 1, arg, res, iw, w);
}}

/* n steps from x0 into X ((n + 1) * NPT, X[0] = x0); sigma (n doubles, may be NULL) receives the
 * extended phase used at each step. check_every: < 0 full projection at every step; 0 warm
 * starts never checked (diagnostics); k >= 1 global check every k-th warm step.
 * stats (may be NULL, 5 counters, accumulated): full projections, warm steps, Newton
 * evaluations, warm attempts rejected, global checks that recomputed every grid sample.
 * Returns 0 on success. */
int {D}rollout(const double* x0, const double* P, double dt, int n, int check_every, double* X,
               double* sigma, long long* stats, const double** arg, double** res, long long* iw, double* w) {{
  double* scratch = w + {D}fun_w();
  double* gh = scratch + {D}G;
  const double* gs = P + {OFF_GS};
  double win = gs[1] - gs[0], h = gs[{G} - 1] - gs[{G} - 2];
  double hist[3] = {{0.0, 0.0, 0.0}}, s = 0.0;
  int k, nh = 0, ok, have_ref = 0, cell = 0;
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
        ok = {D}global_check(xk, P, s, scratch, &have_ref, &cell, stats ? stats + 4 : 0, 0, arg, res,
                               iw, w);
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


#: C source of a threaded batch over a loop's ``{D}rollout_batch(B, X0, <params>, X, stats, arg, res,
#: iw, w)`` (POSIX threads; only the in-process libraries have it, a generated evaluator stays
#: free of threads); filled in by :func:`batch_threads_source`
THREADS_C = r"""
/* B starts over T threads (this one and T - 1 POSIX threads), start b to thread b * T / B; thread
 * t uses the work arrays args[t], ress[t], iws[t], ws[t]. Counters are summed into stats ({NST}). */
#include <pthread.h>

typedef struct {{
  int B, rc; const double* X0; {FIELDS} double* X; long long st[{NST}];
  const double** arg; double** res; long long* iw; double* w;
}} {D}part;

static void* {D}run_part(void* q) {{
  {D}part* t = ({D}part*)q;
  t->rc = {D}rollout_batch(t->B, t->X0, {CALL}, t->X, t->st, t->arg, t->res, t->iw, t->w);
  return 0;
}}

int {D}rollout_batch_threads(int T, int B, const double* X0, {PARAMS}, double* X, long long* stats,
                             const double*** args, double*** ress, long long** iws, double** ws) {{
  {D}part parts[64];
  pthread_t tid[64];
  int started[64], t, i, rc = 0;
  if (T > B) T = B;
  if (T > 64) T = 64;
  if (T < 1) T = 1;
  for (t = 0; t < T; ++t) {{
    int a = (int)((long long)B * t / T), b = (int)((long long)B * (t + 1) / T);
    {D}part* q = parts + t;
    q->B = b - a; q->rc = 0; {COPY}
    q->X0 = X0 + (long long)a * {NPT}; q->X = X + (long long)a * (n + 1) * {NPT};
    for (i = 0; i < {NST}; ++i) q->st[i] = 0;
    q->arg = args[t]; q->res = ress[t]; q->iw = iws[t]; q->w = ws[t];
    started[t] = t > 0 && pthread_create(tid + t, 0, {D}run_part, q) == 0;
  }}
  {D}run_part(parts);
  for (t = 1; t < T; ++t) {{
    if (started[t]) pthread_join(tid[t], 0);
    else {D}run_part(parts + t);             /* no thread to be had: run it here */
  }}
  for (t = 0; t < T; ++t) {{
    if (parts[t].rc) rc = parts[t].rc;
    if (stats) for (i = 0; i < {NST}; ++i) stats[i] += parts[t].st[i];
  }}
  return rc;
}}
"""


def batch_threads_source(prefix: str, npt: int, params, n_counters: int) -> str:
    """:data:`THREADS_C` for a loop ``<prefix>rollout_batch(B, X0, <params>, X, stats, …)``:
    ``params`` the (C type, name) pairs between X0 and X, in order (one of them ``int n``, the
    steps), ``n_counters`` the length of its stats."""
    if ("int", "n") not in params:
        raise ValueError("batch_threads_source: the loop's parameters must include (int, n)")
    return THREADS_C.format(D=prefix, NPT=int(npt), NST=int(n_counters),
                            FIELDS=" ".join(f"{t} {n};" for t, n in params),
                            CALL=", ".join(f"t->{n}" for _, n in params),
                            PARAMS=", ".join(f"{t} {n}" for t, n in params),
                            COPY=" ".join(f"q->{n} = {n};" for _, n in params))


def threads_source(layout, driver_prefix: str) -> str:
    """The threaded batch over :data:`DRIVER_C`'s loop for a layout (after :func:`driver_source`
    with the same prefix): ``rollout_batch_threads(T, B, X0, P, dt, n, check_every, X, stats,
    args, ress, iws, ws)``."""
    return batch_threads_source(driver_prefix, driver_constants(layout)["NPT"],
                                [("const double*", "P"), ("double", "dt"), ("int", "n"), ("int", "check_every")], 5)


def driver_source(layout, driver_prefix: str, function_prefix: str, cold_name: str | None = None) -> str:
    """The C rollout loop for a layout, with its symbols prefixed; ``cold_name``: the full step
    function (x, P, dt) → (x_next, σ) (default ``function_prefix + "cold"``)."""
    F = function_prefix
    bound = warm_names(layout)[3:]
    decls = "".join(f"int {F}{b}(const double** arg, double** res, long long* iw, double* w, int mem);\n"
                    f"int {F}{b}_work(long long* a, long long* r, long long* i, long long* w);\n" for b in bound)
    grow_w = "".join(f"  {F}{b}_work(&a, &r, &i, &w); {driver_prefix}grow(&m, w);\n" for b in bound)
    grow_ari = "".join(f"  {F}{b}_work(&sa, &sr, &si, &sw); {driver_prefix}grow(&a, sa); {driver_prefix}grow(&r, sr); "
                       f"{driver_prefix}grow(&i, si);\n" for b in bound)
    return DRIVER_C.format(D=driver_prefix, F=F, COLD=cold_name or F + "cold", BOUND_DECLS=decls,
                           BOUND_GROW_W=grow_w, BOUND_GROW_ARI=grow_ari, **driver_constants(layout))
