"""The multi-curve field as one CasADi graph: compiled in process, generated as C.

    F(x; P_1..P_K, H, C) = Σ_i w_i(x) f_i(x; P_i)

Each f_i is a slot's single-curve DS, ``CurveDS.function()`` (x, P) → (f, s̃, σ, π), called on
its slice of the stacked parameters [P_1..P_K]; the slots are the curves, then the bundles' far
curves (:class:`~cdsm_casadi.multi.MultiCurveDS`). The weights are its rule written
symbolically (the same formulas, so the numpy reference and the graph agree to rounding):
w = softmax(−β U), U_i = log(a_i + c_i d_i²) + λ (1 − σ_i)². The slots' parameters, the rule's
numbers ``H`` (:data:`HYPER`) and the per-slot coefficients ``C`` (2 × K: a_i, c_i;
:func:`score_coefficients`) are *inputs*: re-fitted curves, other bundles or other settings
need no recompile. The graph depends only on the manifold and the per-slot layouts (segments
and phase layer of each slot).

The outer graph is MX with one call node per slot: slots of one layout share one SX Function,
so generated C holds each distinct single-curve kernel once (a K-slot library compiles about as
fast as one curve's). ``rollout_block`` is a block of :data:`BLOCK` steps x_{k+1} =
exp_x(dt F(x)) mapped over :data:`BATCH` starts with the full projection of every slot at
every step (the reference); the warm-started loop is :mod:`cdsm_casadi.multi_rollout`.

:func:`generate` writes that C, a JSON manifest and compiles a library; :class:`MultiEvaluator`
(numpy + ctypes; casadi only for :meth:`MultiEvaluator.set_curves`) loads it.

Layer 6 (extensions): C for several curves, on :mod:`cdsm_casadi.multi_rollout` and the DS graph's public factories.
"""
from __future__ import annotations

import ctypes as C
import json
import os
import threading
from pathlib import Path
import dataclasses
import warnings

import numpy as np
import casadi as ca

from . import multi_rollout
from ._layout import from_cols, to_cols
from .curve import BezierCurve
from .grouping import far_curves, resolve_bundles
from .codegen_util import compile_c, generate_c
from ._io import atomic_write_json
from ._layout import PointCheck
from ._layout import rollout_args
from .ds import CurveDS, ProjectionSettings
from .ds_graph import renamed
from ._build import compile_cached
from .codegen_util import CompilerNotFoundError

#: the weight rule's numbers, in the order of the graph's input ``H``
HYPER = ("sharpness", "phase_weight", "lyapunov_width", "k_nc", "k_tc")
BATCH = 8         # points per call of the batch functions (inputs padded)
BLOCK = 25        # rollout steps per call of the rollout block
FORMAT = "cdsm-multi-evaluator/3"   # 2: the warm-started rollout loop; 3: its pruning threshold


def _size(shape) -> int:
    return int(np.prod(shape))


def _shaped(v, shape):
    """Column-major flat symbol → the manifold's point/tangent shape."""
    return v if len(shape) == 1 else v.reshape((shape[0], shape[1]))


def hyper_vector(sharpness, phase_weight, lyapunov_width, k_nc, k_tc) -> np.ndarray:
    """H in :data:`HYPER` order."""
    return np.array([sharpness, phase_weight, lyapunov_width, k_nc, k_tc], dtype=float)


def score_coefficients(n_curves: int, n_far: int, eps: float, reach: float, discount: float) -> np.ndarray:
    """C (2 × (n_curves + n_far)): the score U_i = log(a_i + c_i d_i²) + … of each slot: a curve
    (a, c) = (ε², 1), a far curve (ρ², discount)."""
    a = [eps ** 2] * n_curves + [reach ** 2] * n_far
    c = [1.0] * n_curves + [discount] * n_far
    return np.array([a, c], dtype=float)


def _sq_dist_function(manifold, prefix):
    """SX Function (x, y) → max(d²(x, y), 0), one kernel called once per curve."""
    M = manifold
    npt = _size(M.point_shape)
    x, y = ca.SX.sym("x", npt), ca.SX.sym("y", npt)
    d2 = ca.fmax(M.sq_dist(_shaped(x, M.point_shape), _shaped(y, M.point_shape)), 0)
    return ca.Function(f"{prefix}_sq_dist", [x, y], [d2])


