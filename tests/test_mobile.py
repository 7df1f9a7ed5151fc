"""The mobile manipulator (``sim/mobile*.py``): model, twist frames, the velocity QP, the cases.

* Twist frames: the DS body twist (ω, v) ↔ Pinocchio LOCAL (v, ω) of the end effector on the
  planar-base model, against central differences of ``framesForwardKinematics`` poses
  (through ``pin.integrate``, so the base's body-frame velocity convention is covered too).
* The QP: its solution against an independent solve (``scipy.optimize.minimize``, SLSQP) of
  the cost and constraints written out here from the controller's documentation (not from
  the matrices the controller builds), on random states and twists where limits bind.
* Limits: on random twists every bound and collision row holds; in closed loop (lag,
  saturation, 200 Hz) twists that drive the hand into the chassis, the floor and a joint
  limit stop at the margins.
* The cases: each finishes within its bound; the far start needs the base (arm-only IK
  residual) and the base drives; outputs of ``cdsm sim dressing --robot mobile``; the meshcat
  scene of the mobile robot checked by pixels in headless Chromium.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")
pytest.importorskip("example_robot_data")
scipy_optimize = pytest.importorskip("scipy.optimize")

from cdsm_casadi.sim import se3np  # noqa: E402
from cdsm_casadi.sim.controller import twist_local_to_ds  # noqa: E402
from cdsm_casadi.sim.mobile import (BASE_V_MAX, CHASSIS_SIZE, COLLISION_PAIRS, MOUNT_XYZ, base_pose,  # noqa: E402
                        collision_rows, collision_rows_batched, random_configuration,
                        with_base)
from cdsm_casadi.sim.mobile_control import QPGains, VelocityQP, random_problem  # noqa: E402
from cdsm_casadi.sim.dressing import ArmMotion  # noqa: E402
from cdsm_casadi.sim.mobile_dressing import (MobileCase, MobileConfig, MotionCapture, Platform,  # noqa: E402
                                 arm_only_residual, lag_factors, metrics, mobile_cases, platform_step,
                                 run_mobile_case)

FD_STEP = 1e-6
FD_TOL = 1e-7          # central differences, O(h²) + rounding/h ≈ 1e-10
QP_TOL = 1e-5          # vs SLSQP (ftol 1e-14): its own accuracy is the limit
N_RANDOM = 40


@pytest.fixture(scope="module")
def evaluator():
    from cdsm_casadi.sim.mobile_dressing import nominal_evaluator
    return nominal_evaluator(MobileConfig())


# -- model ---------------------------------------------------------------------------------
def test_model_layout(robot):
    m = robot.model
    assert (m.nq, m.nv) == (13, 9)
    assert m.joints[1].shortname() == "JointModelPlanar"
    assert list(robot.v_max[:3]) == list(BASE_V_MAX)
    # the URDF's arm velocity limits, and the three limited joints are 2, 3, 5
    assert np.all(robot.v_max[3:] > 0.5) and np.all(robot.v_max[3:] < 1.0)
    assert [m.names[j] for j in range(2, m.njoints) if m.joints[j].nq == 1] == \
        ["j2s6s200_joint_2", "j2s6s200_joint_3", "j2s6s200_joint_5"]
    # the mount: the arm base sits on the top plate, MOUNT_XYZ in the base frame, at any base pose
    q = with_base(robot.q_home, (0.3, -0.2, 0.7))
    d = m.createData()
    pin.framesForwardKinematics(m, d, q)
    M = d.oMf[m.getFrameId("base")]
    np.testing.assert_allclose(M.translation[:2], [0.3 + MOUNT_XYZ[0] * np.cos(0.7), -0.2 + MOUNT_XYZ[0] * np.sin(0.7)],
                               atol=1e-12)
    assert M.translation[2] == pytest.approx(CHASSIS_SIZE[2])
    np.testing.assert_allclose(base_pose(q), (0.3, -0.2, 0.7), atol=1e-12)
    assert 0.8 < robot.reach < 1.1


def test_twist_frames_against_finite_differences(robot):
    """J_LOCAL u (v, ω), block-swapped to the library's (ω, v), is the derivative of the end
    effector's pose along pin.integrate(q, h u), taken as the library's SE(3) log."""
    m, d = robot.model, robot.model.createData()
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = random_configuration(robot, rng, margin=0.1, base_box=1.0)
        u = rng.normal(size=m.nv)
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        x0 = se3np.from_se3(d.oMf[robot.ee])
        xi = twist_local_to_ds(pin.getFrameJacobian(m, d, robot.ee, pin.LOCAL) @ u)

        def pose(h):
            dd = m.createData()
            pin.framesForwardKinematics(m, dd, pin.integrate(m, q, h * u))
            return se3np.from_se3(dd.oMf[robot.ee])

        fd = (se3np.log(x0, pose(FD_STEP)) - se3np.log(x0, pose(-FD_STEP))) / (2 * FD_STEP)
        np.testing.assert_allclose(xi, fd, atol=FD_TOL * max(1.0, np.abs(fd).max()))


def _placed(robot, q):
    d = robot.model.createData()
    pin.computeJointJacobians(robot.model, d, q)
    pin.updateFramePlacements(robot.model, d)
    return d, d.oMi[1].rotation, d.oMi[1].translation


def test_collision_distances_against_closed_forms(robot):
    """The chassis, column and floor distances of known sphere placements, computed by hand."""
    from cdsm_casadi.sim.mobile import SHOULDER_COLUMN
    q = robot.q_home.copy()
    d, R, t = _placed(robot, q)
    dist, _ = collision_rows(robot, d, R, t)
    lx, ly, lz = CHASSIS_SIZE
    for k, (sphere, body) in enumerate(COLLISION_PAIRS):
        p = d.oMf[robot.sphere_frames[sphere]].translation     # base at the origin: world = base
        r = robot.sphere_radius[sphere]
        if body == "floor":
            want = p[2] - r
        elif body == "chassis":
            gap = np.maximum(np.abs(p - [0, 0, lz / 2]) - [lx / 2, ly / 2, lz / 2], 0.0)
            want = np.linalg.norm(gap) - r
        else:
            z0, z1, rc = SHOULDER_COLUMN
            a = np.array([MOUNT_XYZ[0], MOUNT_XYZ[1], np.clip(p[2], z0, z1)])
            want = np.linalg.norm(p - a) - rc - r
        assert dist[k] == pytest.approx(want, abs=1e-12), (sphere, body)


def test_collision_gradient_against_finite_differences(robot):
    m = robot.model
    rng = np.random.default_rng(4)
    for _ in range(10):
        q = random_configuration(robot, rng, margin=0.1, base_box=1.0)
        u = rng.normal(size=m.nv)

        def dist(qq):
            dd = m.createData()
            pin.computeJointJacobians(m, dd, qq)
            pin.updateFramePlacements(m, dd)
            return collision_rows(robot, dd, dd.oMi[1].rotation, dd.oMi[1].translation)

        d0, G = dist(q)
        db, Gb = collision_rows_batched(robot, *_placed(robot, q))
        np.testing.assert_allclose(d0, db, atol=1e-14)
        np.testing.assert_allclose(G, Gb, atol=1e-14)
        fd = (dist(pin.integrate(m, q, FD_STEP * u))[0] - dist(pin.integrate(m, q, -FD_STEP * u))[0]) / (2 * FD_STEP)
        np.testing.assert_allclose(G @ u, fd, atol=1e-6)
        assert np.all(G[:, :3] == 0.0)      # the bodies move with the base


# -- the QP --------------------------------------------------------------------------------
def _smoothstep(u):
    u = min(max(u, 0.0), 1.0)
    return u * u * (3 - 2 * u)


def _documented_cost(robot, gains, q, xi, J, data):
    """The cost of sim/mobile_control.py's doc, written out from its parts."""
    nu = xi[[3, 4, 5, 0, 1, 2]]
    s = min(1.0, gains.v_cap / max(np.linalg.norm(nu[:3]), 1e-300), gains.w_cap / max(np.linalg.norm(nu[3:]), 1e-300))
    nu = s * nu
    L2 = gains.rot_length ** 2
    W = gains.w_task * np.array([1, 1, 1, L2, L2, L2])
    r = np.linalg.norm(data.oMf[robot.ee].translation - data.oMi[robot.shoulder].translation) / robot.reach
    wb = gains.w_far + (gains.w_near - gains.w_far) * (1 - _smoothstep((r - gains.r_lo) / (gains.r_hi - gains.r_lo)))
    w = np.r_[[wb] * 3, [gains.w_arm] * 6]
    target = gains.k_posture * pin.difference(robot.model, q, robot.q_home)[3:]

    def cost(u):
        e = J @ u - nu
        return e @ (W * e) + w @ (u * u) + gains.w_posture * np.sum((u[3:] - target) ** 2)
    return cost


