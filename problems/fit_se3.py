"""Fit a composite Bézier curve to synthetic SE(3) demos and plot quaternion and translation.

    python problems/fit_se3.py [--segments 6] [--demos 5] [--samples 200] [--out results/problems]

The demos are :func:`cdsm_casadi.datasets.se3_demos`: noisy, time-warped samples of a known smooth
pose curve (``(7,)`` = quaternion ``wxyz``, translation). Distances are the screw distance
√(L_c² θ² + ‖v‖²) of ``SE3(length_scale=L_c)``. Prints the mean residual, the IPOPT
iterations, the fit time (demos in hand → curve, NLP already built) and, separately, the
one-time build time (NLP construction plus C compilation or disk-cache load), and the distance
of the ground truth to the fitted curve. Writes ``<out>/fit_se3.png``.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")  # headless; the figures never touch pyplot anyway

from cdsm_casadi import SE3, fit_curve  # noqa: E402
from cdsm_casadi.datasets import se3_demos  # noqa: E402
from cdsm_casadi.plotting import plot_components, save_figure  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--segments", type=int, default=6, help="number of Bézier segments J")
    p.add_argument("--demos", type=int, default=5, help="number of demos K")
    p.add_argument("--samples", type=int, default=200, help="samples per demo")
    p.add_argument("--noise", type=float, default=0.02, help="perturbation size (screw distance)")
    p.add_argument("--length-scale", type=float, default=1.0,
                   help="L_c of the SE(3) metric (weight of rotation against translation)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the demos")
    p.add_argument("--end", choices=("mean", "free"), default="mean",
                   help="fix γ(1) at the mean of the demos' last samples, or leave it free")
    p.add_argument("--true-phases", action="store_true",
                   help="fit with the demos' true (time-warped) phases instead of uniform ones")
    p.add_argument("--no-compile", action="store_true",
                   help="run the NLP in CasADi's virtual machine instead of compiled C")
    p.add_argument("--out", default="results/problems", help="output folder for the PNG")
    return p.parse_args(argv)


def truth_gap(manifold, curve, truth, n_truth: int = 200, n_curve: int = 1000) -> tuple[float, float]:
    """Mean and max over the ground truth of the distance to the nearest fitted-curve sample
    (independent of the phase parametrisation)."""
    g = curve(np.linspace(0.0, 1.0, n_curve))
    x = truth(np.linspace(0.0, 1.0, n_truth))
    d = np.array([np.min(manifold.dist(g, np.broadcast_to(xi, g.shape))) for xi in x])
    return float(d.mean()), float(d.max())


def main(argv=None) -> int:
    args = parse_args(argv)
    M = SE3(length_scale=args.length_scale)
    demos, truth = se3_demos(args.demos, args.samples, args.noise, rng=args.seed,
                             length_scale=args.length_scale)
    phases = truth.phases if args.true_phases else None
    curve = fit_curve(M, demos, n_segments=args.segments, phases=phases,
                      end="mean" if args.end == "mean" else None, compile=not args.no_compile)
    info = curve.info
    gap_mean, gap_max = truth_gap(M, curve, truth)
    print(f"SE(3) synthetic: {args.demos} demos × {args.samples} samples, noise {args.noise}, "
          f"L_c = {args.length_scale:g}, J = {args.segments}, end = {args.end}, "
          f"phases = {'true' if args.true_phases else 'uniform'}")
    print(f"  IPOPT {info['status']}: {info['iterations']} iterations, objective {info['objective']:.6g}")
    print(f"  mean residual (screw distance, L_c = {args.length_scale:g}) {info['residual_mean']:.4g} "
          f"(rms {info['residual_rms']:.4g})")
    print(f"  ground truth → curve distance: mean {gap_mean:.4g}, max {gap_max:.4g}")
    print(f"  fit time {info['time_total'] - info['time_build']:.3f} s (demos → curve, NLP built; "
          f"IPOPT {info['time_solve']:.3f} s)")
    print(f"  one-time build {info['time_build']:.3f} s (NLP + C compile or disk-cache load)")
    fig = plot_components(curve, demos, phases=phases)
    path = save_figure(fig, Path(args.out) / "fit_se3.png")
    print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
