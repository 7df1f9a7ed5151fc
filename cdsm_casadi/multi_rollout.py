"""Warm-started rollouts of the multi-curve field: every curve's projection starts from its last phase.

A step of :class:`~cdsm_casadi.multi.MultiCurveDS`'s rollout is, in C:

1. for each curve j, the warm projection of the single-curve rollout (:mod:`cdsm_casadi.rollout`,
   its C loop's own routines: predict σ_j from the last phases, Newton on the segment containing
   it, the global check against the curve's grid, the full projection where any of it fails),
   with curve j's own phase history and check state;
2. one generated function ``mstep`` (x, σ_1, segment_1, …, σ_K, segment_K, P, H, C, dt) →
   x_next: each curve's field at its phase (:func:`cdsm_casadi.rollout.phase_field`), the weight
   rule of :func:`cdsm_casadi.multi_codegen.combine_function`, and the step exp_x(dt f).

The field is the one-graph field of :mod:`cdsm_casadi.multi_codegen` up to the projections'
Newton tolerance (the single-curve warm rollout's: the same basins, phases within
``rollout.NEWTON_TOL``). Curves of one layout share their routines and kernels in C.

:func:`sources` returns the CasADi Functions and the C loop for a library with a prefix; the
in-process library (:func:`compiled`) and the generated evaluator
(:func:`cdsm_casadi.multi_codegen.generate`) both compile it. :class:`MultiDriver` calls the loop
through ctypes with one set of work arrays per calling thread.

Layer 3 (symbolic DS) for several curves, on :mod:`cdsm_casadi.rollout`'s public factories.
"""
from __future__ import annotations

import ctypes as C
import threading

import numpy as np
import casadi as ca

from .ds_graph import renamed
from .rollout import driver_constants, driver_source, phase_field, warm_functions, warm_names

#: counters of a rollout (stats), accumulated over curves and steps
COUNTERS = ("full_projections", "warm_steps", "newton_evaluations", "warm_rejected", "full_checks")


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


def _mstep_function(manifold, layouts, sizes, fields, combine, name):
    """MX (x, s_1, p_1, w2_1, w3_1, k0_1, k1_1, …, P, H, C, dt) → x_next."""
    M = manifold
    npt, ntg = int(np.prod(M.point_shape)), int(np.prod(M.tangent_shape))
    K = len(layouts)
    x = ca.MX.sym("x", npt)
    P = ca.MX.sym("P", int(sum(sizes)))
    H = ca.MX.sym("H", combine.size1_in(4))
    A = ca.MX.sym("C", 2, K)
    dt = ca.MX.sym("dt")
    ins, names, F, SIG, D2, off = [x], ["x"], [], [], [], 0
    for j, (lay, n) in enumerate(zip(layouts, sizes)):
        seg = [ca.MX.sym(f"s{j}"), ca.MX.sym(f"p{j}", npt), ca.MX.sym(f"w2_{j}", ntg),
               ca.MX.sym(f"w3_{j}", ntg), ca.MX.sym(f"k0_{j}"), ca.MX.sym(f"k1_{j}")]
        ins += seg
        names += [f"s{j}", f"p{j}", f"w2_{j}", f"w3_{j}", f"k0_{j}", f"k1_{j}"]
        f, d2 = fields[lay](x, *seg, P[off:off + n])
        off += n
        F.append(f)
        SIG.append(seg[0])
        D2.append(d2)
    sig = ca.horzcat(*SIG)
    f = combine(ca.horzcat(*F), ca.fmin(ca.fmax(sig, 0), 1), sig, ca.horzcat(*D2), H, A)[0]
    xs, vs = ca.SX.sym("x", npt), ca.SX.sym("v", ntg)
    X = xs if len(M.point_shape) == 1 else xs.reshape(tuple(M.point_shape))
    V = vs if len(M.tangent_shape) == 1 else vs.reshape(tuple(M.tangent_shape))
    expf = ca.Function(f"{name}_exp", [xs, vs], [ca.vec(M.exp(X, V))])
    return ca.Function(name, ins + [P, H, A, dt], [expf(x, dt * f)], names + ["P", "H", "C", "dt"], ["x_next"])


