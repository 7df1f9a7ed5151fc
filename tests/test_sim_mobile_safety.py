"""The mobile manipulator's energy budget and tracker guard (issue 23, item 5; ``sim/mobile_dressing.py``).

* Defaults unchanged: the budget is on by default and leaves every case's run the same bit for bit
  as ``budget=None`` (the cases' energies stay under the fade, where ρ_b = 1 exactly).
* The budget, made to bind (E_max = 2 mJ, a fixed 2 kg robot mass: μ = 1.2 kg, a 5.8 cm/s cap):
  the commanded relative kinetic energy never above E_max where the budget saw the person within
  its radius (rounding only), the run without it above; the *actual* energy within the bound the
  platform's lag allows, derived per tick from the recorded commands (below); the case finishes.
* A 2 s dropout of the motion capture (guard on): the end effector slows to a stop, holds, resumes
  (ρ_g back at 1 after the resume time) and finishes; a 15 cm jump for 5 frames is rejected: the
  twist sent to the QP steps no more than without the fault, and 5× less than without the guard.

The lag bound. Per axis the platform is v ← v + α (u − v) (α = 1 − exp(−dt/τ)), clipped to the
velocity box that holds u (clipping only brings v nearer to u; no joint stops in these runs), u held
for the n = 5 steps of a control tick. So at tick k, with e_k = |v_k − u_{k−1}| per axis,
e_k ≤ (1 − α)ⁿ (e_{k−1} + |u_{k−1} − u_{k−2}|), e_0 = 0, and the end effector's speed
|J_v(q_k) v_k| ≤ |J_v(q_k) u_{k−1}| + Σᵢ ‖J_v(q_k)_{:,i}‖ e_{k,i}. The budget capped
½ μ |J_v(q_{k−1}) u_{k−1}|² ≤ E_max (the LOCAL Jacobian does not depend on the tracked base
pose), so E_actual,k ≤ E_max · ((|J_v(q_k) u_{k−1}| + δ_k) / |J_v(q_{k−1}) u_{k−1}|)².
"""
from __future__ import annotations

import json

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")

from cdsm_casadi import SE3, BezierCurve  # noqa: E402
from cdsm_casadi.extensions.budget import VelocityBudget  # noqa: E402
from cdsm_casadi.extensions.tracking import TrackerSettings, TwistBlend  # noqa: E402
from cdsm_casadi.sim.arm import key_poses  # noqa: E402
from cdsm_casadi.sim.dressing import TrackerFault  # noqa: E402
from cdsm_casadi.sim.mobile_dressing import (MANNEQUIN, MobileConfig, lag_factors, metrics,  # noqa: E402
                                             mobile_cases, run_mobile_case)

#: the commanded energy vs E_max: sat(E) ≤ E_max exactly; ρ² E rounds to a few ulps
ROUND = 1e-12
GUARD = TrackerSettings(rate=50.0)          # the motion capture's rate
TIGHT = VelocityBudget(energy_max=0.002, robot_mass=2.0)


@pytest.fixture(scope="module")
def evaluator():
    from cdsm_casadi.sim.mobile_dressing import nominal_evaluator
    return nominal_evaluator(MobileConfig())


def _run(robot, evaluator, name="near", **kw):
    return run_mobile_case(mobile_cases()[name], MobileConfig(**kw), evaluator=evaluator, robot=robot)


@pytest.mark.parametrize("name", ["near", "far"])
def test_default_budget_leaves_the_runs_unchanged(robot, evaluator, name):
    on = _run(robot, evaluator, name, sim_time=8.0)
    off = _run(robot, evaluator, name, sim_time=8.0, budget=None)
    assert isinstance(MobileConfig().budget, VelocityBudget) and MobileConfig().guard is None
    for k in ("q", "v", "u", "x", "xi", "s", "dist"):
        assert np.array_equal(getattr(on, k), getattr(off, k)), k
    b = on.stats["budget"]
    assert b["rho_min"] == 1.0 and b["ticks_scaled"] == 0
    assert b["peak_energy_cmd"] < 0.1 * (b["energy_max"] - on.config.budget.band)   # far below the fade
    assert off.rho_budget is None and "budget" not in off.stats and on.rho_guard is None


