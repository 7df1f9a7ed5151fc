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

``--manifold SPD6`` (or SPD4, SPD5; issue 25) instead times ``fit_curve(SPD(n), demos, 4)`` on
three synthetic demos of 60 samples (``spd_demos(n, 3, 60, rng=0)``), each fit in a fresh Python
process: ``spd<n>_fit_first_s`` with an empty compile cache (NLP build, C generation, gcc, solve),
``spd<n>_fit_repeat_s`` in a new process on the warm cache (the libraries loaded through their
index, then the solve; median of ``--repeat``), ``spd<n>_fit_repeat_inprocess_s`` a second fit in
the same process; also the generated C's size. Targets: first ≤ 30 s, repeat ≤ 1 s (before:
the inlined NLP's 255 MB of C, gcc not done after 15 min).

Run: ``cdsm bench fit [--segments 6] [--shapes Angle CShape] [--end mean|free] [--reference]
[--out results/bench_fit.json]``; ``cdsm bench fit --manifold SPD6 [--repeat 3]
[--out results/bench_fit_spd6.json]``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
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
#: ``--manifold SPD<n>``: first fit (empty cache) and repeat (new process, warm cache) targets
SPD_TARGETS = {"first_s_max": 30.0, "repeat_s_max": 1.0}
PAPER = {"mean_s": 1.26, "std_s": 0.16, "solver": "SLSQP", "machine": "i7 laptop"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--manifold", choices=("S2", "SPD4", "SPD5", "SPD6"), default="S2",
                        help="S2: the LASA shapes; SPD<n>: three synthetic SPD(n) demos of 60 samples, "
                             "first fit on an empty cache and repeats, each in a fresh process")
    parser.add_argument("--segments", type=int, default=None, help="Bézier segments J (default 6; SPD: 4)")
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


# -- SPD(n) (issue 25) ------------------------------------------------------------------------
_SPD_FIT = """
import json, sys, time
t0 = time.perf_counter()
import cdsm_casadi as cd
from cdsm_casadi.frontends.datasets import spd_demos
n, J, k = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
demos, _ = spd_demos(n, n_demos=3, n_samples=60, rng=0)
t_import = time.perf_counter() - t0
fits, builds, solves = [], [], []
for _ in range(k):
    t1 = time.perf_counter()
    c = cd.fit_curve(cd.SPD(n), demos, J)
    fits.append(time.perf_counter() - t1)
    builds.append(c.info["time_build"])
    solves.append(c.info["time_solve"])
print(json.dumps({"fits_s": fits, "import_s": t_import, "status": c.info["status"],
                  "iterations": c.info["iterations"], "residual_mean": c.info["residual_mean"],
                  "time_build": builds[0], "time_solve": solves[0], "builds_s": builds, "solves_s": solves}))
"""


def _spd_fit_process(n, J, k, cache) -> dict:
    """One fresh Python process fitting k times on ``cache``: its JSON record."""
    env = dict(os.environ, CDSM_CACHE_DIR=str(cache))
    t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run([sys.executable, "-c", _SPD_FIT, str(n), str(J), str(k)], env=env,
                         capture_output=True, text=True, check=False)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if out.returncode != 0:
        raise SystemExit(f"cdsm bench fit: the SPD({n}) fit process failed:\n{out.stderr[-2000:]}")
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["process_s"] = time.perf_counter() - t0
    # CPU seconds of the process and its gcc runs: what a busy machine's wall time hides
    rec["process_cpu_s"] = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return rec


def run_spd(args) -> int:
    n = int(args.manifold[3:])
    J = args.segments or 4
    repeat = max(1, args.repeat)
    machine = machine_info()
    print(f"cdsm bench fit --manifold {args.manifold}: fit_curve(SPD({n}), 3 demos × 60 samples, {J}), "
          f"each fit in a fresh process")
    print(f"machine: {machine['cpu']} ({machine['cpu_count']} CPUs, load {machine['load_avg_1_5_15']}), "
          f"casadi {machine['casadi']}")
    with tempfile.TemporaryDirectory(prefix="cdsm_bench_fit_spd_") as tmp:
        first = _spd_fit_process(n, J, 2, tmp)
        sources = {p.name: p.stat().st_size for p in Path(tmp).glob("*.c")}
        lines = sum(sum(1 for _ in open(Path(tmp) / name, "rb")) for name in sources)
        repeats = [_spd_fit_process(n, J, 1, tmp) for _ in range(repeat)]
    key = f"spd{n}"
    rep = [r["fits_s"][0] for r in repeats]
    summary = {f"{key}_fit_first_s": first["fits_s"][0],
               f"{key}_fit_first_build_s": first["time_build"],
               f"{key}_fit_repeat_s": statistics.median(rep),
               f"{key}_fit_repeat_solve_s": statistics.median(r["time_solve"] for r in repeats),
               f"{key}_fit_repeat_inprocess_s": first["fits_s"][1],
               f"{key}_fit_first_process_cpu_s": first["process_cpu_s"],
               "c_bytes": sum(sources.values()), "c_lines": lines, "status": first["status"],
               "iterations": first["iterations"], "residual_mean": first["residual_mean"]}
    print(f"first fit (empty cache): {summary[key + '_fit_first_s']:.1f} s (build {first['time_build']:.1f} s: "
          f"NLP, {lines} lines of C in {len(sources)} libraries, gcc; target ≤ {SPD_TARGETS['first_s_max']:.0f} s); "
          f"its process and gcc: {first['process_cpu_s']:.1f} CPU s")
    print(f"repeat (new process, warm cache): {summary[key + '_fit_repeat_s']:.2f} s median of {repeat} "
          f"(solve {summary[key + '_fit_repeat_solve_s']:.2f} s; target ≤ {SPD_TARGETS['repeat_s_max']:.0f} s); "
          f"same process: {summary[key + '_fit_repeat_inprocess_s']:.2f} s")
    print(f"IPOPT: {first['status']}, {first['iterations']} iterations, mean residual {first['residual_mean']:.4f}")
    out = {"bench": "fit", "manifold": args.manifold, "data": f"spd_demos({n}, 3, 60, rng=0)",
           "segments": J, "repeat": repeat, "machine": machine, "target": SPD_TARGETS,
           "timing": {"first": "fit_curve in a fresh process on an empty cache (NLP, C, gcc, solve)",
                      "repeat": "fit_curve in a fresh process on the warm cache (index load, solve)",
                      "repeat_inprocess": "a second fit_curve in the first process (solver cached)"},
           "summary": summary, "first": first, "repeats": repeats}
    path = Path(args.out if args.out != "results/bench_fit.json" else f"results/bench_fit_{key}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=2, default=_json_default) + "\n")
    print(f"\nwrote {path}")
    ok = first["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    return 0 if ok else 1


def run(args) -> int:
    if getattr(args, "manifold", "S2") != "S2":
        return run_spd(args)
    if args.segments is None:
        args.segments = 6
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
