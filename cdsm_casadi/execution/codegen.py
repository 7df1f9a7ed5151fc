"""Generate a self-contained C evaluator of a CurveDS: source, documented header, shared library.

The library exports (``NAME`` is the chosen name)::

    NAME_f        (x, P)         -> f(x), s̃(x), π(x)       one query (x unchecked)
    NAME_f_checked (x, P)        -> the same, or an error code for x off the manifold
    NAME_check_point (x)         -> 0, or the error code (non-finite, not unit, ...)
    NAME_f_batch  (B, X, P)      -> F                       B queries
    NAME_rollout  (x0, P, dt, n) -> X (n + 1 points)        x_{k+1} = exp_{x_k}(dt f(x_k))
    NAME_rollout_opts (x0, P, dt, n, check_every, ...)     the same, warm-start options, counters
    NAME_prepare  (curve, gains, extension) -> P            curve parameters → DS parameters
    NAME_params_checksum (P)     -> CRC-32 of P              (cdsm_casadi.core.checksum.params_crc32)
    NAME_check_params (P, crc)   -> 0, or NAME_PARAMS_MISMATCH / NAME_PARAMS_MALFORMED
    NAME_read_params (path, P)   -> P from a parameter file, checked against its trailer line
    NAME_crc32    (v, n)         -> the same CRC-32 of any n doubles (shared with the multi-curve C)

and the CasADi functions they wrap (``NAME_eval``, ``NAME_step``, ``NAME_prepare_casadi``, and
for the warm-started rollout ``NAME_newton``, ``NAME_final``, ``NAME_prox``: see
:mod:`cdsm_casadi.symbolic.rollout`), which ``casadi.external`` loads from the same file.

The curve is an *input* (the parameter vector P), not baked into the code: one library serves
every curve with the same manifold and number of segments, so a curve re-fitted online (the
dressing task re-fits every camera frame) only needs ``NAME_prepare``, not a recompile. The
cost is reading P (≈ 1–30 kB) from memory instead of immediates; measured in ``cdsm bench
codegen``.

Parameters: the manifest's ``params_crc32`` is the CRC-32 of its ``params``
(:func:`cdsm_casadi.core.checksum.params_crc32`; ``load_evaluator`` checks it). The checksum
*function* is in the library, the expected *value* is data (the manifest, a skill's
``NAME_params.txt`` trailer and ``NAME_params.h``): the sources stay independent of P, so the
compile cache (keyed on them) serves every curve.

Work arrays: the caller allocates them once (sizes from ``NAME_work_sizes``) and passes them
in a ``NAME_workspace``; the hot path allocates nothing. One workspace per thread.

Points: ``NAME_f``, ``NAME_f_batch`` and the rollouts do not check their inputs (speed); a point
off the manifold gets a meaningless answer. ``NAME_check_point`` checks one point as the Python
side does (finite; unit norm for S^n and the wxyz quaternion of SO(3)/SE(3); symmetry and a
Cholesky factorisation for SPD(n); tolerance ``NAME_POINT_TOL`` = ``_layout.POINT_TOL``) and
``NAME_f_checked`` returns its code instead of evaluating a bad point. The SPD check is
``_layout.spd_code``'s arithmetic, so C and Python decide every matrix alike (singular ones
included; flags that fuse multiply-adds, e.g. ``-march=native``, may change the last bit); unit
norms can be decided differently only within rounding of the tolerance.

Layer 4 (execution, C generation): consumes the DS graph's public factories (:mod:`cdsm_casadi.symbolic.ds_graph`, :mod:`cdsm_casadi.symbolic.rollout`); its sibling :mod:`cdsm_casadi.execution.runtime` (in-process execution) and it do not import each other, and neither imports :class:`~cdsm_casadi.extensions.ds.CurveDS`.
"""
from __future__ import annotations

import functools
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

