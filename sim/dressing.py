"""The dressing scenario: a simulated human arm, a camera tracker, pushes, and the 1 kHz loop.

One run (:func:`run_case`) wires the pieces together, tick by tick (dt = 1 ms):

1. camera (30 Hz): true keypoints (static, moving to a new configuration, or moving
   continuously) + Gaussian noise, a confidence, occasional dropouts (confidence < 0.9 and a
   wrong estimate: a jump), delivered ``Camera.latency`` later (default 0: in the same tick)
   stamped with its capture time; :class:`cdsm_casadi.sim.arm.ArmTracker` keeps the last good estimate; when it
   changes, the arm curve is rebuilt in closed form and the generated evaluator re-targeted
   with ``set_curve`` (no recompilation). With ``DressingConfig.guard`` (a
   :class:`cdsm_casadi.extensions.tracking.TrackerSettings`; default None: the tracker above,
   unchanged) the frames go through a :class:`~cdsm_casadi.extensions.tracking.TrackerGuard`
   instead (confidence ≥ the camera's threshold as the validity mask); its speed scale ρ(t)
   multiplies the propagation part f − f_N of the DS (f_N = k_NC log_x π(x), the convergence
   term, kept: at ρ = 0 the robot holds on the curve; ``guard_hold="damping"``: ρ f, a damper at
   ρ = 0), and a :class:`~cdsm_casadi.extensions.tracking.TwistBlend` makes the applied twist
   continuous across the curve switches; ``DressingConfig.faults`` (:class:`TrackerFault`) injects the issue's faults;
2. kinematics: TCP pose x (SE(3), base frame) and LOCAL twist ẋ = J q̇;
3. DS: D(x) f(x) and f(x) (body twists (ω, v)), phase s̃, closest point π(x) and the distance
   to it, all from the generated C evaluator of ``VariableDampingDS`` (:class:`VariableDamping`);
4. controller: τ of :mod:`cdsm_casadi.sim.controller` (applied), and the same law with the *other* damping
   choice (fixed if variable is applied, and vice versa) for the paper's comparison plots;
5. dynamics: external push wrench at the TCP (the case's pushes, and ``DressingConfig.disturbance``:
   the adversarial environments of :class:`Disturbance`), ``pin.aba``, semi-implicit Euler, joint stops.

``DressingConfig.audit`` (on with a disturbance) records the energy balance per tick
(``Result.audit``): what the environment received, R_k = −Σ_j τ_ext,jᵀ (q_{j+1} − q_j); the
storage W_k = ½ q̇ᵀ M q̇ + κ λ1 V + s (the paper's law: ½ q̇ᵀ M q̇ + λ1 V + s(0), the same
allowance); and the integrator's energy error of each tick, r_k = ΔK + ΔP_g − (τ + τ_ext −
b q̇)ᵀ Δq (semi-implicit Euler; from Pinocchio's CRBA and potential energy), whose positive
part is the slack the passivity bound R_k ≤ W_0 + Σ_{j<k} max(r_j, 0) allows.

Goal behaviour: the DS's ζ(s̃) = 1 − s̃^{k_g} with k_g = 8 (the paper's k_g = 0 would remove the
propagation term entirely, since s̃⁰ = 1): full speed along the arm, a smooth stop at γ(1), the
pose ``shoulder_stop`` before the shoulder. Near the end ds̃/dt ≈ k_g (1 − s̃)/T on the curve,
an exponential approach with time constant T/k_g (1.25 s for T = 10 s); the convergence term
k_NC log_x(π(x)) holds the pose there against pushes.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import pinocchio as pin

from . import se3np
from .arm import ArmTracker, RingGeometry, arm_curve, curve_vector_from_poses, key_poses
from .passive_loop import LoopPassiveController, PassiveSettings
from .person import (OTHER_ARM, PARTS, BodyShape, ClearanceRecorder, OtherHand, Person, franka_spheres,
                     smoothstep as _smooth, sphere_capsule_fast)
from .controller import ControllerGains, ImpedanceController, PandaSim, external_torque, solve_ik
from .dsgen import PROJECTION_LENGTH_SCALE, dressing_evaluator
from .robot import Panda, load_panda
from .se3np import SWAP
from cdsm_casadi import SE3, BezierCurve
from cdsm_casadi.core.messages import show
from cdsm_casadi.extensions.damping import LinearDiagonalDamping
from cdsm_casadi.extensions.ds import CurveDS
from cdsm_casadi.extensions.tracking import TrackerGuard, TrackerSettings, TwistBlend

#: nominal arm in the robot base frame: shoulder, elbow, wrist [m] (arm held out sideways in
#: front of the robot, forearm slightly raised)
ARM_NOMINAL = np.array([[0.45, 0.36, 0.25],
                        [0.50, 0.06, 0.22],
                        [0.48, -0.19, 0.27]])


# -- variable damping ------------------------------------------------------------------------
def smoothstep(u: float) -> float:
    u = 0.0 if u <= 0.0 else (1.0 if u >= 1.0 else u)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class VariableDamping:
    """The paper's damping schedule: D(s) = (start + (end − start) s) I₆ along the phase,
    applied as D(x) = D(s̃)^α, α = smoothstep(dist(x, π(x))/threshold) (identity on the curve).

    Evaluated by the generated C library of ``cdsm_casadi.extensions.damping.VariableDampingDS`` with
    ``LinearDiagonalDamping`` (see :func:`cdsm_casadi.sim.dsgen.dressing_evaluator`).
    """

    start: float = 0.5
    end: float = 2.0
    threshold: float = 0.05

    def __post_init__(self):
        if not (self.start > 0 and self.end > 0 and np.isfinite(self.start) and np.isfinite(self.end)):
            raise ValueError(f"VariableDamping: start and end must be positive, got {self.start}, {self.end}")
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"VariableDamping: threshold must be positive, got {show(self.threshold)}")

    def schedule(self):
        return LinearDiagonalDamping(6, self.start, self.end)


# -- the scenario ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Push:
    """An external wrench (force [N], torque [N m]) at the TCP, world axes, for t0 ≤ t < t1."""

    t0: float
    t1: float
    wrench: tuple
    label: str = ""

    def __post_init__(self):
        w = np.asarray(self.wrench, dtype=float)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ValueError(f"Push: wrench must be 6 finite numbers, got {show(self.wrench)}")
        if not (np.isfinite(self.t0) and np.isfinite(self.t1) and 0 <= self.t0 < self.t1):
            raise ValueError(f"Push: need 0 ≤ t0 < t1, got {self.t0}, {self.t1}")

    def as_dict(self) -> dict:
        return {"t0": float(self.t0), "t1": float(self.t1), "wrench": [float(w) for w in self.wrench],
                "label": self.label}


def rot_about_shoulder(K, angle_z, lift):
    """Keypoints K (3, 3) rotated about the vertical through the shoulder, elbow and wrist lifted."""
    c, s = np.cos(angle_z), np.sin(angle_z)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = (K - K[0]) @ R.T + K[0]
    out[1:, 2] += np.array([0.5, 1.0]) * lift
    return out


@dataclass(frozen=True)
class ArmMotion:
    """True keypoints over time: static, a smooth move A → B over [t0, t1], or continuous sway."""

    kind: str = "static"                 # "static" | "move" | "sway"
    base: np.ndarray = field(default_factory=lambda: ARM_NOMINAL.copy())
    target: np.ndarray | None = None     # kind "move"
    t0: float = 0.0
    t1: float = 0.0
    amplitude: float = 0.03              # kind "sway" [m]

    def __post_init__(self):
        if self.kind not in ("static", "move", "sway"):
            raise ValueError(f"ArmMotion: unknown kind {show(self.kind)}")
        if self.kind == "move" and (self.target is None or not self.t1 > self.t0):
            raise ValueError("ArmMotion 'move' needs a target and t1 > t0")

    def __call__(self, t: float) -> np.ndarray:
        if self.kind == "static":
            return self.base
        if self.kind == "move":
            a = smoothstep((t - self.t0) / (self.t1 - self.t0))
            return (1 - a) * self.base + a * self.target
        # sway: each keypoint on its own slow Lissajous figure (periods 5–9 s), growing in from 0
        ramp = smoothstep(t / 2.0)
        w = 2 * np.pi / np.array([[7.0, 9.0, 8.0], [6.0, 7.5, 5.5], [5.0, 6.5, 6.0]])
        ph = np.array([[0.0, 1.0, 2.0], [0.5, 1.5, 2.5], [1.0, 2.0, 0.2]])
        scale = np.array([[0.5], [0.8], [1.0]])          # the wrist moves most
        return self.base + ramp * self.amplitude * scale * np.sin(w * t + ph)


@dataclass(frozen=True)
class Case:
    name: str
    title: str
    arm: ArmMotion
    pushes: tuple = ()
    sim_time: float = 16.0
    other: OtherHand = OtherHand()       # the person's other hand (issue 24: "cross" in case vi)


def cases(T: float = 10.0) -> dict[str, Case]:
    """The paper's five cases, timed for a DS duration T (push start times scale with T; each
    push lasts 0.4 s: 20 N forces, 2.5 N m torques, world axes)."""
    k = T / 10.0
    F = 20.0     # N
    M = 2.5      # N m
    d = 0.4      # s, every push

    def push(t0, w, label):
        return Push(t0 * k, t0 * k + d, w, label)

    ii = (push(0.6, (F, 0, 0, 0, 0, 0), "push lateral"),
          push(1.6, (0, 0, F, 0, 0, 0), "push up"))
    iii = (push(4.0, (F, 0, 0, 0, 0, 0), "push lateral"),
           push(6.0, (0, 0, F, 0, 0, 0), "push up"),
           push(8.0, (0, 0, 0, 0, 0, M), "twist counter-clockwise"),
           push(10.0, (0, 0, 0, M, 0, 0), "tilt forward"))
    moved = rot_about_shoulder(ARM_NOMINAL, np.deg2rad(-12.0), 0.05)
    iv = (push(5.5, (-F, 0, 0, 0, 0, 0), "push while the arm moves"),)
    end = 1.6 * T
    return {
        "i": Case("i", "(i) static arm", ArmMotion("static"), (), end),
        "ii": Case("ii", "(ii) pushes before the garment is on the arm", ArmMotion("static"), ii, end),
        "iii": Case("iii", "(iii) pushes during the motion along a static arm", ArmMotion("static"), iii, end),
        "iv": Case("iv", "(iv) push while the arm moves to a new configuration",
                   ArmMotion("move", target=moved, t0=5.2 * k, t1=7.2 * k), iv, end),
        "v": Case("v", "(v) continuously moving arm", ArmMotion("sway", amplitude=0.04), (), end),
        "vi": Case("vi", "(vi) the other hand reaches across the path onto the upper arm", ArmMotion("static"), (),
                   2.0 * T, OtherHand("cross", 2.5 * k, 4.0 * k, 8.0 * k, 9.5 * k)),
    }


@dataclass(frozen=True)
class Camera:
    """30 Hz keypoint tracker: noise, confidence, dropouts (with a wrong, jumped estimate), latency.

    A frame is captured every :meth:`frame_ticks` loop ticks (rate rounded to the loop's tick:
    33 ms at 30 Hz and dt = 1 ms) and handed to the tracker (or the guard) ``latency`` seconds
    later (rounded to a tick), stamped with its capture time: the curve re-fit from a frame
    captured at t happens at t + latency. ``latency = 0`` delivers it in the tick it is captured.
    """

    rate: float = 30.0
    noise: float = 0.002             # std of each coordinate [m]
    dropout_rate: float = 0.4        # dropouts per second (Poisson)
    dropout_duration: tuple = (0.1, 0.4)
    jump: float = 0.08               # size of the wrong estimate during a dropout [m]
    threshold: float = 0.9           # tracker confidence threshold
    latency: float = 0.0             # capture → delivery to the tracker [s]

    def __post_init__(self):
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"Camera: rate must be positive, got {show(self.rate)}")
        if not (np.isfinite(self.latency) and self.latency >= 0):
            raise ValueError(f"Camera: latency must be finite and ≥ 0 s, got {show(self.latency)}")

    def frame_ticks(self, dt: float) -> int:
        """Loop ticks between two frames (≥ 1)."""
        return max(int(round(1.0 / (self.rate * dt))), 1)

    def latency_ticks(self, dt: float) -> int:
        """Loop ticks from a frame's capture to its delivery."""
        return int(round(self.latency / dt))

    def schedule(self, t_end: float, rng) -> list[tuple[float, float]]:
        out, t = [], 0.0
        if self.dropout_rate <= 0:
            return out
        while True:
            t += rng.exponential(1.0 / self.dropout_rate)
            if t >= t_end:
                return out
            d = rng.uniform(*self.dropout_duration)
            out.append((t, t + d))
            t += d


