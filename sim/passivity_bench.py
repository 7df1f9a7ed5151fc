"""``cdsm bench sim --passivity``: the passivity bound tried to break in the Franka loop, and the
tank's cost on the nominal cases (issue 23, item 4). Two tables, one JSON.

Adversarial runs (case (i): the static arm, the camera as in every case, so the curve is
re-fitted to noisy keypoints 30 times a second; each adversary × the paper's law and the
passive one, :class:`cdsm_casadi.sim.dressing.Disturbance`):

* ``opposing``: 20 N always against the TCP's velocity, 0.5–11.5 s (the whole motion);
* ``resonant``: 20 N along y at the loop's natural frequency sqrt(λ1 k_NC / m), m the TCP's
  translational Cartesian mass at the start (Pinocchio), 0.5–11.5 s;
* ``random``: Gaussian 20 N per axis, redrawn every 50 ms, 0.5–11.5 s;
* ``stuck``: the garment snags at 1 s: the TCP held by 10⁴ N/m and 50 N s/m until 3 s (2 s),
  then released.

Each run audits the energy balance (``DressingConfig.audit``, see
:mod:`cdsm_casadi.sim.dressing`): R(t), what the environment received, against the bound W(0)
(kinetic + spring + initial tank; the paper's law gets the same allowance) plus the
integrator's slack (the positive part of semi-implicit Euler's energy error per tick,
measured from Pinocchio's M(q) and potential energy), at every tick. Row fields:
``passivity_violations`` (ticks with R > bound + slack + 1e-9 J), ``margin_min_J`` (the
smallest bound + slack − R), ``received_max_J``, ``bound_J``, ``integrator_slack_J``,
``storage_excess_max_J`` (max of W(t) + R(t) − W(0) − slack: ≤ 0 for a passive law, the energy
the law created otherwise), ``tank_min_J``, ``kappa_min``, ``energy_max_seen_J`` against
``energy_max_J`` (``above_budget``; the environment's own work can lift E above E_max, the
controller cannot: ``above_budget_beyond_environment`` compares E with max(E_max, W(0)) plus
``environment_work_in_J``, Σ max(τ_extᵀ q̇, 0) dt), ``peak_tcp_speed_m_s``, ``peak_command_force_N``; after the
stuck garment's release: ``release_peak_speed_m_s``, ``release_kinetic_max_J`` (½ q̇ᵀ M q̇) and
``release_energy_J`` (the largest drop of the stored energy W after the release: what it set
free), each against the budget (``release_under_budget``).

Nominal runs (cases i–v, T = 10 s, no adversary): the paper's law and the passive one,
``end_error_m`` (TCP position to γ(1) of the true arm), ``finish_time_s`` (phase 0.98), their
relative differences and ``within_10pct`` (10 % of the paper's, or 1 mm / 10 ms where the
paper's figure is smaller than that), and for the passive law ``tank_min_J``, ``kappa_min``,
``energy_max_seen_J``, ``energy_to_arm_J`` (the most the pushing hand ever received from the
robot, R's maximum: 0 where the pushes only put energy in) and ``peak_command_force_N`` (the sim has no contact model for the arm: the commanded
Cartesian force is the interaction force a rigid contact would see).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin

from .arm import curve_vector_from_poses, key_poses
from .dressing import DressingConfig, Disturbance, cases, finish_time, run_case, start_posture

ADVERSARIES = ("opposing", "resonant", "random", "stuck")
CONTROLLERS = ("paper", "passive")
NOMINAL_CASES = ("i", "ii", "iii", "iv", "v")
ADVERSARY_CASE = "i"


def natural_frequency(config: DressingConfig, panda) -> float:
    """sqrt(λ1 k_NC / m) (rad/s): the loop's normal spring against the TCP's translational
    Cartesian mass m at the start posture (the mean of Λ's translational eigenvalues)."""
    case = cases(config.T)[ADVERSARY_CASE]
    vec = curve_vector_from_poses(key_poses(case.arm(0.0), config.ring))
    q = start_posture(panda, vec[:7], config.start_offset)
    model, data = panda.model, panda.model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacement(model, data, panda.tcp)
    J = pin.getFrameJacobian(model, data, panda.tcp, pin.LOCAL)
    Minv = pin.computeMinverse(model, data, q)
    Minv = np.triu(Minv) + np.triu(Minv, 1).T
    lam = np.linalg.inv(J @ Minv @ J.T)[:3, :3]
    m = float(np.mean(np.linalg.eigvalsh(0.5 * (lam + lam.T))))
    return float(np.sqrt(config.passive.lambda1 * config.k_nc / m))


def adversary(kind: str, config: DressingConfig, panda) -> Disturbance:
    """The bench's adversary ``kind`` (see the module)."""
    if kind == "stuck":
        return Disturbance("stuck", 1.0, 3.0)
    if kind == "resonant":
        return Disturbance("resonant", 0.5, 11.5, freq=natural_frequency(config, panda))
    if kind in ("opposing", "random"):
        return Disturbance(kind, 0.5, 11.5)
    raise ValueError(f"adversary: unknown kind {kind} (one of {', '.join(ADVERSARIES)})")


def _command_force(res) -> np.ndarray:
    if res.passive is not None:
        return np.linalg.norm(res.passive["wrench"][:, 3:], axis=1)
    Dc = np.asarray(res.config.gains.D_c)
    return np.linalg.norm(Dc[:3] * (res.xd[:, 3:] - res.twist[:, 3:]), axis=1)


def adversary_row(kind: str, controller: str, evaluator, panda, sim_time: float = 12.0,
                  base: DressingConfig = DressingConfig(), keep: dict | None = None) -> dict:
    """One adversarial run, measured (see the module for the fields); ``keep``: a dict that
    receives the run's Result under (kind, controller)."""
    dist = adversary(kind, base, panda)
    cfg = replace(base, controller=controller, disturbance=dist, sim_time=sim_time)
    res = run_case(cases(cfg.T)[ADVERSARY_CASE], cfg, evaluator=evaluator, panda=panda)
    if keep is not None:
        keep[(kind, controller)] = res
    a, au, pa = res.stats["audit"], res.audit, res.stats.get("passive")
    speed = np.linalg.norm(res.twist[:, 3:], axis=1)
    e_max = cfg.passive.energy_max
    work_in = float(np.sum(np.maximum(au["external_power"], 0.0)) * cfg.dt)   # what F_ext put in, ≈
    row = {"adversary": kind, "controller": controller, "t0": dist.t0, "t1": dist.t1,
           "bound_J": a["bound_J"], "received_max_J": a["received_max_J"],
           "integrator_slack_J": a["integrator_slack_J"], "margin_min_J": a["margin_min_J"],
           "passivity_violations": a["passivity_violations"], "storage_excess_max_J": a["storage_excess_max_J"],
           "tank_min_J": pa["tank_min"] if pa else None, "kappa_min": pa["kappa_min"] if pa else None,
           "energy_max_seen_J": pa["energy_max_seen"] if pa else None, "energy_max_J": e_max,
           "environment_work_in_J": work_in,
           "above_budget": bool(pa["energy_max_seen"] > e_max) if pa else None,
           "above_budget_beyond_environment": bool(pa["energy_max_seen"] > max(e_max, a["bound_J"]) + work_in + 1e-9)
           if pa else None,
           "peak_tcp_speed_m_s": float(speed.max()), "peak_command_force_N": float(_command_force(res).max()),
           "final_phase": float(res.s[-1]), "real_time_factor": res.stats["real_time_factor"]}
    if kind == "stuck":
        after = res.t >= dist.t1
        k1 = int(np.argmax(after))
        kinetic = _kinetic(res, panda)
        W = au["storage"]
        row.update({"release_peak_speed_m_s": float(speed[after].max()),
                    "release_kinetic_max_J": float(kinetic[after].max()),
                    "release_energy_J": float(max(0.0, W[k1] - W[after].min()))})
        row["release_under_budget"] = bool(row["release_kinetic_max_J"] <= e_max and row["release_energy_J"] <= e_max)
    return row


def _kinetic(res, panda) -> np.ndarray:
    """½ q̇ᵀ M(q) q̇ per tick from the recorded joints (q̇ by the integrator's own difference)."""
    model, data = panda.model, panda.model.createData()
    dt = res.config.dt
    qd = np.vstack([np.diff(res.q, axis=0) / dt, np.zeros((1, res.q.shape[1]))])
    out = np.empty(len(res.t))
    for k, (q, v) in enumerate(zip(res.q, qd)):
        M = pin.crba(model, data, q)
        out[k] = 0.5 * float(v @ (np.triu(M) + np.triu(M, 1).T) @ v)
    return out


def nominal_row(case_name: str, evaluator, panda, base: DressingConfig = DressingConfig()) -> dict:
    """Case ``case_name`` under the paper's law and the passive one (see the module)."""
    out = {"case": case_name}
    for ctl in CONTROLLERS:
        cfg = replace(base, controller=ctl, audit=True)
        case = cases(cfg.T)[case_name]
        res = run_case(case, cfg, evaluator=evaluator, panda=panda)
        goal = key_poses(case.arm(float(res.t[-1])), cfg.ring)[2][4:]
        out[ctl] = {"end_error_m": float(np.linalg.norm(res.x[-1, 4:] - goal)), "finish_time_s": finish_time(res),
                    "energy_to_arm_J": float(res.audit["received"].max()),
                    "peak_command_force_N": float(_command_force(res).max()),
                    "real_time_factor": res.stats["real_time_factor"]}
        if ctl == "passive":
            pa = res.stats["passive"]
            out[ctl].update({"tank_min_J": pa["tank_min"], "kappa_min": pa["kappa_min"],
                             "energy_max_seen_J": pa["energy_max_seen"], "energy_max_J": pa["energy_max"]})
    p, q = out["paper"], out["passive"]
    out["end_error_rel_diff"] = (q["end_error_m"] - p["end_error_m"]) / p["end_error_m"]
    ok_err = abs(q["end_error_m"] - p["end_error_m"]) <= max(0.1 * p["end_error_m"], 1e-3)
    if p["finish_time_s"] is None or q["finish_time_s"] is None:
        out["finish_time_rel_diff"], ok_t = None, p["finish_time_s"] is None and q["finish_time_s"] is None
    else:
        out["finish_time_rel_diff"] = (q["finish_time_s"] - p["finish_time_s"]) / p["finish_time_s"]
        ok_t = abs(q["finish_time_s"] - p["finish_time_s"]) <= max(0.1 * p["finish_time_s"], 0.01)
    out["within_10pct"] = bool(ok_err and ok_t)
    return out


def print_tables(adv: list[dict], nominal: list[dict]) -> None:
    if adv:
        head = (f"{'adversary':<10}{'law':<8}{'received':>9}{'bound':>8}{'slack':>9}{'margin':>9}{'viol':>6}"
                f"{'excess':>9}{'tank min':>9}{'κ min':>6}{'E max':>7}{'peak v':>8}{'peak F':>8}")
        print(head)
        print("-" * len(head))
        for r in adv:
            tank = "—" if r["tank_min_J"] is None else f"{r['tank_min_J']:.3f}"
            kap = "—" if r["kappa_min"] is None else f"{r['kappa_min']:.2f}"
            em = "—" if r["energy_max_seen_J"] is None else f"{r['energy_max_seen_J']:.2f}"
            print(f"{r['adversary']:<10}{r['controller']:<8}{r['received_max_J']:>7.3f} J{r['bound_J']:>6.3f} J"
                  f"{r['integrator_slack_J']:>9.1e}{r['margin_min_J']:>7.3f} J{r['passivity_violations']:>6d}"
                  f"{r['storage_excess_max_J']:>7.3f} J{tank:>9}{kap:>6}{em:>7}{r['peak_tcp_speed_m_s']:>8.3f}"
                  f"{r['peak_command_force_N']:>6.1f} N")
        for r in adv:
            if r["adversary"] == "stuck":
                print(f"  stuck garment released ({r['controller']}): peak TCP speed {r['release_peak_speed_m_s']:.3f} m/s, "
                      f"kinetic ≤ {r['release_kinetic_max_J']:.4f} J, stored energy set free {r['release_energy_J']:.4f} J "
                      f"(budget {r['energy_max_J']:.2f} J: {'under' if r['release_under_budget'] else 'ABOVE'})")
    if nominal:
        print()
        head = (f"{'case':<5}{'end err paper':>14}{'passive':>9}{'finish paper':>13}{'passive':>9}{'≤10%':>6}"
                f"{'tank min':>10}{'κ min':>7}{'E max':>7}{'to arm':>9}{'peak F':>8}")
        print(head)
        print("-" * len(head))
        for r in nominal:
            p, q = r["paper"], r["passive"]
            ft = lambda v: "—" if v is None else f"{v:.2f} s"  # noqa: E731
            print(f"{r['case']:<5}{1000 * p['end_error_m']:>11.1f} mm{1000 * q['end_error_m']:>6.1f} mm"
                  f"{ft(p['finish_time_s']):>13}{ft(q['finish_time_s']):>9}{'yes' if r['within_10pct'] else 'NO':>6}"
                  f"{q['tank_min_J']:>8.3f} J{q['kappa_min']:>7.2f}{q['energy_max_seen_J']:>7.2f}"
                  f"{q['energy_to_arm_J']:>7.3f} J{q['peak_command_force_N']:>6.1f} N")


__all__ = ["ADVERSARIES", "CONTROLLERS", "NOMINAL_CASES", "adversary", "adversary_row", "natural_frequency",
           "nominal_row", "print_tables"]
