"""real-time factor of the Franka dressing torque loop (DS + damping + controller + dynamics)

Runs the dressing loop of ``sim.dressing`` (case iii by default: pushes, keypoint noise,
dropouts, the arm curve rebuilt at 30 Hz) ``--repeats`` times and reports the best real-time
factor (simulated time / wall time of the whole loop, recording included), the time per
1 ms tick split into DS (generated C evaluator + variable damping), controller (kinematics,
Jacobian, impedance law, null space, limits), dynamics (push wrench, ``pin.aba``,
integration) and camera + re-fit; then the online re-fit of the 2-segment arm curve alone:
key poses from the keypoints, closed-form Bézier, and ``set_curve`` (the generated prepare),
timed separately over ``--refits`` noisy keypoint sets. Targets (issue 8): ≥ 5× real time,
re-fit ≤ 1 ms. Needs the ``sim`` extra (Pinocchio).
"""
from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from .._io import atomic_write_text


def add_arguments(p):
    p.add_argument("--case", default="iii", choices=("i", "ii", "iii", "iv", "v"))
    p.add_argument("--T", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--refits", type=int, default=2000)
    p.add_argument("--out", default="results/bench_sim.json")


def run(args) -> int:
    try:
        import pinocchio  # noqa: F401
    except ImportError:
        raise SystemExit("cdsm bench sim: needs Pinocchio; install the simulation extra with "
                         "pip install -e '.[sim]'") from None
    from cdsm_casadi import SE3, BezierCurve
    from sim.arm import curve_vector_from_poses, key_poses
    from sim.dressing import ARM_NOMINAL, DressingConfig, cases, run_case
    from sim.dsgen import dressing_evaluator
    from sim.robot import load_panda

    cfg = DressingConfig(T=args.T)
    case = cases(args.T)[args.case]
    panda = load_panda()
    t0 = time.perf_counter()
    vec = curve_vector_from_poses(key_poses(case.arm(0.0), cfg.ring))
    ev = dressing_evaluator(BezierCurve.from_vector(SE3(cfg.length_scale), 2, vec),
                            k_tc=cfg.k_tc, k_nc=cfg.k_nc, k_g=cfg.k_g, duration=cfg.T, damping=cfg.damping)
    t_gen = time.perf_counter() - t0
    runs = []
    for r in range(max(args.repeats, 1)):
        res = run_case(case, cfg, evaluator=ev, panda=panda)
        runs.append(res.stats)
        print(f"  run {r + 1}: {res.stats['sim_time']:.1f} s simulated in {res.stats['wall_time']:.2f} s "
              f"({res.stats['real_time_factor']:.1f}× real time)")
    best = max(runs, key=lambda s: s["real_time_factor"])

    # the online re-fit alone
    rng = np.random.default_rng(0)
    gains = dict(k_tc=cfg.k_tc, k_nc=cfg.k_nc, k_g=cfg.k_g, duration=cfg.T)
    K = ARM_NOMINAL + 0.002 * rng.normal(size=(args.refits, 3, 3))
    t_pose, t_bez, t_set, t_obj = [], [], [], []
    clock = time.perf_counter
    for k in K:
        a = clock()
        P = key_poses(k, cfg.ring)
        b = clock()
        v = curve_vector_from_poses(P)
        c = clock()
        ev.set_curve(v, **gains)
        d = clock()
        BezierCurve.from_vector(SE3(cfg.length_scale), 2, v)
        e = clock()
        t_pose.append(b - a), t_bez.append(c - b), t_set.append(d - c), t_obj.append(e - d)
    med = lambda x: float(np.median(x))  # noqa: E731
    p99 = lambda x: float(np.percentile(x, 99))  # noqa: E731
    tot = np.array(t_pose) + np.array(t_bez) + np.array(t_set)
    refit = {"key_poses": med(t_pose), "bezier": med(t_bez), "set_curve": med(t_set),
             "total_median": med(tot), "total_p99": p99(tot), "total_max": float(tot.max()),
             "BezierCurve_object": med(t_obj)}
    pt = best["per_tick"]
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                       "load_1min": os.getloadavg()[0]},
           "case": args.case, "T": args.T, "evaluator_build_or_cache_s": t_gen,
           "real_time_factor": best["real_time_factor"], "all_runs_rtf": [s["real_time_factor"] for s in runs],
           "per_tick_s": pt, "refits_in_loop": best["refits"], "refit_in_loop_mean_s": best["refit_mean"],
           "refit_alone_s": refit, "projection": best["projection"], "damping_impl": best["damping_impl"],
           "targets": {"real_time_factor_ge_5": best["real_time_factor"] >= 5.0,
                       "refit_le_1ms": refit["total_p99"] <= 1e-3}}
    us = lambda x: f"{1e6 * x:6.1f} µs"  # noqa: E731
    print(f"\ndressing loop, case ({args.case}), 1 kHz, best of {len(runs)}: "
          f"{best['real_time_factor']:.1f}× real time (target ≥ 5×)")
    print(f"  per tick: DS {us(pt['ds'])} | controller {us(pt['controller'])} | dynamics {us(pt['dynamics'])} | "
          f"camera + re-fit {us(pt['camera_and_refit'])} | total {us(pt['total'])}")
    print(f"  online re-fit ({args.refits} noisy keypoint sets): key poses {us(refit['key_poses'])} + "
          f"Bézier {us(refit['bezier'])} + set_curve {us(refit['set_curve'])} = median {us(refit['total_median'])}, "
          f"p99 {us(refit['total_p99'])} (target ≤ 1 ms)")
    print(f"  projection metric: {best['projection']}; damping: {best['damping_impl']}; "
          f"machine load {out['machine']['load_1min']:.1f}")
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0