from ..core._build import cache_dir, compile_objects, link_cached, renamed_object
from ..core.debris import owner_tag
from ..core._layout import POINT_CODES, POINT_TOL  # noqa: F401 (POINT_CODES: the header's codes)
from ..core._layout import point_check_c_source, point_rule
from ..core._io import atomic_write_json
from ..core._ops import as_shape
from ..core.checksum import params_c_header, params_c_source, params_crc32_hex
from ..core.codegen_util import find_compiler
from ..core.messages import show
from ..curves.curve import BezierCurve, flat_size, manifold_to_dict
from ..symbolic.ds_graph import ds_function, prepare_function, renamed, symbol_type
from ..symbolic.rollout import driver_source, threads_source, warm_functions, warm_names

FORMAT = "cdsm-evaluator"
VERSION = 4       # 2: NAME_rollout_opts fills 5 counters (full_checks added)
                  # 3: "point_check" (constraint, tol) in the manifest; NAME_check_point, NAME_f_checked
                  # 4: "params_crc32" in the manifest; NAME_params_checksum, NAME_check_params,
                  #    NAME_read_params (cdsm_casadi.core.checksum)

#: the symbol prefix of the cached kernels: the in-process DS's library is the evaluator library
#: of this name; a library of another name gets the same compiled kernels, renamed
PREFIX = "cdsm_ds"
#: points per call of NAME_batch (the in-process DS's batch evaluation: execution.runtime.BATCH)
BATCH = 8
#: gcc flags of each piece of the library, chosen by measured benefit (SE(3), 6 segments, gcc 12,
#: gcc CPU time and time per query; docs/deploy.md "How the library is built"): the query and
#: rollout kernels (NAME_eval, NAME_batch, NAME_step; the warm-start functions and the C API with
#: the rollout loop): -O3 (2.0 s, 2.5 µs; -O2 1.9 s, 2.5 µs; -O1 1.4 s, 3.1 µs);
#: -fno-semantic-interposition: CasADi's exported helpers (fmin, fmax, sq) inlined (3.1 → 2.5 µs);
#: -fno-math-errno: sqrt inlined (the same results: no errno to set)
HOT_FLAGS = ("-O3", "-fno-semantic-interposition", "-fno-math-errno")
#: NAME_prepare_casadi (curve → P, once per curve: 57k lines of C, 4× the query's): -O0 compiles in
#: half of -O1's time (1.7 s against 3.3 s; -O3 5.6 s) and costs 46 µs a call (-O1: 9 µs)
PREPARE_FLAGS = ("-O0",)
#: the kernels of graphs too large for -O3 in reasonable time (MX graphs of SPD(n ≥ 4), SX graphs
#: over LARGE_NODES nodes): gcc -O2 on SPD(6) costs minutes for little gain
LARGE_FLAGS = ("-O1",)
LARGE_NODES = 50_000
#: -Bsymbolic: the library's calls of its own functions stay inside it (direct calls, and right
#: where another DS library with the same symbol names is loaded); -pthread: the threaded batch
LINK_FLAGS = ("-pthread", "-Wl,-Bsymbolic")

