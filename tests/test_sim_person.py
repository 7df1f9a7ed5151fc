"""The person as an obstacle (issue 24, item 4): distances against independent computations,
the Franka's case vi (the other hand crosses the path) with and without the avoidance, the
existing cases unchanged, the mobile QP's person rows and acceleration limits."""
import numpy as np
import pinocchio as pin
import pytest

pytest.importorskip("example_robot_data")

from cdsm_casadi.sim import dressing as D  # noqa: E402
from cdsm_casadi.sim import mobile_dressing as MD  # noqa: E402
from cdsm_casadi.sim.mobile import FCL  # noqa: E402
from cdsm_casadi.sim.person import (DRESSED, GRIPPER, PARTS, Person, box_capsules, franka_spheres,  # noqa: E402
                                    kinova_spheres, sphere_capsule)

#: coal's GJK/EPA on sphere–capsule is exact to rounding for separated shapes
COAL_TOL = 1e-9
#: brute force: 400 × 60 surface samples of a capsule of radius ≤ 0.15 m leave gaps of ≈ 1 cm
#: between neighbours; the sampled minimum overestimates the distance by at most the sag
#: r (1 − cos(Δ/2)) + the axial spacing²/(8 r) ≈ 1.5 mm here
SAMPLE_TOL = 2e-3
#: the issue's target clearance to the non-exempt parts
TARGET = 0.05


def _capsule_samples(a, b, r, n_ax=400, n_round=60):
    ax = b - a
    L = np.linalg.norm(ax)
    z = ax / L
    h = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(h, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    th = np.linspace(0, 2 * np.pi, n_round, endpoint=False)
    ring = np.cos(th)[:, None] * x + np.sin(th)[:, None] * y
    pts = [a + s * ax + r * ring for s in np.linspace(0, 1, n_ax)]
    rng = np.random.default_rng(0)
    caps = rng.normal(size=(4000, 3))
    caps = r * caps / np.linalg.norm(caps, axis=1)[:, None]
    pts += [a + caps, b + caps]
    return np.concatenate(pts)


def test_sphere_capsule_against_coal_and_sampling():
    rng = np.random.default_rng(3)
    req = FCL.DistanceRequest()
    for _ in range(40):
        a, b = rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.3, 0.3, 3)
        rc = rng.uniform(0.02, 0.15)
        c = rng.uniform(-0.6, 0.6, (1, 3))
        rs = np.array([rng.uniform(0.01, 0.08)])
        d, n = sphere_capsule(c, rs, a[None], b[None], np.array([rc]))
        L = np.linalg.norm(b - a)
        z = (b - a) / L
        h = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(h, z)
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        res = FCL.DistanceResult()
        ref = FCL.distance(FCL.Sphere(float(rs[0])), FCL.Transform3s(np.eye(3), c[0]), FCL.Capsule(rc, L),
                           FCL.Transform3s(R, 0.5 * (a + b)), req, res)
        if ref > 0:
            assert d[0, 0] == pytest.approx(ref, abs=COAL_TOL)
        pts = _capsule_samples(a, b, rc)
        brute = np.linalg.norm(pts - c[0], axis=1)
        inside = d[0, 0] + rs[0] < 0
        if not inside:
            assert brute.min() - rs[0] == pytest.approx(d[0, 0], abs=SAMPLE_TOL)
        # the normal is the gradient wrt the centre
        e = rng.normal(size=3) * 1e-6
        d2, _ = sphere_capsule(c + e, rs, a[None], b[None], np.array([rc]))
        assert d2[0, 0] - d[0, 0] == pytest.approx(n[0, 0] @ e, abs=1e-10)


