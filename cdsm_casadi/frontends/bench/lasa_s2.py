"""the paper's Table I on LASA S²: fit, DS accuracy, success, timings (the main job)

For each of the 26 unimodal LASA shapes on S²: fit 6 segments with ``fit_curve``'s defaults
(end at the demos' mean goal; the defaults trim each demo's rest at the start and keep its
timing as the curve's ``timing``), build the DS with its defaults and the paper's gains
(k_NC = 3, k_TC = 1, k_g = 8) and measure as the paper's section 6-A:

* trajectory distance, from each demo's first point, 100 steps of dt = 1/(I−1):
  - spatial: mean over the 100 rollout points (k = 1..100) of the geodesic distance to the
    nearest sample of the closest demo (the paper's magnitude);
  - time-aligned: mean of d(x_k, demo_k) for the closest demo (LASA demos differ in timing, so
    no single DS gets this near zero); compared with the fit's own time-aligned residual
    d(γ(σ(k/(I−1))), demo_k) over the same samples (σ: the curve's timing, the identity without one);
* path distance: from x₀ = exp_{x_g}(log_{x_g}(x₀ⁱ) + δ), δ ~ U[−1, 1)² in the goal's tangent
  plane (one per demo, fixed seed), 200 steps of dt = 0.01: mean over all trajectory points of
  the geodesic distance to the nearest demo sample;
* success: share of those runs with d(x(T), x_g) ≤ 0.2; both also for ``EXTRA_DRAWS`` more
  draws of δ (other seeds), to show how much the figure owes to one draw;
* trajectory computation time: wall time of the batch of 7 rollouts (200 steps) by
  ``CurveDS.rollout`` (compiled C, warm-started projections checked at every step; the best of
  ``TIMING_REPEATS`` runs, and their median): on one thread, and split over up to 4 threads
  (``rollout_threads``, POSIX threads in C), beside the same batch with the full projection at
  every step;
* fit time (demos to DS ready, per shape: the median and its spread over shapes) and query
  latency (one f(x) from Python). One-time costs (building and compiling the fitting NLP,
  loading IPOPT, compiling or loading the DS library) are measured by a warm-up fit before the
  shapes and reported on their own line, with any NLP built later for another sample layout.

Harder case (not in the paper): starts on a 35 × 35 (θ, φ) grid over the whole sphere (the
PUMA stability protocol), convergence rate and time to converge, with starts on or within
0.05 rad of the cut locus of the curve's distance field reported separately.

Several curves (issue 14): ``--curves one,each,groups`` (any of them, comma-separated; ``one``,
the default, is this benchmark) and ``--multimodal`` (adds ``Multi_Models_1..4``) run
:mod:`cdsm_casadi.frontends.bench.multi` instead, with these shapes, random starts, segments, grid and
output folder (``results/lasa_s2_curves`` when ``--out`` is left at its default): the table for
each variant side by side, with whole-sphere convergence, query latency and the 7 × 200 rollout
time per variant, and PNGs per shape. ``--s2-files FILE ...`` runs that table on S² files of the
PUMA / LieFlows format (:func:`cdsm_casadi.frontends.datasets.load_s2_txt`; one row per file,
named by its stem, the goal the files' mean last sample) instead of the LASA shapes.
"""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import casadi

from ...core._io import atomic_write_text
from ...geometry.manifolds import Sphere
from .common import EXTRA_DRAWS, GOAL, SUCCESS_RADIUS, best_time, sphere_grid
from .common import nearest_dist as _nearest_dist
from .common import tangent_xy as _tangent_xy
from .fit import cpu_model
import cdsm_casadi as cd
from .multi import run_lasa_s2

PAPER = {  # Table I of the paper (mean ± std over shapes)
    "CDSM (paper)": {"traj": (0.0042, 0.0087), "path": (0.0339, 0.1292), "success": 1.0,
                     "traj_time": (0.0039, 0.0006), "fit_time": (1.26, 0.16)},
    "Lieflows": {"traj": (0.0131, 0.0072), "path": (0.0869, 0.5574), "success": 0.81,
                 "traj_time": (0.5157, 0.0281), "fit_time": (1324.85, 8.47)},
    "PUMA": {"traj": (0.0112, 0.0044), "path": (0.0982, 0.2092), "success": 1.0,
             "traj_time": (0.0562, 0.0111), "fit_time": (204.03, 10.63)},
}
CUT_BAND = 0.05
TIMING_REPEATS = 100
TARGET_TRAJ_TIME = 0.39e-3      # issue 4: 10× below the paper's 3.9 ms


