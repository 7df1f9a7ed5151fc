"""real-time factor of the Franka dressing torque loop (DS + damping + controller + dynamics)

Runs the dressing loop of ``cdsm_casadi.sim.dressing`` (case iii by default: pushes, keypoint noise,
dropouts, the arm curve rebuilt at 30 Hz) ``--repeats`` times and reports the best real-time
factor (simulated time / wall time of the whole loop, recording included), the time per
1 ms tick split into DS (generated C evaluator + variable damping), controller (kinematics,
Jacobian, impedance law, null space, limits), dynamics (push wrench, ``pin.aba``,
integration) and camera + re-fit; then the online re-fit of the 2-segment arm curve alone:
key poses from the keypoints, closed-form Bézier, and ``set_curve`` (the generated prepare),
timed separately over ``--refits`` noisy keypoint sets. Targets (issue 8): ≥ 5× real time,
re-fit ≤ 1 ms. Needs the ``sim`` extra (Pinocchio).

``--robot mobile``: the mobile manipulator's loop (``cdsm_casadi.sim.mobile_dressing``, case ``far`` by
default): the best real-time factor of ``--repeats`` runs (target ≥ 20×), the time per 40 Hz
control tick split into DS (the generated evaluator, 20 Hz, averaged over the control ticks),
QP (kinematics at the tracked base, building the QP, the solve), integration (the platform's
lag, saturation and ``pin.integrate`` at 200 Hz) and capture + re-fit; then every QP of one run
solved again by each shipped solver (DAQP, qpOASES, OSQP, PROXQP through CasADi ``conic``):
time per solve and the largest difference from DAQP's solution, and the unconstrained
minimiser (a damped least-squares step, ``numpy.linalg.solve``) with how often it breaks a
bound or a collision row.

``--faults``: the dressing under tracker faults (``cdsm_casadi.sim.fault_bench``);
``--passivity``: the passivity bound tried to break with adversarial forces, the paper's law
against the passive one, and the tank's cost on the nominal cases
(``cdsm_casadi.sim.passivity_bench``; ``bench_sim_passivity.json``).
"""
from __future__ import annotations

import json
from dataclasses import replace
import os
import platform
import time
from pathlib import Path

import numpy as np

from ...core._io import atomic_write_text
from cdsm_casadi import SE3, BezierCurve


MOBILE_CASES = ("near", "side", "far", "move", "sway")