_HEADER = """\
/* {name}.h: generated by cdsm-casadi {version} -- curve-induced DS on {manifold}, {J} segments.
 *
 * Arrays are double, points/tangent vectors flattened column-major (CasADi's vec):
 *   point   {npt} doubles ({point_shape}),  tangent {ntg} doubles ({tangent_shape})
 *   P       {npar} doubles: the DS parameters (curve, grid, gains) from {name}_prepare
 *   curve   {ncurve} doubles: BezierCurve.to_vector() (base points, w2, w3)
 * Return value: 0 on success, non-zero on failure.
 *
 * Inputs are NOT checked (speed): a point off {manifold} ({point_rule}) gets a
 * meaningless velocity from {name}_f, {name}_f_batch and the rollouts. Where points come from
 * outside, use {name}_f_checked or {name}_check_point (codes below).
 *
 * Work arrays: allocate once with the sizes from {name}_work_sizes, wrap them in a
 * {name}_workspace and reuse it; no call allocates memory. A workspace must not be used by two
 * threads at the same time: give each thread its own.
 */
#ifndef {guard}
#define {guard}
#include <stdint.h>
#ifdef __cplusplus
extern "C" {{
#endif

typedef struct {{
  const double** arg;   /* n_arg pointers */
  double** res;         /* n_res pointers */
  long long* iw;        /* n_iw integers */
  double* w;            /* n_w doubles */
}} {name}_workspace;

/* Sizes of the work arrays. */
void {name}_work_sizes(long long* n_arg, long long* n_res, long long* n_iw, long long* n_w);

/* What the library was built for (checked by cdsm_casadi.load_evaluator). */
const char* {name}_manifold(void);     /* e.g. "Sphere(2)" */
const char* {name}_projection_manifold(void);   /* the metric of the closest-point projection */
int {name}_n_segments(void);
int {name}_point_size(void);
int {name}_tangent_size(void);
int {name}_param_size(void);
int {name}_curve_size(void);

/* One query: f (tangent at x; Lie groups: body frame), s = phase in [0, 1], pi = closest point.
 * s and pi may be NULL. x is not checked. */
int {name}_f(const double* x, const double* P, double* f, double* s, double* pi, {name}_workspace* ws);

/* Return codes of {name}_check_point and {name}_f_checked. */
#define {NAME}_OK {c_OK}
#define {NAME}_EVAL_FAILED {c_EVAL_FAILED}                /* the evaluation itself failed */
#define {NAME}_POINT_NONFINITE {c_POINT_NONFINITE}            /* an entry of x is NaN or infinite */
#define {NAME}_POINT_NOT_UNIT {c_POINT_NOT_UNIT}             /* | |q| - 1 | > {NAME}_POINT_TOL, q = {unit_part} */
#define {NAME}_POINT_NOT_SYMMETRIC {c_POINT_NOT_SYMMETRIC}        /* |P - P^T|_F > {NAME}_POINT_TOL * max(1, |P|_F) */
#define {NAME}_POINT_NOT_POSITIVE_DEFINITE {c_POINT_NOT_POSITIVE_DEFINITE} /* (P + P^T)/2 has no Cholesky factor */
#define {NAME}_POINT_TOL {point_tol!r}   /* cdsm_casadi.core._layout.POINT_TOL */

/* 0 if x is a point of {manifold} ({point_rule}), else the code of its first defect
 * (checked in the order above). */
int {name}_check_point(const double* x);

/* {name}_f for a checked point: {name}_check_point's code (f, s, pi untouched) for a point off the
 * manifold, {NAME}_EVAL_FAILED if the evaluation fails, {NAME}_OK (0) on success. */
int {name}_f_checked(const double* x, const double* P, double* f, double* s, double* pi, {name}_workspace* ws);

/* B queries: X is B points back to back, F receives B tangent vectors. */
int {name}_f_batch(int B, const double* X, const double* P, double* F, {name}_workspace* ws);

/* n explicit steps x_{{k+1}} = exp_{{x_k}}(dt f(x_k)); X receives n + 1 points (X[0] = x0).{rollout_doc} */
int {name}_rollout(const double* x0, const double* P, double dt, int n, double* X, {name}_workspace* ws);
{rollout_opts_header}
/* DS parameters from a curve vector, gains = (k_tc, k_nc, k_g, duration), the phase length
 * of the virtual extension before the start (<= 0: one segment) and the phase layer
 * ({nphase} doubles: PhaseCurve.to_vector(); NULL when the library has no phase layer). */
int {name}_prepare(const double* curve, const double* gains, double extension, const double* phase,
                   double* P, {name}_workspace* ws);
{params_header}{extra_header}
#ifdef __cplusplus
}}
#endif
#endif
"""

