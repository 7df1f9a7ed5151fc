"""latency of the generated C evaluator: C loop, ctypes, casadi.external, CasADi VM, rollouts

For the S² DS of a LASA shape (6 segments) and an SE(3) DS (6 segments, synthetic demos):

* single-query latency measured by a C driver loop (clock_gettime around N calls of NAME_f),
  by ``f_batch`` ÷ B, from Python via ctypes (``load_evaluator``), via ``casadi.external`` and
  via the plain CasADi ``Function`` (VM), all in one run and as ratios to the C loop;
* the paper's "computation time trajectory": 7 starts × 200 steps through NAME_rollout, from
  Python (1 thread and parallel) and from a C loop, the latter also with the full projection at
  every step and with the warm start unchecked, with the loop's counters;
* an SPD(6) DS (3 segments, seeded random curve) in a C loop at 15 query points on the curve,
  near it, far and ill-conditioned (JSON ``spd6_query_us``: the median; target ≤ 25 µs);
* where the time goes: the same DS generated with 0 Newton steps and with a coarser grid, and
  the warm step's parts timed in C (Newton evaluation, final evaluation + step, the proximities
  of the whole grid), the global check per warm step (checked − unchecked loop) and how many
  checks had to recompute the whole grid.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
import re

import numpy as np
import casadi as ca
import casadi

from ...core._io import atomic_write_text
from ...core._layout import ROLLOUT_COUNTERS as COUNTERS
from .common import best_time
from cdsm_casadi.evaluators.evaluator import load_casadi_functions
from cdsm_casadi.execution import codegen
import cdsm_casadi as cd
from cdsm_casadi.extensions.ds import ProjectionSettings

_ROLL_DRIVER = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "NAME.h"
#include "NAME_casadi.h"
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
int main(int argc, char** argv) {
  long long n_arg, n_res, n_iw, n_w, st[5]; int i, r, m, b, reps = atoi(argv[1]), B = atoi(argv[3]), n = atoi(argv[4]);
  int modes[3] = {-1, 0, 1};
  NAME_work_sizes(&n_arg, &n_res, &n_iw, &n_w);
  NAME_workspace ws;
  ws.arg = malloc(sizeof(double*) * (n_arg + 1)); ws.res = malloc(sizeof(double*) * (n_res + 1));
  ws.iw = malloc(sizeof(long long) * (n_iw + 1)); ws.w = malloc(sizeof(double) * (n_w + 1));
  int np_ = NAME_param_size(), nx = NAME_point_size();
  double* P = malloc(sizeof(double) * np_); double* X0 = malloc(sizeof(double) * nx * B);
  double* X = malloc(sizeof(double) * nx * B * (n + 1));
  FILE* fp = fopen(argv[2], "rb");
  if (!fp || fread(P, sizeof(double), np_, fp) != (size_t)np_ || fread(X0, sizeof(double), nx * B, fp) != (size_t)(nx * B)) return 2;
  fclose(fp);
  for (m = 0; m < 3; ++m) {
    double best = 1e30;
    for (r = 0; r < reps; ++r) {
      double t0 = now();
      for (b = 0; b < B; ++b) NAME_rollout_opts(X0 + b * nx, P, 0.01, n, modes[m], X + b * nx * (n + 1), 0, 0, &ws);
      t0 = now() - t0; if (t0 < best) best = t0;
    }
    for (i = 0; i < 5; ++i) st[i] = 0;
    for (b = 0; b < B; ++b) NAME_rollout_opts(X0 + b * nx, P, 0.01, n, modes[m], X + b * nx * (n + 1), 0, st, &ws);
    printf("%d %.9f %lld %lld %lld %lld %lld\n", modes[m], best, st[0], st[1], st[2], st[3], st[4]);
  }
  /* the warm step's parts on the first start's first point, at its phase */
  {
    double s, f[64], gh[2], *prox = malloc(sizeof(double) * 4096), acc = 0; int k, K = NAME_n_segments() + 1;
    const double* knots; int OFF_K = 0, npt = nx, ntg = NAME_tangent_size(), seg;
    NAME_f(X0, P, f, &s, 0, &ws);
    ws.arg[0] = X0; ws.arg[1] = P; ws.res[0] = f; ws.res[1] = 0; ws.res[2] = &s; ws.res[3] = 0;
    for (k = 4; k < 8; ++k) ws.res[k] = 0;
    NAME_eval((const double**)ws.arg, ws.res, ws.iw, ws.w, 0);     /* s: the extended phase */
    OFF_K = K * (npt + 2 * ntg); knots = P + OFF_K;
    seg = 0; while (seg < K - 1 && s >= knots[seg + 1]) ++seg;
    const char* names[3] = {"newton", "final", "prox"};
    for (m = 0; m < 3; ++m) {
      double best = 1e30, dt = 0.01;
      for (r = 0; r < 7; ++r) {
        double t0 = now();
        for (i = 0; i < reps * 50; ++i) {
          ws.arg[0] = X0; ws.arg[1] = &s; ws.arg[2] = P + seg * npt; ws.arg[3] = P + K * npt + seg * ntg;
          ws.arg[4] = P + K * (npt + ntg) + seg * ntg; ws.arg[5] = knots + seg; ws.arg[6] = knots + seg + 1;
          ws.arg[7] = P; ws.arg[8] = &dt;
          if (m == 0) { ws.res[0] = gh; ws.res[1] = gh + 1; NAME_newton((const double**)ws.arg, ws.res, ws.iw, ws.w, 0); acc += gh[0]; }
          if (m == 1) { ws.res[0] = f; NAME_final((const double**)ws.arg, ws.res, ws.iw, ws.w, 0); acc += f[0]; }
          if (m == 2) { ws.arg[1] = P; ws.res[0] = prox; NAME_prox((const double**)ws.arg, ws.res, ws.iw, ws.w, 0); acc += prox[3]; }
        }
        t0 = (now() - t0) / (reps * 50); if (t0 < best) best = t0;
      }
      printf("%s %.9f\n", names[m], best);
    }
    fprintf(stderr, "%g\n", acc);
  }
  return 0;
}
"""

