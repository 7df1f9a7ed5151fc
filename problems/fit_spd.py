"""Fit composite Bézier curves to synthetic SPD(2) and SPD(6) sequences and plot them.

    python problems/fit_spd.py [--sizes 2 6] [--segments 6] [--out results/problems]

The sequences are :func:`cdsm_casadi.frontends.datasets.spd_demos` (noisy, time-warped samples of a known
smooth curve of SPD matrices, affine-invariant metric). For each size n this prints the mean
geodesic residual, the IPOPT iterations, the fit time (demos in hand → curve, NLP already
built), the one-time build time (NLP construction plus C compilation or disk-cache load) and
the distance of the ground truth to the fitted curve, and writes ``<out>/fit_spd<n>.png``:
SPD(2) as ellipses along the phase with the three entries over the phase, larger n as the
diagonal and off-diagonal entries over the phase.

SPD(6) is expensive: the per-sample Gauss–Newton function of the fitting NLP has about 2.6
million SX nodes (SPD(2): 18 thousand), whose generated C (≈ 190 MB) takes gcc many minutes and
several GB of memory. ``--compile auto`` (the default) therefore compiles for n ≤ 3 only and
runs larger n in CasADi's virtual machine (≈ 50 ms per sample and iteration for n = 6), and
the default SPD(6) data set is small (3 demos × 20 samples).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")  # headless; the figures never touch pyplot anyway

from cdsm_casadi import SPD, fit_curve  # noqa: E402
from cdsm_casadi.frontends.datasets import spd_demos  # noqa: E402
from cdsm_casadi.frontends.plotting import plot_components, plot_spd2_ellipses, save_figure  # noqa: E402
from cdsm_casadi.problems._report import print_fit, truth_gap  # noqa: E402

COMPILE_MAX_N = 3   # --compile auto: compile the NLP for n ≤ this, else the virtual machine


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[2, 6], help="matrix sizes n to fit")
    p.add_argument("--segments", type=int, default=6, help="number of Bézier segments J")
    p.add_argument("--demos", type=int, default=None,
                   help="demos per size (default: 5 for n ≤ 3, 3 otherwise)")
    p.add_argument("--samples", type=int, default=None,
                   help="samples per demo (default: 200 for n ≤ 3, 20 otherwise)")
    p.add_argument("--noise", type=float, default=0.02, help="perturbation size (geodesic)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the demos")
    p.add_argument("--end", choices=("mean", "free"), default="mean",
                   help="fix γ(1) at the Karcher mean of the demos' last samples, or leave it free")
    p.add_argument("--true-phases", action="store_true",
                   help="fit with the demos' true (time-warped) phases instead of uniform ones")
    p.add_argument("--compile", choices=("auto", "yes", "no"), default="auto",
                   help=f"compile the NLP to C (auto: for n ≤ {COMPILE_MAX_N})")
    p.add_argument("--out", default="results/problems", help="output folder for the PNGs")
    return p.parse_args(argv)


def fit_one(n: int, args) -> Path:
    small = n <= COMPILE_MAX_N
    n_demos = args.demos or (5 if small else 3)
    n_samples = args.samples or (200 if small else 20)
    compile_c = {"yes": True, "no": False, "auto": small}[args.compile]
    M = SPD(n)
    demos, truth = spd_demos(n, n_demos, n_samples, args.noise, rng=args.seed)
    phases = truth.phases if args.true_phases else None
    print(f"SPD({n}) synthetic: {n_demos} demos × {n_samples} samples, noise {args.noise}, "
          f"J = {args.segments}, end = {args.end}, phases = {'true' if args.true_phases else 'uniform'}, "
          f"{'compiled C' if compile_c else 'CasADi virtual machine'}", flush=True)
    curve = fit_curve(M, demos, n_segments=args.segments, phases=phases,
                      end="mean" if args.end == "mean" else None, compile=compile_c)
    info = curve.info
    gap_mean, gap_max = truth_gap(M, curve, truth, n_truth=100, n_curve=400)
    print_fit(info)
    print(f"  ground truth → curve distance: mean {gap_mean:.4g}, max {gap_max:.4g}")
    if n == 2:
        fig = plot_spd2_ellipses(curve, demos, phases=phases)
    else:
        fig = plot_components(curve, demos, phases=phases)
    path = save_figure(fig, Path(args.out) / f"fit_spd{n}.png")
    print(f"  wrote {path}", flush=True)
    return path


def main(argv=None) -> int:
    args = parse_args(argv)
    for n in args.sizes:
        fit_one(n, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