def _lag_bound_ratio(res, robot):
    """Per tick k ≥ 1: (|J_v(q_k) v_k|, the ratio of the module docstring's bound), J from the
    recorded true q."""
    model, data = robot.model, robot.model.createData()
    n_hold = int(round(1.0 / (res.config.platform.control_rate * res.config.platform.dt)))
    decay = (1.0 - lag_factors(robot, res.config.platform)) ** n_hold
    u_prev2 = np.zeros(robot.nv)
    e = np.zeros(robot.nv)
    speed, ratio = np.zeros(len(res.t)), np.full(len(res.t), np.inf)
    Jv_prev = None
    for k in range(len(res.t)):
        Jv = pin.computeFrameJacobian(model, data, res.q[k], robot.ee, pin.LOCAL)[:3]
        if k >= 1:
            u1 = res.u[k - 1]
            e = decay * (e + np.abs(u1 - u_prev2))
            assert np.all(np.abs(res.v[k] - u1) <= e + 1e-12)        # the recursion holds
            delta = np.linalg.norm(Jv, axis=0) @ e
            speed[k] = np.linalg.norm(Jv @ res.v[k])
            cmd = np.linalg.norm(Jv_prev @ u1)
            assert speed[k] <= np.linalg.norm(Jv @ u1) + delta + 1e-12
            if cmd > 0:
                ratio[k] = ((np.linalg.norm(Jv @ u1) + delta) / cmd) ** 2
            u_prev2 = u1
        Jv_prev = Jv
    return speed, ratio


def test_budget_caps_the_energy_near_the_person(robot, evaluator):
    res = _run(robot, evaluator, budget=TIGHT)
    free = _run(robot, evaluator, budget=None)
    assert res.stats["limit_hits"] == 0 and res.stats["qp_failures"] == 0
    near = res.budget_dist <= TIGHT.radius
    assert near.sum() > 100
    # commanded: never above E_max where the budget saw the person within its radius
    assert res.energy_cmd[near].max() <= TIGHT.energy_max * (1 + ROUND)
    assert res.stats["budget"]["ticks_scaled"] > 100 and res.stats["budget"]["rho_min"] < 0.6
    # the run without the budget goes above it (so the check above can fail)
    data = robot.model.createData()
    v_free = np.array([pin.computeFrameJacobian(robot.model, data, q, robot.ee, pin.LOCAL)[:3] @ u
                       for q, u in zip(free.q, free.u)])       # the commanded linear velocity
    assert TIGHT.energy(v_free)[free.person_dist <= TIGHT.radius].max() > 2 * TIGHT.energy_max
    # actual: within the lag bound, tick by tick, where the previous tick's command was capped
    speed, ratio = _lag_bound_ratio(res, robot)
    e_act = 0.5 * TIGHT.reduced_mass(TIGHT.robot_mass) * speed ** 2
    assert np.allclose(e_act, res.energy_actual, rtol=1e-9, atol=1e-15)
    k = np.nonzero(near[:-1])[0] + 1
    assert np.all(e_act[k] <= TIGHT.energy_max * ratio[k] * (1 + ROUND))
    assert e_act[k].max() > 0.9 * TIGHT.energy_max                 # the cap is reached
    m = metrics(res, robot)
    assert m["success"] and m["end_pose_error"]["position"] < 0.01
    assert m["safety"]["peak_energy_cmd_near_J"] <= TIGHT.energy_max * (1 + ROUND)


def test_dropout_stops_holds_resumes_and_finishes(robot, evaluator):
    t0, t1 = 4.0, 6.0
    res = _run(robot, evaluator, guard=GUARD, faults=(TrackerFault("dropout", t0, t1),))
    g, t = res.stats["guard"], res.t
    dt = res.config.dt
    last = res.cam_t[res.cam_t < t0].max()
    held = (t >= last + GUARD.timeout + GUARD.braking_time + dt) & (t < t1)
    assert g["timeouts"] == 1 and held.sum() > 40 and np.all(res.rho_guard[held] == 0.0)
    speed = np.linalg.norm(np.diff(res.x[:, 4:], axis=0), axis=1) / dt
    i = np.nonzero(held)[0]
    before = speed[np.nonzero(t < t0)[0][-1]]
    assert before > 0.03                                            # it was moving
    # stopped: what leaks is the QP's posture pull through the platform's lag (the base, τ = 0.2 s,
    # still at 3.9 cm/s when the hold starts: the start posture holds the tool off to the base's
    # side, so the base follows the travel): 5.7 mm/s four ticks in, 2 mm/s by the end (it was
    # < 5 mm/s with the gripper along the arm); scaling the pull by ρ too leaves 15 mm/s (the
    # pull's arm motion had been cancelling the base's residual): not done
    assert speed[i[4:-1]].max() < 0.006
    assert np.linalg.norm(res.x[i[-1], 4:] - res.x[i[0], 4:]) < 0.01  # and held in place
    # resumes: three frames, then ρ_g back at 1 over the resume time
    back = np.nonzero((t >= t1) & (res.rho_guard >= 1.0))[0][0]
    assert g["time_to_resume_s"] == pytest.approx(t[back] - t1)
    lo, hi = GUARD.resume_time - dt, GUARD.resume_time + GUARD.resume_frames / GUARD.rate + 2 * dt
    assert lo <= g["time_to_resume_s"] <= hi
    m = metrics(res, robot)
    assert m["success"] and m["end_pose_error"]["position"] < 0.01
    assert m["safety"]["time_to_resume_s"] == g["time_to_resume_s"] and m["safety"]["guard_rho_min"] == 0.0


