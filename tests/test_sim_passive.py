"""The passive controller in the Franka dressing loop and the ``cdsm sim dressing`` flags (issue 23,
item 4): ``DressingConfig(controller="passive")`` against the paper's law on the nominal cases
(iii) and (v): end pose error and finish time within 10 %; the tank carried across the ticks and
recorded; the ``--fault`` / ``--controller`` parsing; the default stays the paper's law.

Passivity tried to break in the loop (``cdsm_casadi.sim.passivity_bench``): each adversary
against the passive law, at every tick, R(t) ≤ W(0) + slack(t) + 1e-9 J, where the slack is
the positive part of the integrator's own energy error (semi-implicit Euler, measured per tick
from Pinocchio's M(q) and potential energy; the only error the balance leaves, since the law
settles each tick's exact joint work) and 1e-9 J the rounding of ≈ 10⁴ sums of terms ≤ 1 J;
the same audit on the paper's law must show a violation (else the test could not fail). The
audit's R is checked against an independent sum of the disturbance force times the TCP's
recorded displacement."""
from __future__ import annotations

import argparse

import numpy as np
import pytest

pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")

from cdsm_casadi.extensions.tracking import TrackerSettings  # noqa: E402
from cdsm_casadi.sim import cli  # noqa: E402
from cdsm_casadi.sim import dressing as cd_dressing  # noqa: E402
from cdsm_casadi.sim.dressing import (DressingConfig, TrackerFault, cases, finish_time, metrics,  # noqa: E402
                                      nominal_evaluator, run_case)
from cdsm_casadi.sim.passive_loop import LoopPassiveController, PassiveSettings  # noqa: E402
from cdsm_casadi.sim.passivity_bench import ADVERSARIES, adversary_row  # noqa: E402

T = 10.0


@pytest.fixture(scope="module")
def evaluator():
    return nominal_evaluator(DressingConfig(T=T))     # compiled once, retargeted by each run


@pytest.mark.parametrize("name", ["iii", "v"])
def test_passive_matches_the_paper_law_on_nominal_cases(panda, evaluator, name):
    """End position error and finish time (phase 0.98) of the passive law within 10 % of the
    paper's (or within 1 mm / 10 ms where the paper's is tiny); the tank never empties and E stays
    under the budget, so the tank does not cost the task."""
    out = {}
    for ctl in ("paper", "passive"):
        res = run_case(cases(T)[name], DressingConfig(T=T, controller=ctl), evaluator=evaluator, panda=panda)
        out[ctl] = (metrics(res)["end_pose_error"]["position"], finish_time(res), res)
    (e0, t0, _), (e1, t1, res) = out["paper"], out["passive"]
    assert t0 is not None and t1 is not None
    assert abs(e1 - e0) <= max(0.1 * e0, 1e-3), (e0, e1)
    assert abs(t1 - t0) <= max(0.1 * t0, 0.01), (t0, t1)
    pa = res.passive
    assert set(pa) >= {"tank", "dissipated", "drawn", "energy", "budget_rho", "beta", "wrench"}
    assert pa["tank"].shape == res.t.shape and pa["tank"].min() > 0.0
    assert pa["energy"].max() <= PassiveSettings().energy_max
    assert np.all(pa["dissipated"] >= -1e-12)
    assert res.stats["passive"]["tank_min"] == pa["tank"].min()


def test_passive_controller_short_run_with_faults(panda, evaluator):
    """The passive law with the guard and a dropout: runs, records the tank, brakes to ρ = 0."""
    cfg = DressingConfig(T=T, sim_time=2.5, controller="passive", guard=TrackerSettings(),
                         faults=(TrackerFault("dropout", 1.0, 1.8),))
    res = run_case(cases(T)["v"], cfg, evaluator=evaluator, panda=panda)
    assert res.stats["guard"]["rho_min"] == 0.0 and res.passive["tank"].min() > 0.0


def test_unknown_controller_is_refused(panda, evaluator):
    with pytest.raises(ValueError, match="controller"):
        run_case(cases(T)["i"], DressingConfig(sim_time=0.01, controller="nope"), evaluator=evaluator, panda=panda)


def _parse(*argv):
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p.parse_args(["dressing", *argv])


def test_cli_flags():
    a = _parse()
    assert a.controller == "paper" and a.fault == [] and not a.guard
    a = _parse("--controller", "passive", "--fault", "dropout:1.5:2", "--fault", "jump:3:3.1:0.2")
    assert a.controller == "passive"
    f = [cli.parse_fault(s) for s in a.fault]
    assert f == [TrackerFault("dropout", 1.5, 2.0), TrackerFault("jump", 3.0, 3.1, size=0.2)]
    for bad in ("jump:1", "jump:a:2", "spin:1:2", "jump:2:1"):
        with pytest.raises(SystemExit):
            cli.parse_fault(bad)
    assert DressingConfig().controller == "paper"