_SOURCE = """\
/* {name}.c: generated by cdsm-casadi {version}; wraps the CasADi functions of {name}_casadi.c. */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "{name}.h"
#include "{name}_casadi.h"

#define NPT {npt}
#define NTG {ntg}
#define NPAR {npar}

static void grow(casadi_int* a, casadi_int b) {{ if (b > *a) *a = b; }}

void {name}_work_sizes(long long* n_arg, long long* n_res, long long* n_iw, long long* n_w) {{
  casadi_int a = 0, r = 0, i = 0, w = 0, sa, sr, si, sw;
  {name}_eval_work(&sa, &sr, &si, &sw); grow(&a, sa); grow(&r, sr); grow(&i, si); grow(&w, sw);
  {name}_step_work(&sa, &sr, &si, &sw); grow(&a, sa); grow(&r, sr); grow(&i, si); grow(&w, sw);
  {name}_prepare_casadi_work(&sa, &sr, &si, &sw); grow(&a, sa); grow(&r, sr); grow(&i, si); grow(&w, sw);
{warm_work}  *n_arg = a; *n_res = r; *n_iw = i; *n_w = w;
}}

const char* {name}_manifold(void) {{ return "{manifold}"; }}
const char* {name}_projection_manifold(void) {{ return "{projection_manifold}"; }}
int {name}_n_segments(void) {{ return {J}; }}
int {name}_point_size(void) {{ return NPT; }}
int {name}_tangent_size(void) {{ return NTG; }}
int {name}_param_size(void) {{ return {npar}; }}
int {name}_curve_size(void) {{ return {ncurve}; }}

#define NEVAL_OUT {n_eval_out}

static void clear_extra(double** res) {{ int i; for (i = 4; i < NEVAL_OUT; ++i) res[i] = 0; }}

int {name}_f(const double* x, const double* P, double* f, double* s, double* pi, {name}_workspace* ws) {{
  ws->arg[0] = x; ws->arg[1] = P;
  ws->res[0] = f; ws->res[1] = s; ws->res[2] = 0; ws->res[3] = pi; clear_extra(ws->res);
  return {name}_eval(ws->arg, ws->res, ws->iw, ws->w, 0);
}}

{check_source}
int {name}_f_checked(const double* x, const double* P, double* f, double* s, double* pi, {name}_workspace* ws) {{
  int rc = {name}_check_point(x);
  if (rc) return rc;
  return {name}_f(x, P, f, s, pi, ws) ? {NAME}_EVAL_FAILED : {NAME}_OK;
}}

int {name}_f_batch(int B, const double* X, const double* P, double* F, {name}_workspace* ws) {{
  int k;
  for (k = 0; k < B; ++k) {{
    ws->arg[0] = X + (long long)k * NPT; ws->arg[1] = P;
    ws->res[0] = F + (long long)k * NTG; ws->res[1] = 0; ws->res[2] = 0; ws->res[3] = 0; clear_extra(ws->res);
    if ({name}_eval(ws->arg, ws->res, ws->iw, ws->w, 0)) return 1;
  }}
  return 0;
}}

{rollout_source}
int {name}_prepare(const double* curve, const double* gains, double extension, const double* phase,
                   double* P, {name}_workspace* ws) {{
  ws->arg[0] = curve; ws->arg[1] = gains; ws->arg[2] = &extension; ws->arg[3] = phase;
  ws->res[0] = P;
  return {name}_prepare_casadi(ws->arg, ws->res, ws->iw, ws->w, 0);
}}
{params_source}{extra_source}"""


_ROLLOUT_PLAIN = """\
int {name}_rollout(const double* x0, const double* P, double dt, int n, double* X, {name}_workspace* ws) {{
  int k;
  memcpy(X, x0, sizeof(double) * NPT);
  for (k = 0; k < n; ++k) {{
    ws->arg[0] = X + (long long)k * NPT; ws->arg[1] = P; ws->arg[2] = &dt;
    ws->res[0] = X + (long long)(k + 1) * NPT; ws->res[1] = 0;
    if ({name}_step(ws->arg, ws->res, ws->iw, ws->w, 0)) return 1;
  }}
  return 0;
}}
"""

_ROLLOUT_WARM_HEADER = """
/* The same steps with the projection warm-started from the previous phases (cdsm_casadi.symbolic.rollout):
 * check_every < 0: the full projection at every step; 0: warm starts never checked against the
 * grid (diagnostics: may stay in a wrong basin); k >= 1: checked every k-th step ({name}_rollout:
 * every step). sigma (n doubles) receives the extended phase used at each step; stats (5
 * counters, accumulated: full projections, warm steps, Newton evaluations, rejected warm
 * attempts, global checks that recomputed every grid sample); both may be NULL. */
int {name}_rollout_opts(const double* x0, const double* P, double dt, int n, int check_every, double* X,
                        double* sigma, long long* stats, {name}_workspace* ws);
"""