def add_arguments(p):
    p.add_argument("--shapes", nargs="*", default=None, help="subset of shape names (default: all 26)")
    p.add_argument("--segments", type=int, default=6)
    p.add_argument("--out", default="results/lasa_s2", help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grid", type=int, default=35, help="(θ, φ) grid size of the whole-sphere test (0: skip)")
    p.add_argument("--grid-steps", type=int, default=400, help="steps (dt = 0.01) of the whole-sphere test")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--curves", default="one",
                   help="one (default: this table) or variants, comma-separated, side by side: one (one "
                        "curve, CurveDS), each (a curve per demo), groups (a curve per group_demos group; "
                        "MultiCurveDS)")
    p.add_argument("--multimodal", action="store_true",
                   help="add LASA Multi_Models_1..4 (runs the several-curves table, as --curves does)")
    p.add_argument("--multi-segments", type=int, default=12,
                   help="segments per curve of the each / groups variants")
    p.add_argument("--s2-files", nargs="+", default=None, metavar="FILE",
                   help="S² demo files of the PUMA / LieFlows format (datasets.load_s2_txt) instead of the LASA "
                        "shapes: the several-curves table on them (with --curves), one row per file")


def _progress(i, n, name, t0):
    el = time.perf_counter() - t0
    sys.stdout.write(f"\r  [{i + 1:2d}/{n}] {name:<14s} {el:6.1f} s")
    sys.stdout.flush()


def near_cut_locus(ds, X, band=CUT_BAND, n_dirs=6):
    """Starts whose projection jumps within ``band`` rad: on or near the cut locus."""
    M = Sphere()
    e0 = ds.evaluate(X)["pi"]
    near = np.zeros(X.shape[0], dtype=bool)
    rng = np.random.default_rng(1)
    for _ in range(n_dirs):
        v = M.to_tangent(X, rng.normal(size=X.shape))
        v *= band / np.linalg.norm(v, axis=1, keepdims=True)
        e = ds.evaluate(M.exp(X, v))["pi"]
        # a continuous projection moves by at most ~band·(1 + curvature); a jump is far larger
        near |= M.dist(e, e0) > 4 * band
    return near


