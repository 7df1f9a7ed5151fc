"""Warm-started rollouts of the multi-curve field: every slot's projection starts from its last phase.

A step of :class:`~cdsm_casadi.extensions.multi.MultiCurveDS`'s rollout is, in C:

1. for each slot j (a curve or a far curve) that is not left out (3.), its projection: the warm
   projection of the single-curve rollout (:mod:`cdsm_casadi.symbolic.rollout`, its C loop's own routines:
   predict σ_j from the last phases, Newton on the segment containing it within ``WARM_WINDOW``
   grid spacings, the global check against the slot's grid), with slot j's own phase history and
   check state. The check is skipped while the last passed check's certificate holds (σ_j in the
   same grid cell and x within half its margin of where it ran: no grid sample's distance can
   have changed the answer). Where the warm projection fails, the full projection's own way at
   warm cost (the nearest grid sample, ties to the largest phase, Newton in its bracket, the full
   check); the full ("cold") projection only where that fails too;
2. slot j's field and d_j² at its phase (:func:`cdsm_casadi.symbolic.rollout.phase_field`), and its score
   U_j = log(a_j + c_j d_j²) + λ (1 − σ_j)²;
3. *skipping* (``prune`` > 0: where the manifold's distance is a metric, :func:`prunable`), of
   slots whose weight is proven to be exactly 0 by the rule
   (:func:`cdsm_casadi.symbolic.multi_graph.rule_weights`): within r_in of the goal (the goal
   distance is computed at every step: ``goal_dist``) every slot but the goal slot; elsewhere a
   slot whose score exceeds the best by at least cut = min(T, −log(prune)/β) (T the rule's cutoff: weight 0; the second:
   weight below ``prune`` times the heaviest, for rules without a cutoff), from the next step
   on, while that stays proven from below: d_j ≥ max(d_ref − moved, L_ij[cell(σ_i)] − d_i),
   the first because its distance can have shrunk by at most the length of the path since it
   was left out, the second from the best slot i's point γ_i(σ_i) and the pair bounds of
   :func:`~cdsm_casadi.symbolic.multi_graph.pruning_bounds` (C's rows after the rule's; both
   triangle inequalities). Where neither excludes it any more, its grid first: d_j ≥
   min_k d(x, g_k) − ρ_j over its grid samples g_k (their distances in plain C: a dot product
   each on S², no projection; ρ_j its grid radius, every point of γ_j within ρ_j of a sample,
   from ``pruning_bounds``; S² and ℝⁿ), which when it excludes the slot becomes its new d_ref
   (``grid_proofs``). Otherwise it is back in (projected from its last phase, or restarted; a
   restart's full check reuses the proximities it restarted from); in the goal region's shell
   the goal slot is always in. With the defaults the cutoff decides (T < −log(1e-9)/β): a
   rollout is the one with every slot at every step up to the projections' Newton tolerance
   (their histories differ);
4. the weights (:func:`~cdsm_casadi.symbolic.multi_graph.rule_weights`' formulas, written out in
   C on the evaluated slots), f = Σ w_j f_j, and one generated function ``mstep`` (x, f, dt) →
   (x_next, step length): the step exp_x(dt f) and its length.

The field is the one-graph field of :mod:`cdsm_casadi.execution.multi_codegen` up to the projections'
Newton tolerance (the single-curve warm rollout's: the same basins, phases within
``rollout.NEWTON_TOL``). Curves of one layout share their routines and
kernels in C.

:func:`sources` returns the CasADi Functions and the C loop for a library with a prefix; the
in-process library (:func:`cdsm_casadi.execution.multi_runtime.compiled_functions`) and the generated evaluator
(:func:`cdsm_casadi.execution.multi_codegen.generate`) both compile it.
:class:`cdsm_casadi.evaluators.multi_evaluator.MultiDriver` calls the loop through ctypes with one set of
work arrays per calling thread.

Layer 3 (symbolic DS) for several curves, on :mod:`cdsm_casadi.symbolic.rollout`'s public factories.
"""
from __future__ import annotations

import numpy as np
import casadi as ca

from ..core._layout import MULTI_ROLLOUT_COUNTERS, RETURN_CODES
from ..geometry.manifolds import SO3, SPD, Euclidean, Sphere
from .ds_graph import renamed
from .multi_graph import COEFFICIENT_ROWS, goal_distance_function
from .rollout import (batch_threads_source, driver_constants, driver_source, phase_field, warm_functions,
                      warm_names)

