"""The passive controller in the Franka dressing loop and the ``cdsm sim dressing`` flags (issue 23,
item 4): ``DressingConfig(controller="passive")`` against the paper's law on the nominal cases
(iii) and (v): end pose error and finish time within 10 %; the tank carried across the ticks and
recorded; the ``--fault`` / ``--controller`` parsing; the default stays the paper's law."""
from __future__ import annotations

import argparse

import numpy as np
import pytest

pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")

from cdsm_casadi.extensions.tracking import TrackerSettings  # noqa: E402
from cdsm_casadi.sim import cli  # noqa: E402
from cdsm_casadi.sim.dressing import (DressingConfig, TrackerFault, cases, finish_time, metrics,  # noqa: E402
                                      nominal_evaluator, run_case)
from cdsm_casadi.sim.passive_loop import PassiveSettings  # noqa: E402
from cdsm_casadi.sim.robot import load_panda  # noqa: E402

T = 10.0


@pytest.fixture(scope="module")
def panda():
    return load_panda()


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