def combine_function(manifold, K: int, prefix: str = "cdsm_multi"):
    """SX Function (F, S, SIG, D2, H, C) → (f, weights, s, sigma, dist, V): the weight rule of
    :class:`cdsm_casadi.multi.MultiCurveDS` on the K single-curve outputs (columns) and the
    squared distances d_i² = d²(x, π_i(x))."""
    M = manifold
    ntg = _size(M.tangent_shape)
    F = ca.SX.sym("F", ntg, K)
    S, SIG, D2 = ca.SX.sym("S", 1, K), ca.SX.sym("SIG", 1, K), ca.SX.sym("D2", 1, K)
    H, Cf = ca.SX.sym("H", len(HYPER)), ca.SX.sym("C", 2, K)
    beta, lam, tau, k_nc, k_tc = (H[i] for i in range(len(HYPER)))
    d2 = D2.T
    sig = SIG.T
    z = -beta * (ca.log(Cf[0, :].T + Cf[1, :].T * d2) + lam * (1 - sig) ** 2)
    e = ca.exp(z - ca.mmax(z))
    w = e / ca.sum1(e)
    Vi = 0.5 * k_nc * d2 + 0.5 * k_tc * (1 - sig) ** 2
    zv = -Vi / tau
    zmax = ca.mmax(zv)
    V = -tau * (zmax + ca.log(ca.sum1(ca.exp(zv - zmax)))) + tau * np.log(K)
    f = ca.mtimes(F, w)
    return ca.Function(f"{prefix}_combine", [F, S, SIG, D2, H, Cf],
                       [f, w, S.T, sig, ca.sqrt(d2), V],
                       ["F", "S", "SIG", "D2", "H", "C"], ["f", "w", "s", "sigma", "dist", "V"])


def build_functions(manifold, kernels, sizes, prefix: str = "cdsm_multi"):
    """The multi-curve Functions for per-curve kernels (``CurveDS.function()`` of each slot) and
    parameter sizes: ``{"f", "batch", "rollout_block"}`` named ``<prefix>_f`` etc.

    * ``f``: (x, P, H, C) → (f, w, s, sigma, dist, V), P the stacked [P_1..P_K]
    * ``batch``: (X (npt × BATCH), P, H, C) → the same, one column per point
    * ``rollout_block``: (X0 (npt × BATCH), P, H, C, dt) → X (npt·BLOCK × BATCH): BLOCK steps
    """
    M = manifold
    K = len(kernels)
    npt, ntg = _size(M.point_shape), _size(M.tangent_shape)
    distinct = {}
    for k in kernels:                    # one renamed Function per distinct kernel
        if id(k) not in distinct:
            distinct[id(k)] = renamed(k, f"{prefix}_curve{len(distinct)}")
    combine = combine_function(M, K, prefix)
    sqd = _sq_dist_function(M, prefix)
    x, P = ca.MX.sym("x", npt), ca.MX.sym("P", int(sum(sizes)))
    H, A = ca.MX.sym("H", len(HYPER)), ca.MX.sym("C", 2, K)
    outs, off = [], 0
    for k, n in zip(kernels, sizes):
        outs.append(distinct[id(k)](x, P[off:off + n]))
        off += n
    cols = [ca.horzcat(*[o[j] for o in outs]) for j in range(3)]
    d2 = ca.horzcat(*[sqd(x, o[3]) for o in outs])
    res = combine(cols[0], cols[1], cols[2], d2, H, A)
    names_out = ["f", "w", "s", "sigma", "dist", "V"]
    f = ca.Function(f"{prefix}_f", [x, P, H, A], res, ["x", "P", "H", "C"], names_out)
    Xs = ca.MX.sym("X", npt, BATCH)
    bres = f.map(f"{prefix}_map", "serial", BATCH, [1, 2, 3], []).call([Xs, P, H, A])
    batch = ca.Function(f"{prefix}_batch", [Xs, P, H, A], bres, ["X", "P", "H", "C"], names_out)
    xs, vs = ca.SX.sym("x", npt), ca.SX.sym("v", ntg)
    expf = ca.Function(f"{prefix}_exp", [xs, vs],
                       [ca.vec(M.exp(_shaped(xs, M.point_shape), _shaped(vs, M.tangent_shape)))])
    dt = ca.MX.sym("dt")
    step = ca.Function(f"{prefix}_step", [x, P, H, A, dt], [expf(x, dt * f(x, P, H, A)[0])])
    x1 = ca.MX.sym("x0", npt)
    traj, xk = [], x1
    for _ in range(BLOCK):
        xk = step(xk, P, H, A, dt)
        traj.append(xk)
    roll1 = ca.Function(f"{prefix}_roll1", [x1, P, H, A, dt], [ca.vertcat(*traj)])
    rmap = roll1.map(f"{prefix}_roll_map", "serial", BATCH, [1, 2, 3, 4], [])
    block = ca.Function(f"{prefix}_rollout_block", [Xs, P, H, A, dt], [rmap(Xs, P, H, A, dt)],
                        ["X0", "P", "H", "C", "dt"], ["X"])
    return {"f": f, "batch": batch, "rollout_block": block}