def test_qp_matches_scipy_on_random_problems(robot):
    rng = np.random.default_rng(5)
    gains = QPGains()
    qp = VelocityQP(robot, gains)
    active = 0
    for _ in range(N_RANDOM):
        _, q = random_problem(qp, rng)              # a random collision-free configuration
        d = robot.model.createData()
        pin.computeJointJacobians(robot.model, d, q)
        pin.updateFramePlacements(robot.model, d)
        J = pin.getFrameJacobian(robot.model, d, robot.ee, pin.LOCAL)
        xi = rng.normal(scale=0.5, size=6)
        p = qp.problem(q, d, J, xi, d.oMi[1].rotation, d.oMi[1].translation)
        u, ok = qp.solve(p)
        assert ok
        cost = _documented_cost(robot, gains, q, xi, J, d)
        # documented constraints, from the limits and the collision distances
        vmax = robot.v_max
        lo, hi = -vmax.copy(), vmax.copy()
        qi = q[robot.q_idx]
        k = 1 / gains.limit_horizon
        li = robot.limited
        lo[li] = np.minimum(np.maximum(lo[li], k * (robot.q_min + gains.limit_margin - qi)), hi[li])
        hi[li] = np.maximum(np.minimum(hi[li], k * (robot.q_max - gains.limit_margin - qi)), lo[li])
        dist, G = collision_rows(robot, d, d.oMi[1].rotation, d.oMi[1].translation)
        rhs = -(dist - gains.d_min) / gains.collision_horizon
        ref = scipy_optimize.minimize(cost, np.clip(np.zeros(9), lo, hi), method="SLSQP",
                                      bounds=list(zip(lo, hi)),
                                      constraints=[{"type": "ineq", "fun": lambda v: G @ v - rhs,
                                                    "jac": lambda v: G}],
                                      options={"ftol": 1e-14, "maxiter": 500})
        assert ref.success, ref.message
        np.testing.assert_allclose(u, ref.x, atol=QP_TOL)
        assert cost(u) <= cost(ref.x) + 1e-9
        active += int(np.any(np.isclose(u, lo, atol=1e-9) | np.isclose(u, hi, atol=1e-9))
                      or np.any(G @ u - rhs < 1e-9))
    print(f"{active} of {N_RANDOM} problems with an active bound or collision row")
    assert active >= N_RANDOM // 4, f"only {active} of {N_RANDOM} problems had an active limit"