_LOOP_C = r"""
/* warm-started multi-curve rollout loop (cdsm_casadi.multi_rollout) */
int {M}mstep(const double** arg, double** res, long long* iw, double* w, int mem);
int {M}mstep_work(long long* a, long long* r, long long* i, long long* w);

#define {M}NC {NC}
#define {M}NPT {NPT}
/* scratch after the functions' w: per curve its check state, then x_tmp[NPT] */
#define {M}SCRATCH ({SCRATCH_SUM} + {M}NPT)

static long long {M}fun_w(void) {{
  long long a, r, i, w, m = 0;
{FUN_W}  {M}mstep_work(&a, &r, &i, &w); if (w > m) m = w;
  return m;
}}

/* sizes of the work arrays for {M}rollout_batch */
void {M}work_sizes(long long* n_arg, long long* n_res, long long* n_iw, long long* n_w) {{
  long long a = 9, r = 2, i = 0, w, sa, sr, si, sw;
{WORK}  {M}mstep_work(&sa, &sr, &si, &sw); if (sa > a) a = sa; if (sr > r) r = sr; if (si > i) i = si;
  w = {M}fun_w() + {M}SCRATCH;
  *n_arg = a; *n_res = r; *n_iw = i; *n_w = w;
}}

typedef struct {{ double hist[3]; int nh, have_ref, cell; }} {M}state;

{PROJ}
/* one start: n steps from x0 into X ((n + 1) * NPT); stats (5 counters, may be NULL) accumulated */
static int {M}rollout_one(const double* x0, const double* P, const double* H, const double* A, double dt, int n,
                         double* X, long long* stats, const double** arg, double** res, long long* iw, double* w) {{
  double* scratch = w + {M}fun_w();
  double* xtmp = scratch + {SCRATCH_SUM};
  double S[{M}NC];
  const double* seg[5 * {M}NC];
  {M}state st[{M}NC];
  int k, j;
  for (j = 0; j < {M}NC; ++j) {{ st[j].nh = 0; st[j].have_ref = 0; st[j].cell = 0; }}
  memcpy(X, x0, sizeof(double) * {M}NPT);
  for (k = 0; k < n; ++k) {{
    const double* xk = X + (long long)k * {M}NPT;
{CALLS}    arg[0] = xk;
    for (j = 0; j < {M}NC; ++j) {{
      arg[1 + 6 * j] = S + j;
      arg[2 + 6 * j] = seg[5 * j]; arg[3 + 6 * j] = seg[5 * j + 1]; arg[4 + 6 * j] = seg[5 * j + 2];
      arg[5 + 6 * j] = seg[5 * j + 3]; arg[6 + 6 * j] = seg[5 * j + 4];
    }}
    arg[6 * {M}NC + 1] = P; arg[6 * {M}NC + 2] = H; arg[6 * {M}NC + 3] = A; arg[6 * {M}NC + 4] = &dt;
    res[0] = X + (long long)(k + 1) * {M}NPT;
    if ({M}mstep(arg, res, iw, w, 0)) return 1;
  }}
  return 0;
}}

/* B starts (X0: B * NPT) into X (B * (n + 1) * NPT), one after the other */
int {M}rollout_batch(int B, const double* X0, const double* P, const double* H, const double* A, double dt,
                     int n, double* X, long long* stats, const double** arg, double** res, long long* iw,
                     double* w) {{
  int b;
  for (b = 0; b < B; ++b)
    if ({M}rollout_one(X0 + (long long)b * {M}NPT, P, H, A, dt, n, X + (long long)b * (n + 1) * {M}NPT, stats,
                   arg, res, iw, w)) return 1;
  return 0;
}}
"""

#: B starts over T POSIX threads (in-process library only; generated evaluators stay thread-free)
_THREADS_C = r"""
#include <pthread.h>

typedef struct {{
  int B, n, rc; const double *X0, *P, *H, *A; double dt, *X; long long st[5];
  const double** arg; double** res; long long* iw; double* w;
}} {M}part;

static void* {M}run_part(void* q) {{
  {M}part* t = ({M}part*)q;
  t->rc = {M}rollout_batch(t->B, t->X0, t->P, t->H, t->A, t->dt, t->n, t->X, t->st, t->arg, t->res, t->iw, t->w);
  return 0;
}}

/* start b to thread b * T / B; thread t uses the work arrays args[t], ress[t], iws[t], ws[t];
 * counters summed into stats (5) */
int {M}rollout_batch_threads(int T, int B, const double* X0, const double* P, const double* H, const double* A,
                             double dt, int n, double* X, long long* stats, const double*** args, double*** ress,
                             long long** iws, double** ws) {{
  {M}part parts[64];
  pthread_t tid[64];
  int started[64], t, i, rc = 0;
  if (T > B) T = B;
  if (T > 64) T = 64;
  if (T < 1) T = 1;
  for (t = 0; t < T; ++t) {{
    int a = (int)((long long)B * t / T), b = (int)((long long)B * (t + 1) / T);
    {M}part* q = parts + t;
    q->B = b - a; q->n = n; q->rc = 0; q->X0 = X0 + (long long)a * {M}NPT; q->P = P; q->H = H; q->A = A;
    q->dt = dt; q->X = X + (long long)a * (n + 1) * {M}NPT;
    for (i = 0; i < 5; ++i) q->st[i] = 0;
    q->arg = args[t]; q->res = ress[t]; q->iw = iws[t]; q->w = ws[t];
    started[t] = t > 0 && pthread_create(tid + t, 0, {M}run_part, q) == 0;
  }}
  {M}run_part(parts);
  for (t = 1; t < T; ++t) {{
    if (started[t]) pthread_join(tid[t], 0);
    else {M}run_part(parts + t);             /* no thread to be had: run it here */
  }}
  for (t = 0; t < T; ++t) {{
    if (parts[t].rc) rc = parts[t].rc;
    if (stats) for (i = 0; i < 5; ++i) stats[i] += parts[t].st[i];
  }}
  return rc;
}}
"""