def run_shape(name, J, rng, grid_pts, grid_steps, plots_dir=None, draws=(), timing_repeats=TIMING_REPEATS):
    M = cd.Sphere()
    demos = cd.datasets.lasa_s2(name)
    t0 = time.perf_counter()
    curve = cd.fit_curve(M, demos, n_segments=J, end="mean")
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0)
    t_fit = time.perf_counter() - t0
    build = curve.info["time_build"]
    all_samples = np.concatenate(demos)
    I = demos[0].shape[0]
    X0 = np.stack([d[0] for d in demos])

    # trajectory distance
    R = ds.rollout(X0, 1.0 / (I - 1), 100)[:, 1:]                 # (7, 100, 3)
    spatial, aligned = [], []
    for r in R:
        sp = [np.mean(_nearest_dist(r, d)) for d in demos]
        al = [np.mean(M.dist(r, d[1:101])) for d in demos]
        spatial.append(min(sp))
        aligned.append(min(al))
    s_k = np.arange(1, 101) / (I - 1)
    g_k = curve(s_k if curve.timing is None else curve.timing(s_k))      # the curve at the demos' times
    fit_aligned = [np.mean(M.dist(g_k, d[1:101])) for d in demos]

    # path distance and success from randomised starts
    delta = rng.uniform(-1.0, 1.0, size=(len(demos), 2))
    v = M.log(GOAL, X0) + np.c_[delta, np.zeros(len(demos))]
    Xr = M.exp(GOAL, v)
    ds.rollout(Xr, 0.01, 200)                                      # warm
    t_full = t_par = np.inf
    runs = []
    threads = min(4, os.cpu_count() or 1)
    for _ in range(timing_repeats):
        ds.rollout_threads = 1
        t1 = time.perf_counter()
        Rr = ds.rollout(Xr, 0.01, 200)
        runs.append(time.perf_counter() - t1)
        t1 = time.perf_counter()
        ds.rollout(Xr, 0.01, 200, warm_start=False)
        t_full = min(t_full, time.perf_counter() - t1)
        ds.rollout_threads = threads
        t1 = time.perf_counter()
        ds.rollout(Xr, 0.01, 200)
        t_par = min(t_par, time.perf_counter() - t1)
    ds.rollout_threads = 1
    t_traj, t_traj_median = min(runs), float(np.median(runs))
    path = np.mean(_nearest_dist(Rr.reshape(-1, 3), all_samples))
    final = M.dist(Rr[:, -1], GOAL)
    success = float(np.mean(final <= SUCCESS_RADIUS))
    # the same protocol with other draws of δ: how much the figure owes to one draw
    path_draws, success_draws = [], []
    for r2 in draws:
        d2 = r2.uniform(-1.0, 1.0, size=(len(demos), 2))
        R2 = ds.rollout(M.exp(GOAL, M.log(GOAL, X0) + np.c_[d2, np.zeros(len(demos))]), 0.01, 200)
        path_draws.append(float(np.mean(_nearest_dist(R2.reshape(-1, 3), all_samples))))
        success_draws.append(float(np.mean(M.dist(R2[:, -1], GOAL) <= SUCCESS_RADIUS)))
    t_query = best_time(lambda: ds(X0[0]), 5000)

    res = {"shape": name, "fit_time": t_fit - build, "fit_build_time": build,
           "fit_solve_time": curve.info["time_solve"], "ipopt_iterations": curve.info["iterations"],
           "fit_residual_mean": curve.info["residual_mean"],
           "traj_spatial": float(np.mean(spatial)), "traj_time_aligned": float(np.mean(aligned)),
           "fit_time_aligned_residual": float(np.mean(fit_aligned)),
           "path_distance": float(path), "success": success,
           "path_distance_draws": path_draws, "success_draws": success_draws, "final_dist_max": float(final.max()),
           "traj_comp_time": t_traj, "traj_comp_time_median": t_traj_median,
           "traj_comp_time_full_projection": t_full,
           "traj_comp_time_parallel": t_par, "traj_comp_time_threads": threads, "query_latency": t_query}

    if grid_pts is not None:
        Xg = grid_pts
        near = near_cut_locus(ds, Xg)
        t2 = time.perf_counter()
        Rg = ds.rollout(Xg, 0.01, grid_steps)
        dg = M.dist(Rg, GOAL)                                      # (N, steps+1)
        conv = dg[:, -1] <= SUCCESS_RADIUS
        hit = dg <= SUCCESS_RADIUS
        t_conv = np.where(hit.any(1), hit.argmax(1) * 0.01, np.nan)
        res.update({
            "grid_n_starts": int(Xg.shape[0]), "grid_n_near_cut": int(near.sum()),
            "grid_conv_rate": float(conv.mean()),
            "grid_conv_rate_off_cut": float(conv[~near].mean()) if (~near).any() else float("nan"),
            "grid_conv_rate_near_cut": float(conv[near].mean()) if near.any() else float("nan"),
            "grid_time_to_converge_median": float(np.nanmedian(t_conv)) if conv.any() else float("nan"),
            "grid_time_to_converge_max": float(np.nanmax(t_conv)) if conv.any() else float("nan"),
            "grid_sim_wall_time": time.perf_counter() - t2,
        })
    if plots_dir is not None:
        _plots(plots_dir, name, curve, ds, demos, Xr, Rr)
    return res


def _plots(out, name, curve, ds, demos, Xr, Rr):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    ax = axes[0]
    for d in demos:
        xy = _tangent_xy(d)
        ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", alpha=0.35, lw=1)
    g = _tangent_xy(curve(np.linspace(0, 1, 600)))
    bp = _tangent_xy(curve.base_points)
    ax.plot(g[:, 0], g[:, 1], color="k", lw=2, label="fitted curve γ")
    ax.plot(bp[:, 0], bp[:, 1], "o", color="tab:red", label="segment base points")
    ax.set_title(f"{name}: curve fit (log map at the goal)")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax = axes[1]
    for d in demos:
        xy = _tangent_xy(d)
        ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", alpha=0.25, lw=1)
    for r in Rr:
        xy = _tangent_xy(r)
        ax.plot(xy[:, 0], xy[:, 1], color="tab:orange", lw=1.5)
    x0 = _tangent_xy(Xr)
    ax.plot(x0[:, 0], x0[:, 1], "x", color="tab:orange", label="random starts")
    ax.plot(0, 0, "*", color="k", ms=12, label="goal")
    ax.set_title("DS rollouts (200 × 0.01 s)")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(out) / f"{name}_fit_rollouts.png", dpi=110)
    plt.close(fig)