def test_box_capsule_against_sampling():
    rng = np.random.default_rng(5)
    size = np.array([0.68, 0.52, 0.20])
    for _ in range(6):
        a, b = rng.uniform(-0.8, 0.8, (2, 3))
        a[2], b[2] = a[2] + 0.6, b[2] + 0.3
        r = np.array([rng.uniform(0.03, 0.13)])
        yaw = rng.uniform(-np.pi, np.pi)
        R = pin.rpy.rpyToMatrix(0.0, 0.0, yaw)
        t = np.array([0.1, -0.05, 0.1])
        d, p, n = box_capsules(size, (R, t), a[None], b[None], r)
        pts = _capsule_samples(a, b, r[0])
        loc = (pts - t) @ R                       # box frame
        q = np.clip(loc, -size / 2, size / 2)
        brute = np.linalg.norm(loc - q, axis=1)
        if brute.min() > 0:
            assert d[0] == pytest.approx(brute.min(), abs=SAMPLE_TOL)
            assert np.linalg.norm(n[0]) == pytest.approx(1.0, abs=1e-12)


def test_sphere_jacobians_against_finite_differences(panda):
    sph, model, q0 = franka_spheres(panda), panda.model, panda.q_neutral + 0.1
    data = model.createData()
    pin.computeJointJacobians(model, data, q0)
    c = sph.centres(data)
    rng = np.random.default_rng(0)
    dq = rng.normal(size=model.nv) * 1e-7
    d2 = model.createData()
    pin.forwardKinematics(model, d2, pin.integrate(model, q0, dq))
    c2 = sph.centres(d2)
    for i in range(len(sph.radii)):
        np.testing.assert_allclose(c2[i] - c[i], sph.point_jacobian(model, data, i, c[i]) @ dq, atol=1e-12)


def test_exemption_is_the_gripper_against_the_dressed_arm(panda, robot):
    for sph in (franka_spheres(panda), kinova_spheres(robot)):
        ex = sph.exempt()
        for i, g in enumerate(sph.groups):
            for j, part in enumerate(PARTS):
                assert ex[i, j] == (g == GRIPPER and part in DRESSED)


@pytest.fixture(scope="module")
def franka(panda):
    return panda, D.nominal_evaluator()


def test_case_vi_ends_dressed_clear_of_the_person(franka):
    panda, ev = franka
    m = D.metrics(D.run_case(D.cases()["vi"], D.DressingConfig(), evaluator=ev, panda=panda))
    assert m["dressed"], (m["final_phase"], m["end_pose_error"])
    assert m["contacts"] == 0, m["person"]["contact_pairs"]
    assert m["min_clearance_m"] >= TARGET, m["person"]["min_clearance_per_group_m"]
    assert m["person"]["rho_person_min"] < 0.5          # the DS did wait for the hand
    # ... and without the avoidance the hand hits the gripper: the check above can fail
    off = D.metrics(D.run_case(D.cases()["vi"], D.DressingConfig(avoidance=None), evaluator=ev, panda=panda))
    assert off["contacts"] > 0 and off["min_clearance_m"] < 0.0


def test_passive_case_vi_routes_the_avoidance_through_the_port(franka):
    panda, ev = franka
    res = D.run_case(D.cases()["vi"], D.DressingConfig(controller="passive"), evaluator=ev, panda=panda)
    m = D.metrics(res)
    assert m["dressed"] and m["contacts"] == 0 and m["min_clearance_m"] >= TARGET
    assert res.stats["passive"]["tank_min"] >= 0.0


def test_existing_case_unchanged_by_the_avoidance(franka):
    panda, ev = franka
    case = D.cases()["iii"]
    on = D.run_case(case, D.DressingConfig(), evaluator=ev, panda=panda)
    off = D.run_case(case, D.DressingConfig(avoidance=None), evaluator=ev, panda=panda)
    np.testing.assert_array_equal(on.tau, off.tau)
    np.testing.assert_array_equal(on.q, off.q)
    assert on.stats["person"]["avoidance_ticks"] == 0 and on.stats["person"]["contacts"] == 0
    assert on.stats["person"]["min_clearance_m"] >= TARGET