#: counters of a rollout (stats), accumulated over curves and steps
COUNTERS = MULTI_ROLLOUT_COUNTERS
#: the warm Newton's window, in grid spacings around the predicted phase (the global check at
#: every step decides whether the phase it finds is the full projection's)
WARM_WINDOW = 4.0
#: default pruning threshold of rollouts: a slot proven to weigh less than this times the
#: heaviest slot is left out of the step (0: every slot at every step)
PRUNE = 1e-9


def prunable(manifold) -> bool:
    """Whether the manifold's distance is a metric (triangle inequality), which the pruning bound
    needs: ℝⁿ, S², SO(3) and SPD as defined here (a subclass that redefines ``sq_dist`` or ``exp``
    is not trusted); not SE(3), whose screw distance has none."""
    for cls in (Euclidean, Sphere, SO3, SPD):
        if isinstance(manifold, cls):
            return type(manifold).sq_dist is cls.sq_dist and type(manifold).exp is cls.exp
    return False


def _cold_function(manifold, kernel, size, name):
    """(x, P, dt) → (x_next, σ): curve's full projection and its single-curve step (the loop's
    fallback; only σ is used), from the public kernel ``CurveDS.function()``."""
    M = manifold
    npt = int(np.prod(M.point_shape))
    sym = ca.SX if kernel.is_a("SXFunction") else ca.MX
    x, P, dt = sym.sym("x", npt), sym.sym("P", size), sym.sym("dt")
    f, _, sigma, _ = kernel.call([x, P])
    X = x if len(M.point_shape) == 1 else x.reshape(tuple(M.point_shape))
    v = dt * f if len(M.tangent_shape) == 1 else (dt * f).reshape(tuple(M.tangent_shape))
    return ca.Function(name, [x, P, dt], [ca.vec(M.exp(X, v)), sigma], ["x", "P", "dt"], ["x_next", "sigma"])


def _step_function(manifold, name):
    """(x, v, dt) → (x_next, step): exp_x(dt v) and its length d(x, x_next) (what the pruning bound
    of the loop adds up); the loop computes the weights and v = f = Σ w_j f_j itself."""
    M = manifold
    npt, ntg = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape))
    x, f, dt = ca.SX.sym("x", npt), ca.SX.sym("f", ntg), ca.SX.sym("dt")
    X = x if len(M.point_shape) == 1 else x.reshape(tuple(M.point_shape))
    v = dt * f if len(M.tangent_shape) == 1 else (dt * f).reshape(tuple(M.tangent_shape))
    xn = M.exp(X, v)
    step = ca.sqrt(ca.fmax(M.sq_dist(X, xn), 0))
    return ca.Function(name, [x, f, dt], [ca.vec(xn), step], ["x", "f", "dt"], ["x_next", "step"])