@dataclass(frozen=True)
class TrackerFault:
    """A camera fault for t0 ≤ t < t1 (frames stamped in that window):

    * ``"dropout"``: the frames carry no keypoints (NaN, confidence 0);
    * ``"jump"``: the estimates of ``keypoints`` are offset by ``size`` metres along a fixed
      random direction, with a high confidence (a confident wrong estimate, the worst case).
    """

    kind: str
    t0: float
    t1: float
    size: float = 0.15
    keypoints: tuple = (0, 1, 2)

    def __post_init__(self):
        if self.kind not in ("dropout", "jump"):
            raise ValueError(f"TrackerFault: unknown kind {show(self.kind)} (dropout | jump)")
        if not (np.isfinite(self.t0) and np.isfinite(self.t1) and 0 <= self.t0 < self.t1):
            raise ValueError(f"TrackerFault: need 0 ≤ t0 < t1, got {show(self.t0)}, {show(self.t1)}")
        if not (np.isfinite(self.size) and self.size >= 0):
            raise ValueError(f"TrackerFault: size must be ≥ 0, got {show(self.size)}")
        if not set(self.keypoints) <= {0, 1, 2} or not self.keypoints:
            raise ValueError(f"TrackerFault: keypoints must be indices in 0..2, got {show(self.keypoints)}")


