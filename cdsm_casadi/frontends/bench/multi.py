"""one curve vs several curves on LASA S² (issue 14), the protocol of ``bench lasa-s2``

Variants, side by side on the same shapes and the same random starts:

* ``one``: ``fit_curve`` with 6 segments and ``CurveDS`` (today's ``bench lasa-s2``);
* ``each``: ``select_curves(..., groups="each")``: one 12-segment curve per demo, ``MultiCurveDS``,
  unless fewer curves (``group_demos``' groups, one curve) reproduce the demos from their starts
  more closely (:func:`~cdsm_casadi.extensions.multi.select_curves`);
* ``groups``: ``select_curves(..., groups="auto")`` (``group_demos``), 12 segments per curve.

Per shape and variant: the spatial trajectory distance from each demo's own start (100 steps of
dt = 1/(I−1); mean distance to the nearest sample of the closest demo), the path distance and
success from random starts x₀ = exp_g(log_g(x₀ⁱ) + δ), δ ~ U[−1, 1)² (200 steps of 0.01; the
same δ for every variant), the whole-sphere convergence from a (θ, φ) grid with the share of
rollout steps where the Lyapunov candidate rises, the query latency (one f(x) from Python, and
the ratio to one curve's CurveDS query) and the 7 × 200 rollout time (best wall time of the
batch, each variant's ``rollout`` as the library implements it: ``CurveDS.rollout`` is compiled
C; see :class:`~cdsm_casadi.extensions.multi.MultiCurveDS` for its rollout).

The multimodal shapes (``Multi_Models_1..4``) come from ``datasets.lasa_s2`` (the same mapping
as the 26). ``cdsm bench lasa-s2 --curves one,each,groups [--multimodal]`` runs this benchmark
with the random starts of ``bench lasa-s2`` (:func:`run_lasa_s2`), so its ``one`` rows repeat that
benchmark's figures; PNGs per shape (:func:`plot_shape`): per variant the demos coloured by
group, the curves, the rollouts from the random starts and the field, in the log-map chart at
the goal.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
import argparse

import numpy as np

from ...core._io import atomic_write_text
from ...core.messages import show
from ...curves.fitting import karcher_mean
from ...extensions.multi import select_curves
from .common import EXTRA_DRAWS, GOAL, SUCCESS_RADIUS, best_time, sphere_grid
from .common import nearest_dist as _nearest
from .common import tangent_xy as _chart
import cdsm_casadi as cd
from ...geometry.manifolds import Sphere
DEFAULT_SHAPES = ("Angle", "GShape", "JShape", "WShape")
MULTIMODAL = tuple(f"Multi_Models_{k}" for k in range(1, 5))
TARGETS = {"traj_spatial": 0.0042, "path_distance": 0.0437, "success": 1.0}


def add_arguments(p):
    p.add_argument("--shapes", nargs="*", default=None,
                   help=f"shape names (default: {', '.join(DEFAULT_SHAPES)}; 'all': the 26 unimodal)")
    p.add_argument("--multimodal", action="store_true", help="add Multi_Models_1..4")
    p.add_argument("--curves", default="one,each,groups", help="variants, comma-separated: one, each, groups")
    p.add_argument("--segments", type=int, default=12, help="segments per curve of each / groups")
    p.add_argument("--one-segments", type=int, default=6, help="segments of the one-curve variant")
    p.add_argument("--grid", type=int, default=20, help="(θ, φ) grid of the whole-sphere test (0: skip)")
    p.add_argument("--draws", type=int, default=9, help="more draws of the random starts (path, success)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/lasa_s2_multi")
    p.add_argument("--no-plots", action="store_true", help="no PNGs (default: <out>/<shape>_curves.png)")


def _build(variant, demos, segments, one_segments):
    M = cd.Sphere()
    t0 = time.perf_counter()
    if variant == "one":
        curves = [cd.fit_curve(M, demos, one_segments, end="mean")]
        ds = cd.CurveDS(curves[0], k_tc=1.0, k_nc=3.0, k_g=8.0)
    else:
        # quiet: the bench prints its own progress line per shape
        gains = {"k_tc": 1.0, "k_nc": 3.0, "k_g": 8.0}
        curves = select_curves(M, demos, segments, groups="each" if variant == "each" else "auto",
                               ds_options=gains, one_segments=one_segments, progress=None)
        ds = cd.MultiCurveDS(curves, **gains, progress=None)
    return curves, ds, time.perf_counter() - t0


def _best_rollout(ds, X, dt, n_steps, budget=0.5, max_runs=100):
    """The best wall time of a batch rollout, repeated until ``budget`` seconds or ``max_runs``."""
    best, spent, runs = np.inf, 0.0, 0
    while runs < max_runs and (runs == 0 or spent < budget):
        t0 = time.perf_counter()
        R = ds.rollout(X, dt, n_steps)
        t = time.perf_counter() - t0
        best, spent, runs = min(best, t), spent + t, runs + 1
    return R, best


def run_variant(name, variant, demos, delta, grid, segments=12, one_segments=6, more_deltas=(),
                grid_steps=400, plots=None, goal=GOAL):
    """One shape, one variant: the figures of the module docstring (a dict). ``plots``: a dict
    that receives what :func:`plot_shape` draws (curves, DS, random starts and their rollouts);
    ``goal``: the point the random starts are drawn around and success is measured at (LASA: the
    north pole)."""
    M = cd.Sphere()
    goal = np.asarray(goal, dtype=float)
    curves, ds, t_fit = _build(variant, demos, segments, one_segments)
    I = demos[0].shape[0]
    X0 = np.stack([d[0] for d in demos])
    R = ds.rollout(X0, 1.0 / (I - 1), 100)[:, 1:]
    spatial = float(np.mean([min(np.mean(_nearest(r, d)) for d in demos) for r in R]))
    Xr = M.exp(goal, M.log(goal, X0) + np.c_[delta, np.zeros(len(demos))])
    Rr, t_roll = _best_rollout(ds, Xr, 0.01, 200)
    ds.rollout_threads = 2          # the batch over two threads (both DS types have the setting)
    _, t_roll2 = _best_rollout(ds, Xr, 0.01, 200)
    ds.rollout_threads = 1
    path = float(np.mean(_nearest(Rr.reshape(-1, 3), np.concatenate(demos))))
    success = float(np.mean(M.dist(Rr[:, -1], goal) <= SUCCESS_RADIUS))
    path_draws, success_draws = [], []
    for d2 in more_deltas:
        R2 = ds.rollout(M.exp(goal, M.log(goal, X0) + np.c_[d2, np.zeros(len(demos))]), 0.01, 200)
        path_draws.append(float(np.mean(_nearest(R2.reshape(-1, 3), np.concatenate(demos)))))
        success_draws.append(float(np.mean(M.dist(R2[:, -1], goal) <= SUCCESS_RADIUS)))
    x = X0[0]
    t_query = best_time(lambda: ds(x), 300)
    one_curve = cd.CurveDS(curves[0], k_tc=1.0, k_nc=3.0, k_g=8.0)
    t_query_one = best_time(lambda: one_curve(x), 300)
    res = {"shape": name, "variant": variant, "n_curves": len(curves),
           "groups": [c.info.get("demos", list(range(len(demos)))) for c in curves],
           "fit_time": t_fit, "traj_spatial": spatial, "path_distance": path, "success": success,
           "query_latency": t_query, "query_latency_one_curve": t_query_one,
           "query_ratio": t_query / t_query_one, "rollout_7x200_time": t_roll,
           "rollout_7x200_time_2_threads": t_roll2,
           "path_distance_draws": path_draws, "success_draws": success_draws}
    if grid is not None:
        t0 = time.perf_counter()
        Rg = ds.rollout(grid, 0.01, grid_steps)
        dg = M.dist(Rg[:, -1], goal)
        V = np.stack([np.asarray(ds.lyapunov(Rg[:, k])) for k in range(Rg.shape[1])], axis=1)
        rises = np.diff(V, axis=1) > 1e-9 * (1 + V[:, :-1])
        res.update({"grid_conv_rate": float(np.mean(dg <= SUCCESS_RADIUS)),
                    "grid_final_dist_max": float(dg.max()), "grid_nan": bool(not np.all(np.isfinite(Rg))),
                    "grid_V_rise_step_share": float(rises.mean()),
                    "grid_V_rise_start_share": float(rises.any(axis=1).mean()),
                    "grid_V_rise_max": float(np.max(np.diff(V, axis=1))),
                    "grid_time": time.perf_counter() - t0})
    if plots is not None:
        plots[variant] = {"curves": curves, "ds": ds, "groups": res["groups"], "starts": Xr, "rollouts": Rr}
    return res


# -- figures --------------------------------------------------------------------------------------
def plot_shape(out, name, demos, drawn, n_field=41):
    """``<out>/<name>_curves.png``: one panel per variant (``drawn``: variant → what
    :func:`run_variant` collected), in the log-map chart at the goal: the field (pushed forward
    to the chart, streamlines shaded by log speed), the demos coloured by their group, each group's
    curve, the random starts and their rollouts (200 × 0.01 s)."""
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt
    M = Sphere()
    xy_demos = [_chart(d) for d in demos]
    lim = 1.12 * max(max(np.abs(xy).max() for xy in xy_demos),
                     max(np.abs(_chart(v["starts"])).max() for v in drawn.values()))
    u = np.linspace(-lim, lim, n_field)
    U, W = np.meshgrid(u, u)
    X = M.exp(GOAL, np.stack([U.ravel(), W.ravel(), 0 * U.ravel()], axis=1))
    colours = plt.get_cmap("tab10").colors
    fig, axes = plt.subplots(1, len(drawn), figsize=(5.2 * len(drawn), 5.2), squeeze=False)
    for ax, (variant, v) in zip(axes[0], drawn.items()):
        F = np.asarray(v["ds"](X))
        h = 1e-4
        dxy = (_chart(M.exp(X, h * F)) - _chart(X)) / h
        DX, DY = dxy[:, 0].reshape(U.shape), dxy[:, 1].reshape(U.shape)
        ax.streamplot(u, u, DX, DY, color=np.log10(np.hypot(DX, DY) + 1e-6), cmap="Greys", density=1.3,
                      linewidth=0.6, arrowsize=0.7)
        for gi, g in enumerate(v["groups"]):
            c = colours[gi % len(colours)]
            for k in g:
                ax.plot(xy_demos[k][:, 0], xy_demos[k][:, 1], color=c, alpha=0.35, lw=1)
            xy = _chart(v["curves"][gi](np.linspace(0.0, 1.0, 400)))
            ax.plot(xy[:, 0], xy[:, 1], color="k", lw=3.4)
            ax.plot(xy[:, 0], xy[:, 1], color=c, lw=2.0)
        for j, far in enumerate(getattr(v["ds"], "far_curves", [])):
            xy = _chart(far(np.linspace(0.0, 1.0, 400)))
            ax.plot(xy[:, 0], xy[:, 1], color="k", lw=1.2, ls=":", label="far curve" if j == 0 else None)
        for r in v["rollouts"]:
            xy = _chart(r)
            ax.plot(xy[:, 0], xy[:, 1], color="tab:red", lw=1.0, ls="--")
        x0 = _chart(v["starts"])
        ax.plot(x0[:, 0], x0[:, 1], "x", color="tab:red", ms=6, label="random starts → rollouts (dashed)")
        ax.plot(0, 0, "*", color="k", ms=12)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        n = len(v["curves"])
        ax.set_title(f"{name}: {variant} ({n} curve{'s' if n > 1 else ''}; demos and curves by group)", fontsize=9)
        ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    path = Path(out) / f"{name}_curves.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# -- the benchmark --------------------------------------------------------------------------------
def _summary(rows, variant, names):
    sel = [r for r in rows if r["variant"] == variant and r["shape"] in names]
    if not sel:
        return None
    col = lambda k: np.array([r[k] for r in sel], dtype=float)  # noqa: E731
    out = {"shapes": len(sel), "traj_spatial": float(col("traj_spatial").mean()),
           "path_distance": float(col("path_distance").mean()), "success": float(col("success").mean()),
           "query_us": float(1e6 * col("query_latency").mean()), "query_ratio": float(col("query_ratio").mean()),
           "n_curves": float(col("n_curves").mean()), "rollout_ms": float(1e3 * col("rollout_7x200_time").mean()),
           "rollout_ms_2_threads": float(1e3 * col("rollout_7x200_time_2_threads").mean()),
           "fit_time": float(col("fit_time").mean())}
    if sel[0]["success_draws"]:
        per_draw = np.mean([r["path_distance_draws"] for r in sel], axis=0)
        out["path_distance_draws_mean"] = float(per_draw.mean())
        out["path_distance_draws_max"] = float(per_draw.max())
        out["success_draws_min"] = float(np.min([r["success_draws"] for r in sel]))
    if "grid_conv_rate" in sel[0]:
        out["grid_conv_rate"] = float(col("grid_conv_rate").mean())
        out["grid_V_rise_step_share"] = float(col("grid_V_rise_step_share").mean())
        out["grid_nan"] = bool(any(r["grid_nan"] for r in sel))
    return out


def _parse_variants(text, prog):
    variants = [v.strip() for v in str(text).split(",") if v.strip()]
    bad = [v for v in variants if v not in ("one", "each", "groups")]
    if bad or not variants:
        raise SystemExit(f"{prog}: unknown variant(s) {bad or [text]}; choose from one, each, groups "
                         f"(comma-separated)")
    return list(dict.fromkeys(variants))


def bench(names, variants, starts, out, *, grid_n=20, grid_steps=400, segments=12, one_segments=6,
          plots=True, draws=9, meta=None, load=None) -> dict:
    """Run ``variants`` on the LASA S² shapes ``names``; print one line per shape and variant
    and the side-by-side tables; write ``out/results.json`` and ``out/table.md`` (atomically)
    and, with ``plots``, ``out/<shape>_curves.png``.

    ``starts(i, name, K)`` → (δ (K, 2), [δ of each further draw]): the random starts of shape i
    (the same for every variant). ``load(name)`` → the demos of ``name`` (default: the LASA S²
    shape, goal the north pole; else the goal is the Karcher mean of the demos' last samples).
    Returns the summary (``"unimodal/one"``, … → figures).
    """
    grid = sphere_grid(grid_n) if grid_n > 0 else None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.perf_counter()
    for i, name in enumerate(names):
        if load is None:
            demos, goal = cd.datasets.lasa_s2(name), GOAL
        else:
            demos = load(name)
            goal = karcher_mean(cd.Sphere(), np.stack([d[-1] for d in demos]))
        delta, more = starts(i, name, len(demos))
        drawn = {} if plots else None
        for v in variants:
            r = run_variant(name, v, demos, delta, grid, segments, one_segments, more, grid_steps, drawn, goal)
            rows.append(r)
            extra = "" if grid is None else (f" | sphere {r['grid_conv_rate']:.3f} (max final distance "
                                             f"{r['grid_final_dist_max']:.1e}), V rises on "
                                             f"{100 * r['grid_V_rise_step_share']:.2f} % of steps")
            print(f"  {name:15s} {v:6s} N={r['n_curves']} spatial {r['traj_spatial']:.4f} path "
                  f"{r['path_distance']:.4f} success {r['success']:.2f} query {1e6 * r['query_latency']:.0f} µs "
                  f"({r['query_ratio']:.1f}× one curve's) 7×200 {1e3 * r['rollout_7x200_time']:.1f} ms "
                  f"(2 threads {1e3 * r['rollout_7x200_time_2_threads']:.1f}){extra}",
                  flush=True)
        if plots:
            plot_shape(out, name, demos, drawn)
    print(f"done in {time.perf_counter() - t0:.0f} s")
    multimodal = set(cd.datasets.lasa_s2_multimodal_names())
    uni = [n for n in names if n not in multimodal]
    multi = [n for n in names if n in multimodal]
    summary = {}
    header = ("| shapes | variant | curves | spatial traj. distance | path distance | success | success, "
              f"every draw (min, {draws} more) | whole sphere | V rises (share of steps) | query [µs] | "
              "query / one curve's | 7 × 200 rollout [ms] | same, 2 threads | fit [s] |")
    tables = {}
    for label, sel in (("unimodal", uni), ("multimodal", multi)):
        lines = [header, "|---" * 14 + "|"]
        for v in variants:
            s = _summary(rows, v, sel)
            if s is None:
                continue
            summary[f"{label}/{v}"] = s
            lines.append(f"| {label} ({s['shapes']}) | {v} | {s['n_curves']:.1f} | {s['traj_spatial']:.4f} | "
                         f"{s['path_distance']:.4f} | {s['success']:.3f} | {s.get('success_draws_min', float('nan')):.2f} | "
                         f"{s.get('grid_conv_rate', float('nan')):.3f} | "
                         f"{s.get('grid_V_rise_step_share', float('nan')):.4f} | {s['query_us']:.0f} | "
                         f"{s['query_ratio']:.1f} | {s['rollout_ms']:.2f} | {s['rollout_ms_2_threads']:.2f} | "
                         f"{s['fit_time']:.2f} |")
        if len(lines) > 2:
            tables[label] = lines
    notes = []
    for key, s in summary.items():
        if "success_draws_min" in s:
            notes.append(f"- {key}: {draws} more draws of the random starts: path distance per draw "
                         f"{s['path_distance_draws_mean']:.4f} on average (worst draw {s['path_distance_draws_max']:.4f}), "
                         f"success ≥ {s['success_draws_min']:.2f} on every shape and draw")
    if grid is not None:
        notes.append(f"- whole sphere: {grid.shape[0]} starts on a {grid_n} × {grid_n} (θ, φ) grid, {grid_steps} "
                     f"steps of 0.01 s, converged: d(x(T), goal) ≤ {SUCCESS_RADIUS}")
    notes.append("- 7 × 200 rollout: best wall time of the batch by the DS's own rollout (repeated for 0.5 s, "
                 "at most 100 runs): CurveDS.rollout for one, MultiCurveDS.rollout (warm-started C loop) for "
                 "each / groups; then the same with rollout_threads = 2")
    table = "\n\n".join("\n".join(t) for t in tables.values()) + "\n\n" + "\n".join(notes)
    print(table)
    print(f"targets (issue 14, 26 shapes): spatial ≤ {TARGETS['traj_spatial']}, path ≤ {TARGETS['path_distance']}, "
          f"success 1.0; multimodal: spatial ≤ half of one curve's; query ≤ N × one curve's; 7 × 200 rollout ≤ 2 ms")
    meta = dict(meta or {})
    meta.update({"command": " ".join(sys.argv), "shapes": list(names), "variants": list(variants),
                 "segments": segments, "one_segments": one_segments, "grid": grid_n, "grid_steps": grid_steps,
                 "draws": draws})
    atomic_write_text(out / "results.json", json.dumps({"meta": meta, "summary": summary, "targets": TARGETS,
                                                        "rows": rows}, indent=2))
    atomic_write_text(out / "table.md", "# LASA on S²: one curve vs several\n\n" + table + "\n")
    print(f"wrote {out / 'results.json'} and {out / 'table.md'}" + (" and PNGs" if plots else ""))
    return summary


def run(args) -> int:
    """``python -m cdsm_casadi.frontends.bench.multi``: random starts drawn per shape from seeds (seed, i)."""
    if args.shapes == ["all"]:
        names = cd.datasets.lasa_s2_names()
    else:
        names = list(args.shapes or DEFAULT_SHAPES)
    if args.multimodal:
        names += [m for m in MULTIMODAL if m not in names]
    variants = _parse_variants(args.curves, "cdsm bench multi")

    def starts(i, name, K):
        delta = np.random.default_rng([args.seed, i]).uniform(-1.0, 1.0, size=(K, 2))
        more = [np.random.default_rng([args.seed, i, 1 + k]).uniform(-1.0, 1.0, size=(K, 2))
                for k in range(args.draws)]
        return delta, more

    bench(names, variants, starts, args.out, grid_n=args.grid, segments=args.segments,
          one_segments=args.one_segments, plots=not args.no_plots, draws=args.draws, meta={"seed": args.seed})
    return 0


#: where ``cdsm bench lasa-s2 --curves ...`` writes when ``--out`` is left at its default (so the
#: main job's ``results/lasa_s2`` files keep their format)
LASA_S2_DEFAULT_OUT = "results/lasa_s2"
LASA_S2_CURVES_OUT = "results/lasa_s2_curves"


def run_lasa_s2(args) -> int:
    """``cdsm bench lasa-s2 --curves one,each,groups [--multimodal]``: this benchmark with the
    shapes (default: the 26), random starts (one generator seeded ``seed`` drawn shape after
    shape; further draws seeded (seed, 1 + k, i)), one-curve segments (``--segments``), whole-
    sphere grid (``--grid``, ``--grid-steps``) and output folder of ``bench lasa-s2``."""
    variants = _parse_variants(args.curves, "cdsm bench lasa-s2 --curves")
    files = {}
    if getattr(args, "s2_files", None):
        if args.shapes or args.multimodal:
            raise SystemExit("cdsm bench lasa-s2: --s2-files replaces the LASA shapes: leave out --shapes "
                             "and --multimodal")
        for f in args.s2_files:
            stem = Path(f).stem
            if stem in files:
                raise SystemExit(f"cdsm bench lasa-s2 --s2-files: two files named {show(stem)}")
            files[stem] = f
        names = list(files)
    else:
        names = list(args.shapes or cd.datasets.lasa_s2_names())
    if args.multimodal:
        names += [m for m in cd.datasets.lasa_s2_multimodal_names() if m not in names]
    out = LASA_S2_CURVES_OUT if args.out == LASA_S2_DEFAULT_OUT else args.out
    rng = np.random.default_rng(args.seed)

    def starts(i, name, K):
        delta = rng.uniform(-1.0, 1.0, size=(K, 2))        # called once per shape, in order
        more = [np.random.default_rng([args.seed, 1 + k, i]).uniform(-1.0, 1.0, size=(K, 2))
                for k in range(EXTRA_DRAWS)]
        return delta, more

    print(f"cdsm bench lasa-s2 --curves {','.join(variants)}: {len(names)} shapes; one: {args.segments} "
          f"segments, each / groups: {args.multi_segments} per curve; k_NC=3, k_TC=1, k_g=8")
    bench(names, variants, starts, out, grid_n=args.grid, grid_steps=args.grid_steps,
          segments=args.multi_segments, one_segments=args.segments, plots=not args.no_plots,
          draws=EXTRA_DRAWS, meta={"seed": args.seed, "protocol": "bench lasa-s2", "s2_files": files or None},
          load=(lambda name: cd.datasets.load_s2_txt(files[name]).x) if files else None)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cdsm_casadi.frontends.bench.multi", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
