"""Orientations: fit unit-quaternion demos on SO(3), build the DS, push it and watch it recover.

    python examples/orientation_so3.py
"""
from __future__ import annotations

import numpy as np

import cdsm_casadi as cd


def main(argv=None) -> int:
    M = cd.SO3()
    demos, truth = cd.datasets.so3_demos(n_demos=5, n_samples=200, noise=0.02, rng=1)
    curve = cd.fit_curve(M, demos, n_segments=5, end="mean")
    ds = cd.CurveDS(curve, k_tc=1.0, k_nc=3.0, k_g=8.0)
    x = curve.start_point
    traj = [x]
    for k in range(400):                       # 4 s at 100 Hz, a 0.5 rad push at t = 0.5 s
        if k == 50:
            x = M.exp(x, np.array([0.5, 0.0, 0.0]))
        x = M.exp(x, 0.01 * ds(x))             # body-frame angular velocity
        traj.append(x)
    traj = np.array(traj)
    d_curve = M.dist(traj, ds.project(traj))
    d_goal = float(M.dist(traj[-1], curve.end_point))
    print(f"distance to the curve right after the push {d_curve[51]:.3f} rad, 1 s later {d_curve[151]:.4f} rad; "
          f"final distance to the goal {d_goal:.2e} rad")
    return 0 if d_goal < 1e-2 and d_curve[151] < 0.05 * d_curve[51] else 1


if __name__ == "__main__":
    raise SystemExit(main())
