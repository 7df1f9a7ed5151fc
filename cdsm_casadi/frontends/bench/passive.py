"""latency of the passive impedance tick (PassiveController): C loop, Python buffers, numpy

The tick of :mod:`cdsm_casadi.extensions.passive` for n = 6 (SE(3) twists) and n = 3:

* in C: a driver loop compiled into the same library as the generated tick
  (``compiled_step``), clock_gettime around N calls, the twist perturbed every call;
* from Python through preallocated buffers (``BufferedFunction``, what the Franka loop of
  ``cdsm_casadi.sim.passive_loop`` calls);
* the library's Python ``PassiveController.step`` without the DS evaluation (its numpy
  formula: the fallback where there is no compiler).

Target (issue 23): ≤ 5 µs a call in C. Prints one table, writes JSON
(``results/bench_passive.json``; fields ``c_loop_us``, ``python_buffered_us``, ``numpy_step_us``
per n).
"""
from __future__ import annotations

import ctypes
import json
import os
import platform
from pathlib import Path

import numpy as np

from ...core._build import BufferedFunction, compile_cached
from ...core._io import atomic_write_text
from ...curves.curve import BezierCurve
from ...extensions.ds import CurveDS
from ...extensions.passive import PARAMS, PassiveController, TankState, passive_step_function
from ...geometry.manifolds import Euclidean
from .common import best_time

_DRIVER = r"""
#include <stdlib.h>
#include <time.h>
double cdsm_passive_bench_NN(long n) {
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    cdsm_passive_bench_step_NN_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    const casadi_real **arg = malloc(sizeof(casadi_real *) * (sz_arg + 1));
    casadi_real **res = malloc(sizeof(casadi_real *) * (sz_res + 1));
    casadi_int *iw = malloc(sizeof(casadi_int) * (sz_iw + 1));
    casadi_real *w = malloc(sizeof(casadi_real) * (sz_w + 1));
    casadi_real v[NN], f[NN], fc[NN], d[NN], T[3 * NN + 5], G[NN * NN], p[NP], F[NN], Tn[3 * NN + 5], info[16];
    casadi_real V = 0.01, dt = 1e-3, kin = 0.1, port = 0.0;
    for (int i = 0; i < NN; ++i) { v[i] = 0.1 + 0.01 * i; f[i] = 0.05; fc[i] = 0.02; d[i] = 1e-4; }
    for (int i = 0; i < 3 * NN + 5; ++i) T[i] = 0.0;
    T[0] = 0.2; T[1] = 1.0; T[4] = 1.0;
    for (int i = 0; i < NN * NN; ++i) G[i] = (i % (NN + 1) == 0) ? 1.0 : 0.0;
    const double params[NP] = PARAMS_INIT;
    for (int i = 0; i < NP; ++i) p[i] = params[i];
    arg[0] = v; arg[1] = f; arg[2] = fc; arg[3] = &V; arg[4] = T; arg[5] = d; arg[6] = &dt;
    arg[7] = G; arg[8] = &kin; arg[9] = &port; arg[10] = p;
    res[0] = F; res[1] = Tn; res[2] = info;
    struct timespec a, b;
    double sink = 0.0;
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (long k = 0; k < n; ++k) {
        v[k % NN] += 1e-12;
        cdsm_passive_bench_step_NN(arg, res, iw, w, 0);
        sink += F[0];
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    free(arg); free(res); free(iw); free(w);
    if (sink != sink) return -1.0;
    return ((b.tv_sec - a.tv_sec) + 1e-9 * (b.tv_nsec - a.tv_nsec)) / n;
}
"""


def _params(n: int) -> np.ndarray:
    # λ1, λ2, s_max, δ, δ_z, E_max, ΔE, ε, k_NC, κ rate: the Franka loop's values
    return np.array([90.0, 90.0, 0.5, 0.05, 1e-2, 1.5, 0.3, 1e-3, 2.0, 2.0])[: len(PARAMS)]


def add_arguments(p):
    p.add_argument("--calls", type=int, default=200_000, help="calls per C timing (default 200000)")
    p.add_argument("--out", default="results/bench_passive.json", help="JSON output")


def run(args) -> int:
    rows = []
    for n in (6, 3):
        fun = passive_step_function(n, f"cdsm_passive_bench_step_{n}")
        params = _params(n)
        src = (_DRIVER.replace("NN", str(n)).replace("NP", str(len(PARAMS)))
               .replace("PARAMS_INIT", "{" + ", ".join(repr(float(v)) for v in params) + "}"))
        built = compile_cached([fun], f"cdsm_passive_bench_{n}", flags=("-O2",), extra_source=src)
        lib = ctypes.CDLL(built["_library"])
        bench = getattr(lib, f"cdsm_passive_bench_{n}")
        bench.restype, bench.argtypes = ctypes.c_double, [ctypes.c_long]
        c_us = 1e6 * min(bench(args.calls) for _ in range(3))
        buf = BufferedFunction(built[fun.name()], fixed={7: np.eye(n), 10: params})
        v = np.full(n, 0.1)
        T = TankState.fresh(0.2, n).vector
        py_us = 1e6 * best_time(lambda: buf(v, v, 0.5 * v, 0.01, T, 1e-4 * v, 1e-3, None, 0.1, 0.0), 20_000)
        ctl = _Terms(n, v)
        tank = ctl.step(np.zeros(n), v, 1e-3, 0.2)[1]
        np_us = 1e6 * best_time(lambda: ctl.step(np.zeros(n), v, 1e-3, tank, delta=1e-4 * v), 2_000)
        rows.append({"n": n, "c_loop_us": c_us, "python_buffered_us": py_us, "numpy_step_us": np_us,
                     "c_target_le_5us": c_us <= 5.0})
    print(f"{'n':>3}{'C loop':>11}{'Python buffers':>16}{'numpy step':>12}")
    for r in rows:
        print(f"{r['n']:>3}{r['c_loop_us']:>8.3f} µs{r['python_buffered_us']:>13.2f} µs{r['numpy_step_us']:>9.1f} µs")
    print("target: ≤ 5 µs a call in C")
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_1min": os.getloadavg()[0]},
           "calls": args.calls, "rows": rows}
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0


class _Terms(PassiveController):
    """The library's Python tick with fixed DS terms (f, f_c, V): the law's own cost."""

    def __init__(self, n, v):
        line = BezierCurve(Euclidean(n), np.zeros((1, n)), np.full((1, n), 0.1), np.full((1, n), 0.2))
        super().__init__(CurveDS(line, k_nc=2.0), 90.0, 90.0, 0.5, 0.2, energy_max=1.5)
        self._terms = (0.5 * v, 0.25 * v, 0.01)

    def split(self, x):
        return self._terms
