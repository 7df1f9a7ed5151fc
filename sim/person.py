"""The person as an obstacle for every link of both robots (issue 24, item 4).

**Person** (:func:`person_capsules`): capsules (segment a–b, radius r) built from the tracked
keypoints of the dressed arm (shoulder S, elbow E, wrist W) and a fixed body frame (the
``lateral`` direction from the dressed shoulder towards the body's midline, horizontal, and
``forward``, the way the person faces; both from :class:`BodyShape` and the keypoints at t = 0):

=================  ===============================================================  ==========
part               segment                                                          radius [m]
=================  ===============================================================  ==========
``upper_arm``      S – E                                                            0.055
``forearm``        E – W                                                            0.045
``hand``           W – W + 0.10 d_fore (d_fore = unit(W − E))                       0.045
``torso``          vertical, axis 0.20 m from S along ``lateral``, S_z − 0.05 down   0.13
                   to S_z − 0.55
``head``           neck to crown above the torso axis, S_z + 0.10 … S_z + 0.25      0.10
``other_upper``    the other shoulder O = S + 0.40 lateral – the other elbow         0.05
``other_forearm``  the other elbow – the other hand H (hand included)               0.05
=================  ===============================================================  ==========

The other hand H follows :class:`OtherHand`: at rest in front of the belly, or (``"cross"``)
reaching across the dressing path to rest on the dressed upper arm (the sleeve's path ahead of
the robot) and back; the other elbow from a two-link arm (0.30 m, 0.30 m) bending down.

**The sleeve path (exempt pairs).** The robot's TCP holds the garment's ring at its rim, 10 cm
off the dressed arm's axis (:class:`cdsm_casadi.sim.arm.RingGeometry`: above it on the Franka, in
front of it on the Kinova, ``mobile_dressing.KINOVA_RING``), and travels from over the hand to
the shoulder: the gripper is *meant* to pass around the dressed arm. Exempt from the
clearance requirement are exactly the pairs (gripper group) × (``upper_arm``, ``forearm``,
``hand``): the gripper's spheres (the Panda's hand and fingers; the Kinova's hand, the last
link) against the dressed arm's three capsules. Their clearance is still recorded
(``sleeve_clearance_m``), and ≤ 0 there is counted apart (``sleeve_contacts``). Every other link
against the whole person, and the gripper against the torso, the head and the other arm, must
keep ≥ 5 cm (the issue's target); a non-exempt pair at clearance ≤ 0 is a contact.

**Robot links** (:func:`franka_spheres`, :func:`kinova_spheres`): spheres fixed in the joint
frames, placed evenly on the segment from each joint's origin to its child's (the link's
kinematic axis) and on the hand, in groups (``"upper"``, ``"forearm"``, ``"wrist"``,
``"gripper"``, …). Centres from ``data.oMi`` (after forward kinematics), so no frames are added to
the model. Clearance = |c − closest point of the capsule's segment| − r_sphere − r_capsule;
its gradient wrt the sphere centre is the unit normal n from the capsule's closest point to the
centre (:func:`sphere_capsule`, tested against ``coal`` and brute-force surface sampling).
"""
from __future__ import annotations

import functools

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import pinocchio as pin

from cdsm_casadi.core._build import BufferedFunction, compile_cached
from cdsm_casadi.core.codegen_util import CompilerNotFoundError
from cdsm_casadi.core.messages import show

PARTS = ("upper_arm", "forearm", "hand", "torso", "head", "other_upper", "other_forearm")
#: the dressed arm's capsules: the sleeve's path for the gripper group
DRESSED = ("upper_arm", "forearm", "hand")
#: the parts of the other arm (the DS slows down near them: the hand passes)
OTHER_ARM = ("other_upper", "other_forearm")
#: the robot's sphere group that is allowed to pass around the dressed arm
GRIPPER = "gripper"


def smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class BodyShape:
    """The person's dimensions [m] (see the module's table)."""

    upper_arm_radius: float = 0.055
    forearm_radius: float = 0.045
    hand_length: float = 0.10
    hand_radius: float = 0.045
    torso_offset: float = 0.20       # dressed shoulder → torso axis, along ``lateral``
    torso_radius: float = 0.13
    torso_top: float = -0.05         # relative to S_z
    torso_bottom: float = -0.55
    head_low: float = 0.10
    head_high: float = 0.25
    head_radius: float = 0.10
    other_radius: float = 0.05
    other_upper_length: float = 0.30
    other_fore_length: float = 0.30

    def __post_init__(self):
        for k, v in self.__dict__.items():
            if not np.isfinite(v):
                raise ValueError(f"BodyShape: {k} must be finite, got {show(v)}")


