"""The dressing task on the mobile manipulator: a velocity-controlled platform, 40 Hz commands.

The task is the Franka's (``cdsm_casadi.sim.dressing``, ``cdsm_casadi.sim.arm``): the same arm motions
(:class:`cdsm_casadi.sim.dressing.ArmMotion`), the same key poses and closed-form SE(3) curve, the same
generated DS library (``cdsm_casadi.sim.dsgen.dressing_evaluator``, re-targeted with ``set_curve``). The
mannequin arm is the Franka's nominal arm moved into the room (:data:`MANNEQUIN`: shoulder
0.80 m above the floor, the arm held out sideways); the world frame is the floor's.

One run (:func:`run_mobile_case`), on a 200 Hz simulation clock (dt = 5 ms):

1. motion capture (50 Hz, like the paper's VICON): base pose (x, y, yaw) + noise, arm keypoints
   + noise (no dropouts: a marker system, unlike the Franka's camera, so no ``ArmTracker``
   confidence gate); the latest keypoints rebuild the curve when the DS runs next
   (``key_poses``, ``curve_vector_from_poses``, ``set_curve``: 20 Hz, as only the DS reads it);
2. DS (20 Hz): end-effector pose from the *tracked* base pose and the arm's encoders (exact),
   the DS body twist ξ = f(x) (the nominal DS twist; the variable damping of the Franka's
   impedance law has no meaning for a velocity-controlled robot), held until the next update;
3. controller (40 Hz): the velocity QP of :mod:`cdsm_casadi.sim.mobile_control` → u (base v_x, v_y, ω_z in
   the base frame, six joint velocities), held for 25 ms (zero-order hold);
4. platform (200 Hz): per joint a first-order lag v̇ = (u − v)/τ (τ = 0.06 s arm, 0.2 s base),
   saturated at the velocity limits, ``pin.integrate``; joint stops clamp the limited joints
   (counted in ``stats["limit_hits"]``). No dynamics beyond that.

Safety near the person (issue 23, item 5), both applied at the control ticks:

* **Energy budget** (``MobileConfig.budget``, a :class:`cdsm_casadi.extensions.budget.VelocityBudget`;
  on by default with the ISO/TS 15066 upper-arm numbers, E_max = 1.5 J, m_H = 3 kg): the QP's
  command u is scaled by ρ_b ∈ (0, 1] (u ↦ ρ_b u: the end effector's twist J u keeps its direction,
  and every bound and collision row with 0 inside holds for ρ_b u too) so that the relative kinetic
  energy ½ μ |J_v u|² of the end effector stays below E_max within ``budget.radius`` of the
  person's arm (the polyline of the keypoints the current curve was built from), relaxed (C¹)
  over ``budget.blend``. The robot's effective mass is the model's, 1 / (uᵀ J_v M⁻¹ J_vᵀ u) along
  the direction of motion (:func:`budget_inertia`: the 40 kg chassis counts when the base moves).
  The cases' speeds (≤ 0.15 m/s, effective masses 0.4–2.3 kg: ≤ 0.05 J) stay far below the fade
  (E_max − ΔE = 1.125 J), where ρ_b = 1 exactly: the results are the same bit for bit with
  ``budget=None`` (tested); the budget binds for a faster robot, a heavier one, or a smaller E_max.
  What the platform then does lags the command (first-order lags τ, the 25 ms hold): the actual
  energy is bounded by the commanded cap plus that lag (``tests/test_sim_mobile_safety.py`` derives
  the bound per tick).
* **Tracker guard** (``MobileConfig.guard``, a :class:`cdsm_casadi.extensions.tracking.TrackerSettings`;
  default None: the motion capture's keypoints go straight to the curve, as before): the 50 Hz
  keypoints go through a :class:`~cdsm_casadi.extensions.tracking.TrackerGuard` (gate, confirmed
  moves, limb lengths, filter, rate limit, timeout), the curve is rebuilt from the guarded
  keypoints, and the speed scale ρ_g multiplies the held DS twist (``guard_hold="stop"``: ρ_g ξ,
  the end effector slows to a stop where it is and holds: a velocity-controlled robot has no
  compliance to hold with, and the curve of a lost arm is stale; ``"convergence"``: f_N + ρ_g
  (ξ − f_N), f_N = k_NC log_x π(x), the Franka's default, which keeps converging to the stale
  curve). A :class:`~cdsm_casadi.extensions.tracking.TwistBlend` (window ``blend_window``, 0.1 s:
  four control ticks, two DS updates) removes the step of the twist at each curve switch and
  re-introduces it over the window. ``MobileConfig.faults`` (:class:`cdsm_casadi.sim.dressing.TrackerFault`)
  injects dropouts (NaN keypoints) and confident jumps on the motion-capture keypoints; without
  the guard a frame with missing keypoints is ignored (the curve holds).

Recorded at 40 Hz (control ticks), true state: the end-effector pose, the phase s̃ and the
SE(3) distance to π(x) of the curve in force (one extra DS call on the true pose; recording,
not control), base pose, commands and velocities, collision distances.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cdsm_casadi import SE3, BezierCurve

from . import se3np
from .se3np import SWAP
from .arm import RingGeometry, check_keypoints, curve_vector_from_poses, key_poses
from .dressing import ARM_NOMINAL, ArmMotion, TrackerFault, VariableDamping, rot_about_shoulder
from .dsgen import dressing_evaluator
from .mobile import (CHASSIS_SIZE, COLLISION_PAIRS, HOME_TOOL_XYZ, MobileRobot, arm_ik, base_pose, load_mobile,
                     with_base)
from .person import (OTHER_ARM, PARTS, BodyShape, ClearanceRecorder, OtherHand, Person, box_capsules,
                     kinova_spheres, smoothstep as _smooth, sphere_capsule_fast)
from .mobile_control import QPGains, VelocityQP
from cdsm_casadi.core.messages import show
from cdsm_casadi.extensions.budget import VelocityBudget, distance_to_keypoints
from cdsm_casadi.extensions.tracking import TrackerGuard, TrackerSettings, TwistBlend

#: the values of ``MobileConfig.guard_hold``
GUARD_HOLDS = ("stop", "convergence")

#: the mannequin arm in the world (floor) frame: shoulder, elbow, wrist [m] — the Franka's
#: nominal arm (``cdsm_casadi.sim.dressing.ARM_NOMINAL``) moved 0.55 m forward and 0.55 m up
MANNEQUIN = ARM_NOMINAL + np.array([0.55, 0.0, 0.55])
#: the way the mannequin faces (world, horizontal): towards the robots' side of the room
MANNEQUIN_FORWARD = (-1.0, 0.0, 0.0)
#: the ring as the Kinova holds it: at its rim on the side facing the robot (the mannequin's
#: front), the gripper pointing horizontally at the arm's axis (``cdsm_casadi.sim.mobile.TCP_FRAME``);
#: the Franka's default holds the rim's top. See :data:`cdsm_casadi.sim.mobile.HOME_EE`.
KINOVA_RING = RingGeometry(rim=MANNEQUIN_FORWARD)
#: the elbow is γ(½); the reconfiguration window is the phase interval around it
ELBOW_WINDOW = (0.35, 0.65)


@dataclass(frozen=True)
class MobileCase:
    name: str
    title: str
    arm: ArmMotion
    base_start: tuple               # (x, y, yaw) [m, m, rad], world
    sim_time: float = 20.0
    finish_bound: float = 18.0      # s: the case must finish (see ``metrics``) by then
    pushes: tuple = ()              # none on this platform (kept for the shared plots/scene)
    other: OtherHand = OtherHand()  # the person's other hand (issue 24: "cross")

    def __post_init__(self):
        b = np.asarray(self.base_start, dtype=float)
        if b.shape != (3,) or not np.all(np.isfinite(b)):
            raise ValueError(f"MobileCase {show(self.name)}: base_start must be 3 finite numbers (x, y, yaw), "
                             f"got {show(self.base_start)}")
        for k in ("sim_time", "finish_bound"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MobileCase {show(self.name)}: {k} must be positive, got {show(v)}")
        if self.pushes:
            raise ValueError(f"MobileCase {show(self.name)}: the mobile cases have no pushes")


#: the cases' starts are given as the base pose that would put the tool 0.55 m straight ahead
#: (the first start posture's tool position, gripper along the arm); the base starts where the
#: start posture's tool (:data:`cdsm_casadi.sim.mobile.HOME_TOOL_XYZ`) lands on that same point,
#: so the tool starts where it did (in front of the hand) with the gripper pointing at the arm
TOOL_AHEAD = (0.55, 0.0)


def base_for_tool(x: float, y: float, yaw: float) -> tuple:
    """The base pose (x, y, yaw) whose start tool position is the point :data:`TOOL_AHEAD` of the
    base pose (x, y, yaw) (same yaw)."""
    dx, dy = TOOL_AHEAD[0] - HOME_TOOL_XYZ[0], TOOL_AHEAD[1] - HOME_TOOL_XYZ[1]
    c, s = np.cos(yaw), np.sin(yaw)
    return (float(x + c * dx - s * dy), float(y + s * dx + c * dy), float(yaw))


def mobile_cases(T: float = 10.0) -> dict[str, MobileCase]:
    """Static arm from three base starts (``far``: the shoulder is out of the arm's reach, the
    base must drive), an arm moved to a new configuration mid-task, a continuously moving arm, the
    other hand crossing. Base starts: :func:`base_for_tool` of (0.40, −0.40, 0) (``near``: the tool
    starts 0.55 m ahead of it, in front of the hand), (0.25, −0.95, 0.7) (``side``) and
    (−0.30, −0.90, 0.5) (``far``)."""
    k = T / 10.0
    static = ArmMotion("static", base=MANNEQUIN.copy())
    near = base_for_tool(0.40, -0.40, 0.0)
    moved = rot_about_shoulder(MANNEQUIN, np.deg2rad(-15.0), 0.05)
    return {
        "near": MobileCase("near", "static arm, base started in front of it", static, near,
                           2.0 * T, 1.8 * T),
        "side": MobileCase("side", "static arm, base started to its side, turned", static,
                           base_for_tool(0.25, -0.95, 0.7), 2.0 * T, 1.8 * T),
        "far": MobileCase("far", "static arm, base started out of the arm's reach", static,
                          base_for_tool(-0.30, -0.90, 0.5), 2.4 * T, 2.2 * T),
        "move": MobileCase("move", "arm moved to a new configuration mid-task",
                           ArmMotion("move", base=MANNEQUIN.copy(), target=moved, t0=5.0 * k, t1=7.0 * k),
                           near, 2.0 * T, 1.8 * T),
        "sway": MobileCase("sway", "continuously moving arm",
                           ArmMotion("sway", base=MANNEQUIN.copy(), amplitude=0.04), near, 2.0 * T, 1.8 * T),
        "cross": MobileCase("cross", "the other hand reaches across the path onto the upper arm", static, near,
                            2.4 * T, 2.2 * T, other=OtherHand("cross", 2.5 * k, 4.0 * k, 8.0 * k, 9.5 * k)),
    }


@dataclass(frozen=True)
class Platform:
    """The simulated velocity-controlled platform and its clocks."""

    dt: float = 0.005               # s, simulation step
    control_rate: float = 40.0      # Hz, joint/base velocity commands (zero-order hold)
    ds_rate: float = 20.0           # Hz, DS twist updates (held in between)
    tau_arm: float = 0.06           # s, first-order lag of each arm joint
    tau_base: float = 0.2           # s, of each base axis

    def __post_init__(self):
        for k in ("dt", "control_rate", "ds_rate", "tau_arm", "tau_base"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"Platform: {k} must be finite and > 0, got {show(v)}")
        for k in ("control_rate", "ds_rate"):
            ratio = 1.0 / (getattr(self, k) * self.dt)
            if abs(ratio - round(ratio)) > 1e-9:
                raise ValueError(f"Platform: 1/({k} · dt) must be a whole number of steps, got {ratio}")
        per = self.control_rate / self.ds_rate
        if per < 1 or abs(per - round(per)) > 1e-9:
            raise ValueError(f"Platform: the DS must run every whole number of control ticks, got "
                             f"control_rate/ds_rate = {per}")


@dataclass(frozen=True)
class MotionCapture:
    """The tracker of the base pose and the arm keypoints."""

    rate: float = 50.0              # Hz (the paper: VICON; 20–100 Hz here)
    base_noise: float = 0.002       # m, std of x and y
    yaw_noise: float = 0.003        # rad
    keypoint_noise: float = 0.002   # m, std of each coordinate

    def __post_init__(self):
        if not (20.0 <= self.rate <= 100.0):
            raise ValueError(f"MotionCapture: rate must lie in [20, 100] Hz, got {show(self.rate)}")
        for k in ("base_noise", "yaw_noise", "keypoint_noise"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"MotionCapture: {k} must be finite and ≥ 0, got {show(v)}")


@dataclass(frozen=True)
class MobileAvoidance:
    """The person as an obstacle for every link of the mobile manipulator (issue 24, item 4).

    At each control tick, from the person the robot knows (the motion capture's latest arm
    keypoints, the body and the other hand at its frames) and the tracked base:

    * **distance rows**, in the QP's collision-row form: for the ``rows`` nearest non-exempt pairs
      within ``activation`` (every arm sphere of :func:`cdsm_casadi.sim.person.kinova_spheres`
      against every person capsule, the sleeve path exempt; the chassis box against every capsule,
      ``coal``), ḋ ≥ −(d − d_min)/``horizon``: n_ijᵀ J_i u ≥ −(d − d_min)/h + n_ijᵀ v_person, J_i the
      sphere centre's Jacobian (base columns included), v_person the person's point velocity: the
      least-squares slope of the capsules' endpoints over the capture frames of the last
      ``velocity_window`` s (:class:`PersonVelocity`). Unused rows are 0 u ≥ −∞.
    * **acceleration limits**: |u − u_prev| ≤ a_max / f_control per axis (base ``accel_base``,
      arm joints ``accel_arm``), u_prev the last command sent; where the rows cannot hold within
      them the QP is solved again without them (``stats["person"]["accel_relaxed"]``).
    * **DS slowdown** as the Franka's: ρ_p = smoothstep((d_o − stop)/(go − stop)), d_o the smallest
      clearance of the wrist and the gripper to the other arm, on the propagation (f_N + ρ_p (ξ − f_N)).
    """

    d_min: float = 0.06              # m: 5 cm and a 1 cm margin
    horizon: float = 0.3             # s
    activation: float = 0.30         # m
    rows: int = 24
    accel_base: tuple = (1.0, 1.0, 2.0)    # m/s², m/s², rad/s²
    accel_arm: float = 4.0           # rad/s²
    slow_stop: float = 0.08
    slow_go: float = 0.20
    #: s: the person's velocity is the slope over this window. The difference of the last two
    #: frames (the first version) has a noise of σ √2 · 50 Hz = 0.14 m/s per axis from the 2 mm
    #: capture noise: rows that asked the robot to flee at up to 0.4 m/s from a still person,
    #: infeasible QPs (u = 0) and relaxed acceleration limits. Over 0.2 s (11 frames): 0.011 m/s,
    #: a lag of 0.1 s on a moving arm.
    velocity_window: float = 0.2

    def __post_init__(self):
        for k in ("d_min", "horizon", "activation", "accel_arm", "slow_stop", "slow_go", "velocity_window"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MobileAvoidance: {k} must be positive and finite, got {show(v)}")
        if len(self.accel_base) != 3 or not all(np.isfinite(a) and a > 0 for a in self.accel_base):
            raise ValueError(f"MobileAvoidance: accel_base must be 3 positive numbers, got {show(self.accel_base)}")
        if not (isinstance(self.rows, int) and self.rows > 0):
            raise ValueError(f"MobileAvoidance: rows must be a positive int, got {show(self.rows)}")
        if not self.slow_stop < self.slow_go:
            raise ValueError("MobileAvoidance: need slow_stop < slow_go")

    def accel_step(self, nv: int, control_rate: float) -> np.ndarray:
        """(nv,) the largest command change per control tick."""
        a = np.full(nv, self.accel_arm)
        a[:3] = self.accel_base
        return a / control_rate

    def slow(self, d_other: float) -> float:
        if d_other >= self.slow_go:
            return 1.0
        return float(_smooth((d_other - self.slow_stop) / (self.slow_go - self.slow_stop)))


class PersonVelocity:
    """The velocities of the person's capsule endpoints: the least-squares slope of each
    coordinate over the frames of the last ``window`` s (the frame at t − window included);
    zero until two frames are in."""

    def __init__(self, window: float):
        self.window = float(window)
        self.t: list = []
        self.a: list = []
        self.b: list = []

    def update(self, t: float, a: np.ndarray, b: np.ndarray):
        """Add the frame (t, endpoints a, b (m, 3)); return (v_a, v_b) (m, 3) each."""
        self.t.append(float(t))
        self.a.append(np.array(a, dtype=float))
        self.b.append(np.array(b, dtype=float))
        while self.t[0] < t - self.window - 1e-9:
            del self.t[0], self.a[0], self.b[0]
        if len(self.t) < 2:
            return np.zeros_like(self.a[0]), np.zeros_like(self.b[0])
        tt = np.array(self.t)
        w = tt - tt.mean()
        w /= w @ w
        return np.tensordot(w, np.array(self.a), 1), np.tensordot(w, np.array(self.b), 1)


def person_rows(av: MobileAvoidance, robot: MobileRobot, spheres, data, caps, caps_vel, active,
                base_R, base_t):
    """The person's QP rows (G (R, nv), lb (R,)) at the configuration of ``data`` (joint
    Jacobians done), and the clearances (spheres d (k, m), chassis (m,)); see
    :class:`MobileAvoidance`. caps = (a, b, r) known capsules, caps_vel = (v_a, v_b) their
    endpoints' velocities."""
    model = robot.model
    a, b, r = caps
    va, vb = caps_vel
    cs = spheres.centres(data)
    d, n, s = sphere_capsule_fast(cs, spheres.radii, a, b, r, with_param=True)
    lz = CHASSIS_SIZE[2]
    d_ch, p_ch, n_ch = box_capsules(CHASSIS_SIZE, (base_R, base_t + base_R @ np.array([0.0, 0.0, lz / 2])), a, b, r)
    G = np.zeros((av.rows, model.nv))
    lb = np.full(av.rows, -np.inf)
    cand = [(d[i, j], 0, i, j) for i, j in zip(*np.nonzero(active & (d < av.activation)))]
    cand += [(d_ch[j], 1, -1, j) for j in np.flatnonzero(d_ch < av.activation)]
    cand.sort()
    for row, (dij, kind, i, j) in enumerate(cand[:av.rows]):
        if kind == 0:
            nij = n[i, j]
            G[row] = nij @ spheres.point_jacobian(model, data, i, cs[i])
            vp = (1.0 - s[i, j]) * va[j] + s[i, j] * vb[j]
        else:
            nij = n_ch[j]
            rel = p_ch[j] - base_t
            G[row, :2] = nij @ base_R[:, :2]
            G[row, 2] = nij @ np.array([-rel[1], rel[0], 0.0])
            sj = 0.5
            vp = (1.0 - sj) * va[j] + sj * vb[j]
        lb[row] = -(dij - av.d_min) / av.horizon + float(nij @ vp)
    return G, lb, d, d_ch, len(cand)


