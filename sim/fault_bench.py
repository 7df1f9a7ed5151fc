"""``cdsm bench sim --faults``: the dressing under tracker faults, the tracker guard on (issue 23,
item 4): cases (iii) and (v) × the faults of :data:`FAULTS`, one row each.

Faults (frames at 30 Hz, captured every 33 ticks of 1 ms: :meth:`Camera.frame_ticks`;
:class:`cdsm_casadi.sim.dressing.TrackerFault` and the camera's own settings):

* ``none``: the guard on, no injected fault (the sim camera's noise stays; its own random
  dropouts are off in the bench's base config, :func:`bench_config`, so each row holds its fault only);
* ``jump_10cm_1frame``, ``jump_15cm_3frames``, ``jump_20cm_5frames`` (:data:`JUMPS`): all three
  keypoints offset by 10 / 15 / 20 cm along one random direction (a confident wrong estimate) in
  exactly 1 / 3 / 5 consecutive frames, the first captured at or after ``t0`` — the issue's
  "keypoint jumps of 10–20 cm for 1–5 frames" at its corners and its middle;
* ``dropout_0.5s``, ``dropout_2s``: no keypoints for 0.5 s / 2 s;
* ``outliers_5pct``: 5 % of the frames (drawn with the row's seed) each a one-frame 15 cm jump of
  one random keypoint;
* ``latency_100ms``: every frame delivered to the guard 100 ms after its capture, stamped with
  its capture time (``Camera(latency=0.1)``), the whole run;
* ``noise_3x``: the camera's keypoint noise tripled (2 → 6 mm std).

Fault windows start at ``t0`` (default 1.5 s).

Row fields (JSON; names say what they hold): ``success`` (dressed: TCP position within
``success_tol`` of γ(1) of the true arm at the end), ``end_error_m``, ``holding_still_at_end``
(TCP speed < 5 mm/s), ``peak_tcp_speed_m_s`` (translational), ``peak_command_force_N`` (the
force part of the commanded Cartesian wrench: the paper's D_c (D f − ẋ), or the passive law's F;
the sim has no contact model for the arm), ``max_twist_step`` (largest ‖Δ desired twist‖ between
two 1 ms ticks, (ω, v) mixed units as recorded), ``time_to_resume_s`` (from the end of the last
fault window to the guard's ρ back at 1; None if the guard never slowed after the fault began),
``rho_min``, ``tank_min_J``, ``kappa_min`` (the spring's scale: < 1 where a re-fit's ΔV was paid
from the spring), ``energy_max_seen_J`` and ``above_budget`` (E above E_max at any tick; passive
controller only, else None), ``dressed_or_holding_still`` (the issue's target for every row),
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
#: jump faults: name → (offset [m], consecutive frames)
JUMPS = {"jump_10cm_1frame": (0.10, 1), "jump_15cm_3frames": (0.15, 3), "jump_20cm_5frames": (0.20, 5)}
FAULTS = ("none", *JUMPS, "dropout_0.5s", "dropout_2s", "outliers_5pct", "latency_100ms", "noise_3x")
NOT_RUN: dict = {}      # issue 23's faults not run here, with the reason (none left)


def bench_config(T: float = 6.0, sim_time: float = 13.0, controller: str = "passive", seed: int = 0) -> DressingConfig:
    """The bench's base: T = 6 s, 13 s simulated (room for a 2 s hold and the resume), the
    camera's own random dropouts off (the injected faults alone)."""
    return DressingConfig(T=T, sim_time=sim_time, controller=controller, seed=seed,
                          camera=Camera(dropout_rate=0.0))


def frame_window(base: DressingConfig, t0: float, frames: int) -> tuple[float, float]:
    """[a, b) holding exactly ``frames`` consecutive camera frames of ``base``, the first one
    captured at or after ``t0`` (margins of a quarter and a half frame against rounding)."""
    period = base.camera.frame_ticks(base.dt) * base.dt
    j0 = max(int(np.ceil(t0 / period - 1e-9)), 1)
    return (j0 - 0.25) * period, (j0 + frames - 0.5) * period


def fault_config(name: str, base: DressingConfig, t0: float = 1.5) -> DressingConfig:
    """``base`` with the guard on and the fault ``name`` injected (see the module)."""
    cfg = replace(base, guard=base.guard or TrackerSettings())
    if name == "none":
        return cfg
    if name in JUMPS:
        size, frames = JUMPS[name]
        return replace(cfg, faults=(TrackerFault("jump", *frame_window(base, t0, frames), size=size),))
    if name == "dropout_0.5s":
        return replace(cfg, faults=(TrackerFault("dropout", t0, t0 + 0.5),))
    if name == "dropout_2s":
        return replace(cfg, faults=(TrackerFault("dropout", t0, t0 + 2.0),))
    if name == "outliers_5pct":
        rng = np.random.default_rng([base.seed, 5])
        sim_time = base.sim_time if base.sim_time is not None else 16.0
        period = base.camera.frame_ticks(base.dt) * base.dt
        frames = np.nonzero(rng.uniform(size=int(sim_time / period)) < 0.05)[0]
        return replace(cfg, faults=tuple(TrackerFault("jump", *frame_window(base, k * period, 1),
                                                      size=0.15, keypoints=(int(rng.integers(3)),))
                                         for k in frames if k > 0))
    if name == "latency_100ms":
        return replace(cfg, camera=replace(cfg.camera, latency=0.1))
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
            "kappa_min": pa["kappa_min"] if pa else None,
            "above_budget": bool(pa["energy_max_seen"] > pa["energy_max"]) if pa else None,
            "dressed_or_holding_still": bool(end_err <= success_tol or speed[-1] < 0.005),
            "faults_injected": len(cfg.faults), "real_time_factor": res.stats["real_time_factor"]}


def print_table(rows: list[dict]) -> None:
    """One table: a row per (case, fault)."""
    head = (f"{'case':<5}{'fault':<20}{'ok':<4}{'end err':>9}{'peak v':>9}{'peak F':>8}{'max Δxd':>9}"
            f"{'resume':>8}{'ρ min':>7}{'tank min':>10}")
    print(head)
    print("-" * len(head))
    for r in rows:
        res = "—" if r["time_to_resume_s"] is None else f"{r['time_to_resume_s']:.2f} s"
        tank = "—" if r["tank_min_J"] is None else f"{r['tank_min_J']:.3f} J"
        print(f"{r['case']:<5}{r['fault']:<20}{'yes' if r['success'] else 'no':<4}{1000 * r['end_error_m']:>6.1f} mm"
              f"{r['peak_tcp_speed_m_s']:>7.3f}/s{r['peak_command_force_N']:>6.1f} N{r['max_twist_step']:>9.4f}"
              f"{res:>8}{r['rho_min']:>7.2f}{tank:>10}")
