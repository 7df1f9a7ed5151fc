"""The Franka dressing simulation (sim/): frames, control, the online arm curve, the loop.

Oracles: Pinocchio (frame velocities, Jacobians, RNEA), finite differences of poses and of the
curve, the library's own SE3 maps (for sim/se3np.py), and the geometric definition of the key
poses re-derived here.
"""
from __future__ import annotations

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio", reason="the sim extra (pin) is not installed")
pytest.importorskip("example_robot_data", reason="the sim extra (example-robot-data) is not installed")

from cdsm_casadi import SE3, BezierCurve, CurveDS  # noqa: E402
from cdsm_casadi.sim import se3np  # noqa: E402
from cdsm_casadi.sim.arm import ArmTracker, RingGeometry, arm_curve, check_keypoints, key_poses  # noqa: E402
from cdsm_casadi.sim.controller import (ControllerGains, ImpedanceController, PandaSim, external_torque,  # noqa: E402
                            twist_ds_to_local, twist_local_to_ds)
from cdsm_casadi.sim.dressing import ARM_NOMINAL, DressingConfig, Push, VariableDamping, cases, metrics, run_case  # noqa: E402

TOL = 1e-9
M = SE3(length_scale=0.1)


DAMPING = VariableDamping(0.5, 2.0, 0.05)


@pytest.fixture(scope="module")
def evaluator():
    from cdsm_casadi.sim.dsgen import dressing_evaluator
    curve = arm_curve(ARM_NOMINAL)
    return dressing_evaluator(curve, k_tc=1.0, k_nc=2.0, k_g=8.0, duration=4.0, damping=DAMPING)


def _reference_ds(curve):
    """The DS the evaluator should compute, in process (CasADi VM)."""
    return CurveDS(curve, k_tc=1.0, k_nc=2.0, k_g=8.0, duration=4.0, compile=False,
                   projection_manifold=SE3(length_scale=0.01))


def _random_q(panda, rng):
    return rng.uniform(panda.q_min + 0.2, panda.q_max - 0.2)


# -- robot and frames ------------------------------------------------------------------------
def test_panda_reduced_model(panda):
    assert panda.model.nq == 7 and panda.model.nv == 7
    assert panda.model.frames[panda.tcp].name == "panda_hand_tcp"
    np.testing.assert_array_equal(panda.tau_max, [87, 87, 87, 87, 12, 12, 12])
    assert np.all(panda.q_neutral > panda.q_min) and np.all(panda.q_neutral < panda.q_max)


def test_se3np_matches_library():
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y = M.random_point(rng), M.random_point(rng)
        u, w = M.log(x, y), rng.normal(size=6)
        # random poses include rotations near π, where log is ill-conditioned: relative 1e-9
        np.testing.assert_allclose(se3np.log(x, y), u, rtol=TOL, atol=TOL)
        np.testing.assert_allclose(se3np.exp(x, u), M.exp(x, u), rtol=TOL, atol=TOL)
        np.testing.assert_allclose(se3np.dexp(u, w), M.dexp(x, u, w), rtol=TOL, atol=TOL)
        np.testing.assert_allclose(se3np.dist(x, y, 0.1), float(M.dist(x, y)), rtol=TOL)


def test_twist_frame_ds_to_pinocchio_local(panda):
    """The library's body twist (ω, v) of the TCP pose path equals Pinocchio's LOCAL (v, ω)
    swapped: checked against finite differences of framesForwardKinematics poses and against
    pin.getFrameVelocity."""
    rng = np.random.default_rng(1)
    m, d = panda.model, panda.model.createData()
    h = 1e-6
    for _ in range(5):
        q, v = _random_q(panda, rng), rng.normal(size=7)
        pin.forwardKinematics(m, d, q, v)
        nu = pin.getFrameVelocity(m, d, panda.tcp, pin.LOCAL).vector      # (v, ω)
        pin.computeJointJacobians(m, d, q)
        J = pin.getFrameJacobian(m, d, panda.tcp, pin.LOCAL)
        np.testing.assert_allclose(J @ v, nu, atol=1e-12)
        poses = []
        for sgn in (-1, 1):
            pin.framesForwardKinematics(m, d, pin.integrate(m, q, sgn * h * v))
            poses.append(se3np.from_se3(d.oMf[panda.tcp]))
        xi_fd = M.log(poses[0], poses[1]) / (2 * h)                      # library body twist (ω, v)
        np.testing.assert_allclose(twist_local_to_ds(nu), xi_fd, rtol=0, atol=1e-6)
        np.testing.assert_allclose(twist_ds_to_local(xi_fd), nu, rtol=0, atol=1e-6)