_DRIVER = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "NAME.h"
int main(int argc, char** argv) {
  long long n_arg, n_res, n_iw, n_w; int i, reps = atoi(argv[1]);
  NAME_work_sizes(&n_arg, &n_res, &n_iw, &n_w);
  NAME_workspace ws;
  ws.arg = malloc(sizeof(double*) * (n_arg + 1)); ws.res = malloc(sizeof(double*) * (n_res + 1));
  ws.iw = malloc(sizeof(long long) * (n_iw + 1)); ws.w = malloc(sizeof(double) * (n_w + 1));
  int np_ = NAME_param_size(), nx = NAME_point_size(), nt = NAME_tangent_size();
  double* P = malloc(sizeof(double) * np_); double* x = malloc(sizeof(double) * nx);
  double* f = malloc(sizeof(double) * nt); double acc = 0;
  FILE* fp = fopen(argv[2], "rb");
  if (!fp || fread(P, sizeof(double), np_, fp) != (size_t)np_ || fread(x, sizeof(double), nx, fp) != (size_t)nx) return 2;
  fclose(fp);
  struct timespec t0, t1;
  for (i = 0; i < reps / 10; ++i) { NAME_f(x, P, f, 0, 0, &ws); acc += f[0]; }
  clock_gettime(CLOCK_MONOTONIC, &t0);
  for (i = 0; i < reps; ++i) { x[0] += 1e-12; NAME_f(x, P, f, 0, 0, &ws); acc += f[0]; }
  clock_gettime(CLOCK_MONOTONIC, &t1);
  printf("%.6f %g\n", ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / reps / 1e3, acc);
  return 0;
}
"""


def spd_curve(n=6, J=3, scale=0.3, seed=6):
    """The seeded curve of the SPD(6) query row (:func:`~cdsm_casadi.frontends.datasets.random_curve`)."""
    return cd.datasets.random_curve(cd.SPD(n), J=J, scale=scale, seed=seed)


def spd_queries(curve, rng=0):
    """Query points for the SPD row: on the curve, near it (0.05), 0.3 and 1.0 away, κ = 1e3
    around a curve point (each at phases 0.2, 0.5, 0.8)."""
    M, rng = curve.manifold, np.random.default_rng(rng)
    base = curve(np.array([0.2, 0.5, 0.8]))
    out = {"on": base}
    for key, sc in (("near", 0.05), ("mid", 0.3), ("far", 1.0)):
        out[key] = np.stack([M.exp(b, M.random_tangent(b, rng, sc)) for b in base])
    ill = []
    for b in base:
        Q = np.linalg.qr(rng.normal(size=(M.n, M.n)))[0]
        K = (Q * np.logspace(0, -3, M.n)) @ Q.T
        L = np.linalg.cholesky(b)
        ill.append(0.5 * (L @ K @ L.T + (L @ K @ L.T).T))
    out["ill"] = np.stack(ill)
    return out


def _spd_query(n_reps, flags, tmp):
    """The SPD(6) DS query in a C loop at each query point of :func:`spd_queries`."""
    curve = spd_curve()
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0, compile=False)
    d = Path(tmp) / "b_spd6"
    t0 = time.perf_counter()
    ev = ds.generate(d, name="b_spd6", flags=flags)
    build = time.perf_counter() - t0
    flags = codegen.HOT_FLAGS if flags is None else flags
    groups = spd_queries(curve)
    times = iter(_c_loops(d, "b_spd6", ev, np.concatenate(list(groups.values())), n_reps, flags))
    per = {key: [next(times) for _ in X] for key, X in groups.items()}
    allv = np.concatenate([v for v in per.values()])
    return {"label": "SPD(6) (3 segments)", "manifold": "SPD(6)", "segments": 3,
            "generate_s": build, "c_source_mb": sum(p.stat().st_size for p in d.glob("*.c")) / 1e6,
            "c_loop_by_group": {k: [float(t) for t in v] for k, v in per.items()},
            "spd6_query_us": float(np.median(allv) * 1e6), "spd6_query_max_us": float(np.max(allv) * 1e6)}


def add_arguments(p):
    p.add_argument("--shape", default="Angle", help="LASA shape for the S² DS")
    p.add_argument("--out", default="results/bench_codegen.json")
    p.add_argument("--reps", type=int, default=20000)
    p.add_argument("--flags", default="pieces",
                   help="'pieces' (default): each piece of the library its own flags "
                        "(cdsm_casadi.execution.codegen.piece_flags, what cdsm fit and CurveDS build); "
                        "or gcc flags for every piece, e.g. -O3")


def _c_loop(directory, name, ev, x, reps, flags):
    return _c_loops(directory, name, ev, [x], reps, flags)[0]


def _c_loops(directory, name, ev, xs, reps, flags):
    """Seconds per NAME_f call in a C loop at each point of xs (one driver build, linked with
    the evaluator's sources)."""
    src = Path(directory) / f"{name}_driver.c"
    src.write_text(_DRIVER.replace("NAME", name))
    exe = Path(directory) / f"{name}_driver"
    subprocess.run(["gcc", *flags, "-o", str(exe), str(src), str(Path(directory) / f"{name}.c"),
                    str(Path(directory) / f"{name}_casadi.c"), "-lm"], check=True, capture_output=True)
    data = Path(directory) / "input.bin"
    out = []
    for x in xs:
        xv = np.asarray(x, float).T.ravel() if np.asarray(x).ndim == 2 else np.asarray(x, float)
        data.write_bytes(np.concatenate([ev.params, xv]).astype(np.float64).tobytes())
        run = subprocess.run([str(exe), str(reps), str(data)], check=True, capture_output=True, text=True)
        out.append(float(run.stdout.split()[0]) * 1e-6)
    return out


def _c_rollouts(directory, name, ev, X0, flags, n=200, reps=20):
    """C-only 7×200 rollouts by NAME_rollout_opts: full projection, warm unchecked, warm checked;
    and the warm step's parts (s per call)."""
    src = Path(directory) / f"{name}_roll_driver.c"
    src.write_text(_ROLL_DRIVER.replace("NAME", name))
    exe = Path(directory) / f"{name}_roll_driver"
    subprocess.run(["gcc", *flags, "-o", str(exe), str(src), str(Path(directory) / f"{name}.c"),
                    str(Path(directory) / f"{name}_casadi.c"), "-lm"], check=True, capture_output=True)
    data = Path(directory) / "roll_input.bin"
    X0 = np.asarray(X0, float).reshape(len(X0), -1)
    data.write_bytes(np.concatenate([ev.params, X0.ravel()]).astype(np.float64).tobytes())
    out = subprocess.run([str(exe), str(reps), str(data), str(len(X0)), str(n)], check=True,
                         capture_output=True, text=True).stdout.split("\n")
    keys = {"-1": "full", "0": "warm_unchecked", "1": "warm"}
    res = {}
    for line in out:
        f = line.split()
        if f and f[0] in keys:
            res[f"c_rollout_{keys[f[0]]}"] = float(f[1])
            res[f"c_rollout_{keys[f[0]]}_counters"] = dict(zip(COUNTERS, map(int, f[2:7])))
        elif f and f[0] in ("newton", "final", "prox"):
            res[f"c_{f[0]}_eval"] = float(f[1])
    return res


def _measure(label, ds, x, X0, reps, flags, tmp):
    name = "b_" + re.sub(r"[^0-9a-z]+", "_", label.lower())
    d = Path(tmp) / name
    ev = ds.generate(d, name=name, flags=flags)
    flags = codegen.HOT_FLAGS if flags is None else flags
    res = {"label": label, "manifold": ds.manifold.name, "segments": ds.curve.n_segments,
           "sx_nodes": int(ds.function().n_nodes())}
    res["c_loop"] = _c_loop(d, name, ev, x, reps, flags)
    B = 1000
    Xb = np.repeat(np.asarray(x)[None], B, axis=0)
    res["c_batch_per_query"] = best_time(lambda: ev.f_batch(Xb), 5) / B
    res["python_ctypes"] = best_time(lambda: ev.f(x), reps // 4)
    ext = load_casadi_functions(d)["eval"]
    xv = ca.DM(np.asarray(x, float).T.ravel() if np.asarray(x).ndim == 2 else np.asarray(x, float))
    Pd = ca.DM(ev.params)
    res["casadi_external"] = best_time(lambda: ext(xv, Pd), 2000)
    vm = ds.function()
    res["casadi_vm"] = best_time(lambda: vm(xv, Pd), 500)
    workers = ev.parallel_workers
    ev.parallel_workers = 1
    # the minimum of single runs: robust to other load on a shared machine
    res["rollout_7x200"] = best_time(lambda: ev.rollout(X0, 0.01, 200), 1, repeats=30)
    res["rollout_per_step"] = res["rollout_7x200"] / (200 * len(X0))
    ev.parallel_workers = workers
    res["rollout_7x200_threads"] = workers
    res["rollout_7x200_parallel"] = best_time(lambda: ev.rollout(X0, 0.01, 200), 1, repeats=30)
    if ev.manifest.get("rollout") == "warm":
        res.update(_c_rollouts(d, name, ev, X0, flags))
    return res


def run(args) -> int:
    flags = tuple(args.flags.split())
    if flags == ("pieces",):      # the library's own flags; the C-only loops with the hot pieces'
        flags = None
    M = cd.Sphere()
    demos = cd.datasets.lasa_s2(args.shape)
    curve = cd.fit_curve(M, demos, 6, end="mean", trim_rest=0.01)
    X0 = np.stack([d[0] for d in demos])
    x = demos[0][0]
    se3 = cd.SE3(length_scale=0.1)
    sdemos, _ = cd.datasets.se3_demos(n_demos=5, n_samples=200, rng=0, length_scale=0.1)
    scurve = cd.fit_curve(se3, sdemos, 6, end="mean")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = [
            (f"S2 {args.shape}", cd.CurveDS(curve), x, X0),
            (f"S2 {args.shape} newton=0", cd.CurveDS(curve, projection=ProjectionSettings(newton=0)), x, X0),
            (f"S2 {args.shape} grid=8", cd.CurveDS(curve, projection=ProjectionSettings(grid=8)), x, X0),
            ("SE3", cd.CurveDS(scurve), sdemos[0][0], np.stack([d[0] for d in sdemos] + [sdemos[0][5], sdemos[1][5]])),
        ]
        for label, ds, xq, x0 in cases:
            print(f"  {label} ...", flush=True)
            rows.append(_measure(label, ds, xq, x0, args.reps, flags, tmp))
        print("  SPD(6) ...", flush=True)
        spd = _spd_query(max(args.reps // 10, 200), flags, tmp)
    print(f"\ncdsm bench codegen ({'per-piece flags' if flags is None else ' '.join(flags)}; µs per query unless noted)")
    hdr = (f"{'DS':<24s}{'nodes':>7s}{'C loop':>9s}{'C batch':>9s}{'ctypes':>9s}{'external':>10s}{'VM':>9s}"
           f"{'7×200 [ms]':>12s}{'threads':>9s}")
    print(hdr)
    for r in rows:
        print(f"{r['label']:<24s}{r['sx_nodes']:>7d}{r['c_loop'] * 1e6:>9.2f}{r['c_batch_per_query'] * 1e6:>9.2f}"
              f"{r['python_ctypes'] * 1e6:>9.2f}{r['casadi_external'] * 1e6:>10.1f}{r['casadi_vm'] * 1e6:>9.1f}"
              f"{r['rollout_7x200'] * 1e3:>12.3f}{r['rollout_7x200_parallel'] * 1e3:>7.3f} ({r['rollout_7x200_threads']})")
    base = rows[0]
    print(f"\nratios to the C loop (S²): ctypes {base['python_ctypes'] / base['c_loop']:.1f}×, "
          f"casadi.external {base['casadi_external'] / base['c_loop']:.0f}×, VM {base['casadi_vm'] / base['c_loop']:.0f}×")
    print(f"targets: ≤ 3 µs per S² query in C, ≤ 10 µs from Python via ctypes, 7×200 rollout ≤ 1 ms "
          f"(paper: 0.15 ms per query, 3.9 ms per rollout batch)")
    newton = base["c_loop"] - rows[1]["c_loop"]
    print(f"time split (S² query, full projection): Newton steps ≈ {newton * 1e6:.2f} µs, grid + final evaluation ≈ "
          f"{rows[1]['c_loop'] * 1e6:.2f} µs; halving the grid saves {(base['c_loop'] - rows[2]['c_loop']) * 1e6:.2f} µs")
    print("\n7×200 rollouts in a C loop (NAME_rollout_opts, 1 thread) [ms], and the warm step's parts [ns]:")
    print(f"{'DS':<24s}{'full':>8s}{'warm':>8s}{'no check':>10s}{'Newton/step':>13s}{'full steps':>12s}"
          f"{'newton':>8s}{'final':>8s}{'prox (all)':>12s}{'check':>8s}{'full checks':>13s}")
    for r in rows:
        if "c_rollout_warm" not in r:
            continue
        c = r["c_rollout_warm_counters"]
        steps = c["warm"] + c["cold"]
        per_warm = (r["c_rollout_warm"] - c["cold"] * r["c_rollout_full"] / max(steps, 1)) / max(c["warm"], 1)
        check = (r["c_rollout_warm"] - r["c_rollout_warm_unchecked"]) / max(c["warm"], 1)
        r["warm_step_time"], r["check_time"] = per_warm, check
        print(f"{r['label']:<24s}{r['c_rollout_full'] * 1e3:>8.3f}{r['c_rollout_warm'] * 1e3:>8.3f}"
              f"{r['c_rollout_warm_unchecked'] * 1e3:>10.3f}{c['newton'] / max(c['warm'], 1):>13.2f}"
              f"{c['cold']:>12d}{r['c_newton_eval'] * 1e9:>8.0f}{r['c_final_eval'] * 1e9:>8.0f}"
              f"{r['c_prox_eval'] * 1e9:>12.0f}{check * 1e9:>8.0f}{c['full_checks']:>13d}")
    w = rows[0]
    if "c_rollout_warm" in w:
        print(f"S² warm step ≈ {w['warm_step_time'] * 1e9:.0f} ns (of which the global check ≈ {w['check_time'] * 1e9:.0f} ns) "
              f"vs {w['c_rollout_full'] / 1400 * 1e9:.0f} ns with the full projection; 7×200 target ≤ 1 ms: "
              f"{'met' if w['rollout_7x200'] <= 1e-3 else 'NOT met'} from Python ({w['rollout_7x200'] * 1e3:.3f} ms, 1 thread)")
    print(f"\nSPD(6) DS query in C ({spd['segments']} segments, 15 points on/near/far/κ = 1e3): median "
          f"{spd['spd6_query_us']:.1f} µs, max {spd['spd6_query_max_us']:.1f} µs (target ≤ 25 µs); "
          f"generate + gcc {spd['generate_s']:.1f} s, {spd['c_source_mb']:.1f} MB of C")
    meta = {"platform": platform.platform(), "cpus": os.cpu_count(), "casadi": casadi.__version__,
            "python": sys.version.split()[0], "flags": "pieces" if flags is None else list(flags), "load": os.getloadavg()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps({"meta": meta, "rows": rows, "spd6": spd,
                                       "spd6_query_us": spd["spd6_query_us"]}, indent=2))
    print(f"wrote {out}")
    return 0
