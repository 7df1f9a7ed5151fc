"""A reach demonstrated around an obstacle on both sides: one curve per side, one DS (SE(3)).

    python examples/reach_around_obstacle.py

Six demonstrations of a reach on SE(3) (poses ``wxyz`` + translation in metres) from a start to a
goal 0.6 m away, turning the gripper by 90° about z; a ball obstacle of radius 8 cm sits halfway.
Three demos pass it on the left (+y), three on the right (−y). ``cd.group_demos`` finds the two
groups from the demos alone, ``cd.fit_curves`` fits a curve per group (both ending exactly at the
goal) and ``cd.MultiCurveDS`` combines them: started near either side, a rollout follows that
side. One curve through all six demos (``cd.fit_curve``) averages the two sides into a path
through the obstacle; the script prints the smallest clearance of both DSs' rollouts.
"""
from __future__ import annotations

import numpy as np

import cdsm_casadi as cd

CENTRE, RADIUS = np.array([0.3, 0.0, 0.0]), 0.08       # the obstacle: a ball, metres


def demos_around(rng, n_per_side=3, n_samples=150):
    """Demos on SE(3) passing the obstacle on the left (+y) and on the right (−y): translation
    t(s) = (0.6 s, ±(0.04 (1 − s) + h sin(π s)), small z wiggle), h ≈ 0.2 m; orientation
    exp(s · 90° about z), slightly perturbed; time-warped (demos at rest at both ends)."""
    R = cd.SO3()
    demos, sides = [], []
    for side in (+1.0, -1.0):
        for _ in range(n_per_side):
            t = np.linspace(0.0, 1.0, n_samples)
            s = 0.5 - 0.5 * np.cos(np.pi * t)                   # slow start and end
            h = 0.2 + rng.uniform(-0.015, 0.015)
            wig = rng.uniform(-0.01, 0.01)
            p = np.stack([0.6 * s, side * (0.04 * (1 - s) + h * np.sin(np.pi * s)),
                          wig * np.sin(2 * np.pi * s)], axis=1)
            w = np.outer(s, [0.0, 0.0, np.pi / 2]) + np.outer(np.sin(np.pi * s), rng.normal(0, 0.05, 3))
            q = R.exp(np.broadcast_to(R.identity(), (n_samples, 4)), w)
            demos.append(np.concatenate([q, p], axis=1))
            sides.append("left" if side > 0 else "right")
    return demos, sides


def passing_side(traj):
    """Where the rollout's x is nearest the obstacle's: 'through' (inside the ball), else 'left'
    (y > 0) or 'right'."""
    k = int(np.argmin(np.abs(traj[:, 4] - CENTRE[0])))
    if np.linalg.norm(traj[k, 4:] - CENTRE) < RADIUS:
        return "through"
    return "left" if traj[k, 5] > 0 else "right"


def clearance(traj):
    """Smallest distance from the gripper's position to the obstacle's surface (m; < 0: inside)."""
    return float(np.min(np.linalg.norm(traj[..., 4:] - CENTRE, axis=-1)) - RADIUS)


def main(argv=None) -> int:
    rng = np.random.default_rng(3)
    M = cd.SE3(length_scale=0.1)
    demos, sides = demos_around(rng)
    groups = cd.group_demos(M, demos)
    print(f"group_demos: {len(groups)} groups {groups} (demo sides {sides})")
    curves = cd.fit_curves(M, demos, 4, groups=groups)
    multi = cd.MultiCurveDS(curves, k_tc=1.0, k_nc=3.0, k_g=8.0)
    one = cd.CurveDS(cd.fit_curve(M, demos, 4, end="mean"), k_tc=1.0, k_nc=3.0, k_g=8.0)

    # starts near each side: off the demos' start by a few cm and a few degrees
    starts, wanted = [], []
    for side in (+1.0, -1.0):
        for _ in range(3):
            x = np.concatenate([cd.SO3().identity(), [0.0, side * 0.04, 0.0]])
            twist = np.concatenate([rng.normal(0, 0.1, 3), [rng.uniform(-0.03, 0.0),
                                                            side * rng.uniform(0.0, 0.03), rng.normal(0, 0.01)]])
            starts.append(M.exp(x, twist))
            wanted.append("left" if side > 0 else "right")
    X0 = np.stack(starts)
    R_multi = multi.rollout(X0, 0.01, 400)
    R_one = one.rollout(X0, 0.01, 400)
    ok = True
    for k, (r, w) in enumerate(zip(R_multi, wanted)):
        got = passing_side(r)
        d_goal = float(M.dist(r[-1], multi.goal))
        ok &= got == w and d_goal < 1e-2 and clearance(r) > 0
        print(f"  start {k} near the {w:5s} side: MultiCurveDS passes {got:5s} (clearance "
              f"{100 * clearance(r):5.1f} cm, ends {d_goal:.1e} from the goal); one curve passes "
              f"{passing_side(R_one[k]):7s} (clearance {100 * clearance(R_one[k]):6.1f} cm)")
    c_multi, c_one = clearance(R_multi), clearance(R_one)
    s = np.linspace(0.0, 1.0, 400)
    print(f"smallest clearance to the obstacle (radius {100 * RADIUS:.0f} cm): MultiCurveDS rollouts "
          f"{100 * c_multi:.1f} cm, its curves {100 * min(clearance(c(s)) for c in curves):.1f} cm; one curve "
          f"through all demos {100 * clearance(one.curve(s)):.1f} cm, its rollouts {100 * c_one:.1f} cm "
          f"(< 0: through the obstacle)")
    ok &= len(groups) == 2 and c_multi > 0 and c_one < 0
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
