"""Fit a composite Bézier curve to synthetic SO(3) demos and plot the quaternion over the phase.

    python problems/fit_so3.py [--segments 6] [--demos 5] [--samples 200] [--out results/problems]

The demos are :func:`cdsm_casadi.frontends.datasets.so3_demos`: noisy, time-warped samples of a known smooth
rotation curve (unit quaternions ``wxyz``). Prints the mean geodesic residual (rad), the IPOPT
iterations, the fit time (demos in hand → curve, NLP already built) and, separately, the
one-time build time (NLP construction plus C compilation or disk-cache load), and the distance
of the ground truth to the fitted curve. Writes ``<out>/fit_so3.png``.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")  # headless; the figures never touch pyplot anyway

from cdsm_casadi import SO3, fit_curve  # noqa: E402
from cdsm_casadi.frontends.datasets import so3_demos  # noqa: E402
from cdsm_casadi.frontends.plotting import plot_components, save_figure  # noqa: E402
from cdsm_casadi.problems._report import print_fit, synthetic_arguments, truth_gap  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    return synthetic_arguments(p, noise_help="perturbation size (rad)").parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    M = SO3()
    demos, truth = so3_demos(args.demos, args.samples, args.noise, rng=args.seed)
    phases = truth.phases if args.true_phases else None
    curve = fit_curve(M, demos, n_segments=args.segments, phases=phases,
                      end="mean" if args.end == "mean" else None, compile=not args.no_compile)
    info = curve.info
    gap_mean, gap_max = truth_gap(M, curve, truth)
    print(f"SO(3) synthetic: {args.demos} demos × {args.samples} samples, noise {args.noise}, "
          f"J = {args.segments}, end = {args.end}, phases = {'true' if args.true_phases else 'uniform'}")
    print_fit(info, unit="rad")
    print(f"  ground truth → curve distance: mean {gap_mean:.4g} rad, max {gap_max:.4g} rad")
    fig = plot_components(curve, demos, phases=phases)
    path = save_figure(fig, Path(args.out) / "fit_so3.png")
    print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
