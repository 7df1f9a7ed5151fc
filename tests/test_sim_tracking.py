"""The tracker guard in the dressing loop (issue 23, item 3): a 0.5 s dropout and a 15 cm jump.

With ``DressingConfig(guard=TrackerSettings())`` the case ends dressed (within 1 cm of the
shoulder pose of the true arm) after braking to a stop in the dropout and resuming; the desired
twist's largest step between two ticks stays small. The same faults without the guard take the
jumped estimate (a confident one), move the curve's goal by 15 cm and step the desired twist: the
comparison the test can fail on. A camera latency delays every re-fit by exactly the latency and
builds the same curves from the same frames (their capture stamps recorded).
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")

from cdsm_casadi import SE3, BezierCurve  # noqa: E402
from cdsm_casadi.extensions.tracking import TrackerSettings  # noqa: E402
from cdsm_casadi.sim.arm import key_poses  # noqa: E402
from cdsm_casadi.sim import cli  # noqa: E402
from cdsm_casadi.sim.dressing import (ARM_NOMINAL, Camera, DressingConfig, TrackerFault, cases,  # noqa: E402
                                      nominal_evaluator, run_case)

T = 6.0
FAULTS = (TrackerFault("dropout", 1.5, 2.0), TrackerFault("jump", 3.0, 3.1, size=0.15))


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


@pytest.mark.parametrize("guard", [TrackerSettings(), None], ids=["guard", "tracker"])
def test_latency_delays_each_refit_by_the_latency(panda, evaluator, guard):
    """Case (v) (the arm sways: a new curve at nearly every frame), the sim camera's own dropouts:
    with ``Camera(latency=0.1)`` each curve is rebuilt 100 ms (100 ticks) after the capture of
    its frame, from a frame the camera recorded, and it is the very curve the run without latency
    built from that frame at its capture (same draws, the guard's keypoints depend on the stamps
    only); frames still in flight at the end are not delivered. With latency 0 (the default) the
    curve is rebuilt in the tick its frame is captured, and an explicit 0 changes nothing."""
    def run(**cam):
        cfg = DressingConfig(T=T, sim_time=2.0, seed=3, guard=guard, camera=Camera(**cam))
        return run_case(cases(T)["v"], cfg, evaluator=evaluator, panda=panda)

    r0, r1 = run(), run(latency=0.1)
    assert len(r0.curve_t) > 30                                    # most frames re-fit the curve
    np.testing.assert_array_equal(r0.curve_t, r0.curve_stamp)      # no latency: at the capture
    assert np.isin(r0.curve_t[1:], r0.cam_t).all()
    lag = r1.curve_t[1:] - r1.curve_stamp[1:]
    np.testing.assert_allclose(lag, 0.1, rtol=0, atol=1e-9)        # 100 ticks of 1 ms, to rounding
    assert np.isin(r1.curve_stamp[1:], r1.cam_t).all()
    np.testing.assert_array_equal(r1.cam_t, r0.cam_t)              # the same frames captured ...
    np.testing.assert_array_equal(r1.keypoints_est, r0.keypoints_est)
    m = len(r1.curve_t)
    assert m == 1 + np.count_nonzero(r0.curve_t[1:] <= r0.t[-1] - 0.1)   # ... the last 100 ms in flight
    np.testing.assert_array_equal(r1.curve_stamp, r0.curve_t[:m])
    np.testing.assert_array_equal(r1.curve_vec, r0.curve_vec[:m])  # the same curves, 100 ms later
    assert not np.array_equal(r1.x, r0.x)                          # the robot did follow them later
    explicit = run(latency=0.0)
    for k in ("q", "x", "xd", "tau", "curve_t", "curve_vec"):
        np.testing.assert_array_equal(getattr(explicit, k), getattr(r0, k))


def test_latency_is_validated_and_reaches_the_cli():
    with pytest.raises(ValueError, match="latency"):
        Camera(latency=-0.01)
    with pytest.raises(ValueError, match="latency"):
        Camera(latency=float("nan"))
    assert Camera().latency == 0.0 and Camera(latency=0.1).latency_ticks(1e-3) == 100
    import argparse

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    assert p.parse_args(["dressing"]).latency == 0.0
    assert p.parse_args(["dressing", "--latency", "0.1"]).latency == 0.1
    with pytest.raises(SystemExit, match="latency"):
        cli.run(p.parse_args(["dressing", "--latency", "-1", "--no-html", "--no-plots"]))
    with pytest.raises(SystemExit, match="latency"):
        cli.run(p.parse_args(["dressing", "--robot", "mobile", "--latency", "0.1"]))
