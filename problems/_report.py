"""What the curve-fitting scripts share: the synthetic-demo options, the ground-truth gap and the
fit report (IPOPT status, residual, fit time apart from the one-time build)."""
from __future__ import annotations

import argparse

import numpy as np


def synthetic_arguments(p: argparse.ArgumentParser, noise_help: str) -> argparse.ArgumentParser:
    """The options of the synthetic-demo scripts (``fit_so3``, ``fit_se3``)."""
    p.add_argument("--segments", type=int, default=6, help="number of Bézier segments J")
    p.add_argument("--demos", type=int, default=5, help="number of demos K")
    p.add_argument("--samples", type=int, default=200, help="samples per demo")
    p.add_argument("--noise", type=float, default=0.02, help=noise_help)
    p.add_argument("--seed", type=int, default=0, help="random seed of the demos")
    p.add_argument("--end", choices=("mean", "free"), default="mean",
                   help="fix γ(1) at the mean of the demos' last samples, or leave it free")
    p.add_argument("--true-phases", action="store_true",
                   help="fit with the demos' true (time-warped) phases instead of uniform ones")
    p.add_argument("--no-compile", action="store_true",
                   help="run the NLP in CasADi's virtual machine instead of compiled C")
    p.add_argument("--out", default="results/problems", help="output folder for the PNG")
    return p


def truth_gap(manifold, curve, truth, n_truth: int = 200, n_curve: int = 1000) -> tuple[float, float]:
    """Mean and max over the ground truth of the distance to the nearest fitted-curve sample
    (independent of the phase parametrisation)."""
    g = curve(np.linspace(0.0, 1.0, n_curve))
    x = truth(np.linspace(0.0, 1.0, n_truth))
    d = np.array([np.min(manifold.dist(g, np.broadcast_to(xi, g.shape))) for xi in x])
    return float(d.mean()), float(d.max())


def print_fit(info: dict, residual: str = "mean geodesic residual", unit: str = "") -> None:
    """IPOPT status and iterations, the residual, the fit time and the one-time build time."""
    u = f" {unit}" if unit else ""
    print(f"  IPOPT {info['status']}: {info['iterations']} iterations, objective {info['objective']:.6g}")
    print(f"  {residual} {info['residual_mean']:.4g}{u} (rms {info['residual_rms']:.4g})")
    print(f"  fit time {info['time_total'] - info['time_build']:.3f} s (demos → curve, NLP built; "
          f"IPOPT {info['time_solve']:.3f} s)")
    print(f"  one-time build {info['time_build']:.3f} s (NLP + C compile or disk-cache load; "
          f"0 when already built in this process)")