_PROJ_C = r"""
/* curve {j} (layout {l}): its warm projection, or the full one; then its segment's pointers */
static int {M}proj{j}(const double* x, const double* P0, double* s, {M}state* st, double* scratch,
                      double* xtmp, double dt, const double** seg, long long* stats,
                      const double** arg, double** res, long long* iw, double* w) {{
  const double* P = P0 + {POFF};
  const double* gs = P + {OFF_GS};
  double win = gs[1] - gs[0], h = gs[{G} - 1] - gs[{G} - 2], sp;
  int ok = 0, kk;
  if (h > win) win = h;
  if (st->nh > 0) {{
    sp = st->nh >= 3 ? 3.0 * st->hist[0] - 3.0 * st->hist[1] + st->hist[2]
       : st->nh == 2 ? 2.0 * st->hist[0] - st->hist[1] : st->hist[0];
    ok = {D}warm_newton(x, P, &sp, win, scratch + {G}, arg, res, iw, w, stats ? stats + 2 : 0);
    if (ok) ok = {D}global_check(x, P, sp, scratch, &st->have_ref, &st->cell, stats ? stats + 4 : 0,
                                 arg, res, iw, w);
    if (ok) {{ *s = sp; if (stats) ++stats[1]; }} else if (stats) ++stats[3];
  }}
  if (!ok) {{
    arg[0] = x; arg[1] = P; arg[2] = &dt; res[0] = xtmp; res[1] = s;
    if ({COLD}(arg, res, iw, w, 0)) return 1;
    if (stats) ++stats[0];
    st->nh = 0;                                   /* a new basin: the history is void */
  }}
  st->hist[2] = st->hist[1]; st->hist[1] = st->hist[0]; st->hist[0] = *s;
  if (st->nh < 3) ++st->nh;
  kk = {D}segment(P + {OFF_KNOTS}, *s);
  seg[0] = P + (long long)kk * {NPT}; seg[1] = P + {OFF_W2} + (long long)kk * {NTG};
  seg[2] = P + {OFF_W3} + (long long)kk * {NTG}; seg[3] = P + {OFF_KNOTS} + kk; seg[4] = seg[3] + 1;
  return 0;
}}
"""


