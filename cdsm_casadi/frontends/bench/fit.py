"""fit all 26 LASA S² shapes (6 segments) and report fit time, IPOPT iterations and residual

What is timed
-------------
* ``build``  the one-time cost of the first fit: building the NLP, generating its C code and
  compiling it with gcc (or loading the library from the disk cache,
  ``$CDSM_CACHE_DIR`` / ``~/.cache/cdsm_casadi``; ``--cold-build`` uses an empty temporary
  cache so gcc really runs). Measured by one warm-up fit on the first shape, reported
  separately and *not* included in the per-shape times.
* ``fit``    per shape, wall time of ``fit_curve(Sphere(), demos, J, end=...)`` with the NLP
  already built: demos in hand (loaded and mapped to S² beforehand) → curve out, i.e.
  validation, Karcher mean and least-squares initial guess, the IPOPT solve and the residual
  evaluation. All 26 shapes have 7 demos × 1000 samples with uniform phases, so one compiled
  NLP serves them all; a shape whose fit had to build again is flagged. With ``--repeat N``
  the median of N fits is reported.
* ``cpu``    the process CPU time of the same fit (``time.process_time``): on a shared,
  loaded machine it shows how much of the wall time is waiting for a core.
* ``ipopt``  ``info["time_solve"]`` (the ``nlpsol`` call alone).

Also per shape: IPOPT iterations and status, mean and RMS geodesic residual (rad) over all
7000 samples. ``--reference`` re-fits a couple of shapes on a subsample (every
``--reference-stride``-th sample) with both the Gauss–Newton default and IPOPT with CasADi's
exact Hessian (slow, uncompiled) and reports the objective difference.

Target: median fit ≤ 0.1 s per shape. The paper reports 1.26 ± 0.16 s per shape (SLSQP,
i7 laptop).

Run: ``cdsm bench fit [--segments 6] [--shapes Angle CShape] [--end mean|free] [--reference]
[--out results/bench_fit.json]``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from cdsm_casadi import FitError, Sphere, fit_curve
from cdsm_casadi.core._io import atomic_write_text
from cdsm_casadi.core.messages import show
from cdsm_casadi.frontends.datasets import lasa_s2, lasa_s2_names
from cdsm_casadi.core._build import cache_dir

TARGET_MEDIAN_S = 0.1
PAPER = {"mean_s": 1.26, "std_s": 0.16, "solver": "SLSQP", "machine": "i7 laptop"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--segments", type=int, default=6, help="Bézier segments J")
    parser.add_argument("--shapes", nargs="+", default=None, metavar="NAME",
                        help="subset of LASA shapes (default: all 26)")
    parser.add_argument("--end", choices=("mean", "free"), default="mean",
                        help="γ(1) fixed at the Karcher mean of the demos' last samples, or free")
    parser.add_argument("--repeat", type=int, default=1,
                        help="fits per shape; the median wall time is reported")
    parser.add_argument("--reference", action="store_true",
                        help="also compare with an exact-Hessian IPOPT solve on a subsample")
    parser.add_argument("--reference-shapes", nargs="+", default=["Angle", "Sshape"],
                        metavar="NAME", help="shapes for --reference")
    parser.add_argument("--reference-stride", type=int, default=10,
                        help="--reference uses every n-th sample of each demo")
    parser.add_argument("--cold-build", action="store_true",
                        help="empty temporary compile cache: the build includes running gcc")
    parser.add_argument("--out", default="results/bench_fit.json", help="JSON output file")


# -- machine ----------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict:
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    try:
        load = os.getloadavg()
    except (AttributeError, OSError):
        load = None
    return {"platform": platform.platform(), "cpu": cpu_model(), "cpu_count": os.cpu_count(),
            "cpu_affinity": affinity, "load_avg_1_5_15": load, "python": platform.python_version(),
            "casadi": ca.__version__, "numpy": np.__version__}


# -- one fit ----------------------------------------------------------------------------------
def _fit(demos, J, end, **kw) -> tuple[dict, float]:
    """(info, wall seconds) of one fit; a FitError becomes a record with its status.

    ``info["cpu_s"]``: process CPU time of the fit (less sensitive than wall time to other
    processes competing for the cores)."""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        curve = fit_curve(Sphere(), demos, n_segments=J, end=end, **kw)
        info, ok = dict(curve.info), True
    except FitError as exc:
        info = dict(exc.curve.info) if exc.curve is not None else {
            "status": exc.status, "iterations": exc.iterations, "residual_mean": exc.residual}
        ok = False
        curve = exc.curve
    wall = time.perf_counter() - t0
    info["cpu_s"] = time.process_time() - c0
    info["ok"] = ok
    info["_curve"] = curve
    return info, wall


def _int(x) -> int:
    return -1 if x is None else int(x)


def _float(x) -> float:
    return float("nan") if x is None else float(x)


def _stats(xs) -> dict:
    xs = [float(x) for x in xs]
    if not xs:
        return {}
    return {"median": statistics.median(xs), "max": max(xs), "min": min(xs),
            "mean": statistics.fmean(xs), "std": statistics.pstdev(xs) if len(xs) > 1 else 0.0}


def _library_files(cache: Path) -> set:
    return {p.name for p in cache.glob("curve_fit_*.so")} if cache.is_dir() else set()


# -- the benchmark ----------------------------------------------------------------------------
def bench_shapes(names, demos_by_name, J, end, repeat) -> tuple[dict, list[dict]]:

    cache = cache_dir()
    before = _library_files(cache)
    warm, warm_wall = _fit(demos_by_name[names[0]], J, end)
    new_libs = sorted(_library_files(cache) - before)
    build = {"shape": names[0], "wall_first_fit_s": warm_wall,
             "time_build_s": float(warm.get("time_build", float("nan"))),
             "compiled_now": bool(new_libs), "new_libraries": new_libs, "cache_dir": str(cache)}
    how = "gcc ran" if new_libs else "library loaded from the disk cache (or already built)"
    print(f"one-time build (warm-up fit on {show(names[0])}): {build['time_build_s']:.3f} s "
          f"[{how}]; that first fit took {warm_wall:.3f} s in all\n", flush=True)

    head = (f"{'':>7} {'shape':<17}{'fit [s]':>9}{'cpu [s]':>9}{'ipopt [s]':>10}{'iter':>6}"
            f"{'resid mean':>12}{'resid rms':>11}  status")
    print(head)
    print("-" * len(head))
    rows = []
    for i, name in enumerate(names, 1):
        walls, infos = [], []
        for _ in range(repeat):
            info, wall = _fit(demos_by_name[name], J, end)
            walls.append(wall)
            infos.append(info)
        info = infos[int(np.argsort(walls)[len(walls) // 2])]
        rebuilt = any(float(x.get("time_build", 0.0)) > 0.0 for x in infos)
        row = {"shape": name, "fit_s": statistics.median(walls), "fit_s_all": walls,
               "cpu_s": float(info["cpu_s"]),
               "ipopt_s": float(info.get("time_solve", float("nan"))),
               "iterations": _int(info.get("iterations")), "status": info.get("status"),
               "ok": bool(info["ok"]), "residual_mean": _float(info.get("residual_mean")),
               "residual_rms": _float(info.get("residual_rms")),
               "objective": _float(info.get("objective")),
               "n_samples": int(info.get("n_samples", 0)), "rebuilt": rebuilt,
               "time_build_s": max(float(x.get("time_build", 0.0)) for x in infos)}
        rows.append(row)
        flag = "" if row["ok"] else "  FAILED"
        flag += "  (rebuilt: time includes a build)" if rebuilt else ""
        print(f"[{i:>2}/{len(names)}] {name:<17}{row['fit_s']:>9.3f}{row['cpu_s']:>9.3f}"
              f"{row['ipopt_s']:>10.3f}"
              f"{row['iterations']:>6}{row['residual_mean']:>12.4f}{row['residual_rms']:>11.4f}"
              f"  {row['status']}{flag}", flush=True)
    return build, rows


def bench_reference(names, demos_by_name, J, end, stride) -> list[dict]:
    """Gauss–Newton (default) vs exact-Hessian IPOPT on every ``stride``-th sample."""
    out = []
    s = np.linspace(0.0, 1.0, 400)
    M = Sphere()
    for name in names:
        demos = [d[::stride] for d in demos_by_name[name]]
        gn, t_gn = _fit(demos, J, end)
        print(f"  {name}: Gauss–Newton done ({t_gn:.2f} s incl. build "
              f"{gn.get('time_build', 0.0):.2f} s); exact Hessian ...", flush=True)
        ex, t_ex = _fit(demos, J, end, hessian="exact")
        dcurve = (float(np.max(M.dist(gn["_curve"](s), ex["_curve"](s))))
                  if gn["_curve"] is not None and ex["_curve"] is not None else float("nan"))
        f_gn, f_ex = float(gn["objective"]), float(ex["objective"])
        r = {"shape": name, "stride": stride, "n_samples": int(gn["n_samples"]),
             "objective_gn": f_gn, "objective_exact": f_ex, "objective_diff": f_gn - f_ex,
             "objective_rel_diff": (f_gn - f_ex) / max(abs(f_ex), 1e-300),
             "max_curve_dist_rad": dcurve,
             "iterations_gn": gn["iterations"], "iterations_exact": ex["iterations"],
             "status_gn": gn["status"], "status_exact": ex["status"],
             "solve_s_gn": gn["time_solve"], "solve_s_exact": ex["time_solve"],
             "build_s_gn": gn["time_build"], "build_s_exact": ex["time_build"],
             "wall_s_gn": t_gn, "wall_s_exact": t_ex}
        out.append(r)
        print(f"  {name:<12} N = {r['n_samples']}: f_GN − f_exact = {r['objective_diff']:+.3e} "
              f"(rel {r['objective_rel_diff']:+.1e}), max curve distance {dcurve:.1e} rad; "
              f"iterations {r['iterations_gn']} vs {r['iterations_exact']}; solve "
              f"{r['solve_s_gn']:.3f} s vs {r['solve_s_exact']:.2f} s (exact build "
              f"{r['build_s_exact']:.2f} s)", flush=True)
    return out


def summarise(rows) -> dict:
    ok = [r for r in rows if r["ok"]]
    return {"n_shapes": len(rows), "n_ok": len(ok),
            "fit_s": _stats(r["fit_s"] for r in ok), "cpu_s": _stats(r["cpu_s"] for r in ok),
            "ipopt_s": _stats(r["ipopt_s"] for r in ok),
            "iterations": _stats(r["iterations"] for r in ok),
            "residual_mean": _stats(r["residual_mean"] for r in ok),
            "residual_rms": _stats(r["residual_rms"] for r in ok)}


def print_summary(summary, build) -> None:
    f, it, rm = summary["fit_s"], summary["iterations"], summary["residual_mean"]
    ip = summary["ipopt_s"]
    print()
    print(f"{summary['n_ok']}/{summary['n_shapes']} shapes converged")
    if not f:
        return
    print(f"fit time      median {f['median']:.3f} s, max {f['max']:.3f} s, "
          f"mean ± std {f['mean']:.3f} ± {f['std']:.3f} s (NLP already built)")
    c = summary["cpu_s"]
    print(f"fit CPU time  median {c['median']:.3f} s, max {c['max']:.3f} s (process time; "
          f"robust to competing load)")
    print(f"IPOPT solve   median {ip['median']:.3f} s, max {ip['max']:.3f} s")
    print(f"iterations    median {it['median']:g}, max {it['max']:g}, min {it['min']:g}")
    print(f"residual mean median {rm['median']:.4f} rad, max {rm['max']:.4f} rad")
    print(f"one-time build {build['time_build_s']:.3f} s "
          f"({'gcc ran' if build['compiled_now'] else 'from the disk cache'}), not included above")
    verdict = "met" if f["median"] <= TARGET_MEDIAN_S else "MISSED"
    print(f"target: median fit ≤ {TARGET_MEDIAN_S} s per shape → {verdict} "
          f"({f['median']:.3f} s)")
    print(f"paper:  {PAPER['mean_s']} ± {PAPER['std_s']} s per shape ({PAPER['solver']}, "
          f"{PAPER['machine']}) → {PAPER['mean_s'] / f['mean']:.0f}× faster on mean "
          f"(different machine)")


def run(args) -> int:
    all_names = lasa_s2_names()
    names = list(args.shapes) if args.shapes else all_names
    unknown = [n for n in names if n not in all_names]
    if unknown:
        raise SystemExit(f"unknown LASA shape(s) {', '.join(unknown)}; valid: {', '.join(all_names)}")
    end = "mean" if args.end == "mean" else None
    J = args.segments
    machine = machine_info()
    print(f"cdsm bench fit: {len(names)} LASA S² shapes, J = {J}, end = {args.end}, "
          f"repeat = {args.repeat}")
    print(f"machine: {machine['cpu']} ({machine['cpu_count']} CPUs, affinity "
          f"{machine['cpu_affinity']}, load {machine['load_avg_1_5_15']}), casadi {machine['casadi']}")
    print(f"target: median fit ≤ {TARGET_MEDIAN_S} s per shape; paper: {PAPER['mean_s']} ± "
          f"{PAPER['std_s']} s ({PAPER['solver']}, {PAPER['machine']})")
    t0 = time.perf_counter()
    print(f"loading {len(names)} shapes ...", end=" ", flush=True)
    demos_by_name = {n: lasa_s2(n) for n in set(names) | (set(args.reference_shapes)
                                                         if args.reference else set())}
    print(f"{time.perf_counter() - t0:.2f} s (not timed below)", flush=True)

    old_cache = os.environ.get("CDSM_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="cdsm_bench_fit_cache_") as tmp:
        if args.cold_build:
            os.environ["CDSM_CACHE_DIR"] = tmp
        try:
            build, rows = bench_shapes(names, demos_by_name, J, end, args.repeat)
            reference = []
            if args.reference:
                print(f"\nreference: exact-Hessian IPOPT (uncompiled) vs Gauss–Newton on every "
                      f"{args.reference_stride}th sample", flush=True)
                reference = bench_reference(args.reference_shapes, demos_by_name, J, end,
                                            args.reference_stride)
        finally:
            if args.cold_build:
                if old_cache is None:
                    os.environ.pop("CDSM_CACHE_DIR", None)
                else:
                    os.environ["CDSM_CACHE_DIR"] = old_cache
    summary = summarise(rows)
    print_summary(summary, build)
    out = {"bench": "fit", "data": "LASA S²", "segments": J, "end": args.end,
           "repeat": args.repeat, "timing": {
               "fit_s": "wall time of fit_curve per shape, NLP already built (demos in hand → "
                        "curve: validation, initial guess, IPOPT, residual); median of repeats",
               "cpu_s": "time.process_time() of the same fit (the median-wall repeat)",
               "ipopt_s": "info['time_solve']: the nlpsol call alone",
               "build": "one warm-up fit on the first shape; its time_build (NLP + C generation "
                        "+ gcc or disk-cache load) is reported separately, not in fit_s"},
           "target": {"median_fit_s_max": TARGET_MEDIAN_S, "paper": PAPER},
           "machine": machine, "build": build, "summary": summary, "shapes": rows,
           "reference": reference}
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=2, default=_json_default) + "\n")
    print(f"\nwrote {path}")
    return 0 if summary["n_ok"] == summary["n_shapes"] else 1


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    sys.exit(run(p.parse_args()))