def _vector_field_plot(out, name):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    M = cd.Sphere()
    demos = cd.datasets.lasa_s2(name)
    curve = cd.fit_curve(M, demos, 6, end="mean")
    ds = cd.CurveDS(curve)
    u = np.linspace(-1.3, 1.3, 27)
    U, V = np.meshgrid(u, u)
    tang = np.stack([U.ravel(), V.ravel(), 0 * U.ravel()], axis=1)
    X = M.exp(GOAL, tang)
    F = ds(X)
    # push the field forward to the log-map chart at the goal (finite difference)
    h = 1e-4
    dxy = (_tangent_xy(M.exp(X, h * F)) - _tangent_xy(X)) / h
    fig, ax = plt.subplots(figsize=(6.5, 6))
    ax.quiver(U.ravel(), V.ravel(), dxy[:, 0], dxy[:, 1], np.linalg.norm(dxy, axis=1), cmap="viridis",
              angles="xy", scale_units="xy", scale=12, width=0.003)
    for d in demos:
        xy = _tangent_xy(d)
        ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", alpha=0.3, lw=1)
    g = _tangent_xy(curve(np.linspace(0, 1, 600)))
    ax.plot(g[:, 0], g[:, 1], color="k", lw=2)
    ax.set_aspect("equal")
    ax.set_title(f"{name}: DS vector field on S² (log map at the goal)")
    fig.tight_layout()
    fig.savefig(Path(out) / f"{name}_vector_field.png", dpi=110)
    plt.close(fig)


def _fmt_ms(vals):
    vals = 1e3 * np.asarray(vals, dtype=float)
    return f"{np.nanmean(vals):.3f} ± {np.nanstd(vals):.3f}"


def _fmt(vals):
    vals = np.asarray(vals, dtype=float)
    return f"{np.nanmean(vals):.4f} ± {np.nanstd(vals):.4f}"