_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()


def compiled_functions(manifold, layouts, kernels, sizes, compile_c: bool = True) -> dict:
    """:func:`build_functions` compiled once per (manifold, per-curve layouts) and cached on disk
    (``cdsm_casadi._build.compile_cached``); CasADi's VM where ``compile_c`` is False or no
    compiler exists. ``layouts`` is the hashable key (``CurveDS.layout`` of each curve)."""
    key = (manifold, tuple(layouts), bool(compile_c))
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
        funcs = build_functions(manifold, kernels, sizes)
        out = {**funcs, "driver": None}
        if compile_c:
            warm, loop = multi_rollout.sources(manifold, layouts, kernels, sizes,
                                               combine_function(manifold, len(kernels)), "cdsm_multi",
                                               threads=True)
            try:
                # -Bsymbolic, -fno-semantic-interposition: the loop calls this library's
                # functions directly, also where another library with the same names is loaded
                lib = compile_cached(list(funcs.values()) + warm,
                                     f"cdsm_multi_{type(manifold).__name__}_K{len(kernels)}",
                                     flags=("-O3", "-fno-math-errno", "-fno-semantic-interposition",
                                            "-pthread", "-Wl,-Bsymbolic"), extra_source=loop)
                out = {k: lib[f.name()] for k, f in funcs.items()}
                out["driver"] = multi_rollout.MultiDriver(lib["_library"], "cdsm_multi")
            except CompilerNotFoundError:
                warnings.warn("no C compiler found: the multi-curve DS runs in CasADi's virtual machine")
        _CACHE[key] = out
        return out


# -- generated C ---------------------------------------------------------------------------------
_HEADER = """\
/* {name}.h: generated by cdsm-casadi -- multi-curve DS on {manifold}: {n_curves} curves, {n_far} far
 * curve(s), {n_slots} slots (cdsm_casadi.multi.MultiCurveDS).
 *
 * Arrays are double, points/tangent vectors flattened column-major (CasADi's vec):
 *   point {npt} doubles {point_shape}, tangent {ntg} doubles {tangent_shape}
 *   P     {npar} doubles: every slot's DS parameters, stacked ({name}_default_P: as generated;
 *         MultiEvaluator.set_curves computes others)
 *   H     {nh} doubles: the weight rule's numbers {hyper}
 *   C     {nc} doubles: 2 x {n_slots} score coefficients (a_i, c_i), column-major
 * Return value: 0 on success, non-zero on failure. Inputs are NOT checked.
 *
 * Work arrays: allocate once with the sizes from {name}_work_sizes and wrap them in a
 * {name}_workspace; no call allocates memory. A workspace must not be used by two threads at
 * the same time: give each thread its own.
 */
#ifndef {guard}
#define {guard}
#ifdef __cplusplus
extern "C" {{
#endif

typedef struct {{
  const double** arg;   /* n_arg pointers */
  double** res;         /* n_res pointers */
  long long* iw;        /* n_iw integers */
  double* w;            /* n_w doubles */
}} {name}_workspace;

/* Sizes of the work arrays (enough for every call below). */
void {name}_api_work_sizes(long long* n_arg, long long* n_res, long long* n_iw, long long* n_w);

const char* {name}_manifold(void);
int {name}_n_slots(void);
int {name}_point_size(void);
int {name}_tangent_size(void);
int {name}_param_size(void);
const double* {name}_default_P(void);   /* {npar} doubles */
const double* {name}_default_H(void);   /* {nh} doubles */
const double* {name}_default_C(void);   /* {nc} doubles */

/* One query: f (tangent at x; Lie groups: body frame) and the slots' weights ({n_slots}
 * doubles; may be NULL). Every slot's full projection. */
int {name}_query(const double* x, const double* P, const double* H, const double* C, double* f,
                 double* weights, {name}_workspace* ws);

/* n explicit steps x_{{k+1}} = exp_{{x_k}}(dt f(x_k)), X receives n + 1 points (X[0] = x0); every
 * slot's projection warm-started from its last phases and checked against its grid at every
 * step; a slot proven to weigh less than {prune} times the heaviest is left out of a step
 * (cdsm_casadi.multi_rollout). */
int {name}_rollout(const double* x0, const double* P, const double* H, const double* C, double dt,
                   int n, double* X, {name}_workspace* ws);

#ifdef __cplusplus
}}
#endif
#endif
"""