_ROLLOUT_WARM = """\
int {name}_rollout_opts(const double* x0, const double* P, double dt, int n, int check_every, double* X,
                        double* sigma, long long* stats, {name}_workspace* ws) {{
  return {name}_warm_rollout(x0, P, dt, n, check_every, X, sigma, stats, ws->arg, ws->res, ws->iw, ws->w);
}}

int {name}_rollout(const double* x0, const double* P, double dt, int n, double* X, {name}_workspace* ws) {{
  return {name}_rollout_opts(x0, P, dt, n, 1, X, 0, 0, ws);
}}
"""


def _check_name(name: str) -> str:
    if not name.isidentifier() or not name.isascii():
        raise ValueError(f"generate: name must be a C identifier, got {show(name)}")
    return name


def _spec(ds, name: str) -> dict:
    # a DS wrapper (VariableDampingDS) brings its own evaluation and step graphs (the first four
    # outputs f, s, σ, π as here), extra C API and manifest entries; prepare stays the DS's,
    # writing the first layout.size entries of P
    return ds.codegen_spec(name) if hasattr(ds, "codegen_spec") else {}


def _step_of(layout, ev: ca.Function, prefix: str) -> ca.Function:
    """(x, P, dt) → (exp_x(dt f(x)), σ(x)) calling the evaluation kernel ``ev`` (in generated C:
    one call, not a second copy of the DS graph); the same operations as
    :func:`cdsm_casadi.symbolic.ds_graph.step_function`."""
    M = layout.manifold
    npt, ntg = flat_size(M.point_shape), flat_size(M.tangent_shape)
    sym = symbol_type(layout)
    x, f, dt = sym.sym("x", npt), sym.sym("f", ntg), sym.sym("dt")
    exp_step = ca.Function(f"{prefix}_exp_step", [x, f, dt],
                           [ca.vec(M.exp(as_shape(x, M.point_shape), as_shape(dt * f, M.tangent_shape)))])
    xm, Pm, dtm = ca.MX.sym("x", npt), ca.MX.sym("P", ev.size1_in(1)), ca.MX.sym("dt")
    out = ev(xm, Pm)
    return ca.Function(f"{prefix}_step", [xm, Pm, dtm], [exp_step(xm, out[0], dtm), out[2]],
                       ["x", "P", "dt"], ["x_next", "sigma"])


def _pieces(layout, spec: dict, prefix: str, batch: int = BATCH) -> dict:
    """{piece: [Functions]} of the library, their symbols prefixed ``prefix``: ``kernels``
    (NAME_eval, NAME_batch, NAME_step), ``prepare`` (NAME_prepare_casadi), ``warm`` (the warm-start
    functions; absent for a wrapper's own step graph, and in the kernels' piece where the graphs
    are MX: their call nodes share the matrix functions, which each piece would hold a copy of)."""
    L = layout
    eval_fn = spec.get("eval", ds_function(L))
    ev = renamed(eval_fn, f"{prefix}_eval")
    npt = flat_size(L.manifold.point_shape)
    X, P = ca.MX.sym("X", npt, batch), ca.MX.sym("P", ev.size1_in(1))
    bt = ca.Function(f"{prefix}_batch", [X, P], ev.map(f"{prefix}_batch_map", "serial", batch, [1], []).call([X, P]),
                     ["X", "P"], [n.upper() for n in ev.name_out()])
    step = renamed(spec["step"], f"{prefix}_step") if "step" in spec else _step_of(L, ev, prefix)
    pieces = {"kernels": [ev, bt, step], "prepare": [renamed(prepare_function(L), f"{prefix}_prepare_casadi")]}
    if "step" not in spec:      # the plain DS's rollout warm-starts each projection (symbolic.rollout)
        warm = _warm(L, prefix)
        if symbol_type(L) is ca.MX:     # they call the kernels' matrix functions: one copy of those
            pieces["kernels"] += warm   # (SPD(4): two pieces of 4.9 s and 4.8 s at -O1, one of 6 s)
        else:
            pieces["warm"] = warm
    return pieces


def _warm(layout, prefix: str) -> list:
    wf = warm_functions(layout)
    return [renamed(wf[k], f"{prefix}_{k}") for k in warm_names(layout)]