@pytest.mark.parametrize("kind", ADVERSARIES)
def test_passive_law_keeps_the_bound_under_adversaries(panda, evaluator, kind):
    """Opposing, resonant, random forces and a stuck garment (6 s: the stuck one released at 3 s):
    no tick where the environment has received more than W(0) + the integrator's slack; the
    storage never exceeds W(0) + what the environment put in (the law creates no energy); the
    tank never in debt; E above E_max only by what the environment put in."""
    row = adversary_row(kind, "passive", evaluator, panda, sim_time=6.0)
    assert row["passivity_violations"] == 0 and row["margin_min_J"] >= -1e-9, row
    assert row["storage_excess_max_J"] <= 1e-9, row
    assert row["tank_min_J"] >= -1e-12, row
    assert not row["above_budget_beyond_environment"], row
    assert row["integrator_slack_J"] < 1e-2 * row["bound_J"], "the slack is small against the bound"
    if kind == "stuck":
        assert row["release_under_budget"], row


def test_paper_law_breaks_the_bound(panda, evaluator):
    """The paper's τ = Jᵀ D_c (D f − ẋ) against the opposing force over the whole motion: the
    environment receives more than W(0) + slack (the propagation term is nobody's gradient)."""
    row = adversary_row("opposing", "paper", evaluator, panda, sim_time=12.0)
    assert row["passivity_violations"] > 0 and row["margin_min_J"] < -0.1, row
    assert row["storage_excess_max_J"] > 0.1, row


def test_audit_received_matches_force_times_displacement(panda, evaluator):
    """R from the audit (−Σ τ_extᵀ Δq) against −Σ F · Δp from the recorded world force and TCP
    positions: equal up to the O(dt²) per tick of evaluating the force at the tick's start."""
    cfg = DressingConfig(T=T, sim_time=3.0, controller="passive",
                         disturbance=cd_dressing.Disturbance("random", 0.5, 3.0))
    res = run_case(cases(T)["i"], cfg, evaluator=evaluator, panda=panda)
    F, p = res.audit["force"], res.x[:, 4:]
    indep = -np.concatenate([[0.0], np.cumsum(np.einsum("ij,ij->i", F[:-1], np.diff(p, axis=0)))])
    work = np.abs(np.einsum("ij,ij->i", F[:-1], np.diff(p, axis=0))).sum()
    assert work > 0.05, "the force did work"
    np.testing.assert_allclose(res.audit["received"], indep, rtol=0, atol=2e-3 * work)


def test_loop_law_in_c_equals_python(panda):
    """The loop's generated-C tick and the library's Python tick, fed the same joint states and
    DS terms (random, with saturation), give the same wrench, tank and κ to 1e-12."""
    import pinocchio as pin                  # lazy: the sim extra (above)
    from cdsm_casadi.extensions.ds import CurveDS
    from cdsm_casadi.sim.dressing import ARM_NOMINAL
    from cdsm_casadi.sim.arm import arm_curve
    ds = CurveDS(arm_curve(ARM_NOMINAL), k_nc=2.0, duration=T)
    rng = np.random.default_rng(3)
    loops = [LoopPassiveController(ds, PassiveSettings(), panda.model, compiled=c) for c in (True, False)]
    if loops[0].implementation != "generated C":
        pytest.skip("no C compiler")
    model, data = panda.model, panda.model.createData()
    q = panda.q_neutral.copy()
    for k in range(40):
        q = q + rng.normal(size=7) * 1e-3
        v = rng.normal(size=7) * 0.5
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacement(model, data, panda.tcp)
        J = pin.getFrameJacobian(model, data, panda.tcp, pin.LOCAL)
        xdot = (J @ v)[[3, 4, 5, 0, 1, 2]]
        f, xi = rng.normal(size=6) * 0.1, rng.normal(size=6) * 0.02
        rest = rng.normal(size=7) * 5.0
        outs = []
        for lp in loops:
            F, info = lp.tick(q, v, J, xdot, f, xi, 1e-3)
            tau = lp.torque(J, F, rest, panda.tau_max)
            outs.append((F, tau, info.level, info.kappa))
        (F0, t0, s0, k0), (F1, t1, s1, k1) = outs
        np.testing.assert_allclose(F0, F1, rtol=0, atol=1e-12 * max(1.0, np.abs(F1).max()))
        np.testing.assert_allclose(t0, t1, rtol=0, atol=1e-12 * max(1.0, np.abs(t1).max()))
        assert abs(s0 - s1) <= 1e-12 and abs(k0 - k1) <= 1e-12
        assert np.all(np.abs(t0) <= panda.tau_max * (1 + 1e-12))