def run(args) -> int:
    if (str(getattr(args, "curves", "one")).strip() != "one" or getattr(args, "multimodal", False)
            or getattr(args, "s2_files", None)):
        return run_lasa_s2(args)
    names = args.shapes or cd.datasets.lasa_s2_names()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plots = None if args.no_plots else out
    rng = np.random.default_rng(args.seed)
    grid = sphere_grid(args.grid) if args.grid > 0 else None
    print(f"cdsm bench lasa-s2: {len(names)} shapes, {args.segments} segments, k_NC=3, k_TC=1, k_g=8")
    # one-time costs, on their own: the first fit builds (or loads) the NLP and IPOPT, the first
    # DS compiles (or loads) its library; the shapes below are then timed warm
    t_w = time.perf_counter()
    warm_curve = cd.fit_curve(cd.Sphere(), cd.datasets.lasa_s2(names[0]), n_segments=args.segments, end="mean")
    t_w1 = time.perf_counter()
    cd.CurveDS(warm_curve, k_tc=1.0, k_nc=3.0, k_g=8.0)
    one_time = {"first_fit": t_w1 - t_w, "nlp_build": warm_curve.info["time_build"],
                "ds_library": time.perf_counter() - t_w1}
    print(f"  one-time: first fit {one_time['first_fit']:.2f} s (of it NLP build/compile "
          f"{one_time['nlp_build']:.2f} s), DS library {one_time['ds_library']:.2f} s")
    t0 = time.perf_counter()
    rows = []
    for i, name in enumerate(names):
        _progress(i, len(names), name, t0)
        draws = [np.random.default_rng([args.seed, 1 + k, i]) for k in range(EXTRA_DRAWS)]
        rows.append(run_shape(name, args.segments, rng, grid, args.grid_steps, plots, draws))
    print(f"\r  done: {len(names)} shapes in {time.perf_counter() - t0:.1f} s" + " " * 20)
    if plots is not None:
        _vector_field_plot(out, names[0])

    col = lambda k: [r[k] for r in rows]  # noqa: E731
    per_draw_path = np.mean(col("path_distance_draws"), axis=0)        # mean over shapes, per draw
    per_draw_success = np.mean(col("success_draws"), axis=0)
    summary = {
        "traj_spatial": _fmt(col("traj_spatial")), "traj_time_aligned": _fmt(col("traj_time_aligned")),
        "fit_time_aligned_residual": _fmt(col("fit_time_aligned_residual")),
        "path_distance": _fmt(col("path_distance")), "success": float(np.mean(col("success"))),
        "shapes_all_success": int(sum(r["success"] == 1.0 for r in rows)),
        "traj_comp_time": _fmt(col("traj_comp_time")), "fit_time": _fmt(col("fit_time")),
        "traj_comp_time_full_projection": _fmt(col("traj_comp_time_full_projection")),
        "traj_comp_time_parallel": _fmt(col("traj_comp_time_parallel")),
        "traj_comp_time_target": TARGET_TRAJ_TIME,
        "path_distance_draws": _fmt(per_draw_path), "path_distance_draws_min": float(np.min(per_draw_path)),
        "path_distance_draws_max": float(np.max(per_draw_path)), "success_draws": _fmt(per_draw_success),
        "traj_comp_time_target_met": bool(np.mean(col("traj_comp_time")) <= TARGET_TRAJ_TIME),
        "traj_comp_time_target_met_parallel": bool(np.mean(col("traj_comp_time_parallel")) <= TARGET_TRAJ_TIME),
        "traj_comp_time_median": _fmt(col("traj_comp_time_median")),
        "fit_time_median": float(np.median(col("fit_time"))),
        "fit_time_q25": float(np.percentile(col("fit_time"), 25)),
        "fit_time_q75": float(np.percentile(col("fit_time"), 75)),
        "fit_time_max": float(np.max(col("fit_time"))),
        "one_time": one_time, "fit_build_time_later": float(sum(col("fit_build_time"))),
        "query_latency_us": _fmt(np.array(col("query_latency")) * 1e6),
    }
    fit_cell = (f"{summary['fit_time_median']:.4f} (median; IQR {summary['fit_time_q25']:.4f}–"
                f"{summary['fit_time_q75']:.4f}, max {summary['fit_time_max']:.4f})")
    lines = ["| method | trajectory distance (spatial) | trajectory distance (time-aligned) | path distance | "
             "success | trajectory time [s] | fit time [s] |",
             "|---|---|---|---|---|---|---|",
             f"| cdsm-casadi (this run) | {summary['traj_spatial']} | {summary['traj_time_aligned']} | "
             f"{summary['path_distance']} | {summary['success']:.3f} | {summary['traj_comp_time']} | {fit_cell} |"]
    for k, v in PAPER.items():
        lines.append(f"| {k} | {v['traj'][0]:.4f} ± {v['traj'][1]:.4f} | – | {v['path'][0]:.4f} ± {v['path'][1]:.4f} | "
                     f"{v['success']:.2f} | {v['traj_time'][0]:.4f} ± {v['traj_time'][1]:.4f} | "
                     f"{v['fit_time'][0]:.2f} ± {v['fit_time'][1]:.2f} |")
    extra = [
        f"- time-aligned trajectory distance: {summary['traj_time_aligned']} "
        f"(the fit's own time-aligned residual over the same samples: {summary['fit_time_aligned_residual']})",
        f"- query latency (one f(x) from Python): {summary['query_latency_us']} µs",
        f"- trajectory computation time (7 × 200 steps, CurveDS.rollout, best of {TIMING_REPEATS}): 1 thread "
        f"{_fmt_ms(col('traj_comp_time'))} ms (median of the runs {_fmt_ms(col('traj_comp_time_median'))} ms), "
        f"the batch split over {rows[0]['traj_comp_time_threads']} threads {_fmt_ms(col('traj_comp_time_parallel'))} ms; "
        f"target ≤ {TARGET_TRAJ_TIME * 1e3:.2f} ms (mean over shapes): 1 thread "
        f"{'met' if summary['traj_comp_time_target_met'] else 'NOT met'}, {rows[0]['traj_comp_time_threads']} threads "
        f"{'met' if summary['traj_comp_time_target_met_parallel'] else 'NOT met'}; with the full projection at every "
        f"step {_fmt_ms(col('traj_comp_time_full_projection'))} ms (1 thread); on {cpu_model()}, "
        f"{os.cpu_count()} CPUs (timings compare only on one machine)",
        f"- one-time costs (not in the fit times): warm-up fit {one_time['first_fit']:.2f} s (of it NLP "
        f"build/compile {one_time['nlp_build']:.2f} s), DS library compile/load {one_time['ds_library']:.2f} s; "
        f"NLPs built later for other sample layouts {summary['fit_build_time_later']:.2f} s in all",
        f"- fit time per shape (demos to DS ready): median {summary['fit_time_median']:.4f} s, IQR "
        f"{summary['fit_time_q25']:.4f}–{summary['fit_time_q75']:.4f} s, max {summary['fit_time_max']:.4f} s "
        f"(mean ± std {summary['fit_time']} s)",
        f"- shapes with success 1.0: {summary['shapes_all_success']}/{len(rows)}",
        f"- the random starts drawn {EXTRA_DRAWS} more times (other seeds): mean path distance per draw "
        f"{summary['path_distance_draws']} (min {summary['path_distance_draws_min']:.4f}, max "
        f"{summary['path_distance_draws_max']:.4f}); success {summary['success_draws']}",
    ]
    if grid is not None:
        summary.update({
            "grid_conv_rate": _fmt(col("grid_conv_rate")),
            "grid_conv_rate_off_cut": _fmt(col("grid_conv_rate_off_cut")),
            "grid_conv_rate_near_cut": _fmt(col("grid_conv_rate_near_cut")),
            "grid_near_cut_share": _fmt(np.array(col("grid_n_near_cut")) / grid.shape[0]),
            "grid_time_to_converge_median": _fmt(col("grid_time_to_converge_median")),
            "grid_time_to_converge_max": _fmt(col("grid_time_to_converge_max")),
        })
        extra += [
            f"- whole sphere, {args.grid}×{args.grid} (θ, φ) starts, {args.grid_steps} steps of 0.01 s: "
            f"converged (d ≤ {SUCCESS_RADIUS}) {summary['grid_conv_rate']}; off the cut locus "
            f"{summary['grid_conv_rate_off_cut']}, within {CUT_BAND} rad of it {summary['grid_conv_rate_near_cut']} "
            f"(share of starts near it {summary['grid_near_cut_share']})",
            f"- time to converge: median {summary['grid_time_to_converge_median']} s, "
            f"max {summary['grid_time_to_converge_max']} s",
        ]
    table = "\n".join(lines + [""] + extra)
    print(table)
    per_shape = ["| shape | fit [s] | its | residual | traj (spatial) | traj (time-aligned) | path | success | traj time [ms] | query [µs] |",
                 "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        per_shape.append(f"| {r['shape']} | {r['fit_time']:.3f} | {r['ipopt_iterations']} | {r['fit_residual_mean']:.4f} | "
                         f"{r['traj_spatial']:.4f} | {r['traj_time_aligned']:.4f} | {r['path_distance']:.4f} | "
                         f"{r['success']:.2f} | {r['traj_comp_time'] * 1e3:.2f} | {r['query_latency'] * 1e6:.1f} |")
    atomic_write_text(out / "table.md", "# LASA on S²\n\n" + table + "\n\n## Per shape\n\n" + "\n".join(per_shape) + "\n")
    meta = {"platform": platform.platform(), "cpu": cpu_model(), "python": sys.version.split()[0],
            "cpus": os.cpu_count(),
            "casadi": casadi.__version__, "command": " ".join(sys.argv), "segments": args.segments, "seed": args.seed}
    atomic_write_text(out / "results.json", json.dumps({"meta": meta, "summary": summary, "paper": PAPER,
                                                        "per_shape": rows}, indent=2))
    print(f"wrote {out / 'results.json'}, {out / 'table.md'}" + ("" if plots is None else " and PNGs"))
    return 0