def test_jump_is_rejected_and_does_not_step_the_twist(robot, evaluator):
    jump = (TrackerFault("jump", 8.0, 8.1, size=0.15),)             # 5 frames at 50 Hz
    kw = dict(sim_time=14.0)
    guarded = _run(robot, evaluator, guard=GUARD, faults=jump, **kw)
    nominal = _run(robot, evaluator, guard=GUARD, **kw)
    unguarded = _run(robot, evaluator, faults=jump, **kw)
    plain = _run(robot, evaluator, **kw)

    def steps(r):
        return np.linalg.norm(np.diff(r.xi, axis=0), axis=1)
    assert guarded.stats["guard"]["rejected_keypoints"] >= 5 and guarded.stats["guard"]["confirmed_moves"] == 0
    assert guarded.stats["guard"]["rho_min"] == 1.0                 # a rejected glitch does not brake
    # the twist's largest step: no more than the fault-free guarded run's, far below the unguarded
    assert steps(guarded).max() <= steps(nominal).max() * (1 + 1e-9)
    assert steps(unguarded).max() > 5 * steps(guarded).max()
    # the blend: the guarded twist steps less at the 20 Hz curve switches than the raw one
    assert steps(nominal).max() < 0.5 * steps(plain).max()
    # a switch's jump Δ is spread over the window: the blend's part of a tick's step ≤ (3/2)(dt/window)‖Δ‖
    assert TwistBlend(nominal.config.blend_window).step_bound(nominal.config.dt, 1.0) == pytest.approx(0.375)
    M = SE3(length_scale=0.1)
    goal = key_poses(MANNEQUIN, guarded.config.ring)[2][4:]
    ends = np.array([BezierCurve.from_vector(M, 2, v).end_point[4:] for v in guarded.curve_vec])
    ends_u = np.array([BezierCurve.from_vector(M, 2, v).end_point[4:] for v in unguarded.curve_vec])
    assert np.linalg.norm(ends - goal, axis=1).max() < 0.02
    assert np.linalg.norm(ends_u - goal, axis=1).max() > 0.1


def test_cli_mobile_guard_fault_and_budget(tmp_path, capsys):
    from cdsm_casadi.frontends.cli import main
    assert main(["sim", "dressing", "--robot", "mobile", "--case", "near", "--sim-time", "3", "--no-html",
                 "--no-plots", "--fault", "dropout:1:1.5", "--energy-max", "0.003", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "mobile_near.json").read_text())
    sf = m["safety"]
    assert sf["energy_max_J"] == 0.003 and sf["peak_energy_cmd_near_J"] <= 0.003 * (1 + ROUND)
    assert sf["guard_rho_min"] == 0.0 and sf["faults"] == [{"kind": "dropout", "t0": 1.0, "t1": 1.5, "size": 0.15}]
    assert "success" in m and sf["time_to_resume_s"] is not None
    out = capsys.readouterr().out
    assert "budget: E_max 0.003 J" in out and "guard: ρ min 0.00" in out
    for argv, match in ((["--robot", "mobile", "--energy-max", "-1"], "energy_max must be finite and > 0"),
                        (["--robot", "mobile", "--energy-max", "1", "--no-budget"], "exclude each other"),
                        (["--energy-max", "1"], "are for --robot mobile"),
                        (["--robot", "mobile", "--controller", "passive"], "--controller, --latency and --disturbance are for")):
        with pytest.raises(SystemExit, match=match):
            main(["sim", "dressing", *argv, "--sim-time", "0.5", "--no-html", "--no-plots", "--out", str(tmp_path)])


def test_bad_mobile_safety_config_raises():
    with pytest.raises(ValueError, match="budget must be a VelocityBudget"):
        MobileConfig(budget=1.5)
    with pytest.raises(ValueError, match="guard must be a TrackerSettings"):
        MobileConfig(guard=True)
    with pytest.raises(ValueError, match="guard_hold must be one of"):
        MobileConfig(guard_hold="damping")
    with pytest.raises(ValueError, match="blend_window must be finite"):
        MobileConfig(blend_window=0.0)
    with pytest.raises(ValueError, match="faults must be TrackerFault"):
        MobileConfig(faults=("dropout",))