_LOOP_C = r"""
/* warm-started multi-curve rollout loop (cdsm_casadi.symbolic.multi_rollout) */
int {M}mstep(const double** arg, double** res, long long* iw, double* w, int mem);
int {M}mstep_work(long long* a, long long* r, long long* i, long long* w);
int {M}goal_dist(const double** arg, double** res, long long* iw, double* w, int mem);
int {M}goal_dist_work(long long* a, long long* r, long long* i, long long* w);

#define {M}NC {NC}
#define {M}NPT {NPT}
#define {M}NTG {NTG}
#define {M}NCO {NCO}
/* scratch after the functions' w: per slot its check state, then x_tmp[NPT] */
#define {M}SCRATCH ({SCRATCH_SUM} + {M}NPT)

static long long {M}fun_w(void) {{
  long long a, r, i, w, m = 0;
{FUN_W}  {M}mstep_work(&a, &r, &i, &w); if (w > m) m = w;
  {M}goal_dist_work(&a, &r, &i, &w); if (w > m) m = w;
  return m;
}}

/* sizes of the work arrays for {M}rollout_batch */
void {M}work_sizes(long long* n_arg, long long* n_res, long long* n_iw, long long* n_w) {{
  long long a = 9, r = 2, i = 0, w, sa, sr, si, sw;
{WORK}  {M}mstep_work(&sa, &sr, &si, &sw); if (sa > a) a = sa; if (sr > r) r = sr; if (si > i) i = si;
  {M}goal_dist_work(&sa, &sr, &si, &sw); if (sa > a) a = sa; if (sr > r) r = sr; if (si > i) i = si;
  w = {M}fun_w() + {M}SCRATCH;
  *n_arg = a; *n_res = r; *n_iw = i; *n_w = w;
}}

/* a slot's projection history and check state; active: evaluated at this step, else left out
 * while its weight is proven to be 0 (bound: dref, its distance when it was left out, and moved,
 * the length of the path since, are valid; without: left out in the goal region, where only the
 * goal slot weighs); last: the step it was last evaluated at */
typedef struct {{ double hist[3], dref, moved, cert, xc[{M}NPT]; int nh, have_ref, cell, active, bound, cert_cell, last; }} {M}state;
typedef int (*{M}evalfn)(const double*, const double*, double*, {M}state*, double*, double*, double, double*,
                         double*, long long*, const double**, double**, long long*, double*);

{PROJ}
static const {M}evalfn {M}evals[{M}NC] = {{{EVALS}}};
typedef void (*{M}glbfn)(const double*, const double*, double*);
static const {M}glbfn {M}glbs[{M}NC] = {{{GLBS}}};
/* per slot: its grid phases' count and offset in P; GW: the length of a block of C's pruning
 * bounds (multi_graph.pruning_bounds: column i, rows 3 + j GW + cell: slot j from slot i's cell) */
static const int {M}GJ[{M}NC] = {{{GJ}}};
static const long long {M}GSOFF[{M}NC] = {{{GSOFF}}};
#define {M}GW {GW}

/* the cell a (0 <= a <= G - 2) of grid phases gs with gs[a] <= s < gs[a + 1] (clamped) */
static int {M}cell_of(const double* gs, int G, double s) {{
  int lo = 0, hi = G - 2, mid;
  if (s <= gs[0]) return 0;
  if (s >= gs[G - 2]) return G - 2;
  while (lo < hi) {{ mid = (lo + hi + 1) / 2; if (gs[mid] <= s) lo = mid; else hi = mid - 1; }}
  return lo;
}}

/* slot j at step k: its projection (history restarted from the last phase where it was not
 * evaluated at the step before), field, d^2 and score */
static int {M}eval_slot(int j, int k, const double* xk, const double* P, const double* A, double lam, double dt,
                        double* S, double* F, double* D2, double* U, {M}state* st, double* scratch, double* xtmp,
                        long long* stats, const double** arg, double** res, long long* iw, double* w) {{
  if (st[j].last != k - 1 && st[j].nh > 1) st[j].nh = 1;     /* stale history: the last phase only */
  st[j].last = k;
  if ({M}evals[j](xk, P, S + j, st + j, scratch, xtmp, dt, F + {M}NTG * j, D2 + j, stats, arg, res, iw, w))
    return 1;
  U[j] = log(A[{M}NCO * j] + A[{M}NCO * j + 1] * D2[j]) + lam * (1.0 - S[j]) * (1.0 - S[j]);
  return 0;
}}

/* one start: n steps from x0 into X ((n + 1) * NPT); stats (COUNTERS, may be NULL) accumulated.
 * Left out of a step (prune > 0; their weights are exactly 0, so the step is the one with every
 * slot evaluated, up to the projections' Newton tolerance):
 *  - in the goal region's inner ball (d(x, goal) <= r_in: H[6]) every slot but the goal slot's
 *    (C's third row);
 *  - elsewhere a slot whose score U_j = log(a_j + c_j d_j^2) + lambda (1 - s_j)^2 exceeds the best
 *    slot's by at least cut = min(T, -log(prune) / beta) (T = 1 / H[5], the rule's cutoff: weight
 *    exactly 0; the second: weight below prune times the best one's), from the next step on, while
 *    that stays proven from below: its distance can have shrunk by at most the length of the path
 *    since (triangle inequality), U_j >= log(a_j + c_j (dref - moved)^2), or by the best slot's
 *    pair bounds, or else by its grid (d_j >= min_k d(x, g_k) - rho_j: the new dref); in the
 *    goal region's shell (r_in < d(x, goal) < r_out) the goal slot is always evaluated.
 * check: NULL, or a point check (0: on the manifold) of every new state: a non-finite one stops the
 * loop with {OUTPUT_NONFINITE}, one the check refuses with {STEP_OFF_MANIFOLD} (before it is used);
 * a failed function returns {EVAL_FAILED}. done (may be NULL): the steps completed, X[0..done] */
static int {M}rollout_run(const double* x0, const double* P, const double* H, const double* A, double dt, int n,
                         double prune, double* X, long long* stats, int (*check)(const double*), int* done,
                         const double** arg, double** res, long long* iw, double* w) {{
  double* scratch = w + {M}fun_w();
  double* xtmp = scratch + {SCRATCH_SUM};
  double S[{M}NC], F[{M}NC * {M}NTG], D2[{M}NC], U[{M}NC], ACT[{M}NC], Wt[{M}NC], fv[{M}NTG], step, ubest, r, dg;
  double thr, sw, sg, b, u, v, e, fw, tj;
  double beta = H[0], lam = H[1], r_in = H[6], r_out = H[6] >= 0.0 ? H[6] + 1.0 / H[7] : -1.0;
  double cut = HUGE_VAL, dbest = 0.0, r2, rho, g;
  const double* lb = 0;
  int skip = prune > 0.0, inball, inshell, goal_j, ibest;
  {M}state st[{M}NC];
  int k, j, i;
  if (skip && H[5] > 0.0) cut = 1.0 / H[5];
  if (skip && beta > 0.0 && -log(prune) / beta < cut) cut = -log(prune) / beta;
  for (j = 0; j < {M}NC; ++j) {{
    st[j].nh = 0; st[j].have_ref = 0; st[j].cell = 0; st[j].active = 1; st[j].bound = 0; st[j].dref = 0.0;
    st[j].moved = 0.0; st[j].cert = -1.0; st[j].cert_cell = -1; st[j].last = -2;
  }}
  memcpy(X, x0, sizeof(double) * {M}NPT);
  if (done) *done = 0;
  for (k = 0; k < n; ++k) {{
    const double* xk = X + (long long)k * {M}NPT;
    arg[0] = xk; arg[1] = H; res[0] = &dg;
    if ({M}goal_dist(arg, res, iw, w, 0)) return {EVAL_FAILED};
    inball = skip && r_in >= 0.0 && dg <= r_in;
    inshell = skip && r_in >= 0.0 && dg < r_out;
    ubest = HUGE_VAL; ibest = -1;
    for (j = 0; j < {M}NC; ++j) {{
      goal_j = A[{M}NCO * j + 2] > 0.0;
      ACT[j] = 0.0;
      if (inball && !goal_j) {{ st[j].active = 0; st[j].bound = 0; continue; }}
      if (!st[j].active && st[j].bound && !(inshell && goal_j)) continue;
      st[j].active = 1;
      if ({M}eval_slot(j, k, xk, P, A, lam, dt, S, F, D2, U, st, scratch, xtmp, stats, arg, res, iw, w))
        return {EVAL_FAILED};
      ACT[j] = 1.0;
      if (U[j] < ubest) {{ ubest = U[j]; ibest = j; }}
    }}
    lb = 0;
    if (ibest >= 0 && {M}GW > 0) {{   /* the best slot's point gamma_i(s_i) bounds the others' distances */
      lb = A + (long long){M}NCO * ibest + 3 + {M}cell_of(P + {M}GSOFF[ibest], {M}GJ[ibest], S[ibest]);
      dbest = sqrt(D2[ibest]);
    }}
    thr = -1.0;                                   /* exp(ubest + cut), once per value of ubest */
    if (!inball) for (j = 0; j < {M}NC; ++j) {{   /* left-out slots: back in where no longer proven 0 */
      if (st[j].active) continue;
      r = st[j].dref - st[j].moved;
      if (lb) {{ r2 = lb[(long long)j * {M}GW] - dbest; if (r2 > r) r = r2; }}
      if (r < 0.0) r = 0.0;
      if (thr < 0.0) thr = exp(ubest + cut);      /* log(a + c r^2) - ubest >= cut, without the log */
      if (A[{M}NCO * j] + A[{M}NCO * j + 1] * r * r >= thr) continue;
      rho = {M}GW > 0 ? A[(long long){M}NCO * j + 3 + (long long)j * {M}GW] : 0.0;
      if (rho > 0.0) {{                           /* the grid proof: d_j >= min_k d(x, g_k) - rho_j */
        {M}glbs[j](xk, P, &g);
        g -= rho + 1e-12;                         /* 1e-12: acos rounding at d >= rho; NaN: not proven */
        if (g > 0.0 && A[{M}NCO * j] + A[{M}NCO * j + 1] * g * g >= thr) {{
          st[j].dref = g; st[j].moved = 0.0;      /* a new reference: still left out */
          if (stats) ++stats[9];
          continue;
        }}
      }}
      st[j].active = 1;
      if (stats) ++stats[7];
      if ({M}eval_slot(j, k, xk, P, A, lam, dt, S, F, D2, U, st, scratch, xtmp, stats, arg, res, iw, w))
        return {EVAL_FAILED};
      ACT[j] = 1.0;
      if (U[j] < ubest) {{ ubest = U[j]; thr = -1.0; }}
    }}
    for (j = 0; j < {M}NC; ++j) {{
      if (ACT[j] == 0.0) {{                       /* weight exactly 0: any finite values */
        U[j] = 0.0;
        for (i = 0; i < {M}NTG; ++i) F[{M}NTG * j + i] = 0.0;
        if (stats) ++stats[6];
      }} else if (!inball && U[j] - ubest >= cut) {{   /* in this step (weight 0), left out from the next */
        if (stats) ++stats[8];
        st[j].active = 0; st[j].bound = 1; st[j].dref = sqrt(D2[j]); st[j].moved = 0.0;
      }}
    }}
    /* the rule (multi_graph.rule_weights, the same formulas) on the evaluated slots, f = sum w_j f_j */
    sw = 0.0; sg = 0.0;
    for (j = 0; j < {M}NC; ++j) {{
      Wt[j] = 0.0;
      sg += A[{M}NCO * j + 2];
      if (ACT[j] == 0.0) continue;
      tj = U[j] - ubest;
      u = tj * H[5]; if (u > 1.0) u = 1.0;
      v = 1.0 - u;
      e = v * v * v * (1.0 + 3.0 * u);
      if (e > 0.0) e *= exp(-beta * tj);
      Wt[j] = e; sw += e;
    }}
    u = (dg - H[6]) * H[7]; if (u < 0.0) u = 0.0; if (u > 1.0) u = 1.0;
    v = 1.0 - u;
    b = v * v * v * (1.0 + 3.0 * u);
    for (i = 0; i < {M}NTG; ++i) fv[i] = 0.0;
    for (j = 0; j < {M}NC; ++j) {{
      fw = (1.0 - b) * (Wt[j] / sw) + b * (A[{M}NCO * j + 2] / sg);
      if (fw != 0.0) for (i = 0; i < {M}NTG; ++i) fv[i] += fw * F[{M}NTG * j + i];
    }}
    arg[0] = xk; arg[1] = fv; arg[2] = &dt; res[0] = X + (long long)(k + 1) * {M}NPT; res[1] = &step;
    if ({M}mstep(arg, res, iw, w, 0)) return {EVAL_FAILED};
    if (check) {{
      const double* xn = X + (long long)(k + 1) * {M}NPT;
      for (i = 0; i < {M}NPT; ++i) if (!isfinite(xn[i])) return {OUTPUT_NONFINITE};
      if (check(xn)) return {STEP_OFF_MANIFOLD};
    }}
    if (done) *done = k + 1;
    for (j = 0; j < {M}NC; ++j) if (!st[j].active && st[j].bound) st[j].moved += step;
  }}
  return 0;
}}

static int {M}rollout_one(const double* x0, const double* P, const double* H, const double* A, double dt, int n,
                         double prune, double* X, long long* stats, const double** arg, double** res, long long* iw,
                         double* w) {{
  return {M}rollout_run(x0, P, H, A, dt, n, prune, X, stats, 0, 0, arg, res, iw, w);
}}

/* one start with every new state checked (rollout_run with check; arguments not checked here) */
int {M}rollout_checked_loop(const double* x0, const double* P, const double* H, const double* A, double dt, int n,
                            double prune, double* X, long long* stats, int (*check)(const double*), int* done,
                            const double** arg, double** res, long long* iw, double* w) {{
  return {M}rollout_run(x0, P, H, A, dt, n, prune, X, stats, check, done, arg, res, iw, w);
}}

/* B starts (X0: B * NPT) into X (B * (n + 1) * NPT), one after the other */
int {M}rollout_batch(int B, const double* X0, const double* P, const double* H, const double* A, double dt,
                     int n, double prune, double* X, long long* stats, const double** arg, double** res,
                     long long* iw, double* w) {{
  int b;
  for (b = 0; b < B; ++b)
    if ({M}rollout_one(X0 + (long long)b * {M}NPT, P, H, A, dt, n, prune, X + (long long)b * (n + 1) * {M}NPT,
                       stats, arg, res, iw, w)) return 1;
  return 0;
}}
"""

