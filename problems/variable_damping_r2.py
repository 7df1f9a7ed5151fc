"""Variable damping on a planar DS (the paper's fig:variable_spd_2D_rn2_vectorfield and fig:spd2_spline).

    python problems/variable_damping_r2.py [--shape Sshape] [--metric log-euclidean] [--out results/problems]

A LASA shape in ℝ² (scaled to about [−1, 1]²) → curve (6 segments) → the demos' covariance at 50
phases in the curve's tangent space → damping matrices D_s = (Σ_s + d I)⁻¹, normalised so that
their eigenvalues have geometric mean 1 (gains > 1 where the demos agree, < 1 where they spread)
→ an SPD(2) curve fitted to {D_s} → ``VariableDampingDS`` with the blend to I within
``--threshold`` of the curve. Writes two PNGs:

* ``variable_damping_r2_field.png``: the DS vector field without (blue) and with (pink) the
  transformation, the demos, the curve, and forward simulations of both from the same starts;
* ``variable_damping_r2_spd2.png``: the SPD(2) spline in (A₁₁, A₂₂, A₁₂) coordinates with the D_s
  it was fitted to, and the gains along the phase.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import cdsm_casadi as cd
from cdsm_casadi.extensions import damping as dm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shape", default="Sshape")
    ap.add_argument("--metric", default="log-euclidean", choices=["log-euclidean", "affine-invariant"])
    ap.add_argument("--segments", type=int, default=6, help="segments of the SPD(2) curve")
    ap.add_argument("--threshold", type=float, default=0.05, help="blend to I within this distance")
    ap.add_argument("--reg", type=float, default=0.1,
                    help="damping gain d as a fraction of the mean covariance trace")
    ap.add_argument("--grid", type=int, default=21, help="vector-field grid per axis")
    ap.add_argument("--no-compile", action="store_true", help="CasADi VM instead of compiled C")
    ap.add_argument("--out", default="results/problems")
    args = ap.parse_args(argv)
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib
    matplotlib.use("Agg")
    # lazy: matplotlib only for plots (`cdsm` starts without it)
    import matplotlib.pyplot as plt

    compile_c = not args.no_compile
    M = cd.Euclidean(2)
    raw, _ = cd.datasets.lasa_2d(args.shape)
    lo, hi = min(p.min() for p in raw), max(p.max() for p in raw)
    demos = [2.0 * p / (hi - lo) for p in raw]                 # the lasa_s2 scaling, kept planar
    curve = cd.fit_curve(M, demos, n_segments=6, end="mean", trim_rest=0.01, compile=compile_c)
    s, _, st = dm.damping_matrices(curve, demos, d=1.0, n_phases=50)
    d = args.reg * float(np.mean(np.trace(st.cov, axis1=1, axis2=2)))
    D = dm.damping_from_covariance(st.cov, d)
    D = D / np.exp(np.mean(np.log(np.linalg.eigvalsh(D))))   # geometric mean of the gains = 1
    t0 = time.perf_counter()
    sched = dm.fit_damping_curve(s, D, n_segments=args.segments, metric=args.metric, compile=compile_c)
    t_fit = time.perf_counter() - t0
    info = sched.info
    print(f"{args.shape}: curve fit {curve.info['time_total']:.3f} s; SPD(2) curve ({args.metric}, "
          f"{args.segments} segments): status {info['status']}, {info['iterations']} iterations, "
          f"fit time {t_fit:.3f} s (one-time build {info['time_build']:.3f} s), mean residual "
          f"{info['residual_mean']:.3g}; d = {d:.3g}; gains from {np.linalg.eigvalsh(D).min():.2f} "
          f"to {np.linalg.eigvalsh(D).max():.2f}")

    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0, compile=compile_c)
    vds = dm.VariableDampingDS(ds, sched, threshold=args.threshold, compile=compile_c)
    allp = np.concatenate(demos)
    pad = 0.25 * (allp.max(0) - allp.min(0))
    xs = np.linspace(allp[:, 0].min() - pad[0], allp[:, 0].max() + pad[0], args.grid)
    ys = np.linspace(allp[:, 1].min() - pad[1], allp[:, 1].max() + pad[1], args.grid)
    G = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    e = vds.evaluate(G)
    F0, F1 = e["f"], e["Df"]
    starts = np.stack([d_[0] for d_ in demos[:3]] + [G[0], G[args.grid - 1]])
    R0 = ds.rollout(starts, 0.01, 200)
    R1 = vds.rollout(starts, 0.01, 200)
    end = curve.end_point
    err0 = np.linalg.norm(R0[:, -1] - end, axis=1)
    err1 = np.linalg.norm(R1[:, -1] - end, axis=1)
    print(f"rollouts (5 starts, 2 s): distance to the goal, plain {err0.max():.3g}, damped {err1.max():.3g}; "
          f"|Df|/|f| on the grid from {np.min(np.linalg.norm(F1, axis=1) / np.maximum(np.linalg.norm(F0, axis=1), 1e-12)):.2f} "
          f"to {np.max(np.linalg.norm(F1, axis=1) / np.maximum(np.linalg.norm(F0, axis=1), 1e-12)):.2f}")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    for d_ in demos:
        ax.plot(d_[:, 0], d_[:, 1], color="#9ecae1", lw=1.0, zorder=1)
    c = curve(np.linspace(0, 1, 400))
    ax.plot(c[:, 0], c[:, 1], color="k", lw=2.0, label="curve γ", zorder=3)
    sc = 0.6 * (xs[1] - xs[0]) / max(np.percentile(np.linalg.norm(F0, axis=1), 90), 1e-12)
    ax.quiver(G[:, 0], G[:, 1], F0[:, 0] * sc, F0[:, 1] * sc, color="#3182bd", angles="xy", scale_units="xy",
              scale=1, width=0.0025, label="f(x)", zorder=2)
    ax.quiver(G[:, 0], G[:, 1], F1[:, 0] * sc, F1[:, 1] * sc, color="#e7298a", angles="xy", scale_units="xy",
              scale=1, width=0.0025, label="D(x) f(x)", zorder=2)
    for r0, r1 in zip(R0, R1):
        ax.plot(r0[:, 0], r0[:, 1], "--", color="#3182bd", lw=1.4, zorder=4)
        ax.plot(r1[:, 0], r1[:, 1], "--", color="#e7298a", lw=1.4, zorder=4)
    ax.plot(starts[:, 0], starts[:, 1], "ko", ms=4, zorder=5)
    ax.set_aspect("equal")
    ax.set_title(f"LASA {args.shape}: DS with and without variable transformation "
                 f"(blend to I within {args.threshold:g})", fontsize=9)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    p1 = out / "variable_damping_r2_field.png"
    fig.savefig(p1, dpi=130)
    plt.close(fig)

    fig = plt.figure(figsize=(11, 4.5))
    a3 = fig.add_subplot(1, 2, 1, projection="3d")
    ss = np.linspace(0, 1, 200)
    Ds = sched(ss)
    a3.plot(Ds[:, 0, 0], Ds[:, 1, 1], Ds[:, 0, 1], color="#e7298a", lw=2, label="fitted SPD(2) curve")
    a3.scatter(D[:, 0, 0], D[:, 1, 1], D[:, 0, 1], c=s, cmap="viridis", s=12, label="D_s (colour: phase)")
    a3.set_xlabel("A₁₁")
    a3.set_ylabel("A₂₂")
    a3.set_zlabel("A₁₂")
    a3.legend(fontsize=8)
    a2 = fig.add_subplot(1, 2, 2)
    lam = np.linalg.eigvalsh(Ds)
    lam_d = np.linalg.eigvalsh(D)
    for i in range(2):
        a2.plot(ss, lam[:, i], lw=2, label=f"eigenvalue {i + 1} of the curve")
        a2.plot(s, lam_d[:, i], ".", color="gray")
    a2.set_xlabel("phase s")
    a2.set_ylabel("gain")
    a2.set_yscale("log")
    a2.legend(fontsize=8)
    a2.set_title(f"{args.metric} fit, mean residual {info['residual_mean']:.3g}", fontsize=9)
    fig.tight_layout()
    p2 = out / "variable_damping_r2_spd2.png"
    fig.savefig(p2, dpi=130)
    plt.close(fig)
    print(f"wrote {p1} and {p2}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