def add_arguments(p):
    p.add_argument("--robot", default="franka", choices=("franka", "mobile"))
    p.add_argument("--case", default=None, choices=("i", "ii", "iii", "iv", "v") + MOBILE_CASES,
                   help="franka: i–v (default iii); mobile: near, side, far, move, sway (default far)")
    p.add_argument("--T", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--refits", type=int, default=2000)
    p.add_argument("--out", default=None,
                   help="JSON output (default results/bench_sim.json, mobile: results/bench_sim_mobile.json; "
                        "--faults / --passivity: a directory, default results/, gets bench_sim_faults.json / "
                        "bench_sim_passivity.json)")
    p.add_argument("--faults", action="store_true",
                   help="franka: cases iii and v × tracker faults with the guard on: one table + JSON")
    p.add_argument("--passivity", action="store_true",
                   help="franka: the passivity bound under adversarial forces (paper vs passive law) and the "
                        "tank's cost on cases i–v: two tables + JSON")
    p.add_argument("--controller", default="passive", choices=("paper", "passive"),
                   help="--faults: the Franka controller (default passive)")
    p.add_argument("--sim-time", type=float, default=13.0, help="--faults: simulated time per row [s] (default 13)")
    p.add_argument("--only", action="append", default=[], metavar="CASE:FAULT",
                   help="--faults: run only these rows (repeatable), e.g. v:dropout_0.5s; --passivity: "
                        "ADVERSARY:LAW (e.g. opposing:paper) or nominal:CASE")


def run(args) -> int:
    try:
        # optional: the sim extra (Pinocchio)
        import pinocchio  # noqa: F401
    except ImportError:
        raise SystemExit("cdsm bench sim: needs Pinocchio; install the simulation extra with "
                         "pip install -e '.[sim]'") from None
    if args.robot == "mobile":
        return run_mobile(args)
    if args.faults and args.passivity:
        raise SystemExit("cdsm bench sim: --faults and --passivity are two benches; run them one at a time")
    if args.faults:
        return run_faults(args)
    if args.passivity:
        return run_passivity(args)
    if args.case is None:
        args.case = "iii"
    if args.case in MOBILE_CASES:
        raise SystemExit(f"cdsm bench sim: --case {args.case} is a mobile case (add --robot mobile)")
    if args.out is None:
        args.out = "results/bench_sim.json"
    # optional: the sim extra (Pinocchio, meshcat)
    from cdsm_casadi.sim.arm import curve_vector_from_poses, key_poses
    from cdsm_casadi.sim.dressing import ARM_NOMINAL, DressingConfig, cases, run_case
    from cdsm_casadi.sim.dsgen import dressing_evaluator
    from cdsm_casadi.sim.robot import load_panda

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
    # the same case with the passive law (energy tank, budget, ports in joint space): issue 23
    pruns = []
    for r in range(max(args.repeats, 1)):
        res = run_case(case, replace(cfg, controller="passive"), evaluator=ev, panda=panda)
        pruns.append(res.stats)
    pbest = max(pruns, key=lambda s: s["real_time_factor"])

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
           "passive": {"real_time_factor": pbest["real_time_factor"],
                       "all_runs_rtf": [s["real_time_factor"] for s in pruns], "per_tick_s": pbest["per_tick"],
                       "implementation": pbest["passive"]["implementation"]},
           "per_tick_s": pt, "refits_in_loop": best["refits"], "refit_in_loop_mean_s": best["refit_mean"],
           "refit_alone_s": refit, "projection": best["projection"], "damping_impl": best["damping_impl"],
           "targets": {"real_time_factor_ge_5": best["real_time_factor"] >= 5.0,
                       "passive_real_time_factor_ge_5": pbest["real_time_factor"] >= 5.0,
                       "refit_le_1ms": refit["total_p99"] <= 1e-3}}
    us = lambda x: f"{1e6 * x:6.1f} µs"  # noqa: E731
    print(f"\ndressing loop, case ({args.case}), 1 kHz, best of {len(runs)}: "
          f"{best['real_time_factor']:.1f}× real time (target ≥ 5×)")
    print(f"  per tick: DS {us(pt['ds'])} | controller {us(pt['controller'])} | dynamics {us(pt['dynamics'])} | "
          f"camera + re-fit {us(pt['camera_and_refit'])} | total {us(pt['total'])}")
    ppt = pbest["per_tick"]
    print(f"  passive law ({pbest['passive']['implementation']} tick, ports in joint space): "
          f"{pbest['real_time_factor']:.1f}× real time (target ≥ 5×), controller {us(ppt['controller'])} a tick, "
          f"total {us(ppt['total'])}")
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