@dataclass(frozen=True)
class OtherHand:
    """The other hand H(t): ``"rest"`` (in front of the belly) or ``"cross"``: from rest to
    ``lift`` above the dressed upper arm at ``fraction`` of the way from the elbow to the
    shoulder over [t0, t1], held there until t2, back to rest over [t2, t3] (smoothstep)."""

    kind: str = "rest"
    t0: float = 0.0
    t1: float = 0.0
    t2: float = 0.0
    t3: float = 0.0
    fraction: float = 0.35
    lift: float = 0.07

    def __post_init__(self):
        if self.kind not in ("rest", "cross"):
            raise ValueError(f"OtherHand: kind must be 'rest' or 'cross', got {show(self.kind)}")
        if self.kind == "cross" and not (0 <= self.t0 < self.t1 <= self.t2 < self.t3):
            raise ValueError(f"OtherHand: need 0 ≤ t0 < t1 ≤ t2 < t3, got "
                             f"{show((self.t0, self.t1, self.t2, self.t3))}")

    def weight(self, t: float) -> float:
        """0 at rest, 1 on the dressed arm."""
        if self.kind == "rest":
            return 0.0
        if t < self.t2:
            return float(smoothstep((t - self.t0) / (self.t1 - self.t0)))
        return float(1.0 - smoothstep((t - self.t2) / (self.t3 - self.t2)))


@dataclass(frozen=True)
class Person:
    """The person around a dressed arm: body frame, shape, the other hand's motion."""

    lateral: np.ndarray              # (3,) unit, horizontal: dressed shoulder → midline
    forward: np.ndarray              # (3,) unit, horizontal: the way the person faces
    shape: BodyShape = BodyShape()
    other: OtherHand = OtherHand()

    @classmethod
    def around(cls, keypoints, forward=(-1.0, 0.0, 0.0), shape: BodyShape = BodyShape(),
               other: OtherHand = OtherHand()) -> "Person":
        """The body frame from the dressed arm's keypoints (at t = 0): ``lateral`` the horizontal
        part of E → S, ``forward`` made horizontal and orthogonal to it."""
        K = np.asarray(keypoints, dtype=float)
        lat = K[0] - K[1]
        lat[2] = 0.0
        n = np.linalg.norm(lat)
        if n < 1e-6:
            raise ValueError("Person.around: the upper arm is vertical; no lateral direction")
        lat /= n
        fw = np.array(forward, dtype=float)
        fw[2] = 0.0
        fw -= (fw @ lat) * lat
        nf = np.linalg.norm(fw)
        if nf < 1e-6:
            raise ValueError(f"Person.around: forward {show(forward)} is along the arm")
        return cls(lat, fw / nf, shape, other)

    def capsules(self, keypoints, t: float):
        """(a (7, 3), b (7, 3), r (7,)) of :data:`PARTS` for the dressed arm's keypoints at time t."""
        return person_capsules(keypoints, self, t)

    def velocity_free(self) -> bool:
        return self.other.kind == "rest"


def _two_link_elbow(O, H, l1, l2, down):
    """The elbow of a two-link arm from O to H (lengths l1, l2), bending towards ``down``."""
    d = H - O
    L = float(np.linalg.norm(d))
    u = d / L
    L = min(L, l1 + l2 - 1e-9)
    a = (l1 * l1 - l2 * l2 + L * L) / (2 * L)
    h = np.sqrt(max(l1 * l1 - a * a, 0.0))
    b = down - (down @ u) * u
    nb = np.linalg.norm(b)
    b = b / nb if nb > 1e-9 else np.array([0.0, 0.0, -1.0])
    return O + a * u + h * b