_PROJ_C = r"""
/* slot {j}: the global check of a warm phase s (rollout.DRIVER_C's), skipped while the last passed
 * check's certificate holds: s in the same grid cell, strictly inside, and x nearer than mu / 2
 * (less the slack) to the point xc where that check ran, in the proximity's metric (the bound
 * kernel with pfar = m is -d(x, xc)): every sample's distance has moved by less than mu / 2. */
static int {M}check{j}(const double* x, const double* P, double s, {M}state* st, double* scratch, int fresh,
                       long long* stats, const double** arg, double** res, long long* iw, double* w) {{
  const double* gs = P + {OFF_GS};
  double mu = 0.0, zero = 0.0, nd;
  int a = {D}grid_cell(gs, s, &st->cell), ok;
  int inside = gs[a] < s && s < gs[a + 1];
#if {BOUND}
  if (!fresh && inside && st->cert > 0.0 && a == st->cert_cell) {{
    arg[0] = x; arg[1] = st->xc; arg[2] = &zero; arg[3] = &zero; res[0] = &nd;
    if (!{F}bound(arg, res, iw, w, 0) && -nd < st->cert) return 1;   /* NaN: not proven */
  }}
#endif
  ok = fresh ? {D}global_check_fresh(x, P, s, scratch, &st->have_ref, &st->cell, stats ? stats + 4 : 0, &mu, arg,
                                      res, iw, w)
             : {D}global_check(x, P, s, scratch, &st->have_ref, &st->cell, stats ? stats + 4 : 0, &mu, arg, res, iw, w);
  st->cert = -1.0;
  if (ok && inside && mu > 0.0) {{
    st->cert = 0.5 * mu - {SLACK}; st->cert_cell = a; memcpy(st->xc, x, sizeof(double) * {NPT});
  }}
  (void)zero; (void)nd;
  return ok;
}}

/* curve {j} (layout {l}): its warm projection, or the full one; then its segment's pointers */
static int {M}proj{j}(const double* x, const double* P0, double* s, {M}state* st, double* scratch,
                      double* xtmp, double dt, const double** seg, long long* stats,
                      const double** arg, double** res, long long* iw, double* w) {{
  const double* P = P0 + {POFF};
  const double* gs = P + {OFF_GS};
  double win = gs[1] - gs[0], h = gs[{G} - 1] - gs[{G} - 2], sp;
  int ok = 0, kk;
  if (h > win) win = h;
  win *= {WIN};                                  /* the check at every step decides the basin */
  if (st->nh > 0) {{
    sp = st->nh >= 3 ? 3.0 * st->hist[0] - 3.0 * st->hist[1] + st->hist[2]
       : st->nh == 2 ? 2.0 * st->hist[0] - st->hist[1] : st->hist[0];
    ok = {D}warm_newton(x, P, &sp, win, scratch + {G}, arg, res, iw, w, stats ? stats + 2 : 0);
    if (ok) ok = {M}check{j}(x, P, sp, st, scratch, 0, stats, arg, res, iw, w);
    if (ok) {{ *s = sp; if (stats) ++stats[1]; }} else if (stats) ++stats[3];
  }}
  if (!ok) {{                                    /* the full projection's way: the nearest grid */
    double best = HUGE_VAL;                       /* sample (ties: the largest phase), Newton in its */
    int i, is = 0;                                /* bracket, the full check; else the full one */
    st->nh = 0;                                   /* a new basin: the history is void */
    st->have_ref = 0; st->cert = -1.0;
    arg[0] = x; arg[1] = P; res[0] = scratch;
    if ({F}prox(arg, res, iw, w, 0)) return 1;
    for (i = 0; i < {G}; ++i) if (scratch[i] <= best) {{ best = scratch[i]; is = i; }}
    sp = gs[is];
    win = is < {G} - 1 ? gs[is + 1] - gs[is] : 0.0;
    if (is > 0 && gs[is] - gs[is - 1] > win) win = gs[is] - gs[is - 1];
    ok = best < HUGE_VAL && {D}warm_newton(x, P, &sp, win, scratch + {G}, arg, res, iw, w, stats ? stats + 2 : 0);
    if (ok) ok = {M}check{j}(x, P, sp, st, scratch, 1, stats, arg, res, iw, w);   /* prox[]: x's */
    if (ok) {{ *s = sp; if (stats) ++stats[5]; }}
  }}
  if (!ok) {{
    arg[0] = x; arg[1] = P; arg[2] = &dt; res[0] = xtmp; res[1] = s;
    if ({COLD}(arg, res, iw, w, 0)) return 1;
    if (stats) ++stats[0];
  }}
  st->hist[2] = st->hist[1]; st->hist[1] = st->hist[0]; st->hist[0] = *s;
  if (st->nh < 3) ++st->nh;
  kk = {D}segment(P + {OFF_KNOTS}, *s);
  seg[0] = P + (long long)kk * {NPT}; seg[1] = P + {OFF_W2} + (long long)kk * {NTG};
  seg[2] = P + {OFF_W3} + (long long)kk * {NTG}; seg[3] = P + {OFF_KNOTS} + kk; seg[4] = seg[3] + 1;
  return 0;
}}

/* slot {j}: the geodesic distance from x to its nearest grid sample (P's grid features are the
 * samples' points on S^2 and R^n, the manifolds whose grid radius pruning_bounds sets; -inf
 * elsewhere: the radius is 0 there and the loop does not ask). Four running extrema, no
 * loop-carried chain; acos of the largest dot product on S^2 (acos is decreasing). */
static void {M}glb{j}(const double* x, const double* P0, double* lb) {{
#if {GLB} == 1
  const double* g = P0 + {POFF} + {OFF_GF};
  double m0 = -2.0, m1 = -2.0, m2 = -2.0, m3 = -2.0, d;
  int k = 0;
  for (; k + 4 <= {G}; k += 4, g += 12) {{
    d = x[0] * g[0] + x[1] * g[1] + x[2] * g[2]; m0 = d > m0 ? d : m0;
    d = x[0] * g[3] + x[1] * g[4] + x[2] * g[5]; m1 = d > m1 ? d : m1;
    d = x[0] * g[6] + x[1] * g[7] + x[2] * g[8]; m2 = d > m2 ? d : m2;
    d = x[0] * g[9] + x[1] * g[10] + x[2] * g[11]; m3 = d > m3 ? d : m3;
  }}
  for (; k < {G}; ++k, g += 3) {{ d = x[0] * g[0] + x[1] * g[1] + x[2] * g[2]; m0 = d > m0 ? d : m0; }}
  m0 = m1 > m0 ? m1 : m0; m2 = m3 > m2 ? m3 : m2; m0 = m2 > m0 ? m2 : m0;
  *lb = acos(m0 > 1.0 ? 1.0 : m0 < -1.0 ? -1.0 : m0);
#elif {GLB} == 2
  const double* g = P0 + {POFF} + {OFF_GF};
  double m = HUGE_VAL, d, e;
  int k, i;
  for (k = 0; k < {G}; ++k, g += {NPT}) {{
    d = 0.0;
    for (i = 0; i < {NPT}; ++i) {{ e = x[i] - g[i]; d += e * e; }}
    m = d < m ? d : m;
  }}
  *lb = sqrt(m);
#else
  (void)x; (void)P0;
  *lb = -HUGE_VAL;
#endif
}}

/* slot {j}: its projection, then its field f and d^2(x, gamma(s)) at that phase */
static int {M}eval{j}(const double* x, const double* P0, double* s, {M}state* st, double* scratch0,
                      double* xtmp, double dt, double* f, double* d2, long long* stats,
                      const double** arg, double** res, long long* iw, double* w) {{
  const double* seg[5];
  if ({M}proj{j}(x, P0, s, st, scratch0 + {SOFF}, xtmp, dt, seg, stats, arg, res, iw, w)) return 1;
  arg[0] = x; arg[1] = s; arg[2] = seg[0]; arg[3] = seg[1]; arg[4] = seg[2]; arg[5] = seg[3]; arg[6] = seg[4];
  arg[7] = P0 + {POFF}; res[0] = f; res[1] = d2;
  return {FIELD}(arg, res, iw, w, 0);
}}
"""


