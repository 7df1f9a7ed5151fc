"""Variable damping for a pose DS: softer where the demonstrations disagree, untouched on the curve.

    python examples/variable_damping_se3.py [--out results/examples/damping]

Five SE(3) demos → pose curve → 6 × 6 covariances of the demos around the curve → damping
matrices D_s = d (Σ_s + d I)⁻¹ (gains in (0, 1]) → an SPD(6) curve → D(x) f(x), generated as C.
Checks what the construction promises and exits non-zero if it does not hold.
"""
from __future__ import annotations

import argparse

import numpy as np

import cdsm_casadi as cd
from cdsm_casadi.extensions import damping as dm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results/examples/damping")
    args = ap.parse_args(argv)
    M = cd.SE3(length_scale=0.1)
    demos, _ = cd.datasets.se3_demos(n_demos=5, rng=0, length_scale=0.1, noise=0.05)
    curve = cd.fit_curve(M, demos, n_segments=4, end="mean")

    d = 1e-2
    s, D, stats = dm.damping_matrices(curve, demos, d=d, scale=d)
    sched = dm.fit_damping_curve(s, D, n_segments=4)
    spread = np.trace(stats.cov, axis1=1, axis2=2)
    i_wide, i_tight = int(np.argmax(spread)), int(np.argmin(spread[1:-1])) + 1
    print(f"demo spread (trace Σ_s) from {spread[i_tight]:.2e} at s = {s[i_tight]:.2f} to "
          f"{spread[i_wide]:.2e} at s = {s[i_wide]:.2f}; smallest gain there "
          f"{np.linalg.eigvalsh(D[i_tight]).min():.2f} vs {np.linalg.eigvalsh(D[i_wide]).min():.2f}")

    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=2.0, k_g=8.0)
    vds = dm.VariableDampingDS(ds, sched, threshold=0.05)
    on = vds.evaluate(curve(0.4))
    far = vds.evaluate(M.exp(curve(0.4), np.array([0.0, 0.0, 0.0, 0.0, 0.2, 0.0])))
    print(f"on the curve: |D − I| = {np.abs(on['D'] - np.eye(6)).max():.1e}; 0.2 m off it: "
          f"D = D(s̃ = {far['s']:.2f}) (blend α = {far['alpha']:.2f}), |Df|/|f| = "
          f"{np.linalg.norm(far['Df']) / np.linalg.norm(far['f']):.2f}")

    ev = vds.generate(args.out, name="vds_se3")
    x = M.exp(curve(0.2), np.array([0.05, -0.02, 0.01, 0.03, 0.04, -0.02]))
    c = ev.damping(x)
    print(f"generated C: D(x) f(x) = {np.round(c['Df'], 4)} (phase {c['s']:.3f}, distance {c['dist']:.3f})")
    ok = (np.abs(on["D"] - np.eye(6)).max() < 1e-12 and far["alpha"] == 1.0
          and np.allclose(c["Df"], vds(x), atol=1e-12)
          and np.linalg.eigvalsh(D[i_wide]).min() < np.linalg.eigvalsh(D[i_tight]).min())
    X = ev.rollout(x, 0.01, 600)
    print(f"rollout from x: distance to the goal after 6 s {M.dist(X[-1], curve.end_point):.2e}")
    ok = ok and M.dist(X[-1], curve.end_point) < 1e-2
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
