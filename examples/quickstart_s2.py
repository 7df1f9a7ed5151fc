"""Quickstart: LASA "Angle" on S² → fitted curve → DS → rollouts from random starts.

    python examples/quickstart_s2.py [--out results/examples]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import cdsm_casadi as cd


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results/examples")
    args = ap.parse_args(argv)
    M = cd.Sphere()
    demos = cd.datasets.lasa_s2("Angle")
    curve = cd.fit_curve(M, demos, n_segments=6, end="mean")
    print(f"fit: {curve.info['iterations']} IPOPT iterations, {curve.info['time_solve'] * 1e3:.1f} ms, "
          f"mean residual {curve.info['residual_mean']:.4f} rad")
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0)
    rng = np.random.default_rng(0)
    starts = M.exp(curve.end_point, np.c_[rng.uniform(-1.2, 1.2, (5, 2)), np.zeros(5)])
    X = ds.rollout(starts, dt=0.01, n_steps=300)
    d_end = M.dist(X[:, -1], curve.end_point[None])
    print(f"5 rollouts of 3 s: final distance to the goal ≤ {d_end.max():.2e} rad")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    curve.save(out / "angle_curve.json")
    import matplotlib
    matplotlib.use("Agg")
    from cdsm_casadi.frontends.plotting import plot_s2_fit, save_figure
    fig = plot_s2_fit(curve, demos)
    ax = fig.axes[0]
    for r in X:
        ax.plot(r[:, 0], r[:, 1], r[:, 2], color="tab:orange", lw=1.5)
    print(f"wrote {save_figure(fig, out / 'quickstart_s2.png')} and {out / 'angle_curve.json'}")
    return 0 if d_end.max() < 0.05 else 1


if __name__ == "__main__":
    raise SystemExit(main())