_API_C = """
/* the C API of {name}.h */
#include "{name}.h"
static const double {name}_P_data[{npar}] = {{{P}}};
static const double {name}_H_data[{nh}] = {{{H}}};
static const double {name}_C_data[{nc}] = {{{C}}};
const double* {name}_default_P(void) {{ return {name}_P_data; }}
const double* {name}_default_H(void) {{ return {name}_H_data; }}
const double* {name}_default_C(void) {{ return {name}_C_data; }}
const char* {name}_manifold(void) {{ return "{manifold}"; }}
int {name}_n_slots(void) {{ return {n_slots}; }}
int {name}_point_size(void) {{ return {npt}; }}
int {name}_tangent_size(void) {{ return {ntg}; }}
int {name}_param_size(void) {{ return {npar}; }}

void {name}_api_work_sizes(long long* n_arg, long long* n_res, long long* n_iw, long long* n_w) {{
  long long a, r, i, w, sa, sr, si, sw;
  {name}_work_sizes(&a, &r, &i, &w);
  {name}_f_work(&sa, &sr, &si, &sw);
  if (sa > a) a = sa; if (sr > r) r = sr; if (si > i) i = si; if (sw > w) w = sw;
  *n_arg = a; *n_res = r; *n_iw = i; *n_w = w;
}}

int {name}_query(const double* x, const double* P, const double* H, const double* C, double* f,
                 double* weights, {name}_workspace* ws) {{
  ws->arg[0] = x; ws->arg[1] = P; ws->arg[2] = H; ws->arg[3] = C;
  ws->res[0] = f; ws->res[1] = weights; ws->res[2] = 0; ws->res[3] = 0; ws->res[4] = 0; ws->res[5] = 0;
  return {name}_f(ws->arg, ws->res, ws->iw, ws->w, 0);
}}

int {name}_rollout(const double* x0, const double* P, const double* H, const double* C, double dt,
                   int n, double* X, {name}_workspace* ws) {{
  return {name}_rollout_batch(1, x0, P, H, C, dt, n, {prune}, X, 0, ws->arg, ws->res, ws->iw, ws->w);
}}
"""


def _c_doubles(v) -> str:
    return ", ".join(repr(float(x)) for x in np.asarray(v, dtype=float).ravel())