def test_external_wrench_torque_matches_world_aligned_jacobian(panda):
    rng = np.random.default_rng(2)
    m, d = panda.model, panda.model.createData()
    q = _random_q(panda, rng)
    pin.computeJointJacobians(m, d, q)
    pin.updateFramePlacements(m, d)
    J = pin.getFrameJacobian(m, d, panda.tcp, pin.LOCAL)
    Jw = pin.getFrameJacobian(m, d, panda.tcp, pin.LOCAL_WORLD_ALIGNED)
    F = rng.normal(size=6)
    np.testing.assert_allclose(external_torque(J, d.oMf[panda.tcp].rotation, F), Jw.T @ F, atol=1e-12)


def test_gravity_compensation_holds_still(panda):
    """Zero DS velocity, gravity compensation and the posture term at the start posture: the
    robot stays put (and g(q) is Pinocchio's RNEA at rest)."""
    m, d = panda.model, panda.model.createData()
    q0 = panda.q_neutral + np.array([0.2, 0.1, -0.1, 0.3, 0.1, -0.2, 0.1])
    ctrl = ImpedanceController(panda, ControllerGains(), q_posture=q0)
    sim = PandaSim(panda, q0)
    for _ in range(500):
        q, v = sim.q, sim.v
        pin.computeJointJacobians(m, d, q)
        J = pin.getFrameJacobian(m, d, panda.tcp, pin.LOCAL)
        g = pin.computeGeneralizedGravity(m, d, q)
        np.testing.assert_allclose(g, pin.rnea(m, d, q, np.zeros(7), np.zeros(7)), atol=1e-10)
        tau = ctrl.clip(ctrl.task_torque(J, np.zeros(6), J @ v) + ctrl.secondary_torque(J, q, v) + g)
        sim.step(tau)
    assert np.max(np.abs(sim.q - q0)) < 1e-9 and np.max(np.abs(sim.v)) < 1e-9
    # without gravity compensation it falls: the test can fail
    sim2 = PandaSim(panda, q0)
    for _ in range(100):
        sim2.step(np.zeros(7))
    assert np.max(np.abs(sim2.q - q0)) > 1e-3


def test_torque_clipping_and_joint_stops(panda):
    ctrl = ImpedanceController(panda)
    np.testing.assert_array_equal(ctrl.clip(np.full(7, 1e3)), panda.tau_max)
    q0 = panda.q_neutral.copy()
    q0[3] = panda.q_max[3] - 1e-3
    sim = PandaSim(panda, q0, v=np.array([0, 0, 0, 2.0, 0, 0, 0]))
    for _ in range(20):
        sim.step(pin.computeGeneralizedGravity(panda.model, panda.model.createData(), sim.q))
    assert sim.q[3] <= panda.q_max[3] and sim.limit_hits > 0 and sim.v[3] <= 0


# -- the online arm curve --------------------------------------------------------------------
def _expected_key_poses(K, ring):
    """Positions and TCP axes of the three key poses, from the geometric definition."""
    S, E, W = K
    df, du = (E - W) / np.linalg.norm(E - W), (S - E) / np.linalg.norm(S - E)
    de = (df + du) / np.linalg.norm(df + du)
    out = []
    for p, d in ((W - ring.approach * df, df), (E, de), (S - ring.shoulder_stop * du, du)):
        n = np.array([0, 0, 1.0]) - d[2] * d
        n /= np.linalg.norm(n)
        out.append((p + ring.ring_radius * n, d, -n))
    return out