def test_qp_respects_every_limit_on_random_twists(robot):
    rng = np.random.default_rng(6)
    qp = VelocityQP(robot)
    dt = 1.0 / Platform().control_rate
    for scale in (0.05, 0.5, 5.0):
        for _ in range(N_RANDOM):
            p, q = random_problem(qp, rng, twist_scale=scale)
            u, ok = qp.solve(p)
            assert ok
            assert np.all(np.abs(u) <= robot.v_max * (1 + 1e-12))
            assert np.all(u >= p.lbx - 1e-12) and np.all(u <= p.ubx + 1e-12)
            assert np.all(p.A @ u >= p.lba - 1e-8)
            qn = q[robot.q_idx] + dt * u[robot.limited]
            assert np.all(qn >= robot.q_min) and np.all(qn <= robot.q_max)
    assert qp.failures == 0


@pytest.mark.parametrize("name, world_v", [("down onto the chassis and the floor", (0.0, 0.0, -0.15)),
                                           # the start posture holds the tool 0.30 m left of the base's
                                           # axis, beside the chassis (0.26 m): back at −0.05 m/s it
                                           # passes beside it and nothing binds; at −0.10 m/s it comes
                                           # down onto the chassis' edge
                                           ("back and down onto the base", (-0.15, 0.0, -0.10)),
                                           ("up, stretched", (0.0, 0.0, 0.15))])
