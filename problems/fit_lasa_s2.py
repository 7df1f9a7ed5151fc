"""Fit a composite Bézier curve to one LASA shape on S² and draw it on the sphere.

    python problems/fit_lasa_s2.py [--shape Angle] [--segments 6] [--out results/problems]

Prints the mean geodesic residual, the IPOPT iterations, the fit time (demos in hand → curve,
with the NLP already built) and, separately, the one-time build time (NLP construction plus C
compilation, or loading the compiled library from the disk cache). Writes
``<out>/fit_lasa_s2_<shape>.png`` (data light blue, curve, base points; with
``--tangent-spaces`` also each segment's tangent plane and control points, as the paper's
fig. tangentSpaces). Needs the optional data dependency (``pip install "cdsm-casadi[data]"``).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")  # headless; the figures never touch pyplot anyway

from cdsm_casadi import Sphere, fit_curve  # noqa: E402
from cdsm_casadi.core.messages import show  # noqa: E402
from cdsm_casadi.frontends.datasets import lasa_s2  # noqa: E402
from cdsm_casadi.frontends.plotting import plot_s2_fit, save_figure  # noqa: E402
from cdsm_casadi.problems._report import print_fit  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shape", default="Angle", help="LASA shape name (see datasets.lasa_s2_names())")
    p.add_argument("--segments", type=int, default=6, help="number of Bézier segments J")
    p.add_argument("--end", choices=("mean", "free"), default="mean",
                   help="fix γ(1) at the Karcher mean of the demos' last samples, or leave it free")
    p.add_argument("--stride", type=int, default=1,
                   help="use every n-th sample of each demo (1: all 1000)")
    p.add_argument("--tangent-spaces", action="store_true",
                   help="also draw each segment's tangent plane, control points and u_j")
    p.add_argument("--no-compile", action="store_true",
                   help="run the NLP in CasADi's virtual machine instead of compiled C")
    p.add_argument("--out", default="results/problems", help="output folder for the PNG")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    demos = [d[::args.stride] for d in lasa_s2(args.shape)]
    end = "mean" if args.end == "mean" else None
    curve = fit_curve(Sphere(), demos, n_segments=args.segments, end=end,
                      compile=not args.no_compile)
    info = curve.info
    print(f"LASA S² {show(args.shape)}: {len(demos)} demos × {demos[0].shape[0]} samples, "
          f"J = {args.segments}, end = {args.end}")
    print_fit(info, unit="rad")
    fig = plot_s2_fit(curve, demos, show_tangent_spaces=args.tangent_spaces,
                      title=f"LASA {args.shape} on S² (J = {args.segments})")
    path = save_figure(fig, Path(args.out) / f"fit_lasa_s2_{args.shape}.png")
    print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