def person_capsules(keypoints, person: Person, t: float):
    """See :meth:`Person.capsules`."""
    S, E, W = np.asarray(keypoints, dtype=float)
    sh = person.shape
    lat, fw = person.lateral, person.forward
    up = np.array([0.0, 0.0, 1.0])
    a = np.empty((7, 3))
    b = np.empty((7, 3))
    r = np.empty(7)
    d_fore = W - E
    d_fore /= np.linalg.norm(d_fore)
    axis = S + sh.torso_offset * lat
    a[0], b[0], r[0] = S, E, sh.upper_arm_radius
    a[1], b[1], r[1] = E, W, sh.forearm_radius
    a[2], b[2], r[2] = W, W + sh.hand_length * d_fore, sh.hand_radius
    a[3], b[3], r[3] = axis + sh.torso_top * up, axis + sh.torso_bottom * up, sh.torso_radius
    a[4], b[4], r[4] = axis + sh.head_low * up, axis + sh.head_high * up, sh.head_radius
    O = S + 2.0 * sh.torso_offset * lat
    rest = axis + (sh.torso_radius + 0.10) * fw + (-0.35) * up + 0.05 * lat
    w = person.other.weight(t)
    if w > 0.0:
        f = person.other.fraction
        target = E + f * (S - E) + person.other.lift * up
        H = (1.0 - w) * rest + w * target
    else:
        H = rest
    El = _two_link_elbow(O, H, sh.other_upper_length, sh.other_fore_length, -up + 0.3 * fw)
    a[5], b[5], r[5] = O, El, sh.other_radius
    a[6], b[6], r[6] = El, H, sh.other_radius
    return a, b, r


# -- distances -------------------------------------------------------------------------------
def sphere_capsule(c: np.ndarray, rs: np.ndarray, a: np.ndarray, b: np.ndarray, rc: np.ndarray,
                   with_param: bool = False):
    """Clearances of spheres (centres c (k, 3), radii rs (k,)) to capsules (a, b (m, 3), radii
    rc (m,)): d (k, m) = |c − p| − rs − rc, p the closest point of segment a–b to c, and the unit
    normals n (k, m, 3) from p to c (the gradient of d wrt c; (0, 0, 1) where c lies on the axis).
    """
    ab = b - a                                            # (m, 3)
    L2 = (ab * ab).sum(axis=1)
    inv = np.divide(1.0, L2, out=np.zeros_like(L2), where=L2 > 0)
    ac = c[:, None, :] - a[None, :, :]                    # (k, m, 3)
    s = np.clip((ac * ab).sum(axis=2) * inv, 0.0, 1.0)
    diff = ac - s[..., None] * ab
    nd = np.sqrt((diff * diff).sum(axis=2))
    n = diff / np.maximum(nd, 1e-12)[..., None]
    tiny = nd <= 1e-12
    if tiny.any():                                        # on the axis: any unit normal, (0, 0, 1)
        n[tiny] = (0.0, 0.0, 1.0)
    if with_param:
        return nd - rs[:, None] - rc[None, :], n, s
    return nd - rs[:, None] - rc[None, :], n


@functools.lru_cache(maxsize=8)
def _compiled_sphere_capsule(k: int, m: int):
    """:func:`sphere_capsule` for k spheres and m capsules as generated C (the same formula, one
    CasADi graph; cached on disk), called through preallocated buffers; None without a compiler."""
    C, A, B = ca.SX.sym("c", 3, k), ca.SX.sym("a", 3, m), ca.SX.sym("b", 3, m)
    rs, rc = ca.SX.sym("rs", k), ca.SX.sym("rc", m)
    d, n, sp = ca.SX(k, m), ca.SX(3, k * m), ca.SX(k, m)
    for j in range(m):
        ab = B[:, j] - A[:, j]
        L2 = ca.dot(ab, ab)
        inv = ca.if_else(L2 > 0, 1.0 / ca.fmax(L2, 1e-300), 0.0)
        for i in range(k):
            ac = C[:, i] - A[:, j]
            t = ca.fmin(ca.fmax(ca.dot(ac, ab) * inv, 0.0), 1.0)
            diff = ac - t * ab
            nd = ca.sqrt(ca.dot(diff, diff))
            d[i, j] = nd - rs[i] - rc[j]
            n[:, i * m + j] = ca.if_else(nd > 1e-12, diff / ca.fmax(nd, 1e-12), ca.DM([0.0, 0.0, 1.0]))
            sp[i, j] = t
    fun = ca.Function(f"cdsm_sphere_capsule_{k}_{m}", [C, rs, A, B, rc], [d, n, sp])
    try:
        lib = compile_cached([fun], f"cdsm_sphere_capsule_{k}_{m}", flags=("-O2",))
    except CompilerNotFoundError:
        return None
    return BufferedFunction(lib[fun.name()])