def piece_flags(layout, spec: dict | None = None) -> dict:
    """{piece: gcc flags} (``kernels``, ``prepare``, ``warm``, ``api``: the warm functions are
    compiled in the C API's file, or with the kernels for MX graphs): see :data:`HOT_FLAGS`."""
    ev = (spec or {}).get("eval", ds_function(layout))
    hot = HOT_FLAGS if ev.is_a("SXFunction") and ev.n_nodes() < LARGE_NODES else LARGE_FLAGS
    return {"kernels": hot, "prepare": PREPARE_FLAGS, "warm": hot, "api": hot}


def _api(layout, name: str, spec: dict, npar: int, ncurve: int) -> tuple[str, str]:
    """(NAME.h, NAME.c): the documented C API over the CasADi functions (which NAME_casadi.h
    declares), with the warm-started rollout loop and its threaded batch."""
    L, M = layout, layout.manifold
    warm = "step" not in spec
    eval_fn = spec.get("eval", ds_function(L))
    fields = dict(name=name, version=VERSION, manifold=M.name, J=L.n_segments,
                  npt=int(np.prod(M.point_shape)), ntg=int(np.prod(M.tangent_shape)),
                  npar=int(npar), ncurve=int(ncurve), nphase=L.sizes["phase"],
                  n_eval_out=eval_fn.n_out(), extra_header=spec.get("header", "").format(name=name),
                  extra_source=spec.get("source", "").format(name=name),
                  projection_manifold=L.projection_manifold.name,
                  rollout_doc=("\n * Each projection is warm-started from the previous phases and checked against the grid "
                               "of the\n * full projection at every step (see {name}_rollout_opts).").format(name=name)
                  if warm else "",
                  rollout_opts_header=_ROLLOUT_WARM_HEADER.format(name=name) if warm else "",
                  warm_work=("  {name}_warm_work_sizes(&sa, &sr, &si, &sw); grow(&a, sa); grow(&r, sr); "
                             "grow(&i, si); grow(&w, sw);\n").format(name=name) if warm else "",
                  rollout_source=(_ROLLOUT_WARM if warm else _ROLLOUT_PLAIN).format(name=name),
                  point_shape=str(tuple(M.point_shape)), tangent_shape=str(tuple(M.tangent_shape)),
                  guard=f"{name.upper()}_H", NAME=name.upper(), point_tol=float(POINT_TOL),
                  **{f"c_{k}": v for k, v in POINT_CODES.items()},
                  point_rule=point_rule(M.point_constraint)[0], unit_part=point_rule(M.point_constraint)[1],
                  check_source=point_check_c_source(name, M.point_constraint, int(np.prod(M.point_shape))),
                  params_header=params_c_header(name), params_source=params_c_source(name, "NPAR"))
    source = _SOURCE.format(**fields)
    if warm:   # the loop (and its threaded batch, which the in-process DS calls) before the wrappers
        head = f'#include "{name}_casadi.h"\n'
        source = source.replace(head, head + driver_source(L, f"{name}_warm_", f"{name}_", cold_name=f"{name}_step")
                                + threads_source(L, f"{name}_warm_"), 1)
    return _HEADER.format(**fields), source


def _c_text(funcs, stem: str) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{stem}.c", {"with_header": False})
        for f in funcs:
            gen.add(f)
        return Path(gen.generate(tmp + os.sep)).read_text()


def _declarations(names) -> str:
    """What the C API needs of NAME_casadi.h: each CasADi function and its work sizes."""
    out = ["#ifndef casadi_real\n#define casadi_real double\n#endif\n"
           "#ifndef casadi_int\n#define casadi_int long long int\n#endif\n"]
    for n in names:
        out.append(f"int {n}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);\n"
                   f"int {n}_work(casadi_int *sz_arg, casadi_int* sz_res, casadi_int *sz_iw, casadi_int *sz_w);\n")
    return "".join(out)


