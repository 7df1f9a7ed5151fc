"""The tracker guard in the dressing loop (issue 23, item 3): a 0.5 s dropout and a 15 cm jump.

With ``DressingConfig(guard=TrackerSettings())`` the case ends dressed (within 1 cm of the
shoulder pose of the true arm) after braking to a stop in the dropout and resuming; the desired
twist's largest step between two ticks stays small. The same faults without the guard take the
jumped estimate (a confident one), move the curve's goal by 15 cm and step the desired twist: the
comparison the test can fail on.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")

from cdsm_casadi import SE3, BezierCurve  # noqa: E402
from cdsm_casadi.extensions.tracking import TrackerSettings  # noqa: E402
from cdsm_casadi.sim.arm import key_poses  # noqa: E402
from cdsm_casadi.sim.dressing import (ARM_NOMINAL, DressingConfig, TrackerFault, cases,  # noqa: E402
                                      nominal_evaluator, run_case)
from cdsm_casadi.sim.robot import load_panda  # noqa: E402

T = 6.0
FAULTS = (TrackerFault("dropout", 1.5, 2.0), TrackerFault("jump", 3.0, 3.1, size=0.15))


@pytest.fixture(scope="module")
def panda():
    return load_panda()


@pytest.fixture(scope="module")
def evaluator():
    return nominal_evaluator(DressingConfig(T=T))     # compiled once, retargeted by each run


def _run(panda, evaluator, guard):
    cfg = DressingConfig(T=T, sim_time=13.0, seed=1, guard=guard, faults=FAULTS)
    return run_case(cases(T)["iii"], cfg, evaluator=evaluator, panda=panda)


def test_dropout_and_jump_end_dressed_with_the_guard(panda, evaluator):
    """Case (iii), T = 6 s, its four pushes, the sim camera's own dropouts (0.1–0.4 s, some past
    the timeout) and the two faults: the robot brakes to ρ = 0 in the 0.5 s dropout (timeout +
    braking = 0.45 s after the last frame), halves its speed and moves < 5 mm there, resumes, ignores the
    15 cm jump and ends dressed (the time lost to the holds made up by the longer sim_time)."""
    s = TrackerSettings()
    res = _run(panda, evaluator, s)
    g = res.stats["guard"]
    assert g["timeouts"] >= 1 and g["rho_min"] == 0.0
    assert g["confirmed_moves"] == 0 and g["rejected_keypoints"] >= 3      # the jump's frames
    t = res.t
    last = res.cam_t[res.cam_t < 1.5].max()                       # the last frame before the dropout
    held = (t > last + s.timeout + s.braking_time + 0.002) & (t < 2.0)
    assert held.sum() > 40 and np.all(res.rho[held] == 0.0)
    speed = np.linalg.norm(res.twist[:, 3:], axis=1)
    i = np.nonzero(held)[0]
    assert speed[i[-1]] < 0.5 * speed[i[0]] and speed[i[-1]] < 0.02     # slowing to a stop,
    assert np.linalg.norm(res.x[i[-1], 4:] - res.x[i[0], 4:]) < 0.005   # (nearly) in place
    goal = key_poses(ARM_NOMINAL, res.config.ring)[2][4:]
    assert np.linalg.norm(res.x[-1][4:] - goal) < 0.01            # dressed
    assert res.s[-1] > 0.98
    # the curve never followed the jump: every rebuilt curve's goal within 2 cm of the true one
    M = SE3(length_scale=0.1)
    ends = np.array([BezierCurve.from_vector(M, 2, v).end_point[4:] for v in res.curve_vec])
    assert np.linalg.norm(ends - goal, axis=1).max() < 0.02
    # the desired twist's largest step between two ticks: small with the guard, the jump without
    step = np.linalg.norm(np.diff(res.xd, axis=0), axis=1).max()
    assert step == g["xd_step_max"] and step < 0.01
    unguarded = _run(panda, evaluator, None)
    step_u = np.linalg.norm(np.diff(unguarded.xd, axis=0), axis=1).max()
    assert step_u > 10 * step, (step, step_u)
    ends_u = np.array([BezierCurve.from_vector(M, 2, v).end_point[4:] for v in unguarded.curve_vec])
    assert np.linalg.norm(ends_u - goal, axis=1).max() > 0.1     # without it the curve jumped


def test_default_config_has_no_guard():
    """The guard is off by default: the existing cases and figures are unchanged."""
    assert DressingConfig().guard is None and DressingConfig().faults == ()
