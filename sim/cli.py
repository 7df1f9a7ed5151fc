"""``cdsm sim dressing``: run the dressing cases headless and write their outputs.

    cdsm sim dressing --case iii                 # one case → results/sim/case_iii_*
    cdsm sim dressing --case all --out DIR       # all five, plus DIR/summary.json
    cdsm sim dressing --case v --view            # live meshcat server instead of files
    cdsm sim dressing --case iii --fixed-damping # apply fixed damping (variable = comparison)
    cdsm sim dressing --robot mobile --case far  # the mobile manipulator → results/sim/mobile_far_*
    cdsm sim dressing --case iii --controller passive          # the passive law with an energy tank
    cdsm sim dressing --case v --fault dropout:1.5:2.0 --fault jump:3.0:3.1:0.15   # the guard on
    cdsm sim dressing --case v --guard --latency 0.1             # frames reach the guard 100 ms late
    cdsm sim dressing --robot mobile --case all  # near, side, far, move, sway + mobile_summary.json
    cdsm sim dressing --robot mobile --fault dropout:4:6 --energy-max 0.002   # guard on, a tighter budget
    cdsm sim dressing --robot mobile --case cross --no-avoidance   # the person measured, not avoided

Per case: ``case_<c>.json`` (figures: distance after each push, time back within 1 cm, end
pose error, peak torque, loop timings), ``case_<c>_{se3,twists,torques,distance}.png`` (with
``--controller passive`` also ``case_<c>_passive.png``: tank, power flows, energy budget, force)
and ``case_<c>.html`` (meshcat animation, self-contained, with the tank's gauge for the passive
controller; ``--no-html`` skips it). The mobile
manipulator (``--robot mobile``): ``mobile_<c>.json`` (end pose error, time to finish, distance to
the curve, the elbow reconfiguration, limit margins, loop timings, and under ``safety`` the energy
budget's and the tracker guard's figures: peak relative kinetic energy near the person against
E_max, the lowest ρ of each, the time to resume after the faults; ``success``),
``mobile_<c>_{path,velocities,distance}.png`` and ``mobile_<c>.html``.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from cdsm_casadi.core._io import atomic_write_text
from cdsm_casadi import SE3, BezierCurve
from cdsm_casadi.core.messages import show
from cdsm_casadi.extensions.budget import VelocityBudget
from cdsm_casadi.extensions.tracking import TrackerSettings

CASES = ("i", "ii", "iii", "iv", "v", "vi")
MOBILE_CASES = ("near", "side", "far", "move", "sway", "cross")


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="sim_command", required=True)
    p = sub.add_parser("dressing", help="the dressing cases: Franka (i)–(v), or the mobile manipulator")
    p.add_argument("--robot", choices=("franka", "mobile"), default="franka",
                   help="franka (torque loop, default) or mobile (Kinova on a planar base, velocity QP)")
    p.add_argument("--case", choices=CASES + MOBILE_CASES + ("all",), default=None,
                   help=f"franka: {', '.join(CASES)} (default iii); mobile: {', '.join(MOBILE_CASES)} "
                        "(default near); or all")
    p.add_argument("--out", default="results/sim/", help="output directory (default results/sim/)")
    p.add_argument("--view", action="store_true", help="open a live meshcat server instead of writing HTML")
    p.add_argument("--fixed-damping", action="store_true",
                   help="apply fixed damping (D = I); the variable damping is recorded for comparison")
    p.add_argument("--T", type=float, default=10.0, help="DS duration along the curve [s] (default 10)")
    p.add_argument("--sim-time", type=float, default=None,
                   help="simulated time [s] (default: the case's, 1.6 T for the Franka)")
    p.add_argument("--solver", default="daqp", choices=("daqp", "qpoases", "osqp", "proxqp"),
                   help="mobile: the QP solver (CasADi conic plugin, default daqp)")
    p.add_argument("--threshold", type=float, default=0.05, help="variable damping blend distance (default 0.05)")
    p.add_argument("--noise", type=float, default=0.002, help="keypoint noise std [m] (default 0.002)")
    p.add_argument("--dropout-rate", type=float, default=0.4, help="tracking dropouts per second (default 0.4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-html", action="store_true", help="skip the meshcat HTML export")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument("--controller", choices=("paper", "passive"), default="paper",
                   help="franka: paper (τ = Jᵀ D_c (D f − ẋ) + …, default) or passive (the library's "
                        "PassiveController: energy tank and budget)")
    p.add_argument("--guard", action="store_true",
                   help="the tracker guard between the camera (mobile: the motion capture) and the curve re-fit")
    p.add_argument("--fault", action="append", default=[], metavar="KIND:T0:T1[:SIZE]",
                   help="inject a tracker fault (dropout | jump, SIZE in m, default 0.15) for "
                        "T0 ≤ t < T1 [s]; repeatable; implies --guard")
    p.add_argument("--latency", type=float, default=0.0, metavar="S",
                   help="franka: camera latency [s]: each frame reaches the tracker S after its capture, "
                        "stamped with its capture time (default 0)")
    p.add_argument("--disturbance", default=None, metavar="KIND:T0:T1[:SIZE]",
                   help="franka: an adversarial force at the TCP (opposing | resonant | random | stuck, SIZE in N, "
                        "default 20) for T0 ≤ t < T1 [s]; the energy balance is audited (stats.audit in the JSON)")
    p.add_argument("--energy-max", type=float, default=None, metavar="J",
                   help="mobile: the energy budget's E_max near the person [J] (default 1.5, ISO/TS 15066 upper "
                        "arm; the budget is on by default)")
    p.add_argument("--no-budget", action="store_true", help="mobile: no energy budget")
    p.add_argument("--no-avoidance", action="store_true",
                   help="the person not avoided, only measured (Franka: no repulsive field; mobile: no person rows, "
                        "no acceleration limits, no slowdown)")


def _parse_window(text: str, flag: str, cls):
    """``KIND:T0:T1[:SIZE]`` → ``cls(KIND, T0, T1[, SIZE])`` (``SystemExit`` naming ``flag`` if malformed)."""
    parts = text.split(":")
    if len(parts) not in (3, 4):
        raise SystemExit(f"cdsm sim dressing: {flag} wants KIND:T0:T1[:SIZE], got {show(text)}")
    try:
        nums = [float(v) for v in parts[1:]]
    except ValueError:
        raise SystemExit(f"cdsm sim dressing: {flag} wants numbers for T0, T1, SIZE, got {show(text)}") from None
    try:
        return cls(parts[0], nums[0], nums[1], *nums[2:])
    except ValueError as exc:
        raise SystemExit(f"cdsm sim dressing: {flag} {show(text)}: {exc}") from None


def parse_fault(text: str):
    """``KIND:T0:T1[:SIZE]`` → :class:`cdsm_casadi.sim.dressing.TrackerFault` (``SystemExit`` if malformed)."""
    # optional: the sim extra (Pinocchio)
    from .dressing import TrackerFault
    return _parse_window(text, "--fault", TrackerFault)


def parse_disturbance(text: str):
    """``KIND:T0:T1[:SIZE]`` → :class:`cdsm_casadi.sim.dressing.Disturbance` (``SystemExit`` if malformed)."""
    # optional: the sim extra (Pinocchio)
    from .dressing import Disturbance
    return _parse_window(text, "--disturbance", Disturbance)


def viz_inputs(res, fps: float = 30.0, curve_rate: float = 5.0, curve_samples: int = 40) -> dict:
    """Decimate a run to ``fps`` frames and ≤ ``curve_rate`` curve snapshots per second (and the
    tank's level, for the passive controller: ``tank`` of :func:`cdsm_casadi.sim.viz.build_scene`)."""
    step = max(int(round(1.0 / (fps * res.config.dt))), 1)
    idx = np.arange(0, res.t.size, step)
    ic = np.clip(np.searchsorted(res.cam_t, res.t[idx], side="right") - 1, 0, None)
    M = SE3(length_scale=res.config.length_scale)
    s = np.linspace(0.0, 1.0, curve_samples)
    snaps_t, snaps = [], []
    last = -np.inf
    for tc, vec in zip(res.curve_t, res.curve_vec):
        if tc - last >= 1.0 / curve_rate - 1e-9:
            snaps_t.append(tc)
            snaps.append(BezierCurve.from_vector(M, 2, vec)(s))
            last = tc
    out = dict(t=res.t[idx], q=res.q[idx], ee=res.x[idx],
               curve=(np.array(snaps_t), np.array(snaps)), keypoints=res.keypoints_true[ic],
               pushes=[p.as_dict() for p in res.case.pushes], fps=fps, title=res.case.title)
    if getattr(res, "passive", None) is not None:       # the passive controller: the tank's gauge
        out["tank"] = (res.t[idx], res.passive["tank"][idx], float(res.config.passive.tank_max))
    return out


def mobile_viz_inputs(res, fps: float = 30.0) -> dict:
    """:func:`viz_inputs` of a mobile run, with the base path drawn on the floor."""
    out = viz_inputs(res, fps=fps)
    idx = np.minimum(np.searchsorted(res.t, out["t"]), len(res.t) - 1)
    out["floor_path"] = res.base[idx, :2]
    out["title"] = f"mobile manipulator: {res.case.title}"
    return out


def _scene(args, out, stem, model, visual_model, inputs) -> list:
    """A case's meshcat scene: served live (``--view``, until Enter) or written as
    ``<out>/<stem>.html`` (unless ``--no-html``); returns the files written."""
    if args.view:
        # optional: the sim extra (meshcat)
        from . import viz
        live = viz.open_live(model, visual_model, **inputs)
        print("meshcat live: press Enter for the next case (Ctrl-C to stop)")
        try:
            sys.stdin.readline()
        finally:
            live.close()
    elif not args.no_html:
        try:
            # optional: the sim extra (meshcat)
            from . import viz
        except ImportError as exc:
            print(f"  (meshcat HTML skipped: {exc})")
        else:
            return [str(viz.export_html(out / f"{stem}.html", model, visual_model, **inputs))]
    return []


def run(args) -> int:
    if args.sim_command != "dressing":
        raise SystemExit(f"cdsm sim: unknown command {show(args.sim_command)}")
    try:
        # optional: the sim extra (Pinocchio)
        import pinocchio  # noqa: F401
    except ImportError as exc:
        raise SystemExit(f"cdsm sim: needs Pinocchio ({exc}); install the simulation extra with "
                         "pip install -e '.[sim]'") from None
    valid = MOBILE_CASES if args.robot == "mobile" else CASES
    if args.case is None:
        args.case = valid[0] if args.robot == "mobile" else "iii"
    if args.case != "all" and args.case not in valid:
        raise SystemExit(f"cdsm sim dressing: --case {args.case} is not a case of --robot {args.robot} "
                         f"(choose from {', '.join(valid)}, all)")
    if args.robot == "mobile":
        if args.controller != "paper" or args.latency or args.disturbance:
            raise SystemExit("cdsm sim dressing: --controller, --latency and --disturbance are for --robot franka")
        return run_mobile(args)
    if args.energy_max is not None or args.no_budget:
        raise SystemExit("cdsm sim dressing: --energy-max and --no-budget are for --robot mobile (the Franka's "
                         "passive controller has its own budget)")
    faults = tuple(parse_fault(f) for f in args.fault)
    # optional: the sim extra (Pinocchio, meshcat)
    from .dressing import Camera, DressingConfig, VariableDamping, cases, metrics, run_case
    from .dsgen import dressing_evaluator
    from .robot import load_panda
    if not (np.isfinite(args.T) and args.T > 0):
        raise SystemExit("cdsm sim dressing: --T must be positive")
    try:
        camera = Camera(noise=args.noise, dropout_rate=args.dropout_rate, latency=args.latency)
    except ValueError as exc:
        raise SystemExit(f"cdsm sim dressing: {exc}") from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = DressingConfig(T=args.T, sim_time=args.sim_time, seed=args.seed, fixed_damping=args.fixed_damping,
                         damping=VariableDamping(0.5, 2.0, args.threshold), camera=camera)
    if args.controller != "paper":
        cfg = replace(cfg, controller=args.controller)
    if args.guard or faults:
        cfg = replace(cfg, guard=TrackerSettings(), faults=faults)
    if args.disturbance:
        cfg = replace(cfg, disturbance=parse_disturbance(args.disturbance))
    if args.no_avoidance:
        cfg = replace(cfg, avoidance=None)
    all_cases = cases(args.T)
    names = CASES if args.case == "all" else (args.case,)
    panda = load_panda()
    ev = None
    summary = {}
    for name in names:
        case = all_cases[name]
        if ev is None:
            # optional: the sim extra (Pinocchio, meshcat)
            from .arm import curve_vector_from_poses, key_poses
            t0 = time.perf_counter()
            vec = curve_vector_from_poses(key_poses(case.arm(0.0), cfg.ring))
            ev = dressing_evaluator(BezierCurve.from_vector(SE3(cfg.length_scale), 2, vec),
                                    k_tc=cfg.k_tc, k_nc=cfg.k_nc, k_g=cfg.k_g, duration=cfg.T,
                                    damping=cfg.damping)
            print(f"generated DS evaluator: {ev.directory} ({time.perf_counter() - t0:.1f} s)")
        res = run_case(replace(case), cfg, evaluator=ev, panda=panda)
        m = metrics(res)
        stem = f"case_{name}"
        files = []
        if not args.no_plots:
            # lazy: matplotlib only for plots
            from .plots import save_all
            files += [str(p) for p in save_all(res, out, stem)]
        files += _scene(args, out, stem, panda.model, panda.visual_model, viz_inputs(res))
        m["files"] = files
        atomic_write_text(out / f"{stem}.json", json.dumps(m, indent=1))
        summary[name] = m
        _print(m)
        print_person(m)
    if len(names) > 1:
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
        print(f"wrote {out / 'summary.json'}")
    return 0


def run_mobile(args) -> int:
    """``cdsm sim dressing --robot mobile``: the mobile manipulator cases (see sim/mobile_dressing.py)."""
    # optional: the sim extra (Pinocchio, meshcat)
    from .arm import curve_vector_from_poses, key_poses
    from .dressing import VariableDamping
    from .dsgen import dressing_evaluator
    from .mobile import load_mobile
    from .mobile_dressing import MobileConfig, arm_only_residual, metrics, mobile_cases, run_mobile_case
    if not (np.isfinite(args.T) and args.T > 0):
        raise SystemExit("cdsm sim dressing: --T must be positive")
    if args.no_budget and args.energy_max is not None:
        raise SystemExit("cdsm sim dressing: --energy-max and --no-budget exclude each other")
    faults = tuple(parse_fault(f) for f in args.fault)
    budget = VelocityBudget()
    if args.no_budget:
        budget = None
    elif args.energy_max is not None:
        try:
            budget = VelocityBudget(energy_max=args.energy_max)
        except ValueError as exc:
            raise SystemExit(f"cdsm sim dressing: --energy-max: {exc}") from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = MobileConfig(T=args.T, sim_time=args.sim_time, seed=args.seed, solver=args.solver,
                       damping=VariableDamping(0.5, 2.0, args.threshold), budget=budget)
    if args.guard or faults:
        cfg = replace(cfg, guard=TrackerSettings(rate=cfg.capture.rate), faults=faults)
    if args.no_avoidance:
        cfg = replace(cfg, avoidance=None)
    all_cases = mobile_cases(args.T)
    names = MOBILE_CASES if args.case == "all" else (args.case,)
    robot = load_mobile()
    t0 = time.perf_counter()
    vec = curve_vector_from_poses(key_poses(all_cases[names[0]].arm(0.0), cfg.ring))
    ev = dressing_evaluator(BezierCurve.from_vector(SE3(cfg.length_scale), 2, vec), k_tc=cfg.k_tc,
                            k_nc=cfg.k_nc, k_g=cfg.k_g, duration=cfg.T, damping=cfg.damping)
    print(f"generated DS evaluator: {ev.directory} ({time.perf_counter() - t0:.1f} s)")
    summary = {}
    for name in names:
        case = all_cases[name]
        res = run_mobile_case(case, cfg, evaluator=ev, robot=robot)
        m = metrics(res, robot)
        m["arm_only_residual_to_goal_m"] = arm_only_residual(robot, case, cfg)
        stem = f"mobile_{name}"
        files = []
        if not args.no_plots:
            # lazy: matplotlib only for plots
            from .plots import save_mobile
            files += [str(p) for p in save_mobile(res, out, stem)]
        inputs = mobile_viz_inputs(res)
        files += _scene(args, out, stem, robot.model, robot.visual_model, inputs)
        m["files"] = files
        atomic_write_text(out / f"{stem}.json", json.dumps(m, indent=1))
        summary[name] = m
        print_mobile(m)
        print_person(m)
    if len(names) > 1:
        atomic_write_text(out / "mobile_summary.json", json.dumps(summary, indent=1))
        print(f"wrote {out / 'mobile_summary.json'}")
    return 0


def print_person(m: dict) -> None:
    """The person-as-obstacle line (issue 24): the smallest clearance, contacts, the sleeve path."""
    p = m.get("person")
    if p is None:
        return
    pairs = ", ".join(sorted(p["contact_pairs"], key=p["contact_pairs"].get, reverse=True)[:3])
    print(f"  person: min clearance {100 * p['min_clearance_m']:.1f} cm (t = {p['min_clearance_t']:.2f} s), "
          f"contacts {p['contacts']} ticks{' (' + pairs + ')' if pairs else ''}; sleeve path (exempt) "
          f"{100 * p['sleeve_clearance_m']:.1f} cm; avoidance {'on' if p['avoidance'] else 'off'}")


def print_mobile(m: dict) -> None:
    st, e, lm = m["stats"], m["end_pose_error"], m["limit_margins"]
    fin = "never" if m["time_to_finish"] is None else f"after {m['time_to_finish']:.2f} s"
    print(f"mobile, {m['title']}: {st['sim_time']:.1f} s simulated in {st['wall_time']:.2f} s "
          f"({st['real_time_factor']:.1f}× real time); finished {fin} (bound {m['finish_bound']:.0f} s); "
          f"arm-only IK residual to γ(1) from the start base pose {100 * m.get('arm_only_residual_to_goal_m', 0):.1f} cm")
    after = m["max_dist_pos_after_reaching"]
    after = "never reached" if after is None else f"max distance after reaching it {100 * after:.2f} cm (position)"
    print(f"  end pose error {1000 * e['position']:.1f} mm, {np.rad2deg(e['rotation_rad']):.2f}°; the curve: {after}; "
          f"base travel {m['base_travel']:.2f} m")
    el = m["elbow_reconfiguration"]
    if el:
        print(f"  elbow (s̃ ∈ {el['phase_window']}, t = {el['t0']:.1f}–{el['t1']:.1f} s): max distance "
              f"{100 * el['dist_pos_max']:.2f} cm (position), {100 * el['dist_max']:.2f} cm (SE(3)); base moved "
              f"{el['base_travel']:.2f} m, turned {np.rad2deg(el['base_turn_rad']):.1f}°")
    pt = st["per_control_tick"]
    print(f"  limits: joint position margin {lm['position_min_rad']:.2f} rad, velocity ≤ "
          f"{100 * lm['velocity_max_over_limit']:.0f} % of its limit, self-collision distance ≥ "
          f"{100 * lm['collision_min_m']:.1f} cm; {st['qp_failures']} QP failures, {st['limit_hits']} joint stops")
    print(f"  per 40 Hz tick: DS {1e6 * pt['ds']:.0f} µs | QP {1e6 * pt['qp']:.0f} µs | budget {1e6 * pt.get('budget', 0.0):.0f} µs | "
          f"integration {1e6 * pt['integration']:.0f} µs | capture + re-fit {1e6 * pt['capture_and_refit']:.0f} µs | "
          f"total {1e6 * pt['total']:.0f} µs")
    sf = m.get("safety") or {}
    if sf.get("energy_max_J") is not None:
        cmd, act = sf["peak_energy_cmd_near_J"], sf["peak_energy_actual_near_J"]
        near = "never near the person" if cmd is None else \
            f"peak relative kinetic energy near the person {1000 * cmd:.2f} mJ commanded, {1000 * act:.2f} mJ actual"
        print(f"  budget: E_max {sf['energy_max_J']:.3g} J, {near}, ρ min {sf['budget_rho_min']:.2f}")
    if sf.get("guard_rho_min") is not None:
        res = sf["time_to_resume_s"]
        res = "—" if res is None else f"{res:.2f} s"
        print(f"  guard: ρ min {sf['guard_rho_min']:.2f}, resumed {res} after the faults, largest twist step "
              f"{sf['max_twist_step']:.4f} a tick; success {m['success']}")


def _print(m: dict) -> None:
    st = m["stats"]
    print(f"{m['title']} [{m['damping']} damping]: {st['sim_time']:.1f} s simulated in {st['wall_time']:.2f} s "
          f"({st['real_time_factor']:.1f}× real time), {st['refits']} curve re-fits, "
          f"{st['tracker_rejected']} camera frames rejected ({st['dropouts']} dropouts)")
    for p in m["pushes"]:
        back = "never" if p["time_back_within_tol"] is None else f"{p['time_back_within_tol']:.2f} s"
        print(f"  push {p['label']:<26s} t = {p['t0']:5.2f}–{p['t1']:5.2f} s: max dist {100 * p['dist_max']:.1f} cm "
              f"(position {100 * p['dist_pos_max']:.1f} cm), back within 1 cm after {back}")
    e = m["end_pose_error"]
    print(f"  end pose error: {1000 * e['position']:.1f} mm, {np.rad2deg(e['rotation_rad']):.2f}°; final phase "
          f"{m['final_phase']:.3f}; peak torque {m['peak_torque']['max']:.1f} N m "
          f"({100 * m['peak_torque']['max_over_limit']:.0f} % of its limit)")
    pa = st.get("passive")
    if pa:
        print(f"  passive: tank min {pa['tank_min']:.3f} J, end {pa['tank_end']:.3f} J; energy E ≤ "
              f"{pa['energy_max_seen']:.3f} J (budget {pa['energy_max']:.2f} J, ρ min {pa['budget_rho_min']:.2f}); "
              f"peak wrench force {pa['peak_wrench_force']:.1f} N")
    au = st.get("audit")
    if au:
        print(f"  energy audit: the environment received ≤ {au['received_max_J']:.3f} J against the bound "
              f"{au['bound_J']:.3f} J + {au['integrator_slack_J']:.1e} J (integrator); "
              f"{au['passivity_violations']} ticks above it")
    gd = st.get("guard")
    if gd:
        print(f"  guard: status {gd['status']}, ρ min {gd['rho_min']:.2f}, largest desired-twist step "
              f"{gd['xd_step_max']:.4f} a tick")