def test_arm_curve_passes_through_key_poses():
    ring = RingGeometry()
    rng = np.random.default_rng(3)
    for K in [ARM_NOMINAL, ARM_NOMINAL + 0.03 * rng.normal(size=(3, 3))]:
        curve = arm_curve(K, ring)
        assert isinstance(curve, BezierCurve) and curve.n_segments == 2 and curve.manifold == M
        P = curve(np.array([0.0, 0.5, 1.0]))
        for pose, (p, x_axis, z_axis) in zip(P, _expected_key_poses(K, ring)):
            R = M.to_matrix(pose)[:3, :3]
            np.testing.assert_allclose(pose[4:], p, atol=1e-12)
            np.testing.assert_allclose(R[:, 0], x_axis, atol=1e-12)
            np.testing.assert_allclose(R[:, 2], z_axis, atol=1e-12)
        np.testing.assert_allclose(P, key_poses(K, ring), atol=1e-12)


def test_arm_curve_is_c1_by_finite_differences():
    """One-sided difference quotients of γ at the elbow joint (s = ½) agree from both sides;
    a curve with a perturbed second segment does not (the check can fail)."""
    rng = np.random.default_rng(4)
    K = ARM_NOMINAL + 0.03 * rng.normal(size=(3, 3))
    curve = arm_curve(K)

    def jump(c, h):
        left = M.log(c(0.5 - h), c(0.5)) / h
        right = M.log(c(0.5), c(0.5 + h)) / h
        return np.abs(left - right).max(), np.abs(right).max()

    for h in (1e-4, 1e-5):
        gap, scale = jump(curve, h)
        assert gap < 50 * h * scale
    w2 = curve.w2.copy()
    w2[1] += 0.05 * rng.normal(size=6)
    kinked = BezierCurve(M, curve.base_points, w2, curve.w3)
    assert jump(kinked, 1e-5)[0] > 1e-2
    # the velocity of the library's curve matches the central difference inside each segment
    for s in (0.2, 0.8):
        h = 1e-6
        fd = M.log(curve(s - h), curve(s + h)) / (2 * h)
        np.testing.assert_allclose(curve.velocity(s), fd, rtol=0, atol=1e-6)


def test_generated_evaluator_follows_curve_updates(evaluator):
    """set_curve on the generated library equals a fresh CurveDS of the new curve."""
    rng = np.random.default_rng(5)
    for _ in range(2):
        curve = arm_curve(ARM_NOMINAL + 0.03 * rng.normal(size=(3, 3)))
        evaluator.set_curve(curve.to_vector(), k_tc=1.0, k_nc=2.0, k_g=8.0, duration=4.0)
        ds = _reference_ds(curve)
        for s in (0.1, 0.5, 0.9):
            x = M.exp(curve(s), 0.05 * rng.normal(size=6))
            np.testing.assert_allclose(evaluator.damping(x)["f"], ds(x), atol=TOL)
            np.testing.assert_allclose(evaluator.evaluate(x)["s"], ds.phase(x), atol=TOL)


def test_variable_damping_is_the_papers_schedule(evaluator):
    """D(x) = (0.5 + 1.5 s̃)^α I, α = smoothstep(d/0.05), d the SE(3) (L_c = 0.1) distance to π(x)
    (checked with Pinocchio's log6), and the applied twist is D(x) f(x)."""
    curve = arm_curve(ARM_NOMINAL)
    evaluator.set_curve(curve.to_vector(), k_tc=1.0, k_nc=2.0, k_g=8.0, duration=4.0)
    rng = np.random.default_rng(6)
    full = 0
    for s, r in ((0.1, 0.0), (0.4, 0.02), (0.7, 0.04), (0.6, 0.3), (0.9, 0.3)):
        x = M.exp(curve(s), r * rng.normal(size=6) / np.sqrt(6))
        e, dm = evaluator.evaluate(x), evaluator.damping(x)
        d = se3np.dist(x, e["pi"], 0.1)
        u = min(d / 0.05, 1.0)
        expected = (0.5 + 1.5 * e["s"]) ** (u * u * (3 - 2 * u))
        np.testing.assert_allclose(dm["dist"], d, atol=TOL)
        np.testing.assert_allclose(dm["D"], expected * np.eye(6), atol=TOL)
        np.testing.assert_allclose(e["f"], expected * dm["f"], atol=TOL)
        if d >= 0.05:                                   # beyond the threshold: fully applied
            assert abs(expected - (0.5 + 1.5 * e["s"])) < 1e-12 and expected > 1.1
            full += 1
    assert full >= 1