def sphere_capsule_fast(c, rs, a, b, rc, with_param: bool = False):
    """:func:`sphere_capsule` in generated C (the loops' per-tick call: ≈ 10× faster than numpy
    for the Panda's 27 spheres against 14 capsules); numpy where there is no compiler. Returns
    fresh arrays."""
    k, m = len(rs), len(rc)
    fun = _compiled_sphere_capsule(k, m)
    if fun is None:
        return sphere_capsule(c, rs, a, b, rc, with_param)
    # (k, 3) row-major flattened is the (3, k) input in CasADi's column-major order
    d, n, sp = fun(np.asarray(c, dtype=float).ravel(), rs, np.asarray(a, dtype=float).ravel(),
                   np.asarray(b, dtype=float).ravel(), rc)
    d = d.reshape(m, k).T.copy()                       # CasADi is column-major
    n = n.reshape(k * m, 3).reshape(k, m, 3).copy()
    if with_param:
        return d, n, sp.reshape(m, k).T.copy()
    return d, n


def _cross(u, v):
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def _rotation_to(z: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is the unit vector z."""
    h = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = _cross(h, z)
    x /= np.sqrt(x @ x)
    R = np.empty((3, 3))
    R[:, 0], R[:, 1], R[:, 2] = x, _cross(z, x), z
    return R


@functools.lru_cache(maxsize=64)
def _capsule_shapes(key: bytes, m: int):
    """coal capsules and their placements for capsules (a, b, rc) packed in ``key`` (the person's
    capsules change at the capture rate, the distance queries run at the control rate)."""
    # optional: coal (Pinocchio's collision library), as sim.mobile loads it
    from .mobile import FCL
    abr = np.frombuffer(key, dtype=float).reshape(m, 7)
    out = []
    for a, b, r in zip(abr[:, :3], abr[:, 3:6], abr[:, 6]):
        ax = b - a
        L = float(np.sqrt(ax @ ax))
        Rc = _rotation_to(ax / L) if L > 1e-12 else np.eye(3)
        out.append((FCL.Capsule(float(r), L), FCL.Transform3s(Rc, 0.5 * (a + b))))
    return tuple(out)


def box_capsules(size, M_box, a: np.ndarray, b: np.ndarray, rc: np.ndarray):
    """Clearances of a box (``size`` (3,), centred at the pose M_box: rotation (3, 3),
    translation (3,)) to capsules (a, b (m, 3), rc (m,)) with ``coal`` (Pinocchio's collision
    library): d (m,), the box's witness points p (m, 3) and the unit normals n (m, 3) from the
    capsule to the box (the direction in which moving the box increases d)."""
    # optional: coal (Pinocchio's collision library), as sim.mobile loads it
    from .mobile import FCL
    R, t = M_box
    box = FCL.Box(*size)
    tb = FCL.Transform3s(np.asarray(R, dtype=float), np.asarray(t, dtype=float))
    req = FCL.DistanceRequest()
    m = len(rc)
    d, p, n = np.empty(m), np.empty((m, 3)), np.empty((m, 3))
    key = np.ascontiguousarray(np.column_stack([a, b, rc]), dtype=float).tobytes()
    for j, (cap, tc) in enumerate(_capsule_shapes(key, m)):
        res = FCL.DistanceResult()
        d[j] = FCL.distance(box, tb, cap, tc, req, res)
        p1, p2 = np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2())
        g = p1 - p2
        ng = float(np.linalg.norm(g))
        n[j] = g / ng if ng > 1e-9 else -np.array(res.normal)
        p[j] = p1
    return d, p, n


@dataclass(frozen=True)
class RobotSpheres:
    """Spheres on a robot's links: parent joint ids, offsets in the joint frames, radii, names,
    groups (one per sphere)."""

    joints: np.ndarray              # (k,) int
    offsets: np.ndarray             # (k, 3)
    radii: np.ndarray               # (k,)
    names: tuple
    groups: tuple
    group_names: tuple = field(default=())

    def centres(self, data) -> np.ndarray:
        """(k, 3) world centres from ``data.oMi`` (forward kinematics done): one read of each
        distinct joint's placement, then one batched product."""
        uj = self._unique()
        R = np.empty((len(uj), 3, 3))
        p = np.empty((len(uj), 3))
        for u, j in enumerate(uj):
            M = data.oMi[int(j)]
            R[u], p[u] = M.rotation, M.translation
        idx = self._index()
        return np.einsum("kij,kj->ki", R[idx], self.offsets) + p[idx]

    def _unique(self) -> np.ndarray:
        if "_uj" not in self.__dict__:
            object.__setattr__(self, "_uj", np.unique(self.joints))
        return self.__dict__["_uj"]

    def _index(self) -> np.ndarray:
        if "_ix" not in self.__dict__:
            object.__setattr__(self, "_ix", np.searchsorted(self._unique(), self.joints))
        return self.__dict__["_ix"]

    def point_jacobian(self, model, data, i: int, c: np.ndarray) -> np.ndarray:
        """(3, nv) world-frame Jacobian of sphere i's centre c (needs computeJointJacobians)."""
        j = int(self.joints[i])
        Jj = pin.getJointJacobian(model, data, j, pin.LOCAL_WORLD_ALIGNED)
        r = c - data.oMi[j].translation
        Jv, Jw = Jj[:3], Jj[3:]
        return Jv + np.cross(Jw.T, r).T                   # v_c = v_j + ω × r

    def exempt(self, parts=PARTS) -> np.ndarray:
        """(k, m) True for the sleeve-path pairs (gripper × dressed arm)."""
        g = np.array([grp == GRIPPER for grp in self.groups])
        p = np.array([name in DRESSED for name in parts])
        return g[:, None] & p[None, :]


def _segment_spheres(model, joint: int, child_offset, radius, count, name, group):
    out = []
    for k in range(count):
        f = k / (count - 1) if count > 1 else 0.0
        out.append((joint, f * np.asarray(child_offset, dtype=float), radius, f"{name}{k}", group))
    return out


def _build(rows) -> RobotSpheres:
    j = np.array([r[0] for r in rows], dtype=int)
    o = np.array([r[1] for r in rows], dtype=float)
    rad = np.array([r[2] for r in rows], dtype=float)
    names = tuple(r[3] for r in rows)
    groups = tuple(r[4] for r in rows)
    return RobotSpheres(j, o, rad, names, groups, tuple(dict.fromkeys(groups)))


def franka_spheres(panda) -> RobotSpheres:
    """The Panda's links as 27 spheres (radii 0.02–0.08 m; see the module)."""
    m = panda.model
    jp = [m.jointPlacements[i].translation for i in range(m.njoints)]
    rows = [(1, np.array([0.0, 0.0, -0.19]), 0.08, "link1_0", "shoulder"),
            (1, np.array([0.0, 0.0, -0.05]), 0.08, "link1_1", "shoulder")]
    rows += _segment_spheres(m, 2, jp[3], 0.075, 4, "link2_", "upper")
    rows += _segment_spheres(m, 3, jp[4], 0.07, 3, "link3_", "upper")
    rows += _segment_spheres(m, 4, jp[5], 0.07, 5, "link4_", "forearm")
    rows += [(5, np.array([0.0, 0.08, -0.1]), 0.06, "link5_0", "forearm")]
    rows += _segment_spheres(m, 6, jp[7], 0.065, 3, "link6_", "wrist")
    rows += [(7, np.array([0.0, 0.0, -0.03]), 0.06, "link7_0", "wrist"),
             (7, np.array([0.0, 0.0, 0.06]), 0.06, "link7_1", "wrist")]
    # the hand: a 0.2 × 0.06 m body along the hand frame's y (rotated −45° about the flange's z)
    hand = m.frames[m.getFrameId("panda_hand")].placement
    for k, (y, z, r) in enumerate(((0.0, 0.03, 0.045), (0.065, 0.035, 0.035), (-0.065, 0.035, 0.035),
                                   (0.03, 0.03, 0.04), (-0.03, 0.03, 0.04),
                                   (0.0, 0.075, 0.025), (0.0, 0.095, 0.012))):
        rows.append((7, hand.act(np.array([0.0, y, z])), r, f"hand{k}", GRIPPER))
    return _build(rows)


def kinova_spheres(robot) -> RobotSpheres:
    """The Kinova j2s6s200's links (on the mobile base) as spheres (see the module)."""
    m = robot.model
    jid = {n: m.getJointId(n) for n in (f"j2s6s200_joint_{i}" for i in range(1, 7))}
    jp = {i: m.jointPlacements[jid[f"j2s6s200_joint_{i}"]].translation for i in range(2, 7)}
    rows = [(jid["j2s6s200_joint_1"], np.array([0.0, 0.0, -0.10]), 0.06, "link1_0", "shoulder")]
    rows += _segment_spheres(m, jid["j2s6s200_joint_2"], jp[3], 0.055, 5, "link2_", "upper")
    rows += _segment_spheres(m, jid["j2s6s200_joint_3"], jp[4], 0.05, 4, "link3_", "forearm")
    rows += _segment_spheres(m, jid["j2s6s200_joint_4"], jp[5], 0.045, 2, "link4_", "wrist")
    rows += _segment_spheres(m, jid["j2s6s200_joint_5"], jp[6], 0.045, 2, "link5_", "wrist")
    # the hand: joint 6's origin → the end-effector point (0.16 m along joint 6's −z, the gripper's
    # approach axis: the z of the tool frame the DS drives, ``cdsm_casadi.sim.mobile.TCP_FRAME``)
    ee = m.frames[robot.ee]
    for k, (f, r) in enumerate(((0.3, 0.045), (0.65, 0.04), (0.92, 0.025))):
        rows.append((ee.parentJoint, f * ee.placement.translation, r, f"hand{k}", GRIPPER))
    return _build(rows)


# -- per-tick clearance ----------------------------------------------------------------------
class ClearanceRecorder:
    """Per tick: the smallest clearance of each sphere group to the non-exempt parts of the
    person, of the gripper to the dressed arm (the sleeve path), and the contacts (non-exempt
    pairs at clearance ≤ 0). ``summary()`` → the case JSON's figures."""

    def __init__(self, spheres: RobotSpheres, n: int, parts=PARTS):
        self.spheres = spheres
        self.parts = parts
        self.exempt = spheres.exempt(parts)
        self._mask = np.where(self.exempt, np.inf, 0.0)          # + d: the exempt pairs out of the minima
        self._has_exempt = bool(self.exempt.any())
        self.group_idx = {g: np.array([i for i, gg in enumerate(spheres.groups) if gg == g])
                          for g in spheres.group_names}
        self._group_rows = [(self.group_idx[g], np.empty(n)) for g in spheres.group_names]
        self.group = {g: arr for g, (_, arr) in zip(spheres.group_names, self._group_rows)}
        self._part = np.empty((n, len(parts)))
        self.part = {p: self._part[:, j] for j, p in enumerate(parts)}
        self.sleeve = np.empty(n)
        self.overall = np.empty(n)
        self.contact_ticks = 0
        self.contact_pairs: dict = {}
        self.sleeve_contact_ticks = 0
        self.k = 0

    def record(self, d: np.ndarray, extra: dict | None = None) -> float:
        """Record one tick's clearances d (k, m); ``extra``: {name: (m,) clearances} of other
        robot bodies (the mobile chassis). Returns the tick's smallest non-exempt clearance."""
        k = self.k
        dm = d + self._mask
        per_sphere = dm.min(axis=1)
        for idx, arr in self._group_rows:
            arr[k] = per_sphere[idx].min()
        per_part = dm.min(axis=0)
        if extra:
            for name, de in extra.items():
                self.group.setdefault(name, np.full(len(self.sleeve), np.inf))[k] = de.min()
                per_part = np.minimum(per_part, de)
        self._part[k] = per_part
        self.sleeve[k] = d[self.exempt].min() if self._has_exempt else np.inf
        low = float(per_part.min())
        self.overall[k] = low
        if low <= 0.0:
            self.contact_ticks += 1
            for i, j in zip(*np.nonzero(dm <= 0.0)):
                key = f"{self.spheres.names[i]}-{self.parts[j]}"
                self.contact_pairs[key] = self.contact_pairs.get(key, 0) + 1
            if extra:
                for name, de in extra.items():
                    for j in np.flatnonzero(de <= 0.0):
                        key = f"{name}-{self.parts[j]}"
                        self.contact_pairs[key] = self.contact_pairs.get(key, 0) + 1
        if self._has_exempt and self.sleeve[k] <= 0.0:
            self.sleeve_contact_ticks += 1
        self.k += 1
        return low

    def summary(self, dt: float) -> dict:
        n = self.k
        i = int(np.argmin(self.overall[:n]))
        return {"min_clearance_m": float(self.overall[:n].min()),
                "min_clearance_t": float(i * dt),
                "min_clearance_per_group_m": {g: float(v[:n].min()) for g, v in self.group.items()},
                "min_clearance_per_part_m": {p: float(v[:n].min()) for p, v in self.part.items()},
                "sleeve_clearance_m": float(self.sleeve[:n].min()),
                "contacts": self.contact_ticks, "contact_pairs": dict(self.contact_pairs),
                "sleeve_contacts": self.sleeve_contact_ticks,
                "exempt": f"{GRIPPER} × {', '.join(DRESSED)} (the sleeve path)"}
