"""The mobile manipulator: the Kinova arm of ``example-robot-data`` on a holonomic planar base.

The paper's platform is a Kinova Gen3 Lite on a Clearpath Dingo-O (omnidirectional). What
``example-robot-data`` ships is the Kinova Jaco2 ``j2s6s200`` (6 DoF, joints 1, 4, 6
continuous, 2, 3, 5 limited, 0.63–0.84 rad/s): that arm, on a planar root joint.

Model (``load_mobile``), all numbers are this project's modelling choices after the Dingo-O
data sheet (chassis about 0.68 × 0.52 m) and the Dinova platform (arm on the top plate, ahead
of the centre):

* root: ``pin.JointModelPlanar`` (x, y, yaw; q = (x, y, cos yaw, sin yaw), velocity
  (v_x, v_y, ω_z) in the **base frame**, which is what an omnidirectional base accepts);
* chassis: a box ``CHASSIS_SIZE`` = 0.68 × 0.52 × 0.20 m, its bottom on the floor (z = 0)
  (wheels included), drawn in the scene and used for the self-collision distance;
* arm mount: the arm's ``base`` frame at ``MOUNT_XYZ`` = (0.18, 0, 0.20) m in the base frame
  (front half of the top plate), no rotation: the shoulder (joint 2) sits 0.48 m above the floor;
* limits: arm velocity limits from the URDF; base |v_x|, |v_y| ≤ 0.3 m/s, |ω_z| ≤ 0.6 rad/s
  (a speed for working next to a person; the Dingo-O itself does 1.3 m/s).

The velocity vector u = (v_x, v_y, ω_z, q̇₁ … q̇₆) is Pinocchio's tangent of this model, so
``pin.integrate(model, q, u dt)`` is the platform's motion. Self-collision: a few spheres on the
arm against two bodies fixed to the base (the chassis box and a vertical capsule around the
arm's own shoulder column), and the wrist and the hand against the floor, see
:data:`COLLISION_SPHERES`, :data:`COLLISION_PAIRS`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from . import se3np
from cdsm_casadi.core.messages import show

#: Pinocchio's collision library (coal since pin 3.3, hppfcl before): the chassis box geometry
FCL = getattr(pin, "coal", None) or pin.hppfcl

EE_FRAME = "j2s6s200_end_effector"
#: the tool frame the DS drives (``MobileRobot.ee``): at the end-effector point, its z axis the
#: gripper's approach axis (joint 6's −z, the end-effector frame's x: the URDF's end-effector
#: frame points its z across the fingers), as the Panda's ``panda_hand_tcp`` does; x along
#: joint 6's x. The curve's TCP convention (``cdsm_casadi.sim.arm``: z = −n, at the arm's axis)
#: then means the same grip on both robots: the fingers point at the arm, the wrist behind them.
TCP_FRAME = "kinova_tcp"
#: joint 6 frame → tool frame rotation: x = x₆, z = −z₆ (a half turn about x₆)
R_J6_TCP = np.diag([1.0, -1.0, -1.0])
ARM_JOINTS = tuple(f"j2s6s200_joint_{i}" for i in range(1, 7))
CHASSIS_SIZE = (0.68, 0.52, 0.20)        # m, x (forward) × y × z (height, bottom on the floor)
MOUNT_XYZ = (0.18, 0.0, 0.20)            # m, arm base frame in the base frame
BASE_V_MAX = (0.3, 0.3, 0.6)             # m/s, m/s, rad/s
#: self-collision spheres on the arm: (name, parent joint, offset as a fraction of the next joint's
#: placement (0 = at this joint), radius [m])
COLLISION_SPHERES = (("elbow", "j2s6s200_joint_3", 0.0, 0.06),
                     ("forearm", "j2s6s200_joint_3", 0.5, 0.05),
                     ("wrist", "j2s6s200_joint_5", 0.0, 0.06),
                     ("hand", "j2s6s200_joint_6", 0.0, 0.07))
#: the shoulder column: a vertical capsule in the base frame around joints 1–2 (axis through the
#: mount point, from the top plate to 0.08 m above joint 2), radius [m]
SHOULDER_COLUMN = (0.20, 0.56, 0.08)     # z_low, z_high, radius
#: the pairs that can touch: every sphere against the chassis; the wrist and the hand against
#: the shoulder column (the elbow and the forearm are the column's neighbours in the chain) and
#: against the floor (not a self-collision, but the same kind of row: the base stays on z = 0)
COLLISION_PAIRS = (("elbow", "chassis"), ("forearm", "chassis"), ("wrist", "chassis"),
                   ("hand", "chassis"), ("wrist", "column"), ("hand", "column"),
                   ("wrist", "floor"), ("hand", "floor"))


@dataclass
class MobileRobot:
    """The planar base + Kinova model and what the controller and the simulator need.

    Attributes
    ----------
    model : pinocchio Model, nq = 13 (planar 4 + arm 9), nv = 9 (base 3 + arm 6).
    visual_model, collision_model : GeometryModels (the arm's meshes and the chassis box).
    ee : int, frame id of ``j2s6s200_end_effector``. shoulder : int, joint id of joint 2.
    v_max : (9,) velocity limits (base v_x, v_y, ω_z, then the six arm joints).
    limited : (k,) tangent indices of the joints with position limits (arm joints 2, 3, 5).
    q_idx : (k,) their configuration indices. q_min, q_max : (k,) their limits [rad].
    sphere_frames : {name: frame id} of the collision spheres; sphere_radius: {name: radius}.
    reach : float, the largest shoulder (joint 2) → end-effector distance [m] (sampled).
    q_home : (13,) the arm's start posture (base at the origin), see :func:`home_posture`.
    """

    model: "pin.Model"
    visual_model: "pin.GeometryModel"
    collision_model: "pin.GeometryModel"
    ee: int
    shoulder: int
    v_max: np.ndarray
    limited: np.ndarray
    q_idx: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    sphere_frames: dict
    sphere_radius: dict
    reach: float
    q_home: np.ndarray

    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv


def base_pose(q: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of the base from a configuration (13,)."""
    return np.array([q[0], q[1], np.arctan2(q[3], q[2])])


def with_base(q: np.ndarray, pose) -> np.ndarray:
    """Configuration q (13,) with the base moved to ``pose`` = (x, y, yaw)."""
    out = np.array(q, dtype=float)
    out[0], out[1] = pose[0], pose[1]
    out[2], out[3] = np.cos(pose[2]), np.sin(pose[2])
    return out


def load_mobile() -> MobileRobot:
    """The Kinova ``j2s6s200`` of ``example-robot-data`` on a planar base (see module doc)."""
    try:
        # optional: the sim extra
        import example_robot_data as erd
    except ImportError as exc:  # pragma: no cover
        raise ImportError("sim needs example-robot-data: pip install -e '.[sim]'") from exc
    arm = erd.load("kinova")
    base = pin.Model()
    jid = base.addJoint(0, pin.JointModelPlanar(), pin.SE3.Identity(), "base_planar")
    lx, ly, lz = CHASSIS_SIZE
    base.appendBodyToJoint(jid, pin.Inertia.FromBox(40.0, lx, ly, lz), pin.SE3.Identity())
    fid = base.addFrame(pin.Frame("base_link", jid, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    geom = pin.GeometryModel()
    box = pin.GeometryObject("chassis", jid, pin.SE3(np.eye(3), np.array([0.0, 0.0, lz / 2])),
                             FCL.Box(lx, ly, lz))
    box.meshColor = np.array([0.25, 0.27, 0.30, 1.0])
    geom.addGeometryObject(box)
    mount = pin.SE3(np.eye(3), np.array(MOUNT_XYZ, dtype=float))
    model, visual = pin.appendModel(base, arm.model, geom, arm.visual_model, fid, mount)
    _, collision = pin.appendModel(base, arm.model, geom.copy(), arm.collision_model, fid, mount)
    if model.nq != 13 or model.nv != 9:
        raise RuntimeError(f"mobile model has nq={model.nq}, nv={model.nv}, expected 13, 9")
    names = tuple(model.names[i] for i in range(2, model.njoints))
    if names != ARM_JOINTS:
        raise RuntimeError(f"unexpected joint order {names}")
    v_max = np.concatenate([BASE_V_MAX, np.array(model.velocityLimit)[3:]])
    model.velocityLimit = v_max.copy()
    lim_v, lim_q, lo, hi = [], [], [], []
    for j in range(2, model.njoints):
        jm = model.joints[j]
        if jm.nq == 1:     # revolute with limits (RZ); the continuous ones are RUBZ (nq 2)
            lim_v.append(jm.idx_v)
            lim_q.append(jm.idx_q)
            lo.append(model.lowerPositionLimit[jm.idx_q])
            hi.append(model.upperPositionLimit[jm.idx_q])
    frames, radius = {}, {}
    for name, joint, frac, r in COLLISION_SPHERES:
        j = model.getJointId(joint)
        child = [c for c in range(j + 1, model.njoints) if model.parents[c] == j]
        off = frac * model.jointPlacements[child[0]].translation if (frac and child) else np.zeros(3)
        frames[name] = model.addFrame(pin.Frame(f"sphere_{name}", j, pin.SE3(np.eye(3), off),
                                                pin.FrameType.OP_FRAME))
        radius[name] = r
    if not model.existFrame(EE_FRAME):
        raise RuntimeError(f"Kinova model has no frame {show(EE_FRAME)}")
    ee = model.frames[model.getFrameId(EE_FRAME)]
    tcp = model.addFrame(pin.Frame(TCP_FRAME, ee.parentJoint, pin.SE3(R_J6_TCP, ee.placement.translation.copy()),
                                   pin.FrameType.OP_FRAME))
    robot = MobileRobot(model=model, visual_model=visual, collision_model=collision,
                        ee=tcp, shoulder=model.getJointId("j2s6s200_joint_2"),
                        v_max=v_max, limited=np.array(lim_v), q_idx=np.array(lim_q),
                        q_min=np.array(lo), q_max=np.array(hi), sphere_frames=frames,
                        sphere_radius=radius, reach=0.0, q_home=pin.neutral(model))
    robot.reach = _sampled_reach(robot)
    q_start = pin.neutral(model)
    q_start[4:] = arm.q0
    robot.q_home = home_posture(robot, q_start)
    return robot


def _sampled_reach(robot: MobileRobot, n: int = 3000, seed: int = 0) -> float:
    """Largest shoulder → end-effector distance over ``n`` random arm configurations."""
    rng = np.random.default_rng(seed)
    m, d = robot.model, robot.model.createData()
    best = 0.0
    for _ in range(n):
        q = random_configuration(robot, rng)
        pin.framesForwardKinematics(m, d, q)
        best = max(best, float(np.linalg.norm(d.oMf[robot.ee].translation - d.oMi[robot.shoulder].translation)))
    return best


def random_configuration(robot: MobileRobot, rng, margin: float = 0.0, base_box: float = 0.0) -> np.ndarray:
    """A configuration with the limited joints uniform within their limits (shrunk by ``margin``),
    the continuous ones uniform on the circle, the base uniform in ±``base_box`` m, any yaw."""
    m = robot.model
    q = pin.neutral(m)
    for j in range(2, m.njoints):
        i = m.joints[j].idx_q
        if m.joints[j].nq == 2:
            a = rng.uniform(-np.pi, np.pi)
            q[i], q[i + 1] = np.cos(a), np.sin(a)
    q[robot.q_idx] = rng.uniform(robot.q_min + margin, robot.q_max - margin)
    return with_base(q, (rng.uniform(-base_box, base_box), rng.uniform(-base_box, base_box),
                         rng.uniform(-np.pi, np.pi)))


def arm_ik(robot: MobileRobot, target, q0, iters: int = 300, tol: float = 1e-6,
           position_only: bool = False) -> tuple[np.ndarray, float]:
    """Arm-only inverse kinematics (the base stays where ``q0`` has it): damped Gauss–Newton on
    Log(T_ee⁻¹ T_target), limited joints clamped 1e-3 inside their limits.

    target : (7,) pose (q_wxyz, xyz), world. Returns (q, residual): the residual is the
    position error [m] of the best iterate (for ``position_only``, or the full log-6 norm).
    Used to start the arm in a posture and to tell whether a pose is within the arm's reach
    from a base pose (residual > 0: it is not).
    """
    m, d = robot.model, robot.model.createData()
    q = np.array(q0, dtype=float)
    T = se3np.to_se3(np.asarray(target, dtype=float))
    best_q, best = q.copy(), np.inf
    rows = slice(0, 3) if position_only else slice(0, 6)
    for _ in range(iters):
        pin.framesForwardKinematics(m, d, q)
        M = d.oMf[robot.ee].actInv(T)
        err = pin.log6(M).vector
        res = float(np.linalg.norm(M.translation)) if position_only else float(np.linalg.norm(err))
        if res < best:
            best, best_q = res, q.copy()
        if res < tol:
            break
        pin.computeJointJacobians(m, d, q)
        J = (pin.Jlog6(M) @ pin.getFrameJacobian(m, d, robot.ee, pin.LOCAL))[rows, 3:]
        e = err[rows]
        dq = np.zeros(m.nv)
        step = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(J.shape[0]), e)
        dq[3:] = step * min(1.0, 0.5 / max(float(np.abs(step).max()), 1e-12))   # ≤ 0.5 rad
        q = pin.integrate(m, q, dq)
        q[robot.q_idx] = np.clip(q[robot.q_idx], robot.q_min + 1e-3, robot.q_max - 1e-3)
    return best_q, best


def tcp_pose(position, rim) -> np.ndarray:
    """The tool pose (7,) (q_wxyz, xyz) at ``position`` holding a ring whose held side is ``rim``
    (both in the base frame), travelling along the base's +y: x = +y, z = −n (n the unit part of
    rim across y), y = z × x — the curve's TCP convention (``cdsm_casadi.sim.arm``)."""
    x = np.array([0.0, 1.0, 0.0])
    n = np.asarray(rim, dtype=float) - float(np.asarray(rim, dtype=float) @ x) * x
    nn = float(np.linalg.norm(n))
    if nn < 1e-6:
        raise ValueError(f"tcp_pose: rim {show(rim)} is along the travel direction")
    z = -n / nn
    return se3np.matrix_to_pose(np.column_stack([x, np.cross(z, x), z]), np.asarray(position, dtype=float))


#: the start posture's tool position in the base frame [m]: 0.45 m ahead, 0.30 m to the left,
#: 0.75 m above the floor. Straight ahead (0.55, 0, 0.75) the arm folds in the base's x–z plane
#: with the wrist straight: joint 5's axis is then horizontal and no wrist joint can undo the yaw
#: of joint 1, so the tool cannot move along y (the curve's travel) without turning (smallest
#: singular value of the arm's Jacobian 0.021, half of a 0.1 m/s y step done by the base). Off to
#: the side the forearm reaches in diagonally and the wrist bends in the horizontal plane
#: (smallest singular value 0.21; the old gripper-along-the-arm posture had 0.19).
HOME_TOOL_XYZ = (0.45, 0.30, 0.75)
#: the start posture's tool pose in the base frame: at :data:`HOME_TOOL_XYZ`, the gripper pointing
#: ahead (the base faces the person; the ring held at its side facing the robot,
#: ``mobile_dressing.KINOVA_RING``), its x axis to the base's left (the curve's travel direction)
HOME_EE = tcp_pose(HOME_TOOL_XYZ, (-1.0, 0.0, 0.0))


def home_posture(robot: MobileRobot, q0: np.ndarray, target=None) -> np.ndarray:
    """The arm's start posture (base at the origin): IK to ``target`` (7,) in the base frame
    (default :data:`HOME_EE`) from q0 (13,)."""
    q, res = arm_ik(robot, HOME_EE if target is None else target, q0)
    if res > 1e-5:
        raise RuntimeError(f"home_posture: IK residual {res:.3g}")
    return q


# -- self-collision distances ---------------------------------------------------------------
def _box_distance(p: np.ndarray, r: np.ndarray):
    """Signed distances of spheres (centres p (k, 3) in the base frame, radii r (k,)) to the
    chassis box and their gradients wrt p (k, 3) (unit outward normals at the closest points)."""
    lx, ly, lz = CHASSIS_SIZE
    h = np.array([lx / 2, ly / 2, lz / 2])
    rel = p - np.array([0.0, 0.0, lz / 2])
    diff = rel - np.clip(rel, -h, h)
    nd = np.sqrt((diff * diff).sum(axis=1))
    out = nd > 1e-12
    n = np.zeros_like(p)
    n[out] = diff[out] / nd[out, None]
    d = nd - r
    for i in np.flatnonzero(~out):       # centre inside the box: the nearest face, negative
        k = int(np.argmin(h - np.abs(rel[i])))
        n[i, k] = np.sign(rel[i, k]) or 1.0
        d[i] = -float(h[k] - abs(rel[i, k])) - r[i]
    return d, n


def _column_distance(p: np.ndarray, r: np.ndarray):
    """Distances of spheres (p (k, 3), r (k,)) to the shoulder column (a vertical capsule through
    the mount) and their gradients wrt p."""
    z0, z1, rc = SHOULDER_COLUMN
    a = np.empty_like(p)
    a[:, 0], a[:, 1] = MOUNT_XYZ[0], MOUNT_XYZ[1]
    a[:, 2] = np.clip(p[:, 2], z0, z1)
    diff = p - a
    nd = np.sqrt((diff * diff).sum(axis=1))
    n = np.tile([1.0, 0.0, 0.0], (len(p), 1))
    ok = nd > 1e-12
    n[ok] = diff[ok] / nd[ok, None]
    return nd - rc - r, n


_SPHERES = tuple(s[0] for s in COLLISION_SPHERES)
_PAIR_SPHERE = np.array([_SPHERES.index(a) for a, _ in COLLISION_PAIRS])
_PAIR_BODY = np.array([("chassis", "column", "floor").index(b) for _, b in COLLISION_PAIRS])


def collision_rows(robot: MobileRobot, data, R_base: np.ndarray, t_base: np.ndarray):
    """Distances d (P,) of :data:`COLLISION_PAIRS` and their gradients G (P, nv) wrt the velocity
    u: ḋ = G u. Needs ``data`` with frame placements and joint Jacobians of the current q.

    The chassis and the column move with the base, so only the arm columns of G are non-zero:
    the gradient is n_bᵀ R_baseᵀ J_p[:, arm], J_p the sphere centre's world-aligned Jacobian.
    (Per sphere in plain floats: for 4 spheres that is ~3× faster than the batched numpy of
    :func:`_box_distance` / :func:`_column_distance`, which the tests compare it with.)
    """
    m = robot.model
    lx, ly, lz = CHASSIS_SIZE
    hx, hy, hz = lx / 2, ly / 2, lz / 2
    z0, z1, rc = SHOULDER_COLUMN
    mx, my = MOUNT_XYZ[0], MOUNT_XYZ[1]
    RT = R_base.T
    d = np.empty(len(COLLISION_PAIRS))
    N = np.zeros((len(COLLISION_PAIRS), 3))
    Jb = {}
    per = {}
    for name in _SPHERES:
        fid = robot.sphere_frames[name]
        px, py, pz = RT @ (data.oMf[fid].translation - t_base)
        r = robot.sphere_radius[name]
        Jb[name] = RT @ pin.getFrameJacobian(m, data, fid, pin.LOCAL_WORLD_ALIGNED)[:3, 3:]
        # chassis box (centre (0, 0, hz)): closest point by clamping
        ex = px - min(max(px, -hx), hx)
        ey = py - min(max(py, -hy), hy)
        ez = (pz - hz) - min(max(pz - hz, -hz), hz)
        nd = (ex * ex + ey * ey + ez * ez) ** 0.5
        if nd > 1e-12:
            box = (nd - r, (ex / nd, ey / nd, ez / nd))
        else:                            # centre inside the box: the batched form handles it
            db, nb = _box_distance(np.array([[px, py, pz]]), np.array([r]))
            box = (float(db[0]), tuple(nb[0]))
        cx, cy, cz = px - mx, py - my, pz - min(max(pz, z0), z1)
        nc = (cx * cx + cy * cy + cz * cz) ** 0.5
        col = (nc - rc - r, (cx / nc, cy / nc, cz / nc)) if nc > 1e-12 else (-(rc + r), (1.0, 0.0, 0.0))
        per[name] = {"chassis": box, "column": col, "floor": (pz - r, (0.0, 0.0, 1.0))}
    for k, (sphere, body) in enumerate(COLLISION_PAIRS):
        d[k], N[k] = per[sphere][body]
    G = np.zeros((len(COLLISION_PAIRS), m.nv))
    for k, (sphere, _) in enumerate(COLLISION_PAIRS):
        G[k, 3:] = N[k] @ Jb[sphere]
    return d, G


def collision_rows_batched(robot: MobileRobot, data, R_base: np.ndarray, t_base: np.ndarray):
    """:func:`collision_rows` with the batched numpy distances (the reference the tests use)."""
    m = robot.model
    fids = [robot.sphere_frames[s] for s in _SPHERES]
    r = np.array([robot.sphere_radius[s] for s in _SPHERES])
    p_b = (np.array([data.oMf[f].translation for f in fids]) - t_base) @ R_base
    J_b = np.stack([R_base.T @ pin.getFrameJacobian(m, data, f, pin.LOCAL_WORLD_ALIGNED)[:3, 3:]
                    for f in fids])                                   # (4, 3, 6)
    db, nb = _box_distance(p_b, r)
    dc, nc = _column_distance(p_b, r)
    df = p_b[:, 2] - r                    # the floor: z = 0 of the base frame (a planar base)
    nf = np.tile([0.0, 0.0, 1.0], (len(r), 1))
    i, b = _PAIR_SPHERE, _PAIR_BODY
    d = np.choose(b, (db[i], dc[i], df[i]))
    n = np.choose(b[:, None], (nb[i], nc[i], nf[i]))
    G = np.zeros((len(i), m.nv))
    G[:, 3:] = np.einsum("kj,kjl->kl", n, J_b[i])
    return d, G
