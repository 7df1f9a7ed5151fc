"""Re-time a LASA S² motion to a speed limit (the paper's fig:time_optimization).

    python problems/phase_speed_limit.py [--shape Sine] [--vmax 3.0] [--out results/problems]

Fits the spatial curve, solves the minimum-time phase NLP under ‖dx/dt‖ ≤ v̄ (10 phase
segments), and plots: the spatial curve (unchanged) with DS rollouts with and without the phase
layer, the speed profile over time before and after, and the phase s(t). Writes one PNG.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import cdsm_casadi as cd
from cdsm_casadi.curves.phase import fit_phase


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shape", default="Sine")
    ap.add_argument("--vmax", type=float, default=3.0)
    ap.add_argument("--segments", type=int, default=10, help="phase segments")
    ap.add_argument("--out", default="results/problems")
    args = ap.parse_args(argv)
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt

    M = cd.Sphere()
    goal = np.array([0.0, 0.0, 1.0])
    demos = cd.datasets.lasa_s2(args.shape)
    curve = cd.fit_curve(M, demos, 6, end="mean", trim_rest=0.01)
    t0 = time.perf_counter()
    ph = fit_phase(curve, v_max=args.vmax, n_segments=args.segments)
    t_fit = time.perf_counter() - t0
    print(f"{args.shape}: T = {ph.T:.4f} s (demo timing: 1 s), IPOPT {ph.info['iterations']} its, "
          f"fit {t_fit:.3f} s (build {ph.info['time_build']:.3f} s), collocation gap closed by "
          f"{100 * ph.info['collocation_gap']:.3f} %, dense violation {ph.info['max_violation_rel']:.1e}")
    ds0, ds1 = cd.CurveDS(curve), cd.CurveDS(curve, phase=ph)
    dt = 1e-3
    x0 = demos[0][0]
    X0 = ds0.rollout(x0, dt, 1500)
    X1 = ds1.rollout(x0, dt, int(1.5 * ph.T / dt))
    v0 = M.dist(X0[:-1], X0[1:]) / dt
    v1 = M.dist(X1[:-1], X1[1:]) / dt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    xy = lambda P: M.log(goal, P)[..., :2]  # noqa: E731
    for d in demos:
        ax[0].plot(*xy(d).T, color="tab:blue", alpha=0.25, lw=1)
    ax[0].plot(*xy(curve(np.linspace(0, 1, 500))).T, "k", lw=2, label="curve γ (unchanged)")
    ax[0].plot(*xy(X0).T, "--", color="tab:orange", label="DS rollout, demo timing")
    ax[0].plot(*xy(X1).T, ":", color="tab:green", lw=2, label="DS rollout, phase layer")
    ax[0].set_aspect("equal")
    ax[0].legend(fontsize=8)
    ax[0].set_title(f"{args.shape} on S² (log map at the goal)")
    s = np.linspace(0, 1, 2000)
    c = M.norm(curve(s), curve.velocity(s))
    t = np.linspace(0, ph.T, 2000)
    ax[1].plot(s * 1.0, c, color="tab:orange", label="curve, demo timing (T = 1 s)")
    ax[1].plot(t, M.norm(curve(ph(t)), curve.velocity(ph(t))) * ph.rate(t), color="tab:green",
               label=f"re-timed (T = {ph.T:.3f} s)")
    ax[1].plot(np.arange(len(v1)) * dt, v1, ":", color="tab:green", alpha=0.6, label="DS rollout, phase layer")
    ax[1].axhline(args.vmax, color="r", lw=1, label=f"v̄ = {args.vmax:g}")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("‖dx/dt‖ [rad/s]")
    ax[1].legend(fontsize=8)
    ax[1].set_title("speed profile before and after")
    ax[2].plot(t, ph(t), color="tab:green", label="s = γˢ(t)")
    ax[2].plot([0, 1], [0, 1], "--", color="tab:orange", label="demo timing")
    ax[2].set_xlabel("t [s]")
    ax[2].set_ylabel("phase s")
    ax[2].legend(fontsize=8)
    ax[2].set_title("phase curve")
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"phase_speed_limit_{args.shape}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"max DS rollout speed: demo timing {v0.max():.3f}, phase layer {v1.max():.3f} (limit {args.vmax:g}); wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