def test_closed_loop_stops_at_collision_and_limit_margins(robot, name, world_v):
    """A constant world-frame EE velocity for 8 s through the lagged, saturated platform: the
    collision distances stay ≥ d_min (to 2 mm: the lag), the limited joints within their margin
    (to 0.01 rad), no joint stop is hit, no QP fails."""
    m, d = robot.model, robot.model.createData()
    gains, pf = QPGains(), Platform()
    qp, alpha = VelocityQP(robot, gains), lag_factors(robot, pf)
    q, v, u = robot.q_home.copy(), np.zeros(9), np.zeros(9)
    d_min, q_margin, hits, bound = np.inf, np.inf, 0, False
    every = int(round(1 / (pf.control_rate * pf.dt)))
    for k in range(int(8.0 / pf.dt)):
        if k % every == 0:
            pin.computeJointJacobians(m, d, q)
            pin.updateFramePlacements(m, d)
            xi = np.r_[0.0, 0.0, 0.0, d.oMf[robot.ee].rotation.T @ np.array(world_v)]
            p = qp.problem(q, d, pin.getFrameJacobian(m, d, robot.ee, pin.LOCAL), xi, d.oMi[1].rotation,
                           d.oMi[1].translation)
            u, ok = qp.solve(p)
            assert ok
            d_min = min(d_min, p.collision_distance.min())
            bound |= bool(np.any(p.A @ u <= p.lba + 1e-7) or np.any(u[robot.limited] <= p.lbx[robot.limited] + 1e-9)
                          or np.any(u[robot.limited] >= p.ubx[robot.limited] - 1e-9))
        q, v, h = platform_step(robot, q, v, u, alpha, pf.dt)
        hits += h
        qi = q[robot.q_idx]
        q_margin = min(q_margin, np.min(np.minimum(qi - robot.q_min, robot.q_max - qi)))
    assert hits == 0
    assert d_min >= gains.d_min - 0.002, f"{name}: collision distance {d_min:.4f} m"
    assert q_margin >= gains.limit_margin - 0.01, f"{name}: joint limit margin {q_margin:.4f} rad"
    if world_v[2] < 0:
        assert bound, f"{name}: no limit became active: the test drove nowhere near one"


# -- the cases -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def runs(robot, evaluator):
    cfg = MobileConfig()
    out = {}
    for name, case in mobile_cases(cfg.T).items():
        res = run_mobile_case(case, cfg, evaluator=evaluator, robot=robot)
        out[name] = (res, metrics(res, robot))
    return out


@pytest.mark.parametrize("name", ["near", "side", "far", "move", "sway"])
def test_case_finishes_within_its_bound(runs, robot, name):
    res, m = runs[name]
    assert m["time_to_finish"] is not None and m["time_to_finish"] <= m["finish_bound"], m["time_to_finish"]
    assert m["finished_within_bound"]
    assert m["end_pose_error"]["position"] < 0.01
    assert m["end_pose_error"]["rotation_rad"] < np.deg2rad(5)
    assert m["max_dist_pos_after_reaching"] < 0.05
    el = m["elbow_reconfiguration"]
    assert el is not None and el["dist_pos_max"] < 0.05
    lm = m["limit_margins"]
    assert lm["velocity_max_over_limit"] <= 1.0 + 1e-12 and lm["command_max_over_limit"] <= 1.0 + 1e-12
    assert lm["position_min_rad"] > 0 and lm["collision_min_m"] > 0
    assert res.stats["qp_failures"] == 0 and res.stats["limit_hits"] == 0
    assert len(res.collision[0]) == len(COLLISION_PAIRS)


def test_far_start_needs_the_base(runs, robot):
    """From the far start the arm alone cannot reach the shoulder pose (IK residual), the base
    drives; from the near start it misses it by less, and the base moves less. (With the gripper
    along the arm the arm alone reached it from ``near``; holding the ring's front rim, the
    gripper pointing at the arm, the tool's 0.7 m along the arm is beyond the arm alone: 0.23 m.)"""
    cases = mobile_cases()
    far_res, near_res = arm_only_residual(robot, cases["far"]), arm_only_residual(robot, cases["near"])
    assert far_res > 0.3
    assert near_res < far_res - 0.3
    far, near = runs["far"][1], runs["near"][1]
    assert far["base_travel"] > 1.0
    assert far["base_travel"] > near["base_travel"] + 0.5


