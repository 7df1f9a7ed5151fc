"""Fit one curve per group of demos to a multimodal LASA shape on S² (``fit_curves``).

    python problems/fit_multi.py [--shape Multi_Models_1] [--segments 12] [--groups auto]
                                 [--out results/problems]

The demos are grouped by ``cd.group_demos`` (discrete Fréchet distances between whole demos,
average linkage, the number of groups chosen by the largest gap in the merge heights) unless
``--groups each``; each group gets its own curve, every curve ending exactly at the shared goal.
Prints the groups, then per curve the IPOPT status and iterations, the mean geodesic residual,
the fit time (demos in hand → curve, NLP built) and the one-time build time; and, for
comparison, one curve fitted through all the demos (``fit_curve``), whose residual is what
averaging the modes costs. Writes ``<out>/fit_multi_<shape>.png`` (the log map at the goal: demos
coloured by group, each group's curve, the one curve dashed). Needs the optional data
dependency (``pip install "cdsm-casadi[data]"``).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")  # headless; the figure never touches pyplot

import numpy as np  # noqa: E402

import cdsm_casadi as cd  # noqa: E402
from cdsm_casadi.core.messages import show  # noqa: E402
from cdsm_casadi.frontends.plotting import ENTRY_COLORS, save_figure  # noqa: E402
from cdsm_casadi.problems._report import print_fit  # noqa: E402

GOAL = np.array([0.0, 0.0, 1.0])     # where lasa_s2 puts every shape's goal


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shape", default="Multi_Models_1",
                   help="LASA shape (datasets.lasa_s2_multimodal_names() or lasa_s2_names())")
    p.add_argument("--segments", default="12",
                   help="segments per curve, or 'auto' (the fewest of 4, 6, 8, 12, 16, 20 within 3e-3 rad)")
    p.add_argument("--one-segments", type=int, default=6, help="segments of the one curve through all demos")
    p.add_argument("--groups", choices=("auto", "each"), default="auto",
                   help="auto: cd.group_demos; each: one curve per demo")
    p.add_argument("--stride", type=int, default=1, help="use every n-th sample of each demo (1: all 1000)")
    p.add_argument("--no-compile", action="store_true",
                   help="run the NLPs in CasADi's virtual machine instead of compiled C")
    p.add_argument("--out", default="results/problems", help="output folder for the PNG")
    return p.parse_args(argv)


def _segments(text: str):
    if text == "auto":
        return "auto"
    try:
        n = int(text)
    except ValueError:
        raise SystemExit(f"fit_multi: --segments must be a positive integer or 'auto', got {show(text)}") from None
    if n < 1:
        raise SystemExit(f"fit_multi: --segments must be a positive integer or 'auto', got {show(text)}")
    return n


def _residual(M, curve, demos, n_eval=2000):
    """Mean over the demos' samples of the geodesic distance to the nearest of n_eval curve samples."""
    g = np.asarray(curve(np.linspace(0.0, 1.0, n_eval)))
    return float(np.mean([np.arccos(np.clip(d @ g.T, -1.0, 1.0).max(axis=1)).mean() for d in demos]))


def plot(path, name, M, demos, groups, curves, one):
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    from matplotlib.figure import Figure
    fig = Figure(figsize=(6.2, 5.8), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    chart = lambda P: np.asarray(M.log(GOAL, P))[..., :2]  # noqa: E731  the log map at the goal
    s = np.linspace(0.0, 1.0, 400)
    for gi, (g, c) in enumerate(zip(groups, curves)):
        col = ENTRY_COLORS[gi % len(ENTRY_COLORS)]
        for k in g:
            xy = chart(demos[k])
            ax.plot(xy[:, 0], xy[:, 1], color=col, alpha=0.35, lw=1)
        xy = chart(c(s))
        ax.plot(xy[:, 0], xy[:, 1], color=col, lw=2.2, label=f"group {gi}: demos {g}")
    xy = chart(one(s))
    ax.plot(xy[:, 0], xy[:, 1], "k--", lw=1.5, label="one curve through all demos")
    ax.plot(0, 0, "*", color="k", ms=12)
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"LASA {name} on S²: a curve per group (log map at the goal)", fontsize=9)
    return save_figure(fig, path)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.stride < 1:
        raise SystemExit(f"fit_multi: --stride must be ≥ 1, got {args.stride}")
    M = cd.Sphere()
    demos = [d[::args.stride] for d in cd.datasets.lasa_s2(args.shape)]
    n_seg = _segments(args.segments)
    groups = cd.group_demos(M, demos) if args.groups == "auto" else [[k] for k in range(len(demos))]
    print(f"LASA S² {show(args.shape)}: {len(demos)} demos × {demos[0].shape[0]} samples; "
          f"{len(groups)} groups ({args.groups}): {groups}")
    curves = cd.fit_curves(M, demos, n_seg, groups=groups, compile=not args.no_compile)
    for gi, c in enumerate(curves):
        print(f"curve {gi} (demos {c.info['demos']}, J = {c.n_segments}):")
        print_fit(c.info, unit="rad")
    goal_gap = max(float(M.dist(c.end_point, curves[0].end_point)) for c in curves)
    one = cd.fit_curve(M, demos, args.one_segments, end="mean", compile=not args.no_compile)
    print(f"one curve through all {len(demos)} demos (J = {args.one_segments}):")
    print_fit(one.info, unit="rad")
    per_group = np.mean([_residual(M, curves[gi], [demos[k] for k in g]) for gi, g in enumerate(groups)])
    print(f"  distance of the demos' samples to the nearest curve point: own group's curve "
          f"{per_group:.4f} rad, the one curve {_residual(M, one, demos):.4f} rad; curves' goals agree "
          f"to {goal_gap:.1e} rad")
    path = plot(Path(args.out) / f"fit_multi_{args.shape}.png", args.shape, M, demos, groups, curves, one)
    print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