def sources(manifold, layouts, kernels, sizes, combine, prefix, threads: bool = False):
    """(CasADi Functions, C source) of the warm multi-curve loop with symbols ``<prefix>_...``:
    per distinct layout its warm routines (``rollout.warm_functions``), cold step and field at a
    phase (``<prefix>_l<l>_pfield``); ``<prefix>_mcomb``; the C loop ``<prefix>_rollout_batch(B,
    X0, P, H, A, dt, n, prune, X, stats, arg, res, iw, w)``, its one-start checked form
    ``<prefix>_rollout_checked_loop(x0, P, H, A, dt, n, prune, X, stats, check, done, arg, res, iw,
    w)``
    (every new state through ``check``, a point check, before it is used; the codes of
    ``_layout.RETURN_CODES``; ``done``: the steps completed) and ``<prefix>_work_sizes``; with
    ``threads``, also ``<prefix>_rollout_batch_threads`` (POSIX threads: link with -pthread)."""
    M = manifold
    distinct = {}
    for lay, ker, n in zip(layouts, kernels, sizes):
        if lay not in distinct:
            distinct[lay] = (len(distinct), ker, n)
    funcs, drivers, decls = [], [], []
    for lay, (l, ker, n) in distinct.items():
        F = f"{prefix}_l{l}_"
        warm = warm_functions(lay)
        funcs += [renamed(warm[k], F + k) for k in warm_names(lay)]
        funcs.append(_cold_function(M, ker, n, F + "cold"))
        funcs.append(renamed(phase_field(lay), F + "pfield"))
        drivers.append(driver_source(lay, f"{prefix}_d{l}_", F, cold_name=F + "cold"))
        decls.append(f"int {F}pfield(const double** arg, double** res, long long* iw, double* w, int mem);\n"
                     f"int {F}pfield_work(long long* a, long long* r, long long* i, long long* w);\n")
    funcs.append(_step_function(M, f"{prefix}_mstep"))
    nco = combine.size1_in(6)
    gj, gsoff = [], []
    funcs.append(goal_distance_function(M, prefix))
    Mp = f"{prefix}_"
    proj, fun_w, work = [], [], []
    # the grid proof's distance in C where pruning_bounds gives a grid radius (its features: points;
    # elsewhere -inf: never proven)
    npt = int(np.prod(M.point_shape))
    glb_kind = 1 if type(M) is Sphere and npt == 3 else 2 if type(M) is Euclidean else 0
    poff = total = 0
    for j, (lay, n) in enumerate(zip(layouts, sizes)):
        l = distinct[lay][0]
        c = driver_constants(lay)
        proj.append(_PROJ_C.format(M=Mp, j=j, l=l, D=f"{prefix}_d{l}_", COLD=f"{prefix}_l{l}_cold", F=f"{prefix}_l{l}_",
                                   FIELD=f"{prefix}_l{l}_pfield", POFF=poff, SOFF=total, WIN=repr(WARM_WINDOW),
                                   GLB=glb_kind, **c))
        total += c["G"] + 2 + 2 * ((c["G"] + 7) // 8) + c["NPT"] + c["W"]
        gj.append(str(c["G"]))
        gsoff.append(str(poff + c["OFF_GS"]))
        poff += int(n)
    for lay, (l, _, _) in distinct.items():
        D, F = f"{prefix}_d{l}_", f"{prefix}_l{l}_"
        fun_w.append(f"  w = {D}fun_w(); if (w > m) m = w;\n"
                     f"  {F}pfield_work(&a, &r, &i, &w); if (w > m) m = w;\n")
        for fn in (f"{D}work_sizes", f"{F}pfield_work"):
            work.append(f"  {fn}(&sa, &sr, &si, &sw); if (sa > a) a = sa; if (sr > r) r = sr; "
                        f"if (si > i) i = si;\n")
    npt, ntg = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape))
    codes = {k: RETURN_CODES[k] for k in ("EVAL_FAILED", "OUTPUT_NONFINITE", "STEP_OFF_MANIFOLD")}
    loop = _LOOP_C.format(M=Mp, **codes, NC=len(layouts), NCO=nco, GJ=", ".join(gj), GSOFF=", ".join(gsoff),
                          GW=(nco - len(COEFFICIENT_ROWS)) // len(layouts), NPT=npt, NTG=ntg, SCRATCH_SUM=total, FUN_W="".join(fun_w),
                          WORK="".join(work), PROJ="".join(proj),
                          EVALS=", ".join(f"{Mp}eval{j}" for j in range(len(layouts))),
                          GLBS=", ".join(f"{Mp}glb{j}" for j in range(len(layouts))))
    if threads:
        loop += batch_threads_source(Mp, npt, [("const double*", "P"), ("const double*", "H"), ("const double*", "A"),
                                                ("double", "dt"), ("int", "n"), ("double", "prune")], len(COUNTERS))
    return funcs, "".join(drivers) + "".join(decls) + loop