@dataclass(frozen=True)
class MobileConfig:
    T: float = 10.0
    k_tc: float = 1.0
    k_nc: float = 2.0
    k_g: float = 8.0
    length_scale: float = 0.1
    damping: VariableDamping = VariableDamping()   # the shared evaluator's (not applied here)
    gains: QPGains = QPGains()
    platform: Platform = Platform()
    capture: MotionCapture = MotionCapture()
    ring: RingGeometry = KINOVA_RING
    solver: str = "daqp"
    seed: int = 0
    sim_time: float | None = None   # default: the case's
    finish_phase: float = 0.97
    finish_tol: float = 0.02        # m, position distance to γ(1)
    budget: VelocityBudget | None = VelocityBudget()   # None: no energy budget (module doc)
    guard: TrackerSettings | None = None     # None: the keypoints straight to the curve (as before)
    guard_hold: str = "stop"                 # "stop": ρ ξ | "convergence": f_N + ρ (ξ − f_N)
    blend_window: float = 0.1                # s, the TwistBlend's window (with the guard)
    faults: tuple = ()                       # TrackerFault, on the motion-capture keypoints
    body: BodyShape = BodyShape()            # the person's capsules (sim/person.py)
    avoidance: MobileAvoidance | None = MobileAvoidance()   # None: the person measured only

    def __post_init__(self):
        for k in ("T", "k_tc", "k_nc", "k_g", "length_scale", "finish_tol"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MobileConfig: {k} must be finite and > 0, got {show(v)}")
        if not 0.0 < self.finish_phase <= 1.0:
            raise ValueError(f"MobileConfig: finish_phase must lie in (0, 1], got {show(self.finish_phase)}")
        if self.sim_time is not None and not (np.isfinite(self.sim_time) and self.sim_time > 0):
            raise ValueError(f"MobileConfig: sim_time must be positive, got {show(self.sim_time)}")
        if self.budget is not None and not isinstance(self.budget, VelocityBudget):
            raise ValueError(f"MobileConfig: budget must be a VelocityBudget or None, got "
                             f"{show(type(self.budget).__name__)}")
        if self.guard is not None and not isinstance(self.guard, TrackerSettings):
            raise ValueError(f"MobileConfig: guard must be a TrackerSettings or None, got "
                             f"{show(type(self.guard).__name__)}")
        if self.guard_hold not in GUARD_HOLDS:
            raise ValueError(f"MobileConfig: guard_hold must be one of {show(GUARD_HOLDS)}, got {show(self.guard_hold)}")
        if not (np.isfinite(self.blend_window) and self.blend_window > 0):
            raise ValueError(f"MobileConfig: blend_window must be finite and > 0, got {show(self.blend_window)}")
        if not all(isinstance(f, TrackerFault) for f in self.faults):
            raise ValueError("MobileConfig: faults must be TrackerFault objects")

    @property
    def dt(self) -> float:
        """The recording interval (control ticks), as ``cdsm_casadi.sim.cli`` reads it from a result."""
        return 1.0 / self.platform.control_rate


@dataclass
class MobileResult:
    case: MobileCase
    config: MobileConfig
    t: np.ndarray           # (n,) control tick times
    q: np.ndarray           # (n, 13) true configuration
    v: np.ndarray           # (n, 9) actual velocities
    u: np.ndarray           # (n, 9) commands
    x: np.ndarray           # (n, 7) true end-effector pose (world)
    x_meas: np.ndarray      # (n, 7) the pose the controller saw (tracked base)
    base: np.ndarray        # (n, 3) true base (x, y, yaw)
    xi: np.ndarray          # (n, 6) DS twist held (ω, v)
    s: np.ndarray           # phase s̃ at the true pose
    dist: np.ndarray        # SE(3) distance to π(x) of the curve in force
    dist_pos: np.ndarray
    goal: np.ndarray        # (n, 7) γ(1) of the curve in force
    collision: np.ndarray   # (n, P) self-collision distances
    reach_ratio: np.ndarray
    w_base: np.ndarray
    qp_ok: np.ndarray
    cam_t: np.ndarray       # tracker times
    keypoints_true: np.ndarray   # (n_cap, 3, 3) true keypoints at the tracker times
    curve_t: np.ndarray
    curve_vec: np.ndarray
    stats: dict = field(default_factory=dict)
    rho_budget: np.ndarray | None = None    # (n,) the budget's ρ_b per tick (None without a budget)
    energy_cmd: np.ndarray | None = None    # (n,) ½ μ |J_v u|² of the (scaled) command [J]
    energy_actual: np.ndarray | None = None  # (n,) ½ μ |J_v v|² of the true velocity, true q [J]
    person_dist: np.ndarray | None = None   # (n,) true end-effector distance to the true arm [m]
    rho_guard: np.ndarray | None = None     # (n,) the guard's ρ_g per tick (None without the guard)
    budget_dist: np.ndarray | None = None   # (n,) the distance the budget used (tracked pose, known arm) [m]
    clearance: dict | None = None           # per tick: "overall", "sleeve", per group and part [m] (true)
    rho_person: np.ndarray | None = None    # (n,) the avoidance's DS slowdown ρ_p

    def curve_at(self, t: float) -> np.ndarray:
        i = max(int(np.searchsorted(self.curve_t, t, side="right")) - 1, 0)
        return self.curve_vec[i]


def lag_factors(robot: MobileRobot, platform: Platform) -> np.ndarray:
    """Per-axis discrete first-order lag factor 1 − exp(−dt/τ) (9,)."""
    tau = np.full(robot.nv, platform.tau_arm)
    tau[:3] = platform.tau_base
    return 1.0 - np.exp(-platform.dt / tau)


def budget_inertia(model, data, q: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Λ_v (3, 3) = (J_v M(q)⁻¹ J_vᵀ)⁻¹, the end effector's translational Cartesian inertia of the
    model (J (6, nv) LOCAL, rows (v, ω)): what :class:`VelocityBudget` takes as ``inertia``."""
    Minv = pin.computeMinverse(model, data, q)
    Minv = np.triu(Minv) + np.triu(Minv, 1).T          # Pinocchio fills the upper triangle
    Jv = J[:3]
    A = Jv @ Minv @ Jv.T
    return np.linalg.inv(0.5 * (A + A.T))


def platform_step(robot: MobileRobot, q: np.ndarray, v: np.ndarray, u: np.ndarray, alpha: np.ndarray,
                  dt: float) -> tuple[np.ndarray, np.ndarray, int]:
    """One step of the simulated platform: lag towards the command u, saturation at the velocity
    limits, integration, joint stops. Returns (q, v, stop hits this step)."""
    v = np.clip(v + alpha * (u - v), -robot.v_max, robot.v_max)
    q = pin.integrate(robot.model, q, v * dt)
    qi = q[robot.q_idx]
    hit = (qi < robot.q_min) | (qi > robot.q_max)
    if hit.any():
        q[robot.q_idx] = np.clip(qi, robot.q_min, robot.q_max)
        v[robot.limited[hit]] = 0.0
    return q, v, int(hit.sum())


def nominal_evaluator(config: MobileConfig = MobileConfig()):
    """The generated evaluator of ``config``'s DS on the mannequin's curve, to pass to
    :func:`run_mobile_case` for several runs (each run retargets it with ``set_curve``)."""
    vec = curve_vector_from_poses(key_poses(MANNEQUIN, config.ring))
    return dressing_evaluator(BezierCurve.from_vector(SE3(config.length_scale), 2, vec), k_tc=config.k_tc,
                              k_nc=config.k_nc, k_g=config.k_g, duration=config.T, damping=config.damping)


def run_mobile_case(case: MobileCase, config: MobileConfig = MobileConfig(), evaluator=None,
                    robot: MobileRobot | None = None, problems: list | None = None) -> MobileResult:
    """Simulate one case (see module doc); ``stats`` holds the loop timings. ``problems``: a list
    that receives every tick's :class:`cdsm_casadi.sim.mobile_control.QPProblem` (for the solver bench)."""
    cfg = config
    pf, cap, ring = cfg.platform, cfg.capture, cfg.ring
    robot = robot or load_mobile()
    model = robot.model
    rng = np.random.default_rng(cfg.seed)
    sim_time = cfg.sim_time if cfg.sim_time is not None else case.sim_time
    n_steps = int(round(sim_time / pf.dt))
    every_ctrl = int(round(1.0 / (pf.control_rate * pf.dt)))
    every_ds = int(round(1.0 / (pf.ds_rate * pf.dt)))
    every_cap = 1.0 / (cap.rate * pf.dt)
    if abs(every_cap - round(every_cap)) > 1e-9:
        raise ValueError(f"run_mobile_case: the capture rate {cap.rate} Hz is not a whole number of "
                         f"{pf.dt} s steps")
    every_cap = int(round(every_cap))
    if n_steps < every_ctrl:
        raise ValueError("run_mobile_case: sim_time shorter than one control tick")

    kp_est = check_keypoints(case.arm(0.0))
    P = key_poses(kp_est, ring)
    vec = curve_vector_from_poses(P)
    gains = dict(k_tc=cfg.k_tc, k_nc=cfg.k_nc, k_g=cfg.k_g, duration=cfg.T)
    if evaluator is None:
        curve0 = BezierCurve.from_vector(SE3(length_scale=cfg.length_scale), 2, vec)
        evaluator = dressing_evaluator(curve0, **gains, damping=cfg.damping)
    ev = evaluator
    ev.set_curve(vec, **gains)
    ev.set_damping(cfg.damping.schedule(), cfg.damping.threshold)
    guard = None if cfg.guard is None else TrackerGuard(cfg.guard, initial=kp_est, t0=0.0)
    blend = None if guard is None else TwistBlend(cfg.blend_window)
    fault_dirs = []
    for fault in cfg.faults:                 # own generators: the capture's draws stay as without
        d = np.random.default_rng([cfg.seed, len(fault_dirs)]).normal(size=3)
        fault_dirs.append(fault.size * d / np.linalg.norm(d))
    budget = cfg.budget
    kp_use = kp_est.copy()                   # the keypoints for the next curve
    kp_known = kp_est.copy()                 # the keypoints of the curve in force (the budget's person)
    switched = False
    xi_ds = np.zeros(6)
    f_n = np.zeros(6)

    q = with_base(robot.q_home, case.base_start)
    v = np.zeros(robot.nv)
    u = np.zeros(robot.nv)
    xi = np.zeros(6)
    av = cfg.avoidance
    ctrl = VelocityQP(robot, cfg.gains, q_posture=robot.q_home, solver=cfg.solver,
                      person_rows=av.rows if av is not None else 0)
    person = Person.around(case.arm(0.0), forward=MANNEQUIN_FORWARD, shape=cfg.body, other=case.other)
    spheres = kinova_spheres(robot)
    active = ~spheres.exempt()
    slow_rows = np.array([g in ("wrist", "gripper") for g in spheres.groups])
    other_cols = np.array([p_ in OTHER_ARM for p_ in PARTS])
    caps = person.capsules(kp_use, 0.0)
    caps_vel = (np.zeros((len(PARTS), 3)), np.zeros((len(PARTS), 3)))
    person_vel = PersonVelocity(av.velocity_window) if av is not None else None
    step_acc = av.accel_step(robot.nv, pf.control_rate) if av is not None else None
    u_prev = np.zeros(robot.nv)
    fn_p = np.zeros(6)
    rows_max = 0
    alpha = lag_factors(robot, pf)
    data, rdata, bdata = model.createData(), model.createData(), model.createData()
    ee = robot.ee
    LOCAL = pin.LOCAL

    n = (n_steps + every_ctrl - 1) // every_ctrl
    rec = {k: np.empty((n, w)) for k, w in (("q", robot.nq), ("v", robot.nv), ("u", robot.nv), ("x", 7),
                                             ("x_meas", 7), ("base", 3), ("xi", 6), ("goal", 7),
                                             ("collision", len(COLLISION_PAIRS)))}
    s_rec, d_rec, dp_rec, rr_rec, wb_rec, ok_rec, pd_rec = (np.empty(n) for _ in range(7))
    rb_rec, ec_rec, ea_rec, bd_rec = ((np.ones(n), np.empty(n), np.empty(n), np.empty(n)) if budget is not None
                                      else (None, None, None, None))
    rg_rec = np.ones(n) if guard is not None else None
    clr = ClearanceRecorder(spheres, n)
    rp_rec = np.ones(n)
    t_person = 0.0
    n_cap = (n_steps + every_cap - 1) // every_cap
    kp_rec = np.empty((n_cap, 3, 3))
    cam_t, curve_t, curve_vec = np.empty(n_cap), [0.0], [vec.copy()]
    base_meas = np.array(case.base_start, dtype=float)
    clock = time.perf_counter
    t_ds = t_qp = t_int = t_cap = t_rec = t_bud = 0.0
    hits = 0
    ic = 0
    ik = 0
    fresh = False
    wall0 = clock()
    for k in range(n_steps):
        t = k * pf.dt
        if k % every_cap == 0:                                  # 1. motion capture
            c0 = clock()
            base_meas = base_pose(q) + rng.normal(size=3) * (cap.base_noise, cap.base_noise, cap.yaw_noise)
            kp_rec[ic] = case.arm(t)
            kp_est = kp_rec[ic] + rng.normal(scale=cap.keypoint_noise, size=(3, 3))
            for fault, d in zip(cfg.faults, fault_dirs):
                if fault.t0 <= t < fault.t1:
                    if fault.kind == "dropout":
                        kp_est = np.full((3, 3), np.nan)
                    else:
                        kp_est = kp_est.copy()
                        kp_est[list(fault.keypoints)] += d
            cam_t[ic] = t
            ic += 1
            if guard is not None:
                gf = guard.update(t, kp_est)
                if gf.changed:
                    kp_use, fresh = gf.keypoints, True
            elif np.all(np.isfinite(kp_est)):       # a frame with missing markers is ignored
                kp_use, fresh = kp_est, True
            caps = person.capsules(kp_use, t)       # the person the avoidance knows
            if person_vel is not None:
                caps_vel = person_vel.update(t, caps[0], caps[1])
            t_cap += clock() - c0
        if k % every_ds == 0 and fresh:                         # the latest keypoints, when the DS
            c0 = clock()                                        # runs next: the curve
            P = key_poses(kp_use, ring)             # validates (raises on unusable keypoints)
            vec = curve_vector_from_poses(P)
            ev.set_curve(vec, **gains)
            curve_t.append(t)
            curve_vec.append(vec)
            kp_known = np.array(kp_use, dtype=float)
            fresh = False
            switched = True
            t_cap += clock() - c0
        if k % every_ctrl == 0:
            c0 = clock()                                        # kinematics at the tracked base
            q_meas = with_base(q, base_meas)
            pin.computeJointJacobians(model, data, q_meas)
            pin.updateFramePlacements(model, data)
            x_meas = se3np.from_se3(data.oMf[ee])
            c1 = clock()
            if k % every_ds == 0:                               # 2. DS (20 Hz), held
                dm_c = ev.damping(x_meas)
                if av is not None:
                    fn_p = cfg.k_nc * se3np.log(x_meas, dm_c["pi"])
                if guard is None:
                    xi = dm_c["f"]
                else:
                    xi_ds = dm_c["f"]
                    if cfg.guard_hold == "convergence":
                        f_n = cfg.k_nc * se3np.log(x_meas, dm_c["pi"])
            if guard is not None:                               # the guard's ρ_g, the blend
                rho_g = guard.speed_scale(t)
                app = rho_g * xi_ds if cfg.guard_hold == "stop" else f_n + rho_g * (xi_ds - f_n)
                xi = blend(t, app, switched)
                switched = False
                rg_rec[ik] = rho_g
            c2 = clock()
            J = pin.getFrameJacobian(model, data, ee, LOCAL)    # 3. QP (40 Hz), held
            R_b = data.oMi[1].rotation
            xi_q, rows = xi, None
            if av is not None:                                  # the person: rows, ρ_p
                p0 = clock()
                Gp, lbp, dk, _, ncand = person_rows(av, robot, spheres, data, caps, caps_vel, active, R_b,
                                                    data.oMi[1].translation)
                rows, rows_max = (Gp, lbp), max(rows_max, ncand)
                rho_p = av.slow(float(dk[np.ix_(slow_rows, other_cols)].min()))
                rp_rec[ik] = rho_p
                if rho_p < 1.0:
                    xi_q = fn_p + rho_p * (xi - fn_p)
                t_person += clock() - p0
            prob = ctrl.problem(q_meas, data, J, xi_q, R_b, data.oMi[1].translation, rows=rows,
                                accel=(u_prev, step_acc) if av is not None else None)
            u, ok = ctrl.solve(prob)
            if problems is not None:
                problems.append(prob)
            c25 = clock()
            if budget is not None:                              # the energy budget on u
                lam = None if budget.robot_mass is not None else budget_inertia(model, bdata, q_meas, J)
                xi_u = (J @ u)[SWAP]
                bd_rec[ik] = distance_to_keypoints(x_meas[4:], kp_known)
                e_u = budget.energy(xi_u, inertia=lam)
                rho_b = budget.scale_energy(e_u, bd_rec[ik])
                if rho_b < 1.0:
                    u = rho_b * u
                rb_rec[ik] = rho_b
                ec_rec[ik] = rho_b * rho_b * e_u
            u_prev = u
            c3 = clock()
            t_ds += c2 - c1
            t_qp += (c1 - c0) + (c25 - c2)
            t_bud += c3 - c25
            # recording (true state)
            pin.framesForwardKinematics(model, rdata, q)
            x = se3np.from_se3(rdata.oMf[ee])
            dm = ev.damping(x)
            pi = dm["pi"]
            pd_rec[ik] = distance_to_keypoints(x[4:], kp_rec[ic - 1])
            p0 = clock()                                        # the true clearance to the person
            caps_true = person.capsules(case.arm(t), t)
            d_true = sphere_capsule_fast(spheres.centres(rdata), spheres.radii, *caps_true)[0]
            Mb = rdata.oMi[1]
            d_ch = box_capsules(CHASSIS_SIZE, (Mb.rotation, Mb.translation + Mb.rotation @ np.array(
                [0.0, 0.0, CHASSIS_SIZE[2] / 2])), *caps_true)[0]
            clr.record(d_true, {"chassis": d_ch})
            t_person += clock() - p0
            if budget is not None:
                J_true = pin.computeFrameJacobian(model, rdata, q, ee, LOCAL)
                lam_t = None if budget.robot_mass is not None else budget_inertia(model, bdata, q, J_true)
                ea_rec[ik] = budget.energy((J_true @ v)[SWAP], inertia=lam_t)
            rec["q"][ik], rec["v"][ik], rec["u"][ik], rec["x"][ik], rec["x_meas"][ik] = q, v, u, x, x_meas
            rec["base"][ik], rec["xi"][ik], rec["goal"][ik] = base_pose(q), xi, P[2]
            rec["collision"][ik] = prob.collision_distance
            s_rec[ik], d_rec[ik] = dm["s"], dm["dist"]
            dp_rec[ik] = np.linalg.norm(x[4:] - pi[4:])
            rr_rec[ik], wb_rec[ik], ok_rec[ik] = prob.reach_ratio, prob.w_base, ok
            ik += 1
            t_rec += clock() - c3
        c0 = clock()                                            # 4. platform
        q, v, h = platform_step(robot, q, v, u, alpha, pf.dt)
        hits += h
        t_int += clock() - c0
    wall = clock() - wall0
    n_ctrl = ik
    stats = {"wall_time": wall, "sim_time": n_steps * pf.dt, "real_time_factor": n_steps * pf.dt / wall,
             "steps": n_steps, "control_ticks": n_ctrl, "ds_updates": (n_steps + every_ds - 1) // every_ds,
             "per_control_tick": {"ds": t_ds / n_ctrl, "qp": t_qp / n_ctrl, "budget": t_bud / n_ctrl,
                                  "integration": t_int / n_ctrl, "capture_and_refit": t_cap / n_ctrl,
                                  "recording": t_rec / n_ctrl, "total": wall / n_ctrl},
             "ds_per_call": t_ds / max((n_steps + every_ds - 1) // every_ds, 1),
             "qp_solver": cfg.solver, "qp_failures": ctrl.failures, "qp_solves": ctrl.solves,
             "limit_hits": hits, "v_max": robot.v_max.tolist(), "elbow_window": list(ELBOW_WINDOW), "rates_hz": {"control": pf.control_rate, "ds": pf.ds_rate,
                                              "capture": cap.rate, "simulation": 1.0 / pf.dt}}
    t_rec_all = np.arange(n_ctrl) * every_ctrl * pf.dt
    near = bd_rec <= budget.radius if budget is not None else None
    if budget is not None:
        stats["budget"] = {"energy_max": budget.energy_max, "human_mass": budget.human_mass,
                           "radius": budget.radius, "blend": budget.blend,
                           "robot_mass": budget.robot_mass if budget.robot_mass is not None else "model (Λ at the TCP)",
                           "rho_min": float(rb_rec.min()), "ticks_scaled": int((rb_rec < 1.0).sum()),
                           "ticks_near": int(near.sum()), "near_rule": "the budget's own distance ≤ radius",
                           "peak_energy_cmd_near": float(ec_rec[near].max()) if near.any() else None,
                           "peak_energy_actual_near": float(ea_rec[near].max()) if near.any() else None,
                           "peak_energy_cmd": float(ec_rec.max()), "peak_energy_actual": float(ea_rec.max())}
    stats["person"] = {**clr.summary(1.0 / pf.control_rate), "avoidance": av is not None,
                       "rho_person_min": float(rp_rec.min()), "accel_relaxed": ctrl.relaxed,
                       "rows_candidates_max": rows_max, "rows": av.rows if av is not None else 0,
                       "per_control_tick": t_person / n_ctrl}
    if guard is not None:
        xi_step = np.linalg.norm(np.diff(rec["xi"], axis=0), axis=1)
        stats["guard"] = {**guard.counts, "status": guard.status(n_steps * pf.dt), "hold": cfg.guard_hold,
                          "rho_min": float(rg_rec.min()), "xi_step_max": float(xi_step.max()) if xi_step.size else 0.0,
                          "time_to_resume_s": time_to_resume(t_rec_all, rg_rec, cfg.faults)}
    return MobileResult(case, cfg, t_rec_all, rec["q"], rec["v"], rec["u"],
                        rec["x"], rec["x_meas"], rec["base"], rec["xi"], s_rec, d_rec, dp_rec, rec["goal"],
                        rec["collision"], rr_rec, wb_rec, ok_rec.astype(bool), cam_t[:ic], kp_rec[:ic],
                        np.array(curve_t), np.array(curve_vec), stats, rb_rec, ec_rec, ea_rec, pd_rec, rg_rec, bd_rec,
                        {"overall": clr.overall, "sleeve": clr.sleeve, **{f"group_{g}": a for g, a in clr.group.items()},
                         **{f"part_{p_}": a for p_, a in clr.part.items()}}, rp_rec)


def time_to_resume(t: np.ndarray, rho: np.ndarray, faults) -> float | None:
    """The longest time from the end of a fault window to the guard's ρ back at 1 [s], over the
    faults during which ρ fell (from the fault's start to the next fault's start, or the end);
    None without faults or if ρ never fell; inf if it never came back."""
    fs = sorted(faults, key=lambda f: f.t0)
    out = None
    for i, f in enumerate(fs):
        t_next = fs[i + 1].t0 if i + 1 < len(fs) else np.inf
        during = (t >= f.t0) & (t < t_next)
        if not during.any() or rho[during].min() >= 1.0:
            continue
        back = np.nonzero((t >= f.t1) & (rho >= 1.0))[0]
        r = float(t[back[0]] - f.t1) if back.size else float("inf")
        out = r if out is None else max(out, r)
    return out


def arm_only_residual(robot: MobileRobot, case: MobileCase, config: MobileConfig = MobileConfig()) -> float:
    """Position error [m] of the best arm-only IK to the curve's end γ(1) (the shoulder stop)
    with the base held at the case's start pose: > 0 when the arm alone cannot reach it."""
    P = key_poses(case.arm(0.0), config.ring)
    _, res = arm_ik(robot, P[2], with_base(robot.q_home, case.base_start), iters=400, position_only=True)
    return res


def metrics(res: MobileResult, robot: MobileRobot | None = None) -> dict:
    """Figures of one run: end pose error against γ(1) of the final curve, time to finish, the
    distance to the curve (after it was first reached; in the elbow window), limit margins."""
    cfg, t = res.config, res.t
    x_end, goal = res.x[-1], res.goal[-1]
    xi = se3np.log(x_end, goal)
    goal_dist = np.linalg.norm(res.x[:, 4:] - res.goal[:, 4:], axis=1)
    done = np.nonzero((res.s >= cfg.finish_phase) & (goal_dist <= cfg.finish_tol))[0]
    finish = float(t[done[0]]) if done.size else None
    on = np.nonzero(res.dist_pos < 0.01)[0]
    i_on = int(on[0]) if on.size else len(t)
    lo, hi = ELBOW_WINDOW
    w = np.nonzero((res.s >= lo) & (res.s <= hi))[0]
    w = w[w >= i_on] if w.size else w
    elbow = None
    if w.size:
        bw = res.base[w]
        elbow = {"t0": float(t[w[0]]), "t1": float(t[w[-1]]), "phase_window": [lo, hi],
                 "dist_max": float(res.dist[w].max()), "dist_pos_max": float(res.dist_pos[w].max()),
                 "base_travel": float(np.linalg.norm(np.diff(bw[:, :2], axis=0), axis=1).sum()),
                 "base_turn_rad": float(np.abs(np.diff(np.unwrap(bw[:, 2]))).sum()),
                 "base_speed_max": float(np.linalg.norm(res.v[w, :2], axis=1).max()),
                 "arm_joint_travel_rad": float(np.abs(res.v[w, 3:]).sum() * cfg.dt)}
    out = {"case": res.case.name, "title": res.case.title, "base_start": list(res.case.base_start),
           "end_pose_error": {"position": float(np.linalg.norm(x_end[4:] - goal[4:])),
                              "rotation_rad": float(np.linalg.norm(xi[:3])),
                              "se3_dist": se3np.dist(x_end, goal, cfg.length_scale)},
           "final_phase": float(res.s[-1]),
           "time_to_finish": finish, "finish_bound": res.case.finish_bound,
           "finished_within_bound": finish is not None and finish <= res.case.finish_bound,
           "finish_rule": f"s̃ ≥ {cfg.finish_phase} and ‖p − γ(1)‖ ≤ {cfg.finish_tol} m",
           "time_to_reach_curve": float(t[i_on]) if i_on < len(t) else None,
           "max_dist_to_curve_after_reaching": (float(res.dist[i_on:].max()) if i_on < len(t) else None),
           "max_dist_pos_after_reaching": (float(res.dist_pos[i_on:].max()) if i_on < len(t) else None),
           "elbow_reconfiguration": elbow,
           "base_travel": float(np.linalg.norm(np.diff(res.base[:, :2], axis=0), axis=1).sum()),
           "limit_margins": limit_margins(res, robot),
           "success": finish is not None and finish <= res.case.finish_bound,
           "min_clearance_m": res.stats["person"]["min_clearance_m"],
           "contacts": res.stats["person"]["contacts"],
           "person": {k: v for k, v in res.stats["person"].items() if k != "per_control_tick"},
           "safety": safety_figures(res),
           "stats": res.stats}
    return out


def safety_figures(res: MobileResult) -> dict:
    """The budget's and the guard's figures of a run: peak relative kinetic energy (commanded and
    actual) against E_max near the person, the budget's and the guard's lowest ρ, the largest step
    of the twist sent to the QP, the time to resume after the faults (None where off)."""
    b, g = res.stats.get("budget"), res.stats.get("guard")
    xi_step = np.linalg.norm(np.diff(res.xi, axis=0), axis=1)
    return {"energy_max_J": b["energy_max"] if b else None,
            "peak_energy_cmd_near_J": b["peak_energy_cmd_near"] if b else None,
            "peak_energy_actual_near_J": b["peak_energy_actual_near"] if b else None,
            "budget_rho_min": b["rho_min"] if b else None,
            "guard_rho_min": g["rho_min"] if g else None,
            "time_to_resume_s": g["time_to_resume_s"] if g else None,
            "faults": [{"kind": f.kind, "t0": f.t0, "t1": f.t1, "size": f.size} for f in res.config.faults],
            "max_twist_step": float(xi_step.max()) if xi_step.size else 0.0}


def limit_margins(res: MobileResult, robot: MobileRobot | None = None) -> dict:
    """Smallest distance to the joint position limits [rad], largest |velocity| / limit (actual
    and commanded), smallest self-collision distance per pair [m]."""
    robot = robot or load_mobile()
    qi = res.q[:, robot.q_idx]
    vmax = robot.v_max
    return {"position_min_rad": float(np.min(np.minimum(qi - robot.q_min, robot.q_max - qi))),
            "position_min_per_joint_rad": np.min(np.minimum(qi - robot.q_min, robot.q_max - qi), axis=0).tolist(),
            "velocity_max_over_limit": float((np.abs(res.v) / vmax).max()),
            "command_max_over_limit": float((np.abs(res.u) / vmax).max()),
            "velocity_max_over_limit_per_axis": (np.abs(res.v) / vmax).max(axis=0).tolist(),
            "collision_min_m": float(res.collision.min()),
            "collision_min_per_pair_m": {f"{a}-{b}": float(d) for (a, b), d in
                                         zip(COLLISION_PAIRS, res.collision.min(axis=0))}}
