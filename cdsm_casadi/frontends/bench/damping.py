"""variable damping: demos → D_s → SPD(6) curve build time, and D(x) f(x) latency in generated C

An SE(3) task with 5 synthetic demos (``datasets.se3_demos``, L_c = 0.1): fit the pose curve
(4 segments), then time what issue 7 adds on top of it, from demos to a ready schedule:
the phase-aligned 6 × 6 covariances in the curve's moving tangent space (50 phases), the
damping matrices D_s = (Σ_s + d I)⁻¹ (scaled to gains ≤ 1), and the log-Euclidean SPD(6)
curve fitted with ``fit_curve`` (4 segments; the NLP's one-time build is reported apart).
Then D(x) f(x) of ``VariableDampingDS`` for SE(3) × SPD(6) through the generated C library:
per query in C (``f_batch`` time ÷ B) and per call from Python via ctypes, beside the plain SE(3)
DS in the same run, and the linear diagonal schedule of the dressing task.
"""
from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ...core._io import atomic_write_text
from .maps import best_of
import cdsm_casadi as cd
from cdsm_casadi.extensions import damping as dm


def add_arguments(p):
    p.add_argument("--repeats", type=int, default=20, help="timed repetitions of the build")
    p.add_argument("--queries", type=int, default=4000)
    p.add_argument("--out", default="results/bench_damping.json")


def _median(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.max(ts))


def run(args) -> int:
    M = cd.SE3(length_scale=0.1)
    demos, _ = cd.datasets.se3_demos(n_demos=5, rng=0, length_scale=0.1, noise=0.05)
    curve = cd.fit_curve(M, demos, n_segments=4, end="mean")
    d = 1e-2

    def build():
        s, D, _ = dm.damping_matrices(curve, demos, d=d, n_phases=50, scale=d)
        return dm.fit_damping_curve(s, D, n_segments=4)

    t0 = time.perf_counter()
    sched = build()                          # first call: loads (or compiles) the fitting NLP
    t_first = time.perf_counter() - t0
    t_nlp_build = sched.info["time_build"]
    t_stats, _ = _median(lambda: dm.damping_matrices(curve, demos, d=d, n_phases=50, scale=d), args.repeats)
    t_build, t_build_max = _median(build, args.repeats)
    sched = build()
    print(f"SE(3), 5 demos × 200 samples, 50 phases: covariances + D_s {1e3 * t_stats:.2f} ms, "
          f"+ SPD(6) curve fit → {1e3 * t_build:.1f} ms median ({1e3 * t_build_max:.1f} max) "
          f"[target ≤ 200 ms: {'met' if t_build <= 0.2 else 'MISSED'}]; "
          f"first call in a process {1e3 * t_first:.0f} ms (NLP build/load {1e3 * t_nlp_build:.0f} ms); "
          f"fit residual (log-Euclidean) {sched.info['residual_mean']:.3g}, IPOPT {sched.info['iterations']} its")

    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=2.0, k_g=8.0)
    rng = np.random.default_rng(1)
    X = np.stack([M.exp(curve(rng.uniform()), rng.normal(scale=0.05, size=6)) for _ in range(args.queries)])
    tmp = Path(tempfile.mkdtemp())
    rows = {}
    for label, obj in (("plain SE(3) DS", ds),
                       ("SE(3) × SPD(6), fitted (log-Euclidean)", dm.VariableDampingDS(ds, sched, threshold=0.05)),
                       ("SE(3) × diag 0.5→2 (dressing)",
                        dm.VariableDampingDS(ds, dm.LinearDiagonalDamping(6, 0.5, 2.0), threshold=0.05))):
        sys.stdout.write(f"  generating {label} ...")
        sys.stdout.flush()
        t0 = time.perf_counter()
        ev = obj.generate(tmp / f"lib{len(rows)}", name=f"bench_vds{len(rows)}", flags=("-O3",))
        t_gen = time.perf_counter() - t0
        err = float(np.max(np.abs(ev.f_batch(X[:50]) - obj(X[:50]))))
        if err > 1e-10:
            raise RuntimeError(f"{label}: generated C disagrees with Python by {err:.3g}")
        c_query = best_of(lambda: ev.f_batch(X), 5) / X.shape[0]
        x = X[0]
        ct = best_of(lambda: [ev.f(x) for _ in range(2000)], 3) / 2000
        dm_call = None
        if hasattr(obj, "schedule"):
            dm_call = best_of(lambda: [ev.damping(x) for _ in range(2000)], 3) / 2000
        rows[label] = {"c_query_us": 1e6 * c_query, "ctypes_f_us": 1e6 * ct,
                       "ctypes_damping_us": None if dm_call is None else 1e6 * dm_call,
                       "sx_nodes": int(obj.function().n_nodes()), "generate_s": t_gen, "max_abs_err": err}
        sys.stdout.write("\r" + " " * 70 + "\r")
    base = rows["plain SE(3) DS"]["c_query_us"]
    print(f"{'evaluator':<42s} {'C/query':>9s} {'ratio':>6s} {'ctypes f':>9s} {'damping()':>10s} {'SX nodes':>9s}")
    for label, r in rows.items():
        dmp = "" if r["ctypes_damping_us"] is None else f"{r['ctypes_damping_us']:.2f} µs"
        print(f"{label:<42s} {r['c_query_us']:7.2f} µs {r['c_query_us'] / base:5.2f}× "
              f"{r['ctypes_f_us']:6.2f} µs {dmp:>10s} {r['sx_nodes']:9d}")
    key = "SE(3) × SPD(6), fitted (log-Euclidean)"
    print(f"D(x) f(x) for SE(3) × SPD(6) in C: {rows[key]['c_query_us']:.2f} µs "
          f"[target ≤ 10 µs: {'met' if rows[key]['c_query_us'] <= 10 else 'MISSED'}]")
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "load": os.getloadavg()[0]},
              "build": {"stats_and_Ds_s": t_stats, "build_median_s": t_build, "build_max_s": t_build_max,
                        "first_call_s": t_first, "nlp_build_s": t_nlp_build,
                        "residual_mean": sched.info["residual_mean"], "iterations": sched.info["iterations"],
                        "target_s": 0.2},
              "latency": rows, "target_c_us": 10.0}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0