def sources(manifold, layouts, kernels, sizes, combine, prefix, threads: bool = False):
    """(CasADi Functions, C source) of the warm multi-curve loop with symbols ``<prefix>_...``:
    per distinct layout its warm routines (``rollout.warm_functions``), cold step and field at a
    phase; ``<prefix>_mstep``; the C loop ``<prefix>_rollout_batch(B, X0, P, H, A, dt, n, X,
    stats, arg, res, iw, w)`` and ``<prefix>_work_sizes``; with ``threads``, also
    ``<prefix>_rollout_batch_threads`` (POSIX threads: link with -pthread)."""
    M = manifold
    distinct = {}
    for lay, ker, n in zip(layouts, kernels, sizes):
        if lay not in distinct:
            distinct[lay] = (len(distinct), ker, n)
    funcs, fields, drivers = [], {}, []
    for lay, (l, ker, n) in distinct.items():
        F = f"{prefix}_l{l}_"
        warm = warm_functions(lay)
        funcs += [renamed(warm[k], F + k) for k in warm_names(lay)]
        funcs.append(_cold_function(M, ker, n, F + "cold"))
        fields[lay] = renamed(phase_field(lay), F + "pfield")
        drivers.append(driver_source(lay, f"{prefix}_d{l}_", F, cold_name=F + "cold"))
    mstep = _mstep_function(M, layouts, sizes, fields, combine, f"{prefix}_mstep")
    funcs.append(mstep)
    Mp = f"{prefix}_"
    proj, calls, fun_w, work = [], [], [], []
    scratch_off, poff = [], 0
    total = 0
    for j, (lay, n) in enumerate(zip(layouts, sizes)):
        l = distinct[lay][0]
        c = driver_constants(lay)
        D = f"{prefix}_d{l}_"
        proj.append(_PROJ_C.format(M=Mp, j=j, l=l, D=D, COLD=f"{prefix}_l{l}_cold", POFF=poff, **c))
        calls.append(f"    if ({Mp}proj{j}(xk, P, S + {j}, st + {j}, scratch + {total}, xtmp, dt, seg + {5 * j}, "
                     f"stats, arg, res, iw, w)) return 1;\n")
        scratch_off.append(total)
        total += c["G"] + 2 + 2 * ((c["G"] + 7) // 8) + c["NPT"] + c["W"]
        poff += int(n)
    for lay, (l, _, _) in distinct.items():
        D = f"{prefix}_d{l}_"
        fun_w.append(f"  w = {D}fun_w(); if (w > m) m = w;\n")
        work.append(f"  {D}work_sizes(&sa, &sr, &si, &sw); if (sa > a) a = sa; if (sr > r) r = sr; "
                    f"if (si > i) i = si;\n")
    npt = int(np.prod(M.point_shape))
    loop = _LOOP_C.format(M=Mp, NC=len(layouts), NPT=npt, SCRATCH_SUM=total, FUN_W="".join(fun_w),
                          WORK="".join(work), PROJ="".join(proj), CALLS="".join(calls))
    if threads:
        loop += _THREADS_C.format(M=Mp)
    return funcs, "".join(drivers) + loop


class MultiDriver:
    """``<prefix>_rollout_batch`` of a compiled library through ctypes; one set of work arrays
    per calling thread (several threads may roll out at once)."""

    def __init__(self, lib_path: str, prefix: str):
        lib = C.CDLL(str(lib_path))
        self._fn = getattr(lib, f"{prefix}_rollout_batch")
        self._fn.restype = C.c_int
        vp = C.c_void_p
        self._fn.argtypes = [C.c_int, vp, vp, vp, vp, C.c_double, C.c_int, vp, vp, vp, vp, vp, vp]
        self._fn_threads = getattr(lib, f"{prefix}_rollout_batch_threads", None)
        if self._fn_threads is not None:
            self._fn_threads.restype = C.c_int
            self._fn_threads.argtypes = [C.c_int] + self._fn.argtypes
        sizes = [C.c_longlong() for _ in range(4)]
        getattr(lib, f"{prefix}_work_sizes")(*[C.byref(v) for v in sizes])
        self._sizes = tuple(max(int(v.value), 1) for v in sizes)
        self._lib = lib
        self._local = threading.local()

    def _new_work(self):
        n_arg, n_res, n_iw, n_w = self._sizes
        bufs = ((C.c_void_p * n_arg)(), (C.c_void_p * n_res)(), np.zeros(n_iw, dtype=np.int64),
                np.zeros(n_w))
        return (C.addressof(bufs[0]), C.addressof(bufs[1]), bufs[2].ctypes.data, bufs[3].ctypes.data), bufs

    def _work(self, threads: int):
        """The calling thread's work arrays: ``threads`` sets, and their pointer tables."""
        loc = self._local
        if not hasattr(loc, "work"):
            loc.work, loc.tables = [self._new_work()], {}
        while len(loc.work) < threads:
            loc.work.append(self._new_work())
        if threads > 1 and threads not in loc.tables:
            tabs = [(C.c_void_p * threads)(*[w[0][k] for w in loc.work[:threads]]) for k in range(4)]
            loc.tables[threads] = (tabs, [C.addressof(t) for t in tabs])
        return loc

    @property
    def has_threads(self) -> bool:
        return self._fn_threads is not None

    def rollout(self, X0, P, H, A, dt: float, n: int, stats=None, threads: int = 1) -> np.ndarray:
        """B starts X0 (B, npt) → X (B, n + 1, npt). P, H as the multi-curve graph's inputs, A (its
        C) flattened column-major; ``stats``: an int64 array of len(COUNTERS), accumulated;
        ``threads``: the batch split over that many POSIX threads (where the library has them)."""
        X0 = np.ascontiguousarray(X0, dtype=float)
        B, npt = X0.shape
        X = np.empty((B, n + 1, npt))
        P = np.ascontiguousarray(P, dtype=float)
        H = np.ascontiguousarray(H, dtype=float)
        A = np.ascontiguousarray(A, dtype=float).ravel()
        st = np.zeros(len(COUNTERS), dtype=np.int64) if stats is None else stats
        T = max(1, min(int(threads), B, 64)) if self._fn_threads is not None else 1
        loc = self._work(T)
        ptrs = (X0.ctypes.data, P.ctypes.data, H.ctypes.data, A.ctypes.data, float(dt), int(n),
                X.ctypes.data, st.ctypes.data)
        if T == 1:
            rc = self._fn(B, *ptrs, *loc.work[0][0])
        else:
            rc = self._fn_threads(T, B, *ptrs, *loc.tables[T][1])
        if rc:
            raise FloatingPointError("MultiCurveDS.rollout: a generated function failed in the warm loop")
        return X