# -- tracking --------------------------------------------------------------------------------
def test_tracker_keeps_last_good_estimate():
    tr = ArmTracker(ARM_NOMINAL, threshold=0.9)
    good = ARM_NOMINAL + 0.01
    assert tr.update(good, 0.95)
    for bad in (ARM_NOMINAL + 0.2, np.full((3, 3), np.nan)):
        assert not tr.update(bad, 0.5)
        np.testing.assert_array_equal(tr.keypoints, good)
    assert tr.update(ARM_NOMINAL, 0.9)                # the threshold itself is accepted
    np.testing.assert_array_equal(tr.keypoints, ARM_NOMINAL)
    assert tr.rejected == 2 and tr.accepted == 2


@pytest.mark.parametrize("bad, match", [
    (np.full((3, 3), np.nan), "non-finite"),
    (np.zeros((2, 3)), r"must be \(3, 3\)"),
    (np.array([[0.4, 0.3, 0.2], [0.4, 0.3, 0.2], [0.5, 0.0, 0.2]]), "coincident"),
    (np.array([[0.5, 0.0, 0.8], [0.5, 0.0, 0.5], [0.5, 0.0, 0.2]]), "vertical"),
])
def test_bad_keypoints_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        arm_curve(bad)
    with pytest.raises(ValueError, match=match):
        ArmTracker(ARM_NOMINAL).update(bad, 0.99)     # confident nonsense is an error


def test_bad_inputs_raise(panda):
    with pytest.raises(ValueError):
        Push(1.0, 0.5, (1, 0, 0, 0, 0, 0))
    with pytest.raises(ValueError):
        Push(0.0, 0.5, (np.nan, 0, 0, 0, 0, 0))
    with pytest.raises(ValueError):
        ArmTracker(ARM_NOMINAL).update(ARM_NOMINAL, np.nan)
    with pytest.raises(ValueError):
        ArmTracker(ARM_NOMINAL, threshold=1.5)
    with pytest.raises(ValueError):
        PandaSim(panda, panda.q_max + 0.1)
    with pytest.raises(ValueError):
        ImpedanceController(panda, q_posture=np.full(7, np.nan))
    with pytest.raises(ValueError):
        ControllerGains(D_c=(90, 90, 90, 4, 4, -4))
    with pytest.raises(ValueError):
        VariableDamping(threshold=0.0)
    with pytest.raises(ValueError):
        check_keypoints([[0, 0]])


# -- the loop ----------------------------------------------------------------------------------
def test_case_iii_recovers_after_pushes_and_stops_at_shoulder(panda, evaluator):
    """A short case (iii) (T = 6 s): back within 1 cm of the curve after each push, ends at the
    shoulder pose (within 1 cm of the pose derived from the true keypoints), torques in limits,
    dropouts rejected."""
    T = 6.0
    case = cases(T)["iii"]
    cfg = DressingConfig(T=T, sim_time=9.5, seed=1)
    res = run_case(case, cfg, evaluator=evaluator, panda=panda)
    m = metrics(res)
    assert len(m["pushes"]) == 4
    for p in m["pushes"]:
        assert p["dist_max"] > 0.008                  # the push did move it
        assert p["time_back_within_tol"] is not None and p["time_back_within_tol"] < 2.0
    assert m["pushes"][0]["dist_max"] > 0.03
    p_goal, x_axis, _ = _expected_key_poses(ARM_NOMINAL, RingGeometry())[2]
    x_end = res.x[-1]
    assert np.linalg.norm(x_end[4:] - p_goal) < 0.01
    assert M.to_matrix(x_end)[:3, 0] @ x_axis > np.cos(np.deg2rad(5))
    assert res.s[-1] > 0.98
    assert m["peak_torque"]["max_over_limit"] <= 1.0
    assert res.stats["tracker_rejected"] > 0
    # no curve was ever built from a rejected (low-confidence) frame
    low = res.cam_t[res.confidence < 0.9]
    assert not np.intersect1d(np.round(low, 6), np.round(res.curve_t[1:], 6)).size
    # speed is measured by ``cdsm bench sim``, not asserted here (shared, noisy machine)