def build_library(ds, name: str = PREFIX, flags=None, werror: bool = False, *, layout=None) -> tuple[Path, int]:
    """The evaluator library ``lib<name>.so`` of a DS (or of a bare ``layout``: the in-process
    DS's), from the compile cache: (its path in the cache, how many pieces were compiled).

    Built from pieces (:func:`_pieces` and the C API NAME.c), each its own C file compiled by its
    own gcc process, in parallel (:func:`cdsm_casadi.core._build.compile_objects`), with the flags
    of :func:`piece_flags` (or ``flags`` for every piece). The kernels are compiled once under
    :data:`PREFIX` and renamed for another ``name`` (binutils' ``objcopy``; where it is missing,
    compiled under ``name``); a wrapper's own graphs (``codegen_spec``) under ``name``. Raises
    ``CompilerNotFoundError`` without a compiler, ``CompilationError`` when gcc fails.
    """
    name = _check_name(name)
    if layout is None:
        layout, spec = ds.layout, _spec(ds, name)
        npar, ncurve = ds.param_vector.size, ds.curve.to_vector().size
    else:
        spec, npar = {}, layout.size
        ncurve = BezierCurve.param_size(layout.manifold, layout.n_segments)
    per = piece_flags(layout, spec)
    if flags is not None:
        per = {k: tuple(flags) for k in per}

    def jobs(prefix):
        if not spec:        # the plain DS's: generated once per process (the DS, then its skill)
            return _plain_jobs(layout, prefix, tuple(sorted(per.items())))
        return _jobs(_pieces(layout, spec, prefix), prefix, per)

    def api(names):
        header, source = _api(layout, name, spec, npar, ncurve)
        source = source.replace(f'#include "{name}.h"\n', header, 1).replace(f'#include "{name}_casadi.h"\n',
                                                                             _declarations(names), 1)
        if warm is None:
            return (f"{name}_api", source, per["api"])
        # the warm functions in the C API's file: its rollout loop calls them at every step, and in
        # one file gcc inlines their wrappers (S² 7 × 200 rollout in process: 0.265 ms in two files,
        # 0.25 ms in one, as the library of before)
        text = warm[1] if name == prefix else _c_text(_warm(layout, name), f"{name}_k_warm")
        return (f"{name}_api", text + source, per["api"])

    prefix = PREFIX if not spec else name      # a wrapper's own graphs: compiled under its name
    kernels, names = jobs(prefix)
    warm = next((j for j in kernels if j[0] == f"{prefix}_k_warm"), None)
    kernels = [j for j in kernels if j is not warm]
    names = [name + k[len(prefix):] for k in names]
    objs, n = compile_objects(kernels + [api(names)], werror)       # all at once, in parallel
    if prefix != name:
        moved = [renamed_object(o, prefix, name) for o in objs[:-1]]
        if all(o is not None for o in moved):
            objs = moved + objs[-1:]
        else:                                   # no binutils: the kernels under the name itself
            kernels, _ = jobs(name)
            objs, n2 = compile_objects([j for j in kernels if j[0] != f"{name}_k_warm"] + [api(names)], werror)
            n += n2
    return link_cached(objs, f"lib{name}", LINK_FLAGS), n


def _jobs(pieces: dict, prefix: str, per: dict):
    """(compile jobs (stem, C text, flags), the exported functions' names) of the pieces."""
    return ([(f"{prefix}_k_{k}", _c_text(fs, f"{prefix}_k_{k}"), tuple(per[k])) for k, fs in pieces.items()],
            [f.name() for fs in pieces.values() for f in fs])


@functools.lru_cache(maxsize=8)
def _plain_jobs(layout, prefix: str, per_items: tuple):
    return _jobs(_pieces(layout, {}, prefix), prefix, dict(per_items))


def library(layout, batch: int = BATCH) -> str:
    """The path of the in-process DS's library for ``layout``: the evaluator library of the name
    :data:`PREFIX` (:func:`build_library`), found once per process and cache folder."""
    if batch != BATCH:
        raise ValueError(f"library: the library's batch is {BATCH} points, not {batch}")
    return _library(layout, str(cache_dir()))


@functools.lru_cache(maxsize=None)
def _library(layout, cache: str) -> str:
    return str(build_library(None, PREFIX, layout=layout)[0])


