"""phase modulation over the 26 LASA S² shapes: fit time, dense speed-limit check, C latency

For each shape: fit the spatial curve (6 segments), then the minimum-time phase curve (10
segments) under ‖dx/dt‖ ≤ v̄ = 3.0. Reports the phase fit time (the NLP is built once and
reused, its build reported separately), IPOPT iterations, T, the largest relative speed-limit
violation by an independent dense check (central differences of geodesic distances along the
re-timed path, 20 001 times, plus the joints), and the generated-C query latency of the DS
with the phase layer (one library for all shapes, re-targeted with set_curve).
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
import casadi

from ...core._io import atomic_write_text
import cdsm_casadi as cd
from cdsm_casadi.curves.phase import fit_phase


def add_arguments(p):
    p.add_argument("--vmax", type=float, default=3.0)
    p.add_argument("--segments", type=int, default=10)
    p.add_argument("--shapes", nargs="*", default=None)
    p.add_argument("--out", default="results/bench_phase.json")


def _fd_violation(M, curve, ph, v_max, n=20001):
    h = 1e-6 * ph.T
    t = np.linspace(h, ph.T - h, n)
    joints = ph.time_of(np.arange(1, curve.n_segments) / curve.n_segments)
    t = np.concatenate([t, joints])
    v = M.dist(curve(ph(t - h)), curve(ph(t + h))) / (2 * h)
    return float(max(v.max() / v_max - 1.0, 0.0))


def run(args) -> int:
    M = cd.Sphere()
    names = args.shapes or cd.datasets.lasa_s2_names()
    rows, ev = [], None
    tmp = tempfile.mkdtemp()
    t_all = time.perf_counter()
    for i, name in enumerate(names):
        sys.stdout.write(f"\r  [{i + 1:2d}/{len(names)}] {name:<16s}")
        sys.stdout.flush()
        curve = cd.fit_curve(M, cd.datasets.lasa_s2(name), 6, end="mean", trim_rest=0.01)
        t0 = time.perf_counter()
        ph = fit_phase(curve, v_max=args.vmax, n_segments=args.segments)
        t_fit = time.perf_counter() - t0 - ph.info["time_build"]
        viol = _fd_violation(M, curve, ph, args.vmax)
        ds = cd.CurveDS(curve, phase=ph)
        if ev is None:
            ev = ds.generate(Path(tmp) / "phase", name="phase_bench", flags=("-O3",))
        else:
            ev.set_curve(curve, phase=ph)
        X = M.random_point(np.random.default_rng(i), 1000)
        if np.max(np.abs(ev.f_batch(X[:10]) - ds(X[:10]))) > 1e-12:
            raise RuntimeError(f"{name}: generated C disagrees with the symbolic DS")
        best = np.inf
        for _ in range(5):
            t1 = time.perf_counter()
            ev.f_batch(X)
            best = min(best, (time.perf_counter() - t1) / X.shape[0])
        x = X[0]
        tq = np.inf
        for _ in range(3):
            t1 = time.perf_counter()
            for _ in range(3000):
                ev.f(x)
            tq = min(tq, (time.perf_counter() - t1) / 3000)
        rows.append({"shape": name, "fit_time": t_fit, "build_time": ph.info["time_build"],
                     "iterations": ph.info["iterations"], "T": ph.T, "collocation_gap": ph.info["collocation_gap"],
                     "max_violation_rel": viol, "c_query": best, "python_ctypes_query": tq})
    print(f"\r  done: {len(names)} shapes in {time.perf_counter() - t_all:.1f} s" + " " * 20)
    ft = np.array([r["fit_time"] for r in rows])
    print(f"\ncdsm bench phase (v̄ = {args.vmax:g}, {args.segments} phase segments)")
    print(f"{'shape':<18s}{'fit [s]':>9s}{'its':>5s}{'T [s]':>8s}{'gap %':>8s}{'violation':>11s}{'C [µs]':>8s}{'ctypes [µs]':>12s}")
    for r in rows:
        print(f"{r['shape']:<18s}{r['fit_time']:>9.3f}{r['iterations']:>5d}{r['T']:>8.3f}{100 * r['collocation_gap']:>8.3f}"
              f"{r['max_violation_rel']:>11.1e}{r['c_query'] * 1e6:>8.2f}{r['python_ctypes_query'] * 1e6:>12.2f}")
    summary = {"fit_time_median": float(np.median(ft)), "fit_time_max": float(ft.max()),
               "build_time_once": float(max(r["build_time"] for r in rows)),
               "max_violation_rel": float(max(r["max_violation_rel"] for r in rows)),
               "c_query_median_us": float(np.median([r["c_query"] for r in rows]) * 1e6),
               "ctypes_query_median_us": float(np.median([r["python_ctypes_query"] for r in rows]) * 1e6)}
    print(f"\nmedian fit {summary['fit_time_median']:.3f} s, max {summary['fit_time_max']:.3f} s (target median ≤ 0.2 s; "
          f"paper 1.65 ± 0.49 s); NLP build once {summary['build_time_once']:.2f} s")
    print(f"largest speed-limit violation (independent check): {summary['max_violation_rel']:.1e} relative (target ≤ 1e-6)")
    print(f"query with the phase layer: {summary['c_query_median_us']:.2f} µs in C (f_batch ÷ B; target ≤ 5 µs, "
          f"paper 0.39 ms), {summary['ctypes_query_median_us']:.2f} µs from Python via ctypes")
    meta = {"platform": platform.platform(), "cpus": os.cpu_count(), "casadi": casadi.__version__,
            "load": os.getloadavg(), "vmax": args.vmax, "segments": args.segments}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps({"meta": meta, "summary": summary, "rows": rows}, indent=2))
    print(f"wrote {out}")
    return 0
