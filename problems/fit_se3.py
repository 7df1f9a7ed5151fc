"""Fit a composite Bézier curve to synthetic SE(3) demos and plot quaternion and translation.

    python problems/fit_se3.py [--segments 6] [--demos 5] [--samples 200] [--out results/problems]

The demos are :func:`cdsm_casadi.frontends.datasets.se3_demos`: noisy, time-warped samples of a known smooth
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

os.environ.setdefault("MPLBACKEND", "Agg")  # headless; the figures never touch pyplot anyway

from cdsm_casadi import SE3, fit_curve  # noqa: E402
from cdsm_casadi.frontends.datasets import se3_demos  # noqa: E402
from cdsm_casadi.frontends.plotting import plot_components, save_figure  # noqa: E402
from cdsm_casadi.problems._report import print_fit, synthetic_arguments, truth_gap  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    synthetic_arguments(p, noise_help="perturbation size (screw distance)")
    p.add_argument("--length-scale", type=float, default=1.0,
                   help="L_c of the SE(3) metric (weight of rotation against translation)")
    return p.parse_args(argv)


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
    print_fit(info, residual=f"mean residual (screw distance, L_c = {args.length_scale:g})")
    print(f"  ground truth → curve distance: mean {gap_mean:.4g}, max {gap_max:.4g}")
    fig = plot_components(curve, demos, phases=phases)
    path = save_figure(fig, Path(args.out) / "fit_se3.png")
    print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