def run_faults(args) -> int:
    """``cdsm bench sim --faults``: see ``cdsm_casadi.sim.fault_bench``."""
    # optional: the sim extra (Pinocchio)
    from cdsm_casadi.sim.dressing import nominal_evaluator
    from cdsm_casadi.sim.fault_bench import FAULT_CASES, FAULTS, NOT_RUN, bench_config, fault_row, print_table
    from cdsm_casadi.sim.robot import load_panda

    T = 6.0 if args.T == 10.0 else args.T          # the bench's default T is 6 s (short rows)
    rows = [(c, f) for c in FAULT_CASES for f in FAULTS]
    if args.only:
        want = [tuple(o.split(":", 1)) for o in args.only]
        bad = [o for o, w in zip(args.only, want) if w not in rows]
        if bad:
            raise SystemExit(f"cdsm bench sim --faults: --only {bad[0]} is not a row (CASE:FAULT, cases "
                             f"{', '.join(FAULT_CASES)}, faults {', '.join(FAULTS)})")
        rows = want
    base = bench_config(T=T, sim_time=args.sim_time, controller=args.controller)
    ev = nominal_evaluator(base)
    panda = load_panda()
    out_rows = []
    for c, f in rows:
        out_rows.append(fault_row(c, f, base, ev, panda))
    print(f"dressing under tracker faults: guard on, controller {args.controller}, T = {T:g} s, "
          f"{args.sim_time:g} s simulated per row")
    print_table(out_rows)
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
           "T": T, "sim_time": args.sim_time, "controller": args.controller, "rows": out_rows,
           "not_run": NOT_RUN,
           "all_success": all(r["success"] for r in out_rows),
           "all_dressed_or_holding_still": all(r["dressed_or_holding_still"] for r in out_rows),
           "none_above_budget": all(not r["above_budget"] for r in out_rows) if args.controller == "passive" else None}
    d = Path(args.out or "results/")
    d.mkdir(parents=True, exist_ok=True)
    path = d / "bench_sim_faults.json"
    atomic_write_text(path, json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0


def run_passivity(args) -> int:
    """``cdsm bench sim --passivity``: see ``cdsm_casadi.sim.passivity_bench``."""
    # optional: the sim extra (Pinocchio)
    from cdsm_casadi.sim.dressing import DressingConfig, nominal_evaluator
    from cdsm_casadi.sim.passivity_bench import (ADVERSARIES, CONTROLLERS, NOMINAL_CASES, adversary_row,
                                                 nominal_row, print_tables)
    from cdsm_casadi.sim.robot import load_panda

    adv = [(a, c) for a in ADVERSARIES for c in CONTROLLERS]
    nom = list(NOMINAL_CASES)
    if args.only:
        want = [tuple(o.split(":", 1)) for o in args.only]
        bad = [o for o, w in zip(args.only, want) if w not in adv and not (w[0] == "nominal" and w[1:] and w[1] in nom)]
        if bad:
            raise SystemExit(f"cdsm bench sim --passivity: --only {bad[0]} is not a row (ADVERSARY:LAW with "
                             f"{', '.join(ADVERSARIES)} × {', '.join(CONTROLLERS)}, or nominal:CASE with "
                             f"{', '.join(NOMINAL_CASES)})")
        adv = [w for w in want if w in adv]
        nom = [w[1] for w in want if w[0] == "nominal"]
    base = DressingConfig(T=args.T)
    ev = nominal_evaluator(base)
    panda = load_panda()
    kept: dict = {}
    adv_rows = [adversary_row(a, c, ev, panda, base=base, keep=kept) for a, c in adv]
    nom_rows = [nominal_row(c, ev, panda, base=base) for c in nom]
    print(f"passivity of F_ext ↦ ẋ in the Franka loop, T = {args.T:g} s, case (i) with the camera's re-fits; "
          f"bound: W(0) + the integrator's slack, every tick")
    print_tables(adv_rows, nom_rows)
    passive_rows = [r for r in adv_rows if r["controller"] == "passive"]
    paper_rows = [r for r in adv_rows if r["controller"] == "paper"]
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "T": args.T,
           "adversarial": adv_rows, "nominal": nom_rows,
           "passive_violations_total": sum(r["passivity_violations"] for r in passive_rows),
           "paper_violations_total": sum(r["passivity_violations"] for r in paper_rows),
           "targets": {"passive_zero_violations": all(r["passivity_violations"] == 0 for r in passive_rows),
                       "paper_violates_somewhere": any(r["passivity_violations"] > 0 for r in paper_rows)
                       if paper_rows else None,
                       "nominal_within_10pct": all(r["within_10pct"] for r in nom_rows) if nom_rows else None}}
    d = Path(args.out or "results/")
    d.mkdir(parents=True, exist_ok=True)
    if ("opposing", "paper") in kept and ("opposing", "passive") in kept:
        # lazy: matplotlib only for plots
        from cdsm_casadi.sim.plots import plot_passivity
        fig = plot_passivity({c: kept[("opposing", c)] for c in ("paper", "passive")}, d / "passivity_opposing.png",
                             title="a force always opposing the TCP's velocity (20 N): the energy the environment "
                                   "receives against W(0)")
        out["figure"] = str(fig)
        print(f"wrote {fig}")
    path = d / "bench_sim_passivity.json"
    atomic_write_text(path, json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0


def run_mobile(args) -> int:
    """``cdsm bench sim --robot mobile`` (see the module doc)."""
    # optional: the sim extra (Pinocchio, meshcat)
    from cdsm_casadi.sim.arm import curve_vector_from_poses, key_poses
    from cdsm_casadi.sim.dsgen import dressing_evaluator
    from cdsm_casadi.sim.mobile import load_mobile
    from cdsm_casadi.sim.mobile_control import SOLVER_OPTIONS, VelocityQP, random_problem
    from cdsm_casadi.sim.mobile_dressing import MobileConfig, mobile_cases, run_mobile_case

    case_name = args.case or "far"
    if case_name not in MOBILE_CASES:
        raise SystemExit(f"cdsm bench sim --robot mobile: --case must be one of {', '.join(MOBILE_CASES)}")
    out_path = Path(args.out or "results/bench_sim_mobile.json")
    cfg = MobileConfig(T=args.T)
    case = mobile_cases(args.T)[case_name]
    robot = load_mobile()
    t0 = time.perf_counter()
    vec = curve_vector_from_poses(key_poses(case.arm(0.0), cfg.ring))
    ev = dressing_evaluator(BezierCurve.from_vector(SE3(cfg.length_scale), 2, vec), k_tc=cfg.k_tc,
                            k_nc=cfg.k_nc, k_g=cfg.k_g, duration=cfg.T, damping=cfg.damping)
    t_gen = time.perf_counter() - t0
    runs = []
    problems: list = []
    for r in range(max(args.repeats, 1)):
        res = run_mobile_case(case, cfg, evaluator=ev, robot=robot, problems=problems if r == 0 else None)
        runs.append(res.stats)
        print(f"  run {r + 1}: {res.stats['sim_time']:.1f} s simulated in {res.stats['wall_time']:.2f} s "
              f"({res.stats['real_time_factor']:.1f}× real time)")
    best = max(runs, key=lambda s: s["real_time_factor"])

    # every QP of the first run, and as many at random states and twists (where limits bind),
    # solved again by each solver
    rng = np.random.default_rng(0)
    qp0 = VelocityQP(robot, cfg.gains)
    sets = {"run": problems, "random": [random_problem(qp0, rng, twist_scale=0.5)[0] for _ in problems]}
    solvers, dls = {}, {}
    clock = time.perf_counter
    for set_name, probs in sets.items():
        ref = None
        # the run's QPs carry the person rows of the avoidance (on by default), the random ones none
        extra = probs[0].A.shape[0] - qp0.person_rows - len(probs[0].collision_distance) if probs else 0
        for name in SOLVER_OPTIONS:
            qp = VelocityQP(robot, cfg.gains, solver=name, person_rows=extra)
            sol, ts = [], []
            for p in probs:
                a = clock()
                u, _ = qp.solve(p)
                ts.append(clock() - a)
                sol.append(u)
            sol = np.array(sol)
            if ref is None:
                ref = sol
            solvers.setdefault(name, {})[set_name] = {
                "median_s": float(np.median(ts)), "p99_s": float(np.percentile(ts, 99)), "failures": qp.failures,
                "max_diff_from_daqp": float(np.abs(sol - ref).max())}
        viol, ts = 0, []
        for p in probs:
            a = clock()
            u = np.linalg.solve(p.H, -p.g)
            ts.append(clock() - a)
            viol += bool(np.any(u < p.lbx - 1e-9) or np.any(u > p.ubx + 1e-9) or np.any(p.A @ u < p.lba - 1e-9))
        dls[set_name] = {"median_s": float(np.median(ts)), "problems_breaking_a_limit": viol, "problems": len(probs)}
    pt = best["per_control_tick"]
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_1min": os.getloadavg()[0]},
           "robot": "mobile", "case": case_name, "T": args.T, "evaluator_build_or_cache_s": t_gen,
           "real_time_factor": best["real_time_factor"], "all_runs_rtf": [s["real_time_factor"] for s in runs],
           "per_control_tick_s": pt, "ds_per_call_s": best["ds_per_call"], "rates_hz": best["rates_hz"],
           "qp_solver": best["qp_solver"], "qp_failures": best["qp_failures"], "solvers": solvers,
           "unconstrained_least_squares": dls, "targets": {"real_time_factor_ge_20": best["real_time_factor"] >= 20.0}}
    us = lambda x: f"{1e6 * x:6.1f} µs"  # noqa: E731
    print(f"\nmobile dressing loop, case {case_name}, 40 Hz control / 20 Hz DS / 200 Hz platform, best of "
          f"{len(runs)}: {best['real_time_factor']:.1f}× real time (target ≥ 20×)")
    print(f"  per control tick: DS {us(pt['ds'])} ({us(best['ds_per_call'])} a call) | QP {us(pt['qp'])} | "
          f"integration {us(pt['integration'])} | capture + re-fit {us(pt['capture_and_refit'])} | recording "
          f"{us(pt['recording'])} | total {us(pt['total'])}")
    for set_name, what in (("run", "the QPs of run 1"), ("random", "as many at random states and twists")):
        print(f"  {what} ({len(problems)}; 9 variables, 18 bounds, {sets[set_name][0].A.shape[0]} collision and "
              f"person rows):")
        for name, s_ in solvers.items():
            s_ = s_[set_name]
            print(f"    {name:<8s} median {us(s_['median_s'])}, p99 {us(s_['p99_s'])}, {s_['failures']} failures, "
                  f"max |u − u_daqp| {s_['max_diff_from_daqp']:.1e}")
        d_ = dls[set_name]
        print(f"    unconstrained least squares (numpy solve) {us(d_['median_s'])}: breaks a limit in "
              f"{d_['problems_breaking_a_limit']} of {d_['problems']}")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_path, json.dumps(out, indent=1))
    print(f"wrote {out_path}")
    return 0