def generate(mds, directory, name: str = "cdsm_multi", flags=("-O3", "-fno-math-errno"),
             werror: bool = False) -> Path:
    """Write ``directory/name.c`` (the Functions of :func:`build_functions` with prefix ``name``,
    the warm-started loop and the C API of ``directory/name.h``: ``name_query``, ``name_rollout``,
    the generated P, H, C), compile ``directory/name.so`` and write ``directory/name.json`` (the
    manifest: manifold,
    the slots (curves, then far curves) with their segments and parameter sizes, the stacked
    parameters, H, C and the options :meth:`MultiEvaluator.set_curves` needs). Returns the
    manifest's path."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"MultiCurveDS.generate: name must be a C identifier, got {name!r}")
    opts = dict(mds.ds_options)
    for k in ("phase", "projection_manifold"):
        if opts.get(k, "auto" if k == "phase" else None) not in ("auto", None):
            raise ValueError(f"MultiCurveDS.generate: option {k}={opts[k]!r} is not supported by "
                             f"generated evaluators (set_curves could not rebuild it)")
    proj = opts.pop("projection", ProjectionSettings())
    opts.pop("compile", None)
    M = mds.manifold
    kernels = [ds.function() for ds in mds.systems]
    sizes = [int(p.size) for p in mds.parameter_list]
    funcs = build_functions(M, kernels, sizes, prefix=name)
    warm, loop = multi_rollout.sources(M, [ds.layout for ds in mds.systems], kernels, sizes,
                                       combine_function(M, mds.n_slots, name), name)
    directory = Path(directory)
    c_path = generate_c(list(funcs.values()) + warm, directory, name)
    npt, ntg = _size(M.point_shape), _size(M.tangent_shape)
    P = np.concatenate(mds.parameter_list)
    info = dict(name=name, manifold=M.name, n_curves=mds.n_curves, n_far=mds.n_slots - mds.n_curves,
                n_slots=mds.n_slots, npt=npt, ntg=ntg, point_shape=tuple(M.point_shape),
                tangent_shape=tuple(M.tangent_shape), npar=P.size, nh=mds.hyper.size,
                nc=mds.coefficients.size, hyper=", ".join(HYPER), guard=f"{name.upper()}_H",
                prune=repr(mds.effective_prune))
    (directory / f"{name}.h").write_text(_HEADER.format(**info))
    with open(c_path, "a") as fh:        # the warm-started loop and the API, after the functions they call
        fh.write(loop)
        fh.write(_API_C.format(**info, P=_c_doubles(P), H=_c_doubles(mds.hyper),
                               C=_c_doubles(mds.coefficients.T)))
    so_path = directory / f"{name}.so"
    tmp = so_path.with_suffix(f".{os.getpid()}.tmp")
    compile_c(c_path, tmp, flags=tuple(flags), werror=werror)
    os.replace(tmp, so_path)
    manifest = {
        "format": FORMAT, "name": name, "library": so_path.name,
        "manifold": {"name": M.name, "type": type(M).__name__, "repr": repr(M),
                     "point_shape": list(M.point_shape), "tangent_shape": list(M.tangent_shape),
                     "point_constraint": M.point_constraint},
        "n_curves": mds.n_curves, "n_far": mds.n_slots - mds.n_curves, "batch": BATCH, "block": BLOCK,
        "hyper_names": list(HYPER), "rollout_prune": mds.effective_prune,
        "curves": [{"n_segments": int(ds.curve.n_segments), "phase_segments": int(ds.layout.phase_segments),
                    "parameter_size": n, "extension": ext}
                   for ds, n, ext in zip(mds.systems, sizes, mds.slot_extensions)],
        "parameters": np.concatenate(mds.parameter_list).tolist(),
        "H": mds.hyper.tolist(), "C": mds.coefficients.tolist(), "bundles": mds.bundles,
        "far_bundles": mds.far_bundles,
        "multi_options": {"sharpness": mds.sharpness, "eps": mds.eps, "reach": mds.reach,
                          "far_discount": mds.far_discount, "far_segments": mds.far_segments,
                          "curve_extension": mds.curve_extension,
                          "phase_weight": mds.phase_weight, "lyapunov_width": mds.lyapunov_width,
                          "k_tc": mds.k_tc, "k_nc": mds.k_nc, "k_g": mds.k_g},
        "ds_options": {**{k: v for k, v in opts.items() if k in ("duration", "extension", "point_tol")},
                       "projection": dataclasses.asdict(proj)},
    }
    path = directory / f"{name}.json"
    atomic_write_json(path, manifest, indent=1)
    return path


def _addr(a: np.ndarray) -> int:
    """Data address of a writable C-contiguous array (``from_buffer``: cheaper than ``.ctypes``)."""
    return C.addressof(C.c_char.from_buffer(a))


class _CFunction:
    """One generated Function through ctypes, per calling thread: its own work arrays, input
    buffers for the per-call inputs (``copied``: {index: size}), result buffers and the
    pointer arrays, all made once. The other inputs point at the arrays of the evaluator's
    current state (P, H, A), re-bound when the state object changes (``set_curves``)."""

    def __init__(self, lib, sym: str, copied: dict, n_out: list):
        self._f = lib[sym]
        self._f.restype = C.c_int
        self._f.argtypes = [C.c_void_p] * 4 + [C.c_int]
        work = lib[f"{sym}_work"]
        work.restype = C.c_int
        sz = [C.c_longlong() for _ in range(4)]
        work(*[C.byref(v) for v in sz])
        self._sizes = tuple(max(int(v.value), 1) for v in sz)
        self._copied, self._n_out = dict(copied), list(n_out)
        self._local = threading.local()

    def _thread(self):
        n_arg, n_res, n_iw, n_w = self._sizes
        arg, res = (C.c_void_p * n_arg)(), (C.c_void_p * n_res)()
        iw, w = np.zeros(n_iw, dtype=np.int64), np.zeros(n_w)
        ins = {i: np.zeros(n) for i, n in self._copied.items()}
        outs = [np.zeros(n) for n in self._n_out]
        for i, a in ins.items():
            arg[i] = _addr(a)
        for i, r in enumerate(outs):
            res[i] = _addr(r)
        t = self._local.t = [ins, outs, (C.addressof(arg), C.addressof(res), _addr(iw), _addr(w)),
                             None, (arg, res, iw, w)]
        return t

    def __call__(self, state: dict, values: dict) -> list:
        """Run with ``values`` copied into the per-call inputs and ``state`` ({index: array})
        pointed at; returns the calling thread's result buffers (copy before its next call)."""
        try:
            t = self._local.t
        except AttributeError:
            t = self._thread()
        ins, outs, addrs = t[0], t[1], t[2]
        if t[3] is not state:
            arg = t[4][0]
            for i, a in state.items():
                arg[i] = _addr(a)
            t[3] = state          # (keeps the bound arrays alive)
        for i, v in values.items():
            ins[i][:] = v
        if self._f(*addrs, 0) != 0:
            raise RuntimeError("MultiEvaluator: the generated function failed")
        return outs