def test_moving_arm_is_followed(runs):
    """The arm that moves mid-task: the final curve differs from the first by > 5 cm and the
    end effector ends at the moved arm's shoulder pose."""
    res, m = runs["move"]
    assert np.linalg.norm(res.curve_vec[-1][4:7] - res.curve_vec[0][4:7]) > 0.05
    assert np.linalg.norm(res.x[-1][4:] - res.goal[-1][4:]) < 0.01


def test_cli_writes_the_outputs(tmp_path, capsys):
    from cdsm_casadi.frontends.cli import main
    assert main(["sim", "dressing", "--robot", "mobile", "--case", "near", "--sim-time", "3", "--no-html",
                 "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "mobile_near.json").read_text())
    for k in ("end_pose_error", "time_to_finish", "max_dist_to_curve_after_reaching", "limit_margins",
              "elbow_reconfiguration", "arm_only_residual_to_goal_m"):
        assert k in m
    assert m["stats"]["sim_time"] == pytest.approx(3.0)
    for s in ("path", "velocities", "distance"):
        assert (tmp_path / f"mobile_near_{s}.png").stat().st_size > 10_000
    out = capsys.readouterr().out
    assert "per 40 Hz tick: DS" in out
    # too short to reach the curve: the figures say so instead of failing
    assert main(["sim", "dressing", "--robot", "mobile", "--case", "far", "--sim-time", "1", "--no-html",
                 "--no-plots", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "mobile_far.json").read_text())
    assert m["time_to_finish"] is None and m["max_dist_to_curve_after_reaching"] is None
    assert m["elbow_reconfiguration"] is None and not m["finished_within_bound"]
    assert "the curve: never reached" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="not a case of --robot mobile"):
        main(["sim", "dressing", "--robot", "mobile", "--case", "iii", "--out", str(tmp_path)])


def test_bad_inputs_raise(robot):
    with pytest.raises(ValueError, match="solver must be one of"):
        VelocityQP(robot, solver="nope")
    with pytest.raises(ValueError, match="w_task must be finite and > 0"):
        QPGains(w_task=0.0)
    with pytest.raises(ValueError, match="r_lo < r_hi"):
        QPGains(r_lo=0.9, r_hi=0.8)
    with pytest.raises(ValueError, match="whole number of steps"):
        Platform(control_rate=30.0)
    with pytest.raises(ValueError, match="every whole number of control ticks"):
        Platform(ds_rate=50.0)
    with pytest.raises(ValueError, match="not a whole number of"):
        run_mobile_case(mobile_cases()["near"], MobileConfig(capture=MotionCapture(rate=30.0), sim_time=0.1),
                        evaluator=object(), robot=robot)
    with pytest.raises(ValueError, match=r"rate must lie in \[20, 100\]"):
        MotionCapture(rate=200.0)
    with pytest.raises(ValueError, match="base_start must be 3 finite numbers"):
        MobileCase("x", "x", ArmMotion("static"), (0.0, np.nan, 0.0))
    with pytest.raises(ValueError, match="finish_phase must lie in"):
        MobileConfig(finish_phase=1.5)
    with pytest.raises(ValueError, match="sim_time must be positive"):
        MobileConfig(sim_time=-1.0)


# -- the meshcat scene, by pixels ------------------------------------------------------------
def _green(img):
    """The base path's lit 0x2F9E44 (measured g 120–165), not the triads' bright greens (g ≥ 227)."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (g > 90) & (g < 215) & (r < 0.6 * g) & (b < 0.75 * g)


#: the curve runs at the arm's height 10 cm in front of it (the Kinova holds the ring's front rim,
#: ``mobile_dressing.KINOVA_RING``): from this camera the mannequin's forearm hides a stretch of it
#: (863 px where the curve above the arm gave ≥ 1000, ``test_sim_viz.CURVE_PIXELS_MIN``)
MOBILE_CURVE_PIXELS_MIN = 700


def test_scene_shows_the_mobile_robot_its_base_path_and_the_curve(robot, evaluator, tmp_path):
    """A 4 s run of case ``side`` (the base drives) rendered at its last frame in headless
    Chromium: the robot's meshes and the chassis change ≥ 15k pixels, ≥ 97 % of them where its
    joints and chassis corners project; magenta around the projected final curve; the green
    base path on the floor around its projection (and hardly anywhere else)."""
    import meshcat
    from PIL import Image

    from cdsm_casadi.sim import viz
    from cdsm_casadi.sim.cli import mobile_viz_inputs
    from test_sim_viz import ROBOT_DIFF_MIN, ROBOT_IN_BOX_MIN, magenta, near_mask, project
    try:
        viz.find_chromium()
    except viz.ChromiumNotFound as e:
        pytest.skip(f"headless Chromium not installed: {e}")
    res = run_mobile_case(mobile_cases()["side"], MobileConfig(sim_time=4.0), evaluator=evaluator, robot=robot)
    inputs = mobile_viz_inputs(res)
    summary = viz.build_scene(meshcat.Visualizer(window=viz.SceneRecorder()), robot.model, robot.visual_model,
                              **inputs)
    size = (1280, 800)
    with_robot = viz.export_html(tmp_path / "robot.html", robot.model, robot.visual_model, **inputs)
    bare = viz.export_html(tmp_path / "bare.html", robot.model, pin.GeometryModel(), **inputs)
    a = np.asarray(Image.open(viz.screenshot(with_robot, tmp_path / "robot.png", size=size, at="end")).convert("RGB"))
    b = np.asarray(Image.open(viz.screenshot(bare, tmp_path / "bare.png", size=size, at="end")).convert("RGB"))

    # the robot at its last frame: joint origins and the chassis' top and bottom corners
    d = robot.model.createData()
    q_end = inputs["q"][-1]
    pin.forwardKinematics(robot.model, d, q_end)
    lx, ly, lz = CHASSIS_SIZE
    corners = np.array([[sx * lx / 2, sy * ly / 2, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, lz)])
    M = d.oMi[1]
    pts = np.array([d.oMi[j].translation for j in range(1, robot.model.njoints)]
                   + [M.act(c) for c in corners])
    jp = project(summary, pts, size)
    margin = 0.25 * (jp.max(0) - jp.min(0)) + 30
    x0, y0 = jp.min(0) - margin
    x1, y1 = jp.max(0) + margin
    diff = np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 40
    yy, xx = np.mgrid[0:size[1], 0:size[0]]
    box = (xx >= x0) & (xx <= x1) & (yy >= y0) & (yy <= y1)
    n_diff, share = int(diff.sum()), float((diff & box).sum()) / max(int(diff.sum()), 1)
    print(f"\nmobile robot: {n_diff} changed pixels, {share:.3f} inside its projected box")
    assert n_diff >= ROBOT_DIFF_MIN and share >= ROBOT_IN_BOX_MIN

    # the curve in force at the end, magenta (in the scene without the robot, nothing hides it)
    curve_end = inputs["curve"][1][-1][:, 4:]
    cur = near_mask(project(summary, curve_end, size), b.shape[:2], 14)
    n_curve = int((magenta(b) & cur).sum())
    # the base path, green, on the floor
    fp = np.column_stack([inputs["floor_path"], np.zeros(len(inputs["floor_path"]))])
    assert np.linalg.norm(fp[-1] - fp[0]) > 0.2, "the base did not drive: the check is void"
    path = near_mask(project(summary, fp[:: max(1, len(fp) // 60)], size), b.shape[:2], 14)
    g = _green(b)
    n_path, n_stray = int((g & path).sum()), int((g & ~path).sum())
    print(f"curve: {n_curve} magenta pixels; base path: {n_path} green pixels near it, {n_stray} elsewhere")
    assert n_curve >= MOBILE_CURVE_PIXELS_MIN
    assert n_path >= 300 and n_stray <= 0.1 * n_path


def test_bench_sim_mobile_writes_its_figures(tmp_path, capsys):
    """``cdsm bench sim --robot mobile`` (short: T = 4 s, one run): the JSON holds the real-time
    factor, the per-tick split and the solver comparison; the shipped solvers agree with DAQP and
    none fails; the unconstrained step breaks limits on the random problems (the QP is needed)."""
    from cdsm_casadi.frontends.cli import main
    out = tmp_path / "bench.json"
    assert main(["bench", "sim", "--robot", "mobile", "--T", "4", "--repeats", "1", "--out", str(out)]) == 0
    b = json.loads(out.read_text())
    assert b["robot"] == "mobile" and b["case"] == "far"
    assert b["real_time_factor"] > 0
    assert set(b["per_control_tick_s"]) >= {"ds", "qp", "integration", "capture_and_refit", "total"}
    for name, sets in b["solvers"].items():
        for set_name, s in sets.items():
            assert s["failures"] == 0, (name, set_name)
            assert s["max_diff_from_daqp"] < 1e-5, (name, set_name, s["max_diff_from_daqp"])
    assert b["unconstrained_least_squares"]["random"]["problems_breaking_a_limit"] > 0
    assert "× real time (target ≥ 20×)" in capsys.readouterr().out


def test_arm_moves_first_then_the_base(robot):
    """The base/arm weighting: a 0.1 m/s world-frame end-effector velocity (x, y or z) is done by
    the arm at the start posture (reach ratio < r_lo: base speed < 0.02 m/s) and by the base with
    the arm stretched out (the URDF's q0, ratio > (r_lo + r_hi)/2: base speed > 0.1 m/s, the
    posture term pulling the arm back in while the base carries the end effector)."""
    import example_robot_data as erd
    m = robot.model
    qp = VelocityQP(robot)
    g = qp.gains
    d = m.createData()
    q_far = pin.neutral(m)
    q_far[4:] = erd.load("kinova").q0
    for name, q in (("home", robot.q_home), ("stretched", q_far)):
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        R = d.oMf[robot.ee].rotation
        for v_world in np.eye(3) * 0.1:
            xi = np.r_[0.0, 0.0, 0.0, R.T @ v_world]
            p = qp.problem(q, d, pin.getFrameJacobian(m, d, robot.ee, pin.LOCAL), xi, d.oMi[1].rotation,
                           d.oMi[1].translation)
            u, ok = qp.solve(p)
            assert ok
            v_base = float(np.linalg.norm(u[:2]))
            if name == "home":
                assert p.reach_ratio < g.r_lo and p.w_base == pytest.approx(g.w_near)
                assert v_base < 0.02, (name, v_world, u[:3])
            else:
                assert p.reach_ratio > 0.5 * (g.r_lo + g.r_hi) and p.w_base < 0.1 * g.w_near
                assert v_base > 0.1, (name, v_world, u[:3])


def test_platform_lag_saturation_and_holds(runs, robot):
    """The platform: a step command answered as 1 − exp(−t/τ) per axis (closed form), saturated
    at the limits; in a run the DS twist changes only every second control tick (20 Hz) and the
    command is held for the 5 simulation steps of a control tick (the recorded velocities follow
    the lag of one held command)."""
    pf = Platform()
    alpha = lag_factors(robot, pf)
    q, v = robot.q_home.copy(), np.zeros(robot.nv)
    u = 0.5 * robot.v_max
    for _ in range(20):
        q, v, _ = platform_step(robot, q, v, u, alpha, pf.dt)
    tau = np.r_[[pf.tau_base] * 3, [pf.tau_arm] * 6]
    np.testing.assert_allclose(v, u * (1 - np.exp(-20 * pf.dt / tau)), rtol=1e-12)
    q, v = robot.q_home.copy(), np.zeros(robot.nv)
    for _ in range(200):
        q, v, _ = platform_step(robot, q, v, 3.0 * robot.v_max, alpha, pf.dt)
    np.testing.assert_allclose(v, robot.v_max, rtol=1e-12)     # saturated, not 3 × the limit
    res, _ = runs["near"]
    assert np.array_equal(res.xi[0::2][:len(res.xi[1::2])], res.xi[1::2])
    assert np.mean(np.any(res.xi[2::2] != res.xi[1:-1:2][:len(res.xi[2::2])], axis=1)) > 0.9
    # one control tick later, each axis moved from v towards the held u by the 5-step lag
    k5 = 1 - (1 - alpha) ** 5
    pred = res.v[:-1] + k5 * (res.u[:-1] - res.v[:-1])
    np.testing.assert_allclose(res.v[1:], np.clip(pred, -robot.v_max, robot.v_max), atol=1e-12)