def generate(ds, directory, name: str = "cdsm_ds", flags=None, werror: bool = False,
             compile: bool = True) -> Path:
    """Write NAME.c/.h, NAME_casadi.c/.h, NAME.json (manifest with the current parameters) and,
    when a compiler exists, libNAME.so into ``directory``. Returns the directory.

    ``ds``: a :class:`~cdsm_casadi.extensions.ds.CurveDS`, or a wrapper with the same generation interface
    (``layout``, ``manifold``, ``curve``, ``phase_curve``, ``phase_source``, the gains,
    ``param_vector``, ``extension_request`` and optionally ``codegen_spec(name)``:
    :class:`~cdsm_casadi.extensions.damping.VariableDampingDS`). Only the DS graph's public factories
    (:mod:`cdsm_casadi.symbolic.ds_graph`, :mod:`cdsm_casadi.symbolic.rollout`) are used.

    ``flags``: gcc flags for every piece of the library (default None: each piece its own,
    :func:`piece_flags`). libNAME.so comes from the compile cache (:func:`build_library`: the
    in-process DS of the same layout compiled the same kernels), built from NAME.c and pieces
    with the functions of NAME_casadi.c; compiling NAME.c and NAME_casadi.c together gives the
    same library.

    Without a compiler the sources and manifest are still written and a warning says that
    :func:`cdsm_casadi.load_evaluator` will fall back to in-process CasADi.
    """
    name = _check_name(name)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    L, M = ds.layout, ds.manifold
    spec = _spec(ds, name)
    warm = "step" not in spec
    funcs = [f for fs in _pieces(L, spec, name).values() for f in fs]
    gen = ca.CodeGenerator(f"{name}_casadi.c", {"with_header": True})
    for f in funcs:
        gen.add(f)
    gen.generate(str(out) + "/")
    ncurve = ds.curve.to_vector().size
    header, source = _api(L, name, spec, ds.param_vector.size, ncurve)
    (out / f"{name}.h").write_text(header)
    (out / f"{name}.c").write_text(source)
    per = piece_flags(L, spec) if flags is None else {k: tuple(flags) for k in piece_flags(L, spec)}
    manifest = {"format": FORMAT, "version": VERSION, "name": name, "manifold": manifold_to_dict(M),
                "manifold_name": M.name, "n_segments": L.n_segments,
                "projection_manifold": manifold_to_dict(L.projection_manifold),
                "projection_manifold_name": L.projection_manifold.name,
                "rollout": "warm" if warm else "plain",
                "point_shape": list(M.point_shape), "tangent_shape": list(M.tangent_shape),
                "param_size": int(ds.param_vector.size), "ds_param_size": L.size,
                "curve_size": int(ncurve), "phase_size": L.sizes["phase"],
                "phase": None if ds.phase_curve is None else ds.phase_curve.to_vector().tolist(),
                "phase_source": ds.phase_source,
                "projection": {"grid": L.settings.grid, "grid_extension": L.settings.grid_extension,
                               "newton": L.settings.newton},
                "gains": {"k_tc": ds.k_tc, "k_nc": ds.k_nc, "k_g": ds.k_g, "duration": ds.duration},
                "extension": ds.extension_request, "params": ds.param_vector.tolist(),
                "params_crc32": params_crc32_hex(ds.param_vector),
                "point_check": {"constraint": M.point_constraint, "tol": float(POINT_TOL)},
                "curve": ds.curve.to_dict(), "library": f"lib{name}.so", "flags": list(per["kernels"]),
                "piece_flags": {k: list(v) for k, v in per.items()},
                **spec.get("manifest", {})}
    atomic_write_json(   # no half-written manifest after a crash
        out / f"{name}.json", manifest)
    if not compile:
        return out
    if find_compiler() is None:
        warnings.warn("generate: no C compiler found; wrote the C sources only. load_evaluator() "
                      "will fall back to the in-process CasADi function (slower)")
        return out
    lib, _ = build_library(ds, name, flags=flags, werror=werror)
    copy_library(lib, out / f"lib{name}.so")
    return out


def copy_library(lib: Path, target: Path) -> None:
    """Copy a cached library into a folder (through a temporary name: never half a file there)."""
    tmp = target.with_name(f".{target.name}.{owner_tag()}.tmp")
    shutil.copyfile(lib, tmp)
    os.replace(tmp, target)