@dataclass(frozen=True)
class Disturbance:
    """An adversarial environment at the TCP (a force, world axes) for t0 ≤ t < t1, to try to
    break the passivity bound (issue 23, item 4):

    * ``"opposing"``: F = −size v / sqrt(|v|² + v0²), always against the TCP's velocity (the
      low-speed gain size/v0 stays within the 1 kHz sampling: size/v0 · dt / m ≪ 1);
    * ``"resonant"``: F = size sin(freq (t − t0)) d, d the unit ``direction`` (default the
      world y axis); ``freq`` (rad/s) the loop's natural frequency sqrt(λ1 k_NC / m);
    * ``"random"``: a Gaussian force of std ``size`` per axis, redrawn every ``hold`` seconds
      (its own generator, seeded by ``seed``);
    * ``"stuck"``: the garment snags: a spring ``stiffness`` and damper ``damping`` hold the TCP
      at its position at t0 until t1, then let go.
    """

    kind: str
    t0: float
    t1: float
    size: float = 20.0               # N (opposing, resonant amplitude, random std)
    v0: float = 0.05                 # m/s (opposing)
    freq: float = 8.0                # rad/s (resonant)
    direction: tuple = (0.0, 1.0, 0.0)
    hold: float = 0.05               # s (random)
    stiffness: float = 1e4           # N/m (stuck)
    damping: float = 50.0            # N s/m (stuck)
    seed: int = 0

    KINDS = ("opposing", "resonant", "random", "stuck")

    def __post_init__(self):
        if self.kind not in self.KINDS:
            raise ValueError(f"Disturbance: unknown kind {show(self.kind)} ({' | '.join(self.KINDS)})")
        if not (np.isfinite(self.t0) and np.isfinite(self.t1) and 0 <= self.t0 < self.t1):
            raise ValueError(f"Disturbance: need 0 ≤ t0 < t1, got {show(self.t0)}, {show(self.t1)}")
        for k in ("size", "v0", "freq", "hold", "stiffness", "damping"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"Disturbance: {k} must be positive and finite, got {show(v)}")
        d = np.asarray(self.direction, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise ValueError(f"Disturbance: direction must be a non-zero 3-vector, got {show(self.direction)}")

    def force(self):
        """A callable (t, p, v) → world force (3,) [N], p, v the TCP's world position and
        linear velocity; it keeps its own state (the random draws, the snag point)."""
        state = {"rng": np.random.default_rng(self.seed)}
        d = np.asarray(self.direction, dtype=float)
        d = d / np.linalg.norm(d)

        def f(t, p, v):
            if not (self.t0 <= t < self.t1):
                return np.zeros(3)
            if self.kind == "opposing":
                return -self.size * v / np.sqrt(v @ v + self.v0 * self.v0)
            if self.kind == "resonant":
                return self.size * np.sin(self.freq * (t - self.t0)) * d
            if self.kind == "random":
                k = int((t - self.t0) / self.hold)
                if state.get("k") != k:
                    state["k"], state["F"] = k, state["rng"].normal(size=3) * self.size
                return state["F"]
            anchor = state.setdefault("anchor", p.copy())
            return -self.stiffness * (p - anchor) - self.damping * v
        return f


@dataclass(frozen=True)
class Avoidance:
    """The person as an obstacle for the Franka's links (issue 24, item 4).

    Per tick, for every non-exempt pair (sphere i on a link, person capsule j; the sleeve path
    exempt, see :mod:`cdsm_casadi.sim.person`) with clearance d < ``influence``, a force at the
    sphere's centre along the unit normal n from the person::

        F_ij = n (k (d_inf − d)² / d_inf − c ((d_inf − d)/d_inf)² n·ṗ_i),   |F_ij| ≤ F_max
        τ_avoid = Σ J_iᵀ F_ij          (J_i the centre's world Jacobian)

    the gradient of U = k (d_inf − d)³ / (3 d_inf) (C¹ at d_inf: zero force and slope there) plus a
    damper on the sphere's own velocity (dissipative). For a static person it is conservative +
    dissipative; the moving hand does work on it, which the passive law's port accounts
    (τ_avoid goes into τ_rest, see :meth:`LoopPassiveController.torque`). Off (exactly 0) beyond
    d_inf. And the DS slows for the other arm: ρ_p = smoothstep((d_o − stop)/(go − stop)), d_o the
    smallest clearance of the wrist and the gripper to the other arm, scales the propagation part
    of the DS (f_N + ρ_p (f − f_N), as the tracker guard's ρ): the robot holds on the curve while
    the hand is near and goes on when it has passed. ρ_p = 1 exactly while d_o ≥ go.

    The avoidance sees the person the robot knows: the dressed arm from the tracker's estimate,
    the rest of the body and the other hand at the camera's frames (30 Hz, without noise).
    """

    influence: float = 0.10          # d_inf [m]
    stiffness: float = 3000.0        # k [N/m]
    damping: float = 40.0            # c [N s/m]
    force_max: float = 60.0          # F_max per pair [N]
    slow_stop: float = 0.08          # m: ρ_p = 0 at or below
    slow_go: float = 0.20            # m: ρ_p = 1 at or above

    def __post_init__(self):
        for k in ("influence", "stiffness", "damping", "force_max", "slow_stop", "slow_go"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"Avoidance: {k} must be positive and finite, got {show(v)}")
        if not self.slow_stop < self.slow_go:
            raise ValueError(f"Avoidance: need slow_stop < slow_go, got {show(self.slow_stop)}, {show(self.slow_go)}")

    def slow(self, d_other: float) -> float:
        """ρ_p from the clearance to the other arm."""
        if d_other >= self.slow_go:
            return 1.0
        return float(_smooth((d_other - self.slow_stop) / (self.slow_go - self.slow_stop)))

    def torque(self, model, data, spheres, c, d, n, active, v):
        """τ_avoid (nv,) or None when no pair is within the influence. ``active`` (k, m): the
        non-exempt pairs; c (k, 3) centres, d (k, m), n (k, m, 3) from :func:`sphere_capsule`."""
        near = active & (d < self.influence)
        if not near.any():
            return None
        tau = np.zeros(model.nv)
        for i in np.flatnonzero(near.any(axis=1)):
            Ji = spheres.point_jacobian(model, data, int(i), c[i])
            pd = Ji @ v
            F = np.zeros(3)
            for j in np.flatnonzero(near[i]):
                gap = (self.influence - d[i, j]) / self.influence
                nij = n[i, j]
                mag = self.stiffness * self.influence * gap * gap - self.damping * gap * gap * float(nij @ pd)
                F += nij * min(max(mag, -self.force_max), self.force_max)
            tau += Ji.T @ F
        return tau


@dataclass(frozen=True)
class DressingConfig:
    T: float = 10.0                  # DS duration (phase rate 1/T on the curve)
    k_tc: float = 1.0
    k_nc: float = 2.0
    k_g: float = 8.0
    dt: float = 1e-3
    length_scale: float = 0.1        # L_c of distances (damping blend, metrics)
    damping: VariableDamping = VariableDamping()
    fixed_damping: bool = False      # apply D = I (the variable one is then the comparison)
    gains: ControllerGains = ControllerGains()
    ring: RingGeometry = RingGeometry()
    camera: Camera = Camera()
    joint_damping: float = 0.1
    start_offset: tuple = (-0.10, 0.0, -0.06, 0.25)   # start pose: (dx, dy, dz) in the curve-start
    #                                                   TCP frame [m], then a yaw [rad] about its z
    seed: int = 0
    sim_time: float | None = None    # default: the case's
    guard: TrackerSettings | None = None     # None: ArmTracker as before (issue 23: the guard)
    blend_window: float = 0.03       # TwistBlend's window with the guard [s]
    guard_hold: str = "convergence"  # ρ scales the propagation f − f_N (f_N = k_nc log_x π(x):
    #                                  the robot holds on the curve) | "damping": ρ f (a damper)
    faults: tuple = ()               # TrackerFault, each injected after the camera's own draws
    controller: str = "paper"        # "paper": τ = Jᵀ D_c (D f − ẋ) + … | "passive": the library's
    #                                  PassiveController with a tank (sim/passive_loop.py)
    passive: PassiveSettings = PassiveSettings()   # its gains (controller="passive" only)
    disturbance: Disturbance | None = None          # an adversarial environment at the TCP
    audit: bool = False              # record the energy balance (Result.audit; on with a disturbance)
    body: BodyShape = BodyShape()    # the person's capsules (sim/person.py)
    avoidance: Avoidance | None = Avoidance()   # the person as an obstacle (None: off, measured only)


@dataclass
class Result:
    case: Case
    config: DressingConfig
    t: np.ndarray
    q: np.ndarray
    x: np.ndarray
    f: np.ndarray           # DS twist (ω, v)
    xd: np.ndarray          # applied desired twist (ω, v) = D f (or f with fixed damping)
    xd_cmp: np.ndarray      # the other damping choice
    twist: np.ndarray       # measured body twist (ω, v)
    s: np.ndarray
    dist: np.ndarray        # SE(3) distance to π(x) of the current curve
    dist_pos: np.ndarray    # translational distance to π(x)
    pi: np.ndarray
    tau: np.ndarray         # applied (clipped) command
    tau_cmp: np.ndarray     # command with the other damping choice
    damping: np.ndarray
    cam_t: np.ndarray
    keypoints_true: np.ndarray
    keypoints_est: np.ndarray
    confidence: np.ndarray
    curve_t: np.ndarray     # times of curve rebuilds (a frame's delivery: capture + latency)
    curve_vec: np.ndarray   # (K, 38) curve vectors (BezierCurve.to_vector layout)
    goal: np.ndarray        # γ(1) of the final curve
    stats: dict = field(default_factory=dict)
    rho: np.ndarray | None = None      # the guard's speed scale per tick (None without the guard)
    passive: dict | None = None        # controller="passive": per tick "tank" (s, J), "dissipated",
    #                                    "drawn" (W), "energy" (E = ½ẋᵀΛẋ + λ1 V + s, J), "budget_rho",
    #                                    "beta", "wrench" ((m, f) body), "kappa", "port" (J),
    #                                    "kinetic" (½ q̇ᵀMq̇, J); None with the paper's law
    curve_stamp: np.ndarray | None = None   # capture time of the frame each curve was built from
    #                                         (curve_t − curve_stamp = the camera's latency; 0 at start)
    audit: dict | None = None          # the energy balance (see the module): per tick "received"
    #                                    R (J), "storage" W (J), "residual" r (J), "slack" (J),
    #                                    "external_power" (W, τ_extᵀ q̇), "force" (disturbance, N, world)

    clearance: dict | None = None      # per tick: "overall", "sleeve", per group and per part (m)
    rho_person: np.ndarray | None = None   # the avoidance's ρ_p per tick

    def curve_at(self, t: float) -> np.ndarray:
        """The curve vector in force at time t."""
        i = max(int(np.searchsorted(self.curve_t, t, side="right")) - 1, 0)
        return self.curve_vec[i]


def start_posture(panda: Panda, curve_start: np.ndarray, offset) -> np.ndarray:
    """Joint angles of the start pose: the curve start moved by ``offset`` (see DressingConfig)."""
    dx, dy, dz, yaw = offset
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T0 = se3np.to_se3(curve_start)
    T = T0 * pin.SE3(Rz, np.array([dx, dy, dz]))
    return solve_ik(panda, se3np.from_se3(T), panda.q_neutral)


def nominal_evaluator(config: DressingConfig = DressingConfig()):
    """The generated evaluator of ``config``'s DS on the nominal arm's curve, to pass to
    :func:`run_case` for several runs (each run retargets it: set_curve, set_damping)."""
    return dressing_evaluator(arm_curve(ARM_NOMINAL), k_tc=config.k_tc, k_nc=config.k_nc, k_g=config.k_g,
                              duration=config.T, damping=config.damping)


def run_case(case: Case, config: DressingConfig = DressingConfig(), evaluator=None, panda=None,
             timers: bool = False) -> Result:
    """Simulate one case; returns the recorded :class:`Result` (``stats`` has loop timings)."""
    cfg = config
    panda = panda or load_panda()
    rng = np.random.default_rng(cfg.seed)
    sim_time = cfg.sim_time if cfg.sim_time is not None else case.sim_time
    n = int(round(sim_time / cfg.dt))
    if n < 1:
        raise ValueError("run_case: sim_time shorter than one tick")
    cam, ring = cfg.camera, cfg.ring
    tracker = ArmTracker(case.arm(0.0), threshold=cam.threshold, ring=ring)
    guard = None if cfg.guard is None else TrackerGuard(cfg.guard, initial=tracker.keypoints, t0=0.0)
    if cfg.guard_hold not in ("convergence", "damping"):
        raise ValueError(f"run_case: guard_hold must be 'convergence' or 'damping', got {show(cfg.guard_hold)}")
    blends = (TwistBlend(cfg.blend_window), TwistBlend(cfg.blend_window)) if guard else None
    fault_dirs = []
    for fault in cfg.faults:                 # own generator: the camera's draws stay as without
        d = np.random.default_rng([cfg.seed, len(fault_dirs)]).normal(size=3)
        fault_dirs.append(fault.size * d / np.linalg.norm(d))
    rho_rec = np.ones(n) if guard else None
    switched = False
    vec = curve_vector_from_poses(key_poses(tracker.keypoints, ring))
    M = SE3(length_scale=cfg.length_scale)
    curve0 = BezierCurve.from_vector(M, 2, vec)
    gains = dict(k_tc=cfg.k_tc, k_nc=cfg.k_nc, k_g=cfg.k_g, duration=cfg.T)
    if evaluator is None:
        evaluator = dressing_evaluator(curve0, **gains, damping=cfg.damping)
    ev = evaluator
    ev.set_curve(vec, **gains)
    ev.set_damping(cfg.damping.schedule(), cfg.damping.threshold)

    if cfg.controller not in ("paper", "passive"):
        raise ValueError(f"run_case: controller must be 'paper' or 'passive', got {show(cfg.controller)}")
    passive = None
    if cfg.controller == "passive":
        passive = LoopPassiveController(CurveDS(curve0, k_tc=cfg.k_tc, k_nc=cfg.k_nc, k_g=cfg.k_g,
                                                duration=cfg.T), cfg.passive, panda.model)
        prec = {k: np.empty(n) for k in ("tank", "dissipated", "drawn", "energy", "budget_rho", "beta",
                                         "kappa", "port", "kinetic")}
        prec["wrench"] = np.empty((n, 6))
    audit = cfg.audit or cfg.disturbance is not None
    disturb = cfg.disturbance.force() if cfg.disturbance is not None else None
    if audit:
        arec = {k: np.empty(n) for k in ("received", "storage", "residual", "external_power")}
        arec["force"] = np.zeros((n, 3))
        adata = panda.model.createData()
        lam1_paper = float(cfg.gains.D_c[0])             # the paper's spring λ1 V, V as the passive law's
        G_paper = np.diag([cfg.gains.D_c[3] / lam1_paper] * 3 + [1.0] * 3)
        s_paper = cfg.passive.tank_init
        received = 0.0
    q0 = start_posture(panda, vec[:7], cfg.start_offset)
    ctrl = ImpedanceController(panda, cfg.gains, q_posture=q0)
    sim = PandaSim(panda, q0, dt=cfg.dt, joint_damping=cfg.joint_damping)
    model, data, tcp = panda.model, panda.model.createData(), panda.tcp
    Dc = ctrl.Dc
    LOCAL = pin.LOCAL

    # the person as an obstacle (issue 24): capsules, the links' spheres, the clearance record
    person = Person.around(case.arm(0.0), shape=cfg.body, other=case.other)
    spheres = franka_spheres(panda)
    clr = ClearanceRecorder(spheres, n)
    active = ~spheres.exempt()
    slow_rows = np.array([g in ("wrist", "gripper") for g in spheres.groups])
    other_cols = np.array([p in OTHER_ARM for p in PARTS])
    slow_ix = np.ix_(np.flatnonzero(slow_rows), np.flatnonzero(other_cols))   # the slowdown's pairs
    av = cfg.avoidance
    kp_known = tracker.keypoints.copy()
    caps = person.capsules(kp_known, 0.0)
    # a static arm and an other hand at rest: the true capsules are the same every tick
    true_static = True if (case.arm.kind == "static" and person.velocity_free()) else None
    rp_rec = np.ones(n)
    av_ticks = 0
    t_person = 0.0
    cam_every = cam.frame_ticks(cfg.dt)
    cam_delay = cam.latency_ticks(cfg.dt)
    in_flight = deque()                      # captured frames (delivery tick, stamp, est, c)
    drop = cam.schedule(sim_time, rng)
    pushes = [(int(round(p.t0 / cfg.dt)), int(round(p.t1 / cfg.dt)), np.asarray(p.wrench, float))
              for p in case.pushes]

    # recordings (preallocated)
    rec = {k: np.empty((n, w)) for k, w in (("q", 7), ("x", 7), ("f", 6), ("xd", 6), ("xd_cmp", 6),
                                             ("twist", 6), ("pi", 7), ("tau", 7), ("tau_cmp", 7))}
    s_rec, d_rec, dp_rec, D_rec = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    n_cam = (n + cam_every - 1) // cam_every
    cam_t, kp_true, kp_est, conf = np.empty(n_cam), np.empty((n_cam, 3, 3)), np.empty((n_cam, 3, 3)), np.empty(n_cam)
    curve_t, curve_stamp, curve_vec = [0.0], [0.0], [vec.copy()]
    t_ds = t_ctrl = t_dyn = t_cam = 0.0
    refit_times = []
    clock = time.perf_counter
    ic = 0
    di = 0
    tau_ext = np.zeros(7)
    wall0 = clock()
    for k in range(n):
        t = k * cfg.dt
        # 1. camera frame
        if k % cam_every == 0:
            c0 = clock()
            true = case.arm(t)
            est = true + rng.normal(scale=cam.noise, size=(3, 3))
            c = rng.uniform(0.92, 1.0)
            while di < len(drop) and drop[di][1] <= t:
                di += 1
            if di < len(drop) and drop[di][0] <= t:
                c = rng.uniform(0.3, 0.85)
                est = true + cam.jump * rng.normal(size=3) / np.sqrt(3)
            for fault, d in zip(cfg.faults, fault_dirs):
                if fault.t0 <= t < fault.t1:
                    if fault.kind == "dropout":
                        est, c = np.full((3, 3), np.nan), 0.0
                    else:
                        est = est.copy()
                        est[list(fault.keypoints)] += d
                        c = max(c, 0.95)
            cam_t[ic], kp_true[ic], kp_est[ic], conf[ic] = t, true, est, c
            ic += 1
            in_flight.append((k + cam_delay, t, est, c))
            t_cam += clock() - c0
        # ... delivered to the tracker (or the guard) after the latency, stamped with its capture
        while in_flight and in_flight[0][0] <= k:
            c0 = clock()
            _, stamp, est, c = in_flight.popleft()
            if guard is not None:
                gf = guard.update(stamp, est, confidence=c >= cam.threshold, now=t)
                new_keypoints = gf.keypoints if gf.changed else None
            else:
                new_keypoints = tracker.keypoints if tracker.update(est, c) else None
            if new_keypoints is not None:
                kp_known = np.array(new_keypoints, dtype=float)
                r0 = clock()
                vec = curve_vector_from_poses(key_poses(new_keypoints, ring))
                ev.set_curve(vec, **gains)
                refit_times.append(clock() - r0)
                curve_t.append(t)
                curve_stamp.append(stamp)
                curve_vec.append(vec)
                switched = True
            t_cam += clock() - c0
        # 2. kinematics
        c0 = clock()
        q, v = sim.q, sim.v
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacement(model, data, tcp)
        oMf = data.oMf[tcp]
        J = pin.getFrameJacobian(model, data, tcp, LOCAL)
        x = se3np.from_se3(oMf)
        nu = J @ v                                     # LOCAL (v, ω)
        # the person: the known one for the avoidance, the true one for the record
        p0 = clock()
        fresh = k == 0
        if k % cam_every == 0:
            caps, fresh = person.capsules(kp_known, t), True
        cs = spheres.centres(data)
        tau_av, rho_p = None, 1.0
        if true_static is None or k == 0:            # the true person (the record), unless it never moves
            true_caps, fresh = person.capsules(case.arm(t), t), True
        if av is not None:                           # the known person and the true one, one call
            m = len(caps[2])
            if fresh:
                both = tuple(np.concatenate([u, w]) for u, w in zip(caps, true_caps))
            dall, nall = sphere_capsule_fast(cs, spheres.radii, *both)
            dcl, ncl = dall[:, :m], nall[:, :m]
            tau_av = av.torque(model, data, spheres, cs, dcl, ncl, active, v)
            rho_p = av.slow(float(dcl[slow_ix].min()))
            av_ticks += tau_av is not None
            rp_rec[k] = rho_p
            clr.record(dall[:, m:])
        else:
            clr.record(sphere_capsule_fast(cs, spheres.radii, *true_caps)[0])
        t_person += clock() - p0
        c1 = clock()
        # 3. DS + damping, one generated-C call: D(x) f(x), D, nominal f, dist(x, π(x)), s̃, π(x)
        dm = ev.damping(x)
        s, pi = dm["s"], dm["pi"]
        f, Df, dist = dm["f"], dm["Df"], dm["dist"]
        c2 = clock()
        # 4. controller
        app, cmp_ = (f, Df) if cfg.fixed_damping else (Df, f)
        if guard is not None or rho_p < 1.0:
            rho = (guard.speed_scale(t) if guard is not None else 1.0) * rho_p
            if cfg.guard_hold == "convergence" or guard is None:   # ρ on the propagation: f_N + ρ (f − f_N)
                f_t = (1.0 - rho) * (f - cfg.k_nc * se3np.log(x, pi))
                slow = (f - f_t, dm["D"] @ (f - f_t))
                app, cmp_ = (slow[0], slow[1]) if cfg.fixed_damping else (slow[1], slow[0])
            else:                                    # ρ f: the path kept, a damper at ρ = 0
                app, cmp_ = rho * app, rho * cmp_
            if guard is not None:
                app = blends[0](t, app, switched)
                cmp_ = blends[1](t, cmp_, switched)
                rho_rec[k], switched = rho, False
        g = pin.computeGeneralizedGravity(model, data, q)
        tau_sec = ctrl.secondary_torque(J, q, v) + g
        if tau_av is not None:                       # into τ_rest: the passive law's port settles it
            tau_sec = tau_sec + tau_av
        tau = np.clip(J.T @ (Dc * (app[SWAP] - nu)) + tau_sec, -ctrl.tau_max, ctrl.tau_max)
        tau_cmp = np.clip(J.T @ (Dc * (cmp_[SWAP] - nu)) + tau_sec, -ctrl.tau_max, ctrl.tau_max)
        if passive is not None:                      # the paper's law (above) becomes the comparison
            tau_cmp = tau
            wrench, pinfo = passive.tick(q, v, J, nu[SWAP], app, se3np.log(x, pi), cfg.dt)
            tau = passive.torque(J, wrench, tau_sec, ctrl.tau_max)
            prec["tank"][k], prec["dissipated"][k], prec["drawn"][k] = pinfo.level, pinfo.dissipated, pinfo.drawn
            prec["energy"][k], prec["budget_rho"][k], prec["beta"][k] = pinfo.energy, pinfo.rho, pinfo.beta
            prec["kappa"][k], prec["port"][k], prec["kinetic"][k] = pinfo.kappa, pinfo.port, pinfo.kinetic
            prec["wrench"][k] = passive.scale * wrench
        c3 = clock()
        # 5. dynamics (+ push, + disturbance)
        tot = tau
        ext = None
        for k0, k1, w in pushes:
            if k0 <= k < k1:
                tau_ext = external_torque(J, oMf.rotation, w)
                ext = tau_ext
        if disturb is not None:
            F_d = disturb(t, oMf.translation, oMf.rotation @ nu[:3])
            if F_d.any():
                tau_d = external_torque(J, oMf.rotation, np.concatenate([F_d, np.zeros(3)]))
                ext = tau_d if ext is None else ext + tau_d
            arec["force"][k] = F_d
        if ext is not None:
            tot = tau + ext
        if audit:
            Ma = pin.crba(model, adata, q)
            kin0 = 0.5 * float(v @ (np.triu(Ma) + np.triu(Ma, 1).T) @ v)
            pg0 = float(pin.computePotentialEnergy(model, adata, q))
            v_old, q_old = v.copy(), q.copy()
            if passive is not None:
                arec["storage"][k] = kin0 + pinfo.kappa * cfg.passive.lambda1 * pinfo.potential + pinfo.level
            else:
                xi = se3np.log(x, pi)
                arec["storage"][k] = kin0 + 0.5 * lam1_paper * cfg.k_nc * float(xi @ G_paper @ xi) + s_paper
            arec["received"][k] = received
            arec["external_power"][k] = 0.0 if ext is None else float(ext @ v)
        rec["q"][k] = q
        sim.step(tot)
        if audit:
            dq = sim.q - q_old
            Mb = pin.crba(model, adata, sim.q)
            received -= 0.0 if ext is None else float(ext @ dq)
            arec["residual"][k] = (0.5 * float(sim.v @ (np.triu(Mb) + np.triu(Mb, 1).T) @ sim.v) - kin0
                                   + float(pin.computePotentialEnergy(model, adata, sim.q)) - pg0
                                   - float((tot - sim.joint_damping * v_old) @ dq))
        c4 = clock()
        t_ctrl += (c1 - c0) + (c3 - c2)
        t_ds += c2 - c1
        t_dyn += c4 - c3
        # recordings
        rec["x"][k] = x
        rec["f"][k] = f
        rec["xd"][k] = app
        rec["xd_cmp"][k] = cmp_
        rec["twist"][k] = nu[SWAP]
        rec["pi"][k] = pi
        rec["tau"][k] = tau
        rec["tau_cmp"][k] = tau_cmp
        s_rec[k], d_rec[k], D_rec[k] = s, dist, dm["D"][0, 0]
        dp_rec[k] = np.sqrt((x[4] - pi[4]) ** 2 + (x[5] - pi[5]) ** 2 + (x[6] - pi[6]) ** 2)
    wall = clock() - wall0
    final_vec = curve_vec[-1]
    goal = BezierCurve.from_vector(M, 2, final_vec).end_point
    stats = {"wall_time": wall, "sim_time": n * cfg.dt, "real_time_factor": n * cfg.dt / wall,
             "ticks": n, "per_tick": {"ds": t_ds / n, "controller": t_ctrl / n, "dynamics": t_dyn / n,
                                      "camera_and_refit": t_cam / n, "total": wall / n},
             "refits": len(refit_times), "refit_mean": float(np.mean(refit_times)) if refit_times else None,
             "tracker_rejected": tracker.rejected, "tracker_accepted": tracker.accepted,
             "dropouts": len(drop), "limit_hits": sim.limit_hits, "tau_max": panda.tau_max.tolist(),
             "projection": f"SE3({PROJECTION_LENGTH_SCALE:g})",
             "damping_impl": "generated C (cdsm_casadi.extensions.damping.VariableDampingDS, LinearDiagonalDamping)"}
    if guard is not None:
        stats["guard"] = {**guard.counts, "status": guard.status(n * cfg.dt), "rho_min": float(rho_rec.min()),
                          "xd_step_max": float(np.linalg.norm(np.diff(rec["xd"], axis=0), axis=1).max())
                          if n > 1 else 0.0}
    stats["person"] = {**clr.summary(cfg.dt), "avoidance": av is not None,
                       "avoidance_ticks": av_ticks, "rho_person_min": float(rp_rec.min()),
                       "per_tick": t_person / n}
    if passive is not None:
        stats["passive"] = {"tank_min": float(prec["tank"].min()), "tank_end": float(prec["tank"][-1]),
                            "energy_max_seen": float(prec["energy"].max()), "energy_max": passive.energy_max,
                            "budget_rho_min": float(prec["budget_rho"].min()),
                            "peak_wrench_force": float(np.linalg.norm(prec["wrench"][:, 3:], axis=1).max()),
                            "kappa_min": float(prec["kappa"].min()), "implementation": passive.implementation}
    if audit:
        slack = np.concatenate([[0.0], np.cumsum(np.maximum(arec["residual"], 0.0))[:-1]])
        margin = arec["storage"][0] + slack - arec["received"]
        arec["slack"] = slack
        stats["audit"] = {"bound_J": float(arec["storage"][0]), "received_max_J": float(arec["received"].max()),
                          "integrator_slack_J": float(slack[-1]), "margin_min_J": float(margin.min()),
                          "passivity_violations": int(np.count_nonzero(margin < -1e-9)),
                          "storage_excess_max_J": float((arec["storage"] + arec["received"] - arec["storage"][0]
                                                         - slack).max())}
    return Result(case, cfg, np.arange(n) * cfg.dt, rec["q"], rec["x"], rec["f"], rec["xd"], rec["xd_cmp"],
                  rec["twist"], s_rec, d_rec, dp_rec, rec["pi"], rec["tau"], rec["tau_cmp"], D_rec,
                  cam_t[:ic], kp_true[:ic], kp_est[:ic], conf[:ic], np.array(curve_t), np.array(curve_vec),
                  goal, stats, rho_rec, prec if passive is not None else None, np.array(curve_stamp),
                  arec if audit else None,
                  {"overall": clr.overall, "sleeve": clr.sleeve, **{f"group_{g}": a for g, a in clr.group.items()},
                   **{f"part_{p}": a for p, a in clr.part.items()}}, rp_rec)



# -- figures of merit --------------------------------------------------------------------------
#: a run ends dressed: the final phase and the end position error against γ(1) of the final curve
DRESSED_PHASE = 0.97
DRESSED_TOL = 0.02
def metrics(res: Result, tol: float = 0.01, settle_window: float = 0.0) -> dict:
    """Distance to the curve after each push, time back within ``tol``, end pose error, peak torque.

    Distances are SE(3) screw distances (L_c = config.length_scale: metres, rotations weighed
    by L_c) to the closest point π(x) of the curve in force at that tick; ``*_pos`` the
    translational part alone.
    """
    t, d = res.t, res.dist
    out_p = []
    for p in res.case.pushes:
        i0, i1 = np.searchsorted(t, p.t0), np.searchsorted(t, p.t1)
        if i0 >= len(t):                 # the push starts after a shortened run (--sim-time)
            continue
        after = np.nonzero(d[i1:] < tol)[0]
        back = float(t[i1 + after[0]] - p.t1) if after.size else None
        j_end = min(i1 + int(round(1.0 / res.config.dt)), len(t))
        out_p.append({**p.as_dict(),
                      "dist_before": float(d[max(i0 - 1, 0)]),
                      "dist_at_release": float(d[min(i1, len(t) - 1)]),
                      "dist_max": float(d[i0:j_end].max()),
                      "dist_pos_max": float(res.dist_pos[i0:j_end].max()),
                      "time_back_within_tol": back})
    x_end = res.x[-1]
    goal = res.goal
    xi = se3np.log(x_end, goal)
    tau_peak = np.abs(res.tau).max(axis=0)
    return {
        "case": res.case.name, "title": res.case.title,
        "damping": "fixed" if res.config.fixed_damping else "variable",
        "tolerance": tol, "pushes": out_p,
        "end_pose_error": {"position": float(np.linalg.norm(x_end[4:] - goal[4:])),
                           "rotation_rad": float(np.linalg.norm(xi[:3])),
                           "se3_dist": se3np.dist(x_end, goal, res.config.length_scale)},
        "final_phase": float(res.s[-1]),
        "final_dist_to_curve": float(d[-1]),
        "dressed": bool(res.s[-1] >= DRESSED_PHASE and np.linalg.norm(x_end[4:] - goal[4:]) <= DRESSED_TOL),
        "dressed_rule": f"final s̃ ≥ {DRESSED_PHASE} and ‖p − γ(1)‖ ≤ {DRESSED_TOL} m",
        "min_clearance_m": res.stats["person"]["min_clearance_m"],
        "contacts": res.stats["person"]["contacts"],
        "person": {k: v for k, v in res.stats["person"].items() if k != "per_tick"},
        "peak_torque": {"per_joint": tau_peak.tolist(), "max": float(tau_peak.max()),
                        "max_over_limit": float((tau_peak / np.asarray(res.stats["tau_max"])).max()),
                        "comparison_max": float(np.abs(res.tau_cmp).max())},
        "stats": res.stats,
    }


def finish_time(res: Result, phase: float = 0.98) -> float | None:
    """The first time the phase s̃ reaches ``phase`` (None: never)."""
    i = np.nonzero(res.s >= phase)[0]
    return float(res.t[i[0]]) if i.size else None


def with_overrides(config: DressingConfig, **kw) -> DressingConfig:
    return replace(config, **kw)
