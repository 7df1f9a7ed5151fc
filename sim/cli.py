"""``cdsm sim dressing``: run the dressing cases headless and write their outputs.

    cdsm sim dressing --case iii                 # one case → results/sim/case_iii_*
    cdsm sim dressing --case all --out DIR       # all five, plus DIR/summary.json
    cdsm sim dressing --case v --view            # live meshcat server instead of files
    cdsm sim dressing --case iii --fixed-damping # apply fixed damping (variable = comparison)

Per case: ``case_<c>.json`` (figures: distance after each push, time back within 1 cm, end
pose error, peak torque, loop timings), ``case_<c>_{se3,twists,torques,distance}.png`` and
``case_<c>.html`` (meshcat animation, self-contained; ``--no-html`` skips it).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from cdsm_casadi._io import atomic_write_text

CASES = ("i", "ii", "iii", "iv", "v")


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="sim_command", required=True)
    p = sub.add_parser("dressing", help="the Franka dressing cases (i)–(v) of the paper")
    p.add_argument("--case", choices=CASES + ("all",), default="iii")
    p.add_argument("--out", default="results/sim/", help="output directory (default results/sim/)")
    p.add_argument("--view", action="store_true", help="open a live meshcat server instead of writing HTML")
    p.add_argument("--fixed-damping", action="store_true",
                   help="apply fixed damping (D = I); the variable damping is recorded for comparison")
    p.add_argument("--T", type=float, default=10.0, help="DS duration along the curve [s] (default 10)")
    p.add_argument("--sim-time", type=float, default=None, help="simulated time [s] (default 1.6 T)")
    p.add_argument("--threshold", type=float, default=0.05, help="variable damping blend distance (default 0.05)")
    p.add_argument("--noise", type=float, default=0.002, help="keypoint noise std [m] (default 0.002)")
    p.add_argument("--dropout-rate", type=float, default=0.4, help="tracking dropouts per second (default 0.4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-html", action="store_true", help="skip the meshcat HTML export")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")


def _viz_inputs(res, fps: float = 30.0, curve_rate: float = 5.0, curve_samples: int = 40) -> dict:
    """Decimate a run to ``fps`` frames and ≤ ``curve_rate`` curve snapshots per second."""
    from cdsm_casadi import SE3, BezierCurve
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
    return dict(t=res.t[idx], q=res.q[idx], ee=res.x[idx],
                curve=(np.array(snaps_t), np.array(snaps)), keypoints=res.keypoints_true[ic],
                pushes=[p.as_dict() for p in res.case.pushes], fps=fps, title=res.case.title)


def run(args) -> int:
    if args.sim_command != "dressing":
        raise SystemExit(f"cdsm sim: unknown command {args.sim_command!r}")
    try:
        import pinocchio  # noqa: F401
    except ImportError as exc:
        raise SystemExit(f"cdsm sim: needs Pinocchio ({exc}); install the simulation extra with "
                         "pip install -e '.[sim]'") from None
    from .dressing import Camera, DressingConfig, VariableDamping, cases, metrics, run_case
    from .dsgen import dressing_evaluator
    from .robot import load_panda
    if not (np.isfinite(args.T) and args.T > 0):
        raise SystemExit("cdsm sim dressing: --T must be positive")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = DressingConfig(T=args.T, sim_time=args.sim_time, seed=args.seed, fixed_damping=args.fixed_damping,
                         damping=VariableDamping(0.5, 2.0, args.threshold),
                         camera=Camera(noise=args.noise, dropout_rate=args.dropout_rate))
    all_cases = cases(args.T)
    names = CASES if args.case == "all" else (args.case,)
    panda = load_panda()
    ev = None
    summary = {}
    for name in names:
        case = all_cases[name]
        if ev is None:
            from cdsm_casadi import SE3, BezierCurve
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
            from .plots import save_all
            files += [str(p) for p in save_all(res, out, stem)]
        if args.view:
            from . import viz
            live = viz.open_live(panda.model, panda.visual_model, **_viz_inputs(res))
            print("meshcat live: press Enter for the next case (Ctrl-C to stop)")
            try:
                sys.stdin.readline()
            finally:
                live.close()
        elif not args.no_html:
            try:
                from . import viz
            except ImportError as exc:
                print(f"  (meshcat HTML skipped: {exc})")
            else:
                files.append(str(viz.export_html(out / f"{stem}.html", panda.model, panda.visual_model,
                                                 **_viz_inputs(res))))
        m["files"] = files
        atomic_write_text(out / f"{stem}.json", json.dumps(m, indent=1))
        summary[name] = m
        _print(m)
    if len(names) > 1:
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
        print(f"wrote {out / 'summary.json'}")
    return 0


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