def test_mobile_person_rows_and_acceleration_limits_hold(mobile):
    robot, ev = mobile
    av = MD.MobileAvoidance()
    problems = []
    cfg = MD.MobileConfig(avoidance=av, sim_time=6.0)
    res = MD.run_mobile_case(MD.mobile_cases()["cross"], cfg, evaluator=ev, robot=robot, problems=problems)
    step = av.accel_step(robot.nv, cfg.platform.control_rate)
    du = np.abs(np.diff(np.vstack([np.zeros(robot.nv), res.u]), axis=0))
    over = np.any(du > step + 1e-9, axis=1)
    assert over.sum() <= res.stats["person"]["accel_relaxed"]
    for p, u in zip(problems, res.u):
        assert np.all(p.A @ u >= p.lba - 1e-7)             # the self-collision and the person rows
    assert res.stats["qp_failures"] == 0
    assert res.stats["person"]["contacts"] == 0
    assert res.stats["person"]["min_clearance_m"] >= TARGET
    assert res.clearance["overall"].shape == (len(res.t),)


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        D.Avoidance(slow_stop=0.3, slow_go=0.2)
    with pytest.raises(ValueError):
        MD.MobileAvoidance(rows=0)
    with pytest.raises(ValueError):
        Person.around(np.array([[0, 0, 1.0], [0, 0, 0.5], [0, 0, 0.2]]))


@pytest.fixture(scope="module")
def mobile(robot):
    return robot, MD.nominal_evaluator()


@pytest.mark.parametrize("name", ["near", "side", "far", "move", "sway", "cross"])
def test_mobile_case_ends_dressed_clear_of_the_person(mobile, name):
    """Every mobile case with the defaults (the avoidance on, the Kinova holding the ring's front
    rim): finished within its bound (s̃ ≥ 0.97, ≤ 2 cm from γ(1)), no contact, every non-exempt
    pair ≥ 5 cm from the person at every control tick, no QP failure, no relaxed acceleration
    limit."""
    robot, ev = mobile
    m = MD.metrics(MD.run_mobile_case(MD.mobile_cases()[name], MD.MobileConfig(), evaluator=ev, robot=robot), robot)
    p = m["person"]
    assert m["success"], (m["time_to_finish"], m["final_phase"], m["end_pose_error"])
    assert m["contacts"] == 0, p["contact_pairs"]
    assert m["min_clearance_m"] >= TARGET, p["min_clearance_per_group_m"]
    assert m["stats"]["qp_failures"] == 0 and p["accel_relaxed"] == 0
    if name == "cross":
        assert p["rho_person_min"] < 0.5                    # the DS waited for the other hand


def test_mobile_cross_without_the_avoidance_comes_too_close(mobile):
    """The check above can fail: without the avoidance the gripper runs into the other hand's
    path in case cross (clearance < 5 cm)."""
    robot, ev = mobile
    m = MD.metrics(MD.run_mobile_case(MD.mobile_cases()["cross"], MD.MobileConfig(avoidance=None), evaluator=ev,
                                      robot=robot), robot)
    assert m["min_clearance_m"] < TARGET


def test_generated_sphere_capsule_equals_numpy():
    """The loops' generated-C clearances (sphere_capsule_fast) against the numpy formula (checked
    above against coal and sampling): the same graph, to rounding; a zero-length capsule and a
    centre on an axis included."""
    from cdsm_casadi.sim.person import sphere_capsule, sphere_capsule_fast
    rng = np.random.default_rng(0)
    c, rs = rng.normal(size=(27, 3)), rng.uniform(0.02, 0.08, 27)
    a = rng.normal(size=(14, 3))
    b = a + rng.normal(size=(14, 3)) * 0.3
    b[3] = a[3]
    c[5] = 0.5 * (a[7] + b[7])
    rc = rng.uniform(0.03, 0.1, 14)
    for got, want in zip(sphere_capsule_fast(c, rs, a, b, rc, with_param=True),
                         sphere_capsule(c, rs, a, b, rc, with_param=True)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