class MultiEvaluator:
    """A generated multi-curve evaluator (numpy + ctypes): :meth:`f`, :meth:`f_batch`,
    :meth:`rollout`, :meth:`set_curves`. Thread-safe (per-thread work arrays; set_curves swaps
    the parameters in one assignment)."""

    def __init__(self, manifest_path):
        path = Path(manifest_path)
        try:
            man = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"MultiEvaluator: cannot read manifest {path}: {exc}") from None
        if not isinstance(man, dict) or man.get("format") != FORMAT:
            raise ValueError(f"MultiEvaluator: {path} is not a {FORMAT} manifest (found "
                             f"{man.get('format') if isinstance(man, dict) else type(man).__name__!r}: "
                             f"generate it again with this version)")
        try:
            self._load(path, man)
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"MultiEvaluator: manifest {path} lacks or mis-types {exc}") from None

    def _load(self, path, man):
        self.manifest, self.directory = man, path.parent
        self.library_path = str((path.parent / man["library"]).resolve())
        lib = C.CDLL(self.library_path)
        self._lib = lib
        n = man["name"]
        mf = man["manifold"]
        self.point_shape, self.tangent_shape = tuple(mf["point_shape"]), tuple(mf["tangent_shape"])
        self.n_curves = int(man["n_curves"])
        self.n_slots = K = self.n_curves + int(man["n_far"])
        npt, ntg = _size(self.point_shape), _size(self.tangent_shape)
        outs = [ntg, K, K, K, K, 1]
        self._f = _CFunction(lib, f"{n}_f", {0: npt}, outs)
        self._batch = _CFunction(lib, f"{n}_batch", {0: npt * BATCH}, [k * BATCH for k in outs])
        self._block = _CFunction(lib, f"{n}_rollout_block", {0: npt * BATCH, 4: 1}, [npt * BLOCK * BATCH])
        self._check = PointCheck("MultiEvaluator", mf["name"], self.point_shape, mf["point_constraint"],
                                 float(man["ds_options"].get("point_tol", 1e-6)))
        self._state = {1: np.array(man["parameters"], dtype=float), 2: np.array(man["H"], dtype=float),
                       3: np.ascontiguousarray(np.array(man["C"], dtype=float).T).ravel()}
        self._driver = multi_rollout.MultiDriver(self.library_path, n)
        #: the rollout's pruning threshold (the generated DS's effective_prune; 0: every slot)
        self.rollout_prune = float(man["rollout_prune"])

    def _points(self, x, who):
        x = np.asarray(x, dtype=float)
        sh = self.point_shape
        single = x.shape == sh
        xb = x[None] if single else x
        if xb.ndim != 1 + len(sh) or xb.shape[1:] != sh:
            raise ValueError(f"{who}: x must have shape {sh} or (B, {sh}), got {x.shape}")
        return self._check.check(xb, single), single

    def f(self, x) -> np.ndarray:
        """F(x) for one point (point_shape) → tangent vector."""
        x = np.asarray(x, dtype=float)
        if x.shape == self.point_shape and len(self.point_shape) == 1:    # one vector point: fast path
            res = self._f(self._state, {0: self._check.vector(x)})
        else:
            xb, single = self._points(x, "MultiEvaluator.f")
            if not single:
                raise ValueError("MultiEvaluator.f: one point; use f_batch for a batch")
            res = self._f(self._state, {0: to_cols(xb, self.point_shape)[0]})
        if not np.isfinite(res[0]).all():
            raise FloatingPointError("MultiEvaluator.f: non-finite velocity")
        return from_cols(res[0].copy(), self.tangent_shape)

    def f_batch(self, X) -> np.ndarray:
        """F for a batch (B, *point_shape) → (B, *tangent_shape)."""
        xb, _ = self._points(X, "MultiEvaluator.f_batch")
        if xb.shape[0] != np.asarray(X).shape[0] or np.asarray(X).ndim == len(self.point_shape):
            raise ValueError("MultiEvaluator.f_batch: a batch (B, *point_shape)")
        ntg, B = _size(self.tangent_shape), xb.shape[0]
        cols = to_cols(xb, self.point_shape)
        out = np.empty((B, ntg))
        state = self._state
        for i in range(0, B, BATCH):
            chunk = cols[i:i + BATCH]
            nb = chunk.shape[0]
            if nb < BATCH:
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], BATCH - nb, 0)])
            res = self._batch(state, {0: chunk.ravel()})
            out[i:i + nb] = res[0].reshape(BATCH, ntg)[:nb]
        return from_cols(out, self.tangent_shape)

    def rollout(self, x0, dt: float, n_steps: int, warm_start: bool = True) -> np.ndarray:
        """x_{k+1} = exp_x(dt F(x)): x0 (point_shape) → (n_steps + 1, *shape), (B, *shape) →
        (B, n_steps + 1, *shape). Warm-started projections (the C loop of
        :mod:`cdsm_casadi.multi_rollout`, as ``MultiCurveDS.rollout``) by default;
        ``warm_start=False``: the full projection of every curve at every step."""
        dt, n_steps, _ = rollout_args("MultiEvaluator.rollout", dt, n_steps)
        xb, single = self._points(x0, "MultiEvaluator.rollout")
        state, dtv = self._state, np.array([dt])
        if warm_start:
            X = self._driver.rollout(to_cols(xb, self.point_shape), state[1], state[2], state[3], dt, n_steps,
                                     prune=self.rollout_prune)
            if not np.isfinite(X).all():
                raise FloatingPointError("MultiEvaluator.rollout: non-finite state")
            out = from_cols(X.reshape(-1, X.shape[-1]), self.point_shape).reshape(
                (xb.shape[0], n_steps + 1) + self.point_shape)
            return out[0] if single else out

        def block(X):
            return self._block(state, {0: X, 4: dtv})[0]
        traj = block_rollout(block, to_cols(xb, self.point_shape), n_steps)
        out = from_cols(traj, self.point_shape)
        return out[0] if single else out

    def set_curves(self, curves, bundles="auto"):
        """Swap in new curves (as many as compiled, same segments and phase layers per slot).
        The bundles are recomputed (``bundles`` as for MultiCurveDS) and the far curves refitted
        to them (:func:`cdsm_casadi.grouping.far_curves`, as ``far_curves="auto"`` does; the new
        bundles must need as many far curves as compiled); every slot's parameters come from
        ``CurveDS(curve, compile=False).parameters()`` (CasADi's prepare Function; needs casadi).
        The weight rule's numbers are kept. No recompile: same library."""
        curves = list(curves)
        man = self.manifest
        if len(curves) != self.n_curves:
            raise ValueError(f"MultiEvaluator.set_curves: {len(curves)} curves given, compiled for {self.n_curves}")
        mo = man["multi_options"]
        for i, c in enumerate(curves):
            if not isinstance(c, BezierCurve) or c.manifold.name != man["manifold"]["name"] or \
                    list(c.manifold.point_shape) != list(self.point_shape):
                raise ValueError(f"MultiEvaluator.set_curves: curve {i} is not a BezierCurve on "
                                 f"{man['manifold']['name']}")
        goal = np.asarray(curves[0].end_point, dtype=float)
        M = curves[0].manifold
        for i, c in enumerate(curves):
            if not float(M.dist(goal, c.end_point)) <= 1e-6:
                raise ValueError(f"MultiEvaluator.set_curves: curve {i} does not end at curve 0's goal")
        b = resolve_bundles(M, curves, bundles)
        n_far = self.n_slots - self.n_curves
        fb = [g for g in b if len(g) > 1] if n_far else []
        if len(fb) != n_far:
            raise ValueError(f"MultiEvaluator.set_curves: the new curves form {len(fb)} bundles of several "
                             f"curves, compiled for {n_far} far curves")
        slots = curves + far_curves(M, curves, fb, int(mo["far_segments"]))
        dso = dict(man["ds_options"])
        proj = ProjectionSettings(**dso.pop("projection"))
        params = []
        for i, (c, slot) in enumerate(zip(slots, man["curves"])):
            opts = {**dso, "extension": slot["extension"]} if slot.get("extension") is not None else dso
            ds = CurveDS(c, k_tc=mo["k_tc"], k_nc=mo["k_nc"], k_g=mo["k_g"], projection=proj,
                         compile=False, **opts)
            if (c.n_segments, ds.layout.phase_segments) != (slot["n_segments"], slot["phase_segments"]):
                raise ValueError(f"MultiEvaluator.set_curves: slot {i} gets {c.n_segments} segments and a "
                                 f"{ds.layout.phase_segments}-segment phase layer, compiled for "
                                 f"{slot['n_segments']} and {slot['phase_segments']}")
            params.append(ds.parameters())
        Cf = score_coefficients(self.n_curves, n_far, mo["eps"], mo["reach"], mo["far_discount"])
        # one assignment: a concurrent call sees the old state or the new one, whole
        self._state = {1: np.concatenate(params), 2: self._state[2], 3: np.ascontiguousarray(Cf.T).ravel()}


def block_rollout(block, cols, n_steps):
    """Run a rollout block function ``block(X (BATCH·npt,)) → (BATCH·BLOCK·npt,)`` over the starts
    ``cols`` (B, npt) → (B, n_steps + 1, npt)."""
    B, npt = cols.shape
    traj = np.empty((B, n_steps + 1, npt))
    traj[:, 0] = cols
    for b0 in range(0, B, BATCH):
        nb = min(BATCH, B - b0)
        cur = np.ascontiguousarray(np.concatenate([cols[b0:b0 + nb],
                                                   np.repeat(cols[b0 + nb - 1:b0 + nb], BATCH - nb, 0)]))
        done = 0
        while done < n_steps:
            X = np.asarray(block(cur.ravel())).reshape(BATCH, BLOCK, npt)
            take = min(BLOCK, n_steps - done)
            traj[b0:b0 + nb, done + 1:done + 1 + take] = X[:nb, :take]
            cur = np.ascontiguousarray(X[:, BLOCK - 1])
            done += take
    if not np.isfinite(traj.sum()):
        raise FloatingPointError("multi-curve rollout: non-finite state")
    return traj
