"""An SE(3) reach around a ball that moves across its path, and past a person's arm.

    python examples/reach_around_moving_ball.py

A hand-made curve on SE(3) (``wxyz`` + translation, metres) reaches 0.6 m along x while turning
the gripper by 90° about z. A ball of radius 8 cm crosses the path along y at 0.15 m/s, timed to
meet the gripper halfway; a person's arm (shoulder, elbow, wrist keypoints → two capsules,
``CapsuleUnion.from_keypoints``) hangs beside the goal. ``ObstacleDS`` modulates the curve DS's
translation (the rotation of the twist is left as the DS makes it) around both. The script prints
the smallest clearance of the DS with and without the obstacles and the final distance to the
goal, and fails (exit code 1) if the modulated reach touches an obstacle or does not arrive.
"""
from __future__ import annotations

import numpy as np

import cdsm_casadi as cd
from cdsm_casadi.extensions.obstacles import Ball, CapsuleUnion, ObstacleDS

RADIUS, SPEED = 0.08, 0.15


def reach_ds():
    """One Bézier segment from (0, 0, 0) to (0.6, 0, 0), bulging 5 cm in z, turning 90° about z."""
    M = cd.SE3(length_scale=0.1)
    start = np.array([1.0, 0, 0, 0, 0.0, 0.0, 0.0])
    goal = np.concatenate([cd.SO3().exp(cd.SO3().identity(), np.array([0, 0, np.pi / 2])), [0.6, 0.0, 0.0]])
    w3 = M.log(start, goal)
    w2 = 0.5 * w3 + np.array([0, 0, 0, 0, 0, 0.05])
    return cd.CurveDS(cd.BezierCurve(M, start[None], w2[None], w3[None]), k_tc=1.0, k_nc=3.0, k_g=8.0), goal


def scene(meet):
    """The ball where the free reach passes x = 0.3 m at time ``meet`` (it arrives there then)."""
    p = meet[1]
    ball = Ball([p[0], p[1] - SPEED * meet[0], p[2] + 0.02], RADIUS, velocity=[0.0, SPEED, 0.0], influence=0.08)
    arm = CapsuleUnion.from_keypoints([[0.75, 0.25, 0.3], [0.72, 0.22, 0.05], [0.62, 0.3, -0.05]], [0.05, 0.04],
                                      influence=0.05)
    return [ball, arm]


def main(argv=None) -> int:
    ds, goal = reach_ds()
    M = ds.manifold
    x0 = M.exp(np.array([1.0, 0, 0, 0, 0, 0, 0]), np.array([0.1, -0.05, 0.0, -0.02, 0.01, 0.0]))
    dt, n = 0.005, 1000
    free = ds.rollout(x0, dt, n)
    k = int(np.argmin(np.abs(free[:, 4] - 0.3)))
    obstacles = scene((k * dt, free[k, 4:]))
    ods = ObstacleDS(ds, obstacles)
    X, h = ods.rollout(x0, dt, n, return_clearance=True)       # obstacles move at their velocities
    h_free = np.array([ods.clearance(free[k], [o.moved(k * dt) for o in obstacles]).min() for k in range(n + 1)])
    d_end = float(M.dist(X[-1], goal))
    print(f"without obstacle modulation: smallest clearance {h_free.min() * 100:+.1f} cm "
          f"({'collides' if h_free.min() < 0 else 'clear'})")
    print(f"with ObstacleDS:             smallest clearance {h.min() * 100:+.2f} cm, "
          f"final distance to the goal {d_end:.1e}")
    ok = h.min() > 0 and h_free.min() < 0 and d_end < 1e-2
    print("ok" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
