"""per-manifold SX node counts and timings of exp, log, dist and transport

For each manifold (Euclidean(3), Sphere(), SO3(), SE3(0.1), and SPD(3), SPD(6) when present) and
each map this measures, on B random points:

* ``nodes``   ``Function.n_nodes()`` of the map's SX Function (one point)
* ``numpy``   the numpy path on a batch of B points, time / B
* ``C``       generated C of ``Function.map(B)`` (serial loop), compiled with ``gcc -O3`` into a
  temporary directory, loaded with ``casadi.external``, one call on B points / B
* ``VM call`` the plain SX Function (CasADi's virtual machine) called from Python on one point
  with DM arguments: per call, Python overhead included
* ``VM map``  the SX virtual machine on a mapped batch, time / point (no Python overhead)

For SPD(6) log it also times the same map with scipy (Cholesky, triangular solves,
``scipy.linalg.logm``) and bare ``logm`` of the whitened matrices, in a Python loop, and prints
the ratios to the generated C. Times are best of ``--repeat`` runs (``time.perf_counter``; the
scipy loops: best 50-point chunk). All numbers go to ``--out`` (JSON). Small-matrix LAPACK
timings are steadier with ``OPENBLAS_NUM_THREADS=1`` (recorded in the JSON).

Run: ``cdsm bench maps [--batch 10000] [--repeat 5] [--out results/bench_maps.json]``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.linalg as sl

import cdsm_casadi
from cdsm_casadi import SE3, SO3, Euclidean, Sphere
from cdsm_casadi.core._io import atomic_write_text
from cdsm_casadi.core.codegen_util import (batch_from_casadi, batch_to_casadi, compile_function,
                                      load_external)

MAPS = ("exp", "log", "dist", "transport")
# argument kinds, base point first
_ARGS = {"exp": ("point", "tangent"), "log": ("point", "point"), "dist": ("point", "point"),
         "transport": ("point", "point", "tangent")}


def bench_manifolds():
    ms = [Euclidean(3), Sphere(), SO3(), SE3(length_scale=0.1)]
    if hasattr(cdsm_casadi, "SPD"):
        ms += [cdsm_casadi.SPD(3), cdsm_casadi.SPD(6)]
    return ms


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", type=int, default=10000, help="points per batch (B)")
    parser.add_argument("--repeat", type=int, default=5, help="best of this many runs")
    parser.add_argument("--vm-calls", type=int, default=200,
                        help="single-point SX VM calls per timing run")
    parser.add_argument("--logm-points", type=int, default=1000,
                        help="points for the scipy.linalg.logm loop (SPD(6) log)")
    parser.add_argument("--only", default=None,
                        help="regular expression: bench only manifolds whose name matches")
    parser.add_argument("--build-dir", default=None,
                        help="keep generated C and shared objects here (default: a temp dir)")
    parser.add_argument("--out", default="results/bench_maps.json", help="JSON output file")


# -- helpers ------------------------------------------------------------------------------------
def _shape(m, kind):
    return tuple(m.point_shape) if kind == "point" else tuple(m.tangent_shape)


def _sym(name, shape):
    return ca.SX.sym(name, *shape) if len(shape) == 2 else ca.SX.sym(name, shape[0])


def _c_name(m) -> str:
    return re.sub(r"\W+", "_", m.name).strip("_")


def sx_function(m, name: str) -> ca.Function:
    shapes = [_shape(m, k) for k in _ARGS[name]]
    syms = [_sym(f"a{i}", s) for i, s in enumerate(shapes)]
    return ca.Function(f"{_c_name(m)}_{name}", syms, [getattr(m, name)(*syms)])


def best_of(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _best_chunked(fn, k: int, repeat: int, chunk: int = 50) -> float:
    """Per-item time of a slow Python loop ``fn(lo, hi)``: best chunk over all repeats.

    Short chunks make the minimum robust to other load on the machine.
    """
    best = np.inf
    for _ in range(repeat):
        for lo in range(0, k, chunk):
            hi = min(k, lo + chunk)
            t0 = time.perf_counter()
            fn(lo, hi)
            best = min(best, (time.perf_counter() - t0) / (hi - lo))
    return best


def _out_shape(f: ca.Function) -> tuple:
    r, c = f.size_out(0)
    return (() if r == 1 else (r,)) if c == 1 else (r, c)


def _to_dm(a, shape):
    return ca.DM(a.reshape(-1, 1)) if len(shape) == 1 else ca.DM(a)


def _samples(m, b, rng):
    x = m.random_point(rng, size=b)
    y = m.random_point(rng, size=b)
    v = m.random_tangent(x, rng, scale=0.5)
    return {"point": [x, y], "tangent": [v]}


def _args_for(name, data):
    x, y = data["point"]
    v = data["tangent"][0]
    return {"exp": (x, v), "log": (x, y), "dist": (x, y), "transport": (x, y, v)}[name]


# -- the benchmark ----------------------------------------------------------------------------
def bench_manifold(m, args, build_root: Path) -> dict:
    b, rep = args.batch, args.repeat
    rng = np.random.default_rng(0)
    data = _samples(m, b, rng)
    funs = {n: sx_function(m, n) for n in MAPS}
    mapped = {n: f.map(f"{f.name()}_map", "serial", b, [], []) for n, f in funs.items()}
    build_dir = build_root / _c_name(m)
    t0 = time.perf_counter()
    so = compile_function(list(mapped.values()), build_dir, name=f"{_c_name(m)}_bench",
                          flags=("-O3",))
    compile_s = time.perf_counter() - t0
    res: dict = {"compile_s": compile_s, "maps": {}}
    n_vm_map = min(b, 1000)
    for name in MAPS:
        f = funs[name]
        shapes = [_shape(m, k) for k in _ARGS[name]]
        arrays = _args_for(name, data)
        fnp = getattr(m, name)
        want = np.asarray(fnp(*arrays))
        t_np = best_of(lambda: fnp(*arrays), rep) / b
        ext = load_external(mapped[name].name(), so)
        dm_batch = [ca.DM(batch_to_casadi(a, s)) for a, s in zip(arrays, shapes)]
        got = batch_from_casadi(ext(*dm_batch), _out_shape(f), b)
        err = float(np.max(np.abs(got - want)))
        t_c = best_of(lambda: ext(*dm_batch), rep) / b
        dm_one = [_to_dm(a[0], s) for a, s in zip(arrays, shapes)]
        k = args.vm_calls

        def vm_loop():
            for _ in range(k):
                f(*dm_one)

        t_vm = best_of(vm_loop, rep) / k
        fvm = f.map(n_vm_map)
        dm_sub = [ca.DM(batch_to_casadi(a[:n_vm_map], s)) for a, s in zip(arrays, shapes)]
        t_vm_map = best_of(lambda: fvm(*dm_sub), rep) / n_vm_map
        res["maps"][name] = {"sx_nodes": int(f.n_nodes()), "numpy_s_per_point": t_np,
                             "c_s_per_point": t_c, "sx_vm_s_per_call": t_vm,
                             "sx_vm_map_s_per_point": t_vm_map, "c_vs_numpy_max_abs_err": err}
    if getattr(m, "n", None) == 6 and type(m).__name__ == "SPD":
        res["scipy_logm"] = _bench_scipy_logm(m, data, args, res["maps"]["log"])
    return res


def _bench_scipy_logm(m, data, args, c_log: dict) -> dict:
    """SPD log with scipy on the same matrices: L logm(L⁻¹ Q L⁻ᵀ) Lᵀ, and bare logm(S)."""

    k = min(args.logm_points, args.batch)
    X, Y = data["point"][0][:k], data["point"][1][:k]
    Ls = [np.linalg.cholesky(x) for x in X]
    Ss = []
    for L, y in zip(Ls, Y):
        z = sl.solve_triangular(L, y, lower=True)
        Ss.append(sl.solve_triangular(L, z.T, lower=True))

    def full_map(lo=0, hi=k):
        out = []
        for x, y in zip(X[lo:hi], Y[lo:hi]):
            L = np.linalg.cholesky(x)
            z = sl.solve_triangular(L, y, lower=True)
            s = sl.solve_triangular(L, z.T, lower=True)
            out.append(L @ np.real(sl.logm(s)) @ L.T)
        return out

    def bare(lo=0, hi=k):
        for s in Ss[lo:hi]:
            sl.logm(s)

    ref = np.stack(full_map())
    err = float(np.max(np.abs(ref - np.asarray(m.log(X, Y)))))
    t_full = _best_chunked(full_map, k, args.repeat)
    t_bare = _best_chunked(bare, k, args.repeat)
    return {"points": k, "scipy_log_map_s_per_point": t_full, "scipy_logm_s_per_point": t_bare,
            "ratio_scipy_map_over_c": t_full / c_log["c_s_per_point"],
            "ratio_scipy_logm_over_c": t_bare / c_log["c_s_per_point"],
            "scipy_vs_numpy_max_abs_err": err}


def _fmt_us(t: float) -> str:
    us = t * 1e6
    return f"{us:.3g}" if us >= 0.1 else f"{us:.2g}"


def print_table(name: str, r: dict, b: int) -> None:
    print(f"\n{name}   (B = {b}, gcc -O3 compile {r['compile_s']:.1f} s; times in µs)")
    head = (f"{'map':<10}{'SX nodes':>9}{'numpy/pt':>11}{'C/pt':>9}{'VM call':>9}"
            f"{'VM map/pt':>11}{'numpy/C':>9}{'|C−np|':>10}")
    print(head)
    print("-" * len(head))
    for mp, d in r["maps"].items():
        print(f"{mp:<10}{d['sx_nodes']:>9}{_fmt_us(d['numpy_s_per_point']):>11}"
              f"{_fmt_us(d['c_s_per_point']):>9}{_fmt_us(d['sx_vm_s_per_call']):>9}"
              f"{_fmt_us(d['sx_vm_map_s_per_point']):>11}"
              f"{d['numpy_s_per_point'] / d['c_s_per_point']:>9.1f}"
              f"{d['c_vs_numpy_max_abs_err']:>10.1e}")
    s = r.get("scipy_logm")
    if s:
        print(f"scipy log map (Cholesky + logm, loop over {s['points']}): "
              f"{_fmt_us(s['scipy_log_map_s_per_point'])} µs/pt = "
              f"{s['ratio_scipy_map_over_c']:.0f}× generated C")
        print(f"bare scipy.linalg.logm: {_fmt_us(s['scipy_logm_s_per_point'])} µs/pt = "
              f"{s['ratio_scipy_logm_over_c']:.0f}× generated C   "
              f"(|scipy − numpy| ≤ {s['scipy_vs_numpy_max_abs_err']:.1e})")


def run(args) -> int:
    ms = bench_manifolds()
    if os.environ.get("OPENBLAS_NUM_THREADS") is None:
        print("note: OPENBLAS_NUM_THREADS is unset; small-matrix LAPACK timings (numpy SPD path, "
              "scipy logm) are steadier with OPENBLAS_NUM_THREADS=1")
    if args.only:
        ms = [m for m in ms if re.search(args.only, m.name)]
    out = {"bench": "maps", "batch": args.batch, "repeat": args.repeat,
           "vm_calls": args.vm_calls, "casadi": ca.__version__, "numpy": np.__version__,
           "machine": {"platform": platform.platform(), "processor": platform.processor(),
                       "python": platform.python_version(), "cpus": os.cpu_count(),
                       "load_avg_1min": os.getloadavg()[0]},
           "env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")},
           "c_flags": ["-O3", "-shared", "-fPIC"], "manifolds": {}}
    with tempfile.TemporaryDirectory(prefix="cdsm_bench_maps_") as tmp:
        root = Path(args.build_dir) if args.build_dir else Path(tmp)
        for m in ms:
            r = bench_manifold(m, args, root)
            out["manifolds"][m.name] = r
            print_table(m.name, r, args.batch)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=2) + "\n")
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
