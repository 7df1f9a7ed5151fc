"""``cdsm bench sim --faults``: the dressing under tracker faults, the tracker guard on (issue 23,
item 4): cases (iii) and (v) × the faults of :data:`FAULTS`, one row each.

Faults (frames at 30 Hz; :class:`cdsm_casadi.sim.dressing.TrackerFault` and the camera's noise):

* ``none``: the guard on, no injected fault (the sim camera's noise stays; its own random
  dropouts are off in the bench's base config, :func:`bench_config`, so each row holds its fault only);
* ``jump_15cm_3frames``: all three keypoints offset 15 cm (a confident wrong estimate) for 3 frames;
* ``dropout_0.5s``, ``dropout_2s``: no keypoints for 0.5 s / 2 s;
* ``outliers_5pct``: 5 % of the frames (drawn with the row's seed) each a one-frame 15 cm jump of
  one random keypoint;
* ``noise_3x``: the camera's keypoint noise tripled (2 → 6 mm std).

100 ms latency is not run: the sim's camera has no latency model (the guard itself handles
stamps; ``tests/test_tracking.py``). Fault windows start at ``fault_t0`` (default 1.5 s).

Row fields (JSON; names say what they hold): ``success`` (dressed: TCP position within
``success_tol`` of γ(1) of the true arm at the end), ``end_error_m``, ``holding_still_at_end``
(TCP speed < 5 mm/s), ``peak_tcp_speed_m_s`` (translational), ``peak_command_force_N`` (the
force part of the commanded Cartesian wrench: the paper's D_c (D f − ẋ), or the passive law's F;
the sim has no contact model for the arm), ``max_twist_step`` (largest ‖Δ desired twist‖ between
two 1 ms ticks, (ω, v) mixed units as recorded), ``time_to_resume_s`` (from the end of the last
fault window to the guard's ρ back at 1; None if the guard never slowed after the fault began),
``rho_min``, ``tank_min_J`` and ``energy_max_seen_J`` (passive controller only, else None),
``real_time_factor``.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .arm import key_poses
from .dressing import Camera, DressingConfig, TrackerFault, cases, run_case
from cdsm_casadi.core.messages import show
from cdsm_casadi.extensions.tracking import TrackerSettings

FAULT_CASES = ("iii", "v")
FAULTS = ("none", "jump_15cm_3frames", "dropout_0.5s", "dropout_2s", "outliers_5pct", "noise_3x")
NOT_RUN = {"latency_100ms": "the sim's camera has no latency model"}


def bench_config(T: float = 6.0, sim_time: float = 13.0, controller: str = "passive", seed: int = 0) -> DressingConfig:
    """The bench's base: T = 6 s, 13 s simulated (room for a 2 s hold and the resume), the
    camera's own random dropouts off (the injected faults alone)."""
    return DressingConfig(T=T, sim_time=sim_time, controller=controller, seed=seed,
                          camera=Camera(dropout_rate=0.0))


def fault_config(name: str, base: DressingConfig, t0: float = 1.5) -> DressingConfig:
    """``base`` with the guard on and the fault ``name`` injected (see the module)."""
    frame = 1.0 / base.camera.rate
    cfg = replace(base, guard=base.guard or TrackerSettings())
    if name == "none":
        return cfg
    if name == "jump_15cm_3frames":
        return replace(cfg, faults=(TrackerFault("jump", t0, t0 + 2.5 * frame, size=0.15),))
    if name == "dropout_0.5s":
        return replace(cfg, faults=(TrackerFault("dropout", t0, t0 + 0.5),))
    if name == "dropout_2s":
        return replace(cfg, faults=(TrackerFault("dropout", t0, t0 + 2.0),))
    if name == "outliers_5pct":
        rng = np.random.default_rng([base.seed, 5])
        sim_time = base.sim_time if base.sim_time is not None else 16.0
        frames = np.nonzero(rng.uniform(size=int(sim_time / frame)) < 0.05)[0]
        return replace(cfg, faults=tuple(TrackerFault("jump", k * frame - 0.25 * frame, k * frame + 0.5 * frame,
                                                      size=0.15, keypoints=(int(rng.integers(3)),))
                                         for k in frames if k > 0))
    if name == "noise_3x":
        return replace(cfg, camera=replace(cfg.camera, noise=3.0 * cfg.camera.noise))
    raise ValueError(f"fault_config: unknown fault {show(name)} (one of {', '.join(FAULTS)})")


def fault_row(case_name: str, fault: str, base: DressingConfig, evaluator, panda,
              success_tol: float = 0.015, t0: float = 1.5) -> dict:
    """Run one case under one fault (guard on) and measure it (see the module for the fields)."""
    cfg = fault_config(fault, base, t0)
    case = cases(cfg.T)[case_name]
    res = run_case(case, cfg, evaluator=evaluator, panda=panda)
    t = res.t
    goal = key_poses(case.arm(float(t[-1])), cfg.ring)[2][4:]
    end_err = float(np.linalg.norm(res.x[-1, 4:] - goal))
    speed = np.linalg.norm(res.twist[:, 3:], axis=1)
    if res.passive is not None:
        force = np.linalg.norm(res.passive["wrench"][:, 3:], axis=1)
    else:
        force = np.linalg.norm(np.asarray(cfg.gains.D_c[:3]) * (res.xd[:, 3:] - res.twist[:, 3:]), axis=1)
    resume = None
    if cfg.faults:
        t_end = max(f.t1 for f in cfg.faults)
        after = t >= min(f.t0 for f in cfg.faults)
        if res.rho[after].min() < 1.0:
            back = np.nonzero((t >= t_end) & (res.rho >= 1.0))[0]
            resume = float(t[back[0]] - t_end) if back.size else float("inf")
    pa = res.stats.get("passive")
    return {"case": case_name, "fault": fault, "controller": cfg.controller,
            "success": bool(end_err <= success_tol), "success_tol_m": success_tol, "end_error_m": end_err,
            "holding_still_at_end": bool(speed[-1] < 0.005), "final_phase": float(res.s[-1]),
            "peak_tcp_speed_m_s": float(speed.max()), "peak_command_force_N": float(force.max()),
            "max_twist_step": float(np.linalg.norm(np.diff(res.xd, axis=0), axis=1).max()),
            "time_to_resume_s": resume, "rho_min": float(res.rho.min()),
            "tank_min_J": pa["tank_min"] if pa else None, "energy_max_seen_J": pa["energy_max_seen"] if pa else None,
            "faults_injected": len(cfg.faults), "real_time_factor": res.stats["real_time_factor"]}


def print_table(rows: list[dict]) -> None:
    """One table: a row per (case, fault)."""
    head = (f"{'case':<5}{'fault':<19}{'ok':<4}{'end err':>9}{'peak v':>9}{'peak F':>8}{'max Δxd':>9}"
            f"{'resume':>8}{'ρ min':>7}{'tank min':>10}")
    print(head)
    print("-" * len(head))
    for r in rows:
        res = "—" if r["time_to_resume_s"] is None else f"{r['time_to_resume_s']:.2f} s"
        tank = "—" if r["tank_min_J"] is None else f"{r['tank_min_J']:.3f} J"
        print(f"{r['case']:<5}{r['fault']:<19}{'yes' if r['success'] else 'no':<4}{1000 * r['end_error_m']:>6.1f} mm"
              f"{r['peak_tcp_speed_m_s']:>7.3f}/s{r['peak_command_force_N']:>6.1f} N{r['max_twist_step']:>9.4f}"
              f"{res:>8}{r['rho_min']:>7.2f}{tank:>10}")
